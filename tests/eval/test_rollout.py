"""Rollouts: the tidy frame, agreement with the training env, human experience, adapters."""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import numpy as np
import pandas as pd
import pytest
from evalkit import ConstantLevels, FakeDynamics

from vdmadrl.eval.policies import PolicyMeta
from vdmadrl.eval.rollout import (
    FRAME_COLUMNS,
    concat_frames,
    evaluate_policies,
    human_frame,
    rollout,
    validate_frame,
)
from vdmadrl.signals import NEXT_STATE
from vdmadrl.sim.dynamics import TruePatientDynamics
from vdmadrl.sim.env import BatchedAnesthesiaEnv
from vdmadrl.sim.reward import gaussian_bis_reward
from vdmadrl.sim.spaces import NO_PREVIOUS_ACTION


class ConstantMl:
    output = "ml"

    def __init__(self, ppf, rftn):
        self.ppf, self.rftn = ppf, rftn
        self.meta = PolicyMeta("const_ml")

    def reset(self, obs):
        pass

    def act(self, obs):
        return np.tile([[self.ppf, self.rftn]], (obs.batch_size, 1)).astype(float)


def test_frame_schema_lengths_and_reward(fake_env, tiny_df):
    f = rollout(ConstantLevels(2, 1), fake_env, batch_size=4)
    assert list(f.columns) == list(FRAME_COLUMNS)
    n = tiny_df.groupby("caseid")["step"].agg(lambda s: s.max() - s.min())
    got = f.groupby("caseid").size()
    pd.testing.assert_series_equal(got, (n + 1).rename(None), check_names=False)
    last = f.groupby("caseid").tail(1)
    assert last[["ppf_dose", "rftn_dose", "reward"]].isna().all().all()
    body = f.drop(last.index)
    assert np.allclose(body["ppf_dose"], 1.0) and np.allclose(body["rftn_dose"], 0.3)
    # reward of step k = r(BIS at k+1); volumes add the doses
    for _, g in f.groupby("caseid"):
        b = g["bis"].to_numpy()
        np.testing.assert_allclose(g["reward"].to_numpy()[:-1], gaussian_bis_reward(b[1:]))
        np.testing.assert_allclose(g["ppf_vol"].to_numpy(), 1.0 * np.arange(len(g)))
        assert np.allclose(np.diff(g["t_s"]), 30.0)
    t0 = tiny_df.sort_values("step").groupby("caseid")["t_s"].first()
    first = f.groupby("caseid").head(1).set_index("caseid")["t_s"]
    pd.testing.assert_series_equal(first, t0, check_names=False)
    assert set(f["department"]) <= {"general", "thoracic"}
    assert (f["weight"] > 0).all()


def test_matches_the_training_env_step_by_step(fake_env, tiny_df, levels):
    """The rollout records BatchedAnesthesiaEnv.step itself: same states, doses and rewards
    as a training-style loop over a separate env of the same pieces."""
    ids = fake_env.cases.caseid[:3]
    env = BatchedAnesthesiaEnv(FakeDynamics(), fake_env.cases, fake_env.encoder, levels,
                               batch_size=3)
    env.reset(ids)
    rng = np.random.default_rng(0)
    acts, states, rewards = [], [env.state_raw.copy()], []
    while not env.done:
        a = rng.integers(0, levels.n_levels, size=(3, 2))
        _, r, _, _, info = env.step(a)
        acts.append(a)
        states.append(info["state_raw"])
        rewards.append(np.where(info["active"], r, np.nan))

    class Scripted(ConstantLevels):
        def act(self, obs):
            return acts[int(obs.step[0])]

    f = rollout(Scripted(), fake_env, ids, batch_size=3)
    for b, cid in enumerate(ids):
        g = f[f["caseid"] == cid].sort_values("step")
        h = len(g)
        sim = np.array([s[b] for s in states[:h]])
        cols = [fake_env.encoder.names.index(c) for c in NEXT_STATE]
        np.testing.assert_allclose(g[list(NEXT_STATE)].to_numpy(), sim[:, cols], rtol=1e-12)
        np.testing.assert_allclose(g["reward"].to_numpy()[:-1],
                                   np.array(rewards)[: h - 1, b], rtol=1e-6)
        np.testing.assert_allclose(g["ppf_dose"].to_numpy()[:-1],
                                   levels.ml[0, np.array(acts)[: h - 1, b, 0]])


def test_doses_and_levels_are_one_transition(fake_env, levels):
    """step_doses(levels.doses(a)) is step(a): the same states and rewards, and the previous
    action it reports is the level (the nearest level of a dose in mL); both start from
    NO_PREVIOUS_ACTION after reset."""
    ids = fake_env.cases.caseid[:3]
    a_env, d_env = fake_env.with_batch_size(3), fake_env.with_batch_size(3)
    a_env.reset(ids)
    d_env.reset(ids)
    assert (a_env.last_actions == NO_PREVIOUS_ACTION).all()
    assert (d_env.last_actions == NO_PREVIOUS_ACTION).all()
    rng = np.random.default_rng(1)
    while not a_env.done:
        a = rng.integers(0, levels.n_levels, size=(3, 2))
        sa, ra, _, ta, ia = a_env.step(a)
        sd, rd, _, td, idd = d_env.step_doses(levels.doses(a))
        np.testing.assert_array_equal(sa, sd)
        np.testing.assert_array_equal(ra, rd)
        np.testing.assert_array_equal(ta, td)
        np.testing.assert_array_equal(ia["state_raw"], idd["state_raw"])
        act = ia["active"]
        np.testing.assert_array_equal(ia["last_actions"][act], a[act])
        np.testing.assert_array_equal(idd["last_actions"][act], a[act])


def test_agents_see_no_previous_action_at_the_first_step(fake_env):
    """The previous action an evaluated policy sees at step 0 is the env's convention, the
    same that online training and the offline transitions feed (level 0)."""
    seen = []

    class Spy(ConstantLevels):
        def act(self, obs):
            seen.append(obs.last_actions.copy())
            return super().act(obs)

    rollout(Spy(2, 1), fake_env, fake_env.cases.caseid[:2])
    np.testing.assert_array_equal(seen[0], NO_PREVIOUS_ACTION)
    np.testing.assert_array_equal(seen[1], [[2, 1], [2, 1]])


def test_ml_doses_are_clipped_and_batches_do_not_matter(fake_env):
    f = rollout(ConstantMl(25.0, -1.0), fake_env)
    body = f.dropna(subset=["ppf_dose"])
    assert body["ppf_dose"].max() == pytest.approx(10.0)     # 1200 mL/h over 30 s
    assert body["rftn_dose"].min() == 0.0
    a = rollout(ConstantMl(0.4, 0.2), fake_env, batch_size=2)
    b = rollout(ConstantMl(0.4, 0.2), fake_env, batch_size=64)
    pd.testing.assert_frame_equal(a, b)


def test_bad_policy_output_is_rejected(fake_env):
    class Floats(ConstantLevels):
        def act(self, obs):
            return np.zeros((obs.batch_size, 2))

    class NaNs(ConstantMl):
        def act(self, obs):
            return np.full((obs.batch_size, 2), np.nan)

    with pytest.raises(ValueError, match="integer"):
        rollout(Floats(), fake_env)
    with pytest.raises(ValueError, match="non-finite"):
        rollout(NaNs(0, 0), fake_env)
    with pytest.raises(ValueError, match="duplicates"):
        rollout(ConstantMl(0, 0), fake_env, [1, 1])


def test_human_frame_is_the_record():
    rows = []
    for cid, steps in ((7, [3, 4, 5, 7]), (9, [0, 1, 2])):
        for k, s in enumerate(steps):
            rows.append({"caseid": cid, "step": s, "t_s": 30.0 * s + 5, "department": "thoracic",
                         "age": 50.0, "sex": 1.0, "weight": 70.0, "height": 175.0,
                         "bis": 90.0 - 10 * k, "mbp": 80.0, "hr": 70.0, "bt": 36.5, "rr": 12.0,
                         "ppf_cp": 0.5 * k, "ppf_ce": 0.4 * k, "rftn_cp": 1.0, "rftn_ce": 1.0,
                         "ppf_vol": 2.0 + k, "rftn_vol": 0.2 * k, "ppf_dose": 1.0,
                         "rftn_dose": 0.2, "split": "test"})
    df = pd.DataFrame(rows)
    h = human_frame(df)
    g = h[h["caseid"] == 7]
    assert list(g["step"]) == [0, 1, 2, 4]                   # the gap is kept, counted from 0
    assert list(g["ppf_vol"]) == [0.0, 1.0, 2.0, 3.0]        # from the first record
    r = g["reward"].to_numpy()
    np.testing.assert_allclose(r[:2], gaussian_bis_reward(np.array([80.0, 70.0])))
    assert np.isnan(r[2]) and np.isnan(r[3])                 # before the gap, and the last
    assert np.isnan(g["ppf_dose"].iloc[-1]) and g["ppf_dose"].iloc[0] == 1.0
    assert set(h["env"]) == {"recorded"} and set(h["policy"]) == {"human"}
    assert list(g["t_s"]) == [95.0, 125.0, 155.0, 215.0]
    with pytest.raises(ValueError, match="not in the dataset"):
        human_frame(df, [7, 11])


def test_evaluate_policies_same_cases_everywhere(fake_env, tiny_df):
    ids = fake_env.cases.caseid[:3]
    true = BatchedAnesthesiaEnv(FakeDynamics(ec50=4.0), fake_env.cases, fake_env.encoder,
                                fake_env.levels, batch_size=1)
    f = evaluate_policies([ConstantMl(0.3, 0.1), ConstantLevels(1, 1)],
                          {"learned": fake_env, "true": true}, tiny_df, ids)
    got = f.groupby(["policy", "env"])["caseid"].agg(lambda c: tuple(sorted(set(c))))
    assert set(got.index) == {("human", "recorded"), ("const_ml", "learned"),
                              ("const_ml", "true"), ("const", "learned"), ("const", "true")}
    assert all(v == tuple(sorted(ids)) for v in got)
    a = f[(f["policy"] == "const_ml") & (f["env"] == "learned")]["bis"].to_numpy()
    b = f[(f["policy"] == "const_ml") & (f["env"] == "true")]["bis"].to_numpy()
    assert not np.allclose(a, b)                               # two different patients


def test_validate_frame_names_the_problem(fake_env):
    f = rollout(ConstantMl(0.1, 0.1), fake_env, [1, 2])
    with pytest.raises(ValueError, match="missing columns"):
        validate_frame(f.drop(columns=["reward"]))
    with pytest.raises(ValueError, match="env must be"):
        validate_frame(f.assign(env="simulated"))
    with pytest.raises(ValueError, match="duplicate rows"):
        concat_frames([f, f])


class FakeBatchSim:
    """A TruePatientSim-like batched simulator with a clock per patient (records what it is
    given)."""

    made: ClassVar[list] = []

    def __init__(self, case_ids):
        self.case_ids = case_ids
        FakeBatchSim.made.append(self)

    def reset(self, start_s, *, rng):
        n = len(self.case_ids)
        self.t = np.array(start_s, dtype=float)
        assert self.t.shape == (n,)
        self.x = np.zeros(n)
        return {**{k: np.full(n, 1.0) for k in NEXT_STATE}, "bis": np.full(n, 97.0)}

    def step(self, ppf_ml, rftn_ml):
        self.t += 30.0
        self.x = self.x + ppf_ml
        n = len(self.case_ids)
        return {**{k: np.full(n, 1.0) for k in NEXT_STATE}, "bis": 97.0 - self.x,
                "rr": self.t.copy()}


def test_true_patient_env_starts_at_each_case_record_time(fake_env):
    """With the sim's TruePatientDynamics: the initial state is the simulator's, and each
    case's clock starts at its own first record (CaseTable.t0_s)."""
    FakeBatchSim.made = []
    ids = fake_env.cases.caseid[:4]
    t0 = fake_env.cases.t0_s.copy()
    t0[fake_env.cases.index_of(ids)] = [0.0, 0.0, 60.0, 0.0]
    cases = dataclasses.replace(fake_env.cases, t0_s=t0)
    env = BatchedAnesthesiaEnv(TruePatientDynamics(lambda c, rng: FakeBatchSim(c)), cases,
                               fake_env.encoder, fake_env.levels, batch_size=1)
    f = rollout(ConstantMl(1.0, 0.0), env, ids, env_name="true")
    assert [len(s.case_ids) for s in FakeBatchSim.made] == [4]   # one simulator, 4 clocks
    for cid in ids:
        g = f[f["caseid"] == cid].sort_values("step")
        assert g["bis"].iloc[0] == 97.0                       # the simulator's initial state
        np.testing.assert_allclose(g["bis"].to_numpy(), 97.0 - np.arange(len(g)))
        start = t0[cases.index_of([cid])[0]]
        np.testing.assert_allclose(g["rr"].to_numpy()[1:], start + 30.0 * g["step"][1:])
        np.testing.assert_allclose(g["t_s"].to_numpy(), start + 30.0 * g["step"])
    assert set(f["env"]) == {"true"}


def test_with_the_physiology_true_patient():
    sim_mod = pytest.importorskip("vdmadrl.physiology.simulate")
    patient = pytest.importorskip("vdmadrl.physiology.patient")
    from evalkit import tiny_dataset

    from vdmadrl.sim.env import CaseTable
    from vdmadrl.sim.spaces import ActionLevels, fit_state_encoder

    df = tiny_dataset(3, (8, 10), seed=5)
    cases = CaseTable.from_dataset(df)
    cov_rows = df.groupby("caseid").head(1).set_index("caseid")
    from vdmadrl.physiology.covariates import Covariates

    def make_sim(case_ids, rng):
        r = cov_rows.loc[case_ids]
        cov = Covariates(age=r["age"].to_numpy(), weight=r["weight"].to_numpy(),
                         height=r["height"].to_numpy(), sex=r["sex"].to_numpy())
        cohort = patient.true_patients(cov, rng, department="general")
        return sim_mod.TruePatientSim(cohort, noise=False)

    env = BatchedAnesthesiaEnv(TruePatientDynamics(make_sim), cases,
                               fit_state_encoder(df, split=None),
                               ActionLevels(ml=np.array([[0.0, 1.0], [0.0, 0.5]])), batch_size=1)
    f = rollout(ConstantMl(2.0, 0.3), env, env_name="true")
    assert f["bis"].iloc[0] > 80                              # awake at the first record
    g = f.groupby("caseid")
    assert (g["bis"].last() < g["bis"].first() - 10).all()   # 40 mg/30 s of propofol acts
    assert (g["ppf_ce"].last() > 0.5).all()


def test_case_ids_repeat_across_departments(fake_env):
    """A synthetic cohort numbers its cases from 1 in every department: the same case id in
    two departments is two cases, a repeat within one department is an error."""
    f = rollout(ConstantMl(0.1, 0.1), fake_env, [1])
    other = f.assign(department="thoracic" if f["department"].iloc[0] != "thoracic" else "general")
    both = concat_frames([f, other])
    assert both["department"].nunique() == 2
    with pytest.raises(ValueError, match="duplicate rows"):
        concat_frames([f, f])
