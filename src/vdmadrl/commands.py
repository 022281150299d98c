"""The `vdmadrl train` and `vdmadrl evaluate` commands as functions: what the CLI calls, and
what the stages of `reproduce` call for each run and each department."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from pathlib import Path

from vdmadrl.io import atomic_path, write_json

__all__ = ["INPUTS_FILE", "evaluate_runs", "train_reference", "train_run", "train_runs_stacked",
           "write_run_inputs"]

INPUTS_FILE = "inputs.json"
"""A run folder's record of what it was trained on (:func:`write_run_inputs`)."""


def train_run(data: str | Path, sim_dir: str | Path, out: str | Path, *, mixer: str, mode: str,
              seed: int, config=None, batch_cases: int = 16, resume: bool = False,
              replicate: int | None = None, variant: str = "",
              progress: Callable[[int, int, dict], None] | None = None):
    """`vdmadrl train`: one mixer, one mode, one seed, on a dataset and a fitted simulator.

    Online, the agents act in the simulator's batched env over the training cases
    (``batch_cases`` at a time; 1 reproduces the paper's Algorithm 1 exactly). Offline, they
    learn from the training cases' recorded transitions, the recorded doses mapped to the
    nearest action levels; state encoding, action levels and reward are the simulator's,
    so both modes see the same numbers. The options of ``config.env`` and ``config.inputs``
    change them (:mod:`vdmadrl.sim.training`); a run whose levels are not the simulator's
    writes them to ``out/levels.json``, and the evaluation doses its agents through them.
    With ``config.value_check_every > 0`` the value check rolls the greedy policy out in a
    separate env (:func:`~vdmadrl.sim.training.value_check_env`).

    It is :func:`train_runs_stacked` for one seed.

    Args:
        data: the dataset (Parquet).
        sim_dir: a simulator folder from `vdmadrl sim fit`.
        out: the run folder.
        mixer, mode, seed: what to train.
        config: a :class:`vdmadrl.marl.config.TrainConfig`; its mixer, mode and seed are
            replaced by the arguments.
        batch_cases: parallel cases in online mode.
        resume: continue an interrupted run.
        replicate: the run's replicate label in a grid (``reproduce``'s ``seeds``); the
            evaluation labels the run with it (default: ``seed``).
        variant: the run's variant in an ablation grid (``reproduce``'s ``variants``); the
            evaluation labels it ``"<variant>:<mixer>/<mode>/seed<k>"``.
        progress: ``progress(done, total, info)``.
    """
    return train_runs_stacked(data, sim_dir, [out], mixer=mixer, mode=mode, seeds=[seed],
                              config=config, batch_cases=batch_cases, resume=resume,
                              replicates=[seed if replicate is None else replicate],
                              variant=variant, progress=progress)[0]


def train_runs_stacked(data: str | Path, sim_dir: str | Path, outs: Sequence[str | Path], *,
                       mixer: str, mode: str, seeds: Sequence[int], config=None,
                       batch_cases: int = 16, resume: bool = False,
                       replicates: Sequence[int] | None = None, variant: str = "",
                       progress: Callable[[int, int, dict], None] | None = None) -> list:
    """:func:`train_run` for several seeds of one mixer and mode, trained as one learner
    core (:func:`vdmadrl.marl.train.run_training_stacked`): ``outs[r]`` gets what
    ``train_run(..., outs[r], seed=seeds[r], ...)`` writes, the same numbers to float rounding.

    Online, a training env whose transitions do not depend on the run seed (the learned
    model without ensemble or residual noise) is one env of ``len(seeds) x batch_cases``
    slots that steps every run's cases together; any other source (physiology, mixed,
    ensemble, residual noise) gets one env per run, seeded by the run's seed, as alone. The
    value check has one env per run, seeded by the run's seed, as alone.

    Raises:
        ValueError: not one out folder (and replicate) per seed; ``config.device`` is not
            available here.
    """
    from vdmadrl.marl.recurrent import offline_dataset
    from vdmadrl.marl.train import run_training_stacked, train_device
    from vdmadrl.sim.training import seed_free, training_env, training_transitions, value_check_env

    replicates = list(seeds) if replicates is None else list(replicates)
    if not (len(outs) == len(seeds) == len(replicates)):
        raise ValueError(f"need one out folder and replicate per seed: {len(outs)} outs, "
                         f"{len(seeds)} seeds, {len(replicates)} replicates")
    if config is not None:  # a GPU this machine lacks: before any data work
        train_device(config.device)
    setup = _RunSetup.load(data, sim_dir, config, mixer=mixer, mode=mode, seeds=seeds)
    cfg0, train, sim = setup.configs[0], setup.train, setup.sim
    checks = {}
    if cfg0.value_check_every > 0:  # their own envs: the training envs' state stays untouched
        size = min(cfg0.value_check_cases, setup.case_ids.size)
        checks = {"value_case_ids": setup.case_ids,
                  "value_env": [value_check_env(sim, train, c, seed=c.seed, batch_size=size)
                                for c in setup.configs]}
    if mode == "online":
        if len(seeds) == 1:
            env = training_env(sim, train, cfg0, batch_size=batch_cases, seed=seeds[0])
        elif seed_free(cfg0):
            env = training_env(sim, train, cfg0, batch_size=batch_cases * len(seeds),
                               seed=seeds[0])
        else:
            env = [training_env(sim, train, c, batch_size=batch_cases, seed=c.seed)
                   for c in setup.configs]
        results = run_training_stacked(setup.configs, outs, env=env, case_ids=setup.case_ids,
                                       resume=resume, progress=progress, **checks)
    else:
        ts = offline_dataset(training_transitions(sim, train, cfg0), cfg0.learner)
        results = run_training_stacked(setup.configs, outs, transitions=ts,
                                       n_actions=setup.levels.n_levels, resume=resume,
                                       progress=progress, **checks)
    for out, seed, rep in zip(outs, seeds, replicates, strict=True):
        setup.finish(Path(out), data=data, sim_dir=sim_dir, seed=seed, replicate=rep,
                     variant=variant)
    return results


@dataclasses.dataclass
class _RunSetup:
    """What the runs of one mixer and mode share: their configs (one per seed), the training
    split, the simulator and the run's action levels."""

    configs: list
    train: object
    sim: object
    levels: object
    case_ids: object

    @classmethod
    def load(cls, data: str | Path, sim_dir: str | Path, config, *, mixer: str | None,
             mode: str, seeds: Sequence[int]) -> _RunSetup:
        """One config per seed (``config`` with ``mode``, the seed and, unless None,
        ``mixer``), the training split of ``data``, the simulator of ``sim_dir`` and the
        run's action levels."""
        import numpy as np
        import torch

        from vdmadrl.data.dataset import load_dataset
        from vdmadrl.marl.config import TrainConfig
        from vdmadrl.sim.simulator import load_simulator
        from vdmadrl.sim.training import run_levels

        torch.set_num_threads(1)
        base = config or TrainConfig()
        learner = base.learner if mixer is None else dataclasses.replace(base.learner, mixer=mixer)
        configs = [dataclasses.replace(base, mode=mode, seed=int(s), learner=learner)
                   for s in seeds]
        train = load_dataset(data, split="train")
        sim = load_simulator(sim_dir)
        return cls(configs, train, sim, run_levels(sim, train, configs[0]),
                   np.unique(train["caseid"].to_numpy()))

    def finish(self, out: Path, *, data: str | Path, sim_dir: str | Path, seed: int,
               replicate: int | None, variant: str) -> None:
        """The run folder's ``levels.json`` (where its levels are not the simulator's: the
        evaluation doses its agents through them) and ``inputs.json``."""
        from vdmadrl.sim.levels import LEVELS_FILE, save_run_levels

        if self.levels is not self.sim.levels:
            save_run_levels(out, self.levels)
        else:
            (out / LEVELS_FILE).unlink(missing_ok=True)
        write_run_inputs(out, data=data, sim_dir=sim_dir,
                         replicate=seed if replicate is None else replicate, variant=variant)


def write_run_inputs(out: str | Path, *, data: str | Path, sim_dir: str | Path, replicate: int,
                     variant: str = "") -> Path:
    """A run folder's ``inputs.json``, written by every trainer: the dataset and simulator it
    was trained on, its replicate label in a grid and its ablation variant (``""``: none);
    the evaluation labels the run ``"[<variant>:]<mixer>/<mode>/seed<replicate>"``."""
    path = Path(out) / INPUTS_FILE
    write_json(path, {"data": str(data), "sim": str(sim_dir), "replicate": int(replicate),
                      "variant": variant})
    return path


def train_reference(data: str | Path, sim_dir: str | Path, out: str | Path, *,
                    algo: str = "cql", seed: int = 0, n_steps: int | None = None,
                    config=None, replicate: int | None = None, variant: str = "",
                    progress: Callable[[int, int, dict], None] | None = None) -> Path:
    """`vdmadrl train-reference`: one d3rlpy learner (:mod:`vdmadrl.marl.reference`) on a
    dataset's training transitions.

    The transitions are the offline mode's, with the paper's defaults (the simulator's
    levels, state encoding and reward), loaded by the same set-up as :func:`train_run`, so
    the reference and ``vdmadrl train --mode offline`` learn from the same numbers.

    Args:
        data: the dataset (Parquet).
        sim_dir: a simulator folder from `vdmadrl sim fit`.
        out: the run folder (created; an earlier run there is refused).
        algo, n_steps: replace those of ``config``.
        seed: the run's seed.
        config: the other settings (a :class:`~vdmadrl.marl.reference.ReferenceConfig`;
            default its defaults).
        replicate, variant: as for :func:`train_run`.
        progress: ``progress(steps_done, n_steps, mean_losses)`` every ``log_every`` steps.
    Returns:
        ``out``.
    """
    from vdmadrl.marl.buffer import TransitionSet
    from vdmadrl.marl.reference import ReferenceConfig
    from vdmadrl.marl.reference import train_reference as fit_into_folder
    from vdmadrl.sim.training import training_transitions

    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    cfg = dataclasses.replace(config or ReferenceConfig(), algo=algo,
                              **({} if n_steps is None else {"n_steps": n_steps}))
    out = Path(out)
    setup = _RunSetup.load(data, sim_dir, None, mixer=None, mode="offline", seeds=[seed])
    ts = TransitionSet.from_transitions(training_transitions(setup.sim, setup.train,
                                                             setup.configs[0]))
    fit_into_folder(ts, setup.levels.n_levels, out, cfg, seed=seed, progress=progress)
    write_run_inputs(out, data=data, sim_dir=sim_dir,
                     replicate=seed if replicate is None else replicate, variant=variant)
    return out


def evaluate_runs(data: str | Path, sim_dir: str | Path, run_dirs: Sequence[str | Path],
                  out: str | Path, *,
                  true_patients: str | Path | Sequence[str | Path] | None = None,
                  extra_test: Sequence[str | Path] = (), seed: int = 0, ope: bool = True,
                  progress: Callable[[int, int], None] | None = None) -> dict[str, Path]:
    """`vdmadrl evaluate`: every trained run, PID (continuous, and on the agents' levels), the
    synthetic clinician and human experience on the test cases, in the learned model and on a
    second, independent patient.

    For a synthetic cohort the second environment is each case's true patient, from its
    ``true_patients.parquet`` (env ``"true"``). Real data has no true patient: the second
    environment is then the *population physiology* (env ``"population"``), population
    PK/PD with sampled variability on each case's covariates
    (:meth:`~vdmadrl.sim.dynamics.TruePatientDynamics.from_population`): a plausible patient
    with those covariates, not the patient of the record; and there is no synthetic
    clinician to replay.

    Args:
        true_patients: one or more ``true_patients.parquet`` tables (the cohort's, and the
            extra evaluation patients').
        extra_test: datasets of extra evaluation patients, evaluated with the test split (all
            their cases count as test cases; nothing was trained on them).
        seed: the evaluation's seed: the true patients' monitor noise and, for real data,
            the population patients.
        ope: run the off-policy evaluation; False writes no ``ope.csv`` (and removes an
            earlier one: an ablation of hundreds of runs on synthetic data has the true
            patients instead), and the returned ``"ope"`` is None.

    Writes ``out/rollouts.parquet`` (the tidy frame), ``out/case_metrics.csv`` and
    ``out/ope.csv``: off-policy estimates of every run on the logged test cases
    (:func:`vdmadrl.eval.ope.ope_estimates`), the column to trust when there is no true
    patient, as far as its support and its calibration on synthetic data allow.
    """
    import numpy as np
    import pandas as pd
    import torch

    from vdmadrl.data.dataset import load_dataset
    from vdmadrl.eval.metrics import case_metrics
    from vdmadrl.eval.ope import ope_estimates
    from vdmadrl.eval.policies import ClinicianAdapter, PIDConfig, PIDPolicy, load_policy
    from vdmadrl.eval.rollout import evaluate_policies
    from vdmadrl.sim.dynamics import TruePatientDynamics
    from vdmadrl.sim.env import BatchedAnesthesiaEnv, CaseTable
    from vdmadrl.sim.simulator import load_simulator

    torch.set_num_threads(1)  # tiny per-step batches: threads only add contention
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    df = load_dataset(data)
    if extra_test:
        extra = pd.concat([load_dataset(p) for p in extra_test], ignore_index=True)
        clash = set(extra["caseid"]) & set(df["caseid"])
        if clash:
            raise ValueError(f"extra evaluation cases {sorted(clash)[:5]} share ids with {data}")
        df = pd.concat([df, extra.assign(split="test")], ignore_index=True)
    test = df[df["split"] == "test"]
    test_ids = np.unique(test["caseid"].to_numpy())
    sim = load_simulator(sim_dir)
    cases = CaseTable.from_dataset(df, split="test")

    def env(dynamics) -> BatchedAnesthesiaEnv:
        return BatchedAnesthesiaEnv(dynamics, cases, sim.encoder, sim.levels, batch_size=1)

    envs = {"learned": env(sim.dynamics())}
    agents = [load_policy(d) for d in run_dirs]  # trained agents, or a d3rlpy reference
    policies = list(agents)
    pid = PIDConfig(rftn_ml_per_ppf_ml=PIDPolicy.ratio_from_dataset(df[df["split"] == "train"]))
    policies.append(PIDPolicy(pid))
    policies.append(PIDPolicy(pid, levels=sim.levels))  # "pid_levels": the agents' doses
    if true_patients is not None:
        paths = [true_patients] if isinstance(true_patients, str | Path) else list(true_patients)
        tp = pd.concat([pd.read_parquet(p) for p in paths], ignore_index=True)
        tp = tp[tp["caseid"].isin(test_ids)]
        envs["true"] = env(TruePatientDynamics.from_true_patients(tp))
        policies.append(ClinicianAdapter.from_true_patients(tp))
    else:
        envs["population"] = env(TruePatientDynamics.from_population(test, seed=seed))
    frame = evaluate_policies(policies, envs, df, test_ids, env_seed=seed, progress=progress)
    frame_path = out / "rollouts.parquet"
    with atomic_path(frame_path) as tmp:
        frame.to_parquet(tmp, index=False)
    cm = case_metrics(frame)
    cm_path = out / "case_metrics.csv"
    with atomic_path(cm_path) as tmp:
        cm.to_csv(tmp, index=False)
    ope_path = out / "ope.csv"
    if not ope:  # not run: no table that reads as if it had been, with no rows
        ope_path.unlink(missing_ok=True)
        return {"rollouts": frame_path, "case_metrics": cm_path, "ope": None}
    with atomic_path(ope_path) as tmp:
        ope_estimates(df, sim, agents, seed=seed).to_csv(tmp, index=False)
    return {"rollouts": frame_path, "case_metrics": cm_path, "ope": ope_path}
