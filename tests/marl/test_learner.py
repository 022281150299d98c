"""The Learner: TD targets, target networks, masking, determinism, persistence."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from marlkit import one_step_batch, random_batch, small

from vdmadrl.marl.buffer import TransitionBatch
from vdmadrl.marl.config import LearnerConfig
from vdmadrl.marl.games import NONMONOTONIC, ToyBatchedEnv, matrix_game_batch
from vdmadrl.marl.learner import Learner
from vdmadrl.marl.mixers import MIXERS

NAMES = sorted(MIXERS)


def set_constant_q(net, values: list[list[float]]) -> None:
    """Make an agent network output fixed Q values (zero last-layer weights)."""
    last = net.mlp.layers[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.tensor(values).unsqueeze(1))


def test_double_q_selects_with_online_and_evaluates_with_target():
    batch = one_step_batch()
    results = {}
    for double_q in (True, False):
        lr = Learner(n_agents=2, n_actions=3, state_dim=3,
                     config=small("vdn", gamma=1.0, double_q=double_q, lr=1e-12), seed=0)
        set_constant_q(lr.agents, [[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])        # online argmax 0
        set_constant_q(lr.target_agents, [[0.0, 5.0, 0.0], [0.0, 5.0, 0.0]])  # target argmax 1
        results[double_q] = lr.update(batch)["target_mean"]
    assert results[True] == pytest.approx(0.0)   # target Q at the online argmax
    assert results[False] == pytest.approx(10.0)  # max of the target Q


@pytest.mark.parametrize("terminated", [True, False])
def test_truncated_bootstraps_terminated_does_not(terminated):
    batch = one_step_batch(reward=1.0, terminated=terminated, truncated=not terminated)
    lr = Learner(n_agents=2, n_actions=3, state_dim=3, config=small("vdn", gamma=0.5), seed=0)
    set_constant_q(lr.target_agents, [[2.0, 2.0, 2.0], [2.0, 2.0, 2.0]])
    y = lr.update(batch)["target_mean"]
    assert y == pytest.approx(1.0 if terminated else 1.0 + 0.5 * 4.0)


def test_mask_excludes_padded_samples():
    b = random_batch(0)
    mask = torch.zeros(len(b))
    mask[:4] = 1.0
    masked = TransitionBatch(**{**b.__dict__, "mask": mask})
    first4 = TransitionBatch(**{k: v[:4] for k, v in b.__dict__.items() if v is not None})
    m1 = Learner(n_agents=2, n_actions=3, state_dim=3, config=small("qmix"), seed=1).update(masked)
    m2 = Learner(n_agents=2, n_actions=3, state_dim=3, config=small("qmix"), seed=1).update(first4)
    assert m1["loss"] == pytest.approx(m2["loss"], rel=1e-5)
    assert m1["grad_norm"] == pytest.approx(m2["grad_norm"], rel=1e-4)


def test_hard_target_update_every_n_steps():
    lr = Learner(n_agents=2, n_actions=3, state_dim=3, config=small("qmix", target_update_interval=3),
                 seed=0)
    init = {k: v.clone() for k, v in lr.target_mixer.state_dict().items()}
    for i in range(1, 4):
        lr.update(random_batch(i))
        same_as_init = all(torch.equal(init[k], v) for k, v in lr.target_mixer.state_dict().items())
        same_as_online = all(torch.equal(lr.mixer.state_dict()[k], v)
                             for k, v in lr.target_mixer.state_dict().items())
        assert same_as_init == (i < 3)
        assert same_as_online == (i == 3)


def test_polyak_target_update():
    lr = Learner(n_agents=2, n_actions=3, state_dim=3, config=small("vdn", target_tau=0.25), seed=0)
    before = [p.clone() for p in lr.target_agents.parameters()]
    lr.update(random_batch(0))
    for tp, p, b in zip(lr.target_agents.parameters(), lr.agents.parameters(), before, strict=True):
        torch.testing.assert_close(tp, 0.75 * b + 0.25 * p)


def test_grad_norm_is_clipped_over_all_parameters():
    lr = Learner(n_agents=2, n_actions=3, state_dim=1, config=small("cw_qmix", grad_clip_norm=0.01,
                                                                   lr=1.0, optimizer="rmsprop"), seed=0)
    before = [p.clone() for p in lr.params]
    batch = matrix_game_batch(NONMONOTONIC)
    m = lr.update(batch)
    assert m["grad_norm"] > 0.01  # reported before clipping
    # recompute the clipped gradient norm from the step's clipped gradient
    total = torch.sqrt(sum((g**2).sum() for g in lr.gradients().values()))
    assert total.item() == pytest.approx(0.01, rel=1e-3)
    assert any(not torch.equal(b, p) for b, p in zip(before, lr.params, strict=True))


def test_unavailable_actions_are_masked():
    cfg = small("qmix", n_actions_per_agent=(2, 3))
    lr = Learner(n_agents=2, n_actions=3, state_dim=1, config=cfg, seed=0)
    set_constant_q(lr.agents, [[0.0, 1.0, 9.0], [0.0, 1.0, 9.0]])
    g = lr.greedy_actions(torch.ones(1, 1), torch.full((1, 2), -1))
    assert g.tolist() == [[1, 2]]
    table = lr.joint_q_values(torch.ones(1, 1), torch.full((1, 2), -1)).view(3, 3)
    assert torch.isinf(table[2]).all() and torch.isfinite(table[:2]).all()
    bad = matrix_game_batch(NONMONOTONIC)
    with pytest.raises(ValueError, match="unavailable"):
        lr.update(bad)
    # double-Q never bootstraps from a padded level
    batch = TransitionBatch.from_numpy(
        state=np.ones((1, 1)), actions=np.zeros((1, 2)), last_actions=np.full((1, 2), -1),
        reward=np.zeros(1), next_state=np.ones((1, 1)), terminated=np.zeros(1, bool),
        truncated=np.zeros(1, bool))
    cfg = small("vdn", n_actions_per_agent=(2, 3), gamma=1.0, lr=1e-12)
    lr = Learner(n_agents=2, n_actions=3, state_dim=1, config=cfg, seed=0)
    for net in (lr.agents, lr.target_agents):
        set_constant_q(net, [[0.0, 1.0, 9.0], [0.0, 1.0, 9.0]])
    assert lr.update(batch)["target_mean"] == pytest.approx(1.0 + 9.0)


def test_batch_validation():
    lr = Learner(n_agents=2, n_actions=3, state_dim=3, config=small("vdn"), seed=0)
    b = random_batch(0)
    with pytest.raises(ValueError, match="actions must be in"):
        lr.update(TransitionBatch(**{**b.__dict__, "actions": b.actions + 3}))
    with pytest.raises(ValueError, match="state dim"):
        lr.update(random_batch(0, s=4))
    with pytest.raises(ValueError, match="terminated must be bool"):
        TransitionBatch(**{**b.__dict__, "terminated": b.terminated.float()})
    with pytest.raises(ValueError, match="reward must have shape"):
        TransitionBatch(**{**b.__dict__, "reward": b.reward[:-1]})


def test_config_validation():
    with pytest.raises(ValueError, match="gamma"):
        LearnerConfig(gamma=1.5)
    with pytest.raises(ValueError, match="target_tau"):
        LearnerConfig(target_tau=0.0)
    with pytest.raises(ValueError, match="unknown mixer"):
        Learner(n_agents=2, n_actions=3, state_dim=3, config=LearnerConfig(mixer="nope"))
    with pytest.raises(ValueError, match="does not accept"):
        Learner(n_agents=2, n_actions=3, state_dim=3,
                config=LearnerConfig(mixer="vdn", mixer_kwargs={"embed_dim": 8}))


@pytest.mark.parametrize("name", NAMES)
def test_determinism_same_seed_same_losses_and_q(name):
    def run(seed):
        lr = Learner(n_agents=2, n_actions=3, state_dim=3, config=small(name, cql_alpha=0.1),
                     seed=seed)
        losses = [lr.update(random_batch(i))["loss"] for i in range(3)]
        q = lr.agents(random_batch(9).state, random_batch(9).last_actions)
        return losses, q.detach()

    l1, q1 = run(7)
    l2, q2 = run(7)
    l3, _ = run(8)
    assert l1 == l2
    assert torch.equal(q1, q2)
    assert l1 != l3


@pytest.mark.parametrize("name", NAMES)
def test_save_load_round_trip(name, tmp_path):
    lr = Learner(n_agents=2, n_actions=3, state_dim=3, config=small(name), seed=3)
    for i in range(3):
        lr.update(random_batch(i))
    lr.save(tmp_path / "m.pt")
    loaded = Learner.load(tmp_path / "m.pt")
    assert loaded.n_updates == 3 and loaded.config == lr.config
    probe = random_batch(11)
    torch.testing.assert_close(loaded.joint_q_values(probe.state, probe.last_actions),
                               lr.joint_q_values(probe.state, probe.last_actions), rtol=0, atol=0)
    # the optimiser state came along: the next update is identical
    assert loaded.update(random_batch(5)) == lr.update(random_batch(5))
    for a, b in zip(loaded.params, lr.params, strict=True):
        assert torch.equal(a, b)


def test_load_rejects_mismatch(tmp_path):
    lr = Learner(n_agents=2, n_actions=3, state_dim=3, config=small("qmix"), seed=0)
    other = Learner(n_agents=2, n_actions=4, state_dim=3, config=small("qmix"), seed=0)
    with pytest.raises(ValueError, match="dims"):
        other.load_state_dict(lr.state_dict())
    vdn = Learner(n_agents=2, n_actions=3, state_dim=3, config=small("vdn"), seed=0)
    with pytest.raises(ValueError, match="mixer"):
        vdn.load_state_dict(lr.state_dict())


@pytest.mark.parametrize("name", ["vdn", "qmix", "qtran"])
def test_joint_cql_pushes_down_unseen_joint_actions(name):
    """Data never use level 2 of either drug: without CQL the unseen pairs are extrapolated
    freely; with CQL they fall below the recorded ones (whose value still fits the data)."""
    k = 3
    acts = np.array([[i, j] for i in range(2) for j in range(2)] * 3)
    m = len(acts)
    batch = TransitionBatch.from_numpy(
        state=np.ones((m, 1)), actions=acts, last_actions=np.full((m, 2), -1),
        reward=np.ones(m), next_state=np.ones((m, 1)), terminated=np.ones(m, bool),
        truncated=np.zeros(m, bool))
    unseen = np.ones((k, k), dtype=bool)
    unseen[:2, :2] = False
    unseen = unseen.ravel()
    gaps = {}
    for alpha in (0.0, 1.0):
        lr = Learner(n_agents=2, n_actions=k, state_dim=1,
                     config=small(name, cql_alpha=alpha, lr=3e-3), seed=0)
        for _ in range(300):
            lr.update(batch)
        table = lr.joint_q_values(torch.ones(1, 1), torch.full((1, 2), -1))[0].numpy()
        gaps[alpha] = table[~unseen].min() - table[unseen].max()
        if alpha > 0:
            np.testing.assert_allclose(table[~unseen], 1.0, atol=0.3)  # data actions still fit
    assert gaps[1.0] > 0.5
    assert gaps[1.0] > gaps[0.0] + 0.5


def test_toy_env_dims_match_learner():
    env = ToyBatchedEnv(2)
    lr = Learner(n_agents=env.n_agents, n_actions=env.n_actions, state_dim=env.state_dim,
                 config=small("qmix"))
    s = torch.from_numpy(env.reset(np.array([0, 1]), seed=0))
    assert lr.greedy_actions(s, torch.full((2, 2), -1)).shape == (2, 2)


@pytest.mark.parametrize(("name", "evaluations"), [("cw_qmix", 2), ("ow_qmix", 1)])
def test_wqmix_evaluates_the_target_central_q_only_where_the_weights_read_it(
        name, evaluations, monkeypatch):
    """Each update evaluates the target Q* at (s', u_hat') for y; CW's weights also read
    Q*_target(s, u_hat), OW's do not, so OW skips it (2 and 1 evaluations). Skipping changes
    nothing: three OW updates with the evaluation forced back on give the same parameters."""
    def params_after(force: bool) -> list[torch.Tensor]:
        lr = Learner(n_agents=2, n_actions=3, state_dim=3, config=small(name), seed=3)
        if force:
            monkeypatch.setattr(type(lr.target_mixer), "weighting_needs_central_greedy", True)
        calls = []
        real = type(lr.target_mixer).central_q
        monkeypatch.setattr(type(lr.target_mixer), "central_q",
                            lambda self, *a: calls.append(self is lr.target_mixer) or real(self, *a))
        for i in range(3):
            lr.update(random_batch(i))
        assert calls == [True] * (3 * (2 if force else evaluations))
        monkeypatch.undo()
        return [p.detach().clone() for p in lr.params]

    plain = params_after(force=False)
    if name == "ow_qmix":
        for a, b in zip(plain, params_after(force=True), strict=True):
            assert torch.equal(a, b)
