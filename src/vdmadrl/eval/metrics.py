"""Closed-loop anesthesia metrics: pure functions of per-case arrays, and the per-case table.

Every function takes the samples of ONE case (equally spaced, 30 s apart unless ``dt_s`` says
otherwise) and returns a number. Missing samples (NaN) are skipped; a case with no valid
sample gives NaN. The definitions, with their published sources:

* the paper's cumulative reward, CR (Li et al., arXiv:2504.04765): the sum over a case of
  the shared reward ``exp(-(BIS - 50)^2 / (2 * 20^2))`` of each step's outcome;
* the performance error PE and MDPE, MDAPE, wobble and divergence (Varvel, Donoho & Shafer,
  J Pharmacokinet Biopharm 20:63, 1992), with the control target (BIS 50) in place of
  Varvel's model prediction: ``PE = (BIS - 50) / 50 * 100`` in %;
* time with BIS within 40-60, below 40 (too deep) and above 60 (too light);
* drug use in the units of clinical trials: propofol mg/kg/h, remifentanil ug/kg/min;
* time with MAP < 65 mmHg (hypotension);
* the global score of Liu et al. (Anesthesiology 104:686, 2006).

:func:`case_metrics` turns a tidy rollout frame (:mod:`vdmadrl.eval.rollout`) into one row per
policy x env x case, and :func:`summarize` aggregates those rows (mean, SD, min, max over
cases and, with several seeds, a 95 % t-interval over the seeds' means).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy import stats

from vdmadrl.signals import STEP_S, SYRINGE_CONC

__all__ = [
    "CASE_KEYS",
    "METRICS",
    "MetricInfo",
    "case_metrics",
    "cumulative_reward",
    "divergence",
    "global_score",
    "global_score_median",
    "mdape",
    "mdpe",
    "method_label",
    "per_case",
    "performance_error",
    "propofol_mg_kg_h",
    "remifentanil_ug_kg_min",
    "summarize",
    "time_below",
    "time_in_band",
    "wobble",
]

BIS_TARGET = 50.0
"""The control target of the paper's reward and of PE."""


# ---------------------------------------------------------------------------------------------
# per-case functions
# ---------------------------------------------------------------------------------------------


def _finite(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64).ravel()
    return x[np.isfinite(x)]


def cumulative_reward(reward: np.ndarray) -> float:
    """The paper's cumulative reward CR of one case: ``sum_t r_t`` (NaN steps skipped).

    ``r_t = exp(-(BIS_{t+1} - 50)^2 / (2 * 20^2))`` is the shared reward of the step taken at
    t (:func:`vdmadrl.sim.reward.gaussian_bis_reward`); a case of T steps has T rewards, so CR
    is in [0, T] and grows with the case length (Li et al., arXiv:2504.04765, Table III).
    Undiscounted. A case without any finite reward gives NaN.
    """
    r = _finite(reward)
    return float(r.sum()) if r.size else float("nan")


def performance_error(bis: np.ndarray, target: float = BIS_TARGET) -> np.ndarray:
    """PE, in %: ``(BIS - target) / target * 100`` elementwise (Varvel 1992, target in place
    of the model prediction). Positive PE = BIS above target (too light)."""
    if not target > 0:
        raise ValueError(f"target must be > 0, got {target}")
    return (np.asarray(bis, dtype=np.float64) - target) / target * 100.0


def mdpe(bis: np.ndarray, target: float = BIS_TARGET) -> float:
    """Median performance error, %: ``median_j PE_j`` (Varvel 1992). Signed bias: > 0 means
    the case spent most of its time above the target."""
    pe = _finite(performance_error(bis, target))
    return float(np.median(pe)) if pe.size else float("nan")


def mdape(bis: np.ndarray, target: float = BIS_TARGET) -> float:
    """Median absolute performance error, %: ``median_j |PE_j|`` (Varvel 1992). Inaccuracy."""
    pe = _finite(performance_error(bis, target))
    return float(np.median(np.abs(pe))) if pe.size else float("nan")


def wobble(bis: np.ndarray, target: float = BIS_TARGET) -> float:
    """Wobble, %: ``median_j |PE_j - MDPE|`` (Varvel 1992). Intra-case variability of PE."""
    pe = _finite(performance_error(bis, target))
    if not pe.size:
        return float("nan")
    return float(np.median(np.abs(pe - np.median(pe))))


def divergence(bis: np.ndarray, t_s: np.ndarray, target: float = BIS_TARGET) -> float:
    """Divergence, **%/h**: the least-squares slope of ``|PE_j|`` on time (Varvel 1992).

    Varvel reports it in %/h (many closed-loop papers use %/min: divide by 60). Positive
    divergence = the error grows over the case. Needs at least two valid samples at distinct
    times, else NaN.

    Args:
        bis: (N,) BIS samples.
        t_s: (N,) their times, s.
    """
    bis = np.asarray(bis, dtype=np.float64).ravel()
    t_s = np.asarray(t_s, dtype=np.float64).ravel()
    if bis.shape != t_s.shape:
        raise ValueError(f"bis and t_s must have the same shape, got {bis.shape} and {t_s.shape}")
    ape = np.abs(performance_error(bis, target))
    ok = np.isfinite(ape) & np.isfinite(t_s)
    if ok.sum() < 2:
        return float("nan")
    t_h = t_s[ok] / 3600.0
    tc = t_h - t_h.mean()
    den = float(np.sum(tc**2))
    if den == 0.0:
        return float("nan")
    return float(np.sum(tc * (ape[ok] - ape[ok].mean())) / den)


def time_in_band(bis: np.ndarray, lo: float = 40.0, hi: float = 60.0, *,
                 dt_s: float = STEP_S) -> dict[str, float]:
    """Time with BIS within ``[lo, hi]``, below ``lo`` and above ``hi``.

    Each valid sample stands for ``dt_s`` seconds. Fractions are of the valid samples (they
    sum to 1); minutes are ``count * dt_s / 60``. Liu et al. 2006/2011 call time below 40
    "overshoot" (too deep) and above 60 "undershoot" (too light).

    Returns:
        ``{"in_frac", "below_frac", "above_frac", "in_min", "below_min", "above_min"}``
        (NaN fractions and 0 minutes when there is no valid sample).
    """
    if not lo < hi:
        raise ValueError(f"need lo < hi, got {lo}, {hi}")
    b = _finite(bis)
    n = b.size
    counts = {"in": int(np.sum((b >= lo) & (b <= hi))), "below": int(np.sum(b < lo)),
              "above": int(np.sum(b > hi))}
    out: dict[str, float] = {}
    for k, c in counts.items():
        out[f"{k}_frac"] = c / n if n else float("nan")
    for k, c in counts.items():
        out[f"{k}_min"] = c * dt_s / 60.0
    return out


def time_below(x: np.ndarray, threshold: float, *, dt_s: float = STEP_S) -> tuple[float, float]:
    """Fraction of valid samples with ``x < threshold`` (strict) and the time, min.

    With ``x`` = MAP and ``threshold`` = 65 mmHg this is the time in intraoperative
    hypotension (the usual MAP < 65 mmHg definition)."""
    v = _finite(x)
    c = int(np.sum(v < threshold))
    return (c / v.size if v.size else float("nan")), c * dt_s / 60.0


def _drug_rate(dose_ml: np.ndarray, weight_kg: float, conc_per_ml: float, dt_s: float,
               per_s: float) -> float:
    d = _finite(dose_ml)
    if not weight_kg > 0:
        raise ValueError(f"weight must be > 0 kg, got {weight_kg}")
    if not d.size:
        return float("nan")
    duration = d.size * dt_s / per_s
    return float(d.sum() * conc_per_ml / weight_kg / duration)


def propofol_mg_kg_h(dose_ml: np.ndarray, weight_kg: float, *, dt_s: float = STEP_S,
                     conc_mg_per_ml: float = SYRINGE_CONC["ppf"]) -> float:
    """Mean propofol rate over a case, mg/kg/h.

    ``sum_t dose_t [mL] * 20 mg/mL / weight [kg] / (T * dt_s / 3600 h)`` with ``T`` the number
    of valid per-step doses (each the mL infused over one ``dt_s`` step)."""
    return _drug_rate(dose_ml, weight_kg, conc_mg_per_ml, dt_s, 3600.0)


def remifentanil_ug_kg_min(dose_ml: np.ndarray, weight_kg: float, *, dt_s: float = STEP_S,
                           conc_ug_per_ml: float = SYRINGE_CONC["rftn"]) -> float:
    """Mean remifentanil rate over a case, ug/kg/min.

    ``sum_t dose_t [mL] * 20 ug/mL / weight [kg] / (T * dt_s / 60 min)``."""
    return _drug_rate(dose_ml, weight_kg, conc_ug_per_ml, dt_s, 60.0)


def global_score(mdape_pct: float, wobble_pct: float, in_band_frac: float) -> float:
    """Global score (Liu et al., Anesthesiology 104:686, 2006): ``(MDAPE + wobble) / f``.

    ``MDAPE`` and ``wobble`` are in %, ``f`` is the *fraction* (0-1) of time with BIS in
    40-60. This is the scale of the published values (e.g. Liu 2011: 26 closed loop vs 43
    manual; CONCERT-CL 2015: 22 vs 27); lower is better.

    Not defined (NaN) for a case with no time in 40-60 (``f = 0``): Liu's ratio has no value
    there, and ``inf`` would make every mean and SD over cases ``inf``/NaN. As ``f -> 0`` the
    score grows without bound (one 30-s sample in band out of 240 scores 240 x (MDAPE +
    wobble)), so summaries over cases use :func:`global_score_median`, not the mean.
    """
    if not np.isfinite(in_band_frac):
        return float("nan")
    if in_band_frac < 0 or in_band_frac > 1:
        raise ValueError(f"in_band_frac must be a fraction in [0, 1], got {in_band_frac}")
    if in_band_frac == 0:
        return float("nan")
    return float((mdape_pct + wobble_pct) / in_band_frac)


def global_score_median(scores: np.ndarray, in_band_frac: np.ndarray) -> tuple[float, int, int]:
    """The median global score of a group of cases: ``(median, n_cases, n_never_in_band)``.

    A case that is never in 40-60 has no score (:func:`global_score`) but is worse than any
    case with one (the score grows without bound as the time in band goes to 0), so it
    counts as ``+inf``: the median is finite while fewer than half of the cases are never
    in band, and ``inf`` (not defined) otherwise. Cases without a valid BIS sample
    (``in_band_frac`` NaN) are left out, as for every other metric.

    Args:
        scores: (n,) per-case global scores (NaN or ``inf`` where never in band).
        in_band_frac: (n,) per-case fraction of time with BIS in 40-60.

    Returns:
        The median (NaN for no case), the number of cases it covers, and how many of them
        are never in band.
    """
    gs = np.asarray(scores, dtype=np.float64)
    f = np.asarray(in_band_frac, dtype=np.float64)
    never = (f == 0) | np.isposinf(gs)
    v = np.where(never, np.inf, gs)
    v = v[~np.isnan(v)]
    med = float(np.median(v)) if v.size else float("nan")
    return med, int(v.size), int(never.sum())


# ---------------------------------------------------------------------------------------------
# metric registry
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MetricInfo:
    """How a per-case metric is shown and ranked.

    Attributes:
        label: short display name.
        unit: display unit ("" for none).
        better: ``"higher"``, ``"lower"``, ``"zero"`` (closest to 0 is best) or ``None``
            (no ranking, e.g. drug use).
    """

    label: str
    unit: str
    better: str | None


METRICS: dict[str, MetricInfo] = {
    "cr": MetricInfo("CR", "", "higher"),
    "mdpe_pct": MetricInfo("MDPE", "%", "zero"),
    "abs_mdpe_pct": MetricInfo("|MDPE|", "%", "lower"),
    "mdape_pct": MetricInfo("MDAPE", "%", "lower"),
    "wobble_pct": MetricInfo("Wobble", "%", "lower"),
    "divergence_pct_h": MetricInfo("Divergence", "%/h", "zero"),
    "bis_40_60_frac": MetricInfo("BIS 40-60", "fraction", "higher"),
    "bis_lt40_frac": MetricInfo("BIS < 40", "fraction", "lower"),
    "bis_gt60_frac": MetricInfo("BIS > 60", "fraction", "lower"),
    "bis_40_60_min": MetricInfo("BIS 40-60", "min", None),
    "bis_lt40_min": MetricInfo("BIS < 40", "min", None),
    "bis_gt60_min": MetricInfo("BIS > 60", "min", None),
    "global_score": MetricInfo("Global score", "", "lower"),
    "ppf_mg_kg_h": MetricInfo("Propofol", "mg/kg/h", None),
    "rftn_ug_kg_min": MetricInfo("Remifentanil", "ug/kg/min", None),
    "map_lt65_frac": MetricInfo("MAP < 65 mmHg", "fraction", "lower"),
    "map_lt65_min": MetricInfo("MAP < 65 mmHg", "min", None),
    "duration_min": MetricInfo("Duration", "min", None),
}
"""Every column :func:`case_metrics` computes, in order, with its display and ranking."""

CASE_KEYS: tuple[str, ...] = ("policy", "mixer", "mode", "seed", "env", "department", "caseid")
"""The identity of one case row (one policy x env x case)."""


def method_label(policy: str, mixer: str, mode: str) -> str:
    """The method a row belongs to, seeds pooled: ``"qmix/online"`` for a trained agent
    (non-empty mixer), ``"inputs:qmix/online"`` for one of an ablation variant (its policy
    name ``"inputs:qmix/online/seed0"``), else the policy name (``"human"``, ``"pid"``, ...).

    >>> method_label("inputs:qmix/online/seed2", "qmix", "online")
    'inputs:qmix/online'
    """
    if mixer:
        variant = policy.split(":", 1)[0] + ":" if ":" in policy else ""
        return variant + (f"{mixer}/{mode}" if mode else mixer)
    return policy


def _one_case(g: pd.DataFrame, target: float, dt_s: float) -> dict[str, float]:
    g = g.sort_values("step", kind="stable")
    bis = g["bis"].to_numpy(np.float64)
    t_s = g["t_s"].to_numpy(np.float64)
    w = g["weight"].to_numpy(np.float64)
    w = w[np.isfinite(w)]
    if not w.size:
        raise ValueError(f"case {g['caseid'].iloc[0]}: no weight")
    weight = float(w[0])
    band = time_in_band(bis, 40.0, 60.0, dt_s=dt_s)
    m_dpe, m_dape, wob = mdpe(bis, target), mdape(bis, target), wobble(bis, target)
    map_frac, map_min = time_below(g["mbp"].to_numpy(), 65.0, dt_s=dt_s)
    steps = g["step"].to_numpy()
    return {
        "cr": cumulative_reward(g["reward"].to_numpy()),
        "mdpe_pct": m_dpe,
        "abs_mdpe_pct": abs(m_dpe),
        "mdape_pct": m_dape,
        "wobble_pct": wob,
        "divergence_pct_h": divergence(bis, t_s, target),
        "bis_40_60_frac": band["in_frac"],
        "bis_lt40_frac": band["below_frac"],
        "bis_gt60_frac": band["above_frac"],
        "bis_40_60_min": band["in_min"],
        "bis_lt40_min": band["below_min"],
        "bis_gt60_min": band["above_min"],
        "global_score": global_score(m_dape, wob, band["in_frac"]),
        "ppf_mg_kg_h": propofol_mg_kg_h(g["ppf_dose"].to_numpy(), weight, dt_s=dt_s),
        "rftn_ug_kg_min": remifentanil_ug_kg_min(g["rftn_dose"].to_numpy(), weight, dt_s=dt_s),
        "map_lt65_frac": map_frac,
        "map_lt65_min": map_min,
        "duration_min": float(steps.max() - steps.min()) * dt_s / 60.0,
    }


def case_metrics(frame: pd.DataFrame, *, target: float = BIS_TARGET,
                 dt_s: float = STEP_S) -> pd.DataFrame:
    """One row per policy x env x case with every metric of :data:`METRICS`.

    Args:
        frame: a tidy rollout frame (:data:`vdmadrl.eval.rollout.FRAME_COLUMNS`, checked).
        target: the BIS target of PE.
        dt_s: the step length, s.

    Returns:
        Columns :data:`CASE_KEYS`, ``method`` (:func:`method_label`), ``n_steps`` (number of
        rows) and the metric columns of :data:`METRICS`, sorted by the keys.

    Conventions: BIS, MAP and time fractions use every row of the case (its T+1 states,
    the first record included); CR and drug use use the T per-step rewards and doses (the
    last row has none). Duration is ``T * dt_s``.
    """
    return per_case(frame, lambda g: {"n_steps": len(g), **_one_case(g, target, dt_s)},
                    ["n_steps", *METRICS])


def per_case(frame: pd.DataFrame, one_case: Callable[[pd.DataFrame], dict[str, float]],
             columns: Sequence[str]) -> pd.DataFrame:
    """``one_case(rows of one case) -> {column: value}`` for every policy x env x case of a
    tidy rollout frame (checked): columns :data:`CASE_KEYS`, ``method``
    (:func:`method_label`) and ``columns``, one row per case, sorted by the keys. The one
    loop behind :func:`case_metrics` and :func:`vdmadrl.eval.phases.phase_metrics`, so
    their rows line up."""
    from vdmadrl.eval.rollout import validate_frame

    validate_frame(frame)
    rows = []
    for key, g in frame.groupby(list(CASE_KEYS), sort=True, dropna=False):
        row = dict(zip(CASE_KEYS, key, strict=True))
        row["method"] = method_label(row["policy"], row["mixer"], row["mode"])
        row.update(one_case(g))
        rows.append(row)
    out = pd.DataFrame(rows, columns=[*CASE_KEYS, "method", *columns])
    out["seed"] = out["seed"].astype(np.int64)
    out["caseid"] = out["caseid"].astype(np.int64)
    return out


# ---------------------------------------------------------------------------------------------
# summaries
# ---------------------------------------------------------------------------------------------

SUMMARY_COLUMNS: tuple[str, ...] = ("n_cases", "mean", "std", "min", "max", "n_seeds",
                                    "seed_mean", "ci95_low", "ci95_high")


def summarize(case_metrics: pd.DataFrame, by: Sequence[str] = ("method", "env", "department"),
              metrics: Sequence[str] | None = None) -> pd.DataFrame:
    """Aggregate per-case metrics over cases (and seeds) within groups; long format.

    For each group of ``by`` and each metric:

    * ``n_cases``, ``mean``, ``std`` (sample SD, ddof=1), ``min``, ``max`` over all case rows
      of the group (with several seeds, each seed's cases are separate rows); NaN values
      (e.g. a global score, not defined without time in band) are skipped, ``inf`` is kept;
    * ``n_seeds``: distinct seeds >= 0 in the group. With two or more, ``seed_mean`` is the
      mean of the per-seed means and ``ci95_low``/``ci95_high`` its two-sided 95 %
      t-interval over seeds (``t_{0.975, n-1} * SD / sqrt(n)``, SD of the seed means);
      otherwise those three are NaN.

    Args:
        case_metrics: the output of :func:`case_metrics`.
        by: grouping columns.
        metrics: metric columns (default: every :data:`METRICS` column present).

    Returns:
        Columns ``[*by, "metric", *SUMMARY_COLUMNS]``, one row per group x metric.
    """
    by = list(by)
    missing = [c for c in [*by, "seed"] if c not in case_metrics.columns]
    if missing:
        raise ValueError(f"case_metrics lacks columns {missing}")
    if metrics is None:
        metrics = [m for m in METRICS if m in case_metrics.columns]
    bad = [m for m in metrics if m not in case_metrics.columns]
    if bad:
        raise ValueError(f"unknown metric columns {bad}")
    rows = []
    for key, g in case_metrics.groupby(by, sort=True, dropna=False):
        key = key if isinstance(key, tuple) else (key,)
        seeds = g["seed"].to_numpy()
        real = sorted(set(seeds[seeds >= 0].tolist()))
        for m in metrics:
            v = g[m].to_numpy(np.float64)
            ok = ~np.isnan(v)
            vv = v[ok]
            row = dict(zip(by, key, strict=True))
            row["metric"] = m
            row["n_cases"] = int(ok.sum())
            if vv.size:
                with np.errstate(invalid="ignore"):  # an inf value -> SD NaN
                    sd = float(np.std(vv, ddof=1)) if vv.size > 1 else float("nan")
                row.update(mean=float(np.mean(vv)), min=float(np.min(vv)), max=float(np.max(vv)),
                           std=sd)
            else:
                row.update(mean=np.nan, min=np.nan, max=np.nan, std=np.nan)
            row["n_seeds"] = len(real)
            row.update(seed_mean=np.nan, ci95_low=np.nan, ci95_high=np.nan)
            if len(real) >= 2:
                sm = np.array([np.nanmean(v[(seeds == s) & ok]) if np.any((seeds == s) & ok)
                               else np.nan for s in real])
                sm = sm[~np.isnan(sm)]
                if sm.size >= 2:
                    mu = float(sm.mean())
                    half = float(stats.t.ppf(0.975, sm.size - 1) * sm.std(ddof=1) / np.sqrt(sm.size))
                    row.update(seed_mean=mu, ci95_low=mu - half, ci95_high=mu + half)
            rows.append(row)
    return pd.DataFrame(rows, columns=[*by, "metric", *SUMMARY_COLUMNS])
