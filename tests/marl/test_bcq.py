"""Discrete BCQ (``LearnerConfig.bcq_threshold``): the support filter in the target and in
acting, tau = 0 as no filter, the behaviour model's fit, persistence."""

from __future__ import annotations

from functools import partial

import marlkit
import numpy as np
import pytest
import torch
from marlkit import one_step_batch, random_batch

from vdmadrl.marl.buffer import TransitionBatch
from vdmadrl.marl.config import OfflineConfig, TrainConfig
from vdmadrl.marl.learner import Learner
from vdmadrl.marl.mixers import MIXERS
from vdmadrl.marl.train import run_training

NAMES = sorted(MIXERS)


# the learners here: a 16-wide behaviour model, and WQMIX's central Q 16 wide
small = partial(marlkit.small, bcq_hidden=(16,),
                widths={"cw_qmix": {"central_embed_dim": 16}, "ow_qmix": {"central_embed_dim": 16}})


def set_constant(net, values: list[list[float]]) -> None:
    """Make an agent network (Q or behaviour) output fixed values per agent."""
    last = net.mlp.layers[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.tensor(values).unsqueeze(1))


# Online Q per agent [0, 1, 5]: level 2 is the argmax. Behaviour logits [0, 0, -10]:
# pi_b(2) / max pi_b = e^-10 ~ 4.5e-5 < tau = 0.3, so level 2 is filtered and the best allowed
# level is 1. Target Q per agent [10, 20, 30].
ONLINE_Q, TARGET_Q, LOGITS = [0.0, 1.0, 5.0], [10.0, 20.0, 30.0], [0.0, 0.0, -10.0]


def rigged(tau: float | None) -> Learner:
    lr = Learner(n_agents=2, n_actions=3, state_dim=3,
                 config=small("vdn", gamma=1.0, lr=1e-12, bcq_threshold=tau), seed=0)
    set_constant(lr.agents, [ONLINE_Q, ONLINE_Q])
    set_constant(lr.target_agents, [TARGET_Q, TARGET_Q])
    if lr.behaviour is not None:
        set_constant(lr.behaviour, [LOGITS, LOGITS])
    return lr


@pytest.mark.parametrize(("tau", "expected"), [(0.3, 40.0), (0.0, 60.0), (None, 60.0)])
def test_target_never_maximises_over_a_filtered_action(tau, expected):
    """VDN, r = 0, gamma = 1, not terminated: y = sum_i Q_target_i(u'_i). With the filter u' is
    level 1 for both agents (the highest online Q, level 2, is filtered): y = 20 + 20 = 40.
    Without it (tau = 0 allows everything; None has no model) u' = level 2: y = 30 + 30."""
    assert rigged(tau).update(one_step_batch())["target_mean"] == pytest.approx(expected)


@pytest.mark.parametrize(("tau", "expected"), [(0.3, 1), (0.0, 2), (None, 2)])
def test_greedy_actions_never_pick_a_filtered_action(tau, expected):
    """The same rig: acting picks level 1 (best allowed), not level 2 (best Q, filtered)."""
    lr = rigged(tau)
    a = lr.greedy_actions(torch.zeros(4, 3), torch.full((4, 2), -1))
    assert a.tolist() == [[expected, expected]] * 4


def test_support_threshold_is_inclusive_and_skips_padded_levels():
    """Logits [0, log 0.5, log 0.2] give ratios [1, 0.5, 0.2]: tau = 0.5 keeps {0, 1} (the
    ratio equal to tau counts). Agent 1 has 2 levels: its padded level 2 is never allowed, even
    with a huge logit or tau = 0."""
    for tau, want0 in ((0.5, [True, True, False]), (0.0, [True, True, True])):
        lr = Learner(n_agents=2, n_actions=3, state_dim=3, seed=0,
                     config=small("vdn", bcq_threshold=tau, n_actions_per_agent=(3, 2)))
        set_constant(lr.behaviour, [[0.0, float(np.log(0.5)), float(np.log(0.2))],
                                    [0.0, 0.0, 100.0]])
        allowed = lr.support(torch.zeros(1, 3), torch.full((1, 2), -1))
        assert allowed[0, 0].tolist() == want0
        assert allowed[0, 1].tolist() == [True, True, False]


def test_no_bcq_has_no_support_and_no_behaviour_metrics():
    lr = Learner(n_agents=2, n_actions=3, state_dim=3, config=small("qmix"), seed=0)
    assert lr.support(torch.zeros(1, 3), torch.full((1, 2), -1)) is None
    assert lr.behaviour is None
    assert not {"bcq_loss", "bcq_support"} & set(lr.update(random_batch(0)))


@pytest.mark.parametrize("name", NAMES)
def test_tau_zero_equals_no_filter_exactly(name):
    """tau = 0 allows every level, the behaviour model has its own optimiser and clip, and it
    is initialised after the Q networks in a forked RNG: every Q parameter, target and
    metric is bit-identical to the learner without BCQ."""
    plain = Learner(n_agents=2, n_actions=3, state_dim=3, config=small(name, cql_alpha=0.1,
                                                                       target_update_interval=3),
                    seed=4)
    bcq = Learner(n_agents=2, n_actions=3, state_dim=3,
                  config=small(name, cql_alpha=0.1, target_update_interval=3, bcq_threshold=0.0),
                  seed=4)
    for i in range(8):
        batch = random_batch(i)
        m_plain, m_bcq = plain.update(batch), bcq.update(batch)
        assert {k: v for k, v in m_bcq.items() if not k.startswith("bcq_")} == m_plain
        assert m_bcq["bcq_support"] == 1.0
    for a, b in ((plain.params, bcq.params),
                 (plain.target_agents.parameters(), bcq.target_agents.parameters()),
                 (plain.target_mixer.parameters(), bcq.target_mixer.parameters())):
        assert all(torch.equal(p, q) for p, q in zip(a, b, strict=True))
    s, la = torch.randn(32, 3), torch.randint(-1, 3, (32, 2))
    assert torch.equal(plain.greedy_actions(s, la), bcq.greedy_actions(s, la))


def test_behaviour_model_learns_a_known_action_distribution():
    """State x = +1 or -1 (a 1-d state, half the batch each). Agent 0's recorded levels at
    x = +1 are 0, 1, 2 with frequencies 0.6, 0.3, 0.1 and at x = -1 with 0.1, 0.1, 0.8;
    agent 1 always records level 1. The cross-entropy minimiser is the empirical
    frequency, so pi_b approaches it. With tau = 0.25 the ratios pi_b / max pi_b are
    [1, 0.5, 0.17] at x = +1 (keep {0, 1}), [0.125, 0.125, 1] at x = -1 (keep {2}), and
    agent 1 keeps {1} only."""
    n = 20  # per state value
    x = np.repeat([1.0, -1.0], n)[:, None]
    a0 = np.concatenate([np.repeat([0, 1, 2], [12, 6, 2]), np.repeat([0, 1, 2], [2, 2, 16])])
    acts = np.stack([a0, np.ones(2 * n, np.int64)], axis=1)
    batch = TransitionBatch.from_numpy(
        state=x, actions=acts, last_actions=np.full((2 * n, 2), -1), reward=np.zeros(2 * n),
        next_state=x, terminated=np.zeros(2 * n, bool), truncated=np.zeros(2 * n, bool))
    lr = Learner(n_agents=2, n_actions=3, state_dim=1, seed=0,
                 config=small("vdn", lr=1e-2, bcq_threshold=0.25, bcq_hidden=(32,)))
    first = lr.update(batch)["bcq_loss"]
    for _ in range(400):
        last = lr.update(batch)["bcq_loss"]
    s, la = torch.tensor([[1.0], [-1.0]]), torch.full((2, 2), -1)
    with torch.no_grad():
        p = torch.softmax(lr.behaviour_logits(s, la), dim=-1)
    np.testing.assert_allclose(p[:, 0].numpy(), [[0.6, 0.3, 0.1], [0.1, 0.1, 0.8]], atol=0.03)
    np.testing.assert_allclose(p[:, 1].numpy(), [[0, 1, 0], [0, 1, 0]], atol=0.03)
    # the minimum cross-entropy: per sample, H(agent 0's frequencies) + 0 for agent 1
    h = -0.5 * (np.sum([0.6, 0.3, 0.1] * np.log([0.6, 0.3, 0.1]))
                + np.sum([0.1, 0.1, 0.8] * np.log([0.1, 0.1, 0.8])))
    assert first > last == pytest.approx(h, abs=0.03)
    allowed = lr.support(s, la)
    assert allowed[0, 0].tolist() == [True, True, False]
    assert allowed[1, 0].tolist() == [False, False, True]
    assert allowed[:, 1].tolist() == [[False, True, False]] * 2


def test_a_state_only_behaviour_model_escapes_the_holding_habit():
    """The trap of docs/robust: a clinician who always holds the last level (recorded level =
    previous level, the previous level uniform over 0, 1, 2, one constant state). A behaviour
    model that sees the previous level learns pi_b(u | s, u_prev) = 1[u = u_prev], so with
    tau 0.3 only the previous level is allowed (after a level-0 start: level 0 forever). With
    bcq_last_action=False it sees the state alone; the cross-entropy minimiser is then the
    marginal frequency, 1/3 per level, every ratio is 1 and all levels are allowed, whatever
    the previous level."""
    n = 60
    prev = np.repeat([0, 1, 2], n // 3)
    acts = np.stack([prev, prev], axis=1)
    batch = TransitionBatch.from_numpy(
        state=np.zeros((n, 1)), actions=acts, last_actions=acts, reward=np.zeros(n),
        next_state=np.zeros((n, 1)), terminated=np.zeros(n, bool), truncated=np.zeros(n, bool))
    s, la = torch.zeros(3, 1), torch.tensor([[0, 0], [1, 1], [2, 2]])
    for last_action, expect in ((True, torch.eye(3, dtype=torch.bool)),
                                (False, torch.ones(3, 3, dtype=torch.bool))):
        lr = Learner(n_agents=2, n_actions=3, state_dim=1, seed=0,
                     config=small("vdn", lr=1e-2, bcq_threshold=0.3, bcq_hidden=(16,),
                                  bcq_last_action=last_action))
        for _ in range(300):
            lr.update(batch)
        allowed = lr.support(s, la)
        assert torch.equal(allowed[:, 0], expect) and torch.equal(allowed[:, 1], expect)
        with torch.no_grad():
            p = torch.softmax(lr.behaviour_logits(s, la), dim=-1)[:, 0]
        if not last_action:
            np.testing.assert_allclose(p.numpy(), np.full((3, 3), 1 / 3), atol=0.02)


def test_save_load_round_trip_keeps_the_behaviour_model(tmp_path):
    cfg = small("qmix", bcq_threshold=0.3)
    lr = Learner(n_agents=2, n_actions=3, state_dim=3, config=cfg, seed=2)
    for i in range(3):
        lr.update(random_batch(i))
    lr.save(tmp_path / "m.pt")
    back = Learner.load(tmp_path / "m.pt")
    assert all(torch.equal(p, q) for p, q in zip(lr.behaviour.parameters(),
                                                 back.behaviour.parameters(), strict=True))
    s, la = torch.randn(16, 3), torch.randint(-1, 3, (16, 2))
    assert torch.equal(lr.greedy_actions(s, la), back.greedy_actions(s, la))
    assert lr.update(random_batch(9)) == back.update(random_batch(9))  # optimiser state too
    with pytest.raises(ValueError, match="bcq_threshold"):
        Learner(n_agents=2, n_actions=3, state_dim=3, config=small("qmix"),
                seed=2).load_state_dict(lr.state_dict())


def test_offline_run_with_bcq_logs_its_loss_and_resumes(tmp_path, clinician_set):
    ts, _ = clinician_set
    cfg = TrainConfig(mode="offline", seed=1, tensorboard=False, checkpoint_every=10,
                      learner=small("qmix", bcq_threshold=0.3),
                      offline=OfflineConfig(n_updates=15, batch_size=16))
    full = run_training(cfg, tmp_path / "full", transitions=ts, n_actions=3)
    head = (tmp_path / "full" / "metrics.csv").read_text().splitlines()[0].split(",")
    assert {"bcq_loss", "bcq_support"} <= set(head)

    class Stop(Exception):
        pass

    def stop(done, total, info):
        if done == 12:
            raise Stop

    with pytest.raises(Stop):
        run_training(cfg, tmp_path / "cut", transitions=ts, n_actions=3, progress=stop)
    resumed = run_training(cfg, tmp_path / "cut", transitions=ts, n_actions=3, resume=True)
    for a, b in ((full.learner.params, resumed.learner.params),
                 (full.learner.behaviour.parameters(), resumed.learner.behaviour.parameters())):
        assert all(torch.equal(p, q) for p, q in zip(a, b, strict=True))
