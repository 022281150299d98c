"""`vdmadrl reproduce`: the pipeline's stages as top-level functions, wired together.

Per department: the synthetic cohort (unless a ``source`` is given), `data prepare`,
`sim compare` (the paper's Tables I/II), the training simulator; then every department x
mixer x mode x seed training run, in parallel; then the evaluation per department, and the
report. Each stage is a :class:`~vdmadrl.stages.Stage` (a function below, its inputs and its
outputs); one :class:`~vdmadrl.stages.StageRunner` stamps and skips them all, and runs the
training runs through the executor (a process pool or Ray).

Seeds: ``config.seed`` is the master seed; every stage gets a named child seed of it
(:class:`~vdmadrl.seeds.SeedPlan`: ``synth/<department>``, ``split/<department>``,
``compare/<department>``, ``simulator/<department>``,
``train/<department>/<mixer>/<mode>/<replicate>``, ``evaluate/<department>``), written
with the config into ``OUT/config.json``.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vdmadrl.io import write_json
from vdmadrl.seeds import SeedPlan
from vdmadrl.stages import Stage, StageRunner, plain

log = logging.getLogger(__name__)

__all__ = [
    "ReproduceResult",
    "compare_stage",
    "config_record",
    "evaluate_stage",
    "prepare_stage",
    "reproduce",
    "run_dirs",
    "seed_plan",
    "simulator_stage",
    "stacked_train_stage",
    "synth_stage",
    "train_seed_name",
    "train_stage",
]

Progress = Callable[[int, int], None]


# --------------------------------------------------------------------------- the stages


EVAL_FIRST_CASEID = 100_001
"""Case ids of the extra evaluation patients start here (the cohort's run from 1)."""


def synth_stage(out: Path, *, department: str, n_cases: int, seed: int,
                caseend_range_s: tuple[float, float] | None, first_caseid: int = 1,
                n_jobs: int | None = None, progress: Progress | None = None) -> dict:
    """The synthetic cohort of one department (``out/cases.csv``, ``.vital`` files,
    ``true_patients.parquet``). ``out`` is this run's own folder (``OUT/cohort/<department>``):
    whatever is in it is replaced, a cohort stopped half-way by earlier code included."""
    from vdmadrl.physiology.synth import synthesize

    summary = synthesize(out, department, n_cases, seed, progress=progress, n_jobs=n_jobs,
                         caseend_range_s=caseend_range_s, first_caseid=first_caseid,
                         overwrite=True)
    return {"cases": n_cases, "seconds": summary.elapsed_s, "faults": summary.faults,
            "arterial_line": summary.n_arterial_line}


def prepare_stage(source: str | Path, out: Path, *, config, n_jobs: int | None = None,
                  progress: Progress | None = None) -> dict:
    """`data prepare` of one department: the dataset ``out`` and its per-case report
    (``n_jobs`` worker processes replace the config's)."""
    from vdmadrl.data.prepare import prepare_dataset, write_report

    result = prepare_dataset(source, config=dataclasses.replace(config, n_jobs=n_jobs),
                             progress=progress)
    write_report(result, out)
    reasons: dict[str, int] = {}
    for o in result.outcomes:
        if not o.kept:
            reasons[o.stage] = reasons.get(o.stage, 0) + 1
    return {"funnel": result.cohort.funnel, "n_input": len(result.outcomes),
            "n_selected": len(result.cohort.selected), "n_kept": result.n_kept,
            "n_steps": len(result.dataset), "dropped": reasons}


def compare_stage(data: Path, out: Path, *, models: Sequence[str], params: dict[str, dict],
                  seed: int, progress: Progress | None = None) -> dict:
    """`sim compare`: the paper's Tables I/II and Figs. 5-7 for one department."""
    from vdmadrl.data.dataset import load_dataset
    from vdmadrl.eval.model_report import compare_models

    res = compare_models(load_dataset(data), out, models=tuple(models),
                         params={k: v for k, v in params.items() if k in models}, seed=seed,
                         progress=progress)
    return {"winners": res.winners.to_dict(orient="records")}


def simulator_stage(data: Path, out: Path, *, model: str, params: dict | None, n_levels: int,
                    seed: int, concentrations: str, ensemble: int = 1) -> dict:
    """The training simulator: ``model`` fitted on the training split, with the state encoder
    and the action levels (`vdmadrl sim fit`); ``ensemble`` members in all."""
    from vdmadrl.data.dataset import load_dataset
    from vdmadrl.sim.compare import fit_model

    fit_model(load_dataset(data), model, out, params=params, n_levels=n_levels, seed=seed,
              concentrations=concentrations, ensemble=ensemble)
    return {}


ATTEMPT_FILE = ".attempt.json"
"""In a training stage's run folder: the stage key the folder was started under (left there
when the stage ends: the stamp says whether the stage is current, and another key wipes it)."""


def _start_or_resume(outs: Sequence[Path], attempt: str) -> dict | None:
    """Prepare a training stage's run folders: keep them to be resumed when an attempt under
    the same stage key ``attempt`` was interrupted there (every folder carries its
    :data:`ATTEMPT_FILE` with that key), else remove them (a stale run of other settings or
    inputs) and mark the new attempt. Returns None for a fresh start, else the facts of the
    resumption: ``resumed_after_s``, the seconds from the interrupted attempt's start to its
    last checkpoint (the work that counts)."""
    from vdmadrl.io import read_json
    from vdmadrl.marl.train import CHECKPOINT_FILE

    if attempt and outs and all((o / ATTEMPT_FILE).exists() for o in outs):
        marks = [read_json(o / ATTEMPT_FILE, what="training attempt") for o in outs]
        if all(m.get("key") == attempt for m in marks):
            ckpts = [(o / CHECKPOINT_FILE).stat().st_mtime for o in outs
                     if (o / CHECKPOINT_FILE).exists()]
            started = min(float(m.get("started", 0.0)) for m in marks)
            log.info("resuming the interrupted runs %s from their checkpoints",
                     ", ".join(o.name for o in outs))
            return {"resumed_after_s": round(max(ckpts) - started, 1) if ckpts else 0.0}
    _fresh(outs, attempt)
    return None


def _fresh(outs: Sequence[Path], attempt: str) -> None:
    for out in outs:
        if out.exists():
            shutil.rmtree(out)
        if attempt:
            out.mkdir(parents=True)
            write_json(out / ATTEMPT_FILE, {"key": attempt, "started": time.time()})


def _train_resumable(outs: Sequence[Path], attempt: str, train: Callable[[bool], Any]
                     ) -> tuple[Any, dict]:
    """``train(resume)`` into ``outs``, resumed where :func:`_start_or_resume` says so. A
    checkpoint that cannot be resumed (a run config saved by older code that wrote other
    fields, another checkpoint format) is not an error: the runs are trained afresh.
    Returns ``train``'s result and the resumption's facts (``{}``: fresh)."""
    from vdmadrl.marl.train import ResumeError

    resumed = _start_or_resume(outs, attempt)
    if resumed is None:
        return train(bool(attempt)), {}
    try:
        return train(True), resumed
    except ResumeError as exc:
        log.warning("cannot resume %s (%s): training afresh", ", ".join(map(str, outs)), exc)
        _fresh(outs, attempt)
        return train(True), {}


def _two_args(progress: Callable[[int, int], None] | None):
    """A stage's ``progress(done, total)`` as training's ``progress(done, total, info)``."""
    return None if progress is None else (lambda done, total, _info: progress(done, total))


def train_stage(data: Path, sim_dir: Path, out: Path, *, mixer: str, mode: str, seed: int,
                replicate: int, config, batch_cases: int, variant: str = "",
                attempt: str = "", progress: Callable[[int, int], None] | None = None) -> dict:
    """One training run (`vdmadrl train`) from scratch, or resumed from its checkpoint when an
    attempt under the same stage key ``attempt`` was interrupted (:func:`_train_resumable`);
    a stale folder of other settings is removed first."""
    from vdmadrl.commands import train_run

    res, resumed = _train_resumable([out], attempt, lambda resume: train_run(
        data, sim_dir, out, mixer=mixer, mode=mode, seed=seed, config=config,
        batch_cases=batch_cases, replicate=replicate, variant=variant, resume=resume,
        progress=_two_args(progress)))
    return {"n_updates": int(res.n_updates), "env_steps": int(res.env_steps), "out": str(out),
            **resumed}


def stacked_train_stage(data: Path, sim_dir: Path, outs: Sequence[Path], *, mixer: str,
                        mode: str, seeds: Sequence[int], replicates: Sequence[int], config,
                        batch_cases: int, variant: str = "", attempt: str = "",
                        progress: Callable[[int, int], None] | None = None) -> dict:
    """The replicates of one mixer x mode trained as one stacked model (`reproduce`'s
    ``stack_runs``; :func:`vdmadrl.commands.train_runs_stacked`), each in its own folder,
    from scratch or resumed as :func:`train_stage`; the facts are the runs' mean budget and
    each run's."""
    from vdmadrl.commands import train_runs_stacked

    res, resumed = _train_resumable(outs, attempt, lambda resume: train_runs_stacked(
        data, sim_dir, outs, mixer=mixer, mode=mode, seeds=seeds, config=config,
        batch_cases=batch_cases, replicates=replicates, variant=variant, resume=resume,
        progress=_two_args(progress)))
    runs = [{"n_updates": int(r.n_updates), "env_steps": int(r.env_steps), "out": str(o)}
            for r, o in zip(res, outs, strict=True)]
    return {"n_updates": sum(r["n_updates"] for r in runs) / len(runs),
            "env_steps": sum(r["env_steps"] for r in runs) / len(runs), "runs": runs,
            **resumed}


def run_dirs(stage: Stage) -> list[Path]:
    """The run folders a training stage writes (a stacked stage writes several)."""
    return list(stage.kwargs["outs"]) if "outs" in stage.kwargs else [stage.kwargs["out"]]


def reference_stage(data: Path, sim_dir: Path, out: Path, *, algo: str, n_steps: int, seed: int,
                    replicate: int, variant: str, mixer: str, mode: str) -> dict:
    """One d3rlpy reference run (`vdmadrl train-reference`) from scratch, labelled with its
    replicate and variant (``mixer`` and ``mode`` label the stage for the report)."""
    from vdmadrl.commands import train_reference

    if out.exists():
        shutil.rmtree(out)
    train_reference(data, sim_dir, out, algo=algo, seed=seed, n_steps=n_steps,
                    replicate=replicate, variant=variant)
    return {"n_updates": int(n_steps), "env_steps": 0, "out": str(out)}


def evaluate_stage(data: Path, sim_dir: Path, out: Path, *, run_dirs: Sequence[Path],
                   true_patients: Sequence[Path], seed: int, extra_test: Sequence[Path] = (),
                   ope: bool = True, progress: Progress | None = None) -> dict:
    """`vdmadrl evaluate` of one department's runs (rollouts and per-case metrics), on the test
    split plus the extra evaluation patients (``extra_test``) when there are any."""
    from vdmadrl.commands import evaluate_runs

    evaluate_runs(data, sim_dir, run_dirs, out, true_patients=list(true_patients) or None,
                  extra_test=extra_test, seed=seed, ope=ope, progress=progress)
    return {}


# --------------------------------------------------------------------------- wiring


@dataclass
class ReproduceResult:
    """Where `reproduce` put things, and what it measured."""

    out: Path
    report_md: Path
    report_html: Path
    timings: dict[str, float]
    facts: dict[str, dict]
    skipped: list[str]
    seeds: dict[str, Any]
    skipped_departments: dict[str, str]
    """department -> why it had no data."""


def train_seed_name(department: str, mixer: str, mode: str, replicate: int) -> str:
    """The child seed's name of one training run, ``train/<department>/<mixer>/<mode>/
    <replicate>`` (a d3rlpy reference's ``mixer`` is its algorithm, its mode offline): the
    same in every ablation variant, so the variants are paired."""
    return f"train/{department}/{mixer}/{mode}/{replicate}"


def seed_plan(config) -> SeedPlan:
    """Every child seed of ``config``'s run, resolved up front (for ``config.json``)."""
    plan = SeedPlan(config.seed)
    for dept in config.departments:
        for stage in ("synth", "split", "compare", "simulator"):
            plan.seed(f"{stage}/{dept}")
        if config.eval_cases:
            plan.seed(f"synth-eval/{dept}")
            plan.seed(f"split-eval/{dept}")
        for mixer in config.mixers:
            for mode in config.modes:
                for rep in config.seeds:
                    plan.seed(train_seed_name(dept, mixer, mode, rep))
        plan.seed(f"evaluate/{dept}")
    return plan


DERIVED = {("prepare", "split_seed"): "split/<department>, split-eval/<department>",
           ("train", "seed"): "train/<department>/<mixer>/<mode>/<replicate>"}
"""Config fields that `reproduce` replaces by child seeds (:func:`seed_plan`), and those
seeds' names in ``resolved_seeds``."""


def config_record(config, seeds: dict[str, Any]) -> dict[str, Any]:
    """``config`` as `reproduce` ran it, for ``config.json`` and the report: the fields it
    does not use as they stand, the seeds that it replaced by child seeds (:data:`DERIVED`),
    say so and where those are (``resolved_seeds``) instead of showing the unused value."""
    rec = plain(config)
    for (section, name), where in DERIVED.items():
        rec[section] = {**rec[section], name: f"not used: each stage's seed, in resolved_seeds "
                                              f"({where})"}
    return {**rec, "resolved_seeds": seeds}


@dataclass(frozen=True)
class _Department:
    """The paths of one department's artifacts."""

    name: str
    data: Path
    sim: Path
    compare: Path
    evaluate: Path
    true_patients: tuple[Path, ...]
    extra_test: tuple[Path, ...] = ()
    """Datasets of extra evaluation patients (never trained on)."""


def skip_reason(dept: str, facts: dict) -> str | None:
    """Why a department has no data after `data prepare` (None: it has some).

    >>> skip_reason("thoracic", {"n_kept": 0, "funnel": [["all cases", 40],
    ...     ["department == 'Thoracic surgery'", 0]]})
    '0 of 40 cases in the source are Thoracic surgery: skipped'
    """
    if facts.get("n_kept", 0) > 0:
        return None
    from vdmadrl.data.dataset import DEPARTMENTS

    funnel = [tuple(r) for r in facts.get("funnel", [])]
    n_all = funnel[0][1] if funnel else 0
    n_dept = funnel[1][1] if len(funnel) > 1 else 0
    name = DEPARTMENTS.get(dept, dept)
    if n_dept == 0:
        return f"0 of {n_all} cases in the source are {name}: skipped"
    return (f"none of the {n_dept} {name} cases in the source passed selection and "
            f"preprocessing (see data/{dept}.report.md): skipped")


def _department_stages(runner: StageRunner, config, plan: SeedPlan, out: Path, dept: str,
                       source: str | Path | None) -> _Department | str:
    """Cohort (and extra evaluation patients) and prepare of one department, run in order (each
    spreads its cases over the worker processes); or the reason the department has no data
    (its later stages are skipped). Its patient models are :func:`_model_stages`."""
    after: list[str] = []
    true_patients: tuple[Path, ...] = ()
    if source is None:
        cohort = out / "cohort" / dept
        true_patients = (cohort / "true_patients.parquet",)
        runner.run(Stage(f"cohort-{dept}", synth_stage,
                         {"out": cohort, "department": dept, "n_cases": config.cases_of(dept),
                          "seed": plan.seed(f"synth/{dept}"),
                          "caseend_range_s": config.synth_caseend_range_s},
                         [cohort / "cases.csv", *true_patients], options={"n_jobs": config.jobs},
                         label=f"synth {dept}"))
        src: str | Path = cohort
        after = [f"cohort-{dept}"]
    else:
        src = source
    extra = _eval_cohort(runner, config, plan, out, dept) if source is None else None
    if extra is not None:
        true_patients = (*true_patients, extra[1])
    d = _Department(dept, out / "data" / f"{dept}.parquet", out / "sim" / dept / config.sim_model,
                    out / "sim" / dept / "compare", out / "eval" / dept, true_patients,
                    () if extra is None else (extra[0],))
    prep = dataclasses.replace(config.prepare, split_seed=plan.seed(f"split/{dept}"),
                               cohort=dataclasses.replace(config.prepare.cohort, department=dept))
    facts = runner.run(Stage(f"prepare-{dept}", prepare_stage,
                             {"source": str(src), "out": d.data, "config": prep}, [d.data],
                             after=after, options={"n_jobs": config.jobs}, label=f"prepare {dept}"))
    reason = skip_reason(dept, facts)
    if reason is not None:
        log.warning("%s: %s", dept, reason)
        return reason
    return d


def _model_stages(config, plan: SeedPlan, d: _Department) -> list[Stage]:
    """The patient-model comparison and the training simulator of one department: independent
    of each other and of the other departments', so `reproduce` runs them all in parallel (one
    worker each, the comparison first: it fits every model of ``compare_models``)."""
    n = config.cases_of(d.name)
    return [
        Stage(f"compare-{d.name}", compare_stage,
              {"data": d.data, "out": d.compare, "models": config.compare_models,
               "params": config.model_params, "seed": plan.seed(f"compare/{d.name}")},
              [d.compare / "tables.md"], after=[f"prepare-{d.name}"],
              label=f"compare {d.name}", cost=float(n * len(config.compare_models))),
        Stage(f"simulator-{d.name}", simulator_stage,
              {"data": d.data, "out": d.sim, "model": config.sim_model,
               "params": config.model_params.get(config.sim_model),
               "n_levels": config.n_levels, "seed": plan.seed(f"simulator/{d.name}"),
               "concentrations": config.sim_concentrations,
               # only when set: the stage key of a one-model simulator stays as it was
               **({"ensemble": config.sim_ensemble} if config.sim_ensemble != 1 else {})},
              [d.sim], after=[f"prepare-{d.name}"], label=f"simulator {d.name}",
              cost=float(n * config.sim_ensemble))]


def _eval_cohort(runner: StageRunner, config, plan: SeedPlan, out: Path,
                 dept: str) -> tuple[Path, Path] | None:
    """The extra evaluation patients of a department (``config.eval_cases``), synthesized and
    prepared like the cohort: ``(dataset, true_patients)``, or None."""
    if not config.eval_cases:
        return None
    cohort = out / "cohort" / f"{dept}-eval"
    tp = cohort / "true_patients.parquet"
    runner.run(Stage(f"eval-cohort-{dept}", synth_stage,
                     {"out": cohort, "department": dept, "n_cases": config.eval_cases,
                      "seed": plan.seed(f"synth-eval/{dept}"),
                      "caseend_range_s": config.synth_caseend_range_s,
                      "first_caseid": EVAL_FIRST_CASEID},
                     [cohort / "cases.csv", tp], options={"n_jobs": config.jobs},
                     label=f"synth {dept} (evaluation)"))
    data = out / "data" / f"{dept}-eval.parquet"
    prep = dataclasses.replace(config.prepare, split_seed=plan.seed(f"split-eval/{dept}"),
                               cohort=dataclasses.replace(config.prepare.cohort, department=dept))
    runner.run(Stage(f"prepare-eval-{dept}", prepare_stage,
                     {"source": str(cohort), "out": data, "config": prep}, [data],
                     after=[f"eval-cohort-{dept}"], options={"n_jobs": config.jobs},
                     label=f"prepare {dept} (evaluation)"))
    return data, tp


def _train_stages(config, plan: SeedPlan, out: Path, d: _Department) -> dict[str, list[Stage]]:
    """Every mixer x mode x replicate run of one department, per variant (``""``: the plain
    grid). A run's seed is that of its mixer, mode and replicate in every variant, so the
    variants are paired."""
    stages: dict[str, list[Stage]] = {}
    n_cases = config.cases_of(d.name)  # the synthetic cohort's size: a proxy, for the costs
    for variant, train, modes, reference in config.variant_grid():
        if variant and d.name not in config.variant_departments(variant):
            continue
        base = out / "runs" / d.name / variant if variant else out / "runs" / d.name
        tag = f"{d.name}-{variant}" if variant else d.name
        if reference:  # the d3rlpy reference: one offline run per replicate, no mixers
            stages[variant] = [Stage(
                f"train-{tag}-offline-s{rep}", reference_stage,
                {"data": d.data, "sim_dir": d.sim, "out": base / f"offline-s{rep}",
                 "algo": reference, "n_steps": train.offline.n_updates,
                 "seed": plan.seed(train_seed_name(d.name, reference, "offline", rep)),
                 "replicate": int(rep), "variant": variant, "mixer": f"d3rlpy_{reference}",
                 "mode": "offline"},
                [base / f"offline-s{rep}" / "model.pt"], after=[f"simulator-{d.name}"],
                cost=_train_cost(train, "vdn", "offline", 1, n_cases))  # a rough stand-in
                for rep in config.seeds if "offline" in modes]
            continue
        if config.stack_runs:  # the replicates of a mixer x mode as one learner core
            stages[variant] = [Stage(
                f"train-{tag}-{mixer}-{mode}", stacked_train_stage,
                {"data": d.data, "sim_dir": d.sim,
                 "outs": [base / f"{mixer}-{mode}-s{rep}" for rep in config.seeds],
                 "mixer": mixer, "mode": mode,
                 "seeds": [plan.seed(train_seed_name(d.name, mixer, mode, rep))
                           for rep in config.seeds],
                 "replicates": [int(rep) for rep in config.seeds], "config": train,
                 "batch_cases": config.batch_cases, **({"variant": variant} if variant else {})},
                [base / f"{mixer}-{mode}-s{rep}" / "model.pt" for rep in config.seeds],
                after=[f"simulator-{d.name}"],
                cost=_train_cost(train, mixer, mode, len(config.seeds), n_cases))
                for mixer in config.mixers for mode in modes]
            continue
        stages[variant] = [Stage(
            f"train-{tag}-{mixer}-{mode}-s{rep}", train_stage,
            {"data": d.data, "sim_dir": d.sim, "out": base / f"{mixer}-{mode}-s{rep}",
             "mixer": mixer, "mode": mode,
             "seed": plan.seed(train_seed_name(d.name, mixer, mode, rep)),
             "replicate": int(rep), "config": train, "batch_cases": config.batch_cases,
             **({"variant": variant} if variant else {})},
            [base / f"{mixer}-{mode}-s{rep}" / "model.pt"], after=[f"simulator-{d.name}"],
            cost=_train_cost(train, mixer, mode, 1, n_cases))
            for mixer in config.mixers for mode in modes for rep in config.seeds]
    return stages


def _train_cost(train, mixer: str, mode: str, n_runs: int, n_cases: int) -> float:
    """A rough relative cost of a training stage, to start the long ones first: its gradient
    updates (online: epochs x cases x updates per case; offline: the fixed budget) times the
    trained parameters of one run (the arithmetic of an update grows with them: ~11k for
    VDN's agents, ~170k with WQMIX's central Q*), times the runs."""
    updates = (train.online.n_epochs * n_cases * train.online.updates_per_case
               if mode == "online" else train.offline.n_updates)
    return float(n_runs * updates * _n_params(dataclasses.replace(train.learner, mixer=mixer)))


_PARAMS: dict[str, int] = {}


def _n_params(learner_config) -> int:
    """Trained parameters of one learner of ``learner_config`` (a 15-wide state, 5 levels)."""
    from vdmadrl.marl.recurrent import make_learner
    from vdmadrl.stages import stable_hash

    key = stable_hash(learner_config)
    if key not in _PARAMS:
        k = max((5, *(learner_config.n_actions_per_agent or ())))
        try:
            learner = make_learner(n_agents=2, n_actions=k, state_dim=15, config=learner_config)
        except ValueError:  # an ordering hint must not stop a run: the run reports the error
            _PARAMS[key] = 1
        else:
            _PARAMS[key] = sum(p.numel() for p in learner.params)
    return _PARAMS[key]


def _evaluate_stages(config, plan: SeedPlan, d: _Department,
                     train: dict[str, list[Stage]]) -> list[Stage]:
    """One evaluation per department and variant (the references run in each, on the same
    patients with the same seed, so every variant's comparison is paired)."""
    stages = []
    for variant, runs in train.items():
        out = d.evaluate / variant if variant else d.evaluate
        stages.append(Stage(
            f"evaluate-{d.name}-{variant}" if variant else f"evaluate-{d.name}", evaluate_stage,
            {"data": d.data, "sim_dir": d.sim, "out": out,
             "run_dirs": [o for s in runs for o in run_dirs(s)],
             "true_patients": list(d.true_patients), "extra_test": list(d.extra_test),
             "seed": plan.seed(f"evaluate/{d.name}"), **({} if config.ope else {"ope": False})},
            [out / "rollouts.parquet", out / "case_metrics.csv",
             *([out / "ope.csv"] if config.ope else [])],
            after=[f"simulator-{d.name}", *(s.name for s in runs),
                   *([f"prepare-eval-{d.name}"] if d.extra_test else [])],
            label=f"evaluate {d.name}" + (f" {variant}" if variant else "")))
    return stages


def reproduce(config, out: str | Path, *, source: str | Path | None = None, force: bool = False,
              progress: Callable[[str, int, int], None] | None = None) -> ReproduceResult:
    """Run the whole pipeline for ``config`` (:class:`vdmadrl.config.ReproduceConfig`) into ``out``.

    Args:
        config: the resolved configuration.
        out: the output folder.
        source: a VitalDB source ("vitaldb" or a folder) instead of the synthetic cohort.
        force: rerun every stage even when current.
        progress: ``progress(stage, done, total)`` for long stages.

    ``out`` has one owner: while this runs, another `reproduce` into it refuses
    (:func:`vdmadrl.io.folder_lock`; a lock left by a killed run does not block).

    Raises:
        vdmadrl.io.FolderInUse: another running command owns ``out``.
    """
    from vdmadrl.io import folder_lock

    out = Path(out)
    with folder_lock(out):
        return _reproduce(config, out, source=source, force=force, progress=progress)


def _reproduce(config, out: Path, *, source: str | Path | None, force: bool,
               progress: Callable[[str, int, int], None] | None) -> ReproduceResult:
    """:func:`reproduce` in the folder it owns."""
    import torch

    torch.set_num_threads(1)  # parallelism comes from worker processes, one per core
    plan = seed_plan(config)
    write_json(out / "config.json", config_record(config, plan.to_dict()))
    runner = StageRunner(out, force=force, executor=config.executor,
                         n_workers=config.jobs or os.cpu_count() or 1, progress=progress)
    done = {dept: _department_stages(runner, config, plan, out, dept, source)
            for dept in config.departments}
    skipped = {k: v for k, v in done.items() if isinstance(v, str)}
    depts = [v for v in done.values() if not isinstance(v, str)]
    if not depts:
        raise ValueError("no department has data: " + "; ".join(f"{k}: {v}" for k, v in skipped.items()))
    runner.run_parallel([s for d in depts for s in _model_stages(config, plan, d)],
                        label="patient models")
    train = {d.name: _train_stages(config, plan, out, d) for d in depts}
    runner.run_parallel([s for by_variant in train.values() for stages in by_variant.values()
                         for s in stages], label="train")
    # the departments' (and variants') evaluations are independent: in parallel, like the runs
    evaluations = {d.name: _evaluate_stages(config, plan, d, train[d.name]) for d in depts}
    runner.run_parallel([s for stages in evaluations.values() for s in stages], label="evaluate")
    t0 = time.perf_counter()
    paths = {d.name: {"data": d.data, "sim": d.sim, "compare": d.compare} for d in depts}
    evals = {f"{d}/{s.kwargs['out'].name}" if config.variants else d:
             {"rollouts": s.kwargs["out"] / "rollouts.parquet",
              "case_metrics": s.kwargs["out"] / "case_metrics.csv",
              "ope": s.kwargs["out"] / "ope.csv" if config.ope else None}
             for d, stages in evaluations.items() for s in stages}
    if config.variants:
        md, html = _write_ablation_report(out, config, runner, evals, train,
                                          seeds=plan.to_dict(), synthetic=source is None)
    else:
        md, html = _write_report(out, config, runner, paths, evals, seeds=plan.to_dict(),
                                 skipped_departments=skipped, synthetic=source is None)
    runner.timings["report"] = time.perf_counter() - t0
    return ReproduceResult(out, md, html, runner.timings, runner.facts, runner.skipped,
                           plan.to_dict(), skipped)


def _write_report(out: Path, config, runner: StageRunner, depts: dict[str, dict[str, Path]],
                  evals: dict[str, dict[str, Path]], *, seeds: dict | None = None,
                  skipped_departments: dict[str, str] | None = None,
                  synthetic: bool = True) -> tuple[Path, Path]:
    """Assemble report.md / report.html from the stages' artifacts."""
    from vdmadrl.eval.evaluation import (
        evaluation_report,
        load_evaluations,
        load_ope,
        reproduce_intro,
        reproduce_sections,
    )
    from vdmadrl.eval.report import write_report

    frame, cm = load_evaluations(evals.values())
    tables, figures = reproduce_sections({d: p["compare"] for d, p in depts.items()},
                                         {d: runner.facts.get(f"prepare-{d}", {}) for d in depts})
    intro = reproduce_intro(config, departments=list(depts), synthetic=synthetic,
                            skipped=skipped_departments or {})
    rep = evaluation_report(frame, cm, title=f"vdmadrl reproduce: preset {config.preset}",
                            intro=intro, extra_tables=tables, extra_figures=figures,
                            config=config_record(config, seeds or {}),
                            timings=dict(runner.timings), ope=load_ope(evals.values()))
    paths = write_report(rep, out)
    return paths["md"], paths["html"]


def _write_ablation_report(out: Path, config, runner: StageRunner,
                           evals: dict[str, dict[str, Path]],
                           train: dict[str, dict[str, list[Stage]]], *, seeds: dict,
                           synthetic: bool) -> tuple[Path, Path]:
    """report.md / report.html of an ablation (``config.variants``): the targets and one
    ablation table per department, from the variants' case metrics (:mod:`vdmadrl.eval.ablation`)."""
    import pandas as pd

    from vdmadrl.eval.ablation import ablation_report
    from vdmadrl.eval.evaluation import load_case_metrics, reproduce_intro
    from vdmadrl.eval.report import write_report

    cm = load_case_metrics(evals.values())
    budgets: dict[tuple[str, str], dict[str, float]] = {}
    for dept, by_variant in train.items():
        for variant, stages in by_variant.items():
            for st in stages:
                method = f"{variant}:{st.kwargs['mixer']}/{st.kwargs['mode']}"
                b = budgets.setdefault((dept, method), {"n_updates": 0.0, "env_steps": 0.0,
                                                        "n": 0, "q": [], "mc": []})
                facts = runner.facts.get(st.name, {})
                b["n_updates"] += facts.get("n_updates", float("nan"))
                b["env_steps"] += facts.get("env_steps", float("nan"))
                b["n"] += 1
                for run in run_dirs(st):  # the last value check: Q_tot(s_0) against MC
                    check = run / "value_check.csv"
                    last = pd.read_csv(check).tail(1) if check.exists() else ()
                    if len(last):
                        b["q"].append(float(last["q_tot_start"].iloc[0]))
                        b["mc"].append(float(last["mc_return_start"].iloc[0]))
    for b in budgets.values():
        b["n_updates"] /= b["n"]
        b["env_steps"] /= b["n"]
        q, mc = b.pop("q"), b.pop("mc")
        b["q_tot_start"] = sum(q) / len(q) if q else float("nan")
        b["mc_return_start"] = sum(mc) / len(mc) if mc else float("nan")
    intro = reproduce_intro(config, departments=list(train), synthetic=synthetic, skipped={})
    rep = ablation_report(cm, title=f"vdmadrl reproduce: preset {config.preset} (ablation)",
                          intro=intro, budgets=budgets,
                          config=config_record(config, seeds),
                          timings=dict(runner.timings))
    paths = write_report(rep, out)
    return paths["md"], paths["html"]
