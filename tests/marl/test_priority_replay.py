"""Prioritized replay (``OnlineConfig.priority_alpha``; Schaul et al. 2016, proportional):
the draw probabilities and importance weights of known priorities, the priorities the
learner's TD errors set, the loss the weights scale, a chain whose values it still reaches,
and online training with it, stacked equal to alone."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vdmadrl.marl.buffer import NStepReplayBuffer, ReplayBuffer, TransitionBatch
from vdmadrl.marl.config import LearnerConfig, OnlineConfig
from vdmadrl.marl.learner import Learner
from vdmadrl.marl.recurrent import replay_buffer


def filled(n: int, **prio) -> ReplayBuffer:
    """A buffer of ``n`` one-dimensional transitions, state i = [i]."""
    buf = ReplayBuffer(10, 1, 2, **prio)
    buf.add(state=np.arange(n, dtype=np.float32)[:, None], actions=np.zeros((n, 2), np.int64),
            last_actions=np.zeros((n, 2), np.int64), reward=np.zeros(n, np.float32),
            next_state=np.zeros((n, 1), np.float32), terminated=np.zeros(n, bool),
            truncated=np.zeros(n, bool))
    return buf


def set_priorities(buf: ReplayBuffer, p: list[float]) -> None:
    """Give the transitions 0..len(p)-1 the priorities ``p`` (through a sample of them)."""
    buf._last_idx = np.arange(len(p))
    buf.update_priorities(np.asarray(p) - buf.eps)


def test_probabilities_and_importance_weights_of_known_priorities():
    """Priorities 1, 2, 3, 4: with alpha 1, P = 0.1, 0.2, 0.3, 0.4; with alpha 0.5, P ~ sqrt(p)
    = (1, 1.414, 1.732, 2) / 6.146. With beta 1 the weights (4 P)^-1 = 2.5, 1.25, 0.833,
    0.625 are divided by the batch's largest. 40,000 draws land on each with its P (SE
    < 0.0025)."""
    buf = filled(4, priority_alpha=1.0, priority_beta=1.0)
    set_priorities(buf, [1.0, 2.0, 3.0, 4.0])
    assert buf.probabilities() == pytest.approx([0.1, 0.2, 0.3, 0.4])
    half = filled(4, priority_alpha=0.5)
    set_priorities(half, [1.0, 2.0, 3.0, 4.0])
    assert half.probabilities() == pytest.approx(np.sqrt([1, 2, 3, 4]) / np.sqrt([1, 2, 3, 4]).sum())
    batch = buf.sample(40_000, np.random.default_rng(0))
    idx = batch.state[:, 0].long().numpy()
    assert np.bincount(idx, minlength=4) / 40_000 == pytest.approx([0.1, 0.2, 0.3, 0.4], abs=0.01)
    want = {0: 1.0, 1: 0.5, 2: 1 / 3, 3: 0.25}  # (4 P_i)^-1 / 2.5
    assert batch.weight.numpy() == pytest.approx([want[i] for i in idx], rel=1e-6)


def test_td_errors_set_the_priorities_and_new_transitions_get_the_largest():
    buf = filled(3, priority_alpha=1.0)
    assert buf.probabilities() == pytest.approx([1 / 3] * 3)  # all start at 1
    b = buf.sample(2, np.random.default_rng(1))
    buf.update_priorities(np.array([4.0, -9.0]))  # |delta| + 0.001
    drawn = b.state[:, 0].long().tolist()
    assert buf._priority[drawn[1]] == pytest.approx(9.001)
    assert buf._max_priority == pytest.approx(9.001)
    buf.add(state=np.ones((1, 1), np.float32), actions=np.zeros((1, 2), np.int64),
            last_actions=np.zeros((1, 2), np.int64), reward=np.zeros(1, np.float32),
            next_state=np.zeros((1, 1), np.float32), terminated=np.zeros(1, bool),
            truncated=np.zeros(1, bool))
    assert buf._priority[3] == pytest.approx(9.001)
    again = ReplayBuffer(10, 1, 2, priority_alpha=1.0)
    again.load_state_dict(buf.state_dict())
    assert np.array_equal(again.probabilities(), buf.probabilities())
    with pytest.raises(ValueError, match="no priorities"):
        filled(2).update_priorities(np.zeros(2))
    with pytest.raises(ValueError, match="no priorities"):
        ReplayBuffer(10, 1, 2, priority_alpha=1.0).load_state_dict(filled(2).state_dict())


def test_the_weights_scale_the_loss_and_the_learner_returns_the_td_errors():
    """Two transitions, r = 1 and 3, gamma 0, a VDN learner whose Q is ~0 (lr 1e-12): td
    loss = mean(w (Q - r)^2). Weights (1, 1) give the unweighted loss; (2, 2) twice it; the
    core's ``last_td_abs`` holds |Q_tot - y| per transition (None without weights)."""
    cfg = LearnerConfig(mixer="vdn", gamma=0.0, lr=1e-12, agent_hidden=(8,))

    def run(weight):
        lr = Learner(n_agents=2, n_actions=2, state_dim=1, config=cfg, seed=0)
        batch = TransitionBatch.from_numpy(
            state=np.zeros((2, 1)), actions=np.zeros((2, 2)), last_actions=np.zeros((2, 2)),
            reward=np.array([1.0, 3.0]), next_state=np.zeros((2, 1)),
            terminated=np.ones(2, bool), truncated=np.zeros(2, bool), weight=weight)
        return lr.update(batch)["td_loss"], lr.core.last_td_abs

    plain, none = run(None)
    ones, abs1 = run(np.ones(2))
    twos, _ = run(np.full(2, 2.0))
    assert none is None and ones == pytest.approx(plain) and twos == pytest.approx(2 * plain)
    q = abs1[0].numpy()  # |Q - 1|, |Q - 3| with the same Q: they differ by 2
    assert q[1] - q[0] == pytest.approx(2.0, abs=1e-4)
    assert plain == pytest.approx((q[0] ** 2 + q[1] ** 2) / 2, rel=1e-5)


def test_a_chain_keeps_its_values_under_prioritized_replay():
    """The chain of ``test_n_step``: 8 one-hot states, reward 1 per step, a true end;
    Q(s_t) = (1 - 0.9^(8 - t)) / 0.1. Sampled by priority (alpha 0.6, beta 1) with every
    sample's priority set from its TD error, as the online loop does, the 1-step learner
    reaches every value after 10 target copies: the importance weights and a full coverage
    keep the fixed point, and the priorities even out as the errors vanish."""
    length, gamma = 8, 0.9
    true = (1 - gamma ** (length - np.arange(length))) / (1 - gamma)
    eye = np.eye(length, dtype=np.float32)
    end = np.zeros(length, bool)
    end[-1] = True
    buf = ReplayBuffer(64, length, 2, priority_alpha=0.6, priority_beta=1.0)
    buf.add(state=eye, actions=np.zeros((length, 2), np.int64),
            last_actions=np.zeros((length, 2), np.int64), reward=np.ones(length, np.float32),
            next_state=np.vstack([eye[1:], np.zeros((1, length), np.float32)]), terminated=end,
            truncated=np.zeros(length, bool))
    cfg = LearnerConfig(mixer="vdn", gamma=gamma, lr=3e-3, agent_hidden=(32,),
                        target_update_interval=200)
    learner = Learner(n_agents=2, n_actions=2, state_dim=length, config=cfg, seed=0)
    rng = np.random.default_rng(0)
    spread = []
    for _ in range(2200):
        learner.update(buf.sample(32, rng))
        buf.update_priorities(learner.core.last_td_abs[0].numpy())
        spread.append(np.ptp(buf.probabilities()))
    with torch.no_grad():
        q = learner.joint_q_values(torch.from_numpy(eye), torch.zeros(length, 2, dtype=torch.int64))
    err = np.abs(q.max(dim=1).values.numpy() - true)
    assert err.max() < 0.15, err
    # the priorities did move while the values propagated (right after a target copy the
    # states whose target changed carry the largest errors), and even out once learned
    assert max(spread) > 0.1 and spread[-1] < 0.01


def test_the_config_builds_a_prioritized_replay_and_online_training_uses_it():
    """``replay_buffer`` gives a prioritized (n-step) buffer for ``priority_alpha > 0``, GRU
    agents refuse it; online on the toy env, two runs stacked give each run's numbers alone
    and the buffer's priorities are no longer uniform."""
    from marlkit import assert_rows_close, online_alone_and_stacked

    online = OnlineConfig(n_epochs=1, batch_size=16, updates_per_case=3, learning_starts=16,
                          buffer_capacity=500, priority_alpha=0.6)
    cfg = LearnerConfig(mixer="qmix", agent_hidden=(16,))
    assert replay_buffer(cfg, 10, 1, 2, online).alpha == 0.6
    nstep = replay_buffer(LearnerConfig(n_step=3), 10, 1, 2, online)
    assert isinstance(nstep, NStepReplayBuffer) and nstep.alpha == 0.6
    with pytest.raises(ValueError, match="gru"):
        replay_buffer(LearnerConfig(agent="gru"), 10, 1, 2, online)
    alone, bufs, stacked = online_alone_and_stacked(cfg, online, np.arange(4))
    assert len(alone[0]) == 6 and np.ptp(bufs[0].probabilities()) > 0
    for r in range(2):
        assert_rows_close(alone[r], stacked[r])
