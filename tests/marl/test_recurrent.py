"""Recurrent (GRU) agents and sequence replay: shapes, the chunk layout, burn-in, hidden-state
resets, the online and offline loops and save/load."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vdmadrl.marl.config import LearnerConfig, OnlineConfig
from vdmadrl.marl.games import ToyBatchedEnv, two_step_batch
from vdmadrl.marl.learner import Learner
from vdmadrl.marl.online import OnlineGenerators, rollout_round, train_online
from vdmadrl.marl.recurrent import (
    GroupedGRUCell,
    RecurrentAgentQNetworks,
    RecurrentLearner,
    load_learner,
    make_learner,
    offline_dataset,
    replay_buffer,
)
from vdmadrl.marl.sequences import (
    SequenceBatch,
    SequenceBuffer,
    SequenceSet,
    chunk_layout,
    episode_starts,
)

N, S, K, H = 2, 3, 3, 8


def gru_learner(mixer: str = "qmix", seed: int = 0, **kw) -> RecurrentLearner:
    kw.setdefault("rnn_hidden", H)
    return RecurrentLearner(n_agents=N, n_actions=K, state_dim=S,
                            config=LearnerConfig(mixer=mixer, agent="gru", **kw), seed=seed)


def toy_sequences(n_cases: int = 3, *, sequence_length: int = 4, burn_in: int = 1,
                  seed: int = 0) -> tuple[SequenceSet, dict[str, np.ndarray]]:
    """Random transitions of ``n_cases`` cases of 5, 6, 7 steps, chained as real episodes
    (next_state[t] = state[t + 1], last_actions[t + 1] = actions[t])."""
    rng = np.random.default_rng(seed)
    cols: dict[str, list] = {k: [] for k in ("state", "actions", "last_actions", "reward",
                                             "next_state", "terminated", "truncated", "caseid",
                                             "step")}
    for c in range(n_cases):
        t = 5 + c
        states = rng.standard_normal((t + 1, S)).astype(np.float32)
        actions = rng.integers(0, K, (t, N))
        last = np.vstack([np.zeros((1, N), np.int64), actions[:-1]])
        for k, v in (("state", states[:-1]), ("actions", actions), ("last_actions", last),
                     ("reward", rng.standard_normal(t).astype(np.float32)),
                     ("next_state", states[1:]), ("terminated", np.zeros(t, bool)),
                     ("truncated", np.arange(t) == t - 1), ("caseid", np.full(t, 10 + c)),
                     ("step", np.arange(t))):
            cols[k].append(v)
    arrays = {k: np.concatenate(v) for k, v in cols.items()}
    return SequenceSet.from_transitions(arrays, sequence_length=sequence_length,
                                        burn_in=burn_in), arrays


# ------------------------------------------------------------------ config
def test_config_fields_are_validated_and_default_to_the_paper():
    cfg = LearnerConfig()
    assert cfg.agent == "mlp" and cfg.burn_in < cfg.sequence_length
    for kw, field in (({"agent": "lstm"}, "agent"), ({"rnn_hidden": 0}, "rnn_hidden"),
                      ({"sequence_length": 0}, "sequence_length"), ({"burn_in": -1}, "burn_in"),
                      ({"sequence_length": 4, "burn_in": 4}, "burn_in")):
        with pytest.raises(ValueError, match=field):
            LearnerConfig(**kw)
    with pytest.raises(ValueError, match="make_learner"):
        Learner(n_agents=N, n_actions=K, state_dim=S, config=LearnerConfig(agent="gru"))
    with pytest.raises(ValueError, match="agent='gru'"):
        RecurrentLearner(n_agents=N, n_actions=K, state_dim=S, config=LearnerConfig())
    assert type(make_learner(n_agents=N, n_actions=K, state_dim=S, config=LearnerConfig())) is Learner
    assert isinstance(make_learner(n_agents=N, n_actions=K, state_dim=S,
                                   config=LearnerConfig(agent="gru")), RecurrentLearner)


# ------------------------------------------------------------------ network
def test_grouped_gru_cell_is_torch_gru_cell():
    """Same equations as torch.nn.GRUCell: with its weights copied (gates r, z, n in the
    same order) the outputs agree."""
    torch.manual_seed(0)
    ref = torch.nn.GRUCell(5, 4)
    cell = GroupedGRUCell(1, 5, 4)
    with torch.no_grad():
        cell.ih.weight.copy_(ref.weight_ih.T.unsqueeze(0))
        cell.ih.bias.copy_(ref.bias_ih.view(1, 1, -1))
        cell.hh.weight.copy_(ref.weight_hh.T.unsqueeze(0))
        cell.hh.bias.copy_(ref.bias_hh.view(1, 1, -1))
    x, h = torch.randn(6, 5), torch.randn(6, 4)
    torch.testing.assert_close(cell(x.unsqueeze(0), h.unsqueeze(0))[0], ref(x, h))
    assert all(p.abs().max() <= 0.5 for p in GroupedGRUCell(2, 5, 4).parameters())  # 1/sqrt(4)


@pytest.mark.parametrize("share", [False, True])
def test_agent_shapes_unroll_and_memory(share):
    torch.manual_seed(0)
    net = RecurrentAgentQNetworks(N, S, K, hidden=H, share_params=share)
    b, n_steps = 5, 6
    state, last = torch.randn(b, n_steps, S), torch.randint(-1, K, (b, n_steps, N))
    q, hs = net.unroll(state, last)
    assert q.shape == (b, n_steps, N, K) and hs.shape == (b, n_steps, N, H)
    h = net.initial_hidden(b)
    assert h.shape == (b, N, H) and not h.any()
    for t in range(n_steps):                              # unroll == step by step from zeros
        qt, h = net(state[:, t], last[:, t], h)
        torch.testing.assert_close(qt, q[:, t])
        torch.testing.assert_close(h, hs[:, t])
    # memory: the same input at step 1 gives other Q values after another step 0
    state2 = state.clone()
    state2[:, 0] += 1.0
    q2, _ = net.unroll(state2, last)
    assert not torch.allclose(q2[:, 1], q[:, 1])
    # each agent's own last action: changing agent 1's only changes agent 1's Q (and memory)
    last3 = last.clone()
    last3[:, 0, 1] = (last3[:, 0, 1] + 1) % K
    q3, _ = net.unroll(state, last3)
    torch.testing.assert_close(q3[..., 0, :], q[..., 0, :])
    assert not torch.allclose(q3[:, :, 1], q[:, :, 1])
    with pytest.raises(ValueError, match="hidden must be"):
        net(state[:, 0], last[:, 0], torch.zeros(b, N, H + 1))
    with pytest.raises(ValueError, match="last_actions must be"):
        net(state[:, 0], last[:, 0, :1], net.initial_hidden(b))


# ------------------------------------------------------------------ chunks
def test_chunk_layout_trains_every_step_exactly_once():
    """Chunk k starts at k (L - b); chunk 0 trains [0, L), chunk k >= 1 trains
    [k (L - b) + b, (k + 1)(L - b) + b), so the trained parts tile [0, T)."""
    ep, start, burn = chunk_layout(np.array([10, 2, 4]), 4, 1)
    assert ep.tolist() == [0, 0, 0, 1, 2]
    assert start.tolist() == [0, 3, 6, 0, 0] and burn.tolist() == [0, 1, 1, 0, 0]
    for t_len in range(1, 30):
        for seq_len in (1, 2, 5, 8):
            for b in range(seq_len):
                _, start, burn = chunk_layout(np.array([t_len]), seq_len, b)
                trained = np.concatenate([np.arange(s + w, min(s + seq_len, t_len))
                                          for s, w in zip(start, burn, strict=True)])
                assert trained.tolist() == list(range(t_len)), (t_len, seq_len, b)
    with pytest.raises(ValueError, match="burn_in"):
        chunk_layout(np.array([5]), 3, 3)


def test_episode_starts_from_caseid_step_and_segment_ends():
    caseid = np.array([1, 1, 1, 1, 2, 2, 3])
    step = np.array([0, 1, 2, 5, 0, 1, 4])          # a gap 2 -> 5 in case 1
    trunc = np.array([0, 1, 0, 0, 0, 1, 1], bool)    # case 1's first segment ends at step 1
    got = episode_starts(caseid, step, np.zeros(7, bool), trunc)
    assert got.tolist() == [True, False, True, True, True, False, True]
    with pytest.raises(ValueError, match="contiguous"):
        episode_starts(np.array([1, 2, 1]), np.arange(3), np.zeros(3, bool), np.zeros(3, bool))
    with pytest.raises(ValueError, match="increase"):
        episode_starts(np.array([1, 1]), np.array([1, 0]), np.zeros(2, bool), np.zeros(2, bool))


def test_sequence_set_chunks_stay_inside_episodes():
    ss, arrays = toy_sequences(sequence_length=4, burn_in=1)
    assert ss.episode_lengths.tolist() == [5, 6, 7]
    # chunks per episode: T=5 -> starts 0, 3; T=6 -> 0, 3; T=7 -> 0, 3 (train 4-6)
    assert ss.n_chunks == 6
    batch = ss.chunks()
    assert batch.state.shape == (6, 4, S) and batch.burn_in.tolist() == [0, 1] * 3
    # chunk 1 of episode 0: steps 3, 4 then two padding steps (masked)
    torch.testing.assert_close(batch.state[1, :2], torch.from_numpy(arrays["state"][3:5]))
    assert batch.filled[1].tolist() == [True, True, False, False]
    assert batch.mask[1].tolist() == [0.0, 1.0, 0.0, 0.0]
    assert batch.mask[0].tolist() == [1.0] * 4     # an episode's first chunk has no burn-in
    # every chunk comes from one case: the chunks of episode 1 start at its rows
    torch.testing.assert_close(batch.state[2, 0], torch.from_numpy(arrays["state"][5]))
    with pytest.raises(ValueError, match="caseid"):
        SequenceSet.from_transitions({k: v for k, v in arrays.items() if k != "caseid"},
                                     sequence_length=4, burn_in=1)


# ------------------------------------------------------------------ burn-in
def test_burn_in_steps_give_no_gradient_and_no_loss():
    """Derivation: L = sum_t m_t l_t / sum_t m_t with m_t = 0 for t < b. The trained steps
    depend on the burn-in inputs only through h_b, which is detached, and the mixer and TD
    terms of a step t < b are multiplied by m_t = 0; so dL/dx_t = 0 exactly for t < b. The
    value of L still depends on x_{<b} (they warm h_b up), and not at all on the rewards,
    actions and next states of the burn-in steps (only ever used inside masked terms)."""
    lr = gru_learner("qmix", cql_alpha=0.5)
    ss, _ = toy_sequences(sequence_length=5, burn_in=2)
    batch = ss.chunks(np.array([2, 4]))   # chunk 1 (steps 3-7) of the 6- and 7-step episodes
    assert batch.burn_in.tolist() == [2, 2]

    def loss_of(b: SequenceBatch, **changes) -> tuple[torch.Tensor, torch.Tensor]:
        fields = {k: getattr(b, k) for k in b.__dataclass_fields__}
        fields.update(changes)
        state = fields["state"].clone().requires_grad_(True)
        fields["state"] = state
        loss, _ = lr.loss(SequenceBatch(**fields))
        (g,) = torch.autograd.grad(loss, state)
        return loss.detach(), g

    loss, g = loss_of(batch)
    assert (g[:, :2] == 0).all()
    assert (g[:, 2:][batch.filled[:, 2:]].abs().sum(dim=-1) > 0).all()
    # perturb what the burn-in steps carry besides their state: the loss does not move
    r2, a2, s2 = batch.reward.clone(), batch.actions.clone(), batch.next_state.clone()
    r2[:, :2] += 10.0
    a2[:, :2] = (a2[:, :2] + 1) % K
    s2[:, :2] += 3.0
    torch.testing.assert_close(loss_of(batch, reward=r2, actions=a2, next_state=s2)[0], loss)
    # ... but their state warms the hidden state up
    st = batch.state.clone()
    st[:, :2] += 1.0
    assert not torch.isclose(loss_of(batch, state=st)[0], loss)
    # without burn-in the same steps do get a gradient
    _, g0 = loss_of(batch, burn_in=torch.zeros(2, dtype=torch.int64))
    assert (g0[:, :2].abs().sum(dim=-1) > 0).all()


def test_next_state_value_is_one_more_gru_step():
    """The agents' values at s_{t+1} are the GRU step on (s_{t+1}, u_t) from the state after
    t; in a chained episode that is the unroll's step t + 1, so a chunk's targets equal
    those of a longer unroll, also at its last step."""
    lr = gru_learner()
    ss, _ = toy_sequences(sequence_length=7, burn_in=0)
    full = ss.chunks(np.array([2]))                  # the 7-step episode in one chunk
    q, hs = lr.agents.unroll(full.state, full.last_actions)
    q_next = lr.agents(full.next_state[0, :-1], full.actions[0, :-1], hs[0, :-1])[0]
    torch.testing.assert_close(q_next, q[0, 1:])


# ------------------------------------------------------------------ online
def _round(lr, env, buffer, case_ids, seed=0):
    cfg = OnlineConfig(epsilon_start=0.0, epsilon_min=0.0)     # greedy: actions = argmax
    return rollout_round(env, lr, case_ids, np.ones(env.batch_size, bool), config=cfg,
                         first_episode=0, rng=np.random.default_rng(seed), env_seed=seed,
                         buffer=buffer)


def test_online_rollout_resets_and_carries_the_hidden_state():
    """Each round starts from a zero hidden state and carries it step to step: the inputs
    the rollout gave greedy_step are the unroll of each stored episode from zeros."""
    lr = gru_learner(sequence_length=8, burn_in=0)
    env = ToyBatchedEnv(3, min_len=6, span=1)          # three cases of 6 steps
    buffer = replay_buffer(lr.config, 100, env.state_dim, env.n_agents)
    seen: list[torch.Tensor] = []
    step = lr.greedy_step

    def recording_step(state, last, hidden):
        seen.append(hidden.clone())
        return step(state, last, hidden)

    lr.greedy_step = recording_step                    # type: ignore[method-assign]
    for r in range(2):
        seen.clear()
        _round(lr, env, buffer, np.arange(3), seed=r)
        assert not seen[0].any()                       # zero at the cases' start
        batch = buffer.chunks(np.arange(3 * r, 3 * r + 3))   # this round's episodes, slot order
        q, hs = lr.agents.unroll(batch.state, batch.last_actions)
        for t in range(1, 6):
            torch.testing.assert_close(seen[t], hs[:, t - 1])
        assert torch.equal(lr._masked(q[:, :6]).argmax(-1), batch.actions[:, :6])
    assert buffer.n_episodes == 6 and len(buffer) == 36 and buffer.open_episodes == 0


def test_sequence_buffer_stores_whole_episodes_and_evicts_the_oldest():
    buf = SequenceBuffer(10, 1, 2, sequence_length=3, burn_in=1)

    def step(episodes, t, end):
        m = len(episodes)
        buf.add(episode=np.array(episodes), state=np.full((m, 1), t, np.float32),
                actions=np.zeros((m, 2), np.int64), last_actions=np.zeros((m, 2), np.int64),
                reward=np.array(episodes, np.float32), next_state=np.zeros((m, 1), np.float32),
                terminated=np.zeros(m, bool), truncated=np.full(m, end))

    for t in range(4):                                 # episodes 0 and 1, 4 steps each
        step([0, 1], t, t == 3)
    assert len(buf) == 8 and buf.n_episodes == 2
    for t in range(3):                                 # episode 2 (3 steps) evicts episode 0
        step([2], t, t == 2)
    assert len(buf) == 7 and buf.n_episodes == 2
    batch = buf.chunks()
    assert set(batch.reward[:, 0].tolist()) == {1.0, 2.0}
    # episode 1 (4 steps): chunks at 0 and 2; episode 2 (3 steps): one chunk
    assert batch.burn_in.tolist() == [0, 1, 0]
    assert batch.state[2, :, 0].tolist() == [0.0, 1.0, 2.0]   # episode 2 wrapped the ring
    step([3], 0, False)
    with pytest.raises(ValueError, match="open"):
        buf.state_dict()
    small = SequenceBuffer(2, 1, 2, sequence_length=3, burn_in=1)
    with pytest.raises(ValueError, match="does not fit"):
        for t in range(3):
            small.add(episode=np.array([0]), state=np.zeros((1, 1)),
                      actions=np.zeros((1, 2), np.int64), last_actions=np.zeros((1, 2), np.int64),
                      reward=np.zeros(1), next_state=np.zeros((1, 1)),
                      terminated=np.zeros(1, bool), truncated=np.array([t == 2]))


def test_sequence_buffer_state_dict_round_trip():
    lr = gru_learner(sequence_length=4, burn_in=1)
    env = ToyBatchedEnv(2, min_len=4, span=3)
    buf = replay_buffer(lr.config, 30, env.state_dim, env.n_agents)
    for r in range(4):
        _round(lr, env, buf, np.array([2 * r, 2 * r + 1]), seed=r)
    copy = SequenceBuffer(30, env.state_dim, env.n_agents, sequence_length=4, burn_in=1)
    copy.load_state_dict(buf.state_dict())
    assert len(copy) == len(buf) and copy.n_chunks == buf.n_chunks
    a, b = buf.sample(16, np.random.default_rng(1)), copy.sample(16, np.random.default_rng(1))
    for k in a.__dataclass_fields__:
        assert torch.equal(getattr(a, k), getattr(b, k)), k
    with pytest.raises(ValueError, match="burn_in"):
        SequenceBuffer(30, env.state_dim, env.n_agents, sequence_length=4,
                       burn_in=2).load_state_dict(buf.state_dict())


def test_online_training_with_gru_runs_and_rejects_a_transition_buffer():
    from vdmadrl.marl.buffer import ReplayBuffer

    lr = gru_learner("qmix", sequence_length=4, burn_in=1)
    env = ToyBatchedEnv(2)
    cfg = OnlineConfig(n_epochs=1, batch_size=4, updates_per_case=2, learning_starts=8)
    seen = []
    state = train_online(env, lr, np.arange(4), cfg, generators=OnlineGenerators.from_seed(0),
                         on_update=seen.append)
    assert state.episodes == 4 and lr.n_updates == len(seen) > 0
    assert all(np.isfinite(r["loss"]) for r in seen)
    with pytest.raises(ValueError, match="SequenceBuffer"):
        train_online(env, lr, np.arange(2), cfg, generators=OnlineGenerators.from_seed(0),
                     buffer=ReplayBuffer(100, 3, 2))


# ------------------------------------------------------------------ learner
def test_update_validates_and_matches_on_one_step_episodes():
    """A one-step episode from a zero hidden state: the loss is the same function of the
    batch whether it comes as (B, 1) chunks or is rebuilt from the transitions."""
    lr = gru_learner("vdn")
    with pytest.raises(ValueError, match="SequenceBatch"):
        lr.update(two_step_batch())
    batch = SequenceBatch.from_steps(two_step_batch(), 2)
    assert batch.state.shape == (16, 2, 3) and batch.mask.sum() == 32
    lr2 = RecurrentLearner(n_agents=2, n_actions=2, state_dim=3,
                           config=LearnerConfig(mixer="vdn", agent="gru", rnn_hidden=H))
    out = lr2.update(batch)
    assert list(out)[:6] == ["loss", "td_loss", "q_tot_mean", "target_mean", "td_abs_mean",
                             "grad_norm"]
    with pytest.raises(ValueError, match="whole episodes"):
        SequenceBatch.from_steps(two_step_batch(), 3)


def test_save_load_round_trip_and_clear_errors(tmp_path):
    lr = gru_learner("qplex", seed=2)
    ss, _ = toy_sequences()
    lr.update(ss.sample(4, np.random.default_rng(0)))
    lr.save(tmp_path / "m.pt")
    back = load_learner(tmp_path / "m.pt")
    assert isinstance(back, RecurrentLearner) and back.n_updates == 1
    for p, q in zip(lr.params, back.params, strict=True):
        assert torch.equal(p, q)
    s, la = torch.randn(3, S), torch.zeros(3, N, dtype=torch.int64)
    torch.testing.assert_close(back.joint_q_values(s, la), lr.joint_q_values(s, la))
    assert RecurrentLearner.load(tmp_path / "m.pt").config == lr.config
    with pytest.raises(ValueError, match="feed-forward"):
        Learner.load(tmp_path / "m.pt")
    other = gru_learner("qplex", rnn_hidden=H + 1)
    with pytest.raises(ValueError, match="rnn_hidden"):
        other.load_state_dict(lr.state_dict())
    mlp = Learner(n_agents=N, n_actions=K, state_dim=S, config=LearnerConfig(mixer="vdn"))
    mlp.save(tmp_path / "mlp.pt")
    assert type(load_learner(tmp_path / "mlp.pt")) is Learner
    with pytest.raises(ValueError, match="not a RecurrentLearner"):
        RecurrentLearner.load(tmp_path / "mlp.pt")


def test_offline_dataset_follows_the_agent_type():
    _, arrays = toy_sequences()
    from vdmadrl.marl.buffer import TransitionSet

    assert isinstance(offline_dataset(arrays, LearnerConfig()), TransitionSet)
    ss = offline_dataset(arrays, LearnerConfig(agent="gru", sequence_length=4, burn_in=2))
    assert isinstance(ss, SequenceSet) and (ss.sequence_length, ss.burn_in) == (4, 2)
