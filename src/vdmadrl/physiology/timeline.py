"""Per-department case timelines of the synthetic VitalDB cohort.

A timeline holds the clinical table's times, in seconds from ``casestart`` = 0 (the start of
the recording), plus the two events the simulated anaesthetic needs:

* ``casestart`` (always 0), ``caseend`` (end of the recording);
* ``anestart`` (anaesthesia start as charted; usually negative: the recording starts after
  it), ``opstart`` (incision), ``opend`` (end of surgery), ``aneend`` (end of anaesthesia);
* ``induction`` (the TCI pumps start), ``intubation`` (airway secured).

They satisfy ``anestart < induction < intubation < opstart < opend < aneend <= caseend``
and ``induction >= 0`` (the induction is on the recording). All are whole seconds, as in
VitalDB's clinical table.

How they are sampled (per department, from ``cohort_summary.json``, the VitalDB adult TIVA
cases). The summary gives marginal quantiles only (q05, q25, q50, q75, q95 and the observed
min/max; :class:`QuantileDistribution`), so the joint structure is a model, stated here:

* ``anestart``, ``opstart`` and the operation duration ``opdur_s = opend - opstart`` follow
  their marginals, tied by a Gaussian copula. ``corr(anestart, opstart) = IQR(anestart) /
  IQR(opstart)`` (0.68 General, 0.73 Thoracic), the value it would have if the charted
  interval ``opstart - anestart`` did not depend on ``anestart``. ``corr(opstart, opdur) =
  0.6`` (longer operations take longer to prepare): without it short cases come out with
  too long an anaesthesia.
* Emergence ``aneend - opend`` is ``300 s + m * exp(0.6 * z)`` with ``z`` standard normal,
  ``corr(z, opdur) = 0.3``. ``m`` is calibrated per department (a deterministic bisection
  on 20,000 fixed draws) so that the median of ``aneend - anestart`` equals the summary's
  ``anedur_s`` median; it comes out near 200 s (General) and 900 s (Thoracic).
* ``induction = max(anestart, 0) + U(60, 240) s`` (the monitors are on before the drugs
  start), ``intubation = induction + U(150, 330) s``, and ``opstart`` is raised to at least
  ``intubation + 600 s`` (positioning, skin preparation, draping; a few percent of cases).
* ``caseend = aneend + Exp(mean 180 s)`` (the summary's ``caseend`` and ``aneend`` medians
  differ by -30 to +190 s).

With these, the sampled 5-95 % quantiles of every summary column are within about 10 % of
VitalDB's (the tests check it); ``anedur_s`` of Thoracic cases is a little wider than real.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy.special import ndtr

__all__ = [
    "COHORT_SUMMARY_ENV",
    "TIMELINE_COLUMNS",
    "QuantileDistribution",
    "anaesthesia_duration_sf",
    "department_summary",
    "load_cohort_summary",
    "sample_timelines",
]

TIMELINE_COLUMNS: tuple[str, ...] = (
    "casestart", "caseend", "anestart", "aneend", "opstart", "opend", "induction", "intubation",
)
"""Columns of :func:`sample_timelines`' frame (seconds from casestart)."""

COHORT_SUMMARY_ENV = "VDMADRL_COHORT_SUMMARY"
"""Environment variable naming a ``cohort_summary.json`` to use instead of the packaged one."""

_DEPARTMENT_NAMES = {"general": "General surgery", "thoracic": "Thoracic surgery"}
_QUANTILE_P = (0.05, 0.25, 0.50, 0.75, 0.95)
_QUANTILE_KEYS = ("q05", "q25", "q50", "q75", "q95")

# Constants of the timeline model (module docstring), in seconds.
INDUCTION_AFTER_START_S = (60.0, 240.0)
INTUBATION_AFTER_INDUCTION_S = (150.0, 330.0)
MIN_INTUBATION_TO_INCISION_S = 600.0
CORR_OPSTART_OPDUR = 0.6
CORR_OPDUR_EMERGENCE = 0.3
MIN_EMERGENCE_S = 300.0
EMERGENCE_LOG_SD = 0.6
_CALIBRATION_DRAWS = 20_000
CASEEND_AFTER_ANEEND_MEAN_S = 180.0


def load_cohort_summary(path: str | os.PathLike[str] | None = None) -> dict[str, Any]:
    """Read ``cohort_summary.json`` (aggregate statistics of VitalDB's adult TIVA cases).

    Source of the file: VitalDB (Lee HC et al., Sci Data 2022;9:279,
    doi:10.1038/s41597-022-01411-5), CC BY-NC-SA 4.0; see
    ``vdmadrl/resources/COHORT_SUMMARY_README.md``.

    Args:
        path: the JSON file. ``None`` looks at ``$VDMADRL_COHORT_SUMMARY``, then at the
            copy shipped in the package (``vdmadrl/resources/cohort_summary.json``).

    Raises:
        FileNotFoundError: no summary was found.
    """
    if path is None and os.environ.get(COHORT_SUMMARY_ENV):
        path = os.environ[COHORT_SUMMARY_ENV]
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise FileNotFoundError(f"cohort summary {p} does not exist")
        return json.loads(p.read_text(encoding="utf-8"))
    res = resources.files("vdmadrl").joinpath("resources", "cohort_summary.json")
    if not res.is_file():
        raise FileNotFoundError(
            "vdmadrl/resources/cohort_summary.json is not installed; pass the path of "
            f"cohort_summary.json or set ${COHORT_SUMMARY_ENV}"
        )
    return json.loads(res.read_text(encoding="utf-8"))


def department_summary(summary: Mapping[str, Any], department: str) -> Mapping[str, Any]:
    """The summary block of ``department`` ("general"/"thoracic" or the VitalDB name)."""
    name = _DEPARTMENT_NAMES.get(department, department)
    if name not in summary:
        raise ValueError(
            f"department {department!r} is not in the cohort summary; known: "
            f"{sorted(_DEPARTMENT_NAMES)} / {sorted(summary)}"
        )
    return summary[name]


@dataclass(frozen=True)
class QuantileDistribution:
    """A distribution given by its 5/25/50/75/95 % quantiles and its observed range.

    The inverse CDF interpolates linearly between the quantiles (on the log scale when
    ``log`` is true, for positive right-skewed durations). Each 5 % tail is spread linearly
    out to ``0.7`` times the adjacent inter-quantile width beyond q05/q95 (for a normal that
    is about its 1 % / 99 % quantile), clipped to the observed min/max.

    Attributes:
        knots_p: cumulative probabilities, ``(7,)`` from 0 to 1.
        knots_x: the matching values (on the log scale when ``log``), ``(7,)``.
        log: whether ``knots_x`` are logarithms.
    """

    knots_p: tuple[float, ...]
    knots_x: tuple[float, ...]
    log: bool = False

    @classmethod
    def from_summary(cls, stats: Mapping[str, float], *, log: bool = False) -> QuantileDistribution:
        """Build from a summary entry with keys q05, q25, q50, q75, q95, min, max."""
        missing = [k for k in (*_QUANTILE_KEYS, "min", "max") if k not in stats]
        if missing:
            raise ValueError(f"summary entry lacks {missing}")
        q = np.array([float(stats[k]) for k in _QUANTILE_KEYS])
        lo, hi = float(stats["min"]), float(stats["max"])
        if log:
            if lo <= 0:
                raise ValueError(f"log-scale quantiles need positive values, min is {lo}")
            q, lo, hi = np.log(q), np.log(lo), np.log(hi)
        if np.any(np.diff(q) < 0):
            raise ValueError(f"quantiles must be non-decreasing, got {q.tolist()}")
        x0 = max(lo, q[0] - 0.7 * (q[1] - q[0]))
        x1 = min(hi, q[4] + 0.7 * (q[4] - q[3]))
        return cls((0.0, *_QUANTILE_P, 1.0), (x0, *q.tolist(), x1), log)

    def ppf(self, u: np.ndarray) -> np.ndarray:
        """Inverse CDF at probabilities ``u`` in [0, 1] (any shape)."""
        x = np.interp(u, self.knots_p, self.knots_x)
        return np.exp(x) if self.log else x

    def cdf(self, x: np.ndarray | float) -> np.ndarray:
        """Cumulative probability at ``x`` (any shape)."""
        x = np.asarray(x, dtype=np.float64)
        if self.log:
            x = np.log(np.maximum(x, np.finfo(float).tiny))
        return np.interp(x, self.knots_x, self.knots_p)

    def sample(self, rng: np.random.Generator, size: int) -> np.ndarray:
        """``size`` independent draws, ``(size,)``."""
        return self.ppf(rng.random(size))


def sample_timelines(
    summary: Mapping[str, Any],
    department: str,
    n: int,
    rng: np.random.Generator,
    *,
    caseend_range_s: tuple[float, float] | None = None,
) -> pd.DataFrame:
    """Sample ``n`` consistent case timelines for ``department`` (see the module docstring).

    Args:
        summary: the parsed ``cohort_summary.json`` (:func:`load_cohort_summary`).
        department: "general" or "thoracic" (or the VitalDB department name).
        n: number of cases.
        rng: the generator all randomness comes from.
        caseend_range_s: keep only timelines whose recording length ``caseend`` lies in
            ``[lo, hi]`` seconds (rejection sampling: the VitalDB distribution conditioned
            on that length; for small, quick cohorts). ``None`` keeps all.

    Returns:
        A frame of ``n`` rows and :data:`TIMELINE_COLUMNS` (float64 whole seconds from
        casestart).
    """
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    dep = department_summary(summary, department)
    model = _TimelineModel.from_summary(dep)
    if caseend_range_s is None:
        return _draw(model, rng, n)
    lo, hi = (float(x) for x in caseend_range_s)
    if not 0 < lo < hi:
        raise ValueError(f"caseend_range_s must be (lo, hi) with 0 < lo < hi, got {caseend_range_s}")
    parts: list[pd.DataFrame] = []
    have = 0
    for _ in range(1000):
        if have >= n:
            break
        tl = _draw(model, rng, max(64, 2 * (n - have)))
        tl = tl[(tl["caseend"] >= lo) & (tl["caseend"] <= hi)]
        parts.append(tl)
        have += len(tl)
    else:
        raise ValueError(f"caseend_range_s={caseend_range_s} is too unlikely for {department!r} cases")
    if not parts:
        return _draw(model, rng, 0)
    return pd.concat(parts, ignore_index=True).iloc[:n].reset_index(drop=True)


def anaesthesia_duration_sf(summary: Mapping[str, Any], department: str, seconds: float) -> float:
    """P(``aneend - anestart >= seconds``) for ``department``'s sampled timelines.

    Computed on the model's 20,000 fixed calibration draws, so it is deterministic and
    agrees with :func:`sample_timelines` (not only with the summary's quantiles).
    """
    model = _TimelineModel.from_summary(department_summary(summary, department))
    return float(np.mean(model.calibration_anedur_s >= seconds))


def _draw(model: _TimelineModel, rng: np.random.Generator, n: int) -> pd.DataFrame:
    z = rng.standard_normal((n, 4)) @ model.chol.T
    return model.timelines(z, rng.uniform(size=(n, 2)), rng.exponential(size=n))


def _iqr(stats: Mapping[str, float]) -> float:
    return float(stats["q75"]) - float(stats["q25"])


@dataclass(frozen=True)
class _TimelineModel:
    anestart: QuantileDistribution
    opstart: QuantileDistribution
    opdur: QuantileDistribution
    chol: np.ndarray  # (4, 4) Cholesky factor of corr(anestart, opstart, opdur, emergence)
    emergence_median_s: float = 0.0
    calibration_anedur_s: np.ndarray | None = None  # anaesthesia durations of the fixed draws

    @classmethod
    def from_summary(cls, dep: Mapping[str, Any]) -> _TimelineModel:
        key = json.dumps({k: dep[k] for k in ("anestart", "opstart", "opdur_s", "anedur_s")},
                         sort_keys=True)
        return _model_for(key)

    def timelines(self, z: np.ndarray, u: np.ndarray, e: np.ndarray,
                  emergence_median_s: float | None = None) -> pd.DataFrame:
        """Timelines from correlated normals ``z`` (n, 4), uniforms ``u`` (n, 2), Exp(1) ``e`` (n,)."""
        m = self.emergence_median_s if emergence_median_s is None else emergence_median_s
        anestart = np.round(self.anestart.ppf(ndtr(z[:, 0])))
        opstart = self.opstart.ppf(ndtr(z[:, 1]))
        opdur = self.opdur.ppf(ndtr(z[:, 2]))
        emergence = MIN_EMERGENCE_S + m * np.exp(EMERGENCE_LOG_SD * z[:, 3])
        lo, hi = INDUCTION_AFTER_START_S
        induction = np.round(np.maximum(anestart, 0.0) + lo + (hi - lo) * u[:, 0])
        lo, hi = INTUBATION_AFTER_INDUCTION_S
        intubation = np.round(induction + lo + (hi - lo) * u[:, 1])
        opstart = np.round(np.maximum(opstart, intubation + MIN_INTUBATION_TO_INCISION_S))
        opend = np.round(opstart + opdur)
        aneend = np.round(opend + emergence)
        caseend = np.round(aneend + CASEEND_AFTER_ANEEND_MEAN_S * e)
        return pd.DataFrame({
            "casestart": np.zeros(len(z)), "caseend": caseend, "anestart": anestart,
            "aneend": aneend, "opstart": opstart, "opend": opend, "induction": induction,
            "intubation": intubation,
        })


@functools.lru_cache(maxsize=8)
def _model_for(key: str) -> _TimelineModel:
    dep = json.loads(key)
    rho = _iqr(dep["anestart"]) / _iqr(dep["opstart"])
    corr = np.eye(4)
    corr[0, 1] = corr[1, 0] = rho
    corr[1, 2] = corr[2, 1] = CORR_OPSTART_OPDUR
    corr[2, 3] = corr[3, 2] = CORR_OPDUR_EMERGENCE
    try:
        chol = np.linalg.cholesky(corr)
    except np.linalg.LinAlgError:
        raise ValueError(
            f"IQR(anestart) / IQR(opstart) = {rho:.3f} gives no valid copula correlation matrix"
        ) from None
    model = _TimelineModel(
        QuantileDistribution.from_summary(dep["anestart"]),
        QuantileDistribution.from_summary(dep["opstart"], log=True),
        QuantileDistribution.from_summary(dep["opdur_s"], log=True),
        chol,
    )
    # Calibrate the emergence median on fixed draws (common random numbers: the anaesthesia
    # duration is then monotone in the median and bisection is exact).
    cal = np.random.default_rng(20_250_401)
    z = cal.standard_normal((_CALIBRATION_DRAWS, 4)) @ chol.T
    u = cal.uniform(size=(_CALIBRATION_DRAWS, 2))
    e = cal.exponential(size=_CALIBRATION_DRAWS)
    target = float(dep["anedur_s"]["q50"])

    def median_anedur(m: float) -> float:
        tl = model.timelines(z, u, e, m)
        return float(np.median(tl["aneend"] - tl["anestart"]))

    lo, hi = 0.0, 4.0 * 3600.0
    if median_anedur(lo) >= target:
        hi = lo
    for _ in range(40):
        if hi - lo < 1.0:
            break
        mid = 0.5 * (lo + hi)
        if median_anedur(mid) > target:
            hi = mid
        else:
            lo = mid
    m = 0.5 * (lo + hi)
    tl = model.timelines(z, u, e, m)
    return dataclasses.replace(model, emergence_median_s=m,
                               calibration_anedur_s=(tl["aneend"] - tl["anestart"]).to_numpy())
