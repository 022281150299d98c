"""The anesthesia Markov game: a batched env for training and a PettingZoo ``ParallelEnv``.

Two agents, ``"propofol"`` and ``"remifentanil"``, each pick one of K dose levels (mL of their
syringe over the next 30 s, :class:`~vdmadrl.sim.spaces.ActionLevels`) every step. The
state is the 15 features of :data:`vdmadrl.signals.STATE`; the agents see it encoded by the
:class:`~vdmadrl.sim.spaces.StateEncoder` (float32), the same encoding the offline dataset
uses (:func:`~vdmadrl.sim.spaces.transitions_from_dataset`). One step:

1. the levels become doses (mL);
2. the *dynamics* map (state, doses) to the 9 signals at t+1 (clipped to the valid ranges of
   :mod:`vdmadrl.signals`); demographics stay; cumulative volumes add the doses;
3. the shared reward is ``reward_fn(BIS at t+1)`` (default: the paper's Gaussian,
   :mod:`vdmadrl.sim.reward`).

Episodes start at a case's first record (its demographics and initial state come from the
dataset, :class:`CaseTable`) and last as many steps as the case did (last step - first
step); the end is a truncation (time limit), never a termination.

Dynamics (:class:`~vdmadrl.sim.dynamics.Dynamics`) are pluggable:
:class:`~vdmadrl.sim.dynamics.ModelDynamics` runs any fitted
:class:`~vdmadrl.sim.base.PatientModel` (the random forest, a baseline, PK/PD), and
:class:`~vdmadrl.sim.dynamics.TruePatientDynamics` runs the true-patient physiology of a
synthetic case, so one policy can be judged on the learned simulator and on the patient it
stands for.

:class:`BatchedAnesthesiaEnv` steps B patients at once (numpy in, numpy out) and is what
training uses; :class:`AnesthesiaEnv` is the one-patient PettingZoo view of it.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import gymnasium
import numpy as np
import pandas as pd
from pettingzoo import ParallelEnv

from vdmadrl.signals import PUMP_MAX_ML_PER_STEP, STATE
from vdmadrl.sim.dynamics import Dynamics
from vdmadrl.sim.features import NEXT_STATE_IN_STATE, STATE_INDEX, VOL_IN_STATE
from vdmadrl.sim.reward import RewardFn, gaussian_bis_reward
from vdmadrl.sim.spaces import AGENTS, NO_PREVIOUS_ACTION, ActionLevels, StateEncoder

__all__ = [
    "NO_PREVIOUS_ACTION",
    "AnesthesiaEnv",
    "BatchedAnesthesiaEnv",
    "CaseTable",
    "StepResult",
]

log = logging.getLogger(__name__)

_BIS = STATE_INDEX["bis"]
_WEIGHT = STATE_INDEX["weight"]

StepResult = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]]
"""(next_state (B, S) float32, reward (B,) float32, terminated (B,), truncated (B,), info)."""


# ---------------------------------------------------------------------------------------------
# cases
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class CaseTable:
    """Where episodes start and how long they last, one entry per case.

    Attributes:
        caseid: (C,) int64 case ids.
        initial_state: (C, 15) float64 raw state of each case's first record.
        n_steps: (C,) int64 episode length in 30-s steps (last step - first step).
        department: (C,) department of each case.
        t0_s: (C,) float64 time of the first record, s from casestart.
    """

    caseid: np.ndarray
    initial_state: np.ndarray
    n_steps: np.ndarray
    department: np.ndarray
    t0_s: np.ndarray

    def __len__(self) -> int:
        return len(self.caseid)

    @classmethod
    def from_dataset(cls, df: pd.DataFrame, *, split: str | None = None) -> CaseTable:
        """Build from a frame in the dataset schema (optionally one split)."""
        if split is not None:
            df = df[df["split"] == split]
        if df.empty:
            raise ValueError(f"no cases{'' if split is None else f' in split {split!r}'}")
        df = df.sort_values(["caseid", "step"], kind="stable")
        g = df.groupby("caseid", sort=True)
        first = g.head(1)
        n_steps = (g["step"].max() - g["step"].min()).to_numpy(np.int64)
        init = first.loc[:, list(STATE)].to_numpy(np.float64)
        bad = ~np.isfinite(init).all(axis=1)
        if bad.any():
            ids = first["caseid"].to_numpy()[bad][:5].tolist()
            cols = [STATE[j] for j in np.flatnonzero(~np.isfinite(init[bad][0]))]
            raise ValueError(f"cases {ids} have missing values in their first record ({cols})")
        if (n_steps < 1).any():
            ids = first["caseid"].to_numpy()[n_steps < 1][:5].tolist()
            raise ValueError(f"cases {ids} have a single record; an episode needs two")
        dep = first["department"].to_numpy() if "department" in first else np.full(len(first), "")
        t0 = first["t_s"].to_numpy(np.float64) if "t_s" in first else np.zeros(len(first))
        return cls(caseid=first["caseid"].to_numpy(np.int64), initial_state=init,
                   n_steps=n_steps, department=np.asarray(dep, dtype=object), t0_s=t0)

    def index_of(self, case_ids: np.ndarray) -> np.ndarray:
        """Row index of each case id; unknown ids raise."""
        case_ids = np.asarray(case_ids, dtype=np.int64).ravel()
        order = np.argsort(self.caseid)
        pos = np.searchsorted(self.caseid, case_ids, sorter=order)
        pos = np.minimum(pos, len(self.caseid) - 1)
        idx = order[pos]
        missing = self.caseid[idx] != case_ids
        if missing.any():
            raise ValueError(f"unknown case ids {case_ids[missing][:5].tolist()}")
        return idx


# ---------------------------------------------------------------------------------------------
# batched env
# ---------------------------------------------------------------------------------------------


class BatchedAnesthesiaEnv:
    """B patients stepped together (numpy in, numpy out): the one transition of the game.

    Training (:class:`vdmadrl.marl.online.BatchedEnv`, the protocol of its consumer) steps it
    with level indices (:meth:`step`); evaluation steps the very same code with doses in mL for
    the PID, the clinician and the replay of the record (:meth:`step_doses`). Both go through
    one private transition, so what an agent is judged on is what it was trained on.

    Args:
        dynamics: a :class:`~vdmadrl.sim.dynamics.Dynamics` (``ModelDynamics`` or
            ``TruePatientDynamics``).
        cases: the :class:`CaseTable` episodes are drawn from.
        encoder: the state encoder (the agents' view).
        levels: the dose levels; ``n_actions`` is their K. Per-kg levels
            (:class:`~vdmadrl.sim.levels.PerKgActionLevels`) dose each slot by its weight.
        batch_size: B, the number of slots.
        reward_fn: (B,) BIS at t+1 -> (B,) reward.

    ``reset(case_ids)`` starts slot b at the first record of case ``case_ids[b]``; every
    slot's previous action is then :data:`NO_PREVIOUS_ACTION` (level 0: nothing infused before
    the case, as in the offline transitions). ``step(actions)`` with actions (B, n_agents)
    int64 level indices, or ``step_doses(doses_ml)`` with (B, n_agents) mL, returns
    ``next_state`` (B, S) float32 encoded, ``reward`` (B,) float32, ``terminated`` (B,) bool
    (always False), ``truncated`` (B,) bool and ``info``. A slot reports ``truncated=True`` on
    its case's final step; after that it is frozen: its actions are ignored, its state stays,
    its reward is 0 and it keeps reporting ``truncated=True``. ``info`` holds
    ``"active"`` (B,) bool (the slots that really stepped; use it to mask transitions),
    ``"state_raw"`` (B, 15) the new raw state, ``"doses_ml"`` (B, 2) the doses given (0 for
    frozen slots), ``"reward"`` (B,) float64, ``"last_actions"`` (B, 2) int64 (the level of
    each slot's latest action: the nearest level of a dose in mL), ``"t"`` (B,) steps taken
    and ``"caseid"`` (B,).
    """

    n_agents: int = len(AGENTS)

    def __init__(
        self,
        dynamics: Dynamics,
        cases: CaseTable,
        encoder: StateEncoder,
        levels: ActionLevels,
        *,
        batch_size: int,
        reward_fn: RewardFn = gaussian_bis_reward,
    ) -> None:
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if encoder.names != STATE:
            raise ValueError("the encoder must encode the 15 state features")
        self.dynamics = dynamics
        self.cases = cases
        self.encoder = encoder
        self.levels = levels
        self.batch_size = int(batch_size)
        self.reward_fn = reward_fn
        self.n_actions = levels.n_levels
        self.state_dim = encoder.dim
        self.state_raw = np.zeros((batch_size, len(STATE)))
        self.t = np.zeros(batch_size, dtype=np.int64)
        self.horizon = np.zeros(batch_size, dtype=np.int64)
        self.caseid = np.zeros(batch_size, dtype=np.int64)
        self.active = np.zeros(batch_size, dtype=bool)
        self.last_actions = np.full((batch_size, self.n_agents), NO_PREVIOUS_ACTION, dtype=np.int64)
        self.last_doses_ml = np.zeros((batch_size, self.n_agents))
        self._started = False

    def with_batch_size(self, batch_size: int) -> BatchedAnesthesiaEnv:
        """A new env of ``batch_size`` slots over the same dynamics, cases, encoder, levels and
        reward (the dynamics object is shared: reset one env at a time)."""
        return BatchedAnesthesiaEnv(self.dynamics, self.cases, self.encoder, self.levels,
                                    batch_size=batch_size, reward_fn=self.reward_fn)

    def reset(self, case_ids: np.ndarray, *, seed: int | Sequence[int] | None = None) -> np.ndarray:
        """Start every slot at its case's first record; returns (B, S) float32 encoded.

        ``seed`` (an int, a sequence of ints or None) seeds the generator handed to the
        dynamics' reset (a true patient's noise; the learned model ignores it).
        """
        case_ids = np.asarray(case_ids, dtype=np.int64).ravel()
        if len(case_ids) != self.batch_size:
            raise ValueError(f"reset needs {self.batch_size} case ids, got {len(case_ids)}")
        idx = self.cases.index_of(case_ids)
        rng = np.random.default_rng(seed)
        init = self.dynamics.reset(case_ids, self.cases.initial_state[idx].copy(),
                                   self.cases.t0_s[idx].copy(), rng)
        self.state_raw = np.array(init, dtype=np.float64)
        self.t[:] = 0
        self.horizon[:] = self.cases.n_steps[idx]
        self.caseid[:] = case_ids
        self.active[:] = True
        self.last_actions[:] = NO_PREVIOUS_ACTION
        self.last_doses_ml[:] = 0.0
        self._started = True
        return self.encoder.transform(self.state_raw)

    def step(self, actions: np.ndarray) -> StepResult:
        """Advance the active slots by one step of level indices (see the class docstring)."""
        self._check_started()
        actions = np.asarray(actions)
        if actions.shape != (self.batch_size, self.n_agents):
            raise ValueError(
                f"actions must have shape ({self.batch_size}, {self.n_agents}), got {actions.shape}"
            )
        if not np.issubdtype(actions.dtype, np.integer):
            raise ValueError(f"actions must be integer level indices, got dtype {actions.dtype}")
        act = np.where(self.active[:, None], actions, 0).astype(np.int64)
        if self.levels.per_kg:  # mL per kg: the dose of a level is level x the slot's weight
            return self._transition(self.levels.doses(act, weight_kg=self._weight_kg()), act)
        return self._transition(self.levels.doses(act), act)

    def step_doses(self, doses_ml: np.ndarray, *,
                   max_dose_ml: float = PUMP_MAX_ML_PER_STEP) -> StepResult:
        """Advance the active slots by one step of doses: (B, n_agents) mL of each syringe over
        the next step, clipped to ``[0, max_dose_ml]`` (the pump's maximum). Frozen slots'
        doses are ignored; a non-finite dose of an active slot raises."""
        self._check_started()
        doses = np.asarray(doses_ml)
        if doses.shape != (self.batch_size, self.n_agents):
            raise ValueError(
                f"doses must have shape ({self.batch_size}, {self.n_agents}), got {doses.shape}"
            )
        if not (np.issubdtype(doses.dtype, np.floating) or np.issubdtype(doses.dtype, np.integer)):
            raise ValueError(f"doses must be numbers (mL), got dtype {doses.dtype}")
        doses = doses.astype(np.float64)
        if not np.all(np.isfinite(doses[self.active])):
            raise ValueError(f"non-finite doses for active slots at step {int(self.t.max())}")
        doses = np.clip(np.nan_to_num(doses), 0.0, max_dose_ml)
        if self.levels.per_kg:
            return self._transition(doses, self.levels.nearest(doses, weight_kg=self._weight_kg()))
        return self._transition(doses, self.levels.nearest(doses))

    def _check_started(self) -> None:
        if not self._started:
            raise RuntimeError("call reset before step")

    def _weight_kg(self) -> np.ndarray:
        """(B,) each slot's body weight, kg (for per-kg levels)."""
        return self.state_raw[:, _WEIGHT]

    def _transition(self, doses: np.ndarray, levels: np.ndarray) -> StepResult:
        """One step: doses -> dynamics -> the 9 signals at t+1; volumes add the doses;
        the reward is that of the new BIS; finished slots stay frozen."""
        active = self.active.copy()
        doses[~active] = 0.0
        nxt9 = self.dynamics.step(self.state_raw, doses)
        new = self.state_raw.copy()
        new[:, NEXT_STATE_IN_STATE] = nxt9
        new[:, VOL_IN_STATE] += doses
        self.state_raw = np.where(active[:, None], new, self.state_raw)
        reward = np.where(active, self.reward_fn(self.state_raw[:, _BIS]), 0.0).astype(np.float64)
        self.last_actions = np.where(active[:, None], levels, self.last_actions)
        self.last_doses_ml = doses
        self.t += active
        ended = active & (self.t >= self.horizon)
        self.active &= ~ended
        truncated = ~self.active
        terminated = np.zeros(self.batch_size, dtype=bool)
        info = {"active": active, "state_raw": self.state_raw.copy(), "doses_ml": doses,
                "reward": reward, "last_actions": self.last_actions.copy(),
                "t": self.t.copy(), "caseid": self.caseid.copy()}
        return (self.encoder.transform(self.state_raw), reward.astype(np.float32), terminated,
                truncated, info)

    @property
    def done(self) -> bool:
        """True once every slot's episode has ended."""
        return not self.active.any()


# ---------------------------------------------------------------------------------------------
# PettingZoo parallel env
# ---------------------------------------------------------------------------------------------


class AnesthesiaEnv(ParallelEnv):
    """One patient as a PettingZoo ``ParallelEnv`` (agents "propofol" and "remifentanil").

    Both agents observe the encoded global state (15,) float32, which :meth:`state` also
    returns. ``reset(seed, options)`` draws a case uniformly from ``cases`` with a generator
    seeded by ``seed``, or takes ``options["caseid"]``; other option keys are ignored.
    Rewards are shared; the episode ends by truncation at the case's recorded length.
    ``infos[agent]`` holds ``"bis"``, ``"doses_ml"`` and ``"caseid"``.

    Args: as :class:`BatchedAnesthesiaEnv`, without ``batch_size``.
    """

    metadata: ClassVar[dict[str, Any]] = {"name": "anesthesia_v0", "render_modes": [], "is_parallelizable": True}

    def __init__(
        self,
        dynamics: Dynamics,
        cases: CaseTable,
        encoder: StateEncoder,
        levels: ActionLevels,
        *,
        reward_fn: RewardFn = gaussian_bis_reward,
        render_mode: str | None = None,
    ) -> None:
        if render_mode is not None:
            raise ValueError("AnesthesiaEnv has no render modes")
        self.render_mode = None
        self._env = BatchedAnesthesiaEnv(dynamics, cases, encoder, levels, batch_size=1,
                                         reward_fn=reward_fn)
        self.possible_agents = list(AGENTS)
        self.agents: list[str] = []
        self._obs_space = gymnasium.spaces.Box(-np.inf, np.inf, shape=(encoder.dim,),
                                               dtype=np.float32)
        self.state_space = gymnasium.spaces.Box(-np.inf, np.inf, shape=(encoder.dim,),
                                                dtype=np.float32)
        self._act_spaces = {a: gymnasium.spaces.Discrete(levels.n_levels)
                            for a in self.possible_agents}
        self._rng = np.random.default_rng()
        self._state = np.zeros(encoder.dim, dtype=np.float32)

    def observation_space(self, agent: str) -> gymnasium.spaces.Box:
        self._check_agent(agent)
        return self._obs_space

    def action_space(self, agent: str) -> gymnasium.spaces.Discrete:
        self._check_agent(agent)
        return self._act_spaces[agent]

    def _check_agent(self, agent: str) -> None:
        if agent not in self.possible_agents:
            raise ValueError(f"unknown agent {agent!r}; agents are {self.possible_agents}")

    def state(self) -> np.ndarray:
        """The encoded global state (15,) float32."""
        return self._state.copy()

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        options = options or {}
        if "caseid" in options:
            cid = int(options["caseid"])
        else:
            cid = int(self._rng.choice(self._env.cases.caseid))
        dyn_seed = int(self._rng.integers(2**31))
        s = self._env.reset(np.array([cid]), seed=dyn_seed)
        self._state = s[0]
        self.agents = list(self.possible_agents)
        info = self._info(np.zeros(2))
        return {a: self._state.copy() for a in self.agents}, {a: dict(info) for a in self.agents}

    def _info(self, doses: np.ndarray) -> dict[str, Any]:
        return {"bis": float(self._env.state_raw[0, _BIS]), "doses_ml": doses.copy(),
                "caseid": int(self._env.caseid[0])}

    def step(self, actions: dict[str, int]):
        if not self.agents:
            raise RuntimeError("the episode has ended; call reset")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"missing actions for agents {missing}")
        a = np.array([[_level_index(ag, actions[ag]) for ag in self.possible_agents]],
                     dtype=np.int64)
        s, r, term, trunc, info = self._env.step(a)
        self._state = s[0]
        agents = self.agents
        obs = {ag: self._state.copy() for ag in agents}
        rew = {ag: float(r[0]) for ag in agents}
        terms = {ag: bool(term[0]) for ag in agents}
        truncs = {ag: bool(trunc[0]) for ag in agents}
        inf = self._info(info["doses_ml"][0])
        infos = {ag: dict(inf) for ag in agents}
        if term[0] or trunc[0]:
            self.agents = []
        return obs, rew, terms, truncs, infos

    def close(self) -> None:
        pass


def _level_index(agent: str, action: Any) -> int:
    """An agent's action as a level index: integers only (``2.7``, ``"3"`` and ``True`` are
    errors, not levels 2, 3 and 1); the range is checked by the levels."""
    a = np.asarray(action)
    if a.ndim != 0 or a.dtype == bool or not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"the action of {agent!r} must be an integer level index, got {action!r}")
    return int(a)
