"""`vdmadrl train` (commands.train_run) with the actions-and-reward options and the value
check: the run's own levels are saved and read back by the evaluation's agents."""

from __future__ import annotations

import csv
from functools import partial

import numpy as np

from trainkit import train_config

_config = partial(train_config, value_check=True, offline={"n_updates": 6, "batch_size": 8},
                  online={"batch_size": 8, "updates_per_case": 1, "learning_starts": 8})


def test_offline_run_with_per_kg_levels_saves_them_and_checks_its_value(tmp_path, data_and_sim):
    import torch

    from vdmadrl.commands import train_run
    from vdmadrl.eval.policies import GreedyAgentPolicy
    from vdmadrl.sim.levels import PerKgActionLevels, fit_per_kg_action_levels

    data, sim_dir, df = data_and_sim
    threads = torch.get_num_threads()
    try:
        train_run(data, sim_dir, tmp_path / "run", mixer="vdn", mode="offline", seed=0,
                  config=_config(n_levels=3, levels_per_kg=True, action_change_penalty=0.01))
    finally:
        torch.set_num_threads(threads)
    pol = GreedyAgentPolicy.from_run(tmp_path / "run")
    assert pol.output == "ml" and isinstance(pol.levels, PerKgActionLevels)
    np.testing.assert_array_equal(pol.levels.ml, fit_per_kg_action_levels(df, 3).ml)
    with (tmp_path / "run" / "value_check.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [int(r["update"]) for r in rows] == [3, 6]
    assert all(float(r["n_cases"]) == 2 and np.isfinite(float(r["mc_return_start"]))
               for r in rows)


def test_online_run_with_the_simulators_levels_saves_none(tmp_path, data_and_sim):
    import torch

    from vdmadrl.commands import train_run
    from vdmadrl.eval.policies import GreedyAgentPolicy

    data, sim_dir, _ = data_and_sim
    threads = torch.get_num_threads()
    try:
        train_run(data, sim_dir, tmp_path / "run", mixer="vdn", mode="online", seed=0,
                  config=_config(n_levels=5, action_change_penalty=0.01), batch_cases=4)
    finally:
        torch.set_num_threads(threads)
    assert not (tmp_path / "run" / "levels.json").exists()  # K = 5 refits the simulator's
    assert GreedyAgentPolicy.from_run(tmp_path / "run").output == "levels"
    assert (tmp_path / "run" / "value_check.csv").exists()
