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

import numpy as np
import pytest
import torch

from vdmadrl.marl.buffer import TransitionBatch
from vdmadrl.marl.config import LearnerConfig, OfflineConfig, OnlineConfig, TrainConfig
from vdmadrl.marl.games import ToyBatchedEnv
from vdmadrl.marl.learner import Learner
from vdmadrl.marl.online import OnlineGenerators, train_online
from vdmadrl.marl.registry import mixer_keys
from vdmadrl.marl.train import run_training
from vdmadrl.marl.vectorized import StackedLearner, run_training_stacked, train_online_stacked

RTOL, ATOL = 1e-4, 1e-5
SMALL = {"cw_qmix": {"central_embed_dim": 32, "central_agent_hidden": (16,)},
         "ow_qmix": {"central_embed_dim": 32, "central_agent_hidden": (16,)},
         "qplex": {"n_kernels": 2, "adv_hypernet_dim": 16}, "qmix": {"hypernet_dim": 16},
         "qtran": {"embed_dim": 16}, "qatten": {"n_heads": 2, "hypernet_dim": 16}}


class Interrupt(Exception):
    pass


def small(mixer: str, **kw) -> LearnerConfig:
    kw.setdefault("agent_hidden", (16,))
    kw.setdefault("target_update_interval", 7)
    kw.setdefault("mixer_kwargs", SMALL.get(mixer, {}))
    return LearnerConfig(mixer=mixer, **kw)


def close(a: dict[str, float], b: dict[str, float]) -> bool:
    return a.keys() == b.keys() and all(
        np.isclose(a[k], b[k], rtol=RTOL, atol=ATOL) for k in a)


def read_csv(path):
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.mark.parametrize("mixer", mixer_keys())
def test_stacked_pair_matches_each_run_alone_offline(mixer, clinician_set):
    """200 updates (28 target copies, grad clipping active early) of two seeds stacked equal
    each seed's own Learner on its own minibatch stream."""
    ts, _ = clinician_set
    cfg = small(mixer)
    seeds = (3, 4)
    alone = [Learner(n_agents=2, n_actions=3, state_dim=3, config=cfg, seed=s) for s in seeds]
    stacked = StackedLearner(n_agents=2, n_actions=3, state_dim=3, config=cfg, seeds=seeds)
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
        return TransitionBatch.from_numpy(
            state=rng.standard_normal((8, 3)), actions=rng.integers(0, 3, (8, 2)),
            last_actions=rng.integers(-1, 3, (8, 2)), reward=rng.standard_normal(8),
            next_state=rng.standard_normal((8, 3)), terminated=rng.random(8) < 0.2,
            truncated=np.zeros(8, bool))

    stacked = StackedLearner(n_agents=2, n_actions=3, state_dim=3, config=cfg, seeds=[0, 1])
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


def test_learner_round_trip_through_the_stack(tmp_path):
    """learner(r) / load_run(r) carry parameters, targets, Adam state and counters."""
    cfg = small("qtran")
    rng = np.random.default_rng(1)
    b = TransitionBatch.from_numpy(
        state=rng.standard_normal((8, 3)), actions=rng.integers(0, 3, (8, 2)),
        last_actions=rng.integers(-1, 3, (8, 2)), reward=rng.standard_normal(8),
        next_state=rng.standard_normal((8, 3)), terminated=np.zeros(8, bool),
        truncated=np.zeros(8, bool))
    st = StackedLearner(n_agents=2, n_actions=3, state_dim=3, config=cfg, seeds=[5, 6])
    for _ in range(4):
        st.update([b, b])
    st.learner(1).save(tmp_path / "m.pt")
    other = StackedLearner(n_agents=2, n_actions=3, state_dim=3, config=cfg, seeds=[5, 6])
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
    stacked = StackedLearner(n_agents=2, n_actions=3, state_dim=3, config=cfg, seeds=seeds)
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
        want_opt = lr.behaviour_optimizer.state_dict()["state"]
        got_opt = mine.behaviour_optimizer.state_dict()["state"]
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
    cfg = small("qmix", bcq_threshold=0.3, bcq_hidden=(16,))
    rng = np.random.default_rng(1)
    b = TransitionBatch.from_numpy(
        state=rng.standard_normal((8, 3)), actions=rng.integers(0, 3, (8, 2)),
        last_actions=rng.integers(-1, 3, (8, 2)), reward=rng.standard_normal(8),
        next_state=rng.standard_normal((8, 3)), terminated=np.zeros(8, bool),
        truncated=np.zeros(8, bool))
    st = StackedLearner(n_agents=2, n_actions=3, state_dim=3, config=cfg, seeds=[5, 6])
    for _ in range(4):
        st.update([b, b])
    st.learner(1).save(tmp_path / "m.pt")
    other = StackedLearner(n_agents=2, n_actions=3, state_dim=3, config=cfg, seeds=[5, 6])
    assert not torch.equal(other.b_flat[1], st.b_flat[1])
    other.load_run(1, Learner.load(tmp_path / "m.pt").state_dict())
    assert torch.equal(other.b_flat[1], st.b_flat[1]) and other.b_steps[1] == 4
    for k in ("exp_avg", "exp_avg_sq"):
        assert torch.equal(other._b_state[k][1], st._b_state[k][1])
    assert st.update([None, b])[1] == other.update([None, b])[1]
    plain = StackedLearner(n_agents=2, n_actions=3, state_dim=3, config=small("qmix"),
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
    stacked = StackedLearner(n_agents=2, n_actions=3, state_dim=3, config=lcfg, seeds=[3, 4])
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
        stacked = StackedLearner(n_agents=2, n_actions=3, state_dim=3, config=lcfg, seeds=[3, 4])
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


def test_run_training_stacked_refuses_the_value_check(tmp_path, clinician_set):
    """The value check is run_training's only: asking a stacked group for it is an error,
    not a silently missing value_check.csv."""
    ts, _ = clinician_set
    cfgs = [dataclasses.replace(offline_config(seed=s), value_check_every=5) for s in (5, 6)]
    with pytest.raises(ValueError, match="value_check_every"):
        run_training_stacked(cfgs, [tmp_path / "a", tmp_path / "b"], transitions=ts,
                             n_actions=3)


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
