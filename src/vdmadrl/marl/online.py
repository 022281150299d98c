"""Online training: the paper's Algorithm 1, run on B cases at a time.

For each training case: start from its first record, roll out its whole length in the
patient-model env with dynamic epsilon-greedy exploration, store the transitions, then take
gradient steps (``updates_per_case`` per finished case); the learner copies its target
networks every ``target_update_interval`` gradient steps. With ``env.batch_size == 1``
this is Algorithm 1 exactly; with B > 1 a round runs B cases in parallel and updates after
all of them have ended (cases in a round have different lengths: a slot whose case has
ended is masked out and stores nothing more).

Exploration, as the paper writes it: ``eps(t) = max(0.1, 0.8 - 0.01 t)`` with ``t`` the time
step within the case. It reaches the floor of 0.1 after 70 steps (35 min of a 30-s-step
case), so most of every case runs at 0.1. ``epsilon_schedule="per_episode"`` uses the case's
index instead of ``t`` (the other reading of the paper).

Recurrent agents (``LearnerConfig.agent = "gru"``, :mod:`vdmadrl.marl.recurrent`) act from
a hidden state that is zero at each case's start and carried from step to step; their
replay is a :class:`~vdmadrl.marl.sequences.SequenceBuffer` of whole episodes, sampled as
``batch_size`` chunks.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch

from vdmadrl.marl.buffer import ReplayBuffer
from vdmadrl.marl.config import OnlineConfig
from vdmadrl.marl.learner import Learner
from vdmadrl.marl.recurrent import RecurrentLearner, check_data, replay_buffer
from vdmadrl.marl.sequences import SequenceBuffer

__all__ = [
    "BatchedEnv",
    "OnlineGenerators",
    "OnlineState",
    "epsilon",
    "epsilon_greedy",
    "rollout_round",
    "train_online",
]


@runtime_checkable
class BatchedEnv(Protocol):
    """B patient cases stepped together (implemented by ``vdmadrl.sim``).

    * ``reset(case_ids (B,), seed=None) -> state (B, S)`` float32, already normalised; each
      slot starts at the first aligned record of its case.
    * ``last_actions``: ``(B, N)`` int64, each slot's previous action. After ``reset`` it is
      the env's "no previous action" (the anesthesia game: level 0, nothing infused yet),
      the one convention that the offline data and the evaluation share.
    * ``step(actions (B, N) int64) -> (next_state (B, S) float32, reward (B,) float32,
      terminated (B,) bool, truncated (B,) bool, info)``. A slot whose case reaches its
      length reports ``truncated=True`` at that step; what it returns afterwards is ignored.
    """

    n_agents: int
    n_actions: int
    state_dim: int
    batch_size: int
    last_actions: np.ndarray

    def reset(self, case_ids: np.ndarray, *, seed: int | None = None) -> np.ndarray: ...

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                                  dict]: ...


@dataclass
class OnlineGenerators:
    """Named random generators of the online loop (one seed spawns them; see train.py)."""

    explore: np.random.Generator
    """epsilon-greedy draws."""
    replay: np.random.Generator
    """minibatch sampling."""
    cases: np.random.Generator
    """case order per epoch."""
    env: np.random.Generator
    """the seed passed to each ``env.reset``."""

    @classmethod
    def from_seed(cls, seed: int) -> OnlineGenerators:
        ss = np.random.SeedSequence(seed)
        return cls(*(np.random.default_rng(s) for s in ss.spawn(4)))

    def state_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k).bit_generator.state for k in ("explore", "replay", "cases", "env")}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for k, v in state.items():
            getattr(self, k).bit_generator.state = v


@dataclass
class OnlineState:
    """Counters of an online run, enough to resume it at a round boundary."""

    epoch: int = 0
    next_round: int = 0
    """Index of the next round within the epoch."""
    case_order: list[int] = field(default_factory=list)
    """This epoch's case order (empty until the epoch starts)."""
    episodes: int = 0
    env_steps: int = 0


def epsilon(t: int | np.ndarray, *, start: float = 0.8, decay: float = 0.01,
            minimum: float = 0.1) -> np.ndarray:
    """``max(minimum, start - decay * t)``; the paper's defaults reach 0.1 at t = 70."""
    return np.maximum(minimum, start - decay * np.asarray(t, dtype=np.float64))


def epsilon_greedy(greedy: np.ndarray, eps: np.ndarray, n_actions: np.ndarray,
                   rng: np.random.Generator) -> np.ndarray:
    """Per agent and slot: a uniformly random available level with probability eps.

    Args:
        greedy: ``(B, N)`` int64 greedy actions.
        eps: ``(B,)`` exploration probability of each slot.
        n_actions: ``(N,)`` number of available levels of each agent.
        rng: the exploration generator.
    Returns:
        ``(B, N)`` int64.
    """
    b, n = greedy.shape
    explore = rng.random((b, n)) < np.asarray(eps, dtype=np.float64).reshape(b, 1)
    random = np.minimum((rng.random((b, n)) * n_actions).astype(np.int64), n_actions - 1)
    return np.where(explore, random, greedy).astype(np.int64)


def rollout_round(env: BatchedEnv, learner: Learner | RecurrentLearner, case_ids: np.ndarray,
                  active: np.ndarray, *, config: OnlineConfig, first_episode: int,
                  rng: np.random.Generator, env_seed: int,
                  buffer: ReplayBuffer | SequenceBuffer) -> list[dict[str, float]]:
    """Roll out B cases to their ends with epsilon-greedy actions; store the transitions.

    Args:
        case_ids: ``(B,)`` case of each slot.
        active: ``(B,)`` bool, slots that hold a real case (padding slots are False).
        first_episode: global index of slot 0's case (per-episode epsilon).
        env_seed: passed to ``env.reset``.
    Returns:
        One dict per active slot: ``case_id``, ``episode``, ``return``, ``length``.
    """
    b = env.batch_size
    n_avail = np.array(learner.config.n_actions_per_agent or [env.n_actions] * env.n_agents)
    state = env.reset(case_ids, seed=env_seed)
    # recurrent agents (marl.recurrent): a zero hidden state at each case's start, carried on
    hidden = learner.initial_hidden(b) if learner.config.agent == "gru" else None
    last = np.array(env.last_actions, dtype=np.int64)  # the env's "no previous action"
    live = np.asarray(active, dtype=bool).copy()
    ret = np.zeros(b)
    length = np.zeros(b, dtype=np.int64)
    episode_idx = first_episode + np.arange(b)
    t = 0
    while live.any():
        if config.epsilon_schedule == "per_step":
            eps = np.full(b, float(epsilon(t, start=config.epsilon_start,
                                           decay=config.epsilon_decay, minimum=config.epsilon_min)))
        else:
            eps = epsilon(episode_idx, start=config.epsilon_start, decay=config.epsilon_decay,
                          minimum=config.epsilon_min)
        obs = torch.from_numpy(np.asarray(state, np.float32)), torch.from_numpy(last)
        if hidden is None:
            greedy = learner.greedy_actions(*obs).numpy()
        else:
            greedy_t, hidden = learner.greedy_step(*obs, hidden)
            greedy = greedy_t.numpy()
        actions = epsilon_greedy(greedy, eps, n_avail, rng)
        next_state, reward, terminated, truncated, _ = env.step(actions)
        rows = {} if hidden is None else {"episode": episode_idx[live]}  # a SequenceBuffer's
        buffer.add(state=state[live], actions=actions[live], last_actions=last[live],
                   reward=reward[live], next_state=next_state[live],
                   terminated=terminated[live], truncated=truncated[live], **rows)
        ret[live] += reward[live]
        length[live] += 1
        live &= ~(terminated | truncated)
        state, last = next_state, actions
        t += 1
    return [{"case_id": int(case_ids[i]), "episode": int(episode_idx[i]),
             "return": float(ret[i]), "length": int(length[i])}
            for i in range(b) if active[i]]


def check_online_inputs(env: Any, learner: Any, case_ids: np.ndarray) -> np.ndarray:
    """``case_ids`` as a non-empty (C,) int64 array, once the env's and the learner's
    ``n_agents``, ``n_actions`` and ``state_dim`` agree; ValueError otherwise."""
    case_ids = np.asarray(case_ids, dtype=np.int64)
    if case_ids.ndim != 1 or case_ids.size == 0:
        raise ValueError(f"case_ids must be a non-empty 1-D array, got shape {case_ids.shape}")
    for name in ("n_agents", "n_actions", "state_dim"):
        if getattr(env, name) != getattr(learner, name):
            raise ValueError(f"env.{name}={getattr(env, name)} but learner.{name}="
                             f"{getattr(learner, name)}")
    return case_ids


def train_online(env: BatchedEnv, learner: Learner | RecurrentLearner, case_ids: np.ndarray,
                 config: OnlineConfig, *, generators: OnlineGenerators,
                 buffer: ReplayBuffer | SequenceBuffer | None = None,
                 state: OnlineState | None = None,
                 on_update: Callable[[dict[str, float]], None] | None = None,
                 on_round: Callable[[OnlineState, list[dict[str, float]]], None] | None = None,
                 ) -> OnlineState:
    """Algorithm 1 over ``n_epochs`` passes of ``case_ids``, B cases per round.

    Args:
        env: the batched env (``env.batch_size`` = B).
        learner: updated in place.
        case_ids: ``(C,)`` training cases.
        config: online settings.
        generators: named generators (their states advance; save them to resume).
        buffer: the replay buffer (a new one of ``config.buffer_capacity`` if None).
        state: counters to resume from (a fresh run if None).
        on_update: called after each gradient step with its metrics (plus ``update``,
            ``epoch``, ``episodes``, ``env_steps``).
        on_round: called after each round's updates with the counters and the round's
            episode summaries (the place to checkpoint).
    Returns:
        The final counters.
    """
    case_ids = check_online_inputs(env, learner, case_ids)
    if buffer is None:
        buffer = replay_buffer(learner.config, config.buffer_capacity, env.state_dim, env.n_agents)
    check_data(learner.config, buffer)
    state = OnlineState() if state is None else state
    b = env.batch_size
    n_rounds = -(-case_ids.size // b)
    while state.epoch < config.n_epochs:
        if not state.case_order:
            order = generators.cases.permutation(case_ids) if config.shuffle_cases else case_ids
            state.case_order = [int(c) for c in order]
        while state.next_round < n_rounds:
            chunk = np.asarray(state.case_order[state.next_round * b:(state.next_round + 1) * b])
            active = np.zeros(b, dtype=bool)
            active[:chunk.size] = True
            slots = np.resize(chunk, b)  # pad a short last round with repeated cases (masked)
            episodes = rollout_round(env, learner, slots, active, config=config,
                                     first_episode=state.episodes, rng=generators.explore,
                                     env_seed=int(generators.env.integers(2**31)), buffer=buffer)
            state.episodes += chunk.size
            state.env_steps += sum(int(e["length"]) for e in episodes)
            if len(buffer) >= max(config.learning_starts, 1):
                for _ in range(config.updates_per_case * chunk.size):
                    metrics = learner.update(buffer.sample(config.batch_size, generators.replay))
                    if on_update is not None:
                        on_update({"update": learner.n_updates, "epoch": state.epoch,
                                   "episodes": state.episodes, "env_steps": state.env_steps,
                                   **metrics})
            state.next_round += 1
            if on_round is not None:
                on_round(state, episodes)
        state.epoch += 1
        state.next_round = 0
        state.case_order = []
    return state
