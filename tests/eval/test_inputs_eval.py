"""A run trained with extra agent inputs (``TrainConfig.inputs``), evaluated end to end: the
rollouts and the OPE feed its agents the observation they were trained on."""

from __future__ import annotations

import json

import numpy as np
import pytest
from evalkit import FakeDynamics, fake_sim, tiny_dataset

from vdmadrl.eval.policies import GreedyAgentPolicy, PolicyMeta
from vdmadrl.eval.rollout import rollout
from vdmadrl.marl.config import AGENT_INPUTS, InputsConfig
from vdmadrl.sim.env import BatchedAnesthesiaEnv, CaseTable
from vdmadrl.sim.inputs import AgentInputs, InputsEnv, logged_observations

torch = pytest.importorskip("torch")

INPUTS = InputsConfig(features=AGENT_INPUTS, stack=2)


@pytest.fixture(scope="module")
def inputs_run(tmp_path_factory):
    """A tiny offline VDN run on tiny_dataset's training cases with all four inputs, stack 2
    (state_dim 2 * 19 = 38), a few updates: its greedy actions depend on the inputs."""
    from vdmadrl.marl.buffer import TransitionSet
    from vdmadrl.marl.config import LearnerConfig, OfflineConfig, TrainConfig
    from vdmadrl.marl.train import run_training
    from vdmadrl.sim.training import training_transitions

    torch.set_num_threads(1)
    df = tiny_dataset()
    sim = fake_sim(df)
    cfg = TrainConfig(mode="offline", seed=2, tensorboard=False, inputs=INPUTS,
                      learner=LearnerConfig(mixer="vdn", agent_hidden=(16,)),
                      offline=OfflineConfig(n_updates=20, batch_size=32))
    tr = training_transitions(sim, df[df["split"] == "train"], cfg)
    assert tr.state.shape[1] == 38
    out = tmp_path_factory.mktemp("inputs_run")
    run_training(cfg, out, transitions=TransitionSet.from_transitions(tr),
                 n_actions=sim.levels.n_levels)
    return out, df, sim


def test_from_run_reads_the_inputs_of_config_json(inputs_run):
    run, _, _ = inputs_run
    pol = GreedyAgentPolicy.from_run(run)
    assert pol.inputs is not None and pol.inputs.features == AGENT_INPUTS and pol.inputs.stack == 2
    assert pol.meta == PolicyMeta("vdn/offline/seed2", "vdn", "offline", 2)
    assert json.loads((run / "config.json").read_text())["inputs"]["stack"] == 2
    with pytest.raises(ValueError, match="state_dim"):
        GreedyAgentPolicy(pol.learner, pol.meta, inputs=AgentInputs(("time",)))


class _Spy:
    """A learner that records the observations it is asked to act on."""

    def __init__(self, learner) -> None:
        self.learner, self.state_dim, self.seen = learner, learner.state_dim, []

    def greedy_actions(self, state, last_actions):
        self.seen.append(state.numpy().copy())
        return self.learner.greedy_actions(state, last_actions)


def test_rollout_gives_the_agents_the_training_observation(inputs_run):
    """The evaluation rollout (2 cases of different lengths in one batch, so one freezes)
    hands the learner, bit for bit, the observations of the training env wrapper driven with
    the same actions in the same dynamics, and so takes the same actions."""
    run, df, sim = inputs_run
    loaded = GreedyAgentPolicy.from_run(run)
    spy = _Spy(loaded.learner)
    pol = GreedyAgentPolicy(spy, loaded.meta, inputs=loaded.inputs)
    cases = CaseTable.from_dataset(df, split="test")
    j = int(np.flatnonzero(cases.n_steps != cases.n_steps[0])[0])
    ids = cases.caseid[[0, j]]
    env = BatchedAnesthesiaEnv(FakeDynamics(), cases, sim.encoder, sim.levels, batch_size=1)
    frame = rollout(pol, env, ids, batch_size=2)

    ref = InputsEnv(env.with_batch_size(2), AgentInputs.from_config(INPUTS))
    obs = ref.reset(ids)
    actions = []
    for t in range(int(cases.n_steps[[0, j]].max())):
        live = ref.env.active.copy()
        np.testing.assert_array_equal(spy.seen[t][live], obs[live])
        with torch.no_grad():
            a = loaded.learner.greedy_actions(torch.from_numpy(obs),
                                              torch.from_numpy(ref.last_actions)).numpy()
        actions.append(a)
        obs = ref.step(a)[0]
    assert len(spy.seen) == len(actions)
    actions = np.array(actions)                                    # (T, 2, 2)
    for i, c in enumerate(ids):
        g = frame[frame["caseid"] == c].sort_values("step").iloc[:-1]
        a = actions[: len(g), i]
        np.testing.assert_array_equal(g["ppf_dose"].to_numpy(), sim.levels.ml[0, a[:, 0]])
        np.testing.assert_array_equal(g["rftn_dose"].to_numpy(), sim.levels.ml[1, a[:, 1]])
    # the inputs matter to this learner (else the check above could not tell a policy that
    # ignores them apart): zeroing the features of its logged observations changes actions
    d = 19
    logged = logged_observations(df, sim.encoder, pol.inputs, split="test")[0]
    with torch.no_grad():
        la = torch.zeros((len(logged), 2), dtype=torch.int64)
        full = pol.learner.greedy_actions(torch.from_numpy(logged), la).numpy()
        zeroed = torch.from_numpy(logged.copy())
        zeroed[:, 15:d] = 0.0
        zeroed[:, d + 15:] = 0.0
        no_inputs = pol.learner.greedy_actions(zeroed, la).numpy()
    assert (full != no_inputs).any()


def test_ope_acts_on_the_runs_own_logged_observations(inputs_run):
    """ope_estimates runs (finite FQE) and the agent's target policy there picks, on each
    logged row, the learner's greedy action on that row's offline-training observation."""
    from vdmadrl.eval.ope import ope_estimates
    from vdmadrl.eval.ope.estimates import _target_on
    from vdmadrl.sim.spaces import transitions_from_dataset

    run, df, sim = inputs_run
    pol = GreedyAgentPolicy.from_run(run)
    out = ope_estimates(df, sim, [pol], seed=0, n_trees=5)
    assert out["policy"].tolist() == ["human", "vdn/offline/seed2"]
    assert np.isfinite(out["fqe_per_step"]).all()

    test = transitions_from_dataset(df, sim.encoder, sim.levels, split="test")
    obs, obs_next, _, _ = logged_observations(df, sim.encoder, pol.inputs, split="test")
    pi = _target_on(pol, df, sim.encoder, test)
    with torch.no_grad():
        here = pol.learner.greedy_actions(torch.from_numpy(obs),
                                          torch.from_numpy(test.last_actions)).numpy()
        there = pol.learner.greedy_actions(torch.from_numpy(obs_next),
                                           torch.from_numpy(test.actions)).numpy()
    np.testing.assert_array_equal(pi(test.state, test.last_actions), here)
    np.testing.assert_array_equal(pi(test.next_state, test.actions), there)
    with pytest.raises(ValueError, match="not logged"):
        pi(test.state + 1.0, test.last_actions)
