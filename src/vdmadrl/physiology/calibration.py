"""How close the synthetic cohort comes to VitalDB: per-case statistics and the cohort report.

:func:`case_statistics` computes, from what one case's devices recorded, the statistics of
:data:`REPORT_TARGETS`; :func:`vdmadrl.physiology.synth.synthesize` writes them per case to
``DIR/case_stats.csv`` and :func:`cohort_report` summarises that file against the ranges
VitalDB's adult TIVA cases show (``docs/references.md`` §V3; what ``data synth
--report`` prints).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pandas as pd

__all__ = ["REPORT_TARGETS", "case_statistics", "cohort_report"]

REPORT_TARGETS: dict[str, tuple[str, float, float]] = {
    "bis_pre": ("BIS before induction", 85.0, 100.0),
    "bis_5min": ("BIS 5 min after induction starts", 40.0, 60.0),
    "t_bis60_min": ("minutes from induction to BIS < 60", 0.0, 6.0),
    "bis_maint_median": ("maintenance BIS median", 40.0, 50.0),
    "bis_maint_in_40_60": ("fraction of maintenance with BIS 40-60", 0.6, 0.8),
    "map_drop_pct": ("MAP fall after induction (%, lowest 30-s median in 10 min)", 20.0, 35.0),
    "map_maint_median": ("maintenance MAP median (mmHg)", 65.0, 95.0),
    "map_maint_in_65_95": ("fraction of maintenance with MAP 65-95 mmHg", 0.5, 1.0),
    "hr_maint_median": ("maintenance HR median (/min)", 55.0, 85.0),
    "ppf_mg_kg_h": ("maintenance propofol (mg/kg/h)", 4.0, 8.0),
    "rftn_ug_kg_min": ("maintenance remifentanil (ug/kg/min)", 0.1, 0.15),
}
"""Statistic -> (description, low, high): the ranges VitalDB's TIVA cases show (issue 3's
"must show" list; sources in ``docs/references.md`` §V3). Maintenance is surgery,
``[opstart, opend]``; induction is the pumps' start."""


def _bin_median(t: np.ndarray, v: np.ndarray, lo: float, hi: float, width: float = 30.0) -> np.ndarray:
    """Medians of ``v`` in consecutive ``width``-s bins of ``[lo, hi)`` (NaN for empty bins)."""
    keep = (t >= lo) & (t < hi)
    if not keep.any():
        return np.zeros(0)
    j = ((t[keep] - lo) // width).astype(np.int64)
    s = pd.Series(v[keep]).groupby(j).median()
    out = np.full(math.ceil((hi - lo) / width), np.nan)
    out[s.index.to_numpy()] = s.to_numpy()
    return out


def _median(x: np.ndarray) -> float:
    return float(np.median(x)) if x.size else math.nan


def case_statistics(
    tracks: Mapping[str, tuple[np.ndarray, np.ndarray]],
    timeline: Mapping[str, float],
    weight_kg: float,
    cum_ml: Mapping[str, np.ndarray],
) -> dict[str, float]:
    """The :data:`REPORT_TARGETS` statistics of one case from what its devices recorded.

    Args:
        tracks: :func:`vdmadrl.physiology.devices.device_tracks`' output (BIS 0 and
            out-of-range MBP are ignored).
        timeline: the case's ``induction``, ``opstart``, ``opend`` (s).
        weight_kg: body weight.
        cum_ml: ``{"ppf": (T,), "rftn": (T,)}`` cumulative mL infused, per second.
    """
    ind, op0, op1 = (float(timeline[k]) for k in ("induction", "opstart", "opend"))
    out = _bis_statistics(*tracks["BIS/BIS"], ind, op0, op1)
    out.update(_map_statistics(tracks.get("Solar8000/ART_MBP"), tracks.get("Solar8000/NIBP_MBP"),
                               ind, op0, op1))
    th, hr = tracks["Solar8000/HR"]
    out["hr_maint_median"] = _median(hr[(th >= op0) & (th < op1)])
    hours = max(op1 - op0, 1.0) / 3600.0
    for drug, key, per in (("ppf", "ppf_mg_kg_h", 1.0), ("rftn", "rftn_ug_kg_min", 60.0)):
        c = np.asarray(cum_ml[drug])
        i0, i1 = (min(max(int(x), 0), len(c) - 1) for x in (op0, op1))
        out[key] = float((c[i1] - c[i0]) * 20.0 / weight_kg / (hours * per))
    return out


def _bis_statistics(t: np.ndarray, bis: np.ndarray, ind: float, op0: float,
                    op1: float) -> dict[str, float]:
    """BIS before and 5 min after induction, time to BIS < 60, maintenance BIS (0 = no signal)."""
    ok = bis > 0
    t, bis = t[ok], bis[ok]
    out = {"bis_pre": _median(bis[t < ind]),
           "bis_5min": _median(bis[(t >= ind + 270) & (t < ind + 330)])}
    b = _bin_median(t, bis, ind, ind + 1800.0)
    below = np.flatnonzero(b < 60)
    out["t_bis60_min"] = float((below[0] + 1) * 0.5) if below.size else math.nan
    m = bis[(t >= op0) & (t < op1)]
    out["bis_maint_median"] = _median(m)
    out["bis_maint_in_40_60"] = float(np.mean((m >= 40) & (m <= 60))) if m.size else math.nan
    return out


def _map_statistics(art: tuple[np.ndarray, np.ndarray] | None,
                    cuff: tuple[np.ndarray, np.ndarray] | None,
                    ind: float, op0: float, op1: float) -> dict[str, float]:
    """MAP fall after induction and maintenance MAP (mmHg; readings outside 20-200 ignored).

    The pre-induction baseline comes from the arterial line if it was in before induction,
    else from the cuff; the rest from the arterial line when there is one."""
    src = art if art is not None and (art[0] < ind).any() else cuff
    if src is None or src[0].size == 0:
        return dict.fromkeys(("map_drop_pct", "map_maint_median", "map_maint_in_65_95"), math.nan)
    tm, mbp = src
    good = (mbp >= 20) & (mbp <= 200)
    tm, mbp = tm[good], mbp[good]
    pre = _median(mbp[tm < ind])
    if art is not None:
        tm, mbp = art[0], art[1]
        good = (mbp >= 20) & (mbp <= 200)
        tm, mbp = tm[good], mbp[good]
    after = _bin_median(tm, mbp, ind, ind + 600.0)
    after = after[np.isfinite(after)]
    mm = mbp[(tm >= op0) & (tm < op1)]
    return {
        "map_drop_pct": 100.0 * (1.0 - after.min() / pre) if after.size and pre > 0 else math.nan,
        "map_maint_median": _median(mm),
        "map_maint_in_65_95": float(np.mean((mm >= 65) & (mm <= 95))) if mm.size else math.nan,
    }


def cohort_report(out_dir: str | os.PathLike[str]) -> pd.DataFrame:
    """Summarise ``DIR/case_stats.csv`` against :data:`REPORT_TARGETS`.

    Returns one row per statistic: ``description``, ``n`` (cases with a value), ``median``,
    ``q25``, ``q75``, ``target_lo``, ``target_hi``, ``median_in_target`` (bool) and
    ``frac_cases_in_target``.
    """
    path = Path(out_dir) / "case_stats.csv"
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist; run synthesize() on {out_dir} first")
    stats = pd.read_csv(path)
    rows = []
    for key, (desc, lo, hi) in REPORT_TARGETS.items():
        x = stats[key].dropna().to_numpy(float) if key in stats else np.zeros(0)
        q = np.quantile(x, [0.25, 0.5, 0.75]) if x.size else np.full(3, np.nan)
        rows.append({
            "statistic": key, "description": desc, "n": int(x.size), "median": q[1],
            "q25": q[0], "q75": q[2], "target_lo": lo, "target_hi": hi,
            "median_in_target": bool(lo <= q[1] <= hi) if x.size else False,
            "frac_cases_in_target": float(np.mean((x >= lo) & (x <= hi))) if x.size else math.nan,
        })
    return pd.DataFrame(rows).set_index("statistic")
