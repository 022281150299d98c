"""`reproduce`'s ``stack_runs`` below the pipeline: commands.train_runs_stacked writes, for
each seed, the run that commands.train_run writes alone (the losses to float rounding, the
same files), online with one joint env or one env per run, and offline."""

from __future__ import annotations

import csv
import json
from functools import partial

import numpy as np
import pytest

from trainkit import train_config

_config = partial(train_config, learner={"target_update_interval": 5},
                  offline={"n_updates": 40, "batch_size": 8},
                  online={"n_epochs": 2, "batch_size": 8, "updates_per_case": 3,
                          "learning_starts": 8})


def _rows(path) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def _column(run, name: str, column: str) -> np.ndarray:
    return np.array([float(r[column]) for r in _rows(run / name)])


@pytest.mark.parametrize("mode,env", [("offline", {"n_levels": 3}), ("online", {}),
                                      ("online", {"source": "physiology"})],
                         ids=["offline-own-levels", "online-joint-env", "online-env-per-run"])
def test_stacked_runs_equal_each_run_alone(tmp_path, data_and_sim, mode, env):
    """Two seeds (3, 8) stacked against each trained alone with the same config. The seed
    decides the replay draws and, online, the case order, the exploration and (physiology)
    the virtual patients, so equal curves per seed mean each stacked run kept its own
    streams. The learned-model env ignores the reset seed, so its two runs share one env of
    2 x 2 slots; the physiology env is seeded per run, so each run gets its own. Expected:
    every metrics.csv loss equal to rtol 1e-4 (the batched products round differently),
    online every episode's return too, and the same inputs.json (and levels.json for a run
    with its own 3 levels)."""
    import torch

    from vdmadrl.commands import train_run, train_runs_stacked
    from vdmadrl.sim.training import seed_free

    data, sim_dir, _ = data_and_sim
    config = _config(**env)
    assert seed_free(config) == (env.get("source", "model") == "model")
    seeds, threads = [3, 8], torch.get_num_threads()
    try:
        outs = [tmp_path / f"stacked-{s}" for s in seeds]
        train_runs_stacked(data, sim_dir, outs, mixer="qmix", mode=mode, seeds=seeds,
                           config=config, batch_cases=2, replicates=[0, 1], variant="v")
        for rep, (seed, out) in enumerate(zip(seeds, outs, strict=True)):
            alone = tmp_path / f"alone-{seed}"
            train_run(data, sim_dir, alone, mixer="qmix", mode=mode, seed=seed, config=config,
                      batch_cases=2, replicate=rep, variant="v")
            loss = _column(alone, "metrics.csv", "loss")
            assert loss.size > 10
            np.testing.assert_allclose(_column(out, "metrics.csv", "loss"), loss, rtol=1e-4)
            if mode == "online":
                np.testing.assert_allclose(_column(out, "episodes.csv", "return"),
                                           _column(alone, "episodes.csv", "return"), rtol=1e-5)
            for name in ("inputs.json", "levels.json"):
                assert (out / name).exists() == (alone / name).exists()
                if (alone / name).exists():
                    assert json.loads((out / name).read_text()) == \
                        json.loads((alone / name).read_text())
        assert (outs[0] / "levels.json").exists() == ("n_levels" in env)
        assert json.loads((outs[1] / "inputs.json").read_text())["replicate"] == 1
    finally:
        torch.set_num_threads(threads)


def test_gru_agents_and_the_value_check_stack(tmp_path, data_and_sim):
    """GRU agents with the value check (every 10 of 40 offline updates), two seeds stacked
    by train_runs_stacked against each seed by train_run: the same value_check.csv (4 rows,
    rtol 1e-4: the batched products round differently) and metrics.csv losses; a
    mismatched number of out folders is refused before anything is trained."""
    import dataclasses

    from vdmadrl.commands import train_run, train_runs_stacked

    data, sim_dir, _ = data_and_sim
    config = _config()
    config = dataclasses.replace(
        config, value_check_every=10, value_check_cases=2,
        learner=dataclasses.replace(config.learner, agent="gru", rnn_hidden=8,
                                    sequence_length=4, burn_in=1))
    outs = [tmp_path / "s3", tmp_path / "s8"]
    train_runs_stacked(data, sim_dir, outs, mixer="qmix", mode="offline", seeds=[3, 8],
                       config=config)
    for seed, out in zip([3, 8], outs, strict=True):
        alone = tmp_path / f"alone-{seed}"
        train_run(data, sim_dir, alone, mixer="qmix", mode="offline", seed=seed, config=config)
        for name, column in (("value_check.csv", "q_tot_start"),
                             ("value_check.csv", "mc_return_start"), ("metrics.csv", "loss")):
            want = _column(alone, name, column)
            assert want.size == (4 if name == "value_check.csv" else 40)
            np.testing.assert_allclose(_column(out, name, column), want, rtol=1e-4)
    with pytest.raises(ValueError, match="one out folder"):
        train_runs_stacked(data, sim_dir, [tmp_path / "a"], mixer="vdn", mode="offline",
                           seeds=[0, 1], config=config)
    assert not (tmp_path / "a").exists()


def test_reproduce_stacks_the_replicates_of_each_mixer_and_mode(tmp_path):
    """With stack_runs, `reproduce` has one training stage per mixer x mode (x variant) that
    writes every replicate's folder, with the very child seeds of the unstacked grid (so a
    stacked run is the run of that seed), and the evaluation reads every folder; a variant
    with GRU agents is stacked the same way."""
    import dataclasses

    from vdmadrl.config import resolve
    from vdmadrl.pipeline import _Department, _evaluate_stages, _train_stages, run_dirs, seed_plan

    variants = {"paper": {}, "gru": {"set": ["learner.agent=gru"], "modes": ["offline"]}}
    plain = dataclasses.replace(resolve("smoke"), mixers=("vdn", "qmix"), seeds=(0, 1, 2),
                                variants=variants)
    stacked = dataclasses.replace(plain, stack_runs=True)
    d = _Department("general", tmp_path / "d.parquet", tmp_path / "sim", tmp_path / "cmp",
                    tmp_path / "eval", ())
    one, many = (_train_stages(c, seed_plan(c), tmp_path, d) for c in (plain, stacked))
    assert len(one["paper"]) == 2 * 2 * 3 and len(many["paper"]) == 2 * 2
    assert len(one["gru"]) == 2 * 3 and len(many["gru"]) == 2
    alone = {s.kwargs["out"]: s.kwargs["seed"] for s in one["paper"]}
    together = {o: seed for s in many["paper"]
                for o, seed in zip(s.kwargs["outs"], s.kwargs["seeds"], strict=True)}
    assert together == alone
    assert [o for s in many["paper"] for o in run_dirs(s)] == list(together)
    assert {s.name for s in many["paper"]} == {f"train-general-paper-{m}-{mode}" for m in
                                              ("vdn", "qmix") for mode in ("online", "offline")}
    evaluation = {s.kwargs["out"].name: s for s in _evaluate_stages(stacked, seed_plan(stacked),
                                                                     d, many)}
    assert sorted(evaluation["paper"].kwargs["run_dirs"]) == sorted(alone)
    assert set(evaluation["paper"].after) >= {s.name for s in many["paper"]}
    # a variant restricted to the other department has no stages here
    other = dataclasses.replace(plain, variants={**variants, "gru": {
        **variants["gru"], "departments": ["thoracic"]}})
    assert "gru" not in _train_stages(other, seed_plan(other), tmp_path, d)
