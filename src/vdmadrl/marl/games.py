"""Small games with known answers, for verifying the mixers and the training loops.

* One-step matrix games (payoff rows = agent 0's action, columns = agent 1's), with the
  uniform-exploration data set of every joint action (``matrix_game_batch``).
* The QMIX paper's two-step game (Rashid et al. 2018): VDN's greedy return is 7, QMIX's 8.
* :class:`ToyBatchedEnv`: a tiny deterministic batched env following
  :class:`vdmadrl.marl.online.BatchedEnv`, with cases of different lengths; used by the
  online-loop tests and the throughput benchmark until the patient env exists.

Payoffs, their sources and the expected outcomes: ``docs/references.md`` §M4.
"""

from __future__ import annotations

import numpy as np
import torch

from vdmadrl.marl.buffer import TransitionBatch

__all__ = [
    "ADDITIVE",
    "CLIMBING",
    "NONMONOTONIC",
    "ToyBatchedEnv",
    "matrix_game_batch",
    "two_step_batch",
    "two_step_greedy_return",
]

NONMONOTONIC = np.array([[8.0, -12.0, -12.0], [-12.0, 0.0, 0.0], [-12.0, 0.0, 0.0]])
"""QTRAN paper's non-monotonic game; optimum (0, 0) = 8."""
CLIMBING = np.array([[11.0, -30.0, 0.0], [-30.0, 7.0, 0.0], [0.0, 6.0, 5.0]])
"""Claus & Boutilier's climbing game; optimum (0, 0) = 11."""
ADDITIVE = np.array([[1.0, 4.0, 2.0], [0.0, 3.0, 1.0], [2.0, 5.0, 3.0]])
"""Additive (row + column) game; optimum (2, 1) = 5."""

_GAME_STATE = torch.ones(1, 1)


def matrix_game_batch(payoff: np.ndarray, *, repeat: int = 1) -> TransitionBatch:
    """Every joint action of a 2-agent one-step game once (times ``repeat``): uniform data.

    The state is the constant ``[1.0]`` (``S = 1``), there is no previous action (-1) and
    every transition is terminal with the payoff as reward. Row-major order:
    joint action ``(i, j)`` is row ``i * K + j``.
    """
    payoff = np.asarray(payoff, dtype=np.float32)
    if payoff.ndim != 2 or payoff.shape[0] != payoff.shape[1]:
        raise ValueError(f"payoff must be a square (K, K) matrix, got shape {payoff.shape}")
    k = payoff.shape[0]
    i, j = np.meshgrid(np.arange(k), np.arange(k), indexing="ij")
    actions = np.stack([i.ravel(), j.ravel()], axis=1).repeat(repeat, axis=0)
    m = actions.shape[0]
    return TransitionBatch.from_numpy(
        state=np.ones((m, 1)), actions=actions, last_actions=np.full((m, 2), -1),
        reward=payoff[actions[:, 0], actions[:, 1]], next_state=np.ones((m, 1)),
        terminated=np.ones(m, bool), truncated=np.zeros(m, bool))


# --------------------------------------------------------------------------- two-step game
_S1, _S2A, _S2B = np.eye(3, dtype=np.float32)
_PAYOFF_2B = np.array([[0.0, 1.0], [1.0, 8.0]])


def two_step_batch() -> TransitionBatch:
    """Uniform-exploration data of the QMIX two-step game: 16 episodes, 32 transitions.

    State = one-hot of (1, 2A, 2B). In state 1 agent 0's action picks 2A (0) or 2B (1),
    reward 0, not terminal. 2A pays 7 for every joint action; 2B pays ``[[0, 1], [1, 8]]``;
    both end the episode. Each of the 4 x 4 (first, second) joint-action pairs is one
    episode, so state 1 and stage 2 are equally represented.
    """
    rows: dict[str, list] = {k: [] for k in ("state", "actions", "last_actions", "reward",
                                             "next_state", "terminated", "truncated")}

    def add(s, a, last, r, s2, term):
        for k, v in zip(rows, (s, a, last, r, s2, term, False), strict=True):
            rows[k].append(v)

    for u1 in ((0, 0), (0, 1), (1, 0), (1, 1)):
        nxt = _S2A if u1[0] == 0 else _S2B
        for u2 in ((0, 0), (0, 1), (1, 0), (1, 1)):
            add(_S1, u1, (-1, -1), 0.0, nxt, False)
            r = 7.0 if u1[0] == 0 else _PAYOFF_2B[u2]
            add(nxt, u2, u1, r, nxt, True)
    return TransitionBatch.from_numpy(**{k: np.array(v) for k, v in rows.items()})


def two_step_greedy_return(greedy) -> float:
    """Return of the greedy policy in the two-step game (undiscounted, 7 or 8 at best).

    Args:
        greedy: callable ``(state (1, S) tensor, last_actions (1, N) tensor) -> (1, N)``
            actions, e.g. ``Learner.greedy_actions``.
    """
    u1 = greedy(torch.from_numpy(_S1[None]), torch.full((1, 2), -1))[0].tolist()
    if u1[0] == 0:
        return 7.0
    u2 = greedy(torch.from_numpy(_S2B[None]), torch.tensor([u1]))[0].tolist()
    return float(_PAYOFF_2B[u2[0], u2[1]])


# --------------------------------------------------------------------------- toy batched env
class ToyBatchedEnv:
    """A deterministic toy "dosing" env with the :class:`~vdmadrl.marl.online.BatchedEnv` API.

    Each slot holds a level ``x`` that decays (``x <- 0.8 x``) and rises with both agents'
    actions (``+ 0.1 (a_0 + a_1)``); the shared reward is ``exp(-(x - x_target)^2 / 0.08)``.
    State (S = 3): ``[x, x_target, t / length]``. Case ``c`` lasts ``min_len + c % span`` steps
    and starts at ``x = 0.1 * (c % 3)`` plus seeded noise; the end of a case is a time limit
    (``truncated``); after it the slot is frozen and keeps reporting ``truncated`` with zero
    reward (to be masked by the caller). ``terminated`` is never set. The previous action of
    every slot is 0 after a reset.

    Args:
        batch_size: B slots stepped together.
        n_actions: K levels per agent.
        min_len, span: case-length range ``[min_len, min_len + span)``.
        x_target: the level that earns the full reward.
    """

    n_agents = 2
    state_dim = 3

    def __init__(self, batch_size: int = 4, *, n_actions: int = 3, min_len: int = 4,
                 span: int = 5, x_target: float = 0.5):
        if batch_size < 1 or n_actions < 1 or min_len < 1 or span < 1:
            raise ValueError("batch_size, n_actions, min_len and span must be >= 1")
        self.batch_size, self.n_actions = batch_size, n_actions
        self.min_len, self.span, self.x_target = min_len, span, x_target
        self._x = np.zeros(batch_size)
        self._t = np.zeros(batch_size, dtype=np.int64)
        self._len = np.ones(batch_size, dtype=np.int64)
        self.last_actions = np.zeros((batch_size, self.n_agents), dtype=np.int64)

    def case_length(self, case_ids: np.ndarray) -> np.ndarray:
        """Number of steps of each case."""
        return self.min_len + np.asarray(case_ids, dtype=np.int64) % self.span

    def _state(self) -> np.ndarray:
        return np.stack([self._x, np.full(self.batch_size, self.x_target),
                         self._t / self._len], axis=1).astype(np.float32)

    def reset(self, case_ids: np.ndarray, *, seed: int | None = None) -> np.ndarray:
        case_ids = np.asarray(case_ids, dtype=np.int64)
        if case_ids.shape != (self.batch_size,):
            raise ValueError(f"case_ids must be ({self.batch_size},), got {case_ids.shape}")
        rng = np.random.default_rng(seed)
        self._x = 0.1 * (case_ids % 3) + 0.01 * rng.standard_normal(self.batch_size)
        self._t = np.zeros(self.batch_size, dtype=np.int64)
        self._len = self.case_length(case_ids)
        self.last_actions = np.zeros((self.batch_size, self.n_agents), dtype=np.int64)
        return self._state()

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        actions = np.asarray(actions)
        if actions.shape != (self.batch_size, self.n_agents):
            raise ValueError(f"actions must be ({self.batch_size}, {self.n_agents}), got {actions.shape}")
        if actions.min() < 0 or actions.max() >= self.n_actions:
            raise ValueError(f"actions must be in [0, {self.n_actions})")
        live = self._t < self._len
        x_new = 0.8 * self._x + 0.1 * actions.sum(axis=1)
        self._x = np.where(live, x_new, self._x)
        reward = np.where(live, np.exp(-((self._x - self.x_target) ** 2) / 0.08), 0.0)
        self._t = np.where(live, self._t + 1, self._t)
        self.last_actions = np.where(live[:, None], actions, self.last_actions).astype(np.int64)
        truncated = self._t >= self._len
        terminated = np.zeros(self.batch_size, dtype=bool)
        return self._state(), reward.astype(np.float32), terminated, truncated, {}
