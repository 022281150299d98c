"""The agents' side of the Markov game: what they see, what they can do, what they learn from.

RL state encoding
-----------------
:class:`StateEncoder` maps the raw 15-feature state (physical units) to float32 for the agents:
``"minmax"`` to [0, 1] on the training split's per-feature min and max, or ``"standard"`` to
zero mean and unit SD. Constant features get scale 1. The encoder is fitted on the training
split and saved next to the patient model.

Action levels
-------------
Each agent picks one of K levels of mL per 30 s of its own syringe (:class:`ActionLevels`).
Levels are fitted per drug on the training split's recorded per-step volumes and always
include 0 (no infusion), as level 0:

* ``"quantile"`` (default): the K-1 positive levels are the centres, in probability, of K-1
  equal-mass bins of the positive doses (quantiles at ``(i + 0.5) / (K - 1)``, i = 0..K-2), so
  each positive level stands for the same share of the recorded infusing steps;
* ``"linear"``: K-1 levels evenly spaced on (0, q99], q99 being the 99th percentile of the
  positive doses (keeps large bolus-sized doses reachable).

A dose counts as positive when it exceeds ``min_positive_ml`` (resampling leaves tiny
non-zero differences). :meth:`ActionLevels.nearest` maps recorded doses to the nearest level
(ties to the lower one).

Offline transitions
-------------------
:func:`transitions_from_dataset` turns recorded cases into (s, a, r, s') with the same
encoder, levels and reward as the online env, the recorded doses mapped to the nearest level.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import pandas as pd

from vdmadrl.signals import ACTIONS, PUMP_MAX_ML_PER_STEP, STATE
from vdmadrl.sim.features import (
    STATE_INDEX,
    FeatureSetMismatchError,
    _as_2d,
    _check_columns,
    _select_split,
    make_pairs,
)

__all__ = [
    "AGENTS",
    "ENCODER_METHODS",
    "LEVEL_METHODS",
    "NO_PREVIOUS_ACTION",
    "ActionLevels",
    "StateEncoder",
    "Transitions",
    "fit_action_levels",
    "fit_state_encoder",
    "transitions_from_dataset",
]

log = logging.getLogger(__name__)

AGENTS: tuple[str, ...] = ("propofol", "remifentanil")
"""Agent names, in the order of the action columns (:data:`vdmadrl.signals.ACTIONS`)."""
NO_PREVIOUS_ACTION: int = 0
"""The agents' "previous action" at a case's first step: level 0, nothing infused before the
case. The env (:class:`vdmadrl.sim.env.BatchedAnesthesiaEnv`), the offline transitions and
the evaluation all start from it."""


# ---------------------------------------------------------------------------------------------
# state encoder
# ---------------------------------------------------------------------------------------------

ENCODER_METHODS = ("minmax", "standard")


@dataclass(frozen=True, eq=False)
class StateEncoder:
    """Affine encoding of the raw 15-feature state for the agents: ``(raw - offset) / scale``.

    Attributes:
        method: ``"minmax"`` or ``"standard"``.
        offset, scale: (S,) float64, fitted on the training split.
        names: the state feature names, in order.
    """

    method: str
    offset: np.ndarray
    scale: np.ndarray
    names: tuple[str, ...] = STATE

    def __post_init__(self) -> None:
        if self.method not in ENCODER_METHODS:
            raise ValueError(f"method must be one of {ENCODER_METHODS}, got {self.method!r}")
        if self.offset.shape != (len(self.names),) or self.scale.shape != (len(self.names),):
            raise ValueError("offset and scale must have one entry per state feature")
        if not np.all(self.scale > 0):
            raise ValueError("scale must be positive")

    @property
    def dim(self) -> int:
        return len(self.names)

    def transform(self, state_raw: np.ndarray) -> np.ndarray:
        """(B, S) raw -> (B, S) float32 encoded."""
        state_raw = np.asarray(state_raw, dtype=np.float64)
        if state_raw.shape[-1] != self.dim:
            raise ValueError(f"state must have {self.dim} features, got shape {state_raw.shape}")
        return ((state_raw - self.offset) / self.scale).astype(np.float32)

    def inverse_transform(self, state: np.ndarray) -> np.ndarray:
        """(B, S) encoded -> (B, S) float64 raw."""
        return np.asarray(state, dtype=np.float64) * self.scale + self.offset

    def to_dict(self) -> dict[str, Any]:
        return {
            "method": self.method,
            "names": list(self.names),
            "offset": self.offset.tolist(),
            "scale": self.scale.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> StateEncoder:
        names = tuple(d["names"])
        if names != STATE:
            raise FeatureSetMismatchError(
                f"the encoder was fitted on state features {list(names)}, expected {list(STATE)}"
            )
        return cls(
            method=d["method"], offset=np.asarray(d["offset"], dtype=np.float64),
            scale=np.asarray(d["scale"], dtype=np.float64), names=names,
        )


def fit_state_encoder(
    df: pd.DataFrame, method: str = "minmax", *, split: str | None = "train"
) -> StateEncoder:
    """Fit a :class:`StateEncoder` on the state columns of ``split`` (NaNs ignored)."""
    if method not in ENCODER_METHODS:
        raise ValueError(f"method must be one of {ENCODER_METHODS}, got {method!r}")
    _check_columns(df, STATE)
    x = _select_split(df, split).loc[:, list(STATE)].to_numpy(np.float64)
    if method == "minmax":
        lo, hi = np.nanmin(x, axis=0), np.nanmax(x, axis=0)
        offset, scale = lo, hi - lo
    else:
        offset, scale = np.nanmean(x, axis=0), np.nanstd(x, axis=0)
    scale = np.where(np.isfinite(scale) & (scale > 1e-12), scale, 1.0)
    offset = np.where(np.isfinite(offset), offset, 0.0)
    return StateEncoder(method=method, offset=offset, scale=scale)


# ---------------------------------------------------------------------------------------------
# action levels
# ---------------------------------------------------------------------------------------------

LEVEL_METHODS = ("quantile", "linear")


@dataclass(frozen=True, eq=False)
class ActionLevels:
    """The discrete doses of both agents.

    Attributes:
        ml: (n_agents, K) mL per 30 s; row 0 propofol (20 mg/mL), row 1 remifentanil
            (20 ug/mL); each row strictly increasing, starting at 0 and at most
            :data:`~vdmadrl.signals.PUMP_MAX_ML_PER_STEP` (10 mL: what a pump gives in 30 s).
        method: how they were chosen (``"quantile"``, ``"linear"`` or ``"given"``).
    """

    ml: np.ndarray
    method: str = "given"
    per_kg: ClassVar[bool] = False
    """False: mL, the same for every patient. True (:class:`vdmadrl.sim.levels.PerKgActionLevels`):
    mL per kg, and :meth:`doses` and :meth:`nearest` take the patients' ``weight_kg``."""

    def __post_init__(self) -> None:
        ml = np.asarray(self.ml, dtype=np.float64)
        if ml.ndim != 2 or ml.shape[0] != len(AGENTS) or ml.shape[1] < 2:
            raise ValueError(f"levels must have shape ({len(AGENTS)}, K>=2), got {ml.shape}")
        if not np.isfinite(ml).all() or ml.max() > PUMP_MAX_ML_PER_STEP:
            agent, k = np.unravel_index(np.argmax(np.where(np.isfinite(ml), ml, np.inf)), ml.shape)
            raise ValueError(
                f"level {k} of {AGENTS[agent]} is {ml[agent, k]:g} mL per 30 s; a level must be "
                f"finite and at most {PUMP_MAX_ML_PER_STEP:g} mL, what a syringe pump gives in "
                f"30 s at 1200 mL/h")
        if not np.all(ml[:, 0] == 0.0):
            raise ValueError("level 0 of every agent must be 0 mL (no infusion)")
        if not np.all(np.diff(ml, axis=1) > 0):
            raise ValueError(f"levels must be strictly increasing per agent, got {ml.tolist()}")
        object.__setattr__(self, "ml", ml)

    @property
    def n_levels(self) -> int:
        return int(self.ml.shape[1])

    def doses(self, actions: np.ndarray) -> np.ndarray:
        """(B, n_agents) level indices -> (B, n_agents) mL."""
        actions = np.asarray(actions)
        if actions.ndim != 2 or actions.shape[1] != len(AGENTS):
            raise ValueError(f"actions must have shape (B, {len(AGENTS)}), got {actions.shape}")
        if not np.issubdtype(actions.dtype, np.integer):
            raise ValueError(f"actions must be integer level indices, got dtype {actions.dtype}")
        if actions.size and (actions.min() < 0 or actions.max() >= self.n_levels):
            raise ValueError(
                f"actions must be in [0, {self.n_levels - 1}], got range "
                f"[{actions.min()}, {actions.max()}]"
            )
        return np.stack([self.ml[a, actions[:, a]] for a in range(len(AGENTS))], axis=1)

    def nearest(self, doses_ml: np.ndarray) -> np.ndarray:
        """(N, n_agents) mL -> (N, n_agents) int64 index of the nearest level (ties: lower)."""
        doses_ml = _as_2d(doses_ml, len(AGENTS), "doses_ml")
        out = np.empty(doses_ml.shape, dtype=np.int64)
        for a in range(len(AGENTS)):
            mid = 0.5 * (self.ml[a, 1:] + self.ml[a, :-1])
            out[:, a] = np.searchsorted(mid, doses_ml[:, a], side="left")
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"method": self.method, "agents": list(AGENTS), "ml": self.ml.tolist()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ActionLevels:
        if list(d.get("agents", AGENTS)) != list(AGENTS):
            raise ValueError(f"levels were saved for agents {d.get('agents')}, expected {AGENTS}")
        return cls(ml=np.asarray(d["ml"], dtype=np.float64), method=d.get("method", "given"))


def fit_action_levels(
    df: pd.DataFrame,
    n_levels: int = 5,
    *,
    method: str = "quantile",
    split: str | None = "train",
    min_positive_ml: float = 1e-3,
) -> ActionLevels:
    """Choose K dose levels per drug from the recorded per-step volumes (see module docstring).

    Args:
        df: a frame with ``ppf_dose`` and ``rftn_dose`` (mL per 30 s).
        n_levels: K >= 2, the same for both agents; level 0 is 0 mL.
        method: ``"quantile"`` or ``"linear"``.
        split: the split to fit on (``None``: all rows).
        min_positive_ml: doses at or below this count as no infusion.
    """
    if n_levels < 2:
        raise ValueError(f"n_levels must be >= 2, got {n_levels}")
    if method not in LEVEL_METHODS:
        raise ValueError(f"method must be one of {LEVEL_METHODS}, got {method!r}")
    _check_columns(df, ACTIONS)
    d = _select_split(df, split).loc[:, list(ACTIONS)].to_numpy(np.float64)
    rows = []
    for a, col in enumerate(ACTIONS):
        pos = d[:, a][np.isfinite(d[:, a]) & (d[:, a] > min_positive_ml)]
        if len(pos) < n_levels - 1:
            raise ValueError(
                f"{col}: only {len(pos)} positive doses in the data, cannot choose "
                f"{n_levels - 1} positive levels"
            )
        if method == "quantile":
            q = (np.arange(n_levels - 1) + 0.5) / (n_levels - 1)
            lv = np.quantile(pos, q)
        else:
            lv = np.linspace(0, np.quantile(pos, 0.99), n_levels)[1:]
        row = np.concatenate([[0.0], lv])
        if not np.all(np.diff(row) > 0):
            raise ValueError(
                f"{col}: the {method} levels {row.tolist()} are not distinct (the recorded "
                f"doses take few values); use fewer levels or method='linear'"
            )
        rows.append(row)
    return ActionLevels(ml=np.stack(rows), method=method)


# ---------------------------------------------------------------------------------------------
# offline transitions
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Transitions:
    """Offline RL transitions built from recorded cases.

    Attributes:
        state: (N, S) float32 encoded state at t.
        actions: (N, n_agents) int64 nearest level of the recorded doses of step t.
        last_actions: (N, n_agents) int64 the previous step's level
            (:data:`NO_PREVIOUS_ACTION` at a run's start).
        reward: (N,) float32 reward of the recorded BIS at t+1.
        next_state: (N, S) float32 encoded state at t+1 (as recorded, i.e. after the recorded,
            not the discretized, dose).
        terminated: (N,) bool, always False (no terminal states in anesthesia).
        truncated: (N,) bool, True at the last transition of each run (the time limit).
        caseid, step: (N,) int64.
    """

    state: np.ndarray
    actions: np.ndarray
    last_actions: np.ndarray
    reward: np.ndarray
    next_state: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    caseid: np.ndarray
    step: np.ndarray

    def __len__(self) -> int:
        return len(self.state)

    def as_dict(self) -> dict[str, np.ndarray]:
        return dict(self.__dict__)


def transitions_from_dataset(
    df: pd.DataFrame,
    encoder: StateEncoder,
    levels: ActionLevels,
    reward_fn: Callable[[np.ndarray], np.ndarray] | None = None,
    *,
    split: str | None = None,
) -> Transitions:
    """Turn recorded cases into offline-RL transitions, pairing consecutive steps of a case.

    The reward of step t is ``reward_fn(bis at t+1)``; the default is the paper's
    :func:`vdmadrl.sim.reward.gaussian_bis_reward`. Episode ends are truncations (time limits),
    never terminations.
    """
    if reward_fn is None:
        from vdmadrl.sim.reward import gaussian_bis_reward

        reward_fn = gaussian_bis_reward
    p = make_pairs(df, "dose", split=split)
    actions = (levels.nearest(p.doses_ml, weight_kg=p.state[:, STATE_INDEX["weight"]])
               if levels.per_kg else levels.nearest(p.doses_ml))
    last_actions = np.zeros_like(actions)
    first = np.ones(len(p), dtype=bool)
    first[1:] = p.segment[1:] != p.segment[:-1]
    last_actions[1:] = actions[:-1]
    last_actions[first] = NO_PREVIOUS_ACTION
    bis_next = p.next_state[:, STATE_INDEX["bis"]]
    reward = np.asarray(reward_fn(bis_next), dtype=np.float32)
    if reward.shape != (len(p),):
        raise ValueError(f"reward_fn must return shape ({len(p)},), got {reward.shape}")
    return Transitions(
        state=encoder.transform(p.state),
        actions=actions,
        last_actions=last_actions,
        reward=reward,
        next_state=encoder.transform(p.next_state),
        terminated=np.zeros(len(p), dtype=bool),
        truncated=p.last.copy(),
        caseid=p.caseid,
        step=p.step,
    )
