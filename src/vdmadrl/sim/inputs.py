"""Extra agent inputs: what the agents see besides the encoded state (``TrainConfig.inputs``).

The paper's agents are memoryless: each sees the current encoded state (15,) and its previous
level. A policy of the current state alone cannot tell a patient who has sat at BIS 58 for an
hour from one who just arrived there, and on the true patients the trained agents keep a
steady BIS offset (MDPE +5 to +19 %) that a PID's integral term removes. The options here give
the agents the running error a PID has, and optionally a short history:

* ``features`` (:data:`~vdmadrl.marl.config.AGENT_INPUTS`), appended in the configured order
  to the encoded state; with BIS in points (0-100) and the 30-s step ``dt``:

  ==================== ======================================================================
  ``bis_error``        ``e_t = (BIS_t - 50) / 50``: 0 at the target, +0.9 awake (BIS 95),
                       -1 at BIS 0; > 0 means too light (the sign of :class:`PIDConfig`'s
                       error, :mod:`vdmadrl.eval.policies`)
  ``bis_error_integral`` ``I_t = clip(I_{t-1} + e_t * dt_min / tau_min, -c, c)``, ``I_{-1} =
                       0``, ``dt_min = 0.5``: the running integral of the error in minutes
                       divided by ``tau_min`` (default :data:`INTEGRAL_TAU_MIN` = 10 min), so a
                       constant error ``e`` held for ``tau_min`` minutes gives ``I = e``; a
                       steady offset of +5 BIS points (e = 0.1) over 60 min gives 0.6. Clipped
                       to ``[-c, c]`` (default :data:`INTEGRAL_CLIP` = 1)
  ``bis_error_slope``  ``e_t - e_{t-1}`` per 30-s step (0 at the first record): -0.1 is BIS
                       falling by 5 points in 30 s
  ``time``             hours since the case's first record, ``step * 30 s / 3600 s``
  ==================== ======================================================================

* ``stack = K``: the observations ``[encoded state | features]`` of the last K steps,
  concatenated oldest first (the current one last, as :func:`~vdmadrl.sim.features.
  make_windows` orders them); before the first record the first one repeats.

So an agent sees ``K * (15 + len(features))`` numbers (:meth:`AgentInputs.dim`), and so does
the mixer (the learner's ``state_dim``, the global state).

Why the integral is clipped (anti-windup): every case begins awake (BIS about 95, e = 0.9)
and induction takes minutes, so an unclipped sum starts each case with a large positive
integral that takes far longer to unwind than the error that built it; over a case of several
hours it would also drift to values the training cases never showed, where a network
extrapolates. With ``tau_min = 10`` and ``c = 1`` the integral saturates after 11 min awake
(e = 0.9) or 50 min at BIS 60 (e = 0.2); a persistent offset is still read as a saturated
integral. The BIS error is O(1) by construction, the slope is O(0.1), the time 0-5.

Where they are built, so every consumer sees the same numbers:

* :class:`AgentInputs`: the running state over a batch of cases (``reset``, ``observe``);
* :class:`InputsEnv`: the wrapper of a batched env that appends them (online training,
  :func:`vdmadrl.sim.training.wrap_env`);
* :func:`logged_observations` / :func:`with_logged_inputs`: the same observations for recorded
  cases, by running :class:`AgentInputs` over each run of consecutive pairs (offline training,
  :func:`vdmadrl.sim.training.training_transitions`, and the OPE of the logged test cases);
* :class:`vdmadrl.eval.policies.GreedyAgentPolicy` keeps its own :class:`AgentInputs` in the
  evaluation rollouts (read from the run's ``config.json``).

Recorded cases with a gap in ``step`` (or a pair dropped for a missing value) are several runs
(:attr:`~vdmadrl.sim.features.Pairs.segment`): the integral, the slope and the stack start
again at each run, as the previous action does (:func:`~vdmadrl.sim.spaces.
transitions_from_dataset`); the time still counts from the case's first record.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd

from vdmadrl.checks import within
from vdmadrl.signals import STATE, STEP_S
from vdmadrl.sim.features import STATE_INDEX, _select_split, make_pairs
from vdmadrl.sim.spaces import StateEncoder, Transitions

__all__ = [
    "AGENT_INPUTS",
    "BIS_TARGET",
    "INTEGRAL_CLIP",
    "INTEGRAL_TAU_MIN",
    "AgentInputs",
    "InputsConfig",
    "InputsEnv",
    "logged_observations",
    "with_logged_inputs",
]

AGENT_INPUTS: tuple[str, ...] = ("bis_error", "bis_error_integral", "bis_error_slope", "time")
"""Extra agent inputs (:class:`InputsConfig`): the BIS error ``(BIS - 50) / 50``, its running
integral, its slope over the last step, and the time since the case's first record."""


@dataclasses.dataclass(frozen=True)
class InputsConfig:
    """What each agent sees besides the encoded state and its previous action.

    The paper's agents see the current encoded state only (the defaults). The options add
    memory: :data:`AGENT_INPUTS` features appended to the state, a stack of the last
    ``stack`` observations, or (``LearnerConfig.agent = "gru"``) a recurrent agent.
    """

    features: tuple[str, ...] = ()
    """Any of :data:`AGENT_INPUTS`, appended in this order to the encoded state (definitions
    and scales: :class:`AgentInputs`)."""
    stack: int = 1
    """Observations (state plus features) of the last ``stack`` steps, concatenated (1: the
    current one only); steps before the case's first record repeat the first."""

    def __post_init__(self) -> None:
        bad = sorted(set(self.features) - set(AGENT_INPUTS))
        if bad:
            raise ValueError(f"unknown agent inputs {bad}; known: {list(AGENT_INPUTS)}")
        if len(set(self.features)) != len(self.features):
            raise ValueError(f"agent inputs repeat: {list(self.features)}")
        if self.stack < 1:
            raise ValueError(f"stack must be >= 1, got {self.stack}")
        within("stack", self.stack, 1, 1000)


BIS_TARGET: float = 50.0
"""The BIS the error is measured from (the paper's target), BIS points."""
INTEGRAL_TAU_MIN: float = 10.0
"""Minutes of error that make one unit of the scaled integral (``bis_error_integral``)."""
INTEGRAL_CLIP: float = 1.0
"""The scaled integral is clipped to ``[-INTEGRAL_CLIP, INTEGRAL_CLIP]`` (anti-windup)."""

_BIS = STATE_INDEX["bis"]
_N_STATE = len(STATE)


class AgentInputs:
    """The agents' observation over a batch of B cases: ``[encoded state | features]`` of the
    last ``stack`` steps (see the module docstring for the definitions and scales).

    Args:
        features: any of :data:`~vdmadrl.marl.config.AGENT_INPUTS`, in the order appended.
        stack: K >= 1 observations concatenated, oldest first.
        dt_s: the step, s.
        integral_tau_min: minutes of error per unit of the integral.
        integral_clip: the integral's bound (> 0; ``inf`` for none).

    ``__init__`` only stores; :meth:`reset` starts a batch and :meth:`observe` advances it.
    The running state ends in ``_``.

    Example:
        >>> inp = AgentInputs(("bis_error", "bis_error_integral"), stack=2)
        >>> inp.dim(15)
        34
        >>> raw = np.zeros((1, 15)); raw[0, 4] = 60.0              # BIS 60: e = 0.2
        >>> o = inp.reset(raw, np.zeros((1, 15), np.float32))
        >>> o[0, 15:17].tolist(), o[0, 32:].tolist()             # e, I = 0.2 * 0.5 / 10
        ([0.20000000298023224, 0.009999999776482582], [0.20000000298023224, 0.009999999776482582])
    """

    def __init__(self, features: Sequence[str] = (), stack: int = 1, *, dt_s: float = STEP_S,
                 integral_tau_min: float = INTEGRAL_TAU_MIN,
                 integral_clip: float = INTEGRAL_CLIP) -> None:
        self.features = tuple(features)
        self.stack = stack
        self.dt_s = dt_s
        self.integral_tau_min = integral_tau_min
        self.integral_clip = integral_clip

    @classmethod
    def from_config(cls, config: InputsConfig) -> AgentInputs:
        """From a run's :class:`~vdmadrl.marl.config.InputsConfig` (the module's scales)."""
        return cls(config.features, config.stack)

    @property
    def is_identity(self) -> bool:
        """True when the observation is the encoded state itself (the paper's agents)."""
        return not self.features and self.stack == 1

    def dim(self, base_dim: int = _N_STATE) -> int:
        """The observation width ``stack * (base_dim + len(features))``."""
        return self.stack * (int(base_dim) + len(self.features))

    def _check(self) -> None:
        bad = sorted(set(self.features) - set(AGENT_INPUTS))
        if bad:
            raise ValueError(f"features: unknown agent inputs {bad}; known: {list(AGENT_INPUTS)}")
        if len(set(self.features)) != len(self.features):
            raise ValueError(f"features: agent inputs repeat: {list(self.features)}")
        if not (isinstance(self.stack, int | np.integer) and self.stack >= 1):
            raise ValueError(f"stack must be an integer >= 1, got {self.stack!r}")
        for name in ("dt_s", "integral_tau_min", "integral_clip"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")

    # -- the running state -----------------------------------------------------------------

    def reset(self, state_raw: np.ndarray, encoded: np.ndarray, *,
              elapsed_steps: np.ndarray | int = 0) -> np.ndarray:
        """Start B cases at their first observed record.

        Args:
            state_raw: (B, 15) raw state (physical units, :data:`~vdmadrl.signals.STATE`).
            encoded: (B, S) float32 encoded state (the env's or the encoder's).
            elapsed_steps: (B,) or scalar, steps since the case's first record (0 but for a
                recorded run that starts after a gap); the ``time`` feature counts from it.
        Returns:
            (B, D) float32 observations, D = :meth:`dim` (S).
        """
        self._check()
        raw, enc = self._inputs(state_raw, encoded)
        b = raw.shape[0]
        self.base_dim_ = enc.shape[1]
        e = (raw[:, _BIS] - BIS_TARGET) / BIS_TARGET
        self.error_ = e
        self.integral_ = self._clip(e * self._gain)
        self.slope_ = np.zeros(b)
        steps = np.broadcast_to(np.asarray(elapsed_steps, dtype=np.int64), (b,))
        self.steps_ = steps.copy()
        frame = self._frame(enc)
        self.history_ = np.repeat(frame[:, None, :], self.stack, axis=1)
        return self._observation()

    def observe(self, state_raw: np.ndarray, encoded: np.ndarray,
                active: np.ndarray | None = None) -> np.ndarray:
        """Advance the slots that stepped by one 30-s step.

        Args:
            state_raw: (B, 15) the new raw state.
            encoded: (B, S) float32 the new encoded state.
            active: (B,) bool, the slots that really stepped (``info["active"]`` of the env);
                the others (cases that have ended) keep their observation unchanged. None: all.
        Returns:
            (B, D) float32 observations.
        """
        if not hasattr(self, "history_"):
            raise RuntimeError("AgentInputs.observe before reset")
        raw, enc = self._inputs(state_raw, encoded)
        b = self.history_.shape[0]
        if raw.shape[0] != b or enc.shape[1] != self.base_dim_:
            raise ValueError(f"observe needs ({b}, 15) raw and ({b}, {self.base_dim_}) encoded "
                             f"states (the batch of reset), got {raw.shape} and {enc.shape}")
        act = np.ones(b, bool) if active is None else np.asarray(active, dtype=bool)
        if act.shape != (b,):
            raise ValueError(f"active must have shape ({b},), got {act.shape}")
        e = (raw[:, _BIS] - BIS_TARGET) / BIS_TARGET
        self.slope_ = np.where(act, e - self.error_, self.slope_)
        self.integral_ = np.where(act, self._clip(self.integral_ + e * self._gain),
                                  self.integral_)
        self.error_ = np.where(act, e, self.error_)
        self.steps_ = self.steps_ + act
        frame = self._frame(enc)
        shifted = np.concatenate([self.history_[:, 1:], frame[:, None, :]], axis=1)
        self.history_ = np.where(act[:, None, None], shifted, self.history_)
        return self._observation()

    # -- helpers ---------------------------------------------------------------------------

    @property
    def _gain(self) -> float:
        """Integral units per unit error held for one step: ``dt_min / tau_min``."""
        return (self.dt_s / 60.0) / self.integral_tau_min

    def _clip(self, x: np.ndarray) -> np.ndarray:
        return np.clip(x, -self.integral_clip, self.integral_clip)

    @staticmethod
    def _inputs(state_raw: np.ndarray, encoded: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raw = np.asarray(state_raw, dtype=np.float64)
        enc = np.asarray(encoded, dtype=np.float32)
        if raw.ndim != 2 or raw.shape[1] != _N_STATE:
            raise ValueError(f"state_raw must be (B, {_N_STATE}), got {raw.shape}")
        if enc.ndim != 2 or enc.shape[0] != raw.shape[0]:
            raise ValueError(f"encoded must be (B, S) with B = {raw.shape[0]}, got {enc.shape}")
        return raw, enc

    def _frame(self, enc: np.ndarray) -> np.ndarray:
        """(B, S + F) float32: the encoded state and the features of the current step."""
        values = {"bis_error": self.error_, "bis_error_integral": self.integral_,
                  "bis_error_slope": self.slope_, "time": self.steps_ * self.dt_s / 3600.0}
        cols = [values[f].astype(np.float32)[:, None] for f in self.features]
        return np.concatenate([enc, *cols], axis=1)

    def _observation(self) -> np.ndarray:
        b, k, f = self.history_.shape
        return self.history_.reshape(b, k * f).copy()


# ---------------------------------------------------------------------------------------------
# the env wrapper (online)
# ---------------------------------------------------------------------------------------------


class InputsEnv:
    """A batched env whose observations carry the agents' extra inputs.

    Implements :class:`vdmadrl.marl.online.BatchedEnv` over an env that keeps its raw state
    (``state_raw`` after ``reset``; ``info["state_raw"]`` and ``info["active"]`` after each
    ``step``, as :class:`~vdmadrl.sim.env.BatchedAnesthesiaEnv` does). Rewards, ends, ``info``
    and ``last_actions`` are the inner env's; ``state_dim`` is ``inputs.dim(env.state_dim)``.

    Args:
        env: the inner batched env.
        inputs: the :class:`AgentInputs` (its running state is this wrapper's).
    """

    def __init__(self, env: Any, inputs: AgentInputs) -> None:
        self.env = env
        self.inputs = inputs
        self.n_agents = env.n_agents
        self.n_actions = env.n_actions
        self.batch_size = env.batch_size
        self.state_dim = inputs.dim(env.state_dim)

    @property
    def last_actions(self) -> np.ndarray:
        return self.env.last_actions

    def reset(self, case_ids: np.ndarray, *, seed: int | None = None) -> np.ndarray:
        """(B,) cases -> (B, D) float32 observations of their first records."""
        state = self.env.reset(case_ids, seed=seed)
        return self.inputs.reset(self.env.state_raw, state)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                                  dict]:
        """The inner step; the next state is the (B, D) observation (frozen slots keep theirs)."""
        state, reward, terminated, truncated, info = self.env.step(actions)
        obs = self.inputs.observe(info["state_raw"], state, info["active"])
        return obs, reward, terminated, truncated, info


# ---------------------------------------------------------------------------------------------
# recorded cases (offline training, OPE)
# ---------------------------------------------------------------------------------------------


def logged_observations(df: pd.DataFrame, encoder: StateEncoder, inputs: AgentInputs, *,
                        split: str | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                           np.ndarray]:
    """The agents' observations of recorded cases, row for row with
    :func:`~vdmadrl.sim.spaces.transitions_from_dataset` (same pairs, same order).

    Each run of consecutive pairs (:attr:`~vdmadrl.sim.features.Pairs.segment`) is replayed
    through :class:`AgentInputs` as the env wrapper would see it: ``reset`` at the run's first
    state, ``observe`` at each next state; all runs advance together as one batch, a run that
    has ended being a frozen slot.

    Args:
        df: frame in the dataset schema.
        encoder: the agents' state encoder.
        inputs: the run's inputs.
        split: ``"train"``, ``"test"`` or None (all rows).
    Returns:
        ``state (N, D)``, ``next_state (N, D)`` float32 and the ``caseid, step (N,)`` int64
        of the pairs.
    """
    p = make_pairs(df, "dose", split=split)
    sel = _select_split(df, split)
    first_step = sel.groupby("caseid")["step"].min()
    n = len(p)
    seg = p.segment
    starts = np.flatnonzero(np.r_[True, seg[1:] != seg[:-1]])
    lengths = np.diff(np.r_[starts, n])
    t_max = int(lengths.max())
    elapsed = p.step[starts] - first_step.loc[p.caseid[starts]].to_numpy(np.int64)
    enc_state = encoder.transform(p.state)
    enc_next = encoder.transform(p.next_state)
    d = inputs.dim(encoder.dim)
    obs = np.empty((n, d), np.float32)
    obs_next = np.empty((n, d), np.float32)
    obs[starts] = inputs.reset(p.state[starts], enc_state[starts], elapsed_steps=elapsed)
    for k in range(t_max):
        active = lengths > k
        row = starts + np.minimum(k, lengths - 1)    # a finished run repeats its last pair
        o = inputs.observe(p.next_state[row], enc_next[row], active)
        obs_next[row[active]] = o[active]
        more = lengths > k + 1
        obs[row[more] + 1] = o[more]
    return obs, obs_next, p.caseid, p.step


def with_logged_inputs(transitions: Transitions, df: pd.DataFrame, encoder: StateEncoder,
                       inputs: AgentInputs, *, split: str | None = None) -> Transitions:
    """``transitions`` (of ``df``, ``split``) with ``state`` and ``next_state`` replaced by the
    agents' observations (:func:`logged_observations`); the rest unchanged."""
    if inputs.is_identity:
        return transitions
    obs, obs_next, caseid, step = logged_observations(df, encoder, inputs, split=split)
    if not (np.array_equal(caseid, transitions.caseid) and np.array_equal(step, transitions.step)):
        raise ValueError("the transitions are not those of this frame and split")
    return dataclasses.replace(transitions, state=obs, next_state=obs_next)
