"""The d3rlpy reference over the joint action: the mapping, the dataset, determinism, a
tiny run that the evaluation loads and rolls out, the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

pytest.importorskip("d3rlpy")

from vdmadrl.commands import train_reference
from vdmadrl.eval.policies import ReferencePolicy, load_policy
from vdmadrl.marl.losses import joint_actions, joint_index, joint_levels
from vdmadrl.marl.reference import (
    ReferenceConfig,
    fit_reference,
    mdp_dataset,
    reference_observation,
)


def test_joint_action_mapping_round_trips_in_the_learners_order():
    """Every (propofol, remifentanil) pair of K = 5 levels maps to a ** 5 + b, the row of
    :func:`joint_actions` (agent 0 slowest), and back."""
    pairs = joint_actions(2, 5).numpy()
    idx = joint_index(pairs, 5)
    assert idx.tolist() == list(range(25))
    assert np.array_equal(joint_levels(idx, 5), pairs)
    assert joint_levels(np.array([7]), 3, n_agents=3).tolist() == [[0, 2, 1]]  # 0*9 + 2*3 + 1
    with pytest.raises(ValueError, match="joint indices"):
        joint_levels(np.array([25]), 5)


def test_observation_is_state_then_each_agents_previous_level_one_hot():
    obs = reference_observation(np.array([[0.5, -1.0]]), np.array([[2, -1]]), 3)
    assert obs.dtype == np.float32
    assert obs.tolist() == [[0.5, -1.0, 0, 0, 1, 0, 0, 0]]  # agent 1 had no previous level
    with pytest.raises(ValueError, match="last_actions"):
        reference_observation(np.zeros((1, 2)), np.array([[3, 0]]), 3)


def test_mdp_dataset_holds_each_transition_exactly(clinician_set):
    """One episode per transition: its first observation is (s_t, u_{t-1}), its action the
    joint index of u_t, its reward r_t; a non-terminal one ends in a timeout row
    (s_{t+1}, u_t) that d3rlpy bootstraps from; a terminal one is one row."""
    from vdmadrl.marl.buffer import TransitionSet

    a = dict(clinician_set[0].arrays())
    a["terminated"] = np.arange(len(a["reward"])) % 5 == 0  # some true ends too
    ts = TransitionSet(**a)
    ds = mdp_dataset(ts, 3)
    assert ds.transition_count == len(ts)
    assert ds.dataset_info.action_size == 9  # every pair, not only those in the data
    assert a["terminated"].any() and (~a["terminated"]).any()
    for t, ep in enumerate(ds.episodes):
        assert np.array_equal(ep.observations[0],
                              reference_observation(a["state"][t:t + 1], a["last_actions"][t:t + 1], 3)[0])
        assert ep.actions[0, 0] == joint_index(a["actions"][t:t + 1], 3)[0]
        assert ep.rewards[0, 0] == np.float32(a["reward"][t])
        assert ep.terminated == bool(a["terminated"][t])
        if ep.terminated:
            assert ep.size() == 1
        else:
            assert ep.size() == 2
            assert np.array_equal(ep.observations[1], reference_observation(
                a["next_state"][t:t + 1], a["actions"][t:t + 1], 3)[0])


def _weights(algo) -> list[torch.Tensor]:
    return [p.detach().clone() for p in algo.impl.q_function.parameters()]


@pytest.mark.parametrize("algo", ["dqn", "cql"])
def test_same_seed_same_model_and_the_callers_generators_untouched(clinician_set, algo):
    ts, _ = clinician_set
    cfg = ReferenceConfig(algo=algo, n_steps=20, log_every=10, batch_size=16, hidden=(16,))
    np.random.seed(123)  # noqa: NPY002 (d3rlpy uses the global generator)
    before = np.random.get_state()[1].copy()  # noqa: NPY002
    torch_before = torch.random.get_rng_state()
    rows: list = []
    one = fit_reference(ts, 3, cfg, seed=7, on_epoch=lambda s, m: rows.append((s, m["loss"])))
    assert np.array_equal(np.random.get_state()[1], before)  # noqa: NPY002
    assert torch.equal(torch.random.get_rng_state(), torch_before)
    two = fit_reference(ts, 3, cfg, seed=7)
    other = fit_reference(ts, 3, cfg, seed=8)
    assert [s for s, _ in rows] == [10, 20]
    assert all(torch.equal(p, q) for p, q in zip(_weights(one), _weights(two), strict=True))
    assert not all(torch.equal(p, q) for p, q in zip(_weights(one), _weights(other), strict=True))


def test_config_refuses_bad_values_naming_the_field():
    with pytest.raises(ValueError, match=r"^algo must be one of"):
        ReferenceConfig(algo="bcq")
    with pytest.raises(ValueError, match=r"^n_steps must be a multiple"):
        ReferenceConfig(n_steps=1500, log_every=1000)
    with pytest.raises(ValueError, match=r"^cql_alpha must be"):
        ReferenceConfig(cql_alpha=-1.0)


@pytest.fixture(scope="module")
def toy_run(tmp_path_factory):
    from vdmadrl.data.dataset import load_dataset, save_dataset
    from vdmadrl.sim.compare import fit_model
    from vdmadrl.sim.toy import toy_dataset

    root = tmp_path_factory.mktemp("reference")
    data = save_dataset(toy_dataset(6, 30), root / "toy.parquet")
    sim = fit_model(load_dataset(data), "rf", root / "sim", params={"n_estimators": 3},
                    n_levels=3)
    cfg = ReferenceConfig(n_steps=20, log_every=10, batch_size=16, hidden=(16,))
    run = train_reference(data, sim, root / "run", algo="cql", seed=3, config=cfg)
    return data, sim, run


def test_a_tiny_run_writes_its_files_and_its_policy_evaluates(toy_run):
    from vdmadrl.data.dataset import load_dataset
    from vdmadrl.eval.ope.logged import as_target_policy
    from vdmadrl.eval.rollout import evaluate_policies
    from vdmadrl.sim.env import BatchedAnesthesiaEnv, CaseTable
    from vdmadrl.sim.simulator import load_simulator

    data, sim_dir, run = toy_run
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["kind"] == "d3rlpy_reference" and cfg["mixer"] == "d3rlpy_cql"
    assert cfg["reference"]["n_steps"] == 20 and cfg["n_levels"] == 3
    assert [int(r.split(",")[0]) for r in (run / "metrics.csv").read_text().splitlines()[1:]] == [10, 20]
    assert json.loads((run / "inputs.json").read_text())["replicate"] == 3

    pol = load_policy(run)
    assert isinstance(pol, ReferencePolicy)
    assert (pol.meta.name, pol.meta.mixer, pol.meta.mode, pol.meta.seed) == \
        ("d3rlpy_cql/offline/seed3", "d3rlpy_cql", "offline", 3)
    df = load_dataset(data)
    sim = load_simulator(sim_dir)
    env = BatchedAnesthesiaEnv(sim.dynamics(), CaseTable.from_dataset(df, split="test"),
                               sim.encoder, sim.levels, batch_size=1)
    test_ids = np.unique(df.loc[df["split"] == "test", "caseid"])
    frame = evaluate_policies([pol], {"learned": env}, df, test_ids)
    rows = frame[frame["policy"] == pol.meta.name]
    assert len(rows) > 0 and set(rows["caseid"]) == set(test_ids)
    assert set(rows["mixer"]) == {"d3rlpy_cql"} and set(rows["mode"]) == {"offline"}
    # what the off-policy estimates call: levels in range, equal to the joint argmax split
    state = np.random.default_rng(0).standard_normal((8, cfg["state_dim"]))
    last = np.full((8, 2), -1)
    lv = as_target_policy(pol)(state.astype(np.float32), last)
    assert lv.shape == (8, 2) and lv.min() >= 0 and lv.max() <= 2
    assert np.array_equal(joint_index(lv, 3), pol.joint_greedy(state, last))


def test_a_reloaded_run_predicts_what_it_was_trained_to(toy_run, tmp_path):
    """Training again with the same seed into another folder gives the same greedy actions."""
    data, sim, run = toy_run
    cfg = ReferenceConfig(n_steps=20, log_every=10, batch_size=16, hidden=(16,))
    again = train_reference(data, sim, tmp_path / "again", algo="cql", seed=3, config=cfg)
    a, b = ReferencePolicy.from_run(run), ReferencePolicy.from_run(again)
    s = np.random.default_rng(1).standard_normal((32, a.algo.impl.observation_shape[0] - 2 * 3))
    last = np.random.default_rng(2).integers(-1, 3, (32, 2))
    assert np.array_equal(a.greedy_levels(s, last), b.greedy_levels(s, last))
    with pytest.raises(ValueError, match="already holds a run"):
        train_reference(data, sim, run, algo="cql", seed=3, config=cfg)


def test_the_cli_trains_one(toy_run, tmp_path):
    from typer.testing import CliRunner

    from vdmadrl.cli import app

    data, sim, _ = toy_run
    res = CliRunner().invoke(app, ["train-reference", "--data", str(data), "--sim", str(sim),
                                   "--algo", "dqn", "--n-steps", "10", "--log-every", "5",
                                   "--out", str(tmp_path / "ref")])
    assert res.exit_code == 0, res.output
    assert ReferencePolicy.from_run(tmp_path / "ref").meta.mixer == "d3rlpy_dqn"
    bad = CliRunner().invoke(app, ["train-reference", "--data", str(data), "--sim", str(sim),
                                   "--algo", "bcq", "--out", str(tmp_path / "bad")])
    assert bad.exit_code == 2 and "algo must be one of" in bad.output


@pytest.mark.slow  # about 12 s: the whole evaluation (rollouts, population env, OPE)
def test_evaluate_reads_a_reference_run(toy_run, tmp_path):
    """`vdmadrl evaluate` takes a reference folder like any run: its rows, labelled
    d3rlpy_cql / offline, sit in the rollouts and the off-policy estimates."""
    import pandas as pd
    from typer.testing import CliRunner

    from vdmadrl.cli import app

    data, sim, run = toy_run
    res = CliRunner().invoke(app, ["evaluate", "--run", str(run), "--out", str(tmp_path / "ev")])
    assert res.exit_code == 0, res.output
    frame = pd.read_parquet(tmp_path / "ev" / "rollouts.parquet")
    assert "d3rlpy_cql/offline/seed3" in set(frame["policy"])
    assert "d3rlpy_cql/offline/seed3" in set(pd.read_csv(tmp_path / "ev" / "ope.csv")["policy"])


def test_a_damaged_reference_model_is_a_value_error_naming_it(toy_run, tmp_path):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(toy_run[2], run)
    (run / "model.pt").write_bytes((run / "model.pt").read_bytes()[:100])
    with pytest.raises(ValueError, match=r"model\.pt is not a d3rlpy reference model or is damaged"):
        ReferencePolicy.from_run(run)


class _RunsCode:
    """Unpickling this creates the file ``path``: a stand-in for code a tampered file runs."""

    def __init__(self, path: str) -> None:
        self.path = path

    def __reduce__(self):
        from pathlib import Path

        return (Path.touch, (Path(self.path),))


def test_a_tampered_reference_model_runs_no_code_whatever_the_environment(toy_run, tmp_path,
                                                                         monkeypatch):
    """A ``model.pt`` holding a pickle that would run code (issue 25, item 7), loaded with
    ``TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD=1`` (which makes d3rlpy's own ``load_model`` run it):
    the project's loader refuses it with a ValueError naming the file, and the code never
    runs (its file is not created). A good run still loads, its greedy actions those of a
    policy loaded before."""
    import shutil

    import torch

    monkeypatch.setenv("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")
    run = tmp_path / "run"
    shutil.copytree(toy_run[2], run)
    ran = tmp_path / "code-ran"
    state = torch.load(run / "model.pt", weights_only=True)
    torch.save({**state, "extra": _RunsCode(str(ran))}, run / "model.pt")
    with pytest.raises(ValueError, match=r"model\.pt is not a d3rlpy reference model or is damaged"):
        ReferencePolicy.from_run(run)
    assert not ran.exists()
    torch.save({k: v for k, v in state.items() if k != next(iter(state))}, run / "model.pt")
    with pytest.raises(ValueError, match="expected the state of"):
        ReferencePolicy.from_run(run)
    good = ReferencePolicy.from_run(toy_run[2])
    s = np.random.default_rng(1).standard_normal((8, good.algo.impl.observation_shape[0] - 6))
    last = np.full((8, 2), -1)
    torch.save(state, run / "model.pt")
    assert np.array_equal(ReferencePolicy.from_run(run).greedy_levels(s, last),
                          good.greedy_levels(s, last))
