"""The `vdmadrl train` and `vdmadrl evaluate` commands as functions: what the CLI calls, and
what the stages of `reproduce` call for each run and each department."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from pathlib import Path

from vdmadrl.io import atomic_path, write_json

__all__ = ["evaluate_runs", "train_run"]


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
    import numpy as np
    import torch

    from vdmadrl.data.dataset import load_dataset
    from vdmadrl.marl.buffer import TransitionSet
    from vdmadrl.marl.config import TrainConfig
    from vdmadrl.marl.train import run_training
    from vdmadrl.sim.levels import LEVELS_FILE, save_run_levels
    from vdmadrl.sim.simulator import load_simulator
    from vdmadrl.sim.training import (
        run_levels,
        training_env,
        training_transitions,
        value_check_env,
    )

    torch.set_num_threads(1)
    base = config or TrainConfig()
    cfg = dataclasses.replace(base, mode=mode, seed=seed,
                              learner=dataclasses.replace(base.learner, mixer=mixer))
    train = load_dataset(data, split="train")
    sim = load_simulator(sim_dir)
    out = Path(out)
    levels = run_levels(sim, train, cfg)
    case_ids = np.unique(train["caseid"].to_numpy())
    checks = {}
    if cfg.value_check_every > 0:  # its own env: the training env's state stays untouched
        checks = {"value_case_ids": case_ids,
                  "value_env": value_check_env(sim, train, cfg, seed=seed, batch_size=min(
                      cfg.value_check_cases, case_ids.size))}
    if mode == "online":
        env = training_env(sim, train, cfg, batch_size=batch_cases, seed=seed)
        result = run_training(cfg, out, env=env, case_ids=case_ids, resume=resume,
                              progress=progress, **checks)
    else:
        ts = TransitionSet.from_transitions(training_transitions(sim, train, cfg))
        result = run_training(cfg, out, transitions=ts, n_actions=levels.n_levels,
                              resume=resume, progress=progress, **checks)
    if levels is not sim.levels:  # the evaluation doses this run's agents through them
        save_run_levels(out, levels)
    else:
        (out / LEVELS_FILE).unlink(missing_ok=True)
    inputs = {"data": str(data), "sim": str(sim_dir),
              "replicate": int(seed if replicate is None else replicate), "variant": variant}
    write_json(out / "inputs.json", inputs)
    return result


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
        ope: run the off-policy evaluation; False writes an ``ope.csv`` without rows (an
            ablation of hundreds of runs on synthetic data has the true patients instead).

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
    from vdmadrl.eval.ope import OPE_COLUMNS, ope_estimates
    from vdmadrl.eval.policies import ClinicianAdapter, PIDConfig, PIDPolicy
    from vdmadrl.eval.rollout import evaluate_policies
    from vdmadrl.marl.reference import run_policy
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
    agents = [run_policy(d) for d in run_dirs]  # trained agents, or a d3rlpy reference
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
    with atomic_path(ope_path) as tmp:
        (ope_estimates(df, sim, agents, seed=seed) if ope
         else pd.DataFrame(columns=list(OPE_COLUMNS))).to_csv(tmp, index=False)
    return {"rollouts": frame_path, "case_metrics": cm_path, "ope": ope_path}
