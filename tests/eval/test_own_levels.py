"""Runs with their own action levels (levels.json): the greedy agents dose in mL through
them, with their own last level as input; OPE leaves them out with a NaN row."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest
from evalkit import fake_sim, tiny_dataset

from vdmadrl.eval.policies import GreedyAgentPolicy, PolicyMeta
from vdmadrl.eval.rollout import rollout
from vdmadrl.sim.levels import PerKgActionLevels, save_run_levels
from vdmadrl.sim.spaces import NO_PREVIOUS_ACTION, ActionLevels

torch = pytest.importorskip("torch")

OWN = PerKgActionLevels(ml=np.array([[0.0, 0.01, 0.02], [0.0, 0.002, 0.004]]), method="quantile")
META = PolicyMeta("vdn/online/seed3", "vdn", "online", 3)


def tiny_learner(n_actions: int = 3):
    from vdmadrl.marl.config import LearnerConfig
    from vdmadrl.marl.learner import Learner

    torch.set_num_threads(1)
    return Learner(n_agents=2, n_actions=n_actions, state_dim=15, seed=3,
                   config=LearnerConfig(mixer="vdn", agent_hidden=(8,)))


def test_own_per_kg_levels_give_ml_and_the_agents_own_last_level(fake_env):
    """The env keeps the simulator's 4 levels; the agents choose among their own 3 per-kg
    levels: each step's dose is ml_per_kg[a] x the case's weight, a the greedy level on the
    encoded state and the agents' own previous level (level 0 at the start), not the env's
    nearest simulator level of that dose."""
    lr = tiny_learner()
    pol = GreedyAgentPolicy(lr, META, levels=OWN)
    assert pol.output == "ml"
    f = rollout(pol, fake_env, fake_env.cases.caseid[:1])
    for i in range(1):
        g = f[f["caseid"] == fake_env.cases.caseid[i]].sort_values("step")
        init = fake_env.cases.initial_state[i]
        st = fake_env.encoder.transform(np.column_stack([
            np.tile(init[:4], (len(g), 1)),
            g[["bis", "mbp", "hr", "bt", "rr", "ppf_cp", "ppf_ce", "rftn_cp", "rftn_ce"]].to_numpy(),
            g[["ppf_vol", "rftn_vol"]].to_numpy() + init[13:]]))
        prev = np.full(2, NO_PREVIOUS_ACTION)
        for k in range(len(g) - 1):
            a = lr.greedy_actions(torch.from_numpy(st[k:k + 1]),
                                  torch.from_numpy(prev[None])).numpy()[0]
            np.testing.assert_allclose(g[["ppf_dose", "rftn_dose"]].iloc[k].to_numpy(),
                                       OWN.ml[[0, 1], a] * init[2], rtol=1e-12)
            prev = a


class CyclingLearner:
    """Greedy level = (previous level + 1) mod 3 per agent; records the inputs it gets."""

    n_actions = 3

    def __init__(self) -> None:
        self.inputs: list[np.ndarray] = []

    def greedy_actions(self, state, last_actions):
        self.inputs.append(last_actions.numpy().copy())
        return (last_actions + 1) % 3


def test_previous_action_input_is_the_own_level_not_the_envs(fake_env):
    """At 70-ish kg, own level 1 (0.03 mL/kg propofol, 0.01 remifentanil) is about 2 mL and
    0.7 mL: the env's nearest simulator levels are 3 and 2, never the own 1. The inputs must
    run 0, 1, 2, 0, ... (the agents' own levels from level 0)."""
    own = PerKgActionLevels(ml=np.array([[0.0, 0.03, 0.05], [0.0, 0.01, 0.02]]))
    lr = CyclingLearner()
    f = rollout(GreedyAgentPolicy(lr, META, levels=own), fake_env, fake_env.cases.caseid[:1])
    seen = np.concatenate(lr.inputs)[:, 0]
    np.testing.assert_array_equal(seen, np.arange(len(seen)) % 3)
    w = fake_env.cases.initial_state[0, 2]
    np.testing.assert_allclose(f.sort_values("step")["ppf_dose"].to_numpy()[:3],
                               [0.03 * w, 0.05 * w, 0.0])
    assert fake_env.levels.nearest(np.array([[0.03 * w, 0.01 * w]])).tolist() != [[1, 1]]


def test_from_run_reads_the_runs_levels(tmp_path):
    from vdmadrl.marl.config import LearnerConfig, TrainConfig, config_to_dict

    run = tmp_path / "run"
    run.mkdir()
    tiny_learner().save(run / "model.pt")
    cfg = TrainConfig(mode="online", seed=3, learner=LearnerConfig(mixer="vdn", agent_hidden=(8,)))
    (run / "config.json").write_text(json.dumps(config_to_dict(cfg)))
    assert GreedyAgentPolicy.from_run(run).output == "levels"   # no levels.json: the simulator's
    save_run_levels(run, OWN)
    pol = GreedyAgentPolicy.from_run(run)
    assert pol.output == "ml" and isinstance(pol.levels, PerKgActionLevels)
    np.testing.assert_array_equal(pol.levels.ml, OWN.ml)
    save_run_levels(run, ActionLevels(ml=np.array([[0.0, 1.0], [0.0, 0.5]])))
    with pytest.raises(ValueError, match="3 action levels, its levels 2"):
        GreedyAgentPolicy.from_run(run)


def sim_env(df, sim):
    from evalkit import FakeDynamics

    from vdmadrl.sim.env import BatchedAnesthesiaEnv, CaseTable

    return BatchedAnesthesiaEnv(FakeDynamics(), CaseTable.from_dataset(df, split="test"),
                                sim.encoder, sim.levels, batch_size=1)


def test_ope_leaves_runs_with_own_levels_out(caplog):
    from vdmadrl.eval.ope import ope_estimates
    from vdmadrl.eval.ope.logged import as_target_policy
    from vdmadrl.eval.ope.reporting import ope_sentences, ope_table

    df = tiny_dataset()
    sim = fake_sim(df)
    plain = GreedyAgentPolicy(tiny_learner(sim.levels.n_levels), META)
    own = GreedyAgentPolicy(tiny_learner(), PolicyMeta("qmix/online/seed0", "qmix", "online", 0),
                            levels=OWN)
    with pytest.raises(ValueError, match="own action levels"):
        as_target_policy(own)
    with caplog.at_level(logging.WARNING, logger="vdmadrl.eval.ope.estimates"):
        out = ope_estimates(df, sim, [plain, own], n_trees=5)
    rows = out.set_index("policy")
    assert np.isfinite(rows.loc["vdn/online/seed3", "fqe_value"])
    left = rows.loc["qmix/online/seed0"]
    assert np.isnan(left[["fqe_value", "fqe_per_step", "wis_value", "policy_match"]].astype(float)).all()
    assert left["fqe_method"] == "not estimated: own levels"
    assert left["logged_value"] == rows.loc["vdn/online/seed3", "logged_value"]
    assert "qmix/online/seed0" in caplog.text and "own action levels" in caplog.text
    # the report shows the row as not estimated (dashes), its sentence skips the NaN support
    from vdmadrl.eval.metrics import case_metrics
    from vdmadrl.eval.tables import DASH

    cm = case_metrics(rollout(plain, sim_env(df, sim), env_name="learned"))
    table = ope_table(out, cm)[0]
    i = int(np.flatnonzero(table.numeric["policy"].to_numpy() == "qmix/online/seed0")[0])
    assert table.data.iloc[i][["FQE / step", "WIS / step", "cases followed"]].tolist() == [DASH] * 3
    assert "FQE per step" in ope_sentences(out, cm)
