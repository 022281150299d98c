"""OPE against known answers: a small tabular MDP solved exactly, a contextual bandit, and
weights whose effective sample size is known.

The tabular MDP (``MDP``): 3 states (one-hot encoded), 2 agents x 2 levels (4 joint actions,
index ``2 * a0 + a1``), rewards ``R[s, j]`` in [0, 1] and transitions ``P[s, j, s']`` fixed
below; episodes of ``H`` steps from a uniform initial state, logged under a uniform
behaviour policy. The target policy depends on the state *and* its previous levels:
``a0 = (s + l0) % 2``, ``a1 = 1 if s == 2 else l1``. Its exact value solves the Bellman
system over (s, joint action), where the previous levels at ``s'`` are the action just
taken: ``Q = R + gamma * P_pi Q`` with ``P_pi[(s, j), (s', j')] = P[s, j, s'] *
1[j' = pi(s', j)]``; finite horizon: ``Q_h = R + P_pi Q_{h-1}``, ``Q_0 = 0``.
"""

from __future__ import annotations

import doctest
import importlib
import math
from types import SimpleNamespace

import numpy as np
import pytest

from vdmadrl.eval import ope
from vdmadrl.eval.ope import (
    BehaviourModel,
    as_target_policy,
    effective_sample_size,
    fqe,
    fqe_tabular,
    joint_index,
    wis,
)

R = np.array([[0.1, 0.5, 0.9, 0.3], [0.8, 0.2, 0.4, 0.6], [0.0, 1.0, 0.7, 0.2]])
P = np.array([
    [[0.8, 0.2, 0.0], [0.1, 0.6, 0.3], [0.0, 0.5, 0.5], [0.3, 0.3, 0.4]],
    [[0.5, 0.5, 0.0], [0.2, 0.2, 0.6], [0.7, 0.1, 0.2], [0.0, 0.9, 0.1]],
    [[0.3, 0.0, 0.7], [0.4, 0.4, 0.2], [0.1, 0.1, 0.8], [0.6, 0.2, 0.2]],
])
N_S, J = 3, 4


def pi_state(s: np.ndarray, last: np.ndarray) -> np.ndarray:
    """The target policy on state ids: (n,), (n, 2) -> (n, 2)."""
    return np.stack([(s + last[:, 0]) % 2, np.where(s == 2, 1, last[:, 1])], axis=1)


def pi_encoded(state: np.ndarray, last: np.ndarray) -> np.ndarray:
    return pi_state(state.argmax(axis=1), last).astype(np.int64)


def exact_q(R: np.ndarray, P: np.ndarray, gamma: float, horizon: int | None) -> np.ndarray:
    """Q^pi (N_S, J) by the linear system (horizon None) or H backups (module docstring)."""
    p_pi = np.zeros((N_S * J, N_S * J))
    for s in range(N_S):
        for j in range(J):
            prev = np.array([[j // 2, j % 2]])
            for s2 in range(N_S):
                j2 = joint_index(pi_state(np.array([s2]), prev), 2)[0]
                p_pi[s * J + j, s2 * J + j2] += P[s, j, s2]
    r = R.ravel()
    if horizon is None:
        return np.linalg.solve(np.eye(N_S * J) - gamma * p_pi, r).reshape(N_S, J)
    q = np.zeros_like(r)
    for _ in range(horizon):
        q = r + gamma * p_pi @ q
    return q.reshape(N_S, J)


def exact_value(q: np.ndarray, s0: np.ndarray) -> float:
    """Mean over initial states s0 of Q(s0, pi(s0, l = (0, 0)))."""
    j0 = joint_index(pi_state(s0, np.zeros((len(s0), 2), np.int64)), 2)
    return float(q[s0, j0].mean())


def sample_mdp(n_cases: int, horizon: int, seed: int) -> SimpleNamespace:
    """Episodes of the MDP under the uniform behaviour policy, as logged transitions."""
    rng = np.random.default_rng(seed)
    s = rng.integers(0, N_S, n_cases)
    last = np.zeros((n_cases, 2), np.int64)
    rows = {k: [] for k in ("s", "a", "last", "r", "s2", "case", "step")}
    cum = P.cumsum(axis=2)
    for t in range(horizon):
        j = rng.integers(0, J, n_cases)
        a = np.stack([j // 2, j % 2], axis=1)
        s2 = (rng.random(n_cases)[:, None] > cum[s, j]).sum(axis=1)
        for k, v in (("s", s), ("a", a), ("last", last), ("r", R[s, j]), ("s2", s2),
                     ("case", np.arange(n_cases)), ("step", np.full(n_cases, t))):
            rows[k].append(v)
        s, last = s2, a
    cat = {k: np.concatenate(v) for k, v in rows.items()}
    order = np.lexsort((cat["step"], cat["case"]))
    cat = {k: v[order] for k, v in cat.items()}
    eye = np.eye(N_S, dtype=np.float32)
    n = len(order)
    return SimpleNamespace(
        state=eye[cat["s"]], actions=cat["a"], last_actions=cat["last"], reward=cat["r"],
        next_state=eye[cat["s2"]], terminated=np.zeros(n, bool),
        truncated=cat["step"] == horizon - 1, caseid=cat["case"], step=cat["step"],
        s=cat["s"], s2=cat["s2"])


@pytest.fixture(scope="module")
def mdp_data() -> SimpleNamespace:
    return sample_mdp(2000, 10, seed=0)


def initial_states(data: SimpleNamespace) -> np.ndarray:
    return data.s[data.step == 0]


def test_module_examples_run():
    for mod in (ope, *(importlib.import_module(f"vdmadrl.eval.ope.{m}")
                       for m in ("logged", "fitted_q", "behaviour", "importance"))):
        assert doctest.testmod(mod, raise_on_error=False).failed == 0, mod.__name__


# ------------------------------------------------------------------------ FQE


@pytest.mark.parametrize("gamma, horizon", [(1.0, "case"), (0.9, None)])
def test_fqe_tabular_equals_exact_value(mdp_data, gamma, horizon):
    """2000 episodes x 10 steps, ~1700 samples per (s, a): FQE within 1 % of the exact value
    of the true MDP at the data's initial states (finite horizon 10, and discounted 0.9)."""
    res = fqe_tabular(mdp_data, pi_encoded, gamma=gamma, horizon=horizon)
    exact = exact_value(exact_q(R, P, gamma, 10 if horizon == "case" else None),
                        initial_states(mdp_data))
    assert res.value == pytest.approx(exact, rel=0.01)
    assert res.converged and res.n_unsupported == 0 and res.method == "tabular"
    norm = 10.0 if horizon == "case" else 1.0 / (1.0 - gamma)
    assert res.per_step == pytest.approx(res.value / norm)
    assert res.values.shape == (2000,) and res.n_transitions == 20_000
    assert 0.2 < res.policy_match < 0.3  # uniform behaviour matches pi 1 time in 4


def test_fqe_tabular_is_certainty_equivalence(mdp_data):
    """Exact identity: tabular FQE = the value of pi in the data's own maximum-likelihood
    MDP (counts of (s, j, s') and mean rewards per (s, j)), to rounding."""
    j = joint_index(mdp_data.actions, 2)
    counts = np.zeros((N_S, J, N_S))
    np.add.at(counts, (mdp_data.s, j, mdp_data.s2), 1.0)
    p_hat = counts / counts.sum(axis=2, keepdims=True)
    for gamma, horizon, hq in ((1.0, "case", 10), (0.9, None, None), (1.0, 4, 4)):
        res = fqe_tabular(mdp_data, pi_encoded, gamma=gamma, horizon=horizon, tol=1e-12)
        assert res.value == pytest.approx(
            exact_value(exact_q(R, p_hat, gamma, hq), initial_states(mdp_data)), abs=1e-9)


def test_fqe_trees_equals_exact_value(mdp_data):
    """The extra-trees path on the same data: with one-hot states and level features the
    leaves end up as (s, l, a) cells, so it too is within 1 % of the exact value."""
    res = fqe(mdp_data, pi_encoded, n_trees=5, min_samples_leaf=5)
    exact = exact_value(exact_q(R, P, 1.0, 10), initial_states(mdp_data))
    assert res.value == pytest.approx(exact, rel=0.01)
    assert res.method == "extra_trees(5, leaf 5)" and res.n_iterations == 10
    assert res.support == 1.0 and res.init_support == 1.0


def test_fqe_unsupported_action_is_nan():
    """pi picks a joint action that is never logged in state 0: nothing to regress, NaN."""
    data = sample_mdp(200, 3, seed=1)
    keep = ~((data.s == 0) & (joint_index(data.actions, 2) == 3))
    sub = SimpleNamespace(**{k: v[keep] for k, v in vars(data).items()})

    def to_3(state, last):
        return np.ones((len(state), 2), np.int64)

    res = fqe_tabular(sub, to_3, horizon=2)
    assert math.isnan(res.value) and res.n_unsupported > 0 and res.support < 1.0


def test_fqe_truncation_bootstraps_and_termination_stops():
    """Two one-step cases at state 0 (reward 1 each step); pi stays. Truncated: the
    horizon, not the flag, ends the sum, so horizon 3 gives 3. Terminated: 1."""
    base = dict(state=np.zeros((2, 1), np.float32), actions=np.zeros((2, 1), np.int64),
                last_actions=np.zeros((2, 1), np.int64), reward=np.ones(2),
                next_state=np.zeros((2, 1), np.float32), truncated=np.ones(2, bool),
                caseid=np.arange(2), step=np.zeros(2, np.int64))
    stay = lambda s, last: np.zeros((len(s), 1), np.int64)  # noqa: E731
    res = fqe_tabular(SimpleNamespace(**base, terminated=np.zeros(2, bool)), stay, horizon=3)
    assert res.value == pytest.approx(3.0)
    res = fqe_tabular(SimpleNamespace(**base, terminated=np.ones(2, bool)), stay, horizon=3)
    assert res.value == pytest.approx(1.0)
    res = fqe_tabular(SimpleNamespace(**base, terminated=np.zeros(2, bool)), stay,
                      gamma=0.5, horizon=None, tol=1e-12)
    assert res.value == pytest.approx(2.0) and res.per_step == pytest.approx(1.0)


def test_bad_inputs_raise(mdp_data):
    with pytest.raises(ValueError, match="gamma < 1"):
        fqe_tabular(mdp_data, pi_encoded, gamma=1.0, horizon=None)
    with pytest.raises(ValueError, match="horizon"):
        fqe_tabular(mdp_data, pi_encoded, horizon="episode")
    shuffled = SimpleNamespace(**{k: v[::-1] for k, v in vars(mdp_data).items()})
    with pytest.raises(ValueError, match="steps must increase"):
        fqe_tabular(shuffled, pi_encoded)
    with pytest.raises(ValueError, match="integer levels"):
        fqe_tabular(mdp_data, lambda s, last: np.zeros((len(s), 2)))
    with pytest.raises(ValueError, match="finite horizon"):
        wis(mdp_data, pi_encoded, np.full((len(mdp_data.reward), J), 0.25), horizon=None)


# ------------------------------------------------------------------------ WIS


def test_effective_sample_size():
    assert effective_sample_size(np.full(7, 3.2)) == pytest.approx(7.0)
    assert effective_sample_size(np.array([0.0, 5.0, 0.0])) == 1.0
    assert effective_sample_size(np.zeros(4)) == 0.0
    # (1 + 1 + 2)^2 / (1 + 1 + 4) = 16 / 6
    assert effective_sample_size(np.array([1.0, 1.0, 2.0])) == pytest.approx(16 / 6)


def cases_of_lengths(lengths: list[int], seed: int = 0) -> SimpleNamespace:
    """Cases of the given lengths logged by the deterministic 'repeat state parity' rule."""
    rng = np.random.default_rng(seed)
    n = sum(lengths)
    caseid = np.repeat(np.arange(len(lengths)), lengths)
    step = np.concatenate([np.arange(k) for k in lengths])
    state = rng.integers(0, 2, (n, 1)).astype(np.float32)
    actions = np.hstack([state.astype(np.int64), 1 - state.astype(np.int64)])
    return SimpleNamespace(
        state=state, actions=actions, last_actions=np.zeros_like(actions),
        reward=rng.random(n), next_state=state, terminated=np.zeros(n, bool),
        truncated=np.r_[caseid[1:] != caseid[:-1], True], caseid=caseid, step=step)


def logged_rule(state, last):
    s = state[:, 0].astype(np.int64)
    return np.stack([s, 1 - s], axis=1)


def test_wis_on_policy_is_the_logged_mean():
    """pi = the logging rule, mu = 1/4 everywhere: every weight is 4^(t+1) for every case,
    so ESS = n at every step, and WIS is the plain mean over cases of CR (value) and of
    CR / T (per step), cases of different lengths included."""
    data = cases_of_lengths([3, 5, 8, 2, 6])
    res = wis(data, logged_rule, np.full((len(data.reward), J), 0.25))
    cr = np.bincount(data.caseid, weights=data.reward)
    t = np.bincount(data.caseid)
    assert res.value == pytest.approx(cr.mean())
    assert res.per_step == pytest.approx((cr / t).mean())
    assert res.n_followed == 5
    np.testing.assert_allclose(res.ess_by_step, [5, 5, 4, 3, 3, 2, 1, 1])
    assert res.ess == pytest.approx(1.0)  # step 7: only the case of 8 steps is recorded
    assert res.horizon == 8 and res.policy_match == 1.0


def test_wis_never_matching_is_nan_with_zero_ess():
    data = cases_of_lengths([3, 4])

    def opposite(state, last):
        return 1 - logged_rule(state, last)

    res = wis(data, opposite, np.full((len(data.reward), J), 0.25), n_resamples=200, rng=0)
    assert math.isnan(res.value) and math.isnan(res.per_step)
    assert res.ess == 0.0 and res.n_followed == 0
    assert math.isnan(res.lo) and res.policy_match == 0.0


def bandit(n: int, seed: int) -> tuple[SimpleNamespace, np.ndarray, float]:
    """Contextual bandit: context x in {0, 1} (the state), joint arms 0-3, logging
    probabilities mu[x] and arm means m[x]; rewards N(m, 0.3). The target takes arm 3 in
    context 0 and arm 1 in context 1: true value 0.5 * 0.7 + 0.5 * 0.4 = 0.55 under the
    uniform context distribution."""
    mu = np.array([[0.4, 0.3, 0.2, 0.1], [0.1, 0.2, 0.3, 0.4]])
    m = np.array([[0.2, 0.5, 0.3, 0.7], [0.6, 0.4, 0.1, 0.9]])
    rng = np.random.default_rng(seed)
    x = rng.integers(0, 2, n)
    j = (rng.random(n)[:, None] > mu[x].cumsum(axis=1)).sum(axis=1)
    actions = np.stack([j // 2, j % 2], axis=1)
    data = SimpleNamespace(
        state=x[:, None].astype(np.float32), actions=actions,
        last_actions=np.zeros_like(actions), reward=m[x, j] + rng.normal(0, 0.3, n),
        next_state=x[:, None].astype(np.float32), terminated=np.ones(n, bool),
        truncated=np.ones(n, bool), caseid=np.arange(n), step=np.zeros(n, np.int64))
    return data, mu[x], 0.55


def bandit_target(state, last):
    x = state[:, 0].astype(np.int64)
    return np.stack([1 - x, np.ones_like(x)], axis=1)  # joint 3 in context 0, 1 in context 1


@pytest.mark.parametrize("fitted", [False, True])
def test_wis_bandit_within_its_ci(fitted):
    """4000 logged rounds; with the true mu and with a fitted BehaviourModel, the 95 % case
    bootstrap interval contains 0.55. One step: per step = value; the target's arms are
    logged 1 in 10 (x=0) and 1 in 5 (x=1), about 600 matched rounds."""
    data, mu_true, truth = bandit(4000, seed=3)
    if fitted:
        model = BehaviourModel(2).fit(data.state, data.last_actions, data.actions)
        proba = model.predict_proba(data.state, data.last_actions)
        np.testing.assert_allclose(proba, mu_true, atol=0.03)
        assert model.log_loss(data.state, data.last_actions, data.actions) < math.log(4)
    else:
        proba = mu_true
    res = wis(data, bandit_target, proba, n_resamples=2000, rng=0)
    assert res.lo <= truth <= res.hi and res.hi - res.lo < 0.1
    assert res.per_step == pytest.approx(res.value) and res.n_undefined == 0
    assert 400 < res.ess < 700


def test_wis_tabular_mdp_within_its_ci():
    """3-step episodes of the MDP under uniform behaviour (mu = 1/4): a case follows pi for
    all 3 steps with probability 1/64, so about 60 of 4000; per-decision weighting keeps
    the earlier steps' 1000 and 250. The interval contains the exact 3-step value."""
    data = sample_mdp(4000, 3, seed=2)
    res = wis(data, pi_encoded, np.full((len(data.reward), J), 0.25), n_resamples=1000,
              rng=1)
    exact = exact_value(exact_q(R, P, 1.0, 3), initial_states(data))
    assert res.lo <= exact <= res.hi
    assert 30 < res.n_followed < 100 and res.ess == pytest.approx(res.n_followed)


def test_behaviour_model_floor_and_missing_classes():
    """Only joint levels 0 and 3 are logged: the other two get the floor, rows sum to 1."""
    state = np.linspace(0, 1, 40, dtype=np.float32)[:, None]
    actions = np.where(state > 0.5, 1, 0).astype(np.int64).repeat(2, axis=1)
    model = BehaviourModel(2, floor=0.01).fit(state, np.zeros_like(actions), actions)
    p = model.predict_proba(state, np.zeros_like(actions))
    assert p.shape == (40, 4)
    np.testing.assert_allclose(p.sum(axis=1), 1.0)
    assert p[:, 1].max() < 0.011 and p[:, 1].min() > 0.0095
    with pytest.raises(ValueError, match="floor"):
        BehaviourModel(2, floor=0.3).fit(state, np.zeros_like(actions), actions)


# ------------------------------------------------------------------------ adapter


def test_adapter_wraps_greedy_agents_and_runs_on_project_transitions(tiny_df, levels):
    """A GreedyAgentPolicy (untrained VDN) on tiny_df's transitions: the adapter returns the
    learner's own greedy actions; FQE gives a finite per-step value in [0, 1]; WIS with a
    fitted behaviour model either estimates or says NaN with ESS 0, never both."""
    import torch

    from vdmadrl.eval.policies import GreedyAgentPolicy, PolicyMeta
    from vdmadrl.marl.config import LearnerConfig
    from vdmadrl.marl.learner import Learner
    from vdmadrl.sim.spaces import fit_state_encoder, transitions_from_dataset

    tr = transitions_from_dataset(tiny_df, fit_state_encoder(tiny_df, split=None), levels)
    learner = Learner(n_agents=2, n_actions=levels.n_levels, state_dim=tr.state.shape[1],
                      config=LearnerConfig(mixer="vdn"), seed=0)
    pi = as_target_policy(GreedyAgentPolicy(learner, PolicyMeta("vdn/offline/seed0")),
                          batch_size=7)
    got = pi(tr.state, tr.last_actions)
    want = learner.greedy_actions(torch.from_numpy(tr.state),
                                  torch.from_numpy(tr.last_actions)).numpy()
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(as_target_policy(learner)(tr.state, tr.last_actions), want)
    with pytest.raises(TypeError):
        as_target_policy(3)
    res = fqe(tr, pi, n_trees=3, min_samples_leaf=5)
    assert np.isfinite(res.value) and 0.0 <= res.per_step <= 1.0
    assert res.n_iterations == int(res.horizons.max())
    model = ope.fit_behaviour_model(tr, levels.n_levels)
    w = wis(tr, pi, model.predict_proba(tr.state, tr.last_actions))
    assert (math.isnan(w.value)) == (w.ess == 0.0)


# ------------------------------------------------------------------------ continuous state


def _drift(s: np.ndarray, a: np.ndarray, rng: np.random.Generator):
    """s' = clip(s + 0.08 (a0 + a1 - 1) + N(0, 0.03), 0, 1); r = exp(-(s' - 0.5)^2 / 0.045),
    the shape of the paper's BIS reward with the target at 0.5."""
    s2 = np.clip(s + 0.08 * (a[:, 0] + a[:, 1] - 1) + rng.normal(0, 0.03, len(s)), 0, 1)
    return s2, np.exp(-((s2 - 0.5) ** 2) / (2 * 0.15**2))


def _toward_middle(state, last):
    """Both agents push toward 0.5; near it agent 1 repeats its previous level."""
    s = state[:, 0]
    up = (s < 0.5).astype(np.int64)
    return np.stack([up, np.where(np.abs(s - 0.5) < 0.05, last[:, 1], up)], axis=1)


def test_fqe_trees_continuous_state_against_monte_carlo():
    """500 logged episodes of 20 steps from s ~ U(0, 1), each action replaced by a uniform
    one with probability 0.5 (logged mean CR about 15); the target's true value, by 200
    Monte Carlo rollouts from each logged initial state, is about 18.1. Tree FQE with the
    default leaves lands within 3 % (measured: -0.1 %); the logged CR is over 10 % off."""
    rng = np.random.default_rng(0)
    n, horizon = 500, 20
    s = rng.uniform(0, 1, n)
    s0, last, rows = s.copy(), np.zeros((n, 2), np.int64), []
    for t in range(horizon):
        a = _toward_middle(s[:, None], last)
        flip = rng.random(n) < 0.5
        a[flip] = rng.integers(0, 2, (int(flip.sum()), 2))
        s2, r = _drift(s, a, rng)
        rows.append((s, a, last, r, s2, np.arange(n), np.full(n, t)))
        s, last = s2, a
    cat = [np.concatenate(x) for x in zip(*rows, strict=True)]
    order = np.lexsort((cat[6], cat[5]))
    st, a, la, r, s2, case, step = (c[order] for c in cat)
    data = SimpleNamespace(
        state=st[:, None].astype(np.float32), actions=a, last_actions=la, reward=r,
        next_state=s2[:, None].astype(np.float32), terminated=np.zeros(len(r), bool),
        truncated=step == horizon - 1, caseid=case, step=step)
    s, last, total = np.repeat(s0, 200), np.zeros((200 * n, 2), np.int64), 0.0
    for _ in range(horizon):
        act = _toward_middle(s[:, None], last)
        s, rew = _drift(s, act, rng)
        total, last = total + rew.mean(), act
    res = fqe(data, _toward_middle)
    assert res.value == pytest.approx(total, rel=0.03)
    assert abs(r.sum() / n - total) / total > 0.1
    assert res.support > 0.99
    # with the joint action (1, 1) never logged, a policy that always takes it is unsupported
    seen = ~np.all(data.actions == 1, axis=1)
    sub = SimpleNamespace(**{k: v[seen] for k, v in vars(data).items()})
    both_up = fqe(sub, lambda state, last: np.ones_like(last), horizon=5)
    assert both_up.support == 0.0 and both_up.init_support == 0.0


def test_fqe_with_a_grown_partition_is_fqe(mdp_data):
    """One partition for several policies gives what fqe grows itself, and refuses other data."""
    part = ope.fit_tree_partition(mdp_data, n_trees=4, min_samples_leaf=3, random_state=2)
    for pi in (pi_encoded, lambda state, last: np.zeros_like(last)):
        a = fqe(mdp_data, pi, n_trees=4, min_samples_leaf=3, random_state=2)
        b = fqe(mdp_data, pi, partition=part)
        np.testing.assert_array_equal(a.values, b.values)
        assert (a.support, a.init_support, a.method) == (b.support, b.init_support, b.method)
    fewer = SimpleNamespace(**{k: v[:-10] if isinstance(v, np.ndarray) and len(v) == len(
        mdp_data.reward) else v for k, v in vars(mdp_data).items()})
    with pytest.raises(ValueError, match="other transitions"):
        fqe(fewer, pi_encoded, partition=part)



def _direct_averager(train, nxt, init, reward, not_done, gamma, horizons, n_cells):
    """The averager from its definition, one cell and one point at a time: ``mu_l`` = mean
    of the targets ``r + gamma * not_done * Q(s', pi(s'))`` of the training points in cell
    l (NaN for a cell without any), ``Q(x) = (1/M) sum_m mu[cell_m(x)]``; a case's value is
    Q at its first point after its H backups (or at convergence for H = inf)."""
    m = train.shape[1]
    mu, q = np.zeros(n_cells), np.zeros(len(reward))
    values = np.full(len(horizons), np.nan)
    for h in range(1, 5001):
        y = [reward[i] + (gamma * q[i] if not_done[i] else 0.0) for i in range(len(reward))]
        mu_new = np.array([np.mean([y[i] for i in range(len(y)) if c in train[i]])
                           if (train == c).any() else np.nan for c in range(n_cells)])
        q = np.array([sum(mu_new[c] for c in row) / m for row in nxt])
        at_init = np.array([sum(mu_new[c] for c in row) / m for row in init])
        values[horizons == h] = at_init[horizons == h]
        if np.isinf(horizons).all() and np.nanmax(np.abs(mu_new - mu)) < 1e-13:
            return at_init
        mu = mu_new
    return values


@pytest.mark.parametrize("horizon", ["finite", "infinite"])
def test_averager_kernel_equals_the_definition(horizon):
    """``_averager_fqe`` (the numba backups) against the averager computed from its
    definition, on random cells: 40 training points in 3 partitions of 6 cells each (ids
    numbered partition by partition), a quarter of the transitions terminal, cell 17
    holding no training point. Finite horizons of 1-4 backups: cell 17 is the next cell of
    one terminal point (no effect: its target is the reward) and of one other point, whose
    NaN reaches only the cases whose backups pass through it. Infinite horizon (gamma 0.8):
    only the terminal point queries cell 17. Each value equals the direct one to rounding,
    and the same values are NaN."""
    from vdmadrl.eval.ope.fitted_q import _averager_fqe

    rng = np.random.default_rng(4)
    n, m, per = 40, 3, 6
    train = rng.integers(0, per - 1, (n, m)) + per * np.arange(m)  # never the last cell
    train[:, :2] = rng.integers(0, per, (n, 2)) + per * np.arange(2)
    nxt = rng.integers(0, per - 1, (n, m)) + per * np.arange(m)
    init = rng.integers(0, per - 1, (8, m)) + per * np.arange(m)
    reward = rng.normal(size=n)
    not_done = (rng.random(n) > 0.25).astype(float)
    terminal = int(np.flatnonzero(not_done == 0)[0])
    nxt[terminal, 2] = 17
    if horizon == "finite":
        nxt[int(np.flatnonzero(not_done > 0)[0]), 2] = 17
        gamma, horizons = 1.0, rng.integers(1, 5, 8).astype(float)
    else:
        gamma, horizons = 0.8, np.full(8, np.inf)
    got, n_iter, converged = _averager_fqe(train, nxt, init, reward, not_done, gamma,
                                           horizons, 5000, 1e-12)
    want = _direct_averager(train, nxt, init, reward, not_done, gamma, horizons, m * per)
    assert converged and n_iter == (horizons.max() if horizon == "finite" else n_iter) >= 1
    np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10)
    assert not np.isnan(want).all()
    if horizon == "finite":
        assert np.isnan(want).any()
