"""Policies: the PID closes the loop, its anti-windup works, on the agents' levels too; agents,
replay, clinician adapter."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from vdmadrl.eval.policies import (
    ClinicianAdapter,
    GreedyAgentPolicy,
    Observation,
    PIDConfig,
    PIDPolicy,
    PolicyMeta,
    ReplayPolicy,
)
from vdmadrl.eval.rollout import rollout
from vdmadrl.sim.env import BatchedAnesthesiaEnv
from vdmadrl.sim.features import STATE_INDEX as S
from vdmadrl.sim.spaces import NO_PREVIOUS_ACTION, ActionLevels


def _obs(state_raw, t=0, t_s=None, caseid=None):
    b = len(state_raw)
    return Observation(state=state_raw.astype(np.float32), state_raw=state_raw,
                       step=np.full(b, t), t_s=np.zeros(b) if t_s is None else t_s,
                       caseid=np.arange(b) if caseid is None else caseid,
                       last_actions=np.full((b, 2), -1), last_doses_ml=np.zeros((b, 2)),
                       active=np.ones(b, bool))


def test_pid_closes_the_loop_on_schnider_patients():
    """The tuning claim of PIDConfig: Schnider PK, Emax BIS, 20 patients, 60 min."""
    from vdmadrl.physiology.covariates import Covariates
    from vdmadrl.physiology.pk import PKSystem, pk_params

    rng = np.random.default_rng(1)
    b = 20
    w = rng.uniform(50, 100, b)
    cov = Covariates(age=rng.uniform(25, 80, b), weight=w, height=rng.uniform(155, 185, b),
                     sex=(rng.random(b) < 0.5).astype(float))
    pk = PKSystem(pk_params("schnider", cov, drug="propofol"))
    ec50 = 3.4 * np.exp(rng.normal(0, 0.25, b))
    x = pk.zeros()
    st = np.zeros((b, 15))
    st[:, S["weight"]], st[:, S["bis"]] = w, 95.0
    pid = PIDPolicy()
    pid.reset(_obs(st))
    hist, doses = [], []
    for t in range(120):
        d = pid.act(_obs(st, t))
        doses.append(d)
        x = pk.step(x, d[:, 0] * 20.0 / 30.0, 30.0)
        ce = pk.ce(x)
        st[:, S["bis"]] = 95 * (1 - ce**2.5 / (ce**2.5 + ec50**2.5)) + rng.normal(0, 2, b)
        hist.append(st[:, S["bis"]].copy())
    bis = np.array(hist)
    t_below_60 = np.argmax(bis < 60, axis=0) * 0.5
    assert (bis < 60).any(axis=0).all() and t_below_60.mean() < 4.0        # min
    assert bis[:40].min(axis=0).mean() > 38                                 # no deep overshoot
    mdape = np.median(np.abs(bis[20:] - 50) / 50 * 100, axis=0)
    assert mdape.mean() < 6.0
    d = np.array(doses)
    assert (d >= 0).all() and (d <= 10.0).all()
    np.testing.assert_allclose(d[:, :, 1], 1.5 * d[:, :, 0])               # fixed ratio


def test_pid_anti_windup():
    """Clamping: the integral stops where the output saturates, on both sides."""
    st = np.zeros((1, 15))
    st[:, S["weight"]] = 70.0
    cfg = PIDConfig(kp=0.35, ti_min=12.0, td_min=0.0, bias_mg_kg_h=6.0)
    pid = PIDPolicy(cfg)
    st[:, S["bis"]] = 98.0                    # e = 48, held for 1000 steps (8.3 h)
    pid.reset(_obs(st))
    for t in range(1000):
        d = pid.act(_obs(st, t))
    assert d[0, 0] == pytest.approx(10.0)     # saturated at the pump maximum
    u_max = 10.0 * 20.0 / 70.0 / (30.0 / 3600.0)                    # 342.9 mg/kg/h
    i_sat = (((u_max - 6.0) / 0.35) - 48.0) * 12.0                  # integral at saturation
    assert pid._integral[0] <= i_sat + 48.0 * 0.5 + 1e-9            # not 1000 x 24 = 24000
    st[:, S["bis"]] = 30.0                    # far too deep: the output leaves saturation now
    d = pid.act(_obs(st, 1000))
    assert d[0, 0] < 10.0
    for t in range(1001, 4000):               # deep for 25 h: output at 0, integral clamped
        d = pid.act(_obs(st, t))
    assert d[0, 0] == 0.0
    st[:, S["bis"]] = 62.0                    # light again: propofol resumes within 2 steps
    d1 = pid.act(_obs(st, 4000))
    d2 = pid.act(_obs(st, 4001))
    assert max(d1[0, 0], d2[0, 0]) > 0.0


def test_pid_on_levels_gives_only_the_agents_doses(fake_env):
    """Every dose of ``PIDPolicy(levels=...)`` in a rollout is one of the env's levels (the
    rollout maps its indices through ``ActionLevels.doses``), agent by agent."""
    pid = PIDPolicy(levels=fake_env.levels)
    assert pid.output == "levels" and pid.meta == PolicyMeta("pid_levels")
    assert PIDPolicy().output == "ml" and PIDPolicy().meta == PolicyMeta("pid")
    f = rollout(pid, fake_env)
    for a, col in enumerate(("ppf_dose", "rftn_dose")):
        d = f[col].dropna().to_numpy()
        assert len(d) and np.isin(d, fake_env.levels.ml[a]).all(), col
    assert (f["ppf_dose"] > 0).any()                       # it does dose


def test_pid_on_levels_is_the_nearest_level_of_the_pid(fake_env):
    """Given the same observations at the first step, the level PID's indices are
    ``levels.nearest`` of the continuous PID's doses.

    On the fake env every case starts at BIS 95 with the previous BIS equal (no derivative):
    e = 45, I = 45 x 0.5 min = 22.5, u = 6 + 0.35 (45 + 22.5/12) = 22.40625 mg/kg/h, below
    the top level (2 mL per 30 s is 2 x 20 / w x 120 mg/kg/h, 48 for w = 100 kg), so both
    controllers compute the same command and only the rounding differs.
    """
    ids = fake_env.cases.caseid
    cont = rollout(PIDPolicy(), fake_env, ids)
    lev = rollout(PIDPolicy(levels=fake_env.levels), fake_env, ids)
    c0 = cont[cont["step"] == 0].sort_values("caseid")
    l0 = lev[lev["step"] == 0].sort_values("caseid")
    assert (c0["bis"] == 95.0).all()
    w = c0["weight"].to_numpy()
    np.testing.assert_allclose(c0["ppf_dose"], 22.40625 * w / 20.0 / 120.0, rtol=1e-9)
    want = fake_env.levels.doses(fake_env.levels.nearest(c0[["ppf_dose", "rftn_dose"]].to_numpy()))
    np.testing.assert_array_equal(l0[["ppf_dose", "rftn_dose"]].to_numpy(), want)
    # any first observation, on levels low enough to saturate (top 0.5 mL: 10 to 30 mg/kg/h
    # for 120 to 40 kg): the same where the command is at most the top level, else the top
    lv = ActionLevels(ml=np.array([[0.0, 0.2, 0.5], [0.0, 0.1, 0.3]]))
    rng = np.random.default_rng(0)
    st = np.zeros((200, 15))
    st[:, S["weight"]], st[:, S["bis"]] = rng.uniform(40, 120, 200), rng.uniform(20, 100, 200)
    a, b = PIDPolicy(), PIDPolicy(levels=lv)
    a.reset(_obs(st))
    b.reset(_obs(st))
    da, ib = a.act(_obs(st)), b.act(_obs(st))
    assert ib.dtype == np.int64
    below = da[:, 0] <= lv.ml[0, -1]
    assert below.sum() > 50 and (~below).sum() > 50
    np.testing.assert_array_equal(ib[below], lv.nearest(da[below]))
    assert (ib[~below, 0] == lv.n_levels - 1).all()


def test_pid_on_levels_clamps_its_integral_at_the_top_level():
    """The level PID saturates at its top propofol level, and its anti-windup knows it.

    Top level 0.5 mL per 30 s at 70 kg is u_top = 0.5 x 20 / 70 x 120 = 17.14 mg/kg/h. At
    BIS 98 (e = 48) the output with I = 0 is 6 + 0.35 x 48 = 22.8 > u_top with e > 0, so the
    integral never moves: I = 0 after 100 steps (a controller clamping at the pump's 10 mL
    would have integrated 100 x 48 x 0.5 = 2400). Then BIS 30 (e = -20, derivative
    0.25 x (30 - 98) / 0.5 = -34): u = 6 + 0.35 (-20 - 34) < 0, level 0 at once, where the
    wound-up integral would give 6 + 0.35 (-20 + 2400/12 - 34) = 57.1 mg/kg/h, the top level.
    """
    lv = ActionLevels(ml=np.array([[0.0, 0.1, 0.5], [0.0, 0.1, 0.5]]))
    st = np.zeros((1, 15))
    st[:, S["weight"]], st[:, S["bis"]] = 70.0, 98.0
    pid = PIDPolicy(levels=lv)
    pid.reset(_obs(st))
    for t in range(100):
        a = pid.act(_obs(st, t))
        assert a.tolist() == [[2, 2]]
    assert pid._integral[0] == 0.0
    st[:, S["bis"]] = 30.0
    assert pid.act(_obs(st, 100))[0, 0] == 0


def test_pid_ratio_from_dataset(tiny_df):
    r = PIDPolicy.ratio_from_dataset(tiny_df)
    assert r == pytest.approx(tiny_df["rftn_dose"].sum() / tiny_df["ppf_dose"].sum())
    with pytest.raises(ValueError):
        PIDConfig(kp=0.0)


def _encoded_states(env, g) -> np.ndarray:
    """(T, 15) the encoded states of one case's rollout rows ``g`` (in step order), as the
    env builds them: the case's covariates, the recorded signals, and the infused volumes
    on top of the case's initial ones."""
    return env.encoder.transform(np.column_stack([
        np.tile(env.cases.initial_state[0, :4], (len(g), 1)),
        g[["bis", "mbp", "hr", "bt", "rr", "ppf_cp", "ppf_ce", "rftn_cp", "rftn_ce"]].to_numpy(),
        g[["ppf_vol", "rftn_vol"]].to_numpy() + env.cases.initial_state[0, 13:]]))


def test_greedy_agents_and_from_run(fake_env, tmp_path):
    torch = pytest.importorskip("torch")
    torch.set_num_threads(1)
    pytest.importorskip("vdmadrl.marl.learner")           # the MARL package may land later
    from vdmadrl.marl.config import LearnerConfig, TrainConfig, config_to_dict
    from vdmadrl.marl.learner import Learner

    lr = Learner(n_agents=2, n_actions=fake_env.levels.n_levels, state_dim=15,
                 config=LearnerConfig(mixer="vdn", agent_hidden=(8,)), seed=3)
    pol = GreedyAgentPolicy(lr, PolicyMeta("vdn/online/seed3", "vdn", "online", 3))
    f = rollout(pol, fake_env, fake_env.cases.caseid[:2])
    # the actions are the learner's greedy actions on the encoded state and previous action
    g = f[f["caseid"] == fake_env.cases.caseid[0]].sort_values("step")
    st = _encoded_states(fake_env, g)
    prev = np.full(2, NO_PREVIOUS_ACTION)                 # the env's, as in training
    for k in range(len(g) - 1):
        a = lr.greedy_actions(torch.from_numpy(st[k:k + 1]), torch.from_numpy(prev[None])).numpy()[0]
        assert g["ppf_dose"].iloc[k] == fake_env.levels.ml[0, a[0]]
        assert g["rftn_dose"].iloc[k] == fake_env.levels.ml[1, a[1]]
        prev = a
    assert set(f["mixer"]) == {"vdn"} and set(f["seed"]) == {3}

    run = tmp_path / "run"
    run.mkdir()
    lr.save(run / "model.pt")
    cfg = TrainConfig(mode="offline", seed=3, learner=LearnerConfig(mixer="vdn", agent_hidden=(8,)))
    (run / "config.json").write_text(json.dumps(config_to_dict(cfg)))
    loaded = GreedyAgentPolicy.from_run(run)
    assert loaded.meta == PolicyMeta("vdn/offline/seed3", "vdn", "offline", 3)
    f2 = rollout(loaded, fake_env, fake_env.cases.caseid[:2])
    np.testing.assert_array_equal(f2["ppf_dose"].to_numpy(), f["ppf_dose"].to_numpy())
    with pytest.raises(FileNotFoundError, match="training run"):
        GreedyAgentPolicy.from_run(tmp_path)


def test_gru_run_loads_and_carries_its_hidden_state(fake_env, tiny_df, tmp_path):
    """A GRU run (offline, on the tiny cases cut by caseid and step) evaluates through
    from_run: its actions are the greedy_step chain with the hidden state carried from step
    to step and zeroed by reset (a second rollout gives the same doses)."""
    torch = pytest.importorskip("torch")
    torch.set_num_threads(1)
    from vdmadrl.marl.config import LearnerConfig, OfflineConfig, TrainConfig
    from vdmadrl.marl.recurrent import RecurrentLearner, offline_dataset
    from vdmadrl.marl.train import run_training
    from vdmadrl.sim.spaces import transitions_from_dataset

    cfg = TrainConfig(mode="offline", seed=3, tensorboard=False,
                      learner=LearnerConfig(mixer="vdn", agent="gru", rnn_hidden=8,
                                            sequence_length=6, burn_in=2),
                      offline=OfflineConfig(n_updates=5, batch_size=4))
    data = offline_dataset(transitions_from_dataset(tiny_df, fake_env.encoder, fake_env.levels),
                           cfg.learner)
    run_training(cfg, tmp_path / "run", transitions=data, n_actions=fake_env.levels.n_levels)
    pol = GreedyAgentPolicy.from_run(tmp_path / "run")
    lr = pol.learner
    assert isinstance(lr, RecurrentLearner) and pol.meta.name == "vdn/offline/seed3"
    f = rollout(pol, fake_env, fake_env.cases.caseid[:2])
    g = f[f["caseid"] == fake_env.cases.caseid[0]].sort_values("step")
    st = _encoded_states(fake_env, g)
    prev, hidden = np.full(2, NO_PREVIOUS_ACTION), lr.initial_hidden(1)
    for k in range(len(g) - 1):
        s, la = torch.from_numpy(st[k:k + 1]), torch.from_numpy(prev[None])
        if k > 0:  # the carried state is not the zero state of a fresh episode
            assert not torch.allclose(lr.agent_qs(s, la, hidden), lr.agent_qs(s, la))
        a, hidden = lr.greedy_step(s, la, hidden)
        a = a.numpy()[0]
        assert g["ppf_dose"].iloc[k] == fake_env.levels.ml[0, a[0]]
        assert g["rftn_dose"].iloc[k] == fake_env.levels.ml[1, a[1]]
        prev = a
    f2 = rollout(pol, fake_env, fake_env.cases.caseid[:2])
    np.testing.assert_array_equal(f2["ppf_dose"].to_numpy(), f["ppf_dose"].to_numpy())
    fresh = GreedyAgentPolicy(lr, pol.meta)
    with pytest.raises(RuntimeError, match="before reset"):
        fresh.act(_obs(np.zeros((1, 15))))


def test_replay_reproduces_the_recorded_doses(fake_env, tiny_df):
    f = rollout(ReplayPolicy(tiny_df), fake_env)
    for cid, g in f.groupby("caseid"):
        rec = tiny_df[tiny_df["caseid"] == cid].sort_values("step")
        np.testing.assert_allclose(g["ppf_dose"].to_numpy()[:-1],
                                   np.clip(rec["ppf_dose"].to_numpy()[:-1], 0, 10))
    with pytest.raises(ValueError, match="no record"):
        rollout(ReplayPolicy(tiny_df[tiny_df["caseid"] == 1]), fake_env, [2])


class FakeClinicianPolicy:
    """Records what the adapter gives it; doses = 0.1 * BIS / 100 mL."""

    def __init__(self, case_ids):
        self.case_ids, self.calls = case_ids, []

    def reset(self):
        self.calls.clear()

    def act(self, t_s, bis, mbp, hr, dt_s=30.0):
        self.calls.append((t_s, len(bis), dt_s))
        return 0.1 * bis / 100, np.full(len(bis), 0.05)


def test_clinician_adapter_gives_each_case_its_own_clock(fake_env):
    """One clinician for the batch, called with each case's own time: cases starting at
    100 s, 40 s and 100 s see (100, 40, 100), then 30 s more at every step."""
    made = []

    def make(ids):
        made.append(FakeClinicianPolicy(ids))
        return made[-1]

    ids = fake_env.cases.caseid[:3]
    start = np.array([100.0, 40.0, 100.0])
    t0 = fake_env.cases.t0_s.copy()
    t0[fake_env.cases.index_of(ids)] = start
    env = BatchedAnesthesiaEnv(fake_env.dynamics, dataclasses.replace(fake_env.cases, t0_s=t0),
                               fake_env.encoder, fake_env.levels, batch_size=1)
    f = rollout(ClinicianAdapter(make), env, ids)
    assert len(made) == 1 and made[0].case_ids.tolist() == ids.tolist()
    for k, (t_s, n, dt_s) in enumerate(made[0].calls[:3]):
        np.testing.assert_array_equal(t_s, start + 30.0 * k)
        assert (n, dt_s) == (3, 30.0)
    g = f[f["caseid"] == ids[0]]
    np.testing.assert_allclose(g["ppf_dose"].to_numpy()[:-1], 0.1 * g["bis"].to_numpy()[:-1] / 100)
    assert set(f["policy"]) == {"clinician"}


def test_clinician_adapter_with_the_physiology_clinician(fake_env):
    clin = pytest.importorskip("vdmadrl.physiology.clinician")
    from vdmadrl.physiology.covariates import Covariates

    init = fake_env.cases.initial_state

    def make(ids):
        idx = fake_env.cases.index_of(ids)
        n = len(ids)
        style = clin.ClinicianStyle.sample(n, np.random.default_rng(0))
        c = clin.SyntheticClinician(style, induction_s=np.full(n, 60.0),
                                    intubation_s=np.full(n, 300.0), opstart_s=np.full(n, 900.0),
                                    opend_s=np.full(n, 5000.0), aneend_s=np.full(n, 6000.0))
        cov = Covariates(age=init[idx, 0], sex=init[idx, 1], weight=init[idx, 2],
                         height=init[idx, 3])
        return clin.ClinicianPolicy(c, cov)

    f = rollout(ClinicianAdapter(make), fake_env, fake_env.cases.caseid[:2])
    g = f[f["caseid"] == fake_env.cases.caseid[0]].sort_values("step")
    assert g["ppf_dose"].iloc[0] == 0.0              # nothing before induction at 60 s
    assert g["ppf_dose"].iloc[2:4].max() > 1.0       # the TCI induction bolus
    assert g["ppf_ce"].iloc[10] > 1.0


def test_clinician_from_a_synthetic_cohort_table(fake_env):
    synth = pytest.importorskip("vdmadrl.physiology.synth")
    _, tp = synth.build_cohort("general", 3, seed=4)
    ids = fake_env.cases.caseid[:3]
    tp["caseid"] = ids
    t0 = fake_env.cases.t0_s.copy()
    t0[fake_env.cases.index_of(ids)] = tp["induction"].to_numpy() - 60.0   # a minute before
    env = BatchedAnesthesiaEnv(fake_env.dynamics, dataclasses.replace(fake_env.cases, t0_s=t0),
                               fake_env.encoder, fake_env.levels, batch_size=1)
    pol = ClinicianAdapter.from_true_patients(tp)
    f = rollout(pol, env, ids)
    for _, g in f.groupby("caseid"):
        d = g.sort_values("step")["ppf_dose"].to_numpy()
        assert d[0] == 0.0 and d[1:4].max() > 1.0      # induction starts at 60 s: a TCI bolus
    with pytest.raises(ValueError, match="lacks columns"):
        ClinicianAdapter.from_true_patients(tp.drop(columns=["induction"]))
    with pytest.raises(ValueError, match="no row"):
        rollout(ClinicianAdapter.from_true_patients(tp.iloc[:1]), env, ids)
