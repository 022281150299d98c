"""An outside reference for offline training: d3rlpy's single-agent learners over the joint action.

The multi-agent learners decompose Q_tot over two agents; the reference does not: one
d3rlpy Q network scores all ``K**2`` (propofol, remifentanil) level pairs as one discrete
action (row-major, propofol slowest, the order of
:func:`vdmadrl.marl.losses.joint_actions` and :func:`~vdmadrl.marl.losses.joint_index`).
It learns from the same offline transitions, with the same inputs as the agents: the
encoded state plus a one-hot of each drug's previous level (all zeros before the first),
so a difference between the two is the decomposition and the implementation, not the data.

Algorithms (:data:`ALGOS`), all from d3rlpy (Seno & Imai 2022, JMLR 23(315)):

* ``"dqn"``: DQN (Mnih et al. 2015), target ``r + gamma max_u Q_target(s', u)``;
* ``"double_dqn"``: Double DQN (van Hasselt et al. 2016), the target of this package's
  learners;
* ``"cql"``: discrete CQL (Kumar et al. 2020), Double DQN plus
  ``alpha (logsumexp_u Q(s, u) - Q(s, u_data))``, the single-agent form of
  ``LearnerConfig.cql_alpha``.

A run folder (:func:`train_reference`, ``vdmadrl train-reference``) holds ``config.json``
(``kind: "d3rlpy_reference"``, the resolved :class:`ReferenceConfig`, the dimensions),
``d3rlpy.json`` (d3rlpy's own config with the shapes), ``model.pt`` (the network and
optimiser state dicts, read back with the project's :func:`~vdmadrl.io.load_torch`,
``torch.load(weights_only=True)``, and handed to d3rlpy's modules: d3rlpy's own
``load_model`` is never called, as it leaves ``weights_only`` to torch's default and the
environment; d3rlpy's pickled ``.d3`` format is not used), ``metrics.csv`` (one row per ``log_every`` steps: d3rlpy's mean
losses) and ``inputs.json`` (data and simulator, as for every training run). The
evaluation loads it as a :class:`vdmadrl.eval.policies.ReferencePolicy`
(:func:`vdmadrl.eval.policies.load_policy` picks the class from the folder), labelled mixer
``"d3rlpy_<algo>"``, mode ``"offline"``.

Randomness: d3rlpy draws from the global ``random``, ``numpy`` and ``torch`` generators
(``d3rlpy.seed``); :func:`fit_reference` seeds them with the run's seed and puts their
previous states back afterwards, so a run is reproducible and leaves the caller's
generators as they were.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import json
import random
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vdmadrl.io import atomic_path, damaged, load_torch, read_json, write_json, write_text
from vdmadrl.marl.config import MAX_BATCH, MAX_UPDATES, MAX_WIDTH, within
from vdmadrl.marl.losses import joint_index
from vdmadrl.registry import Entry, Registry

__all__ = [
    "ALGOS",
    "D3RLPY_MISSING",
    "ReferenceConfig",
    "fit_reference",
    "is_reference_run",
    "load_fitted",
    "mdp_dataset",
    "reference_observation",
    "require_d3rlpy",
    "train_reference",
]

ALGOS = Registry("d3rlpy algorithm", [
    Entry("dqn", "d3rlpy.algos:DQNConfig", "DQN"),
    Entry("double_dqn", "d3rlpy.algos:DoubleDQNConfig", "Double DQN"),
    Entry("cql", "d3rlpy.algos:DiscreteCQLConfig", "discrete CQL"),
])
"""Algorithm key -> d3rlpy config class (imported on first use, after :func:`_d3rlpy`)."""

KIND = "d3rlpy_reference"
"""``config.json``'s ``kind`` of a reference run."""

CONFIG_FILE, D3RLPY_FILE, MODEL_FILE, METRICS_FILE = "config.json", "d3rlpy.json", "model.pt", "metrics.csv"


@dataclass(frozen=True)
class ReferenceConfig:
    """A d3rlpy reference run. The defaults match :class:`~vdmadrl.marl.config.LearnerConfig`
    and :class:`~vdmadrl.marl.config.OfflineConfig` where the two have the same knob."""

    algo: str = "cql"
    """One of :data:`ALGOS`."""
    n_steps: int = 20_000
    """Gradient steps."""
    batch_size: int = 128
    """Transitions per gradient step (d3rlpy samples uniformly with replacement)."""
    learning_rate: float = 5e-4
    """Adam step size."""
    gamma: float = 0.99
    """Discount per 30-s step."""
    target_update_interval: int = 200
    """Hard target copy every this many gradient steps."""
    hidden: tuple[int, ...] = (64, 64)
    """Hidden widths of the Q network's MLP encoder (ReLU)."""
    grad_clip_norm: float | None = 10.0
    """L2 norm clip of the gradients (None: none, d3rlpy's default)."""
    cql_alpha: float = 1.0
    """``"cql"``: weight of the conservative penalty (d3rlpy's default, Kumar et al.'s)."""
    log_every: int = 1000
    """Steps per d3rlpy epoch: one ``metrics.csv`` row each (``min(log_every, n_steps)``
    must divide ``n_steps``)."""

    def __post_init__(self) -> None:
        if self.algo not in ALGOS:
            raise ValueError(f"algo must be one of {sorted(ALGOS)}, got {self.algo!r}")
        for name in ("n_steps", "batch_size", "target_update_interval", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.learning_rate > 0:
            raise ValueError(f"learning_rate must be > 0, got {self.learning_rate}")
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {self.gamma}")
        if self.grad_clip_norm is not None and not self.grad_clip_norm > 0:
            raise ValueError(f"grad_clip_norm must be > 0 or None, got {self.grad_clip_norm}")
        if not self.cql_alpha >= 0:
            raise ValueError(f"cql_alpha must be >= 0, got {self.cql_alpha}")
        if any(h < 1 for h in self.hidden) or not self.hidden:
            raise ValueError(f"hidden must be widths >= 1, got {self.hidden}")
        for h in self.hidden:
            within("hidden widths", h, 1, MAX_WIDTH)
        for name, hi in (("n_steps", MAX_UPDATES), ("batch_size", MAX_BATCH),
                         ("target_update_interval", MAX_UPDATES), ("log_every", MAX_UPDATES)):
            within(name, getattr(self, name), 1, hi)
        if self.n_steps % self.steps_per_epoch:
            raise ValueError(f"n_steps must be a multiple of log_every={self.log_every}, "
                             f"got {self.n_steps}")

    @property
    def steps_per_epoch(self) -> int:
        return min(self.log_every, self.n_steps)


# ---------------------------------------------------------------------------------------------
# joint actions and observations
# ---------------------------------------------------------------------------------------------


def reference_observation(state: np.ndarray, last_actions: np.ndarray, n_levels: int) -> np.ndarray:
    """The reference's input: the agents' inputs side by side, ``(M, S), (M, N) -> (M, S +
    N K)`` float32: the encoded state, then each agent's previous level one-hot (``-1``, no
    previous action: all zeros; :func:`vdmadrl.marl.networks.one_hot_actions`)."""
    state = np.asarray(state, dtype=np.float32)
    last = np.asarray(last_actions, dtype=np.int64)
    if state.ndim != 2 or last.ndim != 2 or len(state) != len(last):
        raise ValueError(f"state must be (M, S) and last_actions (M, N), got {state.shape}, "
                         f"{last.shape}")
    if last.size and (last.min() < -1 or last.max() >= n_levels):
        raise ValueError(f"last_actions must be in [-1, {n_levels - 1}]")
    oh = (last[:, :, None] == np.arange(n_levels)).astype(np.float32)
    return np.concatenate([state, oh.reshape(len(last), -1)], axis=1)


def mdp_dataset(transitions: Any, n_levels: int) -> Any:
    """A d3rlpy ``MDPDataset`` of the transitions, each its own episode (exact for any order
    of the rows and for ``next_state`` that is not the next row's state):

    * not terminated: two rows ``[o_t, o_{t+1}]``, a timeout at the second, so d3rlpy's
      transition is ``(o_t, u_t, r_t, o_{t+1})`` and bootstraps from ``o_{t+1}`` (the end of a
      recorded case is a time limit, as in :func:`vdmadrl.marl.losses.td_target`);
    * terminated: one row ``[o_t]``, a terminal (no bootstrap).

    ``o_{t+1}`` carries ``u_t`` as the previous action, as the agents' input at ``t+1``
    does. The action space has all ``K**N`` joint actions, those the data lack included.

    Args:
        transitions: a :class:`~vdmadrl.marl.buffer.TransitionSet`.
        n_levels: K.
    """
    _d3rlpy()
    from d3rlpy.constants import ActionSpace
    from d3rlpy.dataset import MDPDataset

    a = transitions.arrays()
    n_agents = int(a["actions"].shape[1])
    if int(a["actions"].max()) >= n_levels:
        raise ValueError(f"transitions contain level {int(a['actions'].max())} but n_levels is "
                         f"{n_levels}")
    obs = reference_observation(a["state"], a["last_actions"], n_levels)
    next_obs = reference_observation(a["next_state"], a["actions"], n_levels)
    u = joint_index(a["actions"], n_levels)
    term = np.asarray(a["terminated"], dtype=bool)
    rows = np.where(term, 1, 2)                    # rows per transition
    start = np.concatenate([[0], np.cumsum(rows)[:-1]])
    total = int(rows.sum())
    observations = np.zeros((total, obs.shape[1]), np.float32)
    actions = np.zeros((total, 1), np.int64)
    rewards = np.zeros((total, 1), np.float32)
    terminals = np.zeros(total, np.float32)
    timeouts = np.zeros(total, np.float32)
    observations[start], actions[start, 0] = obs, u
    rewards[start, 0] = np.asarray(a["reward"], np.float32)
    terminals[start[term]] = 1.0
    nxt = start[~term] + 1
    observations[nxt] = next_obs[~term]
    timeouts[nxt] = 1.0
    return MDPDataset(observations, actions, rewards, terminals, timeouts,
                      action_space=ActionSpace.DISCRETE, action_size=n_levels**n_agents)


# ---------------------------------------------------------------------------------------------
# training
# ---------------------------------------------------------------------------------------------


D3RLPY_MISSING = ("the d3rlpy references (train-reference, the robust preset's d3rlpy_* "
                  "variants) need d3rlpy, an optional extra: pip install 'vdmadrl[robust]' "
                  "(in a clone: pip install -c constraints.txt -e '.[robust]')")
"""The error of a d3rlpy reference where d3rlpy is not installed: which extra brings it."""


def _d3rlpy() -> Any:
    """``import d3rlpy``, quiet: without the notice its ``gym`` dependency prints on stderr,
    and with d3rlpy's structlog console messages (which it configures at import) below
    WARNING dropped. Not installed: ``ModuleNotFoundError`` naming the extra to install."""
    try:
        if not _QUIETED:
            import logging

            with contextlib.redirect_stderr(io.StringIO()):
                import d3rlpy
            import structlog

            structlog.configure(
                wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))
            _QUIETED.append(True)
        import d3rlpy
    except ModuleNotFoundError as exc:
        if exc.name != "d3rlpy":
            raise
        raise ModuleNotFoundError(D3RLPY_MISSING, name="d3rlpy") from None
    return d3rlpy


def require_d3rlpy() -> None:
    """Check that d3rlpy imports (``ModuleNotFoundError`` naming the extra otherwise), before
    work that would reach a d3rlpy reference only hours later."""
    _d3rlpy()


_QUIETED: list[bool] = []


@contextlib.contextmanager
def _seeded(seed: int) -> Iterator[None]:
    """``d3rlpy.seed(seed)`` inside; the global random, numpy and torch states restored after."""
    import torch

    d3rlpy = _d3rlpy()
    py, npy, th = random.getstate(), np.random.get_state(), torch.random.get_rng_state()  # noqa: NPY002
    cudnn = torch.backends.cudnn.deterministic
    try:
        d3rlpy.seed(seed)
        yield
    finally:
        random.setstate(py)
        np.random.set_state(npy)  # noqa: NPY002 (d3rlpy samples from the global one)
        torch.random.set_rng_state(th)
        torch.backends.cudnn.deterministic = cudnn


def _algo_config(config: ReferenceConfig) -> Any:
    _d3rlpy()
    from d3rlpy.models.encoders import VectorEncoderFactory
    from d3rlpy.optimizers import AdamFactory

    kwargs: dict[str, Any] = {
        "batch_size": config.batch_size, "learning_rate": config.learning_rate,
        "gamma": config.gamma, "target_update_interval": config.target_update_interval,
        "encoder_factory": VectorEncoderFactory(hidden_units=list(config.hidden)),
        "optim_factory": AdamFactory(clip_grad_norm=config.grad_clip_norm),
    }
    if config.algo == "cql":
        kwargs["alpha"] = config.cql_alpha
    return ALGOS.load(config.algo)(**kwargs)


def fit_reference(transitions: Any, n_levels: int, config: ReferenceConfig, *, seed: int,
                  on_epoch: Callable[[int, dict[str, float]], None] | None = None) -> Any:
    """Train a d3rlpy learner on ``transitions`` (no files).

    Args:
        transitions: a :class:`~vdmadrl.marl.buffer.TransitionSet`.
        n_levels: K (levels absent from the data still exist).
        config: the run's settings.
        seed: seeds d3rlpy's initialisation and sampling (see the module docstring).
        on_epoch: ``on_epoch(steps_done, mean_losses)`` after every ``log_every`` steps.
    Returns:
        The fitted d3rlpy algorithm (``predict(obs)`` gives joint indices).
    """
    _d3rlpy()
    from d3rlpy.logging import NoopAdapterFactory

    with _seeded(seed):
        dataset = mdp_dataset(transitions, n_levels)
        algo = _algo_config(config).create(device="cpu:0")
        for epoch, metrics in algo.fitter(dataset, n_steps=config.n_steps,
                                          n_steps_per_epoch=config.steps_per_epoch,
                                          logger_adapter=NoopAdapterFactory(),
                                          show_progress=False, with_timestamp=False):
            if on_epoch is not None:
                on_epoch(epoch * config.steps_per_epoch,
                         {k: float(v) for k, v in metrics.items()})
    return algo


def _save(algo: Any, out: Path) -> None:
    _d3rlpy()
    from d3rlpy.base import LearnableConfigWithShape

    shaped = LearnableConfigWithShape(observation_shape=algo.impl.observation_shape,
                                      action_size=algo.impl.action_size, config=algo.config)
    write_text(out / D3RLPY_FILE, shaped.serialize())
    with atomic_path(out / MODEL_FILE) as tmp:
        algo.save_model(str(tmp))


def load_fitted(run_dir: str | Path) -> Any:
    """The fitted d3rlpy algorithm of a reference run folder (:func:`train_reference`); a
    damaged file is a ValueError naming it."""
    import pickle

    _d3rlpy()
    from d3rlpy.base import LearnableConfigWithShape

    run_dir = Path(run_dir)
    bad = (KeyError, TypeError, ValueError, RuntimeError, EOFError, pickle.UnpicklingError)
    try:
        shaped = LearnableConfigWithShape.deserialize((run_dir / D3RLPY_FILE).read_text())
        algo = shaped.create(device="cpu:0")
    except bad as exc:
        raise damaged(run_dir / D3RLPY_FILE, "d3rlpy reference config", exc) from None
    # the project's own safe loader (torch.load(weights_only=True), whatever torch's default
    # or TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD say), then the state handed to d3rlpy's modules:
    # d3rlpy's load_model calls torch.load without weights_only
    state = load_torch(run_dir / MODEL_FILE, what="d3rlpy reference model")
    modules = algo.impl.modules.create_checkpointer(algo.impl.device).modules
    if not isinstance(state, dict) or set(state) != set(modules):
        keys = sorted(state) if isinstance(state, dict) else type(state).__name__
        raise damaged(run_dir / MODEL_FILE, "d3rlpy reference model",
                      f"expected the state of {sorted(modules)}, got {keys}")
    try:
        for name, module in modules.items():
            module.load_state_dict(state[name])
    except bad as exc:
        raise damaged(run_dir / MODEL_FILE, "d3rlpy reference model", exc) from None
    return algo


def train_reference(transitions: Any, n_levels: int, out: str | Path, config: ReferenceConfig,
                    *, seed: int, progress: Callable[[int, int, dict], None] | None = None
                    ) -> Path:
    """One d3rlpy learner on ``transitions``, into the run folder ``out``: ``config.json``,
    ``metrics.csv``, ``d3rlpy.json`` and ``model.pt`` (the module docstring). The command
    that loads the data and writes ``inputs.json`` is :func:`vdmadrl.commands.train_reference`.

    Args:
        transitions: a :class:`~vdmadrl.marl.buffer.TransitionSet`.
        n_levels: K.
        out: the run folder (created; an earlier run there is refused).
        config: the run's settings.
        seed: the run's seed.
        progress: ``progress(steps_done, n_steps, mean_losses)`` every ``log_every`` steps.
    Returns:
        ``out``.
    """
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    out = Path(out)
    if (out / MODEL_FILE).exists() or (out / METRICS_FILE).exists():
        raise ValueError(f"{out} already holds a run; choose another out")
    out.mkdir(parents=True, exist_ok=True)
    ts, cfg = transitions, config
    write_json(out / CONFIG_FILE, {
        "kind": KIND, "mode": "offline", "seed": seed, "mixer": f"d3rlpy_{cfg.algo}",
        "n_levels": n_levels, "n_agents": ts.n_agents, "state_dim": ts.state_dim,
        "n_transitions": len(ts), "d3rlpy_version": _d3rlpy().__version__,
        "reference": json.loads(json.dumps(dataclasses.asdict(cfg))),
    }, indent=2)
    with (out / METRICS_FILE).open("w", newline="") as fh:
        writer: csv.DictWriter | None = None

        def on_epoch(step: int, losses: dict[str, float]) -> None:
            nonlocal writer
            row = {"update": step, **losses}
            if writer is None:
                writer = csv.DictWriter(fh, fieldnames=list(row))
                writer.writeheader()
            writer.writerow(row)
            fh.flush()
            if progress is not None:
                progress(step, cfg.n_steps, losses)

        fitted = fit_reference(ts, n_levels, cfg, seed=seed, on_epoch=on_epoch)
    _save(fitted, out)
    return out


def is_reference_run(run_dir: str | Path) -> bool:
    """Whether ``run_dir/config.json`` is a reference run's (:func:`train_reference`)."""
    path = Path(run_dir) / CONFIG_FILE
    if not path.exists():
        return False
    cfg = read_json(path, what="run config")
    return isinstance(cfg, dict) and cfg.get("kind") == KIND
