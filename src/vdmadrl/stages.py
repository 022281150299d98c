"""Stages with declared inputs and outputs, one runner that stamps and skips them, and the
executor that runs independent stages in parallel (a process pool or Ray).

A :class:`Stage` is a top-level function (so a worker process can import it), the keyword
arguments it is called with (its inputs: paths and configs), the files it writes and the
stages whose outputs it reads. A stage is *current* when its stamp
(``ROOT/.stamps/<name>.json``) records the same key, a hash of its function, its arguments
and the keys of the stages it reads, and its outputs are still what it wrote: the stamp
holds a SHA-256 digest of every output (a folder's: of the files in it), checked before the
stage is skipped, so an output edited, truncated or removed since reruns its stage (and, its
key being the same, only the stages downstream whose own outputs it changes). Changing a
setting reruns that stage and everything downstream of it, and nothing else. Paths inside
``ROOT`` enter the key relative to it (:func:`relative_to_root`): a finished run folder that
is moved or copied stays current. A stamp that cannot be read (damaged, foreign, of another
shape) is a stage that is not current, with a warning naming it, never an error. :meth:`StageRunner.run` runs one stage in
this process (with a progress callback when the stage takes one);
:meth:`StageRunner.run_parallel` runs independent stages through the executor. Both stamp
the same way, so a rerun skips a training run exactly as it skips a dataset.

A stage whose function takes an ``attempt`` parameter is told its key (not part of the key:
an option), so that it can recognise its own interrupted work: the training stages resume
runs killed mid-way from their checkpoints when the folder was started under the same key,
and start afresh otherwise. :meth:`StageRunner.run_parallel` starts the stages with the
largest ``cost`` first (longest-processing-time order), so that a long stage does not start
last and leave the other workers idle at the end. Its progress is the cost-weighted fraction
of the work done, from the progress the stages report as they run (in worker processes too,
through a queue), so that a bar over stages of an hour each moves, and its time estimate
weighs a long stage as long; on Ray it counts finished stages only.
"""

from __future__ import annotations

import hashlib
import inspect
import json
import logging
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import MISSING, asdict, dataclass, field, fields, is_dataclass, replace
from pathlib import Path
from typing import Any

from vdmadrl.io import write_json

log = logging.getLogger(__name__)

__all__ = ["EXECUTORS", "Stage", "StageRunner", "digest", "plain", "relative_to_root", "run_jobs",
           "stable_hash"]

EXECUTORS: tuple[str, ...] = ("process", "ray")
"""Where parallel stages run: a local process pool, or Ray (the ``ray`` extra)."""

Progress = Callable[..., None]
"""``progress(stage label, done, total)``."""


def plain(x: Any) -> Any:
    """``x`` as JSON-ready data: dataclasses and mappings as sorted dicts, tuples as lists,
    paths as strings."""
    if is_dataclass(x) and not isinstance(x, type):
        return plain(asdict(x))
    if isinstance(x, Mapping):
        return {str(k): plain(v) for k, v in sorted(x.items(), key=lambda kv: str(kv[0]))}
    if isinstance(x, list | tuple):
        return [plain(v) for v in x]
    if isinstance(x, Path):
        return str(x)
    return x


def _non_default(x: Any) -> Any:
    """:func:`plain`, except that a dataclass keeps only the fields that differ from their
    defaults: a field added later with a default leaves the keys of earlier stages as they
    were. (The flip side: a changed default does not invalidate a stamp; ``--force`` does.)"""
    if is_dataclass(x) and not isinstance(x, type):
        out = {}
        for f in fields(x):
            v = getattr(x, f.name)
            if f.default is not MISSING:
                default = f.default
            elif f.default_factory is not MISSING:
                default = f.default_factory()
            else:
                default = MISSING
            if default is MISSING or v != default:
                out[f.name] = _non_default(v)
        return out
    if isinstance(x, Mapping):
        return {str(k): _non_default(v) for k, v in sorted(x.items(), key=lambda kv: str(kv[0]))}
    if isinstance(x, list | tuple):
        return [_non_default(v) for v in x]
    if isinstance(x, Path):
        return str(x)
    return x


def stable_hash(obj: Any) -> str:
    """SHA-256 of a JSON rendering of ``obj`` (dataclasses, dicts, lists, scalars, paths);
    dataclass fields at their defaults are left out (:func:`_non_default`)."""
    return hashlib.sha256(json.dumps(_non_default(obj), sort_keys=True,
                                     default=str).encode()).hexdigest()[:16]


ROOT_MARK = "$ROOT"
"""How a path inside the output folder is written in a stage key (:func:`relative_to_root`)."""


def relative_to_root(x: Any, root: str | os.PathLike[str]) -> Any:
    """``x`` with every path inside ``root`` (a :class:`~pathlib.Path`, or a string holding a
    path separator) written as ``"$ROOT/<relative path>"``; anything else as it is.

    A stage's key is computed from this, so that it depends on what is inside the output
    folder, not on where the folder is (``demo/data/general.parquet`` and
    ``/moved/demo/data/general.parquet`` are the same input of a run in ``demo`` or in
    ``/moved/demo``).

    >>> relative_to_root({"out": Path("/runs/demo/data/g.parquet"), "n": 3}, "/runs/demo")
    {'out': '$ROOT/data/g.parquet', 'n': 3}
    """
    base = os.path.abspath(root)

    def rel(p: str) -> str | None:
        full = os.path.abspath(p)
        if full == base:
            return ROOT_MARK
        if full.startswith(base + os.sep):
            return ROOT_MARK + "/" + Path(os.path.relpath(full, base)).as_posix()
        return None

    def walk(v: Any) -> Any:  # configs (dataclasses) hold no paths: left as they are
        if isinstance(v, Path):
            r = rel(str(v))
            return v if r is None else r
        if isinstance(v, str) and os.sep in v:
            r = rel(v)
            return v if r is None else r
        if isinstance(v, Mapping):
            return {k: walk(w) for k, w in v.items()}
        if isinstance(v, list):
            return [walk(w) for w in v]
        if isinstance(v, tuple):
            return tuple(walk(w) for w in v)
        return v

    return walk(x)


def digest(path: str | os.PathLike[str]) -> str | None:
    """SHA-256 (hex, 16 digits) of a file's bytes, or of a folder's files (their paths
    relative to it and their digests, hidden files left out: temporary files and marks);
    None when ``path`` does not exist."""
    path = Path(path)
    if path.is_file():
        h = hashlib.sha256()
        with path.open("rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
        return h.hexdigest()[:16]
    if path.is_dir():
        h = hashlib.sha256(b"folder")
        for p in sorted(path.rglob("*")):
            rel = p.relative_to(path)
            if p.is_file() and not any(part.startswith(".") for part in rel.parts):
                h.update(f"{rel.as_posix()}\0{digest(p)}\n".encode())
        return h.hexdigest()[:16]
    return None


@dataclass(frozen=True)
class Stage:
    """One step of the pipeline.

    Attributes:
        name: unique stage name (also the stamp's file name), e.g. ``"prepare-general"``.
        fn: a top-level function; called as ``fn(**kwargs)`` (plus ``progress=`` when it
            has that parameter: ``progress(done, total)``); returns a dict of facts for the
            report, or None.
        kwargs: its inputs (paths, configs, seeds); all of them go into the stamp's key.
        outputs: files or folders that must exist for the stage to count as done.
        after: names of the stages whose outputs this one reads.
        options: further arguments that do not change the outputs (e.g. worker counts); not
            part of the key.
        label: what a progress bar calls it (default: ``name``).
        cost: a rough relative estimate of its work; :meth:`StageRunner.run_parallel` starts
            the costliest first (ties keep their order). Not part of the key.
    """

    name: str
    fn: Callable[..., dict | None]
    kwargs: Mapping[str, Any]
    outputs: Sequence[Path]
    after: Sequence[str] = ()
    options: Mapping[str, Any] = field(default_factory=dict)
    label: str = ""
    cost: float = 0.0

    def call(self, progress: Callable[[int, int], None] | None = None) -> dict:
        kwargs = {**self.kwargs, **self.options}
        if progress is not None and "progress" in inspect.signature(self.fn).parameters:
            kwargs["progress"] = progress
        return plain(self.fn(**kwargs) or {})

    def with_attempt(self, key: str) -> Stage:
        """This stage told its key (``attempt=key``) when its function takes ``attempt``."""
        if "attempt" not in inspect.signature(self.fn).parameters:
            return self
        return replace(self, options={**self.options, "attempt": key})


@dataclass
class StageRunner:
    """Runs stages, skipping the current ones, and records their keys, timings and facts.

    Args:
        root: the output folder (stamps go to ``root/.stamps``).
        force: rerun every stage even when current.
        executor: ``"process"`` or ``"ray"`` for :meth:`run_parallel`.
        n_workers: parallel workers (1: run in this process, one after another).
        progress: ``progress(label, done, total)`` for long stages; :meth:`run_parallel`
            passes a fourth argument, the part of ``done`` that resumed stages had done
            before this invocation (for a bar's time estimate).
    """

    root: Path
    force: bool = False
    executor: str = "process"
    n_workers: int = 1
    progress: Progress | None = None
    keys: dict[str, str] = field(default_factory=dict)
    legacy_keys: dict[str, str] = field(default_factory=dict)
    """The keys the stages would have had before paths entered them relative to ``root``
    (a stamp of that form, without output digests, is adopted once: :meth:`_current`)."""
    timings: dict[str, float] = field(default_factory=dict)
    facts: dict[str, dict] = field(default_factory=dict)
    skipped: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.executor not in EXECUTORS:
            raise ValueError(f"executor must be one of {EXECUTORS}, got {self.executor!r}")
        if self.n_workers < 1:
            raise ValueError(f"n_workers must be >= 1, got {self.n_workers}")

    def _stamp(self, name: str) -> Path:
        return self.root / ".stamps" / f"{name}.json"

    def key(self, stage: Stage) -> str:
        """The stage's key: its function, arguments (paths inside ``root`` relative to it:
        :func:`relative_to_root`) and upstream keys."""
        missing = [a for a in stage.after if a not in self.keys]
        if missing:
            raise ValueError(f"stage {stage.name!r} runs after {missing}, which have not run")
        fn = f"{stage.fn.__module__}.{stage.fn.__qualname__}"
        return stable_hash({"fn": fn, "kwargs": relative_to_root(dict(stage.kwargs), self.root),
                            "after": [self.keys[a] for a in stage.after]})

    def _legacy_key(self, stage: Stage) -> str:
        """The key of the stamps written before :func:`relative_to_root` (absolute paths)."""
        fn = f"{stage.fn.__module__}.{stage.fn.__qualname__}"
        return stable_hash({"fn": fn, "kwargs": stage.kwargs,
                            "after": [self.legacy_keys.get(a, "") for a in stage.after]})

    def _outputs(self, stage: Stage) -> dict[str, str | None]:
        """``{output (relative to root where inside it): digest}`` of the stage's outputs."""
        return {str(relative_to_root(Path(p), self.root)): digest(p) for p in stage.outputs}

    def _read_stamp(self, stage: Stage) -> dict | None:
        """The stage's stamp, or None when there is none or it cannot be read (a warning
        names the file: a damaged stamp is a stage that is not current)."""
        stamp = self._stamp(stage.name)
        if not stamp.exists():
            return None
        try:
            saved = json.loads(stamp.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            log.warning("stage %s: its stamp %s cannot be read (%s); the stage reruns",
                        stage.name, stamp, type(exc).__name__)
            return None
        if not isinstance(saved, dict) or not isinstance(saved.get("key"), str):
            log.warning("stage %s: its stamp %s is not a stage stamp; the stage reruns",
                        stage.name, stamp)
            return None
        return saved

    def _current(self, stage: Stage, key: str) -> bool:
        legacy = self.legacy_keys[stage.name] = self._legacy_key(stage)
        saved = None if self.force else self._read_stamp(stage)
        if saved is None or not all(Path(p).exists() for p in stage.outputs):
            return False
        facts = saved.get("facts", {})
        facts = facts if isinstance(facts, dict) else {}
        try:
            seconds = float(saved.get("seconds", 0.0))
        except (TypeError, ValueError):
            seconds = 0.0
        outputs = self._outputs(stage)
        if saved["key"] == key:
            recorded = saved.get("outputs")
            if recorded != outputs:
                where = {str(relative_to_root(Path(p), self.root)): p for p in stage.outputs}
                changed = [str(where[o]) for o in outputs if not isinstance(recorded, dict)
                           or recorded.get(o) != outputs[o]]
                log.warning("stage %s: its outputs changed since it ran (%s); the stage reruns",
                            stage.name, ", ".join(changed) or "stamp without digests")
                return False
        elif saved["key"] == legacy and "outputs" not in saved:
            # written before stamps held digests and relative paths: adopted as they are, once
            log.info("stage %s: stamp of an earlier version adopted", stage.name)
            self._record(stage, key, facts, seconds)
        else:
            return False
        log.info("stage %s is current, skipped", stage.name)
        self.keys[stage.name] = key
        self.timings[stage.name] = seconds
        self.facts[stage.name] = facts
        self.skipped.append(stage.name)
        return True

    def _record(self, stage: Stage, key: str, facts: dict, seconds: float) -> None:
        stamp = self._stamp(stage.name)
        stamp.parent.mkdir(parents=True, exist_ok=True)
        write_json(stamp, {"key": key, "seconds": seconds, "facts": facts,  # whole or not at all
                           "outputs": self._outputs(stage)})
        self.keys[stage.name] = key
        self.timings[stage.name] = seconds
        self.facts[stage.name] = facts

    def run(self, stage: Stage) -> dict:
        """Run ``stage`` in this process unless it is current; return its facts."""
        key = self.key(stage)
        if self._current(stage, key):
            return self.facts[stage.name]
        self._stamp(stage.name).unlink(missing_ok=True)  # outputs a killed rerun half-rewrote
        label = stage.label or stage.name                # are not current
        cb = (lambda done, total: self.progress(label, done, total)) if self.progress else None
        t0 = time.perf_counter()
        facts = stage.with_attempt("" if self.force else key).call(cb)
        self._record(stage, key, facts, time.perf_counter() - t0)
        return facts

    def run_parallel(self, stages: Sequence[Stage], *, label: str = "parallel") -> dict[str, dict]:
        """Run independent stages through the executor (the current ones are skipped);
        returns name -> facts. Progress counts finished stages under ``label``."""
        keys = {s.name: self.key(s) for s in stages}
        todo = sorted((s for s in stages if not self._current(s, keys[s.name])),
                      key=lambda s: -s.cost)
        for s in todo:
            self._stamp(s.name).unlink(missing_ok=True)
        # progress: len(todo) x the cost-weighted fraction of the work done
        positive = [s.cost for s in todo if s.cost > 0]
        unknown = sum(positive) / len(positive) if positive else 1.0  # a stage without a cost
        weight = {s.name: s.cost if s.cost > 0 else unknown for s in todo}
        total_weight = sum(weight.values()) or 1.0
        frac: dict[str, float] = {}
        done = resumed = 0.0  # resumed: what the stages' first reports found done already

        def show() -> None:
            if self.progress:
                self.progress(label, done, len(todo), resumed)

        def report(stage: Stage, n: int, total: int, running: bool = True) -> None:
            nonlocal done, resumed
            if total <= 0 or stage.name not in weight:
                return
            f = min(max(n / total, 0.0), 1.0)
            step = len(todo) * weight[stage.name] * (f - frac.get(stage.name, 0.0)) / total_weight
            if running and stage.name not in frac:  # a resumed stage's work before this
                resumed += step  # invocation (a fresh stage's first report is a step or two)
            done += step
            frac[stage.name] = f
            show()

        def finished(stage: Stage, facts: dict, seconds: float) -> None:
            nonlocal done
            self._record(stage, keys[stage.name], facts, seconds)
            report(stage, 1, 1, running=False)  # a stage that reported nothing ran here
            if len(frac) == len(todo) and all(f >= 1.0 for f in frac.values()):
                done = len(todo)  # exact at the end, whatever the rounding
                show()

        t0 = time.perf_counter()
        run_jobs([s.with_attempt("" if self.force else keys[s.name]) for s in todo], finished,
                 executor=self.executor, n_workers=self.n_workers,
                 report=report if self.progress else None)
        if todo:
            self.timings[f"{label} (wall, {len(todo)} stages)"] = time.perf_counter() - t0
        return {s.name: self.facts[s.name] for s in stages}


REPORT_EVERY_S = 2.0
"""The least seconds between two progress reports of one stage (its last one always goes)."""


class _Throttled:
    """``progress(done, total)`` of one stage, passed on to ``sink(name, done, total)`` at
    most every :data:`REPORT_EVERY_S` seconds, and always when done reaches total."""

    def __init__(self, name: str, sink: Callable[[str, int, int], None]) -> None:
        self.name, self.sink, self.last = name, sink, -float("inf")

    def __call__(self, done: int, total: int) -> None:
        now = time.monotonic()
        if done >= total or now - self.last >= REPORT_EVERY_S:
            self.last = now
            self.sink(self.name, int(done), int(total))


def _timed_call(stage: Stage, worker: bool = False, queue: Any = None,
                report: Callable[[str, int, int], None] | None = None) -> tuple[dict, float]:
    """Run a stage: its facts and its seconds (picklable: a top-level function). In a worker
    process torch runs one thread: the parallelism is the workers, one per core. Its
    progress goes to ``queue`` (as ``(name, done, total)``, from a worker) or to ``report``
    (in this process), throttled (:class:`_Throttled`)."""
    if worker:
        import torch

        torch.set_num_threads(1)
    sink = (lambda *msg: queue.put(msg)) if queue is not None else report
    t0 = time.perf_counter()
    facts = stage.call(_Throttled(stage.name, sink) if sink is not None else None)
    return facts, time.perf_counter() - t0


def run_jobs(stages: Sequence[Stage], finished: Callable[[Stage, dict, float], None], *,
             executor: str = "process", n_workers: int = 1,
             report: Callable[[Stage, int, int], None] | None = None) -> None:
    """Run stages in parallel processes or on Ray; ``finished(stage, facts, seconds)`` is
    called in this process as each one ends, and ``report(stage, done, total)`` with the
    progress the running stages report (not on Ray). ``n_workers == 1`` runs them here, in
    order. When a stage fails, the stages not yet started are cancelled, the running ones
    finish (and are recorded), then its error is raised."""
    if not stages:
        return
    if executor == "ray":
        _run_ray(stages, finished, n_workers)
        return
    by_name = {s.name: s for s in stages}

    def relay(name: str, done: int, total: int) -> None:
        if report is not None:
            report(by_name[name], done, total)

    if n_workers <= 1:
        for s in stages:
            finished(s, *_timed_call(s, report=relay if report is not None else None))
        return
    import multiprocessing as mp
    import queue as queue_mod
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    ctx = mp.get_context("spawn")
    manager = ctx.Manager() if report is not None else None
    progress_queue = manager.Queue() if manager is not None else None

    def drain() -> None:
        while progress_queue is not None:
            try:
                relay(*progress_queue.get_nowait())
            except queue_mod.Empty:
                return

    error: BaseException | None = None
    try:
        with ProcessPoolExecutor(max_workers=n_workers, mp_context=ctx) as pool:
            futures = {pool.submit(_timed_call, s, True, progress_queue): s for s in stages}
            pending = set(futures)
            while pending:
                ready, pending = wait(pending, timeout=0.5 if manager else None,
                                      return_when=FIRST_COMPLETED)
                drain()
                for fut in ready:
                    if fut.cancelled():
                        continue
                    if fut.exception() is not None:  # the stages not yet started are not
                        if error is None:            # started; the running ones finish and
                            error = fut.exception()  # are recorded
                            for other in futures:
                                other.cancel()
                        continue
                    finished(futures[fut], *fut.result())
    finally:
        if manager is not None:
            manager.shutdown()
    if error is not None:
        raise error


def _run_ray(stages: Sequence[Stage], finished: Callable[[Stage, dict, float], None],
             n_workers: int) -> None:
    try:
        import ray
    except ImportError as exc:
        raise ValueError("--executor ray needs the optional extra: pip install 'vdmadrl[ray]'") from exc
    started = not ray.is_initialized()
    if started:
        ray.init(num_cpus=n_workers, include_dashboard=False, log_to_driver=False)
    try:
        remote = ray.remote(num_cpus=1)(_timed_call)
        refs = {remote.remote(s, True): s for s in stages}
        pending = list(refs)
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            finished(refs[ready[0]], *ray.get(ready[0]))
    finally:
        if started:
            ray.shutdown()
