"""Plain builders shared by the MARL tests (imported as ``from marlkit import ...``; fixtures
live in ``conftest.py``). They are functions, not fixtures: tests and module-level helpers
call them with arguments, in loops."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from vdmadrl.marl.buffer import TransitionBatch
from vdmadrl.marl.config import LearnerConfig


def small(mixer: str, *, widths: Mapping[str, dict] | None = None, **kw) -> LearnerConfig:
    """A LearnerConfig for ``mixer`` with one hidden layer of 16 units per agent
    (``agent_hidden``), ``widths[mixer]`` as the mixer's ``mixer_kwargs`` where given, and
    the other fields from ``kw`` (any of them overrides these)."""
    kw.setdefault("agent_hidden", (16,))
    if widths is not None:
        kw.setdefault("mixer_kwargs", dict(widths.get(mixer, {})))
    return LearnerConfig(mixer=mixer, **kw)


def random_batch(seed: int | np.random.Generator, b: int = 16, s: int = 3, n: int = 2,
                 k: int = 3, *, terminated: float | None = 0.2,
                 truncated: float | None = 0.2) -> TransitionBatch:
    """``b`` random transitions of ``n`` agents with ``k`` actions and ``s`` state columns,
    drawn from ``np.random.default_rng(seed)`` (a Generator is drawn from as it is, so
    successive calls give a stream of batches). Each transition is ``terminated`` and
    ``truncated`` with those probabilities; ``None`` is never, and draws nothing."""
    rng = np.random.default_rng(seed)

    def ends(p: float | None) -> np.ndarray:
        return np.zeros(b, bool) if p is None else rng.random(b) < p

    return TransitionBatch.from_numpy(
        state=rng.standard_normal((b, s)), actions=rng.integers(0, k, (b, n)),
        last_actions=rng.integers(-1, k, (b, n)), reward=rng.standard_normal(b),
        next_state=rng.standard_normal((b, s)), terminated=ends(terminated),
        truncated=ends(truncated))


def one_step_batch(b: int = 1, *, reward: float = 0.0, terminated: bool = False,
                   truncated: bool = False) -> TransitionBatch:
    """``b`` equal transitions of 2 agents in the zero state (3 columns), actions 0 after no
    previous action (-1), reward ``reward``, next state zero."""
    return TransitionBatch.from_numpy(
        state=np.zeros((b, 3)), actions=np.zeros((b, 2)), last_actions=np.full((b, 2), -1),
        reward=np.full(b, reward), next_state=np.zeros((b, 3)), terminated=np.full(b, terminated),
        truncated=np.full(b, truncated))


def online_alone_and_stacked(cfg: LearnerConfig, online, cases: np.ndarray,
                             seeds: tuple[int, ...] = (3, 4)):
    """Online training on the toy env (2 slots) of one run per seed alone, then the same
    runs stacked in one learner core. Returns ``(alone, buffers, stacked)``: each run's
    ``on_update`` rows alone, its replay buffer alone, and its rows stacked."""
    from vdmadrl.marl.games import ToyBatchedEnv
    from vdmadrl.marl.learner import Learner
    from vdmadrl.marl.online import OnlineGenerators, train_online, train_online_stacked
    from vdmadrl.marl.recurrent import make_stacked, replay_buffer

    alone, buffers = [], []
    for s in seeds:
        rows: list[dict] = []
        buf = replay_buffer(cfg, online.buffer_capacity, 3, 2, online)
        lr = Learner(n_agents=2, n_actions=3, state_dim=3, config=cfg, seed=s)
        train_online(ToyBatchedEnv(2), lr, cases, online, buffer=buf,
                     generators=OnlineGenerators.from_seed(s), on_update=rows.append)
        alone.append(rows)
        buffers.append(buf)
    core = make_stacked(n_agents=2, n_actions=3, state_dim=3, config=cfg, seeds=list(seeds))
    stacked: list[list[dict]] = [[] for _ in seeds]
    train_online_stacked([ToyBatchedEnv(2) for _ in seeds], core, cases, online,
                         generators=[OnlineGenerators.from_seed(s) for s in seeds],
                         on_update=lambda r, row: stacked[r].append(row))
    return alone, buffers, stacked


def assert_rows_close(want: list[dict], got: list[dict], rel: float = 1e-5) -> None:
    """The same updates with the same metrics, to ``rel`` (float rounding of R runs)."""
    assert len(got) == len(want)
    for w, g in zip(want, got, strict=True):
        assert w.keys() == g.keys()
        assert all(abs(w[k] - g[k]) <= rel * max(1.0, abs(w[k])) for k in w), (w, g)
