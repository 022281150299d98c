"""Fixtures shared by the tests of the training commands."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def data_and_sim(tmp_path_factory):
    """A toy dataset of 6 cases x 30 steps and a 3-tree forest simulator fitted on its training
    split (5 action levels, the model predicting all signals): ``(dataset path, simulator
    folder, frame)``, for runs of `vdmadrl train` (commands.train_run) in seconds."""
    from vdmadrl.data.dataset import save_dataset
    from vdmadrl.sim.features import make_pairs
    from vdmadrl.sim.forest import RandomForestPatientModel
    from vdmadrl.sim.simulator import Simulator, save_simulator
    from vdmadrl.sim.spaces import fit_action_levels, fit_state_encoder
    from vdmadrl.sim.toy import toy_dataset

    root = tmp_path_factory.mktemp("train_run")
    df = toy_dataset(6, 30, seed=2)
    pairs = make_pairs(df, split="train")
    model = RandomForestPatientModel(n_estimators=3, random_state=0).fit(pairs.X, pairs.Y)
    sim = Simulator(model, fit_state_encoder(df), fit_action_levels(df, 5),
                    info={"concentrations": "model"})
    return save_dataset(df, root / "ds.parquet"), save_simulator(sim, root / "sim"), df
