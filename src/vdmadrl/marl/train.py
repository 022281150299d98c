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
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vdmadrl.io import damaged, load_torch, read_json, save_torch, write_json, write_text
from vdmadrl.marl.buffer import TransitionSet
from vdmadrl.marl.config import TrainConfig, config_from_dict, config_to_dict
from vdmadrl.marl.learner import Learner
from vdmadrl.marl.offline import train_offline
from vdmadrl.marl.online import BatchedEnv, OnlineGenerators, OnlineState, train_online
from vdmadrl.marl.recurrent import RecurrentLearner, check_data, make_learner, replay_buffer
from vdmadrl.marl.sequences import SequenceSet
from vdmadrl.marl.value_check import VALUE_CHECK_FILE, value_check

__all__ = ["ResumeError", "TrainResult", "run_training"]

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


def run_training(config: TrainConfig, out_dir: str | Path, *, env: BatchedEnv | None = None,
                 case_ids: np.ndarray | None = None,
                 transitions: TransitionSet | SequenceSet | None = None,
                 n_actions: int | None = None, resume: bool = False,
                 progress: Progress | None = None, value_env: BatchedEnv | None = None,
                 value_case_ids: np.ndarray | None = None) -> TrainResult:
    """Train one mixer online (in ``env`` over ``case_ids``) or offline (on ``transitions``).

    Args:
        config: the resolved, frozen configuration (``config.mode`` picks the loop).
        out_dir: run directory (created).
        env: online mode: the batched patient-model env.
        case_ids: online mode: ``(C,)`` training case ids.
        transitions: offline mode: the recorded transitions (a :class:`SequenceSet` for
            ``config.learner.agent = "gru"``: ``marl.recurrent.offline_dataset`` builds either).
        n_actions: offline mode: number of action levels K (levels absent from the data
            still exist); online mode takes ``env.n_actions``.
        resume: continue from ``out_dir/checkpoint.pt`` (a fresh start if there is none).
        progress: optional ``progress(done, total, info)`` callback.
        value_env: the env of the value check (``config.value_check_every > 0``); online
            the default is ``env`` (the check resets it between two rounds, which start
            with a reset); offline it is needed.
        value_case_ids: the cases the check takes its first ``config.value_check_cases`` (by
            id) from; default ``case_ids``.
    Raises:
        ResumeError: ``resume`` and the run in ``out_dir`` cannot be resumed (its config
            differs, or its checkpoint is damaged or of other dimensions).
        ValueError: missing inputs for the mode; ``out_dir`` holds a run and ``resume`` is
            False.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path = out / CHECKPOINT_FILE
    if config.mode == "online":
        if env is None or case_ids is None:
            raise ValueError("online training needs env= and case_ids=")
        dims = {"n_agents": env.n_agents, "n_actions": env.n_actions, "state_dim": env.state_dim}
    else:
        if transitions is None or n_actions is None:
            raise ValueError("offline training needs transitions= and n_actions=")
        check_data(config.learner, transitions)
        dims = {"n_agents": transitions.n_agents, "n_actions": int(n_actions),
                "state_dim": transitions.state_dim}

    check_every = config.value_check_every
    check_cases = np.zeros(0, dtype=np.int64)
    if check_every > 0:
        value_env = value_env if value_env is not None else env
        pool = value_case_ids if value_case_ids is not None else case_ids
        if value_env is None or pool is None:
            raise ValueError("value_check_every > 0 needs value_env= and value_case_ids= in "
                             "offline mode (the env to roll the greedy policy out in)")
        check_cases = np.unique(np.asarray(pool, dtype=np.int64))[:config.value_check_cases]
        for name, value in dims.items():
            if getattr(value_env, name) != value:
                raise ValueError(f"value_env.{name}={getattr(value_env, name)} but the run "
                                 f"has {name}={value}")

    checkpoint = _open_run_folder(out, config, dims, resume,
                                  (METRICS_FILE, EPISODES_FILE, VALUE_CHECK_FILE))

    learner = make_learner(**dims, config=config.learner, seed=config.seed)
    generators = OnlineGenerators.from_seed(config.seed)
    buffer = replay_buffer(config.learner, config.online.buffer_capacity, dims["state_dim"],
                           dims["n_agents"])
    online_state = OnlineState()
    if checkpoint is not None:
        try:
            learner.load_state_dict(checkpoint["learner"])
            generators.load_state_dict(checkpoint["generators"])
            if config.mode == "online":
                buffer.load_state_dict(checkpoint["buffer"])
                online_state = OnlineState(**checkpoint["online_state"])
        except (KeyError, TypeError, ValueError, RuntimeError) as exc:
            raise unresumable(ckpt_path, exc) from None
        log.info("resuming %s at update %d", out, learner.n_updates)

    metrics_log = _CsvLog(out / METRICS_FILE)
    episodes_log = _CsvLog(out / EPISODES_FILE)
    value_log = _CsvLog(out / VALUE_CHECK_FILE)
    n_done = learner.n_updates
    metrics_log.truncate(lambda r: int(r["update"]) <= n_done)
    value_log.truncate(lambda r: int(r["update"]) <= n_done)
    episodes_log.truncate(lambda r: int(r["episode"]) < online_state.episodes)
    tb = _tensorboard(out, config.tensorboard, purge_step=n_done + 1 if checkpoint else None)
    last_ckpt = [learner.n_updates]

    def save_checkpoint() -> None:
        metrics_log.flush()
        episodes_log.flush()
        value_log.flush()
        state = {"dims": dims, "learner": learner.state_dict(),
                 "generators": generators.state_dict(),
                 "online_state": dataclasses.asdict(online_state)}
        if config.mode == "online":
            state["buffer"] = buffer.state_dict()
        save_torch(state, ckpt_path)
        last_ckpt[0] = learner.n_updates

    def on_update(row: dict[str, Any]) -> None:
        metrics_log.write(row)
        if tb is not None:
            for k, v in row.items():
                if k != "update":
                    tb.add_scalar(f"train/{k}", v, row["update"])
        if check_every > 0 and learner.n_updates % check_every == 0:
            check = {"update": learner.n_updates,
                     **value_check(value_env, learner, check_cases, seed=config.seed)}
            value_log.write(check)
            if tb is not None:
                for k, v in check.items():
                    if k != "update":
                        tb.add_scalar(f"value_check/{k}", v, check["update"])
        if config.mode == "offline":
            if learner.n_updates % config.checkpoint_every == 0:
                save_checkpoint()
            if progress is not None:
                progress(learner.n_updates, config.offline.n_updates, row)

    try:
        if config.mode == "online":
            assert env is not None and case_ids is not None
            total = config.online.n_epochs * int(np.asarray(case_ids).size)

            def on_round(st: OnlineState, episodes: list[dict[str, float]]) -> None:
                nonlocal online_state
                online_state = st
                for e in episodes:
                    episodes_log.write({"epoch": st.epoch, **e})
                if learner.n_updates - last_ckpt[0] >= config.checkpoint_every:
                    save_checkpoint()
                if progress is not None:
                    progress(st.episodes, total, {"update": learner.n_updates,
                                                  "env_steps": st.env_steps,
                                                  "mean_return": float(np.mean(
                                                      [e["return"] for e in episodes]))})

            with flushed_denormals(config.flush_denormal):
                online_state = train_online(env, learner, np.asarray(case_ids), config.online,
                                            generators=generators, buffer=buffer,
                                            state=online_state, on_update=on_update,
                                            on_round=on_round)
        else:
            assert transitions is not None
            with flushed_denormals(config.flush_denormal):
                train_offline(transitions, learner, config.offline, rng=generators.replay,
                              on_update=on_update)
        save_checkpoint()
        learner.save(out / MODEL_FILE)
    finally:
        metrics_log.close()
        episodes_log.close()
        value_log.close()
        if tb is not None:
            tb.close()
    return TrainResult(out_dir=out, learner=learner, n_updates=learner.n_updates,
                       env_steps=online_state.env_steps, episodes=online_state.episodes)
