from __future__ import annotations

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

from vdmadrl.signals import NEXT_STATE, STATE
from vdmadrl.sim.dynamics import Dynamics, ModelDynamics, TruePatientDynamics
from vdmadrl.sim.env import AnesthesiaEnv, BatchedAnesthesiaEnv, CaseTable
from vdmadrl.sim.features import FeatureSetMismatchError, make_inputs
from vdmadrl.sim.reward import gaussian_bis_reward
from vdmadrl.sim.spaces import fit_action_levels, fit_state_encoder

BIS = STATE.index("bis")


class LinearDynamics:
    """Known-answer dynamics: BIS falls 10 per mL of propofol, rises 1 per step otherwise."""

    def reset(self, case_ids, initial_state, t0_s, rng):
        return initial_state

    def step(self, state_raw, doses_ml):
        y = state_raw[:, [STATE.index(n) for n in NEXT_STATE]].copy()
        y[:, 0] = y[:, 0] + 1.0 - 10.0 * doses_ml[:, 0]
        return y


@pytest.fixture(scope="module")
def parts(toy_df):
    cases = CaseTable.from_dataset(toy_df)
    return cases, fit_state_encoder(toy_df), fit_action_levels(toy_df, 5)


def test_case_table(toy_df, parts):
    cases = parts[0]
    assert len(cases) == 30 and (cases.n_steps == 149).all()
    first = toy_df[toy_df.step == 0].sort_values("caseid")
    np.testing.assert_array_equal(cases.initial_state, first[list(STATE)].to_numpy())
    with pytest.raises(ValueError, match="unknown case ids \\[999\\]"):
        cases.index_of(np.array([1, 999]))


def test_batched_env_known_answers(parts):
    cases, enc, lv = parts
    env = BatchedAnesthesiaEnv(LinearDynamics(), cases, enc, lv, batch_size=3)
    assert isinstance(env.dynamics, Dynamics)
    assert (env.n_agents, env.n_actions, env.state_dim) == (2, 5, 15)
    ids = cases.caseid[[0, 1, 2]]
    s0 = env.reset(ids)
    assert s0.dtype == np.float32 and s0.shape == (3, 15)
    raw0 = cases.initial_state[[0, 1, 2]]
    np.testing.assert_allclose(s0, enc.transform(raw0))
    a = np.array([[0, 0], [4, 2], [1, 4]], dtype=np.int64)
    s1, r, term, trunc, info = env.step(a)
    doses = lv.doses(a)
    raw1 = info["state_raw"]
    np.testing.assert_allclose(raw1[:, BIS], raw0[:, BIS] + 1 - 10 * doses[:, 0])
    np.testing.assert_allclose(raw1[:, 13:15], raw0[:, 13:15] + doses)  # volumes add the doses
    np.testing.assert_array_equal(raw1[:, :4], raw0[:, :4])  # demographics stay
    np.testing.assert_allclose(r, gaussian_bis_reward(raw1[:, BIS]), rtol=1e-6)
    assert r.dtype == np.float32 and s1.dtype == np.float32
    assert not term.any() and not trunc.any() and info["active"].all()
    with pytest.raises(ValueError, match=r"\(3, 2\)"):
        env.step(np.zeros((3, 1), dtype=np.int64))
    with pytest.raises(ValueError, match="integer"):
        env.step(np.zeros((3, 2)))
    with pytest.raises(ValueError, match="3 case ids"):
        env.reset(ids[:2])


def test_batched_env_truncates_each_slot_at_its_case_length(toy_df, parts):
    _, enc, lv = parts
    short = toy_df[(toy_df.caseid != 2) | (toy_df.step < 11)]  # case 2 lasts 10 steps
    short = short[(short.caseid != 3) | (short.step < 21)]  # case 3 lasts 20 steps
    cases = CaseTable.from_dataset(short)
    env = BatchedAnesthesiaEnv(LinearDynamics(), cases, enc, lv, batch_size=2)
    env.reset(np.array([2, 3]))
    seen_trunc = []
    for t in range(1, 26):
        s, r, term, trunc, info = env.step(np.ones((2, 2), dtype=np.int64))
        seen_trunc.append(trunc.copy())
        assert not term.any()
        if t == 10:
            assert trunc.tolist() == [True, False] and info["active"].tolist() == [True, True]
            frozen = info["state_raw"][0].copy()
        if 10 < t <= 20:
            assert info["active"].tolist() == [False, True] and r[0] == 0.0
            np.testing.assert_array_equal(info["state_raw"][0], frozen)
            assert (info["doses_ml"][0] == 0).all()
        if t == 20:
            assert trunc.tolist() == [True, True]
    assert env.done
    first_true = [int(np.argmax(np.array(seen_trunc)[:, k])) + 1 for k in range(2)]
    assert first_true == [10, 20]


def test_model_dynamics_matches_predict(small_rf, parts):
    cases, enc, lv = parts
    env = BatchedAnesthesiaEnv(ModelDynamics(small_rf, feature_set="dose"), cases, enc, lv,
                               batch_size=4)
    ids = cases.caseid[:4]
    env.reset(ids)
    a = np.array([[1, 2], [0, 0], [4, 4], [2, 1]], dtype=np.int64)
    _, _, _, _, info = env.step(a)
    x = make_inputs(cases.initial_state[:4], lv.doses(a))
    y = np.clip(small_rf.predict(x), [0] * 9, [100, 200, 220, 42, 60, 20, 20, 50, 50])
    np.testing.assert_allclose(info["state_raw"][:, [STATE.index(n) for n in NEXT_STATE]], y)
    with pytest.raises(FeatureSetMismatchError, match="cumulative"):
        ModelDynamics(small_rf, feature_set="cumulative")


def test_model_dynamics_holds_unpredicted_signals(small_rf, parts):
    cases, enc, lv = parts

    class BISOnly:
        feature_set_ = small_rf.feature_set_

        def begin(self, b):
            return None

        def advance(self, carry, x):
            y = np.full((len(x), 9), np.nan)
            y[:, 0] = 42.0
            return y, None

    env = BatchedAnesthesiaEnv(ModelDynamics(BISOnly()), cases, enc, lv, batch_size=1)
    env.reset(cases.caseid[:1])
    _, _, _, _, info = env.step(np.zeros((1, 2), dtype=np.int64))
    assert info["state_raw"][0, BIS] == 42.0
    np.testing.assert_array_equal(info["state_raw"][0, 5:13], cases.initial_state[0, 5:13])


def test_model_dynamics_with_the_pump_shows_the_nominal_pk_concentrations(small_rf, parts):
    from vdmadrl.physiology.covariates import Covariates
    from vdmadrl.physiology.pk import PKSystem, pk_params
    from vdmadrl.sim.pump import NominalPump

    cases, enc, lv = parts
    rows = [2, 5, 7]
    env = BatchedAnesthesiaEnv(ModelDynamics(small_rf, pump=NominalPump()), cases, enc, lv,
                               batch_size=3)
    env.reset(cases.caseid[rows])
    init = cases.initial_state[rows]
    cov = Covariates(age=init[:, 0], sex=init[:, 1], weight=init[:, 2], height=init[:, 3])
    ref = {}
    for drug, model, k in (("propofol", "schnider", 9), ("remifentanil", "minto", 11)):
        sysm = PKSystem(pk_params(model, cov, drug=drug))
        x = sysm.zeros()  # equilibrated start: peripheral concentrations = CP
        x[:, 0], x[:, 1], x[:, 2], x[:, 3] = (init[:, k] * sysm.params.v1, init[:, k] * sysm.params.v2,
                                              init[:, k] * sysm.params.v3, init[:, k + 1])
        ref[drug] = (sysm, x)
    rng = np.random.default_rng(3)
    prev = init
    for _ in range(40):  # a dose history the model never chose: the display must follow it
        a = rng.integers(0, lv.n_levels, (3, 2))
        _, _, _, _, info = env.step(a)
        doses = lv.doses(a)
        raw = info["state_raw"]
        # the vital signs still come from the forest, fed the pump's concentrations
        bis = np.clip(small_rf.predict(make_inputs(prev, doses))[:, 0], 0, 100)
        np.testing.assert_allclose(raw[:, BIS], bis)
        prev = raw
        for j, (drug, k) in enumerate((("propofol", 9), ("remifentanil", 11))):
            sysm, x = ref[drug]
            x = sysm.step(x, doses[:, j] * 20.0 / 30.0, 30.0)  # mL of 20 mg/mL (ug/mL) over 30 s
            ref[drug] = (sysm, x)
            np.testing.assert_allclose(raw[:, k], sysm.cp(x), rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(raw[:, k + 1], sysm.ce(x), rtol=1e-9, atol=1e-12)


def _pz_env(parts, small_rf):
    cases, enc, lv = parts
    return AnesthesiaEnv(ModelDynamics(small_rf), cases, enc, lv)


def test_parallel_api_test(parts, small_rf):
    env = _pz_env(parts, small_rf)
    parallel_api_test(env, num_cycles=200)
    assert env.action_space("propofol") is env.action_space("propofol")
    assert env.action_space("remifentanil").n == 5
    assert env.observation_space("propofol") is env.observation_space("propofol")
    assert env.state().shape == (15,) and env.state().dtype == np.float32


def test_parallel_seed_test(parts, small_rf):
    parallel_seed_test(lambda: _pz_env(parts, small_rf), num_cycles=50)


def test_parallel_env_episode_is_truncated_at_case_length(parts, small_rf):
    env = _pz_env(parts, small_rf)
    obs, infos = env.reset(seed=3, options={"caseid": 5})
    assert infos["propofol"]["caseid"] == 5
    np.testing.assert_array_equal(obs["propofol"], env.state())
    n = 0
    while env.agents:
        obs, rew, term, trunc, infos = env.step({"propofol": 1, "remifentanil": 1})
        n += 1
        assert not any(term.values())
        assert rew["propofol"] == rew["remifentanil"]
    assert n == 149 and all(trunc.values())
    with pytest.raises(RuntimeError, match="reset"):
        env.step({"propofol": 0, "remifentanil": 0})


def test_true_patient_dynamics_with_a_stand_in(parts):
    cases, enc, lv = parts

    class Stand:  # batched, like physiology.simulate.TruePatientSim
        def __init__(self, ids, rng):
            self.bis = np.full(len(ids), 95.0)

        def _obs(self):
            z = np.zeros_like(self.bis)
            return {"bis": self.bis.copy(), "mbp": z + 80, "hr": z + 70, "bt": z + 36.5,
                    "rr": z + 12, "ppf_cp": z, "ppf_ce": z, "rftn_cp": z, "rftn_ce": z}

        def reset(self, start_s, rng):
            assert np.shape(start_s) == self.bis.shape  # one start time per patient
            return self._obs()

        def step(self, ppf_ml, rftn_ml):
            self.bis = self.bis - 5 * ppf_ml
            return self._obs()

    env = BatchedAnesthesiaEnv(TruePatientDynamics(Stand), cases, enc, lv, batch_size=2)
    s = env.reset(cases.caseid[:2], seed=0)
    assert enc.inverse_transform(s)[:, BIS] == pytest.approx([95, 95], abs=1e-4)
    _, _, _, _, info = env.step(np.array([[4, 0], [0, 0]]))
    assert info["state_raw"][:, BIS] == pytest.approx([95 - 5 * lv.ml[0, 4], 95])


def test_env_runs_on_the_true_patient_physiology():
    """The same batched env, driven by the synthetic cohort's true patients."""
    pytest.importorskip("vdmadrl.physiology.simulate")
    from vdmadrl.physiology.synth import build_cohort
    from vdmadrl.sim.spaces import ActionLevels, StateEncoder

    _, tp = build_cohort("general", 3, seed=0)
    init = np.zeros((3, 15))
    init[:, :4] = tp[["age", "sex", "weight", "height"]].to_numpy()
    cases = CaseTable(caseid=tp["caseid"].to_numpy(np.int64), initial_state=init,
                      n_steps=np.array([20, 20, 10]), department=np.array(["general"] * 3),
                      t0_s=np.zeros(3))
    enc = StateEncoder("minmax", offset=np.zeros(15), scale=np.ones(15))
    lv = ActionLevels(np.array([[0.0, 0.5, 3.0], [0.0, 0.1, 0.3]]))

    def run(seed):
        dyn = TruePatientDynamics.from_true_patients(tp, noise=False)
        env = BatchedAnesthesiaEnv(dyn, cases, enc, lv, batch_size=3)
        s0 = env.reset(cases.caseid, seed=seed)
        bis = [s0[:, BIS]]
        acts = np.array([[2, 1], [2, 1], [0, 0]])  # induce patients 1-2, nothing for 3
        for _ in range(20):
            s, r, term, trunc, info = env.step(acts)
            bis.append(info["state_raw"][:, BIS])
        return np.array(bis), info, trunc | term

    bis, info, ended = run(0)
    assert (bis[0] > 85).all()  # awake, drug-free at the first record
    assert (bis[-1, :2] < 70).all()  # 10 mL of propofol 20 mg/mL over 5 min: anaesthetized
    assert abs(bis[-1, 2] - bis[0, 2]) < 10  # no drug, no change
    assert ended.all()
    raw = info["state_raw"]
    np.testing.assert_allclose(raw[:2, STATE.index("ppf_vol")], 20 * 3.0)
    np.testing.assert_allclose(raw[2, STATE.index("ppf_vol")], 0.0)
    assert raw[0, STATE.index("ppf_ce")] > 1.0  # the pump display follows the doses
    np.testing.assert_array_equal(run(0)[0], bis)  # seeded: reproducible


@pytest.mark.parametrize("bad", [2.7, -0.5, 2.0, "3", True, np.float32(1.0), np.array([1, 2]), None])
def test_parallel_env_takes_integer_levels_only(parts, small_rf, bad):
    """2.7, -0.5 and "3" were levels 2, 0 and 3; now every non-integer is an error."""
    env = _pz_env(parts, small_rf)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="the action of 'propofol' must be an integer level index, got"):
        env.step({"propofol": bad, "remifentanil": 1})
    env.step({"propofol": np.int64(1), "remifentanil": 2})  # numpy and Python integers are fine
    with pytest.raises(ValueError, match=r"in \[0, 4\]"):
        env.step({"propofol": 5, "remifentanil": 0})
    with pytest.raises(ValueError, match=r"in \[0, 4\]"):
        env.step({"propofol": -1, "remifentanil": 0})


def test_batched_env_takes_integer_levels_only(parts):
    cases, enc, lv = parts
    env = BatchedAnesthesiaEnv(LinearDynamics(), cases, enc, lv, batch_size=2)
    env.reset(cases.caseid[:2])
    for bad in (np.array([[2.7, 1.0], [0.0, 1.0]]), np.array([[True, False], [False, True]])):
        with pytest.raises(ValueError, match="integer level indices"):
            env.step(bad)
