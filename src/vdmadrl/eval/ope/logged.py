"""The logged data and the target policy, as both OPE estimators read them.

:func:`_logged` validates logged transitions (rows in (caseid, step) order) and adds their
case structure; :func:`as_target_policy` makes a trained pair of agents (or a function) a
:data:`TargetPolicy` (joint levels are numbered by :func:`vdmadrl.marl.losses.joint_index`); the horizon helpers are
shared by :mod:`~vdmadrl.eval.ope.fitted_q` and :mod:`~vdmadrl.eval.ope.importance`. See
:mod:`vdmadrl.eval.ope` for what is estimated.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["Horizon", "TargetPolicy", "as_target_policy", "on_own_observations"]

log = logging.getLogger(__name__)

TargetPolicy = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""``pi(state (N, S) float32, last_actions (N, n_agents) int64) -> (N, n_agents) int64``."""

Horizon = int | str | None
"""``"case"`` (each case's own T_c), an int H (the first H steps of every case) or ``None``
(infinite, discounted; ``gamma < 1``)."""


# ---------------------------------------------------------------------------------------------
# data and policies
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class _Logged:
    """Validated logged transitions plus their case structure (rows in caseid, step order)."""

    state: np.ndarray          # (N, S) float32
    actions: np.ndarray        # (N, n) int64
    last_actions: np.ndarray   # (N, n) int64
    reward: np.ndarray         # (N,) float64
    next_state: np.ndarray     # (N, S) float32
    terminated: np.ndarray     # (N,) bool
    caseid: np.ndarray         # (N,) int64
    step: np.ndarray           # (N,) int64
    case_of_row: np.ndarray    # (N,) int64 index 0..n_cases-1
    t: np.ndarray              # (N,) int64 steps since the case's first step
    first_row: np.ndarray      # (n_cases,) row index of each case's first transition
    case_horizon: np.ndarray   # (n_cases,) int64 T_c = last step + 1 - first step

    @property
    def n_cases(self) -> int:
        return len(self.first_row)


def _logged(tr: Any) -> _Logged:
    names = ("state", "actions", "last_actions", "reward", "next_state", "terminated",
             "truncated", "caseid", "step")
    missing = [n for n in names if not hasattr(tr, n)]
    if missing:
        raise ValueError(f"transitions lack attributes {missing}")
    state = np.asarray(tr.state, np.float32)
    next_state = np.asarray(tr.next_state, np.float32)
    actions = np.asarray(tr.actions)
    last = np.asarray(tr.last_actions)
    n = len(state)
    if n == 0:
        raise ValueError("no transitions")
    if state.ndim != 2 or next_state.shape != state.shape:
        raise ValueError(f"state and next_state must be (N, S) alike, got {state.shape} and "
                         f"{next_state.shape}")
    if actions.ndim != 2 or actions.shape[0] != n or last.shape != actions.shape:
        raise ValueError(f"actions and last_actions must be (N, n_agents) with N = {n}, got "
                         f"{actions.shape} and {last.shape}")
    if not (np.issubdtype(actions.dtype, np.integer) and np.issubdtype(last.dtype, np.integer)):
        raise ValueError("actions and last_actions must be integer levels")
    vec = {k: np.asarray(getattr(tr, k)) for k in ("reward", "terminated", "caseid", "step")}
    for k, v in vec.items():
        if v.shape != (n,):
            raise ValueError(f"{k} must have shape ({n},), got {v.shape}")
    reward = vec["reward"].astype(np.float64)
    if not np.isfinite(reward).all():
        raise ValueError("reward has missing or infinite values")
    caseid, step = vec["caseid"].astype(np.int64), vec["step"].astype(np.int64)
    new_case = np.ones(n, bool)
    new_case[1:] = caseid[1:] != caseid[:-1]
    if np.unique(caseid).size != int(new_case.sum()):
        raise ValueError("rows must be grouped by caseid (sort by caseid, step)")
    if np.any((~new_case[1:]) & (step[1:] <= step[:-1])):
        raise ValueError("steps must increase within each case (sort by caseid, step)")
    first_row = np.flatnonzero(new_case)
    case_of_row = np.cumsum(new_case) - 1
    last_row = np.r_[first_row[1:] - 1, n - 1]
    t = step - step[first_row][case_of_row]
    return _Logged(state=state, actions=actions.astype(np.int64),
                   last_actions=last.astype(np.int64), reward=reward, next_state=next_state,
                   terminated=vec["terminated"].astype(bool), caseid=caseid, step=step,
                   case_of_row=case_of_row, t=t, first_row=first_row,
                   case_horizon=step[last_row] + 1 - step[first_row])


def as_target_policy(obj: Any, *, batch_size: int = 65_536) -> TargetPolicy:
    """Make ``obj`` a :data:`TargetPolicy` (numpy in, numpy out, no gradient).

    Accepted: an object with ``learner.greedy_actions(state, last_actions)`` (a
    :class:`~vdmadrl.eval.policies.GreedyAgentPolicy`), an object with
    ``greedy_actions`` (a :class:`~vdmadrl.marl.learner.Learner`), both on torch tensors; or
    a plain callable already of the :data:`TargetPolicy` form. A policy with its run's own
    action levels (``obj.levels`` set) is refused (ValueError): its levels are not the
    logged ones; so is one of recurrent agents (a learner with ``initial_hidden``, or such a
    learner itself): its action depends on the case so far, not on the logged row alone.
    Torch calls run in chunks of
    ``batch_size`` rows. The result checks that ``pi`` returns ``(N, n_agents)`` integers.
    """
    if getattr(obj, "levels", None) is not None:
        raise ValueError(f"{getattr(getattr(obj, 'meta', None), 'name', obj)!r} acts on its "
                         "run's own action levels, not the simulator's that logged data uses")
    if hasattr(obj, "initial_hidden") or hasattr(getattr(obj, "learner", None), "initial_hidden"):
        raise ValueError(f"{getattr(getattr(obj, 'meta', None), 'name', obj)!r} has recurrent "
                         "agents: their action depends on the hidden state of the case so far, "
                         "not on the logged step alone")
    greedy = getattr(getattr(obj, "learner", None), "greedy_actions", None)
    greedy = greedy or getattr(obj, "greedy_actions", None)
    if greedy is not None:
        def raw(state: np.ndarray, last: np.ndarray) -> np.ndarray:
            import torch

            out = []
            with torch.no_grad():
                for i in range(0, len(state), batch_size):
                    s = torch.from_numpy(np.ascontiguousarray(state[i:i + batch_size],
                                                              np.float32))
                    la = torch.from_numpy(np.ascontiguousarray(last[i:i + batch_size],
                                                               np.int64))
                    out.append(greedy(s, la).cpu().numpy())
            return np.concatenate(out) if out else np.zeros((0, last.shape[1]), np.int64)
    elif callable(obj):
        raw = obj
    else:
        raise TypeError(f"cannot use a {type(obj).__name__} as a target policy: need "
                        "learner.greedy_actions, greedy_actions or a callable")

    def policy(state: np.ndarray, last_actions: np.ndarray) -> np.ndarray:
        a = np.asarray(raw(state, last_actions))
        if a.shape != last_actions.shape or not np.issubdtype(a.dtype, np.integer):
            raise ValueError(f"the target policy must return {last_actions.shape} integer "
                             f"levels, got {a.shape} {a.dtype}")
        return a.astype(np.int64)

    policy._is_target_policy = True  # type: ignore[attr-defined]
    return policy


def on_own_observations(policy: Any, transitions: Any, state_obs: np.ndarray,
                        next_state_obs: np.ndarray) -> TargetPolicy:
    """A target policy over the logged rows that acts on its **own** observation of each row.

    A run trained with extra agent inputs (:mod:`vdmadrl.sim.inputs`) sees more than the
    logged encoded state: its observation of row i is ``state_obs[i]`` (and of that row's
    ``s'``, ``next_state_obs[i]``), built from the recorded case as offline training builds it
    (:func:`~vdmadrl.sim.inputs.logged_observations`). The estimators call ``pi(state,
    last_actions)`` on the logged states (``s`` with ``l``, ``s'`` with ``a``); this policy
    looks each ``(state row, previous levels)`` up by its exact bytes, as
    :class:`~vdmadrl.eval.ope.estimates._LoggedDoses` does, and hands ``policy`` the
    observation. The logged ``s'`` of a row and ``s`` of the next row are one record with one
    observation. A row that was not logged raises ``ValueError``.

    Args:
        policy: anything :func:`as_target_policy` accepts, acting on the observations.
        transitions: the logged transitions (``state``, ``last_actions``, ``next_state``,
            ``actions``), the estimators' data.
        state_obs, next_state_obs: (N, D) the policy's observations of ``s`` and ``s'``.
    """
    pi = _target(policy)
    state = np.asarray(transitions.state, np.float32)
    n = len(state)
    state_obs = np.asarray(state_obs, np.float32)
    next_state_obs = np.asarray(next_state_obs, np.float32)
    if state_obs.ndim != 2 or len(state_obs) != n or next_state_obs.shape != state_obs.shape:
        raise ValueError(f"state_obs and next_state_obs must be (N, D) with N = {n}, got "
                         f"{state_obs.shape} and {next_state_obs.shape}")
    rows = np.vstack([state, np.asarray(transitions.next_state, np.float32)])
    last = np.vstack([np.asarray(transitions.last_actions, np.int64),
                      np.asarray(transitions.actions, np.int64)])
    obs = np.vstack([state_obs, next_state_obs])
    table: dict[bytes, int] = {}
    ambiguous = 0
    for i in range(len(rows)):
        j = table.setdefault(rows[i].tobytes() + last[i].tobytes(), i)
        ambiguous += int(j != i and not np.array_equal(obs[j], obs[i]))
    if ambiguous:
        log.warning("%d logged rows repeat an earlier (state, previous levels) with another "
                    "observation; the policy sees the first one's", ambiguous)

    def own(state: np.ndarray, last_actions: np.ndarray) -> np.ndarray:
        s = np.asarray(state, np.float32)
        la = np.asarray(last_actions, np.int64)
        idx = np.fromiter((table.get(s[i].tobytes() + la[i].tobytes(), -1)
                           for i in range(len(s))), np.int64, len(s))
        if (idx < 0).any():
            raise ValueError(f"{int((idx < 0).sum())} queried states were not logged: a policy "
                             "with its own inputs can only act on the logged rows")
        return pi(obs[idx], la)

    own._is_target_policy = True  # type: ignore[attr-defined]
    return own


def _target(policy: Any) -> TargetPolicy:
    return policy if getattr(policy, "_is_target_policy", False) else as_target_policy(policy)


def _check_horizon(gamma: float, horizon: Horizon) -> None:
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma must be in [0, 1], got {gamma}")
    if horizon is None:
        if gamma >= 1.0:
            raise ValueError("an infinite horizon (horizon=None) needs gamma < 1")
    elif isinstance(horizon, str):
        if horizon != "case":
            raise ValueError(f"horizon must be 'case', an int or None, got {horizon!r}")
    elif not (isinstance(horizon, int | np.integer) and horizon >= 1):
        raise ValueError(f"horizon must be 'case', an int >= 1 or None, got {horizon!r}")


def _case_horizons(d: _Logged, horizon: Horizon) -> np.ndarray:
    if horizon is None:
        return np.full(d.n_cases, np.inf)
    if horizon == "case":
        return d.case_horizon.astype(np.float64)
    return np.full(d.n_cases, float(horizon))


def _discount_sum(gamma: float, h: np.ndarray) -> np.ndarray:
    """``sum_{t < h} gamma^t`` elementwise (h may be inf)."""
    h = np.asarray(h, np.float64)
    if gamma == 1.0:
        return h
    return (1.0 - gamma ** h) / (1.0 - gamma)

