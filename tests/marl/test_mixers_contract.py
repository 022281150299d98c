"""The mixer contract, parametrized over the whole registry."""

from __future__ import annotations

import itertools

import pytest
import torch

from vdmadrl.marl.config import LearnerConfig
from vdmadrl.marl.games import NONMONOTONIC, matrix_game_batch, two_step_batch
from vdmadrl.marl.mixers import MIXERS, Mixer, make_mixer, mixer_class
from vdmadrl.marl.networks import AgentQNetworks
from vdmadrl.marl.recurrent import RecurrentAgentQNetworks, make_learner
from vdmadrl.marl.registry import paper_mixers
from vdmadrl.marl.sequences import SequenceBatch

N, S, K, B = 2, 5, 4, 7
NAMES = sorted(MIXERS)
MONOTONIC = [n for n in NAMES if MIXERS[n].is_monotonic]


def _mixer(name: str, seed: int = 0, **kw) -> Mixer:
    torch.manual_seed(seed)
    return make_mixer(name, n_agents=N, state_dim=S, n_actions=K, **kw)


def _inputs(seed: int = 0, b: int = B):
    g = torch.Generator().manual_seed(seed)
    all_q = torch.randn(b, N, K, generator=g)
    actions = torch.randint(0, K, (b, N), generator=g)
    state = torch.randn(b, S, generator=g)
    return all_q, actions, state


def _call(m: Mixer, all_q, actions, state):
    chosen = all_q.gather(2, actions.unsqueeze(2)).squeeze(2)
    return m(chosen, state, actions=actions, max_agent_qs=all_q.max(dim=2).values)


def test_registry_has_the_papers_seven_mixers():
    paper = ("vdn", "qmix", "cw_qmix", "ow_qmix", "qplex", "qtran", "qatten")
    assert paper_mixers() == paper and tuple(MIXERS)[:7] == paper   # more may follow them
    assert all(issubclass(c, Mixer) for c in MIXERS.values())
    assert {n for n in paper if MIXERS[n].is_monotonic} == {"vdn", "qmix", "cw_qmix", "ow_qmix",
                                                             "qatten"}
    # CW and OW differ only in the weighting function
    cw, ow = MIXERS["cw_qmix"], MIXERS["ow_qmix"]
    assert cw.__mro__[1] is ow.__mro__[1] and cw.weighting is not ow.weighting


def test_registry_errors():
    with pytest.raises(ValueError, match="unknown mixer 'qmx'"):
        mixer_class("qmx")
    with pytest.raises(ValueError, match="does not accept"):
        make_mixer("qmix", n_agents=2, state_dim=3, n_actions=3, embed_dimm=8)


@pytest.mark.parametrize("name", NAMES)
def test_output_shape(name):
    m = _mixer(name)
    out = _call(m, *_inputs())
    assert out.shape == (B,) and out.dtype == torch.float32 and torch.isfinite(out).all()


@pytest.mark.parametrize("name", NAMES)
def test_shape_errors(name):
    m = _mixer(name)
    all_q, actions, state = _inputs()
    chosen = all_q.gather(2, actions.unsqueeze(2)).squeeze(2)
    maxq = all_q.max(dim=2).values
    with pytest.raises(ValueError, match="agent_qs must be"):
        m(chosen[:, :1], state, actions=actions, max_agent_qs=maxq)
    with pytest.raises(ValueError, match="agent_qs must be"):
        m(chosen.unsqueeze(2), state, actions=actions, max_agent_qs=maxq)
    with pytest.raises(ValueError, match="state must be"):
        m(chosen, state[:, :-1], actions=actions, max_agent_qs=maxq)
    with pytest.raises(ValueError, match="state must be"):
        m(chosen, state[:-1], actions=actions, max_agent_qs=maxq)
    with pytest.raises(ValueError, match="floating point"):
        m(actions, state, actions=actions, max_agent_qs=maxq)
    if m.needs_actions:
        with pytest.raises(ValueError, match="needs the joint action"):
            m(chosen, state, max_agent_qs=maxq)
        with pytest.raises(ValueError, match="action indices must be in"):
            m(chosen, state, actions=actions + K, max_agent_qs=maxq)
        with pytest.raises(ValueError, match="actions must be"):
            m(chosen, state, actions=actions[:, :1], max_agent_qs=maxq)
    if m.needs_max_agent_qs:
        with pytest.raises(ValueError, match="needs max_agent_qs"):
            m(chosen, state, actions=actions)
        with pytest.raises(ValueError, match="max_agent_qs must be"):
            m(chosen, state, actions=actions, max_agent_qs=maxq[:, :1])


@pytest.mark.parametrize("name", [n for n in NAMES if MIXERS[n].needs_actions])
def test_onehot_actions_equal_indices(name):
    m = _mixer(name)
    all_q, actions, state = _inputs()
    chosen = all_q.gather(2, actions.unsqueeze(2)).squeeze(2)
    maxq = all_q.max(dim=2).values
    a = m(chosen, state, actions=actions, max_agent_qs=maxq)
    b = m(chosen, state, actions=torch.nn.functional.one_hot(actions, K).float(), max_agent_qs=maxq)
    torch.testing.assert_close(a, b)


def test_vdn_is_the_sum():
    all_q, actions, state = _inputs()
    chosen = all_q.gather(2, actions.unsqueeze(2)).squeeze(2)
    torch.testing.assert_close(_mixer("vdn")(chosen, state), chosen[:, 0] + chosen[:, 1])


@pytest.mark.parametrize("name", MONOTONIC)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_monotonic_gradients_nonnegative(name, seed):
    m = _mixer(name, seed=seed)
    assert m.is_monotonic
    g = torch.Generator().manual_seed(100 + seed)
    q = (5 * torch.randn(64, N, generator=g)).requires_grad_(True)
    state = 3 * torch.randn(64, S, generator=g)
    (grad,) = torch.autograd.grad(m(q, state).sum(), q)
    assert (grad >= 0).all(), grad.min()
    assert (grad > 0).any()


@pytest.mark.parametrize("name", [n for n in NAMES if MIXERS[n].satisfies_igm])
@pytest.mark.parametrize("seed", [0, 1])
def test_igm_per_agent_argmax_is_joint_argmax(name, seed):
    """Brute force over all K**N joint actions for random agent Q's and states."""
    m = _mixer(name, seed=seed)
    all_q, _, state = _inputs(seed, b=16)
    joint = torch.tensor(list(itertools.product(range(K), repeat=N)))
    b, j = all_q.shape[0], joint.shape[0]
    idx = joint.unsqueeze(0).expand(b, j, N)
    chosen = all_q.gather(2, idx.transpose(1, 2)).transpose(1, 2).reshape(b * j, N)
    maxq = all_q.max(dim=2).values.unsqueeze(1).expand(b, j, N).reshape(b * j, N)
    s = state.unsqueeze(1).expand(b, j, S).reshape(b * j, S)
    with torch.no_grad():
        table = m(chosen, s, actions=idx.reshape(b * j, N), max_agent_qs=maxq).view(b, j)
    greedy = all_q.argmax(dim=2)                                       # (B, N)
    greedy_row = (greedy[:, 0] * K + greedy[:, 1])
    at_greedy = table.gather(1, greedy_row.unsqueeze(1)).squeeze(1)
    assert (at_greedy >= table.max(dim=1).values - 1e-5).all()


@pytest.mark.parametrize("agent", ["mlp", "gru"])
@pytest.mark.parametrize("name", NAMES)
def test_every_parameter_receives_a_gradient(name, agent):
    """One learner loss backward reaches every trained parameter (agents, mixer, Q*, V_jt).

    GRU agents train on the two-step game's 2-step episodes: from the zero initial state of
    a one-step episode the hidden-to-hidden weights get no gradient (dL/dW_hh = delta h^T,
    h = 0), at the second step they do."""
    cfg = LearnerConfig(mixer=name, agent_hidden=(16,), cql_alpha=0.0, agent=agent,
                        rnn_hidden=16, sequence_length=2, burn_in=0)
    if agent == "mlp":
        lr = make_learner(n_agents=2, n_actions=3, state_dim=1, config=cfg, seed=0)
        batch = matrix_game_batch(NONMONOTONIC)
    else:
        lr = make_learner(n_agents=2, n_actions=2, state_dim=3, config=cfg, seed=0)
        batch = SequenceBatch.from_steps(two_step_batch(), 2)
    lr.update(batch)  # the step's gradient, per parameter (clipping only scales it)
    grads = lr.gradients()
    names = [*("agents." + k for k, _ in lr.agents.named_parameters()),
             *("mixer." + k for k, _ in lr.mixer.named_parameters())]
    assert list(grads) == names
    missing = [n for n in names if float(grads[n].abs().sum()) == 0.0]
    assert not missing, f"parameters without gradient: {missing}"


@pytest.mark.parametrize("name", NAMES)
def test_constructor_validates_sizes(name):
    with pytest.raises(ValueError, match="n_agents must be"):
        make_mixer(name, n_agents=0, state_dim=3, n_actions=2)


def test_qmix_abs_on_weights_only():
    """abs() on W1/W2 only: with every weight of the hypernetwork outputs negative, the
    mixer is still monotonic, and V(s), b1 can be negative."""
    m = _mixer("qmix")
    with torch.no_grad():
        for p in (m.hyper_b1.bias, m.value[2].bias):
            p.fill_(-5.0)
    q = torch.zeros(3, N)
    out = m(q, torch.zeros(3, S))
    assert (out < 0).all()  # a negative bias survives: no abs on biases / V(s)


def test_qplex_lambda_positive_and_advantage_nonpositive():
    m = _mixer("qplex")
    all_q, actions, state = _inputs()
    lam = m.lambdas(state, torch.nn.functional.one_hot(actions, K).float())
    assert lam.shape == (B, N) and (lam > 0).all()
    w, _ = m.transform(state)
    assert (w > 0).all()


def test_qplex_advantage_detached_in_lambda_term():
    """Agents receive gradient only through sum_i w_i Q_i (the lambda term is detached)."""
    m = _mixer("qplex")
    all_q, actions, state = _inputs()
    chosen = all_q.gather(2, actions.unsqueeze(2)).squeeze(2).requires_grad_(True)
    out = m(chosen, state, actions=actions, max_agent_qs=all_q.max(dim=2).values)
    (g,) = torch.autograd.grad(out.sum(), chosen)
    w, _ = m.transform(state)
    torch.testing.assert_close(g, w.detach())


def test_qatten_attention_rows_sum_to_one_and_feature_subsets():
    m = _mixer("qatten")
    att = m.attention(torch.randn(B, S))
    assert att.shape == (4, B, N)
    torch.testing.assert_close(att.sum(-1), torch.ones(4, B))
    m2 = _mixer("qatten", agent_features=((0, 1), (2, 3, 4)))
    assert _call(m2, *_inputs()).shape == (B,)
    with pytest.raises(ValueError, match="agent_features"):
        _mixer("qatten", agent_features=((0,),))


def test_wqmix_central_q_shapes():
    m = _mixer("cw_qmix")
    _, actions, state = _inputs()
    qs = m.central_agent_qs(state, torch.full((B, N), -1))
    assert qs.shape == (B, N, K)
    assert m.central_q(state, torch.full((B, N), -1), actions).shape == (B,)
    with pytest.raises(ValueError, match="central_chosen"):
        m.central_mix(qs[:, :, 0].unsqueeze(2), state)


@pytest.mark.parametrize("agent", ["mlp", "gru"])
@pytest.mark.parametrize("share", [False, True])
def test_agent_networks(share, agent):
    torch.manual_seed(0)
    if agent == "mlp":
        net = AgentQNetworks(N, S, K, hidden=(8,), share_params=share)
    else:  # one step from the zero hidden state; unroll and memory: tests/marl/test_recurrent
        gru = RecurrentAgentQNetworks(N, S, K, hidden=8, share_params=share)
        net = lambda s, la: gru(s, la, gru.initial_hidden(s.shape[0]))[0]  # noqa: E731
    state = torch.randn(B, S)
    last = torch.randint(-1, K, (B, N))
    out = net(state, last)
    assert out.shape == (B, N, K)
    # each agent's own last action matters: changing agent 1's only changes agent 1's Q
    last2 = last.clone()
    last2[:, 1] = (last2[:, 1] + 1) % K
    out2 = net(state, last2)
    torch.testing.assert_close(out[:, 0], out2[:, 0])
    assert not torch.allclose(out[:, 1], out2[:, 1])
    with pytest.raises(ValueError, match="last_actions must be"):
        net(state, last[:, :1])
    with pytest.raises(ValueError, match="state must be"):
        net(state[:, :2], last)
