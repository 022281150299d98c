"""``run_training``: one training run (online or offline) with files, checkpoints and resume.

Used by ``vdmadrl train --data FILE --sim DIR --mixer NAME --mode online|offline --seed S
--out DIR [--resume]``; the CLI builds the env (online) or the transition arrays (offline)
and a frozen :class:`~vdmadrl.marl.config.TrainConfig`, and shows a progress bar through
the ``progress`` callback. Files written to ``out_dir``:

* ``config.json``: the resolved config (``config_from_dict(TrainConfig, ...)`` reads it);
* ``metrics.csv``: one row per gradient step (always); TensorBoard events in ``tb/`` when
  ``tensorboard`` is importable and ``config.tensorboard``;
* ``episodes.csv`` (online): return and length of every training case;
* ``value_check.csv`` (when ``config.value_check_every > 0``): Q_tot at the first state of a
  fixed set of training cases against the discounted return of the greedy policy from there,
  one row per check (:mod:`vdmadrl.marl.value_check`). A file of its own, not columns of
  ``metrics.csv``: that header is fixed by its first row, so the columns would be NaN in all
  but one row in ``value_check_every``, and the paper's ``metrics.csv`` keeps its columns;
* ``checkpoint.pt``: the latest resumable state (learner, optimiser, replay buffer, RNG
  states, counters), written atomically every ``checkpoint_every`` gradient steps;
* ``model.pt``: the final learner (:meth:`Learner.load`; ``marl.recurrent.load_learner``
  loads either agent type).

:func:`run_training_stacked` trains the ``R >= 1`` runs of one mixer and mode (seeds) as one
learner core (:mod:`vdmadrl.marl.core`), each run into its own folder with these files;
:func:`run_training` is its ``R = 1`` case. ``TrainConfig.device`` puts the core on a GPU
(the files are CPU tensors whatever the device).

``resume=True`` continues from ``checkpoint.pt`` and reaches the same result as an
uninterrupted run: every random draw comes from named generators whose states are saved,
and the CSV rows written after the checkpoint are dropped and redone. An append is not
atomic, so a kill can leave a torn last row (``23,,,,,,``): on resume every row that does not
have one number per column is dropped too, and the CSV is rewritten atomically. JSON and
torch files are written atomically (:mod:`vdmadrl.io`); a damaged ``checkpoint.pt`` is a
``ValueError`` naming it.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import json
import logging
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vdmadrl.io import damaged, load_torch, read_json, save_torch, write_json, write_text
from vdmadrl.marl.buffer import TransitionSet
from vdmadrl.marl.config import TrainConfig, config_from_dict, config_to_dict
from vdmadrl.marl.core import LearnerCore
from vdmadrl.marl.learner import Learner
from vdmadrl.marl.offline import train_offline_stacked
from vdmadrl.marl.online import BatchedEnv, OnlineGenerators, OnlineState, train_online_stacked
from vdmadrl.marl.recurrent import RecurrentLearner, check_data, make_stacked, replay_buffer
from vdmadrl.marl.sequences import SequenceSet
from vdmadrl.marl.value_check import VALUE_CHECK_FILE, value_check

__all__ = ["ResumeError", "TrainResult", "run_training", "run_training_stacked", "train_device"]

log = logging.getLogger(__name__)

Progress = Callable[[int, int, dict[str, Any]], None]
"""``progress(done, total, info)``: episodes (online) or gradient steps (offline)."""

CONFIG_FILE, METRICS_FILE, EPISODES_FILE = "config.json", "metrics.csv", "episodes.csv"
CHECKPOINT_FILE, MODEL_FILE = "checkpoint.pt", "model.pt"


@dataclass(frozen=True)
class TrainResult:
    """What a run produced."""

    out_dir: Path
    learner: Learner | RecurrentLearner
    n_updates: int
    env_steps: int
    episodes: int


class _CsvLog:
    """Append-only CSV whose header is fixed by the first row; truncatable on resume."""

    def __init__(self, path: Path):
        self.path = path
        self._fh: Any = None
        self._writer: csv.DictWriter | None = None
        self._fields: list[str] | None = None
        if path.exists():
            with path.open(newline="") as fh:
                header = next(csv.reader(fh), None)
            self._fields = header

    def truncate(self, keep: Callable[[dict[str, str]], bool]) -> None:
        """Keep the well-formed rows for which ``keep(row)`` holds; rewrite atomically.

        A well-formed row has one value per header column and every value is a number
        (``nan`` included); anything else is the torn tail of an interrupted append.
        """
        if not self.path.exists() or not self._fields:
            return
        with self.path.open(newline="") as fh:
            raw = list(csv.reader(fh))[1:]
        rows = [dict(zip(self._fields, r, strict=True)) for r in raw
                if len(r) == len(self._fields) and all(map(_is_number, r))]
        if len(rows) < len(raw):
            log.warning("%s: dropped %d malformed row(s) left by an interrupted write",
                        self.path, len(raw) - len(rows))
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=self._fields)
        w.writeheader()
        w.writerows(r for r in rows if keep(r))
        write_text(self.path, buf.getvalue())

    def write(self, row: dict[str, Any]) -> None:
        if self._writer is None:
            new = not self.path.exists() or self._fields is None
            if self._fields is None:
                self._fields = list(row)
            self._fh = self.path.open("a", newline="")
            self._writer = csv.DictWriter(self._fh, fieldnames=self._fields)
            if new:
                self._writer.writeheader()
        self._writer.writerow(row)

    def flush(self) -> None:
        if self._fh is not None:
            self._fh.flush()

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh, self._writer = None, None


def _tensorboard(out_dir: Path, enabled: bool, purge_step: int | None) -> Any:
    if not enabled:
        return None
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is an optional extra
        return None
    return SummaryWriter(str(out_dir / "tb"), purge_step=purge_step)


def _is_number(value: str) -> bool:
    try:
        float(value)
    except ValueError:
        return False
    return True


class ResumeError(ValueError):
    """A run folder that this code cannot resume: its ``config.json`` is missing, damaged or
    differs from the run's config (other settings, or a field this code does not know), or
    its checkpoint is damaged, of another format or of other dimensions. `reproduce` trains
    such a run afresh; `vdmadrl train --resume` reports it."""


def unresumable(path: Path, cause: BaseException | str) -> ResumeError:
    """The :class:`ResumeError` for a checkpoint ``path`` that cannot be loaded (``cause``)."""
    return ResumeError(str(damaged(path, "vdmadrl checkpoint", cause)))


def _open_run_folder(out: Path, config: TrainConfig, dims: dict[str, int], resume: bool,
                     logs: tuple[str, ...]) -> dict[str, Any] | None:
    """Check a run folder ``out`` and write its ``config.json``; returns the checkpoint to
    resume from (``resume`` and one exists), else None after removing the old ``logs``.

    The saved config must be ``config``: read back with the defaults of the fields it lacks
    (an option added since it was written, at its default, does not stop a resume; the
    stage keys of :mod:`vdmadrl.stages` follow the same rule).

    Raises:
        ResumeError: the folder's run cannot be resumed (see the class).
        ValueError: not ``resume`` and ``out`` already holds a run.
    """
    cfg = _json_roundtrip(config_to_dict(config))
    ckpt_path = out / CHECKPOINT_FILE
    checkpoint = None
    if resume and ckpt_path.exists():
        try:
            saved = read_json(out / CONFIG_FILE, what="run config")
        except (FileNotFoundError, ValueError) as exc:
            raise ResumeError(f"cannot resume {out}: {exc}") from None
        try:
            same = _json_roundtrip(config_to_dict(config_from_dict(TrainConfig, saved))) == cfg
        except (TypeError, ValueError):  # a field this code does not know
            same = False
        if not same:
            raise ResumeError(f"cannot resume {out}: its config.json differs from this config")
        checkpoint = _load_checkpoint(ckpt_path, dims)
    elif not resume and (ckpt_path.exists() or (out / METRICS_FILE).exists()):
        raise ValueError(f"{out} already holds a run; pass resume=True or choose another out_dir")
    else:
        for name in logs:
            (out / name).unlink(missing_ok=True)
    write_json(out / CONFIG_FILE, cfg, indent=2)
    return checkpoint


def _load_checkpoint(path: Path, dims: dict[str, int]) -> dict[str, Any]:
    try:
        ckpt = load_torch(path, what="vdmadrl checkpoint")
    except ValueError as exc:
        raise ResumeError(str(exc)) from None
    keys = {"dims", "learner", "generators", "online_state"}
    if not isinstance(ckpt, dict) or not keys <= set(ckpt):
        raise unresumable(path, f"expected the keys {sorted(keys)}")
    if ckpt["dims"] != dims:
        raise ResumeError(f"cannot resume from {path}: checkpoint dims {ckpt['dims']} != {dims}")
    return ckpt


@contextlib.contextmanager
def flushed_denormals(on: bool) -> Iterator[None]:
    """Denormal floats flushed to zero in this thread while inside, when ``on``
    (:attr:`~vdmadrl.marl.config.TrainConfig.flush_denormal`); IEEE arithmetic again after."""
    if not on:
        yield
        return
    import torch

    torch.set_flush_denormal(True)
    try:
        yield
    finally:
        torch.set_flush_denormal(False)


def _json_roundtrip(d: dict[str, Any]) -> dict[str, Any]:
    return json.loads(json.dumps(d))


def train_device(name: str) -> Any:
    """The ``torch.device`` of :attr:`TrainConfig.device <vdmadrl.marl.config.TrainConfig.device>`;
    ValueError naming the option where this machine has no such device."""
    import torch

    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device={name!r}: no CUDA GPU is available here (torch "
                         f"{torch.__version__}, built {'with' if torch.backends.cuda.is_built() else 'without'} "
                         "CUDA); train with device='cpu'")
    if device.type == "cuda" and device.index is not None and device.index >= torch.cuda.device_count():
        raise ValueError(f"device={name!r}: this machine has {torch.cuda.device_count()} CUDA GPU(s)")
    if device.type == "mps" and not torch.backends.mps.is_available():
        raise ValueError(f"device={name!r}: no Apple GPU (MPS) is available here; train with "
                         "device='cpu'")
    return device


def _check_group(configs: Sequence[TrainConfig]) -> None:
    """The runs of one stacked group differ in their seed only."""
    if not configs:
        raise ValueError("configs must hold at least one run")
    ref = dataclasses.replace(configs[0], seed=0)
    for k, c in enumerate(configs[1:], 1):
        other = dataclasses.replace(c, seed=0)
        if other != ref:
            diff = [f.name for f in dataclasses.fields(TrainConfig)
                    if getattr(other, f.name) != getattr(ref, f.name)]
            raise ValueError(f"configs[{k}] differs from configs[0] in {diff}: a stacked group "
                             f"shares everything but the seed")
    seeds = [c.seed for c in configs]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"the runs' seeds repeat: {seeds}")


class _RunFiles:
    """One run's folder: config check, checkpoint, CSV logs, TensorBoard, the value check's
    log; its generators, replay buffer and counters."""

    def __init__(self, config: TrainConfig, out_dir: str | Path, dims: dict[str, int],
                 resume: bool):
        self.config, self.dims = config, dims
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.ckpt_path = self.out / CHECKPOINT_FILE
        self.checkpoint = _open_run_folder(self.out, config, dims, resume,
                                           (METRICS_FILE, EPISODES_FILE, VALUE_CHECK_FILE))
        self.generators = OnlineGenerators.from_seed(config.seed)
        self.buffer = replay_buffer(config.learner, config.online.buffer_capacity,
                                    dims["state_dim"], dims["n_agents"])
        self.online_state = OnlineState()

    def restore(self, core: LearnerCore, run: int) -> None:
        if self.checkpoint is not None:
            try:
                core.load_run(run, self.checkpoint["learner"])
                self.generators.load_state_dict(self.checkpoint["generators"])
                if self.config.mode == "online":
                    self.buffer.load_state_dict(self.checkpoint["buffer"])
                    self.online_state = OnlineState(**self.checkpoint["online_state"])
            except (KeyError, TypeError, ValueError, RuntimeError) as exc:
                raise unresumable(self.ckpt_path, exc) from None
            log.info("resuming %s at update %d", self.out, core.n_updates[run])
        n_done = int(core.n_updates[run])
        self.metrics = _CsvLog(self.out / METRICS_FILE)
        self.episodes = _CsvLog(self.out / EPISODES_FILE)
        self.values = _CsvLog(self.out / VALUE_CHECK_FILE)
        self.metrics.truncate(lambda r: int(r["update"]) <= n_done)
        self.values.truncate(lambda r: int(r["update"]) <= n_done)
        self.episodes.truncate(lambda r: int(r["episode"]) < self.online_state.episodes)
        self.tb = _tensorboard(self.out, self.config.tensorboard,
                               purge_step=n_done + 1 if self.checkpoint else None)
        self.last_ckpt = n_done

    def save_checkpoint(self, core: LearnerCore, run: int) -> None:
        for h in (self.metrics, self.episodes, self.values):
            h.flush()
        state = {"dims": self.dims, "learner": core.run_state_dict(run),
                 "generators": self.generators.state_dict(),
                 "online_state": dataclasses.asdict(self.online_state)}
        if self.config.mode == "online":
            state["buffer"] = self.buffer.state_dict()
        save_torch(state, self.ckpt_path)
        self.last_ckpt = int(core.n_updates[run])

    def log_update(self, row: dict[str, Any], prefix: str = "train", log: Any = None) -> None:
        (self.metrics if log is None else log).write(row)
        if self.tb is not None:
            for k, v in row.items():
                if k != "update":
                    self.tb.add_scalar(f"{prefix}/{k}", v, row["update"])

    def close(self) -> None:
        for h in (getattr(self, "metrics", None), getattr(self, "episodes", None),
                  getattr(self, "values", None)):
            if h is not None:
                h.close()
        if getattr(self, "tb", None) is not None:
            self.tb.close()


def run_training_stacked(configs: Sequence[TrainConfig], out_dirs: Sequence[str | Path], *,
                         env: BatchedEnv | Sequence[BatchedEnv] | None = None,
                         case_ids: np.ndarray | None = None,
                         transitions: TransitionSet | SequenceSet
                         | Sequence[TransitionSet | SequenceSet] | None = None,
                         n_actions: int | None = None, resume: bool = False,
                         progress: Progress | None = None,
                         value_env: BatchedEnv | Sequence[BatchedEnv] | None = None,
                         value_case_ids: np.ndarray | None = None) -> list[TrainResult]:
    """Train the runs ``configs`` (one mixer and mode; they differ in their seed only) as one
    learner core, online (in ``env`` over ``case_ids``) or offline (on ``transitions``), each
    into its own folder: ``out_dirs[r]`` gets the files of the module docstring, with the
    numbers the run gets alone to float rounding (a single run: to the bit), and
    ``resume=True`` continues each run from its own checkpoint.

    Args:
        configs: the resolved, frozen configurations (``mode`` picks the loop).
        out_dirs: one run folder each (created).
        env: online: one env per run (B slots each; exact), or one env of ``R x B`` slots
            (faster; see :func:`~vdmadrl.marl.online.train_online_stacked` on exactness).
        case_ids: online: ``(C,)`` training case ids.
        transitions: offline: the recorded transitions (one set for all runs, or one each;
            a :class:`SequenceSet` for ``learner.agent = "gru"``:
            ``marl.recurrent.offline_dataset`` builds either).
        n_actions: offline: action levels K (levels absent from the data still exist);
            online takes the env's.
        resume: continue each run from its ``checkpoint.pt`` (a fresh start where there is
            none).
        progress: ``progress(done, total, info)`` over all runs (episodes online, gradient
            steps offline); with several runs ``info`` has ``run`` and that run's latest row.
        value_env: the env(s) of the value check (``value_check_every > 0``): one for all
            runs or one per run. Default online: each run's training env (the check resets
            it between two rounds, which start with a reset; a joint env of several runs
            needs its own); offline it is needed.
        value_case_ids: the cases the check takes its first ``value_check_cases`` (by id)
            from; default ``case_ids``.
    Raises:
        ResumeError: ``resume`` and a run in ``out_dirs`` cannot be resumed (its config
            differs, or its checkpoint is damaged or of other dimensions).
        ValueError: missing inputs for the mode; an out_dir holds a run and ``resume`` is
            False; configs that differ in more than the seed; not one out_dir per config;
            ``device`` not available here.
    """
    configs = list(configs)
    _check_group(configs)
    if len(out_dirs) != len(configs) or len({Path(o).resolve() for o in out_dirs}) != len(configs):
        raise ValueError("out_dirs must give one distinct folder per config")
    cfg0 = configs[0]
    device = train_device(cfg0.device)
    r = len(configs)
    if cfg0.mode == "online":
        if env is None or case_ids is None:
            raise ValueError("online training needs env= and case_ids=")
        ref = env[0] if isinstance(env, Sequence) else env
        dims = {"n_agents": ref.n_agents, "n_actions": ref.n_actions, "state_dim": ref.state_dim}
    else:
        if transitions is None or n_actions is None:
            raise ValueError("offline training needs transitions= and n_actions=")
        ts0 = transitions[0] if isinstance(transitions, Sequence) else transitions
        check_data(cfg0.learner, ts0)
        dims = {"n_agents": ts0.n_agents, "n_actions": int(n_actions),
                "state_dim": ts0.state_dim}

    check_every = cfg0.value_check_every
    check_cases = np.zeros(0, dtype=np.int64)
    value_envs: list[Any] = []
    if check_every > 0:
        if value_env is None and cfg0.mode == "online" and (r == 1 or isinstance(env, Sequence)):
            value_env = env
        pool = value_case_ids if value_case_ids is not None else case_ids
        if value_env is None or pool is None:
            raise ValueError("value_check_every > 0 needs value_env= and value_case_ids= in "
                             "offline mode (the env to roll the greedy policy out in), and "
                             "value_env= online with one env for several runs")
        value_envs = list(value_env) if isinstance(value_env, Sequence) else [value_env] * r
        if len(value_envs) != r:
            raise ValueError(f"value_env must be one env or one per run ({r})")
        check_cases = np.unique(np.asarray(pool, dtype=np.int64))[:cfg0.value_check_cases]
        for name, value in dims.items():
            for e in value_envs:
                if getattr(e, name) != value:
                    raise ValueError(f"value_env.{name}={getattr(e, name)} but the run "
                                     f"has {name}={value}")

    files = [_RunFiles(c, o, dims, resume) for c, o in zip(configs, out_dirs, strict=True)]
    core = make_stacked(**dims, config=cfg0.learner, seeds=[c.seed for c in configs],
                        device=device)

    def report(run: int, done: int, total: int, info: dict[str, Any]) -> None:
        if progress is not None:
            progress(done, total, info if r == 1 else {"run": run, **info})

    def on_update(run: int, row: dict[str, Any]) -> None:
        f = files[run]
        f.log_update(row)
        n = int(core.n_updates[run])
        if check_every > 0 and n % check_every == 0:
            check = {"update": n, **value_check(value_envs[run], core.learner(run), check_cases,
                                                seed=f.config.seed)}
            f.log_update(check, "value_check", f.values)
        if cfg0.mode == "offline":
            if n % cfg0.checkpoint_every == 0:
                f.save_checkpoint(core, run)
            report(run, int(core.n_updates.sum()), cfg0.offline.n_updates * r, row)

    try:
        for i, f in enumerate(files):
            f.restore(core, i)
        if cfg0.mode == "online":
            assert env is not None and case_ids is not None
            total = cfg0.online.n_epochs * int(np.asarray(case_ids).size) * r

            def on_round(run: int, st: OnlineState, episodes: list[dict[str, float]]) -> None:
                f = files[run]
                f.online_state = st
                for e in episodes:
                    f.episodes.write({"epoch": st.epoch, **e})
                if core.n_updates[run] - f.last_ckpt >= cfg0.checkpoint_every:
                    f.save_checkpoint(core, run)
                report(run, sum(g.online_state.episodes for g in files), total,
                       {"update": int(core.n_updates[run]), "env_steps": st.env_steps,
                        "mean_return": float(np.mean([e["return"] for e in episodes]))})

            with flushed_denormals(cfg0.flush_denormal):
                train_online_stacked(env if isinstance(env, Sequence) or r > 1 else [env], core,
                                     np.asarray(case_ids), cfg0.online,
                                     generators=[f.generators for f in files],
                                     buffers=[f.buffer for f in files],
                                     states=[f.online_state for f in files],
                                     on_update=on_update, on_round=on_round)
        else:
            assert transitions is not None
            with flushed_denormals(cfg0.flush_denormal):
                train_offline_stacked(transitions, core, cfg0.offline,
                                      rngs=[f.generators.replay for f in files],
                                      on_update=on_update)
        core.to("cpu")
        results = []
        for i, f in enumerate(files):
            f.save_checkpoint(core, i)
            core.learner(i).save(f.out / MODEL_FILE)
            results.append(TrainResult(out_dir=f.out, learner=core.learner(i),
                                       n_updates=int(core.n_updates[i]),
                                       env_steps=f.online_state.env_steps,
                                       episodes=f.online_state.episodes))
    finally:
        for f in files:
            f.close()
    return results


def run_training(config: TrainConfig, out_dir: str | Path, *, env: BatchedEnv | None = None,
                 case_ids: np.ndarray | None = None,
                 transitions: TransitionSet | SequenceSet | None = None,
                 n_actions: int | None = None, resume: bool = False,
                 progress: Progress | None = None, value_env: BatchedEnv | None = None,
                 value_case_ids: np.ndarray | None = None) -> TrainResult:
    """Train one mixer online (in ``env`` over ``case_ids``) or offline (on ``transitions``):
    :func:`run_training_stacked` for one run (its arguments, for that run).

    Raises:
        ResumeError: ``resume`` and the run in ``out_dir`` cannot be resumed (its config
            differs, or its checkpoint is damaged or of other dimensions).
        ValueError: missing inputs for the mode; ``out_dir`` holds a run and ``resume`` is
            False; ``config.device`` is not available here.
    """
    return run_training_stacked([config], [out_dir], env=env, case_ids=case_ids,
                                transitions=transitions, n_actions=n_actions, resume=resume,
                                progress=progress, value_env=value_env,
                                value_case_ids=value_case_ids)[0]
