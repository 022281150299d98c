"""The `vdmadrl` command line: a thin Typer layer over the functions users call from Python.

Progress bars live here (never in the library), and so does the mapping from flags to the
frozen config dataclasses.

Errors: every command runs inside :func:`_user_errors`. Bad input (a wrong option value, a
missing, unreadable or damaged file, an output that cannot be written: ``ValueError`` and
``OSError``; an optional extra not installed: ``ModuleNotFoundError``, naming the extra)
ends with one line ``error: <message>`` and exit status 2, the status click gives a
malformed command line. Anything else is a bug: one line ``error: <type>: <message>``
with a pointer to ``--verbose``, and exit status 1. ``--verbose`` prints the traceback too.
"""

from __future__ import annotations

import functools
import logging
import sys
import time
import traceback
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated

import click
import typer

from vdmadrl.marl.registry import mixer_class, mixer_keys

app = typer.Typer(help="VD-MADRL: multi-agent RL for propofol/remifentanil dosing.",
                  no_args_is_help=True, add_completion=False)
data_app = typer.Typer(help="Build datasets: the synthetic cohort and VitalDB preprocessing.",
                       no_args_is_help=True)
app.add_typer(data_app, name="data")
sim_app = typer.Typer(help="Patient models: fit one, or compare all eight (paper Tables I-II).",
                      no_args_is_help=True)
app.add_typer(sim_app, name="sim")


_VERBOSE = {"on": False}
"""Whether this invocation asked for ``--verbose`` (set by the app callback)."""


@app.callback()
def _main(verbose: Annotated[bool, typer.Option("--verbose", "-v", help="log INFO messages and "
                                                "show tracebacks")] = False) -> None:
    _VERBOSE["on"] = verbose
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")


LOG_EVERY_PCT = 10
"""Off a terminal (a log file, a pipe), a progress line every this many percent of a stage."""


def _clock(seconds: float) -> str:
    """``3725`` -> ``"1:02:05"``, ``65`` -> ``"01:05"``."""
    s = round(max(seconds, 0.0))
    h, rest = divmod(s, 3600)
    return f"{h}:{rest // 60:02d}:{rest % 60:02d}" if h else f"{rest // 60:02d}:{rest % 60:02d}"


class _Bar:
    """The progress of one stage on ``stream`` (default: stderr).

    On a terminal, a tqdm bar; elsewhere (output redirected to a file or a pipe, as long runs
    are), one plain line when the stage starts, one every :data:`LOG_EVERY_PCT` percent and
    one at the end, never a carriage return. Rates and times to go count only this
    invocation's work: the work found done when the stage starts (a resumed run; or
    ``resumed``, what the stages that resumed had done) is the bar's starting point, not
    work done at this invocation's speed.
    """

    def __init__(self, desc: str, unit: str, *, stream=None) -> None:
        self.desc, self.unit = desc, unit
        self.stream = sys.stderr if stream is None else stream
        isatty = getattr(self.stream, "isatty", None)
        self.tty = bool(isatty and isatty())
        self.bar = None
        self.t0 = 0.0
        self.start = None  # the work found done when this invocation started
        self.step = -1     # the last LOG_EVERY_PCT step printed (off a terminal)
        self.closed = False

    def update(self, done: float, total: float, resumed: float | None = None,
               postfix: dict | None = None) -> None:
        if self.closed:
            return
        done = round(float(done), 1)
        if self.start is None:
            self.start, self.t0 = done, time.monotonic()
        if resumed is not None:
            self.start = min(round(float(resumed), 1), done)
        if self.tty:
            self._tty(done, total, postfix)
        else:
            self._line(done, total)
        if total and done >= total:
            self.close()

    def _tty(self, done: float, total: float, postfix: dict | None) -> None:
        from tqdm.auto import tqdm

        if self.bar is None:
            self.bar = tqdm(total=total, initial=self.start, desc=self.desc, unit=self.unit,
                            dynamic_ncols=True, file=self.stream)
        self.bar.initial = min(self.start, done)  # tqdm's rate: (n - initial) / elapsed
        self.bar.n = int(done) if done.is_integer() else done
        if postfix:
            self.bar.set_postfix(postfix, refresh=False)
        self.bar.refresh()

    def _line(self, done: float, total: float) -> None:
        frac = done / total if total else 1.0
        step = int(frac * 100 // LOG_EVERY_PCT)
        if step <= self.step and done < total:
            return
        first = self.step < 0
        self.step = step
        count = f"{done:g}/{total:g} {self.unit}s"
        if first:
            since = f", resumed at {self.start:g}" if self.start else ""
            text = f"{self.desc}: {frac:.0%} ({count}){since}"
        else:
            elapsed = time.monotonic() - self.t0
            rate = (done - self.start) / elapsed if elapsed > 0 else 0.0
            eta = f", {_clock((total - done) / rate)} to go" if rate > 0 and done < total else ""
            speed = f", {rate:.3g} {self.unit}/s" if rate > 0 else ""
            text = f"{self.desc}: {frac:.0%} ({count}) in {_clock(elapsed)}{speed}{eta}"
        print(text, file=self.stream, flush=True)

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        if self.bar is not None:
            self.bar.close()


@contextmanager
def _progress(desc: str, unit: str = "case"):
    """A :class:`_Bar` exposed as a ``progress(done, total)`` callback."""
    bar = _Bar(desc, unit)
    try:
        yield lambda done, total: bar.update(done, total)
    finally:
        bar.close()


USER_ERRORS: tuple[type[BaseException], ...] = (ValueError, OSError, ModuleNotFoundError)
"""Exceptions that mean bad input, an unusable path or an optional extra not installed (the
message names it) (exit status 2); the rest are bugs (1)."""


def _one_line(exc: BaseException) -> str:
    lines = str(exc).strip().splitlines()
    return lines[0] if lines else type(exc).__name__


def _user_errors(fn):
    """Run a command; turn its exceptions into one line on stderr (see the module docstring)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except (click.exceptions.Exit, click.exceptions.Abort, click.ClickException):
            raise
        except Exception as exc:
            if _VERBOSE["on"]:
                typer.echo(traceback.format_exc().rstrip(), err=True)
            if isinstance(exc, USER_ERRORS):
                typer.echo(f"error: {_one_line(exc)}", err=True)
                raise typer.Exit(2) from None
            hint = "" if _VERBOSE["on"] else " (unexpected; run with --verbose for the traceback)"
            typer.echo(f"error: {type(exc).__name__}: {_one_line(exc)}{hint}", err=True)
            raise typer.Exit(1) from None

    wrapper.handles_errors = True  # checked for every command by tests/test_cli_errors.py
    return wrapper


def _at_least(low: float, **values: float | None) -> None:
    """Each option in ``values`` (``None``: not given) must be ``>= low``; else a ValueError
    naming the flag."""
    for name, value in values.items():
        if value is not None and not value >= low:
            raise ValueError(f"--{name.replace('_', '-')} must be >= {low:g}, got {value!r}")


@contextmanager
def _disk_full_under(folder: Path):
    """A full disk met by a write that names no file (a log appended to, a library's own
    write) is reported as under ``folder``, the command's output, with its free space; the
    atomic writers' errors already name their file (:func:`vdmadrl.io.disk_full`)."""
    from vdmadrl.io import DISK_FULL, disk_full

    try:
        yield
    except OSError as exc:
        if exc.errno not in DISK_FULL or "no space left on the disk" in str(exc):
            raise
        if exc.filename:
            raise disk_full(exc.filename, exc) from None
        raise disk_full(folder, exc, folder=True) from None


def _in_range(low: float, high: float, **values: float | None) -> None:
    """As :func:`_at_least`, and each must be ``<= high`` (a plausible size, budget or seed:
    refused before any work, not by a ``MemoryError`` or an overflow later); the message
    names the flag and the range."""
    _at_least(low, **values)
    for name, value in values.items():
        if value is not None and not value <= high:
            raise ValueError(f"--{name.replace('_', '-')} must be in [{low:,}, {high:,}], "
                             f"got {value!r}")


def _limits():
    """``(MAX_CASES, MAX_JOBS, MAX_SEED, MAX_BATCH_CASES)`` of :mod:`vdmadrl.config`."""
    from vdmadrl.config import MAX_BATCH_CASES, MAX_CASES, MAX_JOBS
    from vdmadrl.seeds import MAX_SEED

    return MAX_CASES, MAX_JOBS, MAX_SEED, MAX_BATCH_CASES


Department = Annotated[str, typer.Option(help="general | thoracic")]


@data_app.command("synth")
@_user_errors
def data_synth(
    out: Annotated[Path, typer.Option(help="folder to write cases.csv, <caseid>.vital, true_patients.parquet")],
    department: Department = "general",
    cases: Annotated[int | None, typer.Option(help="number of cases (default: the preset's)")] = None,
    seed: Annotated[int, typer.Option(help="master seed")] = 0,
    preset: Annotated[str | None, typer.Option(help="smoke | quick | paper: case count and lengths")] = None,
    jobs: Annotated[int | None, typer.Option(help="worker processes (default: all cores)")] = None,
    report: Annotated[bool, typer.Option("--report", help="print the cohort's calibration statistics "
                                                          "against VitalDB's")] = False,
    overwrite: Annotated[bool, typer.Option(help="replace case files in OUT that this command did not write")] = False,
) -> None:
    """Write a synthetic VitalDB cohort (VitalDB's formats, each case's true patient kept)."""
    from vdmadrl.io import check_writable
    from vdmadrl.physiology.calibration import cohort_report
    from vdmadrl.physiology.synth import PRESETS, synthesize

    max_cases, max_jobs, max_seed, _ = _limits()
    _in_range(1, max_cases, cases=cases)
    _in_range(1, max_jobs, jobs=jobs)
    _in_range(0, max_seed, seed=seed)
    if preset is not None and preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    check_writable(out, folder=True)
    p = PRESETS[preset or "quick"]
    n = cases if cases is not None else p.n_cases
    with _progress(f"synth {department}") as progress:
        summary = synthesize(out, department, n, seed, progress=progress, n_jobs=jobs,
                             caseend_range_s=p.caseend_range_s if preset else None,
                             overwrite=overwrite)
    typer.echo(f"wrote {summary.n_cases} cases ({summary.recording_h:.0f} h of recording, "
               f"{summary.n_records:,} records, {summary.bytes_written / 1e6:.1f} MB) to {out} in "
               f"{summary.elapsed_s:.1f} s; injected faults: {summary.faults}")
    if report:
        table = cohort_report(out)
        typer.echo("\ncalibration against VitalDB (median [IQR] over cases; target range):")
        for _, r in table.iterrows():
            mark = "ok " if r["median_in_target"] else "OFF"
            typer.echo(f"  {mark} {r['description']:<52} {r['median']:8.2f} [{r['q25']:.2f}-{r['q75']:.2f}]"
                       f"  target {r['target_lo']:g}-{r['target_hi']:g}  ({r['n']} cases)")


@data_app.command("prepare")
@_user_errors
def data_prepare(
    source: Annotated[str, typer.Option(help="'vitaldb' (the online open dataset) or a folder with "
                                             "cases.csv and <caseid>.vital/.csv/.parquet files")],
    out: Annotated[Path, typer.Option(help="the dataset to write (FILE.parquet)")],
    department: Department = "general",
    require_art_mbp: Annotated[bool, typer.Option(help="require Solar8000/ART_MBP (arterial line)")] = False,
    min_anesthesia_min: Annotated[float, typer.Option(help="minimum anesthesia duration, min")] = 0.0,
    exclude_volatile: Annotated[bool, typer.Option(help="drop cases with volatile/N2O tracks")] = False,
    max_cases: Annotated[int | None, typer.Option(help="at most this many selected cases")] = None,
    min_steps: Annotated[int | None, typer.Option(
        help="shortest kept case, 30-s steps (default: PreprocessConfig's, 120)")] = None,
    max_steps: Annotated[int | None, typer.Option(
        help="longest kept case, 30-s steps (default: PreprocessConfig's, 1000)")] = None,
    split_seed: Annotated[int | None, typer.Option(
        help="seed of the 4:1 case split (default: PrepareConfig's)")] = None,
    jobs: Annotated[int | None, typer.Option(help="worker processes (default: all cores)")] = None,
    cache_dir: Annotated[Path | None, typer.Option(help="VitalDB download cache")] = None,
    keep_truncated: Annotated[bool, typer.Option(
        "--keep-truncated", help="keep cases whose .vital file is truncated, with a note of what "
                                 "was lost (default: drop them as truncated)")] = False,
) -> None:
    """Turn VitalDB cases into the paper's synchronized 30-s trajectories (+ a per-case report).

    Exit status 1 when no case was kept (the report says why; no dataset is written, and an
    earlier run's dataset at OUT is removed).
    """
    from vdmadrl.data.cohort import CohortConfig
    from vdmadrl.data.prepare import PrepareConfig, prepare_dataset, write_report
    from vdmadrl.data.preprocess import PreprocessConfig
    from vdmadrl.io import check_writable

    _, max_jobs, max_seed, _ = _limits()
    _at_least(1, max_cases=max_cases)
    _in_range(1, 100_000, min_steps=min_steps, max_steps=max_steps)
    _in_range(1, max_jobs, jobs=jobs)
    _at_least(0, min_anesthesia_min=min_anesthesia_min)
    _in_range(0, max_seed, split_seed=split_seed)
    given = lambda **kw: {k: v for k, v in kw.items() if v is not None}  # noqa: E731
    cfg = PrepareConfig(
        cohort=CohortConfig(department=department, require_art_mbp=require_art_mbp,
                            min_anesthesia_min=min_anesthesia_min, exclude_volatile=exclude_volatile,
                            max_cases=max_cases),
        preprocess=PreprocessConfig(**given(min_steps=min_steps, max_steps=max_steps)),
        n_jobs=jobs, keep_truncated=keep_truncated, **given(split_seed=split_seed),
    )
    check_writable(out)  # before the work, not after every case has been read
    with _progress(f"prepare {department}") as progress:
        result = prepare_dataset(source, config=cfg, progress=progress, cache_dir=cache_dir)
    stale = out.exists()
    json_path, md_path, data_path = write_report(result, out)
    funnel = " -> ".join(str(n) for _, n in result.cohort.funnel)
    typer.echo(f"cohort funnel: {funnel}")
    typer.echo(f"kept {result.n_kept} of {len(result.cohort.selected)} selected cases "
               f"({len(result.dataset)} steps) in {result.seconds:.1f} s")
    if data_path is None:
        removed = f" (removed the earlier run's {out})" if stale else ""
        typer.echo(f"no case was kept: no dataset written{removed}; see the report", err=True)
    else:
        typer.echo(f"dataset: {data_path}")
    typer.echo(f"report:  {md_path} (and {json_path.name})")
    if data_path is None:
        raise typer.Exit(1)


def _params(pairs: list[str]) -> dict[str, dict]:
    """``["rf.n_estimators=50", "gru.epochs=3"]`` -> ``{"rf": {"n_estimators": 50}, ...}``."""
    import json

    out: dict[str, dict] = {}
    for item in pairs:
        key, sep, value = item.partition("=")
        model, dot, name = key.partition(".")
        if not sep or not dot:
            raise ValueError(f"--param {item!r}: expected MODEL.NAME=VALUE, e.g. rf.n_estimators=50")
        try:
            parsed = json.loads(value)
        except json.JSONDecodeError:
            parsed = value
        out.setdefault(model, {})[name] = parsed
    return out


@sim_app.command("fit")
@_user_errors
def sim_fit(
    data: Annotated[Path, typer.Option(help="dataset from `vdmadrl data prepare`")],
    model: Annotated[str, typer.Option(help="rf | gbr | xgb | svr | gru | transformer | gru_trans | pkpd")] = "rf",
    out: Annotated[Path, typer.Option(help="simulator folder to write")] = Path("sim"),
    param: Annotated[list[str], typer.Option(help="hyperparameter MODEL.NAME=VALUE (repeatable)")] = [],  # noqa: B006
    feature_set: Annotated[str, typer.Option(help="dose (per-step mL, the authors' code) | cumulative (the paper)")] = "dose",
    levels: Annotated[int | None, typer.Option(
        help="action levels per drug, including 0 (default: ReproduceConfig's n_levels, 5)")] = None,
    seed: Annotated[int, typer.Option(help="random_state")] = 0,
    concentrations: Annotated[str, typer.Option(
        help="where the env's CP/CE come from: nominal (the pump's Schnider/Minto on the doses) | "
             "model (the patient model, the paper's form)")] = "nominal",
    ensemble: Annotated[int, typer.Option(
        help="patient models in the ensemble: the model itself plus M-1 fitted on bootstrap "
             "resamples of the training cases (train's env.ensemble draws from them)")] = 1,
) -> None:
    """Fit one patient model on the training split; save it with the state encoder and action levels."""
    from vdmadrl.config import ReproduceConfig
    from vdmadrl.data.dataset import load_dataset
    from vdmadrl.io import check_writable
    from vdmadrl.marl.config import MAX_ENSEMBLE, MAX_LEVELS
    from vdmadrl.sim.compare import fit_model

    _in_range(2, MAX_LEVELS, levels=levels)
    _in_range(0, _limits()[2], seed=seed)
    _in_range(1, MAX_ENSEMBLE, ensemble=ensemble)
    levels = ReproduceConfig().n_levels if levels is None else levels
    params = _params(param)
    unknown = sorted(set(params) - {model})
    if unknown:
        raise ValueError(f"--param given for {unknown}, but the model is {model!r}")
    check_writable(out, folder=True)
    path = fit_model(load_dataset(data), model, out, params=params.get(model), feature_set=feature_set,
                     n_levels=levels, seed=seed, concentrations=concentrations, ensemble=ensemble)
    typer.echo(f"simulator: {path}")


@sim_app.command("compare")
@_user_errors
def sim_compare(
    data: Annotated[Path, typer.Option(help="dataset from `vdmadrl data prepare`")],
    out: Annotated[Path, typer.Option(help="folder for the tables and figures")] = Path("compare"),
    models: Annotated[str, typer.Option(help="comma-separated registry keys")] = "rf,gbr,xgb,svr,gru,transformer,gru_trans,pkpd",
    param: Annotated[list[str], typer.Option(help="hyperparameter MODEL.NAME=VALUE (repeatable)")] = [],  # noqa: B006
    feature_set: Annotated[str, typer.Option(help="dose | cumulative")] = "dose",
    seed: Annotated[int, typer.Option(help="random_state of every model")] = 0,
) -> None:
    """The paper's Tables I/II (RMSE and R2 per feature, test split) and Figs. 5-7."""
    from vdmadrl.data.dataset import load_dataset
    from vdmadrl.eval.model_report import compare_models
    from vdmadrl.io import check_writable

    _in_range(0, _limits()[2], seed=seed)
    check_writable(out, folder=True)
    names = tuple(m.strip() for m in models.split(",") if m.strip())
    with _progress("compare", unit="model") as progress:
        result = compare_models(load_dataset(data), out, models=names, params=_params(param),
                                feature_set=feature_set, seed=seed, progress=progress)
    typer.echo(result.paths["markdown"].read_text())
    typer.echo(f"tables and figures: {out}")


@app.command("train")
@_user_errors
def train_cmd(
    data: Annotated[Path, typer.Option(help="dataset from `vdmadrl data prepare`")],
    sim: Annotated[Path, typer.Option(help="simulator folder from `vdmadrl sim fit`")],
    mixer: Annotated[str, typer.Option(help="a mixer registry key: " + " | ".join(mixer_keys()))] = "qmix",
    mode: Annotated[str, typer.Option(help="online (in the patient model) | offline (from the records)")] = "online",
    seed: Annotated[int, typer.Option(help="seed of the run")] = 0,
    out: Annotated[Path, typer.Option(help="run folder")] = Path("run"),
    preset: Annotated[str, typer.Option(help="training settings of smoke | quick | paper")] = "quick",
    batch_cases: Annotated[int | None, typer.Option(
        help="online: cases in parallel (1 = Algorithm 1; default: the preset's)")] = None,
    cql_alpha: Annotated[float | None, typer.Option(help="offline: conservative penalty (0 = the paper)")] = None,
    resume: Annotated[bool, typer.Option(help="continue an interrupted run")] = False,
    device: Annotated[str | None, typer.Option(
        help="where the learner trains: cpu | cuda | cuda:N | mps (default: the preset's, "
             "cpu)")] = None,
    set_: Annotated[list[str], typer.Option(
        "--set", help="a training setting PATH=VALUE (repeatable), e.g. learner.lr=1e-3, "
                      "offline.n_updates=5000")] = [],  # noqa: B006
) -> None:
    """Train one mixer in one mode: checkpoints, config.json and metrics.csv in OUT."""
    import dataclasses

    from vdmadrl.commands import train_run
    from vdmadrl.config import override, resolve
    from vdmadrl.io import check_writable, folder_lock

    _, _, max_seed, max_batch_cases = _limits()
    _in_range(1, max_batch_cases, batch_cases=batch_cases)
    _in_range(0, max_seed, seed=seed)
    _at_least(0, cql_alpha=cql_alpha)
    check_writable(out, folder=True)
    mixer_class(mixer)  # an unknown name fails here, naming the registered ones
    preset_cfg = resolve(preset)
    cfg = override(preset_cfg.train, [*set_, *([f"device={device}"] if device else [])])
    batch_cases = preset_cfg.batch_cases if batch_cases is None else batch_cases
    if cql_alpha is not None:
        cfg = dataclasses.replace(cfg, learner=dataclasses.replace(cfg.learner, cql_alpha=cql_alpha))
    bar = _Bar(f"{mixer} {mode}", "case" if mode == "online" else "update")

    def progress(done: int, total: int, info: dict) -> None:
        bar.update(done, total, postfix={k: f"{v:.3g}" for k, v in info.items()
                                         if isinstance(v, float)})

    try:
        with folder_lock(out), _disk_full_under(out):  # one run per folder
            res = train_run(data, sim, out, mixer=mixer, mode=mode, seed=seed, config=cfg,
                            batch_cases=batch_cases, resume=resume, progress=progress)
    finally:  # an error goes on a line of its own
        bar.close()
    typer.echo(f"{res.n_updates} updates, {res.env_steps} env steps; run: {out}")


@app.command("train-reference")
@_user_errors
def train_reference_cmd(
    data: Annotated[Path, typer.Option(help="dataset from `vdmadrl data prepare`")],
    sim: Annotated[Path, typer.Option(help="simulator folder from `vdmadrl sim fit`")],
    algo: Annotated[str, typer.Option(help="d3rlpy learner over the joint action: dqn | "
                                           "double_dqn | cql")] = "cql",
    seed: Annotated[int, typer.Option(help="seed of the run")] = 0,
    out: Annotated[Path, typer.Option(help="run folder")] = Path("reference"),
    n_steps: Annotated[int | None, typer.Option(
        help="gradient steps (default: ReferenceConfig's, 20000)")] = None,
    log_every: Annotated[int | None, typer.Option(
        help="steps per metrics.csv row (default: ReferenceConfig's, 1000)")] = None,
) -> None:
    """Offline reference: one d3rlpy learner over all (propofol, remifentanil) level pairs,
    on the same training transitions as `train --mode offline`; `evaluate --run OUT` reads it."""
    from vdmadrl.commands import train_reference
    from vdmadrl.io import check_writable
    from vdmadrl.marl.config import MAX_UPDATES
    from vdmadrl.marl.reference import ReferenceConfig

    _in_range(1, MAX_UPDATES, n_steps=n_steps, log_every=log_every)
    _in_range(0, _limits()[2], seed=seed)
    check_writable(out, folder=True)
    cfg = ReferenceConfig(algo=algo, **({} if n_steps is None else {"n_steps": n_steps}),
                          **({} if log_every is None else {"log_every": log_every}))
    with _progress(f"d3rlpy {algo}", unit="update") as bar:
        train_reference(data, sim, out, algo=algo, seed=seed, config=cfg,
                        progress=lambda done, total, info: bar(done, total))
    typer.echo(f"{cfg.n_steps} updates; run: {out}")


@app.command("evaluate")
@_user_errors
def evaluate_cmd(
    run: Annotated[list[Path], typer.Option(help="training run folder(s) (repeatable)")],
    out: Annotated[Path, typer.Option(help="folder for rollouts, metrics and the report")] = Path("eval"),
    true_patients: Annotated[Path | None, typer.Option(help="a synthetic cohort's true_patients.parquet "
                                                            "(default: population physiology)")] = None,
) -> None:
    """Table III: the runs, PID, the clinician and human experience, on the learned model and on
    each case's true patient (for real data: a population physiology)."""
    import time

    from vdmadrl.commands import evaluate_runs
    from vdmadrl.eval.evaluation import (
        evaluation_report,
        load_evaluations,
        load_ope,
        second_env_note,
    )
    from vdmadrl.eval.report import write_report
    from vdmadrl.io import check_writable, read_json

    check_writable(out, folder=True)
    recorded = []
    for r in run:
        rec = read_json(r / "inputs.json", what="training-run file")
        if not isinstance(rec, dict) or not {"data", "sim"} <= set(rec):
            raise ValueError(f"{r / 'inputs.json'} names no data and sim; is {r} a training run?")
        recorded.append(rec)
    inputs = {rec["data"] for rec in recorded}
    sims = {rec["sim"] for rec in recorded}
    if len(inputs) != 1 or len(sims) != 1:
        raise ValueError(f"the runs were trained on different datasets/simulators: {sorted(inputs | sims)}")
    data, sim = inputs.pop(), sims.pop()
    t0 = time.perf_counter()
    with _progress("evaluate", unit="run") as progress:
        paths = evaluate_runs(data, sim, run, out, true_patients=true_patients, progress=progress)
    frame, cm = load_evaluations([paths])
    config = {"runs": [str(r) for r in run], "data": data, "sim": sim,
              "true_patients": None if true_patients is None else str(true_patients)}
    intro = second_env_note(synthetic=true_patients is not None)
    if true_patients is None:
        intro += (" No true_patients.parquet was given, so this report has no true-patient "
                  "column.")
    rep = evaluation_report(frame, cm, title="vdmadrl evaluate", intro=intro, config=config,
                            timings={"evaluate": time.perf_counter() - t0},
                            ope=load_ope([paths]))
    written = write_report(rep, out)
    typer.echo(f"report: {written['md']}\n        {written['html']}")


@app.command("reproduce")
@_user_errors
def reproduce_cmd(
    preset: Annotated[str, typer.Option(help="smoke | quick | paper")] = "quick",
    out: Annotated[Path, typer.Option(help="output folder")] = Path("demo"),
    source: Annotated[str | None, typer.Option(help="'vitaldb' or a folder, instead of the "
                                                    "built-in synthetic cohort")] = None,
    departments: Annotated[str | None, typer.Option(
        help="comma-separated departments, e.g. general (default: general,thoracic); a "
             "department with no case in the source is skipped with the reason")] = None,
    seed: Annotated[int | None, typer.Option(help="master seed (default: the preset's)")] = None,
    jobs: Annotated[int | None, typer.Option(help="worker processes (default: all cores)")] = None,
    executor: Annotated[str, typer.Option(help="process (local pool) | ray")] = "process",
    force: Annotated[bool, typer.Option(help="rerun stages even when their outputs are current")] = False,
    set_: Annotated[list[str], typer.Option(
        "--set", help="a config setting PATH=VALUE (repeatable), e.g. train.learner.lr=1e-3, "
                      "mixers='[\"vdn\",\"qmix\"]', model_params.rf.n_estimators=20")] = [],  # noqa: B006
) -> None:
    """Run the whole pipeline and write DIR/report.md and DIR/report.html.

    Stages: synthetic cohorts (unless --source), data prepare, sim compare, the training
    simulator, 7 mixers x 2 modes x seeds, evaluation, report. Stages whose outputs exist and
    are current are skipped; independent training runs go in parallel.
    """
    from vdmadrl.config import resolve
    from vdmadrl.io import check_writable
    from vdmadrl.pipeline import reproduce

    _, max_jobs, max_seed, _ = _limits()
    _in_range(1, max_jobs, jobs=jobs)
    _in_range(0, max_seed, seed=seed)
    check_writable(out, folder=True)
    depts = None if departments is None else tuple(d.strip() for d in departments.split(",") if d.strip())
    cfg = resolve(preset, seed=seed, jobs=jobs, executor=executor, departments=depts, settings=set_)
    if any(v.get("reference") for v in cfg.variants.values()):  # before hours of other stages
        from vdmadrl.marl.reference import require_d3rlpy

        require_d3rlpy()
    bars: dict[str, _Bar] = {}

    def progress(stage: str, done: float, total: int, resumed: float | None = None) -> None:
        # the parallel stages (patient models, train, evaluate) move by the cost-weighted
        # fraction of their work done, so a bar over hour-long stages shows tenths; the work
        # resumed stages had done before is the bar's starting point, out of its rate
        bar = bars.get(stage)
        if bar is None:
            unit = {"compare": "model", "patient": "stage", "train": "stage",
                    "evaluate": "stage"}.get(stage.split()[0], "case")
            bar = bars[stage] = _Bar(stage, unit)
        bar.update(done, total, resumed)

    try:
        with _disk_full_under(out):
            result = reproduce(cfg, out, source=source, force=force, progress=progress)
    finally:
        for bar in bars.values():
            bar.close()
    for dept, why in result.skipped_departments.items():
        typer.echo(f"{dept}: {why}")
    for stage, sec in result.timings.items():
        note = " (current, skipped)" if stage in result.skipped else ""
        typer.echo(f"{stage:>24}: {sec:7.1f} s{note}")
    typer.echo(f"report: {result.report_md}")
    typer.echo(f"        {result.report_html}")


if __name__ == "__main__":  # pragma: no cover
    app()
