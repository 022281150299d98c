"""Multi-step TD targets (``LearnerConfig.n_step``): the n-step transitions of a known
episode, their ends (a true end stops the bootstrap, a time limit keeps it, with the factor
of the steps taken), the same rows online (interleaved cases) and offline (cut by case and
step), and a chain whose values the n-step learner reaches in n times fewer target copies."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vdmadrl.marl.buffer import (
    NStepReplayBuffer,
    ReplayBuffer,
    TransitionSet,
    n_step_transitions,
)
from vdmadrl.marl.config import LearnerConfig
from vdmadrl.marl.learner import Learner
from vdmadrl.marl.losses import td_target
from vdmadrl.marl.recurrent import offline_dataset, replay_buffer


def episode(rewards, *, terminated: bool, s0: float = 0.0) -> dict[str, np.ndarray]:
    """One episode of ``len(rewards)`` rows; state t is ``[s0 + t]``, so next_state of row t
    is ``[s0 + t + 1]``; the last row ends it (terminated or truncated)."""
    t = len(rewards)
    end = np.zeros(t, bool)
    end[-1] = True
    return {"state": (s0 + np.arange(t, dtype=np.float32))[:, None],
            "actions": np.zeros((t, 2), np.int64), "last_actions": np.zeros((t, 2), np.int64),
            "reward": np.asarray(rewards, np.float32),
            "next_state": (s0 + np.arange(1, t + 1, dtype=np.float32))[:, None],
            "terminated": end.copy() if terminated else np.zeros(t, bool),
            "truncated": np.zeros(t, bool) if terminated else end.copy()}


def test_n_step_returns_of_a_known_episode():
    """Rewards 1..5, gamma 0.5, n = 3. Row 0: 1 + 0.5*2 + 0.25*3 = 2.75, bootstrapping from
    s_3 with 0.5^3; row 1: 2 + 1.5 + 1 = 4.5 from s_4; row 2: 3 + 2 + 1.25 = 6.25 from s_5
    (the end); row 3: two steps left, 4 + 2.5 = 6.5, factor 0.25; row 4: 5, factor 0.5."""
    out = n_step_transitions(episode([1, 2, 3, 4, 5], terminated=True), np.zeros(5), 3, 0.5)
    assert out["reward"].tolist() == [2.75, 4.5, 6.25, 6.5, 5.0]
    assert out["discount"].tolist() == [0.125, 0.125, 0.125, 0.25, 0.5]
    assert out["next_state"][:, 0].tolist() == [3, 4, 5, 5, 5]
    assert out["terminated"].tolist() == [False, False, True, True, True]
    assert out["state"][:, 0].tolist() == [0, 1, 2, 3, 4]
    one = n_step_transitions(episode([1, 2, 3], terminated=True), np.zeros(3), 1, 0.5)
    assert one["reward"].tolist() == [1, 2, 3] and one["discount"].tolist() == [0.5] * 3


def test_a_time_limit_bootstraps_a_true_end_does_not():
    """The same rows truncated instead of terminated: no row is terminated (every target
    bootstraps, with the factor of its steps); and the learner's target reads it:
    y = R + discount (1 - terminated) V."""
    out = n_step_transitions(episode([1, 2, 3, 4, 5], terminated=False), np.zeros(5), 3, 0.5)
    assert not out["terminated"].any() and out["truncated"].tolist() == [False, False, True,
                                                                         True, True]
    r, v = torch.tensor([2.75, 6.5]), torch.tensor([10.0, 10.0])
    y = td_target(r, v, torch.tensor([False, True]), 0.5, torch.tensor([0.125, 0.25]))
    assert y.tolist() == [2.75 + 1.25, 6.5]


def test_bad_episodes_are_refused():
    rows = episode([1, 2, 3], terminated=True)
    with pytest.raises(ValueError, match="contiguous"):
        n_step_transitions(rows, np.array([0, 1, 0]), 2, 0.9)
    early = dict(rows, terminated=np.array([True, False, True]))
    with pytest.raises(ValueError, match="before its last row"):
        n_step_transitions(early, np.zeros(3), 2, 0.9)


def test_online_buffer_holds_each_episode_n_step_whatever_the_interleaving():
    """Two cases stepped side by side (the rollout's blocks of live rows, case A of 5 steps
    and case B of 3) give the rows of each alone, stored as each case ends; the buffer's
    state survives a save and load with an episode still open."""
    a = episode([1, 2, 3, 4, 5], terminated=False)
    b = episode([10, 20, 30], terminated=True, s0=100.0)
    buf = NStepReplayBuffer(100, 1, 2, n=2, gamma=0.5)
    for t in range(5):
        live = [(a, 0)] + ([(b, 1)] if t < 3 else [])
        block = {k: np.stack([ep[k][t] for ep, _ in live]) for k in a}
        buf.add(**block, episode=np.array([e for _, e in live]))
    assert len(buf) == 8
    got = buf.sample(1, np.random.default_rng(0))  # a TransitionBatch carries the discount
    assert got.discount is not None
    rows = buf._arrays
    alone = [n_step_transitions(ep, np.zeros(len(ep["reward"])), 2, 0.5) for ep in (b, a)]
    for k in ("state", "reward", "next_state", "terminated", "discount"):
        assert np.array_equal(rows[k][:8], np.concatenate([x[k] for x in alone])), k
    half = NStepReplayBuffer(100, 1, 2, n=2, gamma=0.5)
    half.add(**{k: v[:2] for k, v in a.items()}, episode=np.zeros(2, np.int64))
    again = NStepReplayBuffer(100, 1, 2, n=2, gamma=0.5)
    again.load_state_dict(half.state_dict())
    again.add(**{k: v[2:] for k, v in a.items()}, episode=np.zeros(3, np.int64))
    assert np.array_equal(again._arrays["reward"][:5], alone[1]["reward"])


def test_offline_set_is_cut_by_case_and_by_gaps_in_the_steps():
    """Case 7 of steps 0-3 and case 9 of steps 0, 1, 5, 6 (a gap after 1), rewards 1, n = 3,
    gamma 0.5: case 7's rows get 1.75, 1.75, 1.5, 1; case 9's windows stop at the gap:
    1.5, 1 | 1.5, 1; the gap's row bootstraps from its own next state (not truncated)."""
    a = episode([1, 1, 1, 1], terminated=False)
    b = episode([1, 1, 1, 1], terminated=False, s0=50.0)
    d = {k: np.concatenate([a[k], b[k]]) for k in a}
    d["caseid"] = np.array([7, 7, 7, 7, 9, 9, 9, 9])
    d["step"] = np.array([0, 1, 2, 3, 0, 1, 5, 6])
    ts = TransitionSet.from_transitions(d, n_step=3, gamma=0.5)
    arr = ts.arrays()
    assert arr["reward"].tolist() == [1.75, 1.75, 1.5, 1.0, 1.5, 1.0, 1.5, 1.0]
    assert arr["discount"].tolist() == [0.125, 0.125, 0.25, 0.5, 0.25, 0.5, 0.25, 0.5]
    assert arr["next_state"][:, 0].tolist() == [3, 4, 4, 4, 52, 52, 54, 54]
    # the flag of the row each window ends at: case 7's time limit from row 1 on; the gap
    # is no time limit of the record
    assert arr["truncated"].tolist() == [False, True, True, True, False, False, True, True]
    with pytest.raises(ValueError, match="caseid"):
        TransitionSet.from_transitions({k: a[k] for k in a}, n_step=2)
    plain = TransitionSet.from_transitions(d)  # n_step 1: the rows as they are, no discount
    assert "discount" not in plain.arrays() and plain.batch().discount is None


def test_the_config_picks_the_replay_and_the_offline_data():
    cfg = LearnerConfig(n_step=4, gamma=0.9)
    assert isinstance(replay_buffer(cfg, 10, 1, 2), NStepReplayBuffer)
    assert type(replay_buffer(LearnerConfig(), 10, 1, 2)) is ReplayBuffer
    d = dict(episode([1, 1], terminated=False), caseid=np.array([3, 3]), step=np.array([0, 1]))
    assert offline_dataset(d, cfg).arrays()["discount"].tolist() == pytest.approx([0.81, 0.9])
    with pytest.raises(ValueError, match="n_step"):
        LearnerConfig(agent="gru", n_step=3)


def _chain_values(learner: Learner, length: int) -> np.ndarray:
    state = torch.eye(length)
    last = torch.zeros(length, 2, dtype=torch.int64)
    with torch.no_grad():
        q = learner.joint_q_values(state, last)
    return q.max(dim=1).values.numpy()


@pytest.mark.parametrize("n", [1, 4])
def test_a_chain_learns_its_values_in_n_times_fewer_target_copies(n):
    """A chain of L = 8 states (one-hot), reward 1 per step, a true end after the last:
    Q(s_t) = (1 - 0.9^(8 - t)) / (1 - 0.9) whatever the levels (VDN, 2 agents x 2 levels).
    Each target copy lets the target reach n steps further back, so after 2 copies and 3
    fits (target_update_interval 300, 900 full-batch updates) the 4-step learner has every
    value (the bootstrap from s_4 onwards reaches the end within 4 steps: exact after the
    first fit; s_0..s_3 after the second); the 1-step learner has the last 3 states only
    and is still far off at s_0 (its target there is still the untrained net's value)."""
    length, gamma = 8, 0.9
    true = (1 - gamma ** (length - np.arange(length))) / (1 - gamma)
    end = np.zeros(length, bool)
    end[-1] = True
    eye = np.eye(length, dtype=np.float32)
    d = {"state": eye, "actions": np.zeros((length, 2), np.int64),
         "last_actions": np.zeros((length, 2), np.int64), "reward": np.ones(length, np.float32),
         "next_state": np.vstack([eye[1:], np.zeros((1, length), np.float32)]),
         "terminated": end, "truncated": np.zeros(length, bool),
         "caseid": np.zeros(length, np.int64), "step": np.arange(length)}
    cfg = LearnerConfig(mixer="vdn", n_step=n, gamma=gamma, lr=3e-3, agent_hidden=(32,),
                        target_update_interval=300)
    torch.manual_seed(0)
    learner = Learner(n_agents=2, n_actions=2, state_dim=length, config=cfg, seed=0)
    batch = offline_dataset(d, cfg).batch()
    for _ in range(900):
        learner.update(batch)
    err = np.abs(_chain_values(learner, length) - true)
    if n == 4:
        assert err.max() < 0.1, err
    else:
        assert err[-3:].max() < 0.1 and err[0] > 1.0, err


def test_online_n_step_training_stacked_matches_each_run_alone():
    """Online on the toy env with n = 3: the rollout hands each row's episode to the n-step
    replay, the targets use the stored factors (the target mean differs from n = 1's on
    the same seed), and two runs stacked give each run's numbers alone."""
    from marlkit import assert_rows_close, online_alone_and_stacked

    from vdmadrl.marl.config import OnlineConfig

    online = OnlineConfig(n_epochs=1, batch_size=16, updates_per_case=3, learning_starts=16,
                          buffer_capacity=500)
    cases = np.arange(4)
    cfg = LearnerConfig(mixer="qmix", agent_hidden=(16,), n_step=3)
    three, _, stacked = online_alone_and_stacked(cfg, online, cases)
    (one,), _, _ = online_alone_and_stacked(LearnerConfig(mixer="qmix", agent_hidden=(16,)),
                                            online, cases, seeds=(3,))
    assert len(three[0]) == len(one) == 6  # 4 cases of ~11 steps: the second round updates
    assert [r["target_mean"] for r in three[0]] != [r["target_mean"] for r in one]
    for r in range(2):
        assert_rows_close(three[r], stacked[r])
