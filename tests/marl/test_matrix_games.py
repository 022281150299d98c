"""Known answers on one-step matrix games and the QMIX two-step game.

Setup (``docs/references.md`` §M4): uniform data over all joint actions (every cell once per
batch, or uniform minibatches of 32 for QPLEX), constant state, pymarl-sized mixers (default sizes),
Adam, alpha = 0.1, targets = the payoffs (terminal one-step games). The agents are one
shared MLP with a one-hot agent id, as in the reference runs. Where values tie, any action
of the tied block passes.

Learning rates: full-batch regression onto a unique projection (VDN, QMIX, Qatten, QTRAN,
the additive game) reaches the same fixed point at any small lr, so those tests use 3e-3
to stay fast. The weighted QMIX losses stay non-zero at their optimum and Adam at 3e-3
keeps Q_tot(0, 0) oscillating by ~0.5, so the CW/OW value checks use 1e-3. OW-QMIX on the climbing game has two basins whose weighted losses
differ by < 0.1 (27.65 for the (0, 0) solution with every other cell at 12 / 3.5, 27.73
for a solution with greedy (2, 0)); with lr 1e-3 (the reference setting) it reached the
first in 5/5 seeds, with lr 3e-3 or separate per-agent networks it can land in the second.

Seed 0 of every known-answer test runs by default; seeds 1 and 2 are marked slow.

Every test runs with both agent types (``agent``): the feed-forward agents and the GRU
agents of :mod:`vdmadrl.marl.recurrent` (fc 32 -> GRU 32 -> fc), which train on the same
data as chunks of whole episodes (one step for a matrix game, two for the two-step game)
from a zero hidden state; the greedy two-step policy carries the hidden state from stage 1
to stage 2.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vdmadrl.marl.buffer import TransitionBatch
from vdmadrl.marl.config import LearnerConfig
from vdmadrl.marl.games import (
    ADDITIVE,
    CLIMBING,
    NONMONOTONIC,
    matrix_game_batch,
    two_step_batch,
    two_step_greedy_return,
)
from vdmadrl.marl.learner import Learner
from vdmadrl.marl.mixers import MIXERS
from vdmadrl.marl.recurrent import make_learner
from vdmadrl.marl.sequences import SequenceBatch

STATE, NO_LAST = torch.ones(1, 1), torch.full((1, 2), -1)
BLOCK_12 = {(1, 1), (1, 2), (2, 1), (2, 2)}


def additive_fit(payoff: np.ndarray) -> np.ndarray:
    """Least-squares additive fit under uniform data: row mean + column mean - grand mean."""
    return payoff.mean(1, keepdims=True) + payoff.mean(0, keepdims=True) - payoff.mean()


SEEDS = [0, pytest.param(1, marks=pytest.mark.slow), pytest.param(2, marks=pytest.mark.slow)]
AGENTS = ["mlp", "gru"]
FAST_LR = 3e-3


def as_agent_batch(learner, batch: TransitionBatch, episode_length: int):
    """The batch as the learner trains on it: transitions, or chunks of whole episodes."""
    return batch if learner.config.agent == "mlp" else SequenceBatch.from_steps(batch,
                                                                                episode_length)


def train_game(mixer: str, payoff: np.ndarray, n_updates: int, *, seed: int = 0,
               batch_size: int | None = None, optimizer: str = "adam", lr: float = FAST_LR,
               share: bool = True, hidden: tuple[int, ...] = (32,), agent: str = "mlp"):
    cfg = LearnerConfig(mixer=mixer, lr=lr, optimizer=optimizer, agent_hidden=hidden,
                        share_agent_params=share, agent=agent, rnn_hidden=hidden[0],
                        sequence_length=1, burn_in=0)
    learner = make_learner(n_agents=2, n_actions=payoff.shape[0], state_dim=1, config=cfg,
                           seed=seed)
    full = matrix_game_batch(payoff)
    rng = np.random.default_rng(seed)
    for _ in range(n_updates):
        if batch_size is None:
            batch = full
        else:
            idx = torch.from_numpy(rng.integers(0, len(full), batch_size))
            batch = TransitionBatch(**{k: getattr(full, k)[idx] for k in (
                "state", "actions", "last_actions", "reward", "next_state", "terminated",
                "truncated")})
        learner.update(as_agent_batch(learner, batch, 1))
    return learner


def q_table(learner: Learner, *, central: bool = False) -> np.ndarray:
    k = learner.n_actions
    return learner.joint_q_values(STATE, NO_LAST, central=central).view(k, k).numpy()


def greedy(learner: Learner) -> tuple[int, int]:
    a = learner.greedy_actions(STATE, NO_LAST)[0].tolist()
    return a[0], a[1]


def off_optimum(table: np.ndarray) -> np.ndarray:
    return table.ravel()[1:]


# ------------------------------------------------------------------ non-monotonic game
@pytest.mark.parametrize("agent", AGENTS)
@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("mixer", ["vdn", "qatten"])
def test_nonmonotonic_additive_mixers_learn_least_squares_fit(mixer, seed, agent):
    lr = train_game(mixer, NONMONOTONIC, 300, seed=seed, agent=agent)
    table = q_table(lr)
    expected = additive_fit(NONMONOTONIC)  # -6.22 / -4.89 / -3.56
    np.testing.assert_allclose(expected[0, :2], [-56 / 9, -44 / 9], atol=1e-6)
    np.testing.assert_allclose(table, expected, atol=0.05)
    assert greedy(lr) in BLOCK_12  # misses the optimum


@pytest.mark.parametrize("agent", AGENTS)
@pytest.mark.parametrize("seed", SEEDS)
def test_nonmonotonic_qmix_monotone_projection(seed, agent):
    """GRU agents at 3e-3: Q_tot swings by up to 0.5 around the projection from one 100
    updates to the next (seeds 0-2, 1000 updates); at 1e-3 it stays within 0.07 from update
    200 to 700 and within 0.14 to 1000."""
    lr = train_game("qmix", NONMONOTONIC, 300, seed=seed, agent=agent,
                    lr=FAST_LR if agent == "mlp" else 1e-3)
    table = q_table(lr)
    np.testing.assert_allclose(table[0, :], -8.0, atol=0.2)
    np.testing.assert_allclose(table[:, 0], -8.0, atol=0.2)
    np.testing.assert_allclose(table[1:, 1:], 0.0, atol=0.2)
    assert greedy(lr) in BLOCK_12


@pytest.mark.parametrize("agent", AGENTS)
@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize(("mixer", "off_value"), [("cw_qmix", -6.0), ("ow_qmix", -9.6 / 8.8)])
def test_nonmonotonic_weighted_qmix_finds_optimum(mixer, off_value, seed, agent):
    """CW: every other cell has weight alpha -> their mean -6. OW: minimise
    4 c^2 + 0.4 (c + 12)^2 -> c = -9.6 / 8.8 = -1.09. Q* reconstructs the payoff."""
    lr = train_game(mixer, NONMONOTONIC, 500, seed=seed, lr=1e-3, agent=agent)
    table, q_star = q_table(lr), q_table(lr, central=True)
    assert greedy(lr) == (0, 0)
    assert table[0, 0] == pytest.approx(8.0, abs=0.2)
    np.testing.assert_allclose(off_optimum(table), off_value, atol=0.2)
    np.testing.assert_allclose(q_star, NONMONOTONIC, atol=0.3)


@pytest.mark.parametrize("agent", AGENTS)
@pytest.mark.parametrize("seed", SEEDS)
def test_nonmonotonic_qtran_finds_optimum_and_is_consistent(seed, agent):
    lr = train_game("qtran", NONMONOTONIC, 1000, seed=seed, agent=agent)
    # Q_jt is exact by ~200; the agents' greedy actions follow through the penalties only
    # after ~600-1000 updates
    q_jt = q_table(lr)
    assert greedy(lr) == (0, 0)
    np.testing.assert_allclose(q_jt, NONMONOTONIC, atol=0.1)
    # QTRAN conditions: sum_i Q_i(u_bar) - Q_jt(u_bar) + V = 0 and >= 0 elsewhere
    with torch.no_grad():
        q = lr.agent_qs(STATE, NO_LAST)[0].numpy()             # (N, K)
        v = lr.mixer.state_value(STATE).item()
    gap = q[0][:, None] + q[1][None, :] - q_jt + v
    assert gap[0, 0] == pytest.approx(0.0, abs=0.1)
    assert (gap >= -0.1).all()


@pytest.mark.parametrize("agent", ["mlp", pytest.param("gru", marks=pytest.mark.slow)])
def test_nonmonotonic_qplex_finds_optimum_with_noisy_minibatches(agent):
    """Fast regime: minibatches of 32, Adam 1e-3, 1500 updates, seed 0. In this regime 2 of
    3 seeds found (0, 0) within 2000 updates (seed 2 did not); short full-batch runs stall
    (``docs/references.md`` §M2). The slow test below checks the pymarl regime on 3 seeds.
    GRU agents need about twice the updates: (0, 0) on 1 of 3 seeds after 1500, on 3 of 3
    after 3000 (hence slow). How near 8 Q_tot(0, 0) is after 1500 noisy steps depends on the
    CPU's float kernels (the trajectory is chaotic): within 0.5 on the Intel Xeon the test was
    written on, 7.45 on an AMD EPYC (seed 1 there: 8.00); within 1 of 8 it is still far above
    every other cell (<= 0)."""
    n_updates = 1500 if agent == "mlp" else 3000
    lr = train_game("qplex", NONMONOTONIC, n_updates, batch_size=32, lr=1e-3, agent=agent)
    table = q_table(lr)
    assert greedy(lr) == (0, 0)
    assert table[0, 0] == pytest.approx(8.0, abs=1.0)
    assert table[0, 0] == table.max()


@pytest.mark.slow
def test_nonmonotonic_qplex_pymarl_regime_three_seeds(agent="mlp"):
    """RMSprop 5e-4, minibatches of 32, 1.5e4 updates: (0, 0) in >= 2 of 3 seeds."""
    found = 0
    for seed in range(3):
        lr = train_game("qplex", NONMONOTONIC, 15_000, seed=seed, batch_size=32,
                        optimizer="rmsprop", lr=5e-4, agent=agent)
        table = q_table(lr)
        found += greedy(lr) == (0, 0) and abs(table[0, 0] - 8.0) < 0.5
    assert found >= 2


# ------------------------------------------------------------------ climbing game
@pytest.mark.parametrize("agent", AGENTS)
@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("mixer", ["vdn", "qmix", "qatten"])
def test_climbing_monotone_mixers_pick_the_safe_corner(mixer, seed, agent):
    lr = train_game(mixer, CLIMBING, 300, seed=seed, agent=agent)
    assert greedy(lr) == (2, 2)
    if mixer != "qmix":  # VDN and Qatten: the additive fit
        np.testing.assert_allclose(q_table(lr), additive_fit(CLIMBING), atol=0.1)


@pytest.mark.parametrize("agent", AGENTS)
@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize(("mixer", "n_updates", "lr"), [
    ("cw_qmix", 500, FAST_LR), ("ow_qmix", 300, 1e-3), ("qtran", 1000, FAST_LR),
    ("qplex", 300, FAST_LR)])
def test_climbing_nonmonotone_methods_find_optimum(mixer, n_updates, lr, seed, agent):
    if agent == "gru" and mixer == "qplex":
        # (0, 0) after 600 updates on 3 of 3 seeds on an Intel Xeon, 2 of 3 on an AMD EPYC
        # (seed 0 there: after 1200; the float kernels differ); 1200: 3 of 3 on the EPYC
        n_updates *= 4
    learner = train_game(mixer, CLIMBING, n_updates, seed=seed, lr=lr, agent=agent)
    assert greedy(learner) == (0, 0)
    if MIXERS[mixer].has_central_q:
        # Q* ~ payoff; the -30 cells converge last (within ~2, as the -100 cells of the
        # penalty game, ``docs/references.md`` §M4)
        np.testing.assert_allclose(q_table(learner, central=True), CLIMBING, atol=2.0)
    if mixer == "qtran":
        np.testing.assert_allclose(q_table(learner), CLIMBING, atol=0.1)
    if mixer == "ow_qmix":  # closed form of the common off-optimum value: 12 / 3.5
        np.testing.assert_allclose(off_optimum(q_table(learner)), 12 / 3.5, atol=0.2)


# ------------------------------------------------------------------ additive game
@pytest.mark.parametrize("agent", AGENTS)
@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("mixer", sorted(MIXERS))
def test_additive_game_every_mixer_solves_it(mixer, seed, agent):
    lr = train_game(mixer, ADDITIVE, 300, seed=seed, agent=agent)
    assert greedy(lr) == (2, 1)
    np.testing.assert_allclose(q_table(lr), ADDITIVE, atol=0.1)


# ------------------------------------------------------------------ two-step game
def train_two_step(mixer: str, n_updates: int, seed: int = 0, agent: str = "mlp"):
    cfg = LearnerConfig(mixer=mixer, lr=FAST_LR, gamma=0.99, agent_hidden=(32,),
                        share_agent_params=True, target_update_interval=50, agent=agent,
                        rnn_hidden=32, sequence_length=2, burn_in=0)
    learner = make_learner(n_agents=2, n_actions=2, state_dim=3, config=cfg, seed=seed)
    batch = as_agent_batch(learner, two_step_batch(), 2)
    for _ in range(n_updates):
        learner.update(batch)
    return learner


def greedy_policy(lr):
    """``greedy(state, last)`` for :func:`two_step_greedy_return`; a GRU agent carries its
    hidden state from the first call (stage 1) to the next."""
    if lr.config.agent == "mlp":
        return lr.greedy_actions
    hidden = [lr.initial_hidden(1)]

    def greedy(state, last):
        a, hidden[0] = lr.greedy_step(state, last, hidden[0])
        return a

    return greedy


def _two_step_tables(lr) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    eye, none = torch.eye(3), torch.full((1, 2), -1)
    kw = {}
    if lr.config.agent == "gru":  # stage 2 from the hidden state after stage 1
        kw["hidden"] = lr.agents(eye[:1], none, lr.initial_hidden(1))[1]
    s1 = lr.joint_q_values(eye[:1], none).view(2, 2).numpy()
    s2a = lr.joint_q_values(eye[1:2], torch.tensor([[0, 0]]), **kw).view(2, 2).numpy()
    s2b = lr.joint_q_values(eye[2:3], torch.tensor([[1, 1]]), **kw).view(2, 2).numpy()
    return s1, s2a, s2b


@pytest.mark.parametrize("agent", AGENTS)
@pytest.mark.parametrize("seed", SEEDS)
def test_two_step_game_vdn_returns_7(seed, agent):
    lr = train_two_step("vdn", 600, seed=seed, agent=agent)
    assert two_step_greedy_return(greedy_policy(lr)) == 7.0
    s1, s2a, s2b = _two_step_tables(lr)
    np.testing.assert_allclose(s2a, 7.0, atol=0.1)
    np.testing.assert_allclose(s2b, additive_fit(np.array([[0.0, 1.0], [1.0, 8.0]])), atol=0.1)
    # state 1 is bootstrapped through the target net: 0.99 * 7 vs 0.99 * max(2B fit) = 6.435
    np.testing.assert_allclose(s1[0], 0.99 * 7.0, atol=0.1)
    np.testing.assert_allclose(s1[1], 0.99 * 6.5, atol=0.1)


@pytest.mark.parametrize("agent", AGENTS)
@pytest.mark.parametrize("seed", SEEDS)
def test_two_step_game_qmix_returns_8(seed, agent):
    lr = train_two_step("qmix", 600, seed=seed, agent=agent)
    assert two_step_greedy_return(greedy_policy(lr)) == 8.0
    s1, s2a, s2b = _two_step_tables(lr)
    np.testing.assert_allclose(s2a, 7.0, atol=0.1)
    np.testing.assert_allclose(s2b, [[0.0, 1.0], [1.0, 8.0]], atol=0.1)
    np.testing.assert_allclose(s1[0], 0.99 * 7.0, atol=0.1)
    np.testing.assert_allclose(s1[1], 0.99 * 8.0, atol=0.1)
