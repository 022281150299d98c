"""The patient-model ensemble, its disagreement, residual noise, MOPO and MOReL
(:mod:`vdmadrl.sim.uncertainty`, issue #12 §2)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from vdmadrl.marl.config import LearnerConfig, OnlineConfig, TrainConfig, TrainEnvConfig
from vdmadrl.signals import NEXT_STATE
from vdmadrl.sim.compare import fit_model
from vdmadrl.sim.dynamics import Dynamics, ModelDynamics
from vdmadrl.sim.env import BatchedAnesthesiaEnv, CaseTable
from vdmadrl.sim.features import NEXT_STATE_IN_STATE
from vdmadrl.sim.flatforest import FlatForest
from vdmadrl.sim.forest import RandomForestPatientModel
from vdmadrl.sim.simulator import load_simulator
from vdmadrl.sim.training import training_env, wrap_env
from vdmadrl.sim.uncertainty import (
    EnsembleDynamics,
    Residuals,
    UncertaintyPenaltyEnv,
    case_bootstrap,
    ensemble_dynamics,
    fit_members,
    fit_with_residuals,
    load_members,
    load_residuals,
)

torch.set_num_threads(1)

BIS = NEXT_STATE.index("bis")


@pytest.fixture(scope="module")
def sims(toy_df, tmp_path_factory):
    """The same 5-tree forest simulator fitted alone and as a 3-member ensemble."""
    root = tmp_path_factory.mktemp("sims")
    one = fit_model(toy_df, "rf", root / "one", params={"n_estimators": 5}, seed=3)
    three = fit_model(toy_df, "rf", root / "three", params={"n_estimators": 5}, seed=3, ensemble=3)
    return load_simulator(one), load_simulator(three)


@pytest.fixture(scope="module")
def cases(toy_df):
    return CaseTable.from_dataset(toy_df, split="train")


def _env(sim, dyn, cases, b, **kw):
    return BatchedAnesthesiaEnv(dyn, cases, sim.encoder, sim.levels, batch_size=b, **kw)


def _rollout(env, ids, seed, n_steps, level=2):
    env.reset(ids, seed=seed)
    out = []
    for _ in range(n_steps):
        out.append(env.step(np.full((env.batch_size, 2), level, dtype=np.int64)))
    return out


# ---- fitting and storing ------------------------------------------------------------------


def test_member_0_is_the_simulators_model_unchanged(sims):
    """The ensemble fit leaves member 0 (``model/``) exactly as the one-model fit writes it:
    the same model.json and the same forest arrays."""
    one, three = sims
    assert (one.directory / "model" / "model.json").read_text() == \
        (three.directory / "model" / "model.json").read_text()
    f1, _ = FlatForest.load(one.directory / "model" / "forest.npz")
    f3, _ = FlatForest.load(three.directory / "model" / "forest.npz")
    for name in ("nodes", "values", "roots", "depths"):
        np.testing.assert_array_equal(getattr(f1, name), getattr(f3, name))
    members = load_members(three, 3)
    assert members[0] is three.model and len(members) == 3
    assert "ensemble" not in one.info and three.info["ensemble"]["n_members"] == 3
    assert three.info["ensemble"]["resample"] == "cases"
    assert not hasattr(three.model, "sklearn_") and three.model.keep_sklearn is False


def test_members_differ_and_round_trip(sims, train_pairs):
    """Members 1, 2 are refitted identically from (seed, m): the loaded ones predict exactly
    what a fresh fit predicts, and they differ from member 0 and from each other."""
    _, three = sims
    loaded = load_members(three, 3)
    fresh = fit_members("rf", train_pairs, n_members=3, seed=3, params={"n_estimators": 5})
    x = train_pairs.X[:200]
    for m in (1, 2):
        np.testing.assert_array_equal(loaded[m].predict(x), fresh[m - 1][0].predict(x))
        assert fresh[m - 1][1] == three.info["ensemble"]["random_states"][m]
    p = [m.predict(x)[:, BIS] for m in loaded]
    assert not np.allclose(p[0], p[1]) and not np.allclose(p[1], p[2])
    assert load_members(three, 2)[1].predict(x).tolist() == loaded[1].predict(x).tolist()


def test_asking_for_more_members_than_fitted_raises(sims):
    one, three = sims
    with pytest.raises(ValueError, match="sim fit --ensemble 4"):
        load_members(three, 4)
    with pytest.raises(ValueError, match="ensemble=2"):
        load_members(one, 2)
    with pytest.raises(ValueError, match="ensemble must be >= 1"):
        fit_model(None, "rf", "unused", ensemble=0)


def test_case_bootstrap_resamples_whole_cases():
    """C = 3 cases of 2, 3, 1 rows; every draw is 3 whole cases, rows in order."""
    caseid = np.array([5, 5, 7, 7, 7, 9])
    rows_of = {5: [0, 1], 7: [2, 3, 4], 9: [5]}
    for seed in range(20):
        idx = case_bootstrap(caseid, np.random.default_rng(seed))
        drawn, pos = [], 0
        while pos < len(idx):
            c = int(caseid[idx[pos]])
            assert idx[pos:pos + len(rows_of[c])].tolist() == rows_of[c]
            drawn.append(c)
            pos += len(rows_of[c])
        assert len(drawn) == 3


def test_residuals_are_out_of_bag_as_sklearn_computes_them(train_pairs):
    """Our out-of-bag residuals equal sklearn's ``oob_prediction_`` of the same forest
    (fitted with oob_score on the delta target, current values added back) minus the truth,
    on the rows that have an out-of-bag tree (sklearn leaves the others at 0)."""
    from sklearn.ensemble import RandomForestRegressor

    model = RandomForestPatientModel(n_estimators=8, random_state=1)
    res = fit_with_residuals(model, train_pairs)
    assert res.kind == "oob" and not hasattr(model, "sklearn_")
    cur = model._current(train_pairs.X)
    rf = RandomForestRegressor(n_estimators=8, min_samples_leaf=5, max_features=1.0,
                               random_state=1, oob_score=True)
    with pytest.warns(UserWarning, match="do not have OOB"):  # 8 trees: a few rows have none
        rf.fit(train_pairs.X, train_pairs.Y - cur)
    oob = rf.oob_prediction_.reshape(len(cur), -1)
    want = oob + cur - train_pairs.Y
    ok = ~(oob == 0).all(axis=1)
    assert ok.sum() == len(res.values) > 0.9 * len(want)
    np.testing.assert_allclose(res.values, want[ok], rtol=0, atol=1e-9)
    # and the forest is the one a plain fit gives
    plain = RandomForestPatientModel(n_estimators=8, random_state=1)
    plain.fit(train_pairs.X, train_pairs.Y)
    x = train_pairs.X[:50]
    np.testing.assert_array_equal(plain.predict(x), model.predict(x))


def test_residuals_in_sample_for_other_models_and_round_trip(train_pairs, tmp_path):
    model = RandomForestPatientModel(n_estimators=3, bootstrap=False, random_state=0)
    res = fit_with_residuals(model, train_pairs)
    assert res.kind == "in_sample" and res.values.shape == (len(train_pairs), 9)
    np.testing.assert_allclose(res.values, model.predict(train_pairs.X) - train_pairs.Y)
    back = Residuals.load(res.save(tmp_path / "r.npz"))
    assert back.kind == "in_sample"
    np.testing.assert_array_equal(back.values, res.values)
    with pytest.raises(ValueError, match="shape"):
        Residuals(np.zeros((4, 3)), "oob")
    with pytest.raises(ValueError, match="kind"):
        Residuals(np.zeros((4, 9)), "held_out")


def test_residuals_are_stored_with_every_simulator(sims):
    one, three = sims
    for sim in (one, three):
        res = load_residuals(sim)
        assert res.kind == "oob" and sim.info["residuals"]["n_rows"] == len(res.values)
        np.testing.assert_allclose(sim.info["residuals"]["rmse"], res.rmse())
    assert json.loads((one.directory / "simulator.json").read_text())["residuals"]["kind"] == "oob"
    np.testing.assert_array_equal(load_residuals(one).values, load_residuals(three).values)


# ---- the dynamics ---------------------------------------------------------------------------


def test_ensemble_dynamics_shapes_and_protocol(sims, cases):
    _, three = sims
    dyn = ensemble_dynamics(three, n_members=3)
    assert isinstance(dyn, Dynamics) and dyn.n_members == 3 and dyn.pump is not None
    env = _env(three, dyn, cases, 5)
    s, r, term, trunc, info = _rollout(env, cases.caseid[:5], 0, 3)[-1]
    assert s.shape == (5, 15) and r.shape == (5,) and info["state_raw"].shape == (5, 15)
    assert dyn.member.shape == (5,) and dyn.member.dtype == np.int64
    assert set(dyn.member) <= {0, 1, 2}
    assert dyn.disagreement.shape == (5,) and (dyn.disagreement >= 0).all()
    assert (dyn.disagreement > 0).any()


def test_one_member_without_noise_is_the_simulators_dynamics(sims, cases):
    """EnsembleDynamics of member 0 alone gives ModelDynamics's numbers exactly."""
    _, three = sims
    a = _rollout(_env(three, three.dynamics(), cases, 4), cases.caseid[:4], 0, 12)
    one_member = ensemble_dynamics(three, n_members=1)
    b = _rollout(_env(three, one_member, cases, 4), cases.caseid[:4], 0, 12)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x[4]["state_raw"], y[4]["state_raw"])
        np.testing.assert_array_equal(x[1], y[1])


def test_copies_of_one_model_agree_exactly_and_mopo_is_then_zero(sims, cases):
    """M = 3 copies of one model: disagreement exactly 0 every step, so the MOPO reward is
    the plain reward bit for bit and MOReL never halts."""
    _, three = sims
    plain = _rollout(_env(three, three.dynamics(), cases, 4), cases.caseid[:4], 0, 10)
    dyn = EnsembleDynamics([three.model] * 3, pump=three.dynamics().pump)
    env = UncertaintyPenaltyEnv(_env(three, dyn, cases, 4), mopo_lambda=5.0,
                                morel_threshold=1e-9, morel_penalty=-10.0)
    for want, got in zip(plain, _rollout(env, cases.caseid[:4], 0, 10), strict=True):
        assert (got[4]["disagreement"] == 0).all()
        np.testing.assert_array_equal(got[1], want[1])
        assert not got[2].any()


def test_each_slot_follows_its_own_member_for_the_whole_episode(sims, cases):
    """A slot's next state is, at every step, what its member (drawn at reset) predicts from
    the slot's state (each member stepped alone, as ModelDynamics); the draw is fixed within
    the episode, the same for the same seed and changes with it."""
    _, three = sims
    members = load_members(three, 3)
    dyn = EnsembleDynamics(members)
    env = _env(three, dyn, cases, 8)
    ids = np.resize(cases.caseid, 8)
    env.reset(ids, seed=11)
    drawn = dyn.member.copy()
    assert len(set(drawn)) > 1
    singles = [ModelDynamics(m) for m in members]
    for _ in range(6):
        before = env.state_raw.copy()
        doses = env.levels.doses(np.full((8, 2), 1))
        want = np.stack([single.step(before, doses) for single in singles])  # (M, B, 9)
        env.step(np.full((8, 2), 1, dtype=np.int64))
        np.testing.assert_array_equal(dyn.member, drawn)
        np.testing.assert_array_equal(env.state_raw[:, NEXT_STATE_IN_STATE],
                                      want[drawn, np.arange(8)])
        np.testing.assert_allclose(dyn.disagreement, want[:, :, BIS].std(axis=0), atol=1e-9)
    env.reset(ids, seed=11)
    np.testing.assert_array_equal(dyn.member, drawn)
    draws = {tuple(dyn.member)}
    for seed in range(12, 20):
        env.reset(ids, seed=seed)
        draws.add(tuple(dyn.member))
    assert len(draws) > 1


def test_members_are_drawn_uniformly(sims):
    _, three = sims
    dyn = EnsembleDynamics(load_members(three, 3))
    dyn.reset(np.arange(3000), np.zeros((3000, 15)), np.zeros(3000), np.random.default_rng(0))
    counts = np.bincount(dyn.member, minlength=3)
    assert (np.abs(counts - 1000) < 5 * np.sqrt(3000 * (1 / 3) * (2 / 3))).all()


def test_residual_noise_draws_whole_rows_of_the_stored_residuals(sims, cases):
    """Noise = the noisy next state minus the noise-free one (clip off, no pump). With three
    residual rows, every slot's noise is exactly one of them (all 9 signals together), each
    drawn with probability 1/3 (5-sigma binomial band, B = 3000)."""
    _, three = sims
    rows = np.array([np.full(9, -1.0), np.zeros(9), np.arange(9.0)])
    res = Residuals(rows, "oob")
    b = 3000
    idx = np.resize(np.arange(len(cases)), b)
    state = cases.initial_state[idx]
    doses = np.full((b, 2), 0.5)
    clean = EnsembleDynamics([three.model], clip=False)
    noisy = EnsembleDynamics([three.model], residuals=res, clip=False)
    for d in (clean, noisy):
        d.reset(cases.caseid[idx], state, np.zeros(b), np.random.default_rng(4))
    noise = noisy.step(state, doses) - clean.step(state, doses)
    which = np.argmin(np.abs(noise[:, None, :] - rows[None]).sum(axis=2), axis=1)
    np.testing.assert_allclose(noise, rows[which], atol=1e-9)
    counts = np.bincount(which, minlength=3)
    assert (np.abs(counts - b / 3) < 5 * np.sqrt(b * (1 / 3) * (2 / 3))).all()
    np.testing.assert_array_equal(noisy.disagreement, 0.0)


def test_residual_noise_has_the_stored_distribution_and_spares_the_pump(sims, cases):
    """With the simulator's own residuals: the noise's per-signal mean and SD are those of
    the residuals (BIS, 4000 draws: within 5 standard errors); the pump's CP/CE get none."""
    _, three = sims
    res = load_residuals(three)
    pump = three.dynamics().pump
    b = 4000
    idx = np.resize(np.arange(len(cases)), b)
    state = cases.initial_state[idx]
    doses = np.full((b, 2), 0.5)
    clean = EnsembleDynamics([three.model], clip=False, pump=pump)
    noisy = EnsembleDynamics([three.model], residuals=res, clip=False, pump=pump)
    for d in (clean, noisy):
        d.reset(cases.caseid[idx], state, np.zeros(b), np.random.default_rng(5))
    noise = noisy.step(state, doses) - clean.step(state, doses)
    r = res.values[:, BIS]
    assert abs(noise[:, BIS].mean() - r.mean()) < 5 * r.std() / np.sqrt(b)
    assert abs(noise[:, BIS].std() - r.std()) < 0.1 * r.std()
    pump_cols = [NEXT_STATE.index(n) for n in ("ppf_cp", "ppf_ce", "rftn_cp", "rftn_ce")]
    np.testing.assert_array_equal(noise[:, pump_cols], 0.0)


def test_residual_noise_is_seeded_by_the_reset(sims, cases):
    _, three = sims
    dyn = ensemble_dynamics(three, n_members=1, residual_noise=True)
    a = _rollout(_env(three, dyn, cases, 3), cases.caseid[:3], 7, 5)
    b = _rollout(_env(three, dyn, cases, 3), cases.caseid[:3], 7, 5)
    c = _rollout(_env(three, dyn, cases, 3), cases.caseid[:3], 8, 5)
    np.testing.assert_array_equal(a[-1][4]["state_raw"], b[-1][4]["state_raw"])
    assert not np.array_equal(a[-1][4]["state_raw"], c[-1][4]["state_raw"])


def test_ensemble_dynamics_rejects_bad_input(sims):
    _, three = sims
    with pytest.raises(ValueError, match="at least one model"):
        EnsembleDynamics([])
    with pytest.raises(ValueError, match="not fitted"):
        EnsembleDynamics([three.model, RandomForestPatientModel()])
    with pytest.raises(ValueError, match="Residuals"):
        EnsembleDynamics([three.model], residuals=np.zeros((3, 9)))
    with pytest.raises(RuntimeError, match="before reset"):
        EnsembleDynamics([three.model]).step(np.zeros((2, 15)), np.zeros((2, 2)))


# ---- MOPO and MOReL -------------------------------------------------------------------------


class ScriptedDisagreement:
    """Dynamics that keep the state and report a scripted disagreement (steps, B) per step."""

    def __init__(self, script):
        self.script = np.asarray(script, dtype=np.float64)
        self.disagreement = np.zeros(self.script.shape[1])
        self.k = 0

    def reset(self, case_ids, initial_state, t0_s, rng):
        self.k = 0
        return initial_state

    def step(self, state_raw, doses_ml):
        self.disagreement = self.script[self.k]
        self.k += 1
        return state_raw[:, NEXT_STATE_IN_STATE].copy()


@pytest.fixture(scope="module")
def parts(toy_df):
    from vdmadrl.sim.spaces import fit_action_levels, fit_state_encoder

    return CaseTable.from_dataset(toy_df), fit_state_encoder(toy_df), fit_action_levels(toy_df, 3)


def test_mopo_subtracts_lambda_times_disagreement_over_50(parts):
    """u = 10 BIS points, lambda = 2: the reward drops by 2 * 10 / 50 = 0.4 exactly."""
    cases, enc, lev = parts
    dyn = ScriptedDisagreement([[10.0, 0.0], [10.0, 25.0]])
    base = BatchedAnesthesiaEnv(ScriptedDisagreement([[0, 0], [0, 0]]), cases, enc, lev,
                                batch_size=2)
    env = UncertaintyPenaltyEnv(BatchedAnesthesiaEnv(dyn, cases, enc, lev, batch_size=2),
                                mopo_lambda=2.0)
    ids = cases.caseid[:2]
    base.reset(ids)
    env.reset(ids)
    for want_pen in ([0.4, 0.0], [0.4, 1.0]):
        *_, info0 = base.step(np.zeros((2, 2), dtype=np.int64))
        _, r, term, _, info = env.step(np.zeros((2, 2), dtype=np.int64))
        np.testing.assert_array_equal(info["reward_unpenalized"], info0["reward"])
        np.testing.assert_allclose(info["reward"], info0["reward"] - want_pen, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(r, info["reward"].astype(np.float32))
        assert not term.any()


def test_morel_halts_exactly_where_the_disagreement_passes_the_threshold(parts):
    """Threshold 3 BIS points. Slot 0: u = 1, 3, 3.5, 1 -> u = 3 does not pass, 3.5 does: it
    halts at step 3 (terminated, reward -10), then stays terminated with reward 0 and frozen.
    Slot 1: u = 0.5, 2, 2.9, 2.9 -> never halts."""
    cases, enc, lev = parts
    script = [[1.0, 0.5], [3.0, 2.0], [3.5, 2.9], [1.0, 2.9]]
    inner = BatchedAnesthesiaEnv(ScriptedDisagreement(script), cases, enc, lev, batch_size=2)
    env = UncertaintyPenaltyEnv(inner, morel_threshold=3.0, morel_penalty=-10.0)
    long = cases.caseid[np.argsort(-cases.n_steps)[:2]]
    assert cases.n_steps[cases.index_of(long)].min() > 4
    env.reset(long)
    terms, rewards = [], []
    for _ in range(4):
        _, r, term, trunc, info = env.step(np.ones((2, 2), dtype=np.int64))
        terms.append(term.tolist())
        rewards.append(r.tolist())
        assert not trunc.any()
    assert terms == [[False, False], [False, False], [True, False], [True, False]]
    assert rewards[2][0] == -10.0 and rewards[3][0] == 0.0
    assert rewards[2][1] != 0.0 and rewards[3][1] != 0.0
    assert info["halted"].tolist() == [True, False] and not inner.active[0] and inner.active[1]
    assert env.t.tolist() == [3, 4]  # the halted slot is frozen below, like a finished case


def test_morel_halting_ends_the_online_episode_without_bootstrap(parts):
    """The online loop stores the halting transition with terminated=True (the learner's TD
    target drops the bootstrap there) and nothing of that slot afterwards."""
    from vdmadrl.marl.learner import Learner
    from vdmadrl.marl.online import rollout_round

    cases, enc, lev = parts
    long = cases.caseid[np.argsort(-cases.n_steps)[:2]]
    n = int(cases.n_steps[cases.index_of(long)].min())
    script = np.zeros((int(cases.n_steps.max()), 2))
    script[4, 0] = 9.0  # slot 0 halts at its 5th step
    env = UncertaintyPenaltyEnv(BatchedAnesthesiaEnv(ScriptedDisagreement(script), cases, enc,
                                                     lev, batch_size=2),
                                morel_threshold=5.0, morel_penalty=-7.0)
    learner = Learner(n_agents=2, n_actions=lev.n_levels, state_dim=enc.dim,
                      config=LearnerConfig(agent_hidden=(8,)), seed=0)
    buf = RecordingBuffer()
    eps = rollout_round(env, learner, long, np.ones(2, bool), config=OnlineConfig(),
                        first_episode=0, rng=np.random.default_rng(0), env_seed=0, buffer=buf)
    assert eps[0]["length"] == 5 and eps[1]["length"] >= n
    term = np.concatenate([a["terminated"] for a in buf.adds])
    trunc = np.concatenate([a["truncated"] for a in buf.adds])
    reward = np.concatenate([a["reward"] for a in buf.adds])
    assert [len(a["reward"]) for a in buf.adds[:6]] == [2, 2, 2, 2, 2, 1]
    assert term.sum() == 1 and term[8] and reward[8] == pytest.approx(-7.0)
    assert trunc.sum() == 1 and trunc[-1]  # slot 1 runs to its time limit


class RecordingBuffer:
    """What the online loop stores (it only calls ``add``)."""

    def __init__(self):
        self.adds = []

    def add(self, **rows):
        self.adds.append({k: np.asarray(v).copy() for k, v in rows.items()})


def test_penalty_wrapper_needs_a_disagreement(sims, cases):
    one, _ = sims
    with pytest.raises(ValueError, match="ensemble"):
        UncertaintyPenaltyEnv(_env(one, one.dynamics(), cases, 2), mopo_lambda=1.0)
    with pytest.raises(ValueError, match="mopo_lambda"):
        UncertaintyPenaltyEnv(_env(one, EnsembleDynamics([one.model]), cases, 2), mopo_lambda=-1)
    with pytest.raises(ValueError, match="morel_threshold"):
        UncertaintyPenaltyEnv(_env(one, EnsembleDynamics([one.model]), cases, 2),
                              morel_threshold=0.0)


# ---- the run's composition --------------------------------------------------------------------


def test_training_env_builds_the_ensemble_and_the_wrappers(sims, toy_df):
    _, three = sims
    train = toy_df[toy_df["split"] == "train"]
    cfg = TrainConfig(env=TrainEnvConfig(ensemble=3, mopo_lambda=1.0, morel_threshold=8.0,
                                         morel_penalty=-5.0, residual_noise=True))
    env = training_env(three, train, cfg, batch_size=3, seed=0)
    assert isinstance(env, UncertaintyPenaltyEnv) and env.morel_penalty == -5.0
    assert env.dynamics.n_members == 3 and env.dynamics.residuals is not None
    plain = training_env(three, train, TrainConfig(), batch_size=3, seed=0)
    assert isinstance(plain.dynamics, ModelDynamics)  # the paper's default is untouched
    assert wrap_env(plain, TrainConfig()) is plain
    with pytest.raises(ValueError, match="sim fit --ensemble 5"):
        training_env(three, train, TrainConfig(env=TrainEnvConfig(ensemble=5)), batch_size=3,
                     seed=0)


def test_tiny_online_run_with_an_ensemble_and_mopo(sims, toy_df, tmp_path):
    """End to end through `vdmadrl train`'s code path: 3 members, MOPO and MOReL."""
    from vdmadrl.commands import train_run
    from vdmadrl.data.dataset import save_dataset

    _, three = sims
    data = save_dataset(toy_df, tmp_path / "toy.parquet")
    cfg = TrainConfig(
        learner=LearnerConfig(agent_hidden=(16,)),
        online=OnlineConfig(n_epochs=1, updates_per_case=1, batch_size=32, learning_starts=32),
        env=TrainEnvConfig(ensemble=3, mopo_lambda=1.0, morel_threshold=6.0, morel_penalty=-5.0),
        tensorboard=False)
    res = train_run(data, three.directory, tmp_path / "run", mixer="vdn", mode="online", seed=0,
                    config=cfg, batch_cases=8)
    assert res.n_updates > 0 and res.env_steps > 0
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["env"]["ensemble"] == 3 and saved["env"]["mopo_lambda"] == 1.0


def test_reproduce_config_checks_the_ensemble():
    from vdmadrl.config import ReproduceConfig

    assert ReproduceConfig().sim_ensemble == 1
    with pytest.raises(ValueError, match="sim_ensemble"):
        ReproduceConfig(sim_ensemble=0)
    train = TrainConfig(env=TrainEnvConfig(ensemble=3))
    with pytest.raises(ValueError, match=r"train\.env\.ensemble=3"):
        ReproduceConfig(train=train, sim_ensemble=2)
    assert ReproduceConfig(train=train, sim_ensemble=3).sim_ensemble == 3
