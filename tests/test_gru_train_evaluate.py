"""GRU agents through the commands: `vdmadrl train` (commands.train_run, online and offline,
with the value check, extra agent inputs and the run's own levels) and `vdmadrl evaluate`
(commands.evaluate_runs: rollouts with the hidden state carried, a NaN OPE row)."""

from __future__ import annotations

import csv
import logging

import numpy as np
import pandas as pd
import pytest

from trainkit import train_config


def _config(agent: str = "gru", **kw):
    return train_config(value_check=True, learner={"agent": agent, "rnn_hidden": 8,
                                                   "sequence_length": 6, "burn_in": 2},
                        offline={"n_updates": 6, "batch_size": 4},
                        online={"batch_size": 4, "updates_per_case": 1, "learning_starts": 8},
                        **kw)


def _train(data, sim_dir, out, mode, config, *, seed=0, **kw):
    import torch

    from vdmadrl.commands import train_run

    threads = torch.get_num_threads()
    try:
        return train_run(data, sim_dir, out, mixer="vdn", mode=mode, seed=seed, config=config,
                         **kw)
    finally:
        torch.set_num_threads(threads)


def _value_rows(run) -> list[dict[str, str]]:
    with (run / "value_check.csv").open(newline="") as fh:
        return list(csv.DictReader(fh))


def test_gru_runs_train_and_evaluate_through_the_commands(tmp_path, data_and_sim, caplog):
    """Two GRU runs (offline with a BIS-error input and 3 own levels; online on the
    simulator's levels) and one MLP run train through train_run, each with value checks at
    every 3 updates, and evaluate through evaluate_runs: every run gets rollouts in both
    envs, the GRU rows of ope.csv are NaN with the logged reason, the MLP row is estimated."""
    import torch

    from vdmadrl.commands import evaluate_runs
    from vdmadrl.eval.policies import GreedyAgentPolicy
    from vdmadrl.marl.recurrent import RecurrentLearner

    data, sim_dir, df = data_and_sim
    off, on, mlp = tmp_path / "gru_off", tmp_path / "gru_on", tmp_path / "mlp_off"
    res = _train(data, sim_dir, off, "offline",
                 _config(features=("bis_error",), n_levels=3))
    assert isinstance(res.learner, RecurrentLearner) and res.n_updates == 6
    assert res.learner.state_dim == 16                       # 15 encoded + bis_error
    res_on = _train(data, sim_dir, on, "online", _config(), batch_cases=3)
    assert isinstance(res_on.learner, RecurrentLearner) and res_on.n_updates >= 3
    res_mlp = _train(data, sim_dir, mlp, "offline", _config("mlp"), seed=1)
    for run, r in ((off, res), (on, res_on), (mlp, res_mlp)):
        rows = _value_rows(run)
        assert [int(x["update"]) for x in rows] == list(range(3, r.n_updates + 1, 3))
        assert all(np.isfinite(float(x["mc_return_start"])) for x in rows)
    pol = GreedyAgentPolicy.from_run(off)
    assert isinstance(pol.learner, RecurrentLearner) and pol.output == "ml"
    assert pol.inputs is not None and pol.levels.n_levels == 3

    threads = torch.get_num_threads()
    try:
        with caplog.at_level(logging.WARNING, logger="vdmadrl.eval.ope.estimates"):
            paths = evaluate_runs(data, sim_dir, [off, on, mlp], tmp_path / "eval")
    finally:
        torch.set_num_threads(threads)
    frame = pd.read_parquet(paths["rollouts"])
    test_ids = set(df.loc[df["split"] == "test", "caseid"])
    for name in ("vdn/offline/seed0", "vdn/online/seed0"):
        rows = frame[frame["policy"] == name]
        assert set(rows["env"]) == {"learned", "population"}
        assert set(rows["caseid"]) == test_ids
    assert set(frame.loc[frame["policy"] == "vdn/offline/seed1", "env"]) == {"learned",
                                                                             "population"}
    ope = pd.read_csv(paths["ope"]).set_index("policy")
    gru = ope.loc[["vdn/online/seed0"]]
    assert gru["fqe_value"].isna().all() and gru["wis_value"].isna().all()
    assert (gru["fqe_method"] == "not estimated: recurrent agent").all()
    assert (ope.loc[["vdn/offline/seed0"], "fqe_method"] == "not estimated: own levels").all()
    assert np.isfinite(ope.loc[["vdn/offline/seed1"], "fqe_value"]).all()  # the MLP run
    assert "vdn/online/seed0" in caplog.text and "recurrent agents" in caplog.text


def test_gru_value_check_carries_the_hidden_state(data_and_sim):
    """The value check's rollout is the greedy_step chain from a zero hidden state: with a
    learner whose greedy_actions (zero state at every step) differs from the carried chain,
    the check's return equals the return of the carried chain, replayed by hand."""
    import torch

    from vdmadrl.marl.config import LearnerConfig
    from vdmadrl.marl.recurrent import RecurrentLearner
    from vdmadrl.marl.value_check import value_check
    from vdmadrl.sim.simulator import load_simulator
    from vdmadrl.sim.training import value_check_env

    _, sim_dir, df = data_and_sim
    sim = load_simulator(sim_dir)
    train = df[df["split"] == "train"]
    cfg = _config()
    env = value_check_env(sim, train, cfg, seed=0, batch_size=2)
    lr = RecurrentLearner(n_agents=2, n_actions=5, state_dim=15, seed=1,
                          config=LearnerConfig(mixer="vdn", agent="gru", rnn_hidden=8))
    with torch.no_grad():  # a large recurrent weight, so the carried state changes actions
        lr.agents.rnn.hh.weight.mul_(20.0)
    ids = np.unique(train["caseid"].to_numpy())[:2]
    out = value_check(env, lr, ids, seed=0)

    state = env.reset(ids, seed=0)
    last = np.array(env.last_actions, dtype=np.int64)
    hidden, live, g, disc, differs = lr.initial_hidden(2), np.ones(2, bool), np.zeros(2), 1.0, 0
    while live.any():
        s, la = torch.from_numpy(np.asarray(state, np.float32)), torch.from_numpy(last)
        u, hidden = lr.greedy_step(s, la, hidden)
        differs += int((u != lr.greedy_actions(s, la)).any())
        state, r, term, trunc, _ = env.step(u.numpy())
        g[live] += disc * np.asarray(r, dtype=np.float64)[live]
        disc *= lr.config.gamma
        live &= ~(np.asarray(term) | np.asarray(trunc))
        last = u.numpy().astype(np.int64)
    assert differs > 0                       # the test can tell the two rollouts apart
    assert out["mc_return_start"] == pytest.approx(g.mean(), rel=1e-12)


def test_gru_refuses_learner_options_it_does_not_implement():
    """bcq_threshold and bcq_hidden belong to the feed-forward learner: with agent='gru' the
    config is refused, naming the field; agent_hidden (documented unused) is accepted."""
    from vdmadrl.marl.config import LearnerConfig

    with pytest.raises(ValueError, match=r"bcq_threshold=0\.3 is not implemented for agent='gru'"):
        LearnerConfig(agent="gru", bcq_threshold=0.3)
    with pytest.raises(ValueError, match="bcq_hidden"):
        LearnerConfig(agent="gru", bcq_hidden=(16,))
    assert LearnerConfig(agent="gru", agent_hidden=(8,)).agent == "gru"
    assert LearnerConfig(bcq_threshold=0.3).bcq_threshold == 0.3


def test_ope_refuses_a_recurrent_target_policy():
    """The estimators' target policy maps one logged row to levels; a GRU policy's action
    depends on the case so far, so as_target_policy refuses it (and the learner itself)."""
    from vdmadrl.eval.ope.logged import as_target_policy
    from vdmadrl.eval.policies import GreedyAgentPolicy, PolicyMeta
    from vdmadrl.marl.config import LearnerConfig
    from vdmadrl.marl.recurrent import RecurrentLearner

    lr = RecurrentLearner(n_agents=2, n_actions=3, state_dim=4,
                          config=LearnerConfig(mixer="vdn", agent="gru", rnn_hidden=4))
    pol = GreedyAgentPolicy(lr, PolicyMeta("vdn/offline/seed0", "vdn", "offline", 0))
    for obj in (pol, lr):
        with pytest.raises(ValueError, match="recurrent agents"):
            as_target_policy(obj)
