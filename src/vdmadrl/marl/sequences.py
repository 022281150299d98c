"""Sequence replay for recurrent agents: fixed-length chunks of episodes with burn-in.

A recurrent agent's Q values at step ``t`` depend on its hidden state, i.e. on the whole
episode so far, so it trains on **chunks** of ``L = sequence_length`` consecutive steps of
one episode (never across two: the hidden state is zero at an episode's start), unrolled
from a zero hidden state. A chunk that starts inside an episode first runs ``b = burn_in``
steps that only warm up the hidden state: no loss, no gradient (R2D2, Kapturowski et al.
2019, "zero start state + burn-in"). A chunk at an episode's start has no burn-in: its zero
start state is the true one.

Layout (:func:`chunk_layout`): chunk ``k`` of an episode of ``T`` steps starts at
``k (L - b)``; chunk 0 trains steps ``[0, L)``, chunk ``k >= 1`` warms on
``[k (L - b), k (L - b) + b)`` and trains ``[k (L - b) + b, (k + 1)(L - b) + b)``. So
consecutive chunks overlap by ``b`` steps and every step of the episode is trained in
exactly one chunk. The last chunk is padded past the episode's end (the padding repeats its
last step and is masked, ``filled`` False).

* :class:`SequenceBatch`: ``(B, L, ...)`` chunks for :meth:`RecurrentLearner.update`;
* :class:`SequenceSet`: offline, the recorded cases' transitions cut into episodes by
  ``caseid`` and ``step`` (and by the ``truncated`` end of each recorded segment);
* :class:`SequenceBuffer`: online, a ring of whole episodes, filled by the rollout's
  per-step blocks (each row names its episode).

Sampling: ``batch_size`` chunks uniformly with replacement from a caller-owned generator
(pymarl samples whole episodes uniformly). ``batch_size`` counts chunks, not transitions.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from vdmadrl.marl.buffer import _FIELDS, TransitionBatch, _validate_arrays

__all__ = ["SequenceBatch", "SequenceBuffer", "SequenceSet", "chunk_layout", "episode_starts"]


def chunk_layout(lengths: np.ndarray, sequence_length: int,
                 burn_in: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The chunks of episodes of the given lengths (see the module docstring).

    Args:
        lengths: ``(E,)`` steps of each episode (>= 1).
        sequence_length: L.
        burn_in: b, ``0 <= b < L``.
    Returns:
        ``episode (C,)``, ``start (C,)`` (step within the episode) and ``burn (C,)`` (0 for a
        chunk at the episode's start, else b), int64, episodes in order.

    Example:
        >>> ep, start, burn = chunk_layout(np.array([10]), 4, 1)
        >>> start.tolist(), burn.tolist()   # trains 0-3, 4-6, 7-9
        ([0, 3, 6], [0, 1, 1])
    """
    lengths = np.asarray(lengths, dtype=np.int64)
    if sequence_length < 1 or not 0 <= burn_in < sequence_length:
        raise ValueError(f"need sequence_length >= 1 and 0 <= burn_in < sequence_length, got "
                         f"{sequence_length}, {burn_in}")
    if lengths.ndim != 1 or (lengths.size and lengths.min() < 1):
        raise ValueError(f"lengths must be a 1-D array of values >= 1, got {lengths}")
    stride = sequence_length - burn_in
    # chunk k >= 1 exists while its trained part starts inside the episode: k*stride + b < T
    n = 1 + np.maximum(0, -(-(lengths - burn_in) // stride) - 1)
    episode = np.repeat(np.arange(lengths.size), n)
    first = np.concatenate([[0], np.cumsum(n)[:-1]]).astype(np.int64)
    k = np.arange(episode.size) - np.repeat(first, n)
    start = k * stride
    burn = np.where(k == 0, 0, burn_in)
    return episode.astype(np.int64), start.astype(np.int64), burn.astype(np.int64)


def episode_starts(caseid: np.ndarray, step: np.ndarray, terminated: np.ndarray,
                   truncated: np.ndarray) -> np.ndarray:
    """``(T,)`` bool: rows that start an episode of the recorded transitions.

    A row starts an episode at the first row, where the case changes, where the step is
    not the previous one plus 1 (a gap) and after a row that ended an episode
    (``terminated`` or ``truncated``: the end of a recorded segment).

    Raises:
        ValueError: a case's rows are not contiguous or not in increasing step order.
    """
    caseid, step = np.asarray(caseid), np.asarray(step, dtype=np.int64)
    t = caseid.shape[0]
    for name, v in (("step", step), ("terminated", terminated), ("truncated", truncated)):
        if np.shape(v) != (t,):
            raise ValueError(f"{name} must have shape ({t},), got {np.shape(v)}")
    if caseid.ndim != 1:
        raise ValueError(f"caseid must be 1-D, got shape {caseid.shape}")
    new_case = np.ones(t, dtype=bool)
    new_case[1:] = caseid[1:] != caseid[:-1]
    if len(np.unique(caseid)) != int(new_case.sum()):
        raise ValueError("the rows of each case must be contiguous (sort by caseid, step)")
    same = ~new_case[1:]
    if np.any(step[1:][same] <= step[:-1][same]):
        raise ValueError("the steps of each case must increase (sort by caseid, step)")
    start = new_case.copy()
    ended = np.asarray(terminated, bool) | np.asarray(truncated, bool)
    start[1:] |= (step[1:] != step[:-1] + 1) | ended[:-1]
    return start


@dataclass(frozen=True)
class SequenceBatch:
    """A minibatch of B chunks of L steps (torch tensors, CPU).

    Attributes:
        state, next_state: ``(B, L, S)`` float32.
        actions, last_actions: ``(B, L, N)`` int64 (last_actions -1 = none).
        reward: ``(B, L)`` float32.
        terminated, truncated: ``(B, L)`` bool.
        filled: ``(B, L)`` bool, steps inside the episode (False: padding after its end).
        burn_in: ``(B,)`` int64, warm-up steps of each chunk (no loss, no gradient).
    """

    state: torch.Tensor
    actions: torch.Tensor
    last_actions: torch.Tensor
    reward: torch.Tensor
    next_state: torch.Tensor
    terminated: torch.Tensor
    truncated: torch.Tensor
    filled: torch.Tensor
    burn_in: torch.Tensor

    def __post_init__(self) -> None:
        if self.state.ndim != 3:
            raise ValueError(f"state must be (B, L, S), got {tuple(self.state.shape)}")
        b, n_steps, s = self.state.shape
        if self.actions.ndim != 3 or self.actions.shape[:2] != (b, n_steps):
            raise ValueError(f"actions must be (B={b}, L={n_steps}, N), got {tuple(self.actions.shape)}")
        n = self.actions.shape[2]
        expect = {"last_actions": (b, n_steps, n), "reward": (b, n_steps), "next_state": (b, n_steps, s),
                  "terminated": (b, n_steps), "truncated": (b, n_steps), "filled": (b, n_steps), "burn_in": (b,)}
        for name, shape in expect.items():
            if tuple(getattr(self, name).shape) != shape:
                raise ValueError(f"{name} must have shape {shape}, got "
                                 f"{tuple(getattr(self, name).shape)}")
        for name in ("actions", "last_actions", "burn_in"):
            if getattr(self, name).dtype != torch.int64:
                raise ValueError(f"{name} must be int64, got {getattr(self, name).dtype}")
        for name in ("terminated", "truncated", "filled"):
            if getattr(self, name).dtype != torch.bool:
                raise ValueError(f"{name} must be bool, got {getattr(self, name).dtype}")
        for name in ("state", "reward", "next_state"):
            if not getattr(self, name).is_floating_point():
                raise ValueError(f"{name} must be floating point, got {getattr(self, name).dtype}")
        if b and (int(self.burn_in.min()) < 0 or int(self.burn_in.max()) >= n_steps):
            raise ValueError(f"burn_in must be in [0, L={n_steps})")

    def __len__(self) -> int:
        return int(self.state.shape[0])

    @property
    def sequence_length(self) -> int:
        return int(self.state.shape[1])

    @property
    def mask(self) -> torch.Tensor:
        """``(B, L)`` float32: 1 where a loss is taken (inside the episode, after burn-in)."""
        steps = torch.arange(self.sequence_length).unsqueeze(0)
        return (self.filled & (steps >= self.burn_in.unsqueeze(1))).to(torch.float32)

    @classmethod
    def from_steps(cls, batch: TransitionBatch, sequence_length: int) -> SequenceBatch:
        """Whole episodes of ``sequence_length`` steps laid out one after the other in a
        :class:`TransitionBatch` (e.g. :func:`vdmadrl.marl.games.matrix_game_batch`: episodes
        of 1 step; ``two_step_batch``: of 2) as chunks without burn-in."""
        m = len(batch)
        if sequence_length < 1 or m % sequence_length:
            raise ValueError(f"{m} transitions are not whole episodes of {sequence_length} steps")
        b = m // sequence_length

        def seq(t: torch.Tensor) -> torch.Tensor:
            return t.reshape(b, sequence_length, *t.shape[1:])

        filled = torch.ones(b, sequence_length, dtype=torch.bool)
        if batch.mask is not None:
            filled = seq(batch.mask > 0)
        return cls(**{k: seq(getattr(batch, k)) for k in _FIELDS}, filled=filled,
                   burn_in=torch.zeros(b, dtype=torch.int64))


def _gather(arrays: dict[str, np.ndarray], rows: np.ndarray, filled: np.ndarray,
            burn: np.ndarray) -> SequenceBatch:
    """Chunks from flat arrays: ``rows (B, L)`` indices (padding already clamped)."""
    return SequenceBatch(**{k: torch.from_numpy(arrays[k][rows]) for k in _FIELDS},
                         filled=torch.from_numpy(filled), burn_in=torch.from_numpy(burn))


def _check_lengths(sequence_length: int, burn_in: int) -> None:
    if sequence_length < 1 or not 0 <= burn_in < sequence_length:
        raise ValueError(f"need sequence_length >= 1 and 0 <= burn_in < sequence_length, got "
                         f"sequence_length={sequence_length}, burn_in={burn_in}")


class SequenceSet:
    """Offline transitions cut into episodes and chunks (the recorded cases).

    Args:
        state, actions, last_actions, reward, next_state, terminated, truncated: as
            :class:`~vdmadrl.marl.buffer.TransitionSet` (``(T, ...)`` arrays).
        caseid, step: ``(T,)``, the case and the step of each row; rows of a case
            contiguous and in step order (:func:`episode_starts` cuts the episodes).
        sequence_length, burn_in: the chunk layout (``LearnerConfig`` fields).
    """

    def __init__(self, state: np.ndarray, actions: np.ndarray, last_actions: np.ndarray,
                 reward: np.ndarray, next_state: np.ndarray, terminated: np.ndarray,
                 truncated: np.ndarray, *, caseid: np.ndarray, step: np.ndarray,
                 sequence_length: int, burn_in: int):
        _check_lengths(sequence_length, burn_in)
        self._arrays = _validate_arrays(state, actions, last_actions, reward, next_state,
                                        terminated, truncated)
        if len(self) == 0:
            raise ValueError("a SequenceSet needs at least one transition")
        self.sequence_length, self.burn_in = sequence_length, burn_in
        first = np.flatnonzero(episode_starts(caseid, step, self._arrays["terminated"],
                                              self._arrays["truncated"]))
        self.episode_offsets = first.astype(np.int64)
        """``(E,)`` first row of each episode."""
        self.episode_lengths = np.diff(np.append(first, len(self))).astype(np.int64)
        """``(E,)`` steps of each episode."""
        self._chunks = chunk_layout(self.episode_lengths, sequence_length, burn_in)

    @classmethod
    def from_transitions(cls, transitions: Any, *, sequence_length: int,
                         burn_in: int) -> SequenceSet:
        """From a mapping or an object with ``as_dict()`` holding the seven transition fields
        plus ``caseid`` and ``step`` (``vdmadrl.sim.spaces.Transitions``)."""
        d = transitions.as_dict() if hasattr(transitions, "as_dict") else dict(transitions)
        missing = [k for k in (*_FIELDS, "caseid", "step") if k not in d]
        if missing:
            raise ValueError(f"transitions lack the field(s) {missing} (a recurrent agent "
                             "needs caseid and step to cut episodes)")
        return cls(**{k: d[k] for k in _FIELDS}, caseid=d["caseid"], step=d["step"],
                   sequence_length=sequence_length, burn_in=burn_in)

    def __len__(self) -> int:
        return int(self._arrays["state"].shape[0])

    @property
    def n_chunks(self) -> int:
        return int(self._chunks[0].size)

    @property
    def n_agents(self) -> int:
        return int(self._arrays["actions"].shape[1])

    @property
    def state_dim(self) -> int:
        return int(self._arrays["state"].shape[1])

    @property
    def max_action(self) -> int:
        """Largest action index present."""
        return int(self._arrays["actions"].max())

    def chunks(self, indices: np.ndarray | None = None) -> SequenceBatch:
        """The chunks at ``indices`` (all when None), in :func:`chunk_layout` order."""
        ep, start, burn = self._chunks
        c = np.arange(ep.size) if indices is None else np.asarray(indices, dtype=np.int64)
        pos = start[c, None] + np.arange(self.sequence_length)[None, :]       # (B, L)
        length = self.episode_lengths[ep[c], None]
        filled = pos < length
        rows = self.episode_offsets[ep[c], None] + np.minimum(pos, length - 1)
        return _gather(self._arrays, rows, filled, burn[c])

    def sample(self, batch_size: int, rng: np.random.Generator) -> SequenceBatch:
        """``batch_size`` chunks drawn uniformly with replacement."""
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        return self.chunks(rng.integers(0, self.n_chunks, size=batch_size))


class SequenceBuffer:
    """Ring buffer of whole episodes for online training with recurrent agents.

    :meth:`add` takes the rollout's blocks of rows as :class:`~vdmadrl.marl.buffer.ReplayBuffer`
    does, plus ``episode`` (the global index of each row's episode). Rows are held per
    episode until the one that ends it (``terminated`` or ``truncated``); then the whole
    episode is written contiguously, evicting the oldest episodes when it does not fit.
    ``len`` counts the transitions of the stored (finished) episodes.

    Args:
        capacity: maximum number of stored transitions.
        state_dim, n_agents: S, N.
        sequence_length, burn_in: the chunk layout (``LearnerConfig`` fields).
    """

    needs_episode = True
    """``add`` takes each row's episode (the online rounds pass it)."""

    def __init__(self, capacity: int, state_dim: int, n_agents: int, *, sequence_length: int,
                 burn_in: int):
        if capacity < 1 or state_dim < 1 or n_agents < 1:
            raise ValueError("capacity, state_dim and n_agents must be >= 1")
        _check_lengths(sequence_length, burn_in)
        self.capacity, self.state_dim, self.n_agents = capacity, state_dim, n_agents
        self.sequence_length, self.burn_in = sequence_length, burn_in
        self._arrays = {
            "state": np.zeros((capacity, state_dim), np.float32),
            "actions": np.zeros((capacity, n_agents), np.int64),
            "last_actions": np.zeros((capacity, n_agents), np.int64),
            "reward": np.zeros(capacity, np.float32),
            "next_state": np.zeros((capacity, state_dim), np.float32),
            "terminated": np.zeros(capacity, bool),
            "truncated": np.zeros(capacity, bool),
        }
        self._episodes: deque[tuple[int, int]] = deque()   # (first ring row, length), FIFO
        self._next = 0
        self._size = 0
        self._open: dict[int, list[dict[str, np.ndarray]]] = {}
        self._table: tuple[np.ndarray, ...] | None = None

    def __len__(self) -> int:
        return self._size

    @property
    def n_episodes(self) -> int:
        return len(self._episodes)

    @property
    def open_episodes(self) -> int:
        """Episodes with rows added but not yet ended."""
        return len(self._open)

    def add(self, *, episode: np.ndarray, state: np.ndarray, actions: np.ndarray,
            last_actions: np.ndarray, reward: np.ndarray, next_state: np.ndarray,
            terminated: np.ndarray, truncated: np.ndarray) -> None:
        """Append a block of ``M`` rows, one step of ``M`` running episodes (``episode (M,)``
        names each row's episode; each episode's rows must come in step order)."""
        rows = _validate_arrays(state, actions, last_actions, reward, next_state, terminated,
                                truncated)
        m = rows["state"].shape[0]
        episode = np.asarray(episode, dtype=np.int64)
        if episode.shape != (m,):
            raise ValueError(f"episode must have shape ({m},), got {episode.shape}")
        if len(np.unique(episode)) != m:
            raise ValueError("a block holds at most one row per episode")
        if rows["state"].shape[1] != self.state_dim or rows["actions"].shape[1] != self.n_agents:
            raise ValueError(f"expected state (M, {self.state_dim}) and actions (M, {self.n_agents})"
                             f", got {rows['state'].shape} and {rows['actions'].shape}")
        ends = rows["terminated"] | rows["truncated"]
        for i, e in enumerate(episode.tolist()):
            self._open.setdefault(e, []).append({k: v[i] for k, v in rows.items()})
            if ends[i]:
                self._store({k: np.stack([r[k] for r in self._open[e]])
                             for k in _FIELDS})
                del self._open[e]

    def _store(self, ep: dict[str, np.ndarray]) -> None:
        m = ep["state"].shape[0]
        if m > self.capacity:
            raise ValueError(f"an episode of {m} steps does not fit a buffer of capacity "
                             f"{self.capacity}")
        while self._size + m > self.capacity:
            _, old = self._episodes.popleft()
            self._size -= old
        idx = (self._next + np.arange(m)) % self.capacity
        for k in _FIELDS:
            self._arrays[k][idx] = ep[k]
        self._episodes.append((self._next, m))
        self._next = int((self._next + m) % self.capacity)
        self._size += m
        self._table = None

    def _chunk_table(self) -> tuple[np.ndarray, ...]:
        if self._table is None:
            first = np.array([f for f, _ in self._episodes], dtype=np.int64)
            length = np.array([n for _, n in self._episodes], dtype=np.int64)
            ep, start, burn = chunk_layout(length, self.sequence_length, self.burn_in)
            self._table = (first[ep], length[ep], start, burn)
        return self._table

    @property
    def n_chunks(self) -> int:
        return int(self._chunk_table()[0].size)

    def sample(self, batch_size: int, rng: np.random.Generator) -> SequenceBatch:
        """``batch_size`` chunks of the stored episodes, uniformly with replacement."""
        if self._size == 0:
            raise ValueError("cannot sample from an empty sequence buffer (no finished episode)")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        return self.chunks(rng.integers(0, self.n_chunks, size=batch_size))

    def chunks(self, indices: np.ndarray | None = None) -> SequenceBatch:
        """The chunks at ``indices`` (all when None): stored episodes oldest first, each in
        :func:`chunk_layout` order."""
        first, length, start, burn = self._chunk_table()
        c = np.arange(first.size) if indices is None else np.asarray(indices, dtype=np.int64)
        pos = start[c, None] + np.arange(self.sequence_length)[None, :]
        filled = pos < length[c, None]
        rows = (first[c, None] + np.minimum(pos, length[c, None] - 1)) % self.capacity
        return _gather(self._arrays, rows, filled, burn[c])

    def state_dict(self) -> dict[str, Any]:
        """The stored episodes, oldest first, as tensors (``torch.save``-able).

        Raises:
            ValueError: an episode is still open (save at a round's end).
        """
        if self._open:
            raise ValueError(f"{len(self._open)} episode(s) still open: save the buffer "
                             "between rounds")
        rows = np.concatenate([(f + np.arange(n)) % self.capacity for f, n in self._episodes]
                              ) if self._episodes else np.zeros(0, np.int64)
        return {"capacity": self.capacity, "sequence_length": self.sequence_length,
                "burn_in": self.burn_in,
                "lengths": torch.tensor([n for _, n in self._episodes], dtype=torch.int64),
                **{k: torch.from_numpy(self._arrays[k][rows].copy()) for k in _FIELDS}}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for name in ("capacity", "sequence_length", "burn_in"):
            if int(state[name]) != getattr(self, name):
                raise ValueError(f"sequence buffer {name} mismatch: saved {state[name]}, "
                                 f"this buffer {getattr(self, name)}")
        lengths = state["lengths"].numpy().astype(np.int64)
        n = int(lengths.sum())
        for k in _FIELDS:
            v = state[k].numpy()
            if v.shape != (n, *self._arrays[k].shape[1:]):
                raise ValueError(f"sequence buffer field {k} has shape {v.shape}, expected "
                                 f"({n},) + {self._arrays[k].shape[1:]}")
            self._arrays[k][:n] = v
        offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
        self._episodes = deque(zip(offsets.tolist(), lengths.tolist(), strict=True))
        self._size, self._next = n, n % self.capacity
        self._open, self._table = {}, None
