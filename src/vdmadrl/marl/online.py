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

The loop and the rollout are written once, for the ``R >= 1`` runs of a learner core
(:class:`~vdmadrl.marl.core.LearnerCore`: the seeds of one mixer x mode, each with its
own envs or slots, cases, generators and buffer): :func:`train_online_stacked` and
:func:`rollout_round_stacked`; :func:`train_online` and :func:`rollout_round` are their
``R = 1`` case for one learner.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch

from vdmadrl.marl.buffer import ReplayBuffer
from vdmadrl.marl.config import OnlineConfig
from vdmadrl.marl.core import LearnerCore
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
    "rollout_round_stacked",
    "train_online",
    "train_online_stacked",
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


class _Envs:
    """The runs' envs: one per run, or one env of ``R x B`` slots (run r in slots
    ``r*B:(r+1)*B``)."""

    def __init__(self, env: BatchedEnv | Sequence[BatchedEnv], n_runs: int):
        if isinstance(env, _Envs):
            env = env.envs if env.joint is None else env.joint
        if isinstance(env, Sequence):
            if len(env) != n_runs:
                raise ValueError(f"need one env per run ({n_runs}), got {len(env)}")
            self.envs, self.joint = list(env), None
            sizes = {e.batch_size for e in self.envs}
            if len(sizes) != 1:
                raise ValueError(f"the runs' envs must have one batch size, got {sorted(sizes)}")
            self.b = sizes.pop()
        else:
            if env.batch_size % n_runs:
                raise ValueError(f"a joint env needs R x B slots: batch_size {env.batch_size} is "
                                 f"not a multiple of {n_runs} runs")
            self.envs, self.joint = [], env
            self.b = env.batch_size // n_runs
        ref = self.joint if self.joint is not None else self.envs[0]
        self.n_agents, self.n_actions, self.state_dim = ref.n_agents, ref.n_actions, ref.state_dim
        for e in self.envs:
            if (e.n_agents, e.n_actions, e.state_dim) != (self.n_agents, self.n_actions,
                                                           self.state_dim):
                raise ValueError("the runs' envs must have the same n_agents, n_actions, state_dim")
        self.n_runs = n_runs

    def reset(self, runs: list[int], case_ids: np.ndarray, seeds: list[int]
              ) -> tuple[np.ndarray, np.ndarray]:
        """``case_ids (R', B)`` of ``runs`` -> state ``(R', B, S)``, last actions ``(R', B, N)``."""
        if self.joint is None:
            out = [self.envs[r].reset(case_ids[j], seed=seeds[j]) for j, r in enumerate(runs)]
            last = [np.array(self.envs[r].last_actions, dtype=np.int64) for r in runs]
            return np.stack(out), np.stack(last)
        ids = np.resize(case_ids.reshape(-1), self.n_runs * self.b).reshape(self.n_runs, self.b)
        ids[runs] = case_ids
        s = self.joint.reset(ids.reshape(-1), seed=seeds if len(seeds) > 1 else seeds[0])
        s = np.asarray(s).reshape(self.n_runs, self.b, -1)
        last = np.array(self.joint.last_actions, dtype=np.int64).reshape(self.n_runs, self.b, -1)
        return s[runs], last[runs]

    def step(self, runs: list[int], actions: np.ndarray, stepping: np.ndarray
             ) -> tuple[np.ndarray, ...]:
        """Step the envs of ``runs`` (only those with ``stepping``; a joint env steps all).
        Returns next state ``(R', B, S)``, reward, terminated, truncated ``(R', B)``, in the
        env's own dtypes; a run that does not step gets zeros (truncated True)."""
        b = self.b
        if self.joint is None:
            stepped = {j: self.envs[r].step(actions[j])[:4] for j, r in enumerate(runs)
                       if stepping[j]}
            ref = next(iter(stepped.values()))
            fill = (np.zeros((b, self.state_dim), np.asarray(ref[0]).dtype),
                    np.zeros(b, np.asarray(ref[1]).dtype), np.zeros(b, bool), np.ones(b, bool))
            return tuple(np.stack([np.asarray(stepped[j][k]) if j in stepped else fill[k]
                                   for j in range(len(runs))]) for k in range(4))
        full = np.zeros((self.n_runs, b, self.n_agents), np.int64)
        full[runs] = actions
        s2, rw, te, tr, _ = self.joint.step(full.reshape(-1, self.n_agents))
        shape = (self.n_runs, b)
        return (np.asarray(s2).reshape(*shape, -1)[runs], np.asarray(rw).reshape(shape)[runs],
                np.asarray(te).reshape(shape)[runs], np.asarray(tr).reshape(shape)[runs])


def rollout_round_stacked(envs: BatchedEnv | Sequence[BatchedEnv], learner: LearnerCore,
                          runs: list[int], case_ids: np.ndarray, active: np.ndarray, *,
                          config: OnlineConfig, first_episode: np.ndarray,
                          rngs: list[np.random.Generator], env_seeds: list[int],
                          buffers: list[ReplayBuffer | SequenceBuffer]
                          ) -> list[list[dict[str, float]]]:
    """Roll out B cases of each run in ``runs`` to their ends with epsilon-greedy actions;
    store the transitions in each run's buffer.

    Args:
        envs: one env per run of ``learner``, or one env of ``R x B`` slots.
        learner: the learner core (its greedy actions; recurrent agents carry a hidden state
            that is zero at each case's start).
        runs: the runs that roll out this round.
        case_ids, active: ``(R', B)`` each run's cases and real (non-padding) slots.
        first_episode: ``(R',)`` global index of each run's slot 0 (per-episode epsilon).
        rngs, env_seeds, buffers: each run's exploration generator, env seed, replay buffer.
    Returns:
        Per run, one dict per active slot (``case_id``, ``episode``, ``return``, ``length``).

    A run draws its exploration only while one of its slots is live, as it would alone.
    """
    envs = _Envs(envs, learner.n_runs)
    a, b = case_ids.shape
    n_avail = np.array(learner.config.n_actions_per_agent or [envs.n_actions] * envs.n_agents)
    state, last = envs.reset(runs, case_ids, env_seeds)
    hidden = (torch.zeros(a, b, envs.n_agents, learner.config.rnn_hidden)
              if learner.recurrent else None)
    live = np.asarray(active, dtype=bool).copy()
    ret = np.zeros((a, b))
    length = np.zeros((a, b), dtype=np.int64)
    episode_idx = np.asarray(first_episode).reshape(a, 1) + np.arange(b)
    t = 0
    while live.any():
        obs = torch.from_numpy(np.asarray(state, np.float32)), torch.from_numpy(last)
        if hidden is None:
            greedy = learner.greedy_actions(*obs, runs=runs).numpy()
        else:
            greedy_t, hidden = learner.greedy_step(*obs, hidden, runs=runs)
            greedy = greedy_t.numpy()
        stepping = live.any(axis=1)
        actions = greedy.copy()
        for j in np.flatnonzero(stepping):
            if config.epsilon_schedule == "per_step":
                eps = np.full(b, float(epsilon(t, start=config.epsilon_start,
                                               decay=config.epsilon_decay,
                                               minimum=config.epsilon_min)))
            else:
                eps = epsilon(episode_idx[j], start=config.epsilon_start,
                              decay=config.epsilon_decay, minimum=config.epsilon_min)
            actions[j] = epsilon_greedy(greedy[j], eps, n_avail, rngs[j])
        next_state, reward, terminated, truncated = envs.step(runs, actions, stepping)
        for j in np.flatnonzero(stepping):
            lv = live[j]
            needs = getattr(buffers[j], "needs_episode", False)  # sequences, n-step replay
            rows = {"episode": episode_idx[j][lv]} if needs else {}
            buffers[j].add(state=state[j][lv], actions=actions[j][lv], last_actions=last[j][lv],
                           reward=reward[j][lv], next_state=next_state[j][lv],
                           terminated=terminated[j][lv], truncated=truncated[j][lv], **rows)
            ret[j][lv] += reward[j][lv]
            length[j][lv] += 1
            live[j] &= ~(terminated[j] | truncated[j])
        state, last = next_state, actions
        t += 1
    return [[{"case_id": int(case_ids[j, i]), "episode": int(episode_idx[j, i]),
              "return": float(ret[j, i]), "length": int(length[j, i])}
             for i in range(b) if active[j, i]] for j in range(a)]


def rollout_round(env: BatchedEnv, learner: Learner | RecurrentLearner, case_ids: np.ndarray,
                  active: np.ndarray, *, config: OnlineConfig, first_episode: int,
                  rng: np.random.Generator, env_seed: int,
                  buffer: ReplayBuffer | SequenceBuffer) -> list[dict[str, float]]:
    """:func:`rollout_round_stacked` for one run: roll out B cases to their ends with
    epsilon-greedy actions; store the transitions.

    Args:
        case_ids: ``(B,)`` case of each slot.
        active: ``(B,)`` bool, slots that hold a real case (padding slots are False).
        first_episode: global index of slot 0's case (per-episode epsilon).
        env_seed: passed to ``env.reset``.
    Returns:
        One dict per active slot: ``case_id``, ``episode``, ``return``, ``length``.
    """
    return rollout_round_stacked([env], learner.alone(), [0], np.asarray(case_ids)[None],
                                 np.asarray(active)[None], config=config,
                                 first_episode=np.array([first_episode]), rngs=[rng],
                                 env_seeds=[env_seed], buffers=[buffer])[0]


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


def train_online_stacked(env: BatchedEnv | Sequence[BatchedEnv], learner: LearnerCore,
                         case_ids: np.ndarray, config: OnlineConfig, *,
                         generators: Sequence[OnlineGenerators],
                         buffers: Sequence[ReplayBuffer | SequenceBuffer] | None = None,
                         states: Sequence[OnlineState] | None = None,
                         on_update: Callable[[int, dict[str, float]], None] | None = None,
                         on_round: Callable[[int, OnlineState, list[dict[str, float]]], None]
                         | None = None) -> list[OnlineState]:
    """Algorithm 1 over ``n_epochs`` passes of ``case_ids``, B cases per round, for every run
    of the learner core at once.

    Args:
        env: one env per run (each of B slots), or one env of ``R x B`` slots that steps
            every run's cases together. Exact per-run results with a joint env need an env
            whose transitions ignore the reset seed (the fitted patient model does; the
            toy env's start noise does not): its one ``reset`` gets all runs' seeds.
        learner: the learner core (updated in place).
        case_ids: ``(C,)`` training cases, shared by every run (each shuffles its own order).
        generators: per run, the named generators (their states advance; save them to resume).
        buffers: per run, the replay buffer (a new one of ``config.buffer_capacity`` if None).
        states: per run, the counters to resume from (fresh runs if None); they advance in
            place.
        on_update: ``on_update(run, metrics)`` after each of that run's gradient steps, with
            its metrics plus ``update``, ``epoch``, ``episodes`` and ``env_steps``.
        on_round: ``on_round(run, state, episodes)`` after each of that run's rounds, with
            the counters and the round's episode summaries (the place to checkpoint).
    Returns:
        Each run's final counters.

    The runs advance round by round together; a run resumed further along waits until the
    others reach it, and a run whose buffer has not reached ``learning_starts`` sits the
    round's updates out (as it would alone).
    """
    r = learner.n_runs
    envs = _Envs(env, r)
    case_ids = check_online_inputs(envs, learner, case_ids)
    if len(generators) != r:
        raise ValueError(f"need one OnlineGenerators per run ({r})")
    bufs = list(buffers) if buffers is not None else [
        replay_buffer(learner.config, config.buffer_capacity, envs.state_dim, envs.n_agents,
                      config)
        for _ in range(r)]
    for buf in bufs:
        check_data(learner.config, buf)
    sts = list(states) if states is not None else [OnlineState() for _ in range(r)]
    b = envs.b
    n_rounds = -(-case_ids.size // b)
    while True:
        for st in sts:  # a round boundary at the end of an epoch
            if st.next_round >= n_rounds:
                st.epoch, st.next_round, st.case_order = st.epoch + 1, 0, []
        pending = [i for i in range(r) if sts[i].epoch < config.n_epochs]
        if not pending:
            return sts
        cursor = min((sts[i].epoch, sts[i].next_round) for i in pending)
        runs = [i for i in pending if (sts[i].epoch, sts[i].next_round) == cursor]
        slots, active, n_cases = [], [], []
        for i in runs:
            st = sts[i]
            if not st.case_order:
                order = (generators[i].cases.permutation(case_ids) if config.shuffle_cases
                         else case_ids)
                st.case_order = [int(c) for c in order]
            chunk = np.asarray(st.case_order[st.next_round * b:(st.next_round + 1) * b])
            act = np.zeros(b, dtype=bool)
            act[:chunk.size] = True
            slots.append(np.resize(chunk, b))  # pad a short last round (masked)
            active.append(act)
            n_cases.append(chunk.size)
        seeds = [int(generators[i].env.integers(2**31)) for i in runs]
        episodes = rollout_round_stacked(
            envs, learner, runs, np.stack(slots), np.stack(active), config=config,
            first_episode=np.array([sts[i].episodes for i in runs]),
            rngs=[generators[i].explore for i in runs], env_seeds=seeds,
            buffers=[bufs[i] for i in runs])
        for j, i in enumerate(runs):
            sts[i].episodes += n_cases[j]
            sts[i].env_steps += sum(int(e["length"]) for e in episodes[j])
        n_up = {i: config.updates_per_case * n_cases[j] for j, i in enumerate(runs)
                if len(bufs[i]) >= max(config.learning_starts, 1)}
        for k in range(max(n_up.values(), default=0)):
            batches = [bufs[i].sample(config.batch_size, generators[i].replay)
                       if n_up.get(i, 0) > k else None for i in range(r)]
            metrics = learner.update(batches)
            if learner.last_td_abs is not None:  # prioritized replay: the new priorities
                td_abs = learner.last_td_abs.cpu().numpy()
                for i, b in enumerate(batches):
                    if b is not None:
                        bufs[i].update_priorities(td_abs[i])
            for i, m in enumerate(metrics):
                if m is not None and on_update is not None:
                    st = sts[i]
                    on_update(i, {"update": int(learner.n_updates[i]), "epoch": st.epoch,
                                  "episodes": st.episodes, "env_steps": st.env_steps, **m})
        for j, i in enumerate(runs):
            sts[i].next_round += 1
            if on_round is not None:
                on_round(i, sts[i], episodes[j])


def train_online(env: BatchedEnv, learner: Learner | RecurrentLearner, case_ids: np.ndarray,
                 config: OnlineConfig, *, generators: OnlineGenerators,
                 buffer: ReplayBuffer | SequenceBuffer | None = None,
                 state: OnlineState | None = None,
                 on_update: Callable[[dict[str, float]], None] | None = None,
                 on_round: Callable[[OnlineState, list[dict[str, float]]], None] | None = None,
                 ) -> OnlineState:
    """:func:`train_online_stacked` for one run: Algorithm 1 over ``n_epochs`` passes of
    ``case_ids``, B cases per round (``env.batch_size`` = B).

    Args and returns: those of :func:`train_online_stacked`, for the one run (``on_update``
    and ``on_round`` without the run index).
    """
    return train_online_stacked(
        [env], learner.alone(), case_ids, config, generators=[generators],
        buffers=None if buffer is None else [buffer], states=None if state is None else [state],
        on_update=None if on_update is None else lambda _, m: on_update(m),
        on_round=None if on_round is None else lambda _, st, eps: on_round(st, eps))[0]
