"""Stacked training: R runs of one architecture in one model give each run's own numbers.

The reference of every test is the run alone (``Learner.update`` / ``train_online`` /
``run_training``) on the same data stream: the same seed, the same generators, the same
cases. The stacked step is ``vmap`` over the same loss, so the expected difference is float
rounding only: VDN and QPLEX are bit for bit equal, the mixers with a width-1 ``nn.Linear``
(QMIX's V(s), QTRAN's Q_jt, Qatten's c(s), WQMIX's Q*) round differently under ``vmap``
(batched ``bmm`` against ``addmm``) by ~1e-7 per step. A bug (a wrong run's batch, a shared
Adam state, a joint grad clip, a target copied on another run's count) shows at the first
update or the first target copy, far above the tolerance.
"""

from __future__ import annotations

import csv
import dataclasses
from functools import partial
from types import SimpleNamespace

import marlkit
import numpy as np
import pytest
import torch
from marlkit import random_batch

from vdmadrl.marl.buffer import TransitionBatch
from vdmadrl.marl.config import LearnerConfig, OfflineConfig, OnlineConfig, TrainConfig
from vdmadrl.marl.games import ToyBatchedEnv
from vdmadrl.marl.learner import Learner
from vdmadrl.marl.online import OnlineGenerators, train_online, train_online_stacked
from vdmadrl.marl.recurrent import make_stacked
from vdmadrl.marl.registry import mixer_keys
from vdmadrl.marl.train import run_training, run_training_stacked

RTOL, ATOL = 1e-4, 1e-5
SMALL = {"cw_qmix": {"central_embed_dim": 32, "central_agent_hidden": (16,)},
         "ow_qmix": {"central_embed_dim": 32, "central_agent_hidden": (16,)},
         "qplex": {"n_kernels": 2, "adv_hypernet_dim": 16}, "qmix": {"hypernet_dim": 16},
         "qtran": {"embed_dim": 16}, "qatten": {"n_heads": 2, "hypernet_dim": 16}}


class Interrupt(Exception):
    pass


# the learners here: the narrow mixers of SMALL, a hard target copy every 7 updates
small = partial(marlkit.small, widths=SMALL, target_update_interval=7)


def close(a: dict[str, float], b: dict[str, float]) -> bool:
    return a.keys() == b.keys() and all(
        np.isclose(a[k], b[k], rtol=RTOL, atol=ATOL) for k in a)


def read_csv(path):
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.mark.parametrize(("optimizer", "size"), [("adam", "small"), ("rmsprop", "small"),
                                                  ("adam", "default")])
@pytest.mark.parametrize("mixer", mixer_keys())
def test_one_run_is_torch_optim_to_the_bit(mixer, optimizer, size, clinician_set):
    """The core's step of one run is the plain step of torch: the same pure loss on the
    modules' own parameters, ``clip_grad_norm_`` and ``torch.optim.Adam`` / ``RMSprop``
    (foreach), a hard target copy every 7 steps. 40 updates of 16 transitions, grad clipping
    active (``grad_clip_norm`` 0.5): every parameter and every metric equal to the bit.

    ``size="default"`` is the climbing game's full batch with the mixers' default widths and
    shared agents (1 + 3 + 2 inputs, 32 wide): parameters whose sizes are not multiples of
    16 floats, which a row laid out without padding would start unaligned, where the kernels
    sum in another order (OW-QMIX's gradient norm then moved in its 8th digit at the 6th
    step on an AMD EPYC, and the climbing-game test failed at 300 steps)."""
    from vdmadrl.marl.games import CLIMBING, matrix_game_batch
    from vdmadrl.marl.learner import td_loss

    ts, _ = clinician_set
    dim = 3
    if size == "default":
        game, dim = matrix_game_batch(CLIMBING), 1
        ts = SimpleNamespace(sample=lambda n, g: game)
    cfg = (small(mixer, optimizer=optimizer, grad_clip_norm=0.5) if size == "small" else
           LearnerConfig(mixer=mixer, agent_hidden=(32,), share_agent_params=True, lr=1e-3,
                         target_update_interval=7))
    lr = Learner(n_agents=2, n_actions=3, state_dim=dim, config=cfg, seed=2)
    ref = Learner(n_agents=2, n_actions=3, state_dim=dim, config=cfg, seed=2)  # core never made
    params = [*ref.agents.parameters(), *ref.mixer.parameters()]
    opt = (torch.optim.Adam(params, lr=cfg.lr, eps=cfg.adam_eps, foreach=True)
           if optimizer == "adam" else
           torch.optim.RMSprop(params, lr=cfg.lr, alpha=cfg.rmsprop_alpha, eps=cfg.rmsprop_eps,
                               foreach=True))
    g1, g2 = np.random.default_rng(0), np.random.default_rng(0)
    clipped = 0
    for step in range(1, 41 if size == "small" else 61):
        batch = ts.sample(16, g1)
        loss, m = td_loss(ref.nets, batch, config=cfg, mixer_cls=ref.mixer_cls,
                          avail_actions=ref.avail_actions)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        norm = float(torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip_norm))
        opt.step()
        if step % cfg.target_update_interval == 0:
            ref.target_agents.load_state_dict(ref.agents.state_dict())
            ref.target_mixer.load_state_dict(ref.mixer.state_dict())
        got = lr.update(ts.sample(16, g2))
        assert got["loss"] == float(loss.detach()) and got["grad_norm"] == norm, step
        assert all(got[k] == float(v) for k, v in m.items()), step
        clipped += norm > cfg.grad_clip_norm
    assert clipped > 0  # the clip acts
    for a, b in zip([*params, *ref.target_agents.parameters(), *ref.target_mixer.parameters()],
                    [*lr.params, *lr.target_agents.parameters(), *lr.target_mixer.parameters()],
                    strict=True):
        assert torch.equal(a, b)


@pytest.mark.parametrize("mixer", mixer_keys())
def test_stacked_pair_matches_each_run_alone_offline(mixer, clinician_set):
    """200 updates (28 target copies, grad clipping active early) of two seeds stacked equal
    each seed's own Learner on its own minibatch stream."""
    ts, _ = clinician_set
    cfg = small(mixer)
    seeds = (3, 4)
    alone = [Learner(n_agents=2, n_actions=3, state_dim=3, config=cfg, seed=s) for s in seeds]
    stacked = make_stacked(n_agents=2, n_actions=3, state_dim=3, config=cfg, seeds=seeds)
    rngs_alone = [np.random.default_rng(s) for s in seeds]
    rngs_stacked = [np.random.default_rng(s) for s in seeds]
    clipped = 0
    for step in range(200):
        want = [lr.update(ts.sample(16, g)) for lr, g in zip(alone, rngs_alone, strict=True)]
        got = stacked.update([ts.sample(16, g) for g in rngs_stacked])
        for w, g in zip(want, got, strict=True):
            assert g is not None and close(w, g), (step, w, g)
        clipped += sum(w["grad_norm"] > cfg.grad_clip_norm for w in want)
    assert list(stacked.n_updates) == [200, 200]
    for r, lr in enumerate(alone):
        mine = stacked.learner(r)
        for p, q in zip(lr.params, mine.params, strict=True):
            torch.testing.assert_close(p, q, rtol=1e-3, atol=1e-4)
        for p, q in zip(lr.target_mixer.parameters(), mine.target_mixer.parameters(), strict=True):
            torch.testing.assert_close(p, q, rtol=1e-3, atol=1e-4)
    # the two runs really differ (their own seeds and data), so the check is not vacuous
    assert not torch.allclose(stacked.flat[0], stacked.flat[1])


def test_a_run_that_sits_out_keeps_its_own_optimizer_step():
    """Run 1 skips three steps: its parameters stay, and its next steps are its 1st, 2nd...
    Adam steps (bias correction of its own count), as alone."""
    cfg = small("qmix")
    rng = np.random.default_rng(0)

    def batch() -> TransitionBatch:
        return random_batch(rng, 8, truncated=None)

    stacked = make_stacked(n_agents=2, n_actions=3, state_dim=3, config=cfg, seeds=[0, 1])
    alone = [Learner(n_agents=2, n_actions=3, state_dim=3, config=cfg, seed=s) for s in (0, 1)]
    before = stacked.flat[1].detach().clone()
    for _ in range(3):
        b = batch()
        assert close(alone[0].update(b), stacked.update([b, None])[0])
    assert torch.equal(stacked.flat[1].detach(), before)
    for _ in range(10):
        b0, b1 = batch(), batch()
        got = stacked.update([b0, b1])
        assert close(alone[0].update(b0), got[0]) and close(alone[1].update(b1), got[1])
    assert list(stacked.n_updates) == [13, 10] and list(stacked.opt_steps) == [13, 10]
    with pytest.raises(ValueError, match="one batch"):
        stacked.update([batch()])


def _saved_and_fresh(cfg, tmp_path):
    """A stack of seeds 5, 6 after 4 updates on one batch (run 1 saved as ``m.pt``), a fresh
    stack of the same seeds, and the batch."""
    b = random_batch(1, 8, terminated=None, truncated=None)
    st = make_stacked(n_agents=2, n_actions=3, state_dim=3, config=cfg, seeds=[5, 6])
    for _ in range(4):
        st.update([b, b])
    st.learner(1).save(tmp_path / "m.pt")
    return st, make_stacked(n_agents=2, n_actions=3, state_dim=3, config=cfg, seeds=[5, 6]), b


def test_learner_round_trip_through_the_stack(tmp_path):
    """learner(r) / load_run(r) carry parameters, targets, Adam state and counters."""
    st, other, b = _saved_and_fresh(small("qtran"), tmp_path)
    other.load_run(1, Learner.load(tmp_path / "m.pt").state_dict())
    assert torch.equal(other.flat[1], st.flat[1]) and torch.equal(other.target_flat[1],
                                                                   st.target_flat[1])
    assert other.n_updates[1] == 4 and other.opt_steps[1] == 4
    assert close(st.update([None, b])[1], other.update([None, b])[1])
    with pytest.raises(ValueError, match="seed"):
        other.load_run(0, Learner.load(tmp_path / "m.pt").state_dict())


@pytest.mark.parametrize("mixer,last_action", [(m, True) for m in mixer_keys()] + [("qmix", False)])
def test_stacked_bcq_pair_matches_each_run_alone(mixer, last_action, clinician_set):
    """BCQ (tau = 0.8, so the support filters levels: bcq_support < 1; grad_clip_norm 1, so
    the behaviour model's clip acts) stacked: 60 updates of two seeds, run 1 sitting the
    first 5 out and every 4th batch masked, equal each seed's
    Learner in every metric (bcq_loss, bcq_support included), Q and behaviour parameters,
    the behaviour model's Adam state, and the filtered greedy actions; the stacked run
    round-trips through Learner.save / load_run."""
    ts, _ = clinician_set
    cfg = small(mixer, bcq_threshold=0.8, bcq_hidden=(16,), grad_clip_norm=1.0,
                bcq_last_action=last_action)
    seeds = (3, 4)
    alone = [Learner(n_agents=2, n_actions=3, state_dim=3, config=cfg, seed=s) for s in seeds]
    stacked = make_stacked(n_agents=2, n_actions=3, state_dim=3, config=cfg, seeds=seeds)
    rngs_alone = [np.random.default_rng(s) for s in seeds]
    rngs_stacked = [np.random.default_rng(s) for s in seeds]
    mask = torch.tensor([1.0, 0.0] * 8)

    def draw(g: np.random.Generator, step: int) -> TransitionBatch:
        b = ts.sample(16, g)
        return dataclasses.replace(b, mask=mask) if step % 4 == 0 else b

    support = []
    for step in range(60):
        on = [True, step >= 5]
        want = [lr.update(draw(g, step)) if o else None
                for lr, g, o in zip(alone, rngs_alone, on, strict=True)]
        got = stacked.update([draw(g, step) if o else None
                              for g, o in zip(rngs_stacked, on, strict=True)])
        for w, g in zip(want, got, strict=True):
            assert (w is None) == (g is None) and (w is None or close(w, g)), (step, w, g)
        support += [w["bcq_support"] for w in want if w is not None]
    assert min(support) < 0.9  # the filter is active
    assert list(stacked.n_updates) == [60, 55] and list(stacked.b_steps) == [60, 55]
    rng = np.random.default_rng(0)
    s = torch.from_numpy(rng.standard_normal((2, 32, 3)).astype(np.float32))
    la = torch.from_numpy(rng.integers(-1, 3, (2, 32, 2)))
    greedy = stacked.greedy_actions(s, la)
    for r, lr in enumerate(alone):
        mine = stacked.learner(r)
        for p, q in zip([*lr.params, *lr.behaviour.parameters()],
                        [*mine.params, *mine.behaviour.parameters()], strict=True):
            torch.testing.assert_close(p, q, rtol=1e-3, atol=1e-4)
        want_opt = lr.state_dict()["behaviour_optimizer"]["state"]
        got_opt = mine.state_dict()["behaviour_optimizer"]["state"]
        assert want_opt.keys() == got_opt.keys()
        for j in want_opt:
            assert float(want_opt[j]["step"]) == float(got_opt[j]["step"])
            torch.testing.assert_close(want_opt[j]["exp_avg_sq"], got_opt[j]["exp_avg_sq"],
                                       rtol=1e-3, atol=1e-6)
        assert torch.equal(greedy[r], lr.greedy_actions(s[r], la[r]))
    assert not torch.allclose(stacked.b_flat[0], stacked.b_flat[1])


def test_stacked_bcq_round_trip(tmp_path):
    """A stacked BCQ run saved as a Learner and loaded into another stack carries its
    behaviour model, its Adam state and step count; both continue alike."""
    st, other, b = _saved_and_fresh(small("qmix", bcq_threshold=0.3, bcq_hidden=(16,)), tmp_path)
    assert not torch.equal(other.b_flat[1], st.b_flat[1])
    other.load_run(1, Learner.load(tmp_path / "m.pt").state_dict())
    assert torch.equal(other.b_flat[1], st.b_flat[1]) and other.b_steps[1] == 4
    for k in ("exp_avg", "exp_avg_sq"):
        assert torch.equal(other._b_state[k][1], st._b_state[k][1])
    assert st.update([None, b])[1] == other.update([None, b])[1]
    plain = make_stacked(n_agents=2, n_actions=3, state_dim=3, config=small("qmix"),
                         seeds=[5, 6])
    with pytest.raises(ValueError, match="bcq_threshold"):
        plain.load_run(1, Learner.load(tmp_path / "m.pt").state_dict())


def online_config(mixer: str, seed: int = 3) -> TrainConfig:
    return TrainConfig(
        mode="online", seed=seed, tensorboard=False, checkpoint_every=10,
        learner=small(mixer),
        online=OnlineConfig(n_epochs=2, batch_size=16, updates_per_case=3, learning_starts=16,
                            buffer_capacity=500))


@pytest.mark.parametrize("mixer", ["vdn", "qmix", "cw_qmix", "qplex", "qtran", "qatten"])
def test_stacked_pair_matches_each_run_alone_online(mixer):
    """Online, one env per run: the same episodes, the same updates, the same losses."""
    cfgs = [online_config(mixer, seed=s).online for s in (3, 4)]
    lcfg = small(mixer)
    cases = np.arange(6)
    want = []
    for s in (3, 4):
        rows: list[dict] = []
        lr = Learner(n_agents=2, n_actions=3, state_dim=3, config=lcfg, seed=s)
        st = train_online(ToyBatchedEnv(2), lr, cases, cfgs[0],
                          generators=OnlineGenerators.from_seed(s), on_update=rows.append)
        want.append((rows, st))
    stacked = make_stacked(n_agents=2, n_actions=3, state_dim=3, config=lcfg, seeds=[3, 4])
    got: list[list[dict]] = [[], []]
    states = train_online_stacked([ToyBatchedEnv(2), ToyBatchedEnv(2)], stacked, cases, cfgs[0],
                                  generators=[OnlineGenerators.from_seed(s) for s in (3, 4)],
                                  on_update=lambda r, row: got[r].append(row))
    for r in range(2):
        rows, st = want[r]
        assert dataclasses.asdict(states[r]) == dataclasses.asdict(st)
        assert len(got[r]) == len(rows) == 30
        for w, g in zip(rows, got[r], strict=True):
            assert close(w, g), (w, g)


class NoiselessToyEnv(ToyBatchedEnv):
    """The toy env without its seeded start noise: a transition that ignores the reset seed,
    like the fitted patient model."""

    def reset(self, case_ids, *, seed=None):
        super().reset(case_ids, seed=0)
        self._x = 0.1 * (np.asarray(case_ids) % 3)
        return self._state()


def test_one_joint_env_equals_one_env_per_run():
    """R x B slots in one env give the same runs as R envs when the env ignores the seed."""
    cfg = online_config("qmix").online
    lcfg = small("qmix")
    out = []
    for env in ([NoiselessToyEnv(2), NoiselessToyEnv(2)], NoiselessToyEnv(4)):
        stacked = make_stacked(n_agents=2, n_actions=3, state_dim=3, config=lcfg, seeds=[3, 4])
        rows: list[list[dict]] = [[], []]
        states = train_online_stacked(env, stacked, np.arange(6), cfg,
                                      generators=[OnlineGenerators.from_seed(s) for s in (3, 4)],
                                      on_update=lambda r, row, rows=rows: rows[r].append(row))
        out.append((rows, [dataclasses.asdict(s) for s in states], stacked.flat.detach()))
    assert out[0][1] == out[1][1]
    assert out[0][0] == out[1][0]
    assert torch.equal(out[0][2], out[1][2])
    with pytest.raises(ValueError, match="multiple"):
        train_online_stacked(NoiselessToyEnv(3), stacked, np.arange(6), cfg,
                             generators=[OnlineGenerators.from_seed(s) for s in (3, 4)])


def offline_config(mixer: str = "cw_qmix", seed: int = 5) -> TrainConfig:
    return TrainConfig(mode="offline", seed=seed, tensorboard=False, checkpoint_every=10,
                       learner=small(mixer, cql_alpha=0.1),
                       offline=OfflineConfig(n_updates=35, batch_size=16))


@pytest.mark.parametrize("agent", ["mlp", "gru"])
def test_stacked_value_check_and_gru_match_each_run_alone(tmp_path, clinician_set, agent):
    """Stacked runs have what a run alone has: the value check (every 5 of 20 updates, its
    own env per run) and GRU agents. Two seeds stacked write the value_check.csv and
    metrics.csv of each seed trained alone, to float rounding (4 checks each, the columns
    of VALUE_CHECK_COLUMNS), and the GRU runs' models load as RecurrentLearner."""
    from vdmadrl.marl.recurrent import RecurrentLearner, load_learner, offline_dataset
    from vdmadrl.marl.value_check import VALUE_CHECK_COLUMNS

    ts, case_ids = clinician_set
    lcfg = small("qmix", agent=agent, rnn_hidden=8, sequence_length=4, burn_in=1)
    steps = np.concatenate([np.arange(n) for n in np.unique(case_ids, return_counts=True)[1]])
    data = offline_dataset({**ts.arrays(), "caseid": case_ids, "step": steps}, lcfg)
    cfgs = [TrainConfig(mode="offline", seed=s, tensorboard=False, learner=lcfg,
                        value_check_every=5, value_check_cases=3,
                        offline=OfflineConfig(n_updates=20, batch_size=8)) for s in (5, 6)]
    stacked = run_training_stacked(cfgs, [tmp_path / "s5", tmp_path / "s6"], transitions=data,
                                   n_actions=3, value_env=[ToyBatchedEnv(3), ToyBatchedEnv(3)],
                                   value_case_ids=np.arange(6))
    for cfg, res in zip(cfgs, stacked, strict=True):
        alone = run_training(cfg, tmp_path / f"alone{cfg.seed}", transitions=data, n_actions=3,
                             value_env=ToyBatchedEnv(3), value_case_ids=np.arange(6))
        for name in ("value_check.csv", "metrics.csv"):
            got, want = read_csv(res.out_dir / name), read_csv(alone.out_dir / name)
            assert len(got) == len(want) == (4 if name == "value_check.csv" else 20)
            for g, w in zip(got, want, strict=True):
                assert close({k: float(v) for k, v in g.items()},
                             {k: float(v) for k, v in w.items()}), (name, g, w)
        assert list(read_csv(res.out_dir / "value_check.csv")[0]) == list(VALUE_CHECK_COLUMNS)
        model = load_learner(res.out_dir / "model.pt")
        assert isinstance(model, RecurrentLearner) == (agent == "gru")


def test_run_training_stacked_writes_each_runs_files(tmp_path, clinician_set):
    """Each run's folder holds what run_training writes, Learner.load reads its model, and
    its numbers are the run's alone."""
    ts, _ = clinician_set
    cfgs = [offline_config(seed=s) for s in (5, 6)]
    dirs = [tmp_path / "s5", tmp_path / "s6"]
    res = run_training_stacked(cfgs, dirs, transitions=ts, n_actions=3)
    for cfg, d, r in zip(cfgs, dirs, res, strict=True):
        assert r.n_updates == 35
        assert {p.name for p in d.iterdir()} >= {"config.json", "metrics.csv", "checkpoint.pt",
                                                  "model.pt"}
        alone = run_training(cfg, tmp_path / f"alone{cfg.seed}", transitions=ts, n_actions=3)
        got, want = read_csv(d / "metrics.csv"), read_csv(alone.out_dir / "metrics.csv")
        assert [int(g["update"]) for g in got] == list(range(1, 36))
        for g, w in zip(got, want, strict=True):
            assert close({k: float(v) for k, v in g.items()}, {k: float(v) for k, v in w.items()})
        model = Learner.load(d / "model.pt")
        for p, q in zip(model.params, alone.learner.params, strict=True):
            torch.testing.assert_close(p, q, rtol=1e-3, atol=1e-4)
    with pytest.raises(ValueError, match="differs from configs"):
        run_training_stacked([cfgs[0], dataclasses.replace(cfgs[1], checkpoint_every=5)],
                             [tmp_path / "x", tmp_path / "y"], transitions=ts, n_actions=3)
    with pytest.raises(ValueError, match="already holds a run"):
        run_training_stacked(cfgs, dirs, transitions=ts, n_actions=3)


def test_stacked_offline_resume_equals_uninterrupted(tmp_path, clinician_set):
    ts, _ = clinician_set
    cfgs = [offline_config("qmix", seed=s) for s in (5, 6)]
    full = run_training_stacked(cfgs, [tmp_path / "f5", tmp_path / "f6"], transitions=ts,
                                n_actions=3)

    def stop(done, total, info):
        if done == 54:  # both runs at update 27 (done counts both); last checkpoints at 20
            raise Interrupt

    cut = [tmp_path / "c5", tmp_path / "c6"]
    with pytest.raises(Interrupt):
        run_training_stacked(cfgs, cut, transitions=ts, n_actions=3, progress=stop)
    assert torch.load(cut[0] / "checkpoint.pt", weights_only=True)["learner"]["n_updates"] == 20
    resumed = run_training_stacked(cfgs, cut, transitions=ts, n_actions=3, resume=True)
    for f, r, d in zip(full, resumed, cut, strict=True):
        assert r.n_updates == 35
        assert all(torch.equal(p, q) for p, q in zip(f.learner.params, r.learner.params,
                                                     strict=True))
        assert read_csv(f.out_dir / "metrics.csv") == read_csv(d / "metrics.csv")


def test_stacked_online_resume_equals_uninterrupted(tmp_path):
    """Killed mid-epoch (the runs' checkpoints at different rounds are fine too), resumed:
    every file and parameter as the uninterrupted stacked run."""
    cfgs = [online_config("qmix", seed=s) for s in (3, 4)]
    cases = np.arange(6)

    def envs():
        return [ToyBatchedEnv(2), ToyBatchedEnv(2)]

    full = run_training_stacked(cfgs, [tmp_path / "f3", tmp_path / "f4"], env=envs(),
                                case_ids=cases)

    def stop(done, total, info):
        if done == 20:  # episodes over both runs; 24 in total
            raise Interrupt

    cut = [tmp_path / "c3", tmp_path / "c4"]
    with pytest.raises(Interrupt):
        run_training_stacked(cfgs, cut, env=envs(), case_ids=cases, progress=stop)
    ckpt = torch.load(cut[0] / "checkpoint.pt", weights_only=True)
    assert 0 < ckpt["learner"]["n_updates"] < full[0].n_updates
    resumed = run_training_stacked(cfgs, cut, env=envs(), case_ids=cases, resume=True)
    for f, r, d in zip(full, resumed, cut, strict=True):
        assert (r.episodes, r.env_steps, r.n_updates) == (f.episodes, f.env_steps, f.n_updates)
        assert all(torch.equal(p, q) for p, q in zip(f.learner.params, r.learner.params,
                                                     strict=True))
        for name in ("metrics.csv", "episodes.csv"):
            assert read_csv(f.out_dir / name) == read_csv(d / name)


def test_device_option_on_the_cpu(tmp_path, clinician_set):
    """TrainConfig.device: "cpu" given explicitly trains what the default trains (the same
    metrics.csv, byte for byte); a name that is no device is refused by the config, and a
    GPU this machine lacks by train_device, naming the option, before a folder is made."""
    from vdmadrl.marl.train import train_device

    ts, _ = clinician_set
    cfg = offline_config("qmix")
    default = run_training(cfg, tmp_path / "default", transitions=ts, n_actions=3)
    explicit = run_training(dataclasses.replace(cfg, device="cpu"), tmp_path / "cpu",
                            transitions=ts, n_actions=3)
    assert (default.out_dir / "metrics.csv").read_bytes() == \
        (explicit.out_dir / "metrics.csv").read_bytes()
    assert explicit.learner.device == torch.device("cpu")
    with pytest.raises(ValueError, match="device must be"):
        dataclasses.replace(cfg, device="gpu0")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match=r"device='cuda:1'.*no CUDA GPU"):
            run_training(dataclasses.replace(cfg, device="cuda:1"), tmp_path / "gpu",
                         transitions=ts, n_actions=3)
        assert not (tmp_path / "gpu").exists()
        with pytest.raises(ValueError, match="no CUDA GPU"):
            train_device("cuda")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
@pytest.mark.parametrize("mixer", ["qmix", "cw_qmix", "qplex"])
def test_a_gpu_run_matches_the_cpu_run(tmp_path, clinician_set, mixer):
    """Two seeds stacked on the GPU against the same on the CPU: every metric within the
    stacked tolerance over 35 updates, the saved models on the CPU and alike."""
    ts, _ = clinician_set
    cfgs = [offline_config(mixer, seed=s) for s in (5, 6)]
    cpu = run_training_stacked(cfgs, [tmp_path / "c5", tmp_path / "c6"], transitions=ts,
                               n_actions=3)
    gpu = run_training_stacked([dataclasses.replace(c, device="cuda") for c in cfgs],
                               [tmp_path / "g5", tmp_path / "g6"], transitions=ts, n_actions=3)
    for c, g in zip(cpu, gpu, strict=True):
        for w, x in zip(read_csv(c.out_dir / "metrics.csv"), read_csv(g.out_dir / "metrics.csv"),
                        strict=True):
            assert close({k: float(v) for k, v in w.items()}, {k: float(v) for k, v in x.items()})
        model = Learner.load(g.out_dir / "model.pt")
        for p, q in zip(model.params, c.learner.params, strict=True):
            assert p.device.type == "cpu"
            torch.testing.assert_close(p, q, rtol=1e-3, atol=1e-4)
