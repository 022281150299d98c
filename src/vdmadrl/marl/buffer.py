"""Replay buffer (online) and transition set (offline), sharing one batch type.

A transition is ``(s_t, u_t, u_{t-1}, r_t, s_{t+1}, terminated, truncated)``:

* ``u_{t-1}`` (``last_actions``) is the agents' input at ``t``; at ``t+1`` their input is
  ``u_t``, so no second last-action field is needed. At a case's first step it is level 0
  (0 mL: nothing was infused before; the convention of ``vdmadrl.sim.features``) or ``-1``
  ("no previous action", an all-zero one-hot; used by the matrix games).
* ``terminated`` and ``truncated`` stay separate: only ``terminated`` stops bootstrapping;
  the end of a recorded case is a time limit (``truncated``).

Sampling is uniform with replacement from a caller-owned ``numpy.random.Generator``, so the
training loop decides the randomness and can save it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import torch

__all__ = ["NStepReplayBuffer", "ReplayBuffer", "TransitionBatch", "TransitionSet",
           "n_step_transitions"]

_FIELDS = ("state", "actions", "last_actions", "reward", "next_state", "terminated", "truncated")


@dataclass(frozen=True)
class TransitionBatch:
    """A minibatch of transitions (torch tensors, CPU).

    Attributes:
        state: ``(B, S)`` float32, normalised.
        actions: ``(B, N)`` int64 action-level indices.
        last_actions: ``(B, N)`` int64, previous actions (-1 = none).
        reward: ``(B,)`` float32.
        next_state: ``(B, S)`` float32.
        terminated: ``(B,)`` bool, true MDP end (no bootstrap).
        truncated: ``(B,)`` bool, time-limit end (bootstraps).
        mask: ``(B,)`` float32, 1 = valid sample; None = all valid.
        discount: ``(B,)`` float32, the factor of the bootstrap: ``gamma**h`` for an
            ``h``-step transition (:func:`n_step_transitions`); None: one-step transitions,
            whose factor is the learner's ``gamma``.
        weight: ``(B,)`` float32, prioritized replay's importance-sampling weights
            (:class:`ReplayBuffer` with ``priority_alpha > 0``); None: uniform replay.
    """

    state: torch.Tensor
    actions: torch.Tensor
    last_actions: torch.Tensor
    reward: torch.Tensor
    next_state: torch.Tensor
    terminated: torch.Tensor
    truncated: torch.Tensor
    mask: torch.Tensor | None = None
    discount: torch.Tensor | None = None
    weight: torch.Tensor | None = None

    def __post_init__(self) -> None:
        if self.state.ndim != 2:
            raise ValueError(f"state must be (B, S), got {tuple(self.state.shape)}")
        b, s = self.state.shape
        if self.actions.ndim != 2 or self.actions.shape[0] != b:
            raise ValueError(f"actions must be (B={b}, N), got {tuple(self.actions.shape)}")
        n = self.actions.shape[1]
        expect = {"state": (b, s), "actions": (b, n), "last_actions": (b, n), "reward": (b,),
                  "next_state": (b, s), "terminated": (b,), "truncated": (b,)}
        for name in ("mask", "discount", "weight"):
            if getattr(self, name) is not None:
                expect[name] = (b,)
        for name, shape in expect.items():
            t = getattr(self, name)
            if tuple(t.shape) != shape:
                raise ValueError(f"{name} must have shape {shape}, got {tuple(t.shape)}")
        for name in ("actions", "last_actions"):
            if getattr(self, name).dtype != torch.int64:
                raise ValueError(f"{name} must be int64, got {getattr(self, name).dtype}")
        for name in ("terminated", "truncated"):
            if getattr(self, name).dtype != torch.bool:
                raise ValueError(f"{name} must be bool, got {getattr(self, name).dtype}")
        for name in ("state", "reward", "next_state"):
            if not getattr(self, name).is_floating_point():
                raise ValueError(f"{name} must be floating point, got {getattr(self, name).dtype}")
        for name in ("discount", "weight"):
            t = getattr(self, name)
            if t is not None and not t.is_floating_point():
                raise ValueError(f"{name} must be floating point, got {t.dtype}")

    def __len__(self) -> int:
        return int(self.state.shape[0])

    @classmethod
    def from_numpy(cls, **arrays: np.ndarray) -> TransitionBatch:
        """Build from numpy arrays with the field names (converted to the right dtypes)."""
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(arrays) - names)
        if unknown:
            raise ValueError(f"unknown TransitionBatch fields {unknown}")
        conv: dict[str, Any] = {}
        for k, v in arrays.items():
            if v is None:
                conv[k] = None
            elif k in ("actions", "last_actions"):
                conv[k] = torch.as_tensor(np.asarray(v, dtype=np.int64))
            elif k in ("terminated", "truncated"):
                conv[k] = torch.as_tensor(np.asarray(v, dtype=bool))
            else:
                conv[k] = torch.as_tensor(np.asarray(v, dtype=np.float32))
        return cls(**conv)


def _validate_arrays(state: np.ndarray, actions: np.ndarray, last_actions: np.ndarray,
                     reward: np.ndarray, next_state: np.ndarray, terminated: np.ndarray,
                     truncated: np.ndarray) -> dict[str, np.ndarray]:
    state = np.asarray(state, dtype=np.float32)
    if state.ndim != 2:
        raise ValueError(f"state must be (T, S), got shape {state.shape}")
    t, s = state.shape
    actions_i = np.asarray(actions)
    if actions_i.ndim != 2 or actions_i.shape[0] != t:
        raise ValueError(f"actions must be (T={t}, N), got shape {actions_i.shape}")
    if not np.issubdtype(actions_i.dtype, np.integer):
        raise ValueError(f"actions must be integer action-level indices, got {actions_i.dtype}")
    if actions_i.size and actions_i.min() < 0:
        raise ValueError("actions must be >= 0")
    n = actions_i.shape[1]
    out = {
        "state": state,
        "actions": actions_i.astype(np.int64),
        "last_actions": np.asarray(last_actions, dtype=np.int64),
        "reward": np.asarray(reward, dtype=np.float32),
        "next_state": np.asarray(next_state, dtype=np.float32),
        "terminated": np.asarray(terminated),
        "truncated": np.asarray(truncated),
    }
    expect = {"last_actions": (t, n), "reward": (t,), "next_state": (t, s), "terminated": (t,),
              "truncated": (t,)}
    for k, shape in expect.items():
        if out[k].shape != shape:
            raise ValueError(f"{k} must have shape {shape}, got {out[k].shape}")
    for k in ("terminated", "truncated"):
        if out[k].dtype != np.bool_:
            raise ValueError(f"{k} must be bool, got {out[k].dtype}")
    if out["last_actions"].size and out["last_actions"].min() < -1:
        raise ValueError("last_actions must be >= -1 (-1 = no previous action)")
    for k in ("state", "reward", "next_state"):
        if not np.all(np.isfinite(out[k])):
            raise ValueError(f"{k} contains NaN or inf")
    return out


def _batch(arrays: dict[str, np.ndarray], idx: np.ndarray) -> TransitionBatch:
    extra = ("discount",) if "discount" in arrays else ()
    return TransitionBatch(**{k: torch.from_numpy(arrays[k][idx]) for k in (*_FIELDS, *extra)})


def n_step_transitions(arrays: dict[str, np.ndarray], episode: np.ndarray, n: int,
                       gamma: float) -> dict[str, np.ndarray]:
    """``n``-step transitions of one-step ones (Sutton & Barto 2018, section 7.1; the
    multi-step returns of Rainbow, Hessel et al. 2018): row ``t`` of an episode becomes

    ``(s_t, u_t, u_{t-1}, R_t, s_{t+h}, terminated_{t+h-1}, truncated_{t+h-1})`` with
    ``h = min(n, rows left in the episode from t)``, ``R_t = sum_{k<h} gamma^k r_{t+k}``
    and the bootstrap factor ``discount_t = gamma^h``,

    so the target ``R_t + discount_t (1 - terminated) Q(s_{t+h}, .)`` stops at a true end
    and, at a time limit (the end of a recorded case), bootstraps from the last state with
    the factor of the steps actually taken.

    Args:
        arrays: the seven fields of one-step transitions (:data:`_FIELDS`), ``(T, ...)``,
            the rows of each episode contiguous and in time order, each row's
            ``next_state`` the next row's ``state`` within an episode.
        episode: ``(T,)`` the episode (case) of each row; a change of value starts a new one.
        n: steps (>= 1; 1 returns the rows with ``discount = gamma``).
        gamma: the discount per step, in [0, 1].
    Returns:
        The seven fields plus ``discount`` ``(T,)`` float32 (``reward`` float32, summed in
        float64).

    Raises:
        ValueError: an episode's rows are not contiguous, or a row other than an episode's
            last ends it (terminated or truncated).
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma must be in [0, 1], got {gamma}")
    ep = np.asarray(episode)
    t = len(ep)
    if ep.shape != (t,) or arrays["reward"].shape != (t,):
        raise ValueError(f"episode must be (T,) with T = {arrays['reward'].shape[0]} rows, got "
                         f"{ep.shape}")
    starts = np.flatnonzero(np.r_[True, ep[1:] != ep[:-1]]) if t else np.zeros(0, np.int64)
    if len(np.unique(ep[starts])) != len(starts):
        raise ValueError("the rows of an episode must be contiguous (one block per episode)")
    ends = np.r_[starts[1:], t] - 1                        # each episode's last row
    last = np.repeat(ends, np.diff(np.r_[starts, t]))      # (T,) the last row of each row's
    rows = np.arange(t)
    done = np.asarray(arrays["terminated"]) | np.asarray(arrays["truncated"])
    if (done & (rows != last)).any():
        raise ValueError("an episode ends (terminated or truncated) before its last row")
    h = np.minimum(n, last - rows + 1)                     # steps of each row's return
    ret = np.zeros(t)
    for k in range(n):
        take = k < h
        ret[take] += gamma**k * np.asarray(arrays["reward"], np.float64)[rows[take] + k]
    j = rows + h - 1                                       # the row the bootstrap comes from
    out = {k: np.asarray(arrays[k]) for k in ("state", "actions", "last_actions")}
    out.update(reward=ret.astype(np.float32),
               **{k: np.asarray(arrays[k])[j] for k in ("next_state", "terminated", "truncated")},
               discount=(float(gamma) ** h).astype(np.float32))
    return out


class TransitionSet:
    """A fixed set of transitions for offline training (arrays of length T).

    Args:
        state: ``(T, S)`` float, normalised.
        actions: ``(T, N)`` int, nearest action-level indices of the recorded doses.
        last_actions: ``(T, N)`` int, previous actions (-1 at the first step of a case).
        reward: ``(T,)``.
        next_state: ``(T, S)``.
        terminated: ``(T,)`` bool.
        truncated: ``(T,)`` bool (True at the last step of each recorded case).
    """

    def __init__(self, state: np.ndarray, actions: np.ndarray, last_actions: np.ndarray,
                 reward: np.ndarray, next_state: np.ndarray, terminated: np.ndarray,
                 truncated: np.ndarray, discount: np.ndarray | None = None):
        self._arrays = _validate_arrays(state, actions, last_actions, reward, next_state,
                                        terminated, truncated)
        if len(self) == 0:
            raise ValueError("a TransitionSet needs at least one transition")
        if discount is not None:
            self._arrays["discount"] = _valid_discount(discount, len(self))

    @classmethod
    def from_arrays(cls, *, state: np.ndarray, actions: np.ndarray, reward: np.ndarray,
                    next_state: np.ndarray, terminated: np.ndarray, truncated: np.ndarray,
                    last_actions: np.ndarray | None = None,
                    case_ids: np.ndarray | None = None,
                    initial_last_action: int = 0) -> TransitionSet:
        """Build from dataset arrays; ``last_actions`` is derived from ``case_ids`` if absent.

        With ``case_ids`` (``(T,)``, rows of a case contiguous and in time order) the
        previous action of row t is ``actions[t-1]`` within the same case and
        ``initial_last_action`` (0 = no infusion, matching online training) at a case's
        first row.

        Raises:
            ValueError: neither ``last_actions`` nor ``case_ids`` given, or bad shapes.
        """
        actions = np.asarray(actions)
        if last_actions is None:
            if case_ids is None:
                raise ValueError("give last_actions (T, N) or case_ids (T,) to derive them: the "
                                 "agents see their own previous action")
            case_ids = np.asarray(case_ids)
            if case_ids.shape != (actions.shape[0],):
                raise ValueError(f"case_ids must be (T={actions.shape[0]},), got {case_ids.shape}")
            last_actions = np.full(actions.shape, initial_last_action, dtype=np.int64)
            same = case_ids[1:] == case_ids[:-1]
            last_actions[1:][same] = actions[:-1][same]
        return cls(state, actions, last_actions, reward, next_state, terminated, truncated)

    @classmethod
    def from_transitions(cls, transitions: Any, *, n_step: int = 1,
                         gamma: float = 0.99) -> TransitionSet:
        """Build from a mapping or an object with ``as_dict()`` holding the seven fields
        (e.g. ``vdmadrl.sim.spaces.Transitions``); other keys (``caseid``, ``step``) are
        ignored, except with ``n_step > 1``: the transitions then become ``n_step``-step
        ones (:func:`n_step_transitions`) within each run of consecutive ``step`` of a
        ``caseid`` (a gap in the steps ends the window there: it bootstraps from the row's
        own next state)."""
        d = transitions.as_dict() if hasattr(transitions, "as_dict") else dict(transitions)
        missing = [k for k in _FIELDS if k not in d]
        if missing:
            raise ValueError(f"transitions lack the field(s) {missing}")
        if n_step == 1:
            return cls(**{k: d[k] for k in _FIELDS})
        for k in ("caseid", "step"):
            if k not in d:
                raise ValueError(f"n_step > 1 needs the transitions' {k!r} (the rows' order)")
        case, step = np.asarray(d["caseid"]), np.asarray(d["step"])
        run_start = np.r_[True, (case[1:] != case[:-1]) | (step[1:] != step[:-1] + 1)]
        # each run of consecutive steps is an "episode" of n_step_transitions: a window
        # stops at a gap and bootstraps from that row's own next state (not an end flag)
        return cls(**n_step_transitions({k: np.asarray(d[k]) for k in _FIELDS},
                                        np.cumsum(run_start), n_step, gamma))

    def __len__(self) -> int:
        return int(self._arrays["state"].shape[0])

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

    def arrays(self) -> dict[str, np.ndarray]:
        """Read-only views of the stored arrays."""
        out = {}
        for k, v in self._arrays.items():
            view = v.view()
            view.flags.writeable = False
            out[k] = view
        return out

    def batch(self, indices: np.ndarray | None = None) -> TransitionBatch:
        """The transitions at ``indices`` (all when None) as one batch."""
        idx = np.arange(len(self)) if indices is None else np.asarray(indices, dtype=np.int64)
        return _batch(self._arrays, idx)

    def sample(self, batch_size: int, rng: np.random.Generator) -> TransitionBatch:
        """``batch_size`` transitions drawn uniformly with replacement."""
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        return _batch(self._arrays, rng.integers(0, len(self), size=batch_size))


def _valid_discount(discount: np.ndarray, t: int) -> np.ndarray:
    d = np.asarray(discount, dtype=np.float32)
    if d.shape != (t,):
        raise ValueError(f"discount must have shape ({t},), got {d.shape}")
    if not np.all((d >= 0) & (d <= 1)):
        raise ValueError("discount must be in [0, 1]")
    return d


class ReplayBuffer:
    """Ring buffer of transitions for online training.

    Args:
        capacity: maximum number of transitions (the oldest are overwritten).
        state_dim: S.
        n_agents: N.
        priority_alpha: 0 (default): uniform sampling. ``> 0``: prioritized replay
            (proportional variant, Schaul et al. 2016, "Prioritized experience replay",
            ICLR): transition ``i`` is drawn with probability ``P(i) = p_i^alpha / sum_j
            p_j^alpha``, ``p_i = |delta_i| + priority_eps`` its last TD error (a new one gets
            the largest priority so far), and each sampled one carries the importance weight
            ``w_i = (n P(i))^-beta / max_batch w`` (``TransitionBatch.weight``).
        priority_beta: the importance weights' exponent (1: fully corrected).
        priority_eps: added to ``|delta|``, so that no transition's chance is 0.
    """

    needs_episode = False
    """Whether ``add`` takes each row's episode (the online rounds pass it where True)."""

    def __init__(self, capacity: int, state_dim: int, n_agents: int, *,
                 priority_alpha: float = 0.0, priority_beta: float = 0.4,
                 priority_eps: float = 1e-3):
        if capacity < 1 or state_dim < 1 or n_agents < 1:
            raise ValueError("capacity, state_dim and n_agents must be >= 1")
        if not (priority_alpha >= 0 and 0 <= priority_beta <= 1 and priority_eps > 0):
            raise ValueError(f"need priority_alpha >= 0, priority_beta in [0, 1] and "
                             f"priority_eps > 0, got {priority_alpha}, {priority_beta}, "
                             f"{priority_eps}")
        self.capacity, self.state_dim, self.n_agents = capacity, state_dim, n_agents
        self.alpha, self.beta, self.eps = float(priority_alpha), float(priority_beta), float(priority_eps)
        self._priority = np.zeros(capacity) if self.alpha > 0 else None
        """Each stored transition's ``p_i^alpha`` (raised once, when set)."""
        self._max_priority = 1.0
        self._last_idx: np.ndarray | None = None
        self._arrays = {
            "state": np.zeros((capacity, state_dim), np.float32),
            "actions": np.zeros((capacity, n_agents), np.int64),
            "last_actions": np.zeros((capacity, n_agents), np.int64),
            "reward": np.zeros(capacity, np.float32),
            "next_state": np.zeros((capacity, state_dim), np.float32),
            "terminated": np.zeros(capacity, bool),
            "truncated": np.zeros(capacity, bool),
        }
        self._next = 0
        self._size = 0

    def __len__(self) -> int:
        return self._size

    def add(self, *, state: np.ndarray, actions: np.ndarray, last_actions: np.ndarray,
            reward: np.ndarray, next_state: np.ndarray, terminated: np.ndarray,
            truncated: np.ndarray) -> None:
        """Append a block of ``M`` transitions (arrays with leading dimension M)."""
        rows = _validate_arrays(state, actions, last_actions, reward, next_state, terminated,
                                truncated)
        if rows["state"].shape[1] != self.state_dim or rows["actions"].shape[1] != self.n_agents:
            raise ValueError(f"expected state (M, {self.state_dim}) and actions (M, {self.n_agents})"
                             f", got {rows['state'].shape} and {rows['actions'].shape}")
        self._put(rows)

    def _put(self, rows: dict[str, np.ndarray]) -> None:
        """Store ``rows`` (the buffer's fields, ``(M, ...)``) at the ring's head."""
        m = len(rows["reward"])
        if m > self.capacity:
            rows = {k: v[-self.capacity:] for k, v in rows.items()}
            m = self.capacity
        idx = (self._next + np.arange(m)) % self.capacity
        for k, v in rows.items():
            self._arrays[k][idx] = v
        if self._priority is not None:
            self._priority[idx] = self._max_priority ** self.alpha
        self._next = int((self._next + m) % self.capacity)
        self._size = min(self._size + m, self.capacity)

    def sample(self, batch_size: int, rng: np.random.Generator) -> TransitionBatch:
        """``batch_size`` stored transitions drawn with replacement: uniformly, or (with
        ``priority_alpha > 0``) by priority, with their importance weights."""
        if self._size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if self._priority is None:
            return _batch(self._arrays, rng.integers(0, self._size, size=batch_size))
        cum = np.cumsum(self._priority[:self._size])  # one O(n) pass per draw of a batch
        idx = np.minimum(np.searchsorted(cum, rng.random(batch_size) * cum[-1], side="right"),
                         self._size - 1)
        w = (self._size * self._priority[idx] / cum[-1]) ** -self.beta
        self._last_idx = idx
        batch = _batch(self._arrays, idx)
        return dataclasses.replace(batch, weight=torch.from_numpy((w / w.max()).astype(np.float32)))

    def probabilities(self) -> np.ndarray:
        """``(n,)`` each stored transition's chance of being drawn, ``p_i^alpha / sum_j
        p_j^alpha`` (uniform without priorities)."""
        if self._priority is None:
            return np.full(self._size, 1.0 / self._size)
        p = self._priority[:self._size]
        return p / p.sum()

    def update_priorities(self, td_abs: np.ndarray) -> None:
        """Set the priorities of the transitions of the last :meth:`sample` to ``|delta| +
        priority_eps`` (a transition drawn twice keeps its last value)."""
        if self._priority is None:
            raise ValueError("this buffer has no priorities (priority_alpha = 0)")
        if self._last_idx is None:
            raise ValueError("update_priorities needs a sample first")
        d = np.abs(np.asarray(td_abs, dtype=np.float64)).reshape(-1)
        if d.shape != self._last_idx.shape:
            raise ValueError(f"td_abs must be ({len(self._last_idx)},), got {d.shape}")
        p = d + self.eps
        self._priority[self._last_idx] = p ** self.alpha
        self._max_priority = max(self._max_priority, float(p.max()))
        self._last_idx = None

    def state_dict(self) -> dict[str, Any]:
        """Contents as tensors + counters (for ``torch.save``; loads with weights_only=True)."""
        n = self._size
        out = {"capacity": self.capacity, "next": self._next, "size": n,
               **{k: torch.from_numpy(self._arrays[k][:n].copy()) for k in _FIELDS}}
        if self._priority is not None:
            out.update(priority=torch.from_numpy(self._priority[:n].copy()),
                       max_priority=self._max_priority)
        return out

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state["capacity"] != self.capacity:
            raise ValueError(f"buffer capacity mismatch: saved {state['capacity']}, "
                             f"this buffer {self.capacity}")
        n = int(state["size"])
        for k in _FIELDS:
            v = state[k].numpy()
            if v.shape[1:] != self._arrays[k].shape[1:]:
                raise ValueError(f"buffer field {k} has shape {v.shape}, expected "
                                 f"(n,) + {self._arrays[k].shape[1:]}")
            self._arrays[k][:n] = v
        self._size, self._next = n, int(state["next"])
        if self._priority is not None:
            if "priority" not in state:
                raise ValueError("the saved buffer has no priorities; this one samples by them")
            self._priority[:n] = state["priority"].numpy()
            self._max_priority = float(state["max_priority"])


class NStepReplayBuffer(ReplayBuffer):
    """A :class:`ReplayBuffer` of ``n``-step transitions (:func:`n_step_transitions`):
    ``add`` takes each row's ``episode`` and holds an episode's rows until its last one
    (terminated or truncated) arrives, then stores the episode's ``n``-step transitions,
    each with its bootstrap factor ``discount``. The online rounds run every case to its
    end before the updates, so the updates see every finished episode, as with
    one-step replay.

    Args:
        capacity, state_dim, n_agents: as :class:`ReplayBuffer`.
        n: steps per transition (>= 2; 1 is the plain :class:`ReplayBuffer`).
        gamma: the discount per step.
    """

    needs_episode = True

    def __init__(self, capacity: int, state_dim: int, n_agents: int, *, n: int, gamma: float,
                 **priorities: float):
        super().__init__(capacity, state_dim, n_agents, **priorities)
        if n < 2:
            raise ValueError(f"n must be >= 2 (n = 1: ReplayBuffer), got {n}")
        self.n, self.gamma = int(n), float(gamma)
        self._arrays["discount"] = np.zeros(capacity, np.float32)
        self._pending: dict[int, list[dict[str, np.ndarray]]] = {}

    def add(self, *, state: np.ndarray, actions: np.ndarray, last_actions: np.ndarray,
            reward: np.ndarray, next_state: np.ndarray, terminated: np.ndarray,
            truncated: np.ndarray, episode: np.ndarray | None = None) -> None:
        """Append ``M`` one-step transitions of the episodes ``episode (M,)`` (the rows of
        one episode in time order, over calls and within one); an episode's rows are stored
        as ``n``-step transitions when its last row (terminated or truncated) comes."""
        rows = _validate_arrays(state, actions, last_actions, reward, next_state, terminated,
                                truncated)
        if episode is None:
            raise ValueError("an n-step replay buffer needs each row's episode (episode=)")
        ep = np.asarray(episode, dtype=np.int64)
        if ep.shape != rows["reward"].shape:
            raise ValueError(f"episode must be (M={len(rows['reward'])},), got {ep.shape}")
        for i, e in enumerate(ep.tolist()):
            self._pending.setdefault(e, []).append({k: v[i] for k, v in rows.items()})
            if rows["terminated"][i] or rows["truncated"][i]:
                self._store(self._pending.pop(e))

    def _store(self, steps: list[dict[str, np.ndarray]]) -> None:
        arrays = {k: np.stack([s[k] for s in steps]) for k in _FIELDS}
        self._put(n_step_transitions(arrays, np.zeros(len(steps), np.int64), self.n, self.gamma))

    def state_dict(self) -> dict[str, Any]:
        """As :meth:`ReplayBuffer.state_dict`, with the discounts; the episodes still open
        are held too (none between the online rounds)."""
        n = self._size
        pending = [(e, i, s) for e, steps in self._pending.items() for i, s in enumerate(steps)]
        return {**super().state_dict(), "n": self.n, "gamma": self.gamma,
                "discount": torch.from_numpy(self._arrays["discount"][:n].copy()),
                "pending_episode": torch.tensor([e for e, _, _ in pending], dtype=torch.int64),
                **{f"pending_{k}": torch.from_numpy(np.stack([s[k] for _, _, s in pending]))
                   for k in _FIELDS if pending}}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if int(state.get("n", 1)) != self.n or float(state.get("gamma", -1)) != self.gamma:
            raise ValueError(f"n-step buffer mismatch: saved n={state.get('n')}, "
                             f"gamma={state.get('gamma')}; this buffer n={self.n}, "
                             f"gamma={self.gamma}")
        super().load_state_dict(state)
        self._arrays["discount"][:self._size] = state["discount"].numpy()
        self._pending = {}
        for i, e in enumerate(state["pending_episode"].tolist()):
            self._pending.setdefault(e, []).append(
                {k: state[f"pending_{k}"][i].numpy() for k in _FIELDS})
