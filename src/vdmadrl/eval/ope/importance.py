"""Per-decision weighted importance sampling (Precup, Sutton & Singh, ICML 2000) of a
deterministic target policy, and Kish's effective sample size. See :mod:`vdmadrl.eval.ope`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from vdmadrl.eval.ope.logged import _check_horizon, _discount_sum, _logged, _target
from vdmadrl.marl.losses import joint_index

__all__ = ["WISResult", "effective_sample_size", "wis"]


def effective_sample_size(weights: np.ndarray) -> float:
    """Kish's effective sample size ``(sum w)^2 / sum w^2`` of non-negative weights.

    ``n`` when all are equal, 1 when one carries everything, 0 when all are 0 (no
    sample counts; the weighted estimate is undefined).
    """
    w = np.asarray(weights, np.float64).ravel()
    if np.any(w < 0) or not np.isfinite(w).all():
        raise ValueError("weights must be finite and >= 0")
    s2 = float(np.sum(w**2))
    return float(np.sum(w) ** 2 / s2) if s2 > 0 else 0.0


@dataclass(frozen=True, eq=False)
class WISResult:
    """A per-decision WIS estimate.

    Attributes:
        value: estimated mean over cases of ``sum_{t < H_c} gamma^t r_t`` under ``pi``;
            NaN when at some step no case still recorded has weight (``ess == 0``).
        per_step: the same for ``sum_t gamma^t r_t / sum_t gamma^t`` per case.
        ess: the smallest per-step Kish ESS over the steps t < H (over the cases still
            recorded at t); 0 exactly when ``value`` is NaN.
        ess_by_step: (H,) the per-step ESS.
        n_cases: cases used.
        n_followed: cases whose every logged action (up to H) is ``pi``'s.
        policy_match: fraction of transitions whose logged action is ``pi``'s.
        lo, hi: percentile bootstrap interval over cases (NaN without ``n_resamples``, or
            when any resample is undefined).
        n_undefined: bootstrap resamples with no weighted case at some step.
        gamma, horizon: as given (``horizon`` resolved to an int).
    """

    value: float
    per_step: float
    ess: float
    ess_by_step: np.ndarray
    n_cases: int
    n_followed: int
    policy_match: float
    lo: float
    hi: float
    n_undefined: int
    gamma: float
    horizon: int
    confidence: float = 0.95


def _wis_estimate(counts: np.ndarray, w: np.ndarray, r: np.ndarray, alive: np.ndarray,
                  disc: np.ndarray) -> np.ndarray:
    """Per-decision WIS for case multiplicities ``counts (B, n)``: ``(B,)`` estimates.

    ``w, r, alive`` are ``(n, H)`` (weights, rewards, case still recorded at t); ``disc``
    ``(H,)`` = gamma^t. At each t: ``P(alive) * weighted mean of r over alive cases``.
    """
    num = counts @ (w * r)
    den = counts @ w
    frac = counts @ alive / counts.sum(axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_t = np.where(frac > 0, num / den, 0.0)
    return (mean_t * frac) @ disc


def wis(
    transitions: Any, policy: Any, behaviour_proba: np.ndarray, *, gamma: float = 1.0,
    horizon: int | str = "case", n_resamples: int = 0, confidence: float = 0.95,
    rng: np.random.Generator | int | None = None,
) -> WISResult:
    """Per-decision weighted importance sampling of a deterministic target policy.

    For case i and step t (since its first step), the cumulative ratio is
    ``rho_it = prod_{k <= t} 1[a_ik = pi(s_ik, l_ik)] / mu(a_ik | s_ik)`` (Precup, Sutton &
    Singh 2000, per-decision; a greedy ``pi`` puts probability 1 on its action). The
    estimate is

        ``V = sum_{t < H} gamma^t * (n_t / n) * sum_i rho_it r_it / sum_i rho_it``,

    the inner sums over the ``n_t`` cases recorded at t. The case length is the surgery's,
    not the policy's (a rollout runs each case for its recorded length), so ``n_t / n``
    estimates the chance a case lasts past t and the weighted mean the reward at t given
    that; with ``pi`` equal to the logged policy (every ratio 1) ``V`` is the mean CR of
    the logged cases exactly. A step missing inside a case (a gap) adds no reward, as in
    the recorded CR, and no ratio: the weight carries over it. ``per_step`` uses ``r_it / sum_{t < H_i} gamma^t``.
    Self-normalising per step (the weighted form) bounds each step's estimate by the
    rewards' range, at the cost of a bias that vanishes as n grows.

    No silent number: when at some step t < H every case still recorded has weight 0 (no
    logged trajectory follows ``pi`` that far), ``value`` and ``per_step`` are NaN and
    ``ess`` is 0. With a greedy ``pi`` and hundreds of steps this is the usual outcome; a
    short ``horizon`` (e.g. the first 20 steps, induction) may still be estimable. Weights
    are not clipped (clipping biases toward the behaviour policy); the floor of
    :class:`BehaviourModel` bounds each step's ratio.

    Args:
        transitions: logged transitions (module docstring), rows in (caseid, step) order.
        policy: the target policy (:func:`as_target_policy` accepts it).
        behaviour_proba: ``(N, K**n)`` ``mu(. | s, l)`` of each transition
            (:meth:`BehaviourModel.predict_proba`), columns in :func:`joint_index` order.
        gamma: discount in [0, 1].
        horizon: ``"case"`` (each case's T_c) or an int H (the first H steps).
        n_resamples: case bootstrap resamples for ``lo``/``hi`` (0: none).
        confidence: the interval's level.
        rng: generator (or seed) for the bootstrap.

    Returns:
        :class:`WISResult`.
    """
    if horizon is None:
        raise ValueError("WIS needs a finite horizon: 'case' or an int")
    _check_horizon(gamma, horizon)
    d, pi = _logged(transitions), _target(policy)
    p = np.asarray(behaviour_proba, np.float64)
    n, n_agents = d.actions.shape
    if p.ndim != 2 or p.shape[0] != n:
        raise ValueError(f"behaviour_proba must be (N, K**n) with N = {n}, got {p.shape}")
    k = round(p.shape[1] ** (1.0 / n_agents))
    if k**n_agents != p.shape[1]:
        raise ValueError(f"behaviour_proba has {p.shape[1]} columns, not K**{n_agents}")
    if np.any(p <= 0) or not np.isfinite(p).all():
        raise ValueError("behaviour_proba must be finite and > 0 (floor it)")
    a_pi = pi(d.state, d.last_actions)
    match = np.all(a_pi == d.actions, axis=1)
    mu = p[np.arange(n), joint_index(d.actions, k)]
    step_log = np.where(match, -np.log(mu), -np.inf)               # log(pi / mu), pi in {0, 1}

    h_case = d.case_horizon if horizon == "case" else np.minimum(d.case_horizon, int(horizon))
    h_max = int(h_case.max())
    keep = d.t < h_case[d.case_of_row]
    ci, ti = d.case_of_row[keep], d.t[keep]
    logrho = np.full((d.n_cases, h_max), np.nan)                   # NaN: step not recorded
    logrho[ci, ti] = step_log[keep]
    recorded = ~np.isnan(logrho)
    logrho = np.cumsum(np.where(recorded, logrho, 0.0), axis=1)   # carries over gaps
    r = np.zeros((d.n_cases, h_max))
    r[ci, ti] = d.reward[keep]
    alive = recorded.astype(np.float64)
    # rescale each step's weights by their max (the ratio of sums is unchanged)
    with np.errstate(invalid="ignore"):
        top = np.max(np.where(recorded, logrho, -np.inf), axis=0)
        w = np.where(recorded & np.isfinite(logrho), np.exp(logrho - np.where(
            np.isfinite(top), top, 0.0)[None, :]), 0.0)
    disc = gamma ** np.arange(h_max, dtype=np.float64)
    z = _discount_sum(gamma, h_case.astype(np.float64))
    present = alive.sum(axis=0) > 0
    undefined = bool(np.any(present & (w.sum(axis=0) == 0)))
    ess_t = np.array([effective_sample_size(w[recorded[:, t], t]) for t in range(h_max)])
    final = logrho[np.arange(d.n_cases), h_case - 1]               # -inf: left pi somewhere
    followed = int(np.isfinite(final).sum())
    if undefined:
        value = per_step = np.nan
    else:
        ones = np.ones((1, d.n_cases))
        value = float(_wis_estimate(ones, w, r, alive, disc)[0])
        per_step = float(_wis_estimate(ones, w, r / z[:, None], alive, disc)[0])
    lo = hi = np.nan
    n_undef = 0
    if n_resamples:
        from vdmadrl.eval.stats import bootstrap_counts

        gen = np.random.default_rng(rng)
        boot = []
        for start in range(0, n_resamples, 2048):
            c = bootstrap_counts(gen, d.n_cases, min(2048, n_resamples - start))
            boot.append(_wis_estimate(c, w, r, alive, disc))
        boot = np.concatenate(boot)
        n_undef = int(np.sum(~np.isfinite(boot)))
        if n_undef == 0 and not undefined:
            a = 1.0 - confidence
            lo, hi = (float(v) for v in np.quantile(boot, [a / 2, 1 - a / 2]))
    return WISResult(
        value=value, per_step=per_step, ess=float(ess_t[present].min()),
        ess_by_step=ess_t, n_cases=d.n_cases, n_followed=followed,
        policy_match=float(match.mean()), lo=lo, hi=hi, n_undefined=n_undef, gamma=gamma,
        horizon=h_max, confidence=confidence)
