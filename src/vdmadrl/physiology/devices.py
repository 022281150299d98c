"""What the monitors and pumps of a synthetic VitalDB case record, and its ``.vital`` file.

:func:`sample_device_plan` draws each case's device timing (starts, ends, sub-second phases,
the arterial line, the cuff cycle, an injected fault); :func:`device_tracks` turns the
per-second signals of the closed-loop engine into the records the devices write;
:func:`write_case_vital` writes them with VitalDB's units, display ranges and colours.

**Devices** (:class:`DeviceConfig`; VitalDB's device intervals, ``docs/references.md`` §V1):

* ``BIS/BIS`` and ``BIS/SQI`` every 1 s (a fixed sub-second phase), 0 until the sensor is on
  and during short dropouts (a few per hour, seconds long; ~1 % of cases get one of 3-15
  min, which preprocessing rejects as a gap), integer values;
* ``Solar8000/HR``, ``/BT``, ``/RR_CO2`` and (with an arterial line) ``/ART_MBP`` about every
  2 s (occasionally 1 or 3 s, jitter of a few hundredths of a second, ~0.3 % repeated
  timestamps, rare steps back in time), ``RR_CO2`` reading 0 until capnography sees the
  ventilated patient after intubation; arterial-line flushes (> 200 mmHg) and blood draws
  (< 20 mmHg) as short artefacts;
* ``Solar8000/NIBP_MBP`` once per cuff cycle (2.5, 3 or 5 min), from the first minute; with an
  arterial line only until the line is in;
* ``Orchestra/PPF20_{CP,CE,CT,RATE,VOL}`` and ``RFTN20_{...}`` every 1 s (~3 % of records
  missing), ``VOL`` counting the current 50 mL syringe and dropping to 0 at each change.

Device start offsets are small (seconds), so most cases pass the preprocessing's alignment
(every feature within 30 s of BIS's first valid value, all before 300 s). A few percent of
cases carry a realistic fault that preprocessing drops: a pump connected minutes late, a
BIS sensor put on after induction, an arterial line placed after induction, a long BIS
dropout.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy.signal import lfilter

from vdmadrl.data.vitalfile import VITALDB_DTSTART, write_vital
from vdmadrl.signals import TRACK_UNITS

__all__ = [
    "DEVICE",
    "SIGNAL_KEYS",
    "TRACK_COLORS",
    "TRACK_DISPLAY",
    "DeviceConfig",
    "Tracks",
    "arterial_line_probabilities",
    "device_tracks",
    "sample_device_plan",
    "write_case_vital",
]

Tracks = dict[str, tuple[np.ndarray, np.ndarray]]
"""``"Device/TRACK"`` -> ``(t_s, values)``, times in s from casestart."""

TRACK_DISPLAY: dict[str, tuple[float, float]] = {
    "BIS/BIS": (0.0, 100.0), "BIS/SQI": (0.0, 100.0),
    "Solar8000/HR": (30.0, 150.0), "Solar8000/BT": (20.0, 40.0), "Solar8000/RR_CO2": (0.0, 50.0),
    "Solar8000/ART_MBP": (0.0, 200.0), "Solar8000/NIBP_MBP": (0.0, 200.0),
    **{f"Orchestra/{d}_{k}": (0.0, 15.0) for d in ("PPF20", "RFTN20") for k in ("CP", "CE", "CT")},
    **{f"Orchestra/{d}_{k}": (0.0, 200.0) for d in ("PPF20", "RFTN20") for k in ("RATE", "VOL")},
}
"""Display ranges (``vitaldb.TRACK_INFO``'s mindisp/maxdisp)."""

TRACK_COLORS: dict[str, int] = {
    "BIS/BIS": 4292714717, "BIS/SQI": 4292714717, "Solar8000/HR": 4278255360,
    "Solar8000/BT": 4291998860, "Solar8000/RR_CO2": 4294967040, "Solar8000/ART_MBP": 4294901760,
    **{f"Orchestra/{d}_{k}": 4288335154 for d in ("PPF20", "RFTN20") for k in ("CP", "CE", "CT")},
}
"""Track colours (``vitaldb.TRACK_INFO``); the others get the package's default."""

_DRUG_TRACKS = {"ppf": "Orchestra/PPF20", "rftn": "Orchestra/RFTN20"}
SIGNAL_KEYS: tuple[str, ...] = (
    "bis", "mbp", "hr", "bt", "rr",
    *(f"{d}_{k}" for d in ("ppf", "rftn") for k in ("cp", "ce", "ct", "rate", "vol")),
)
"""Per-second arrays :func:`device_tracks` reads: monitored BIS (0-100), MBP (mmHg), HR
(/min), BT (degC), ventilator RR (/min); per drug the pump's displayed CP and CE (ug/mL or
ng/mL), target CT, rate (mL/h of the 20 mg/mL or 20 ug/mL syringe) and cumulative infused
volume since the start of the case (mL, across syringes)."""


@dataclass(frozen=True)
class DeviceConfig:
    """How the monitors and pumps record (times in s, rates per hour of recording).

    The probabilities of a fault (``p_*``) are per case; each makes preprocessing drop the
    case, as the same fault does in VitalDB.
    """

    solar_start_max_s: float = 10.0
    """Solar8000 starts recording U(0, this) s after casestart."""
    bis_start_max_s: float = 15.0
    """The BIS monitor starts recording (zeros) U(0, this) s after casestart."""
    bis_sensor_median_s: float = 15.0
    bis_sensor_log_sd: float = 0.6
    """The sensor gives a valid index LogNormal(median, log-SD) s after the monitor starts
    (capped 30 s before induction)."""
    orchestra_start_max_s: float = 25.0
    """The pumps start recording U(0, this) s after casestart."""
    capnography_delay_s: tuple[float, float] = (20.0, 90.0)
    """RR_CO2 reads 0 until U(lo, hi) s after intubation."""
    end_early_max_s: float = 60.0
    """Each device stops U(0, this) s before caseend."""
    p_pump_late: float = 0.015
    """A pump connected 45-600 s after BIS is valid."""
    p_bis_late: float = 0.01
    """The BIS sensor put on 1-15 min after induction."""
    p_aline_late: float = 0.02
    """Of cases with an arterial line: the line placed 2-15 min after intubation."""
    p_bis_long_dropout: float = 0.01
    """One BIS dropout of 3-15 min."""
    bis_dropouts_per_h: float = 2.0
    bis_dropout_median_s: float = 8.0
    bis_dropout_log_sd: float = 0.8
    bis_dropout_max_s: float = 90.0
    sqi_mean: float = 92.0
    sqi_sd: float = 4.0
    solar_p_short: float = 0.01
    """Probability that a Solar interval is 1 s instead of 2 s."""
    solar_p_long: float = 0.01
    """Probability that a Solar interval is 3 s instead of 2 s."""
    solar_jitter_s: float = 0.02
    solar_p_repeat: float = 0.003
    """A record repeated at the same timestamp (with a new reading)."""
    solar_p_backward: float = 0.0003
    """A record stamped 2-6 s earlier than its neighbours."""
    hr_noise: float = 0.5
    bt_noise: float = 0.02
    art_noise: float = 1.0
    nibp_noise: float = 4.0
    art_flushes_per_h: float = 0.5
    art_draws_per_h: float = 0.3
    nibp_cycles_s: tuple[float, ...] = (150.0, 180.0, 300.0)
    nibp_cycle_p: tuple[float, ...] = (0.3, 0.2, 0.5)
    orchestra_p_missing: float = 0.03
    syringe_ml: float = 50.0
    """Syringe capacity; the pump's VOL resets when U(syringe_ml - 2, syringe_ml) mL went in."""


DEVICE = DeviceConfig()


def arterial_line_probabilities(dep: Mapping[str, Any], p_long: float) -> tuple[float, float]:
    """P(arterial line | anaesthesia < 120 min) and P(line | >= 120 min).

    VitalDB: 33 % (General) / 98 % (Thoracic) of TIVA cases have ``aline1``, and of those
    93 % / 80 % last >= 120 min; with ``p_long`` = P(>= 120 min) of the sampled timelines
    this fixes both conditional probabilities (clipped to [0, 1]).
    """
    n = float(dep["n"])
    p_line = dep["n_aline_recorded"] / n
    p_line_long = dep["n_aline_and_anedur_ge_120min"] / n
    p1 = min(1.0, p_line_long / max(p_long, 1e-9))
    p0 = min(1.0, max(0.0, (p_line - p_line_long) / max(1.0 - p_long, 1e-9)))
    return p0, p1


def sample_device_plan(
    timelines: pd.DataFrame,
    aline: np.ndarray,
    rng: np.random.Generator,
    config: DeviceConfig = DEVICE,
) -> pd.DataFrame:
    """Per-case device timing (s from casestart), ``(n, ...)`` frame aligned with ``timelines``.

    Columns: ``bis_start``, ``bis_phase`` (sub-second phase of the 1-s records),
    ``bis_valid`` (sensor on), ``bis_end``, ``solar_start``, ``solar_end``, ``capno_start``,
    ``orch_start``, ``orch_phase``, ``orch_end``, ``aline`` (bool), ``aline_start`` (NaN
    without a line), ``nibp_cycle_s``, ``nibp_first``, ``bis_long_dropout`` (bool) and
    ``fault`` (the injected fault, "" for none).
    """
    n = len(timelines)
    c = config
    tl = timelines
    caseend = tl["caseend"].to_numpy(float)
    induction = tl["induction"].to_numpy(float)
    intubation = tl["intubation"].to_numpy(float)
    aline = np.asarray(aline, dtype=bool)
    if aline.shape != (n,):
        raise ValueError(f"aline must have shape ({n},), got {aline.shape}")

    solar_start = rng.uniform(0.0, c.solar_start_max_s, n)
    bis_start = rng.uniform(0.0, c.bis_start_max_s, n)
    sensor = c.bis_sensor_median_s * np.exp(c.bis_sensor_log_sd * rng.standard_normal(n))
    bis_valid = np.minimum(bis_start + sensor, np.maximum(induction - 30.0, bis_start + 1.0))
    orch_start = rng.uniform(0.0, c.orchestra_start_max_s, n)
    aline_start = np.where(aline, solar_start, np.nan)

    fault = np.full(n, "", dtype=object)
    u = rng.random((n, 4))
    late_pump = u[:, 0] < c.p_pump_late
    late_bis = (u[:, 1] < c.p_bis_late) & ~late_pump
    late_line = aline & (u[:, 2] < c.p_aline_late) & ~late_pump & ~late_bis
    long_dropout = (u[:, 3] < c.p_bis_long_dropout) & ~late_pump & ~late_bis & ~late_line
    d = rng.uniform(size=(n, 3))
    orch_start = np.where(late_pump, bis_valid + 45.0 + 555.0 * d[:, 0], orch_start)
    bis_valid = np.where(late_bis, induction + 60.0 + 840.0 * d[:, 1], bis_valid)
    aline_start = np.where(late_line, intubation + 120.0 + 780.0 * d[:, 2], aline_start)
    fault[late_pump] = "pump connected late"
    fault[late_bis] = "BIS sensor on after induction"
    fault[late_line] = "arterial line placed after induction"
    fault[long_dropout] = "long BIS dropout"

    cycle_idx = rng.choice(len(c.nibp_cycles_s), size=n, p=np.asarray(c.nibp_cycle_p) / sum(c.nibp_cycle_p))
    ends = caseend[:, None] - rng.uniform(0.0, c.end_early_max_s, (n, 3))
    lo, hi = c.capnography_delay_s
    return pd.DataFrame({
        "bis_start": np.round(bis_start, 3),
        "bis_phase": np.round(rng.uniform(0.0, 1.0, n), 3),
        "bis_valid": np.round(bis_valid, 3),
        "bis_end": np.round(ends[:, 0], 3),
        "solar_start": np.round(solar_start, 3),
        "solar_end": np.round(ends[:, 1], 3),
        "capno_start": np.round(intubation + rng.uniform(lo, hi, n), 3),
        "orch_start": np.round(orch_start, 3),
        "orch_phase": np.round(rng.uniform(0.0, 1.0, n), 3),
        "orch_end": np.round(ends[:, 2], 3),
        "aline": aline,
        "aline_start": np.round(aline_start, 3),
        "nibp_cycle_s": np.asarray(c.nibp_cycles_s, dtype=float)[cycle_idx],
        "nibp_first": np.round(solar_start + rng.uniform(5.0, 25.0, n), 3),
        "bis_long_dropout": long_dropout,
        "fault": fault.astype(str),
    })


def _event_mask(t: np.ndarray, starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Boolean mask of the times ``t`` (any order) inside any ``[start, start + length)``."""
    order = np.argsort(t, kind="stable")
    ts = t[order]
    mark = np.zeros(t.size + 1, dtype=np.int64)
    np.add.at(mark, np.searchsorted(ts, starts), 1)
    np.add.at(mark, np.searchsorted(ts, starts + lengths), -1)
    out = np.empty(t.size, dtype=bool)
    out[order] = np.cumsum(mark[:-1]) > 0
    return out


def _poisson_events(rng: np.random.Generator, lo: float, hi: float, per_h: float) -> np.ndarray:
    k = rng.poisson(max(hi - lo, 0.0) / 3600.0 * per_h)
    return np.sort(rng.uniform(lo, hi, k)) if k else np.zeros(0)


def _syringe_volume(cum_ml: np.ndarray, rng: np.random.Generator, syringe_ml: float) -> np.ndarray:
    """The pump's VOL: mL from the current syringe; a new syringe when ~``syringe_ml`` went in."""
    total = float(cum_ml.max(initial=0.0))
    n_syr = int(total // (syringe_ml - 2.0)) + 2
    bounds = np.cumsum(rng.uniform(syringe_ml - 2.0, syringe_ml, n_syr))
    k = np.searchsorted(bounds, cum_ml, side="right")
    start = np.r_[0.0, bounds][k]
    return cum_ml - start



def _at(x: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The per-second signal ``x`` (value ``k`` over ``[k, k + 1)`` s) at times ``t``."""
    return np.asarray(x, dtype=np.float64)[np.clip(t.astype(np.int64), 0, len(x) - 1)]


def _check_signals(signals: Mapping[str, np.ndarray]) -> None:
    missing = [k for k in SIGNAL_KEYS if k not in signals]
    if missing:
        raise ValueError(f"signals lacks {missing}")
    T = len(signals["bis"])
    bad = [k for k in SIGNAL_KEYS if np.shape(signals[k]) != (T,)]
    if bad:
        raise ValueError(f"signals {bad} do not have the shape ({T},) of 'bis'")
    if T < 2:
        raise ValueError("signals must cover at least 2 s")


def device_tracks(
    signals: Mapping[str, np.ndarray],
    plan: Mapping[str, Any],
    rng: np.random.Generator,
    config: DeviceConfig = DEVICE,
) -> Tracks:
    """What the monitors and pumps record for one case.

    Args:
        signals: :data:`SIGNAL_KEYS` -> per-second arrays ``(T,)``, value ``k`` holding over
            ``[k, k + 1)`` s from casestart.
        plan: one row of :func:`sample_device_plan` (a mapping of its columns).
        rng: the case's generator (measurement noise, artefacts, timestamps).
        config: the device settings.

    Returns:
        ``"Device/TRACK"`` -> ``(t_s, values)`` ready for :func:`write_case_vital`, in
        :data:`vdmadrl.signals.TRACK_UNITS` units, at device resolution (BIS, HR, MBP, RR
        integers; BT 0.1; CP/CE 0.01; CT 0.1; RATE 0.1; VOL 0.01).
    """
    _check_signals(signals)
    out = _bis_monitor(signals["bis"], plan, rng, config)
    t_sol = _solar_times(plan, rng, config)
    out.update(_solar_vitals(signals, t_sol, plan, rng, config))
    line_at = float(plan["aline_start"]) if bool(plan["aline"]) else math.inf
    if math.isfinite(line_at):
        out["Solar8000/ART_MBP"] = _arterial_line(signals["mbp"], t_sol, line_at,
                                                  float(plan["solar_end"]), rng, config)
    nibp = _cuff(signals["mbp"], t_sol, plan, line_at, rng, config)
    if nibp is not None:
        out["Solar8000/NIBP_MBP"] = nibp
    out.update(_orchestra(signals, plan, rng, config))
    return out


def _bis_monitor(bis_1s: np.ndarray, plan: Mapping[str, Any], rng: np.random.Generator,
                 c: DeviceConfig) -> Tracks:
    """``BIS/BIS`` and ``BIS/SQI``: 1 s, zeros before the sensor is on and in dropouts."""
    t0 = float(plan["bis_start"]) + float(plan["bis_phase"])
    t_bis = t0 + np.arange(max(math.floor(float(plan["bis_end"]) - t0) + 1, 0), dtype=np.float64)
    valid_from = float(plan["bis_valid"])
    starts = _poisson_events(rng, valid_from, float(plan["bis_end"]), c.bis_dropouts_per_h)
    lengths = np.minimum(c.bis_dropout_median_s * np.exp(c.bis_dropout_log_sd
                                                         * rng.standard_normal(starts.size)),
                         c.bis_dropout_max_s)
    if bool(plan["bis_long_dropout"]):
        starts = np.r_[starts, rng.uniform(valid_from + 600.0, max(valid_from + 601.0, t_bis[-1] - 1200.0))]
        lengths = np.r_[lengths, rng.uniform(180.0, 900.0)]
    off = (t_bis < valid_from) | _event_mask(t_bis, starts, lengths)
    bis = np.clip(np.round(_at(bis_1s, t_bis)), 1.0, 100.0)
    bis[off] = 0.0
    a = 0.98
    ar = lfilter([c.sqi_sd * math.sqrt(1 - a * a)], [1.0, -a], rng.standard_normal(t_bis.size))
    sqi = np.clip(np.round(c.sqi_mean + ar), 0.0, 100.0)
    sqi[off] = np.round(rng.uniform(0.0, 30.0, int(off.sum())))
    sqi[t_bis < valid_from] = 0.0
    return {"BIS/BIS": (t_bis, bis), "BIS/SQI": (t_bis, sqi)}


def _solar_times(plan: Mapping[str, Any], rng: np.random.Generator, c: DeviceConfig) -> np.ndarray:
    """Solar8000 record times: ~2 s with jitter, repeats and rare steps back."""
    s0, s1 = float(plan["solar_start"]), float(plan["solar_end"])
    n_est = int((s1 - s0) / 2.0) + 8
    step = np.full(n_est, 2.0)
    u = rng.random(n_est)
    step[u < c.solar_p_short] = 1.0
    step[(u >= c.solar_p_short) & (u < c.solar_p_short + c.solar_p_long)] = 3.0
    t_sol = s0 + np.cumsum(np.r_[0.0, step[:-1]])
    t_sol = t_sol[t_sol <= s1]
    t_sol = np.round(t_sol + rng.normal(0.0, c.solar_jitter_s, t_sol.size), 3)
    rep = np.flatnonzero(rng.random(t_sol.size) < c.solar_p_repeat)
    t_sol = np.insert(t_sol, rep + 1, t_sol[rep])  # a second record at the same time
    back = rng.random(t_sol.size) < c.solar_p_backward
    t_sol[back] = t_sol[back] - rng.uniform(2.0, 6.0, int(back.sum()))
    return np.maximum(t_sol, 0.0)


def _solar_vitals(signals: Mapping[str, np.ndarray], t_sol: np.ndarray, plan: Mapping[str, Any],
                  rng: np.random.Generator, c: DeviceConfig) -> Tracks:
    """``Solar8000/HR``, ``/BT`` and ``/RR_CO2`` (0 until capnography sees ventilation)."""
    ns = t_sol.size
    hr = np.round(_at(signals["hr"], t_sol) + rng.normal(0.0, c.hr_noise, ns))
    bt = np.round(_at(signals["bt"], t_sol) + rng.normal(0.0, c.bt_noise, ns), 1)
    rr = np.round(_at(signals["rr"], t_sol))
    rr[t_sol < float(plan["capno_start"])] = 0.0
    return {"Solar8000/HR": (t_sol, hr), "Solar8000/BT": (t_sol, bt), "Solar8000/RR_CO2": (t_sol, rr)}


def _arterial_line(mbp_1s: np.ndarray, t_sol: np.ndarray, line_at: float, end_s: float,
                   rng: np.random.Generator, c: DeviceConfig) -> tuple[np.ndarray, np.ndarray]:
    """``Solar8000/ART_MBP`` from the line's placement, with flushes and blood draws."""
    t_art = t_sol[t_sol >= line_at]
    art = _at(mbp_1s, t_art) + rng.normal(0.0, c.art_noise, t_art.size)
    flush = _poisson_events(rng, line_at, end_s, c.art_flushes_per_h)
    m = _event_mask(t_art, flush, rng.uniform(6.0, 20.0, flush.size))
    art[m] = rng.uniform(250.0, 300.0, int(m.sum()))
    draw = _poisson_events(rng, line_at, end_s, c.art_draws_per_h)
    m = _event_mask(t_art, draw, rng.uniform(20.0, 40.0, draw.size))
    art[m] = rng.uniform(0.0, 10.0, int(m.sum()))
    return t_art, np.round(art)


def _cuff(mbp_1s: np.ndarray, t_sol: np.ndarray, plan: Mapping[str, Any], line_at: float,
          rng: np.random.Generator, c: DeviceConfig) -> tuple[np.ndarray, np.ndarray] | None:
    """``Solar8000/NIBP_MBP``: one value per cuff cycle, stamped at the next Solar record,
    until one cycle after the arterial line is in (``None`` when no cycle falls in)."""
    cycle = float(plan["nibp_cycle_s"])
    first = float(plan["nibp_first"])
    last = min(float(plan["solar_end"]), line_at + cycle)
    if last < first:
        return None
    m_t = first + cycle * np.arange(int((last - first) // cycle) + 1)
    m_t = m_t + rng.uniform(-3.0, 3.0, m_t.size)
    t_sorted = np.sort(t_sol)
    idx = np.minimum(np.searchsorted(t_sorted, m_t), t_sorted.size - 1)
    t_nibp = np.unique(t_sorted[idx])
    return t_nibp, np.round(_at(mbp_1s, t_nibp) + rng.normal(0.0, c.nibp_noise, t_nibp.size))


def _orchestra(signals: Mapping[str, np.ndarray], plan: Mapping[str, Any],
               rng: np.random.Generator, c: DeviceConfig) -> Tracks:
    """The Orchestra pumps: 1 s, a few records missing, VOL per syringe."""
    o0 = float(plan["orch_start"]) + float(plan["orch_phase"])
    t_orc = o0 + np.arange(max(math.floor(float(plan["orch_end"]) - o0) + 1, 0), dtype=np.float64)
    t_orc = t_orc[rng.random(t_orc.size) >= c.orchestra_p_missing]
    out: Tracks = {}
    for drug, prefix in _DRUG_TRACKS.items():
        vol = _syringe_volume(_at(signals[f"{drug}_vol"], t_orc), rng, c.syringe_ml)
        out[f"{prefix}_CP"] = (t_orc, np.round(_at(signals[f"{drug}_cp"], t_orc), 2))
        out[f"{prefix}_CE"] = (t_orc, np.round(_at(signals[f"{drug}_ce"], t_orc), 2))
        out[f"{prefix}_CT"] = (t_orc, np.round(_at(signals[f"{drug}_ct"], t_orc), 1))
        out[f"{prefix}_RATE"] = (t_orc, np.round(_at(signals[f"{drug}_rate"], t_orc), 1))
        out[f"{prefix}_VOL"] = (t_orc, np.round(vol, 2))
    return out


def write_case_vital(path: str | os.PathLike[str], tracks: Mapping[str, tuple[np.ndarray, np.ndarray]],
                     duration_s: float) -> Path:
    """Write one case's :func:`device_tracks` to a ``.vital`` file.

    Casestart is VitalDB's ``dtstart`` (2100-01-01 UTC), the file ends ``duration_s`` later;
    units from :data:`vdmadrl.signals.TRACK_UNITS`, display ranges and colours as
    ``vitaldb.TRACK_INFO`` (:data:`TRACK_DISPLAY`, :data:`TRACK_COLORS`). Returns the path.
    """
    return write_vital(path, tracks, dtend=VITALDB_DTSTART + float(duration_s),
                       units={k: TRACK_UNITS[k] for k in tracks},
                       display={k: TRACK_DISPLAY[k] for k in tracks},
                       colors={k: TRACK_COLORS[k] for k in tracks if k in TRACK_COLORS})
