"""The value check: Q_tot(s_0, greedy u_0) against the greedy policy's discounted return."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import torch

from vdmadrl.marl.config import LearnerConfig, OfflineConfig, OnlineConfig, TrainConfig
from vdmadrl.marl.games import ToyBatchedEnv
from vdmadrl.marl.learner import Learner
from vdmadrl.marl.train import run_training
from vdmadrl.marl.value_check import VALUE_CHECK_COLUMNS, greedy_q_tot, value_check


class ConstantRewardEnv:
    """Reward 1 at every step whatever the actions; case ``c`` lasts ``c`` steps (truncated).
    State (S = 2): ``[t, c]``."""

    n_agents, n_actions, state_dim = 2, 3, 2

    def __init__(self, batch_size: int) -> None:
        self.batch_size = batch_size
        self.last_actions = np.zeros((batch_size, 2), dtype=np.int64)
        self.resets = 0

    def _state(self):
        return np.stack([self._t, self._len], axis=1).astype(np.float32)

    def reset(self, case_ids, *, seed=None):
        self.resets += 1
        self._len = np.asarray(case_ids, dtype=np.float64)
        self._t = np.zeros(self.batch_size)
        self.last_actions = np.zeros((self.batch_size, 2), dtype=np.int64)
        return self._state()

    def step(self, actions):
        live = self._t < self._len
        self._t = self._t + live
        self.last_actions = np.where(live[:, None], actions, self.last_actions)
        return (self._state(), live.astype(np.float32), np.zeros(self.batch_size, bool),
                self._t >= self._len, {})


def learner(mixer: str = "qmix", gamma: float = 0.5, state_dim: int = 2) -> Learner:
    return Learner(n_agents=2, n_actions=3, state_dim=state_dim, seed=1,
                   config=LearnerConfig(mixer=mixer, agent_hidden=(8,), gamma=gamma))


@pytest.mark.parametrize("batch_size", [1, 3])
def test_mc_return_of_a_constant_reward_is_the_geometric_sum(batch_size):
    """gamma 0.5, reward 1: a 3-step case returns 1 + 0.5 + 0.25 = 1.75, a 4-step one 1.875;
    their mean is 1.8125. The tail weights gamma^T are 0.125 and 0.0625 (mean 0.09375).
    Batch 1 runs the cases one by one, batch 3 pads the two cases with a masked slot."""
    lr = learner()
    env = ConstantRewardEnv(batch_size)
    out = value_check(env, lr, np.array([3, 4]))
    assert out["n_cases"] == 2
    assert out["mc_return_start"] == pytest.approx(1.8125)
    assert out["mc_tail_discount"] == pytest.approx(0.09375)
    assert out["value_ratio"] == pytest.approx(out["q_tot_start"] / 1.8125)


@pytest.mark.parametrize("mixer", ["vdn", "qmix", "qplex", "qtran", "cw_qmix"])
def test_q_tot_start_is_the_learners_q_tot_of_the_greedy_joint_action(mixer):
    """An independent path: the learner's table of Q_tot over every joint action
    (Learner.joint_q_values, online agents and mixer) at the greedy joint action, averaged
    over the cases' first states [0, c]; for VDN also the sum of the agents' max Q."""
    lr = learner(mixer)
    cases = np.array([3, 4, 5])
    out = value_check(ConstantRewardEnv(2), lr, cases)
    s = torch.tensor(np.stack([np.zeros(3), cases], axis=1), dtype=torch.float32)
    la = torch.zeros(3, 2, dtype=torch.int64)
    u = lr.greedy_actions(s, la)
    table = lr.joint_q_values(s, la)
    expect = table[torch.arange(3), u[:, 0] * 3 + u[:, 1]].double().mean().item()
    assert out["q_tot_start"] == pytest.approx(expect, rel=1e-5)
    q, u2 = greedy_q_tot(lr, s.numpy(), la.numpy())
    assert torch.equal(torch.from_numpy(u2), u)
    if mixer == "vdn":
        np.testing.assert_allclose(q, lr.agent_qs(s, la).max(-1).values.sum(1).detach().numpy(),
                                   rtol=1e-6)


def test_mc_return_follows_the_greedy_actions():
    """In the toy env (x <- 0.8 x + 0.1 (a0 + a1), r = exp(-(x - 0.5)^2 / 0.08)), the return
    equals a hand-written greedy rollout of the same learner with gamma 0.9."""
    lr = learner("vdn", gamma=0.9, state_dim=3)
    env = ToyBatchedEnv(1, min_len=4, span=1)
    out = value_check(env, lr, np.array([0]), seed=5)
    x = 0.01 * np.random.default_rng(5).standard_normal(1)[0]  # case 0 starts at 0 + noise
    g, last = 0.0, torch.zeros(1, 2, dtype=torch.int64)
    for t in range(4):
        s = torch.tensor([[x, 0.5, t / 4]], dtype=torch.float32)
        u = lr.greedy_actions(s, last)
        x = 0.8 * x + 0.1 * float(u.sum())
        g += 0.9**t * np.exp(-((x - 0.5) ** 2) / 0.08)
        last = u
    assert out["mc_return_start"] == pytest.approx(g, rel=1e-5)


def online_config(every: int) -> TrainConfig:
    return TrainConfig(
        mode="online", seed=3, tensorboard=False, checkpoint_every=10, value_check_every=every,
        value_check_cases=3,
        learner=LearnerConfig(mixer="qmix", agent_hidden=(16,), target_update_interval=7),
        online=OnlineConfig(n_epochs=2, batch_size=16, updates_per_case=3, learning_starts=16,
                            buffer_capacity=500))


def read_csv(path):
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def same_params(a: Learner, b: Learner) -> bool:
    return all(torch.equal(p, q) for p, q in zip(a.params, b.params, strict=True))


def test_the_check_changes_nothing_in_training_and_logs_its_own_file(tmp_path):
    """Every 4 of the 30 updates (7 checks) on cases 0, 1, 2 in the training env itself;
    the learner and metrics.csv are those of the run without checks."""
    cases = np.arange(6)
    plain = run_training(online_config(0), tmp_path / "plain", env=ToyBatchedEnv(2),
                         case_ids=cases)
    checked = run_training(online_config(4), tmp_path / "check", env=ToyBatchedEnv(2),
                           case_ids=cases)
    assert same_params(plain.learner, checked.learner)
    assert read_csv(tmp_path / "plain" / "metrics.csv") == read_csv(tmp_path / "check" / "metrics.csv")
    assert not (tmp_path / "plain" / "value_check.csv").exists()
    rows = read_csv(tmp_path / "check" / "value_check.csv")
    assert list(rows[0]) == list(VALUE_CHECK_COLUMNS)
    assert [int(r["update"]) for r in rows] == [4, 8, 12, 16, 20, 24, 28]
    assert all(float(r["n_cases"]) == 3 and np.isfinite(float(r["value_ratio"])) for r in rows)


class Interrupt(Exception):
    pass


def test_online_resume_with_value_check_equals_uninterrupted(tmp_path):
    cfg, cases = online_config(4), np.arange(6)
    full = run_training(cfg, tmp_path / "full", env=ToyBatchedEnv(2), case_ids=cases)

    def stop(done, total, info):
        if done == 10:
            raise Interrupt

    with pytest.raises(Interrupt):
        run_training(cfg, tmp_path / "cut", env=ToyBatchedEnv(2), case_ids=cases, progress=stop)
    ckpt = torch.load(tmp_path / "cut" / "checkpoint.pt", weights_only=True)
    assert 0 < ckpt["learner"]["n_updates"] < full.n_updates
    resumed = run_training(cfg, tmp_path / "cut", env=ToyBatchedEnv(2), case_ids=cases,
                           resume=True)
    assert same_params(full.learner, resumed.learner)
    for name in ("metrics.csv", "episodes.csv", "value_check.csv"):
        assert read_csv(tmp_path / "full" / name) == read_csv(tmp_path / "cut" / name)


def test_offline_check_needs_its_env(tmp_path, clinician_set):
    ts, case_ids = clinician_set
    cfg = TrainConfig(mode="offline", seed=5, tensorboard=False, value_check_every=5,
                      value_check_cases=2,
                      learner=LearnerConfig(mixer="vdn", agent_hidden=(8,)),
                      offline=OfflineConfig(n_updates=10, batch_size=8))
    with pytest.raises(ValueError, match="value_check_every > 0 needs value_env"):
        run_training(cfg, tmp_path / "a", transitions=ts, n_actions=3)
    with pytest.raises(ValueError, match=r"value_env\.n_actions=4"):
        run_training(cfg, tmp_path / "c", transitions=ts, n_actions=3,
                     value_env=ToyBatchedEnv(2, n_actions=4), value_case_ids=case_ids)
    run_training(cfg, tmp_path / "b", transitions=ts, n_actions=3,
                 value_env=ToyBatchedEnv(2, min_len=8, span=3), value_case_ids=np.unique(case_ids))
    assert [int(r["update"]) for r in read_csv(tmp_path / "b" / "value_check.csv")] == [5, 10]


def test_config_rejects_bad_value_check_fields():
    with pytest.raises(ValueError, match="value_check_every"):
        TrainConfig(value_check_every=-1)
    with pytest.raises(ValueError, match="value_check_cases"):
        TrainConfig(value_check_cases=0)
