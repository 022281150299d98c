"""Domain randomization: fresh virtual patients per reset, never a test patient, mixed sources."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from vdmadrl.signals import STATE, STEP_S
from vdmadrl.sim.env import BatchedAnesthesiaEnv, CaseTable
from vdmadrl.sim.randomized import MixedDynamics, RandomizedPatientDynamics, fit_timelines
from vdmadrl.sim.spaces import ActionLevels, StateEncoder
from vdmadrl.sim.toy import toy_dataset

BIS = STATE.index("bis")
COV = [STATE.index(n) for n in ("age", "sex", "weight", "height")]
ENC = StateEncoder("minmax", offset=np.zeros(15), scale=np.ones(15))
LV = ActionLevels(np.array([[0.0, 0.5, 3.0], [0.0, 0.1, 0.3]]))


@pytest.fixture(scope="module")
def train() -> pd.DataFrame:
    df = toy_dataset(10, (20, 40), seed=1)
    return df[df["split"] == "train"]


def run(dyn, cases, seed, n_slots=None, acts=(2, 1)):
    """Reset all (or the first ``n_slots``) cases with ``seed``, dose ``acts`` to the end."""
    ids = cases.caseid[:n_slots]
    env = BatchedAnesthesiaEnv(dyn, cases, ENC, LV, batch_size=len(ids))
    bis = [env.reset(ids, seed=seed)[:, BIS]]
    while not env.done:
        _, _, _, _, info = env.step(np.tile(np.array(acts), (len(ids), 1)))
        bis.append(info["state_raw"][:, BIS])
    return env, np.array(bis)


def params(dyn) -> np.ndarray:
    from vdmadrl.physiology.patient import PARAM_NAMES

    return np.stack([dyn.patients_.params[k] for k in PARAM_NAMES], axis=1)


def test_patients_differ_across_resets_and_reproduce_for_one_seed(train):
    """Reset seed s and run seed r pick the patients: (r, s) twice gives the same patients and
    the same BIS trajectory; another s or another r gives other patients."""
    cases = CaseTable.from_dataset(train)
    dyn = RandomizedPatientDynamics(cases, seed=3)
    _, bis1 = run(dyn, cases, seed=1)
    p1 = params(dyn)
    _, bis1b = run(dyn, cases, seed=1)
    np.testing.assert_array_equal(params(dyn), p1)
    np.testing.assert_array_equal(bis1b, bis1)
    run(dyn, cases, seed=2)
    assert not np.isin(params(dyn), p1).any()  # a new patient for every case and parameter
    other = RandomizedPatientDynamics(cases, seed=4)
    run(other, cases, seed=1)
    assert not np.isin(params(other), p1).any()
    # the patients are within the priors: awake near BIS 95, anaesthetized by the doses
    assert (bis1[0] > 80).all() and (bis1[-1] < 70).all()
    # and the state keeps the case's demographics
    np.testing.assert_array_equal(dyn.patients_.covariates.age, cases.initial_state[:, COV[0]])


def test_never_a_test_patient():
    """A synthetic cohort's true patients are the test patients. Even on their very
    covariates, with the run seed equal to the cohort's seed and over 25 resets, no drawn
    patient has a parameter value of any true patient (equal floats would mean the cohort's
    stream or its table had been reused), and cases the dynamics was not built with are
    refused."""
    from vdmadrl.physiology.patient import PARAM_NAMES
    from vdmadrl.physiology.synth import build_cohort

    _, tp = build_cohort("general", 12, seed=0)
    n = len(tp)
    init = np.zeros((n, 15))
    init[:, COV] = tp[["age", "sex", "weight", "height"]].to_numpy()
    cases = CaseTable(caseid=tp["caseid"].to_numpy(np.int64), initial_state=init,
                      n_steps=np.full(n, 10), department=np.array(["general"] * n),
                      t0_s=np.zeros(n))
    dyn = RandomizedPatientDynamics(cases, seed=0)
    truth = tp[list(PARAM_NAMES)].to_numpy()
    drawn = []
    for s in range(25):
        dyn.reset(cases.caseid, init, cases.t0_s, np.random.default_rng(s))
        drawn.append(params(dyn))
    drawn = np.concatenate(drawn)
    assert drawn.shape == (25 * n, len(PARAM_NAMES))
    for j, name in enumerate(PARAM_NAMES):
        assert not np.isin(drawn[:, j], truth[:, j]).any(), name
    with pytest.raises(ValueError, match="unknown case ids"):
        dyn.reset(np.array([999]), init[:1], np.zeros(1), np.random.default_rng(0))


def test_episodes_last_the_cases_and_the_scenario_fits_them(train):
    """Every episode lasts its case's recorded steps; on the episode's clock (0 at the first
    record) the scenario's caseend is the case's last record (n_steps * 30 s) and its events
    are in order inside the case. Staggered first-record times change nothing: the drawn
    patients and their BIS are those of the same cases starting together."""
    cases = CaseTable.from_dataset(train)
    dyn = RandomizedPatientDynamics(cases, seed=0)
    env, bis = run(dyn, cases, seed=5)
    np.testing.assert_array_equal(env.t, cases.n_steps)
    sc = dyn.scenario_
    end = cases.n_steps * STEP_S
    np.testing.assert_allclose(sc.caseend_s, end)
    assert (sc.induction_s > 0).all()
    assert (sc.induction_s < sc.intubation_s).all() and (sc.opstart_s < sc.opend_s).all()
    assert (sc.aneend_s <= end).all()
    assert (dyn.scenario_.events.amplitude.max(axis=1) > 0).all()  # surgical stimulation
    later = CaseTable(cases.caseid, cases.initial_state, cases.n_steps, cases.department,
                      cases.t0_s + 30.0 * np.arange(len(cases)))
    _, bis_later = run(RandomizedPatientDynamics(later, seed=0), later, seed=5)
    np.testing.assert_array_equal(bis_later, bis)


def test_fit_timelines_picks_the_nearest_span_and_stretches_it():
    """Case: t0 = 60 s, end = 1860 s, span L = 1800 s. Candidates' spans from
    a = max(anestart, 0): 3600 - 0 = 3600 (ratio 2) and 2000 - 100 = 1900 (ratio 1.056):
    the second, stretched by 1800 / 1900. Its opstart 1000 goes to 60 + 900 * 18/19."""
    tl = pd.DataFrame({"anestart": [-100.0, 100.0], "induction": [100.0, 200.0],
                       "intubation": [300.0, 400.0], "opstart": [1000.0, 1000.0],
                       "opend": [3000.0, 1700.0], "aneend": [3500.0, 1900.0],
                       "caseend": [3600.0, 2000.0]})
    out = fit_timelines(tl, np.array([60.0]), np.array([1860.0]))
    assert out["opstart"].item() == pytest.approx(60.0 + 900.0 * 18 / 19)
    assert out["induction"].item() == pytest.approx(60.0 + 100.0 * 18 / 19)
    assert out["caseend"].item() == 1860.0
    with pytest.raises(ValueError, match="end_s must be > t0_s"):
        fit_timelines(tl, np.array([60.0]), np.array([60.0]))
    with pytest.raises(ValueError, match="cannot be split"):
        fit_timelines(tl, np.zeros(3), np.ones(3))


def test_population_covariates_are_drawn_and_shown(train):
    cases = CaseTable.from_dataset(train)
    dyn = RandomizedPatientDynamics(cases, seed=0, covariates="population")
    env = BatchedAnesthesiaEnv(dyn, cases, ENC, LV, batch_size=len(cases))
    env.reset(cases.caseid, seed=0)
    cov = dyn.patients_.covariates
    shown = env.state_raw[:, COV]
    np.testing.assert_array_equal(shown, np.column_stack([cov.age, cov.sex, cov.weight,
                                                          cov.height]))
    assert not np.array_equal(shown, cases.initial_state[:, COV])


def test_bad_arguments_raise(train):
    cases = CaseTable.from_dataset(train)
    with pytest.raises(ValueError, match="covariates"):
        RandomizedPatientDynamics(cases, seed=0, covariates="test")
    with pytest.raises(ValueError, match="seed"):
        RandomizedPatientDynamics(cases, seed=-1)
    odd = CaseTable(cases.caseid, cases.initial_state, cases.n_steps,
                    np.array(["cardiac"] * len(cases), dtype=object), cases.t0_s)
    with pytest.raises(ValueError, match="cardiac"):
        RandomizedPatientDynamics(odd, seed=0)
    with pytest.raises(ValueError, match="physiology_fraction"):
        MixedDynamics(None, None, physiology_fraction=1.5, seed=0)


class Tagged:
    """A dynamics whose step returns its tag (to see which source ran)."""

    def __init__(self, tag: float) -> None:
        self.tag = tag

    def reset(self, case_ids, initial_state, t0_s, rng):
        return initial_state

    def step(self, state_raw, doses_ml):
        return np.full((len(state_raw), 9), self.tag)


@pytest.mark.parametrize("fraction", [0.0, 0.3, 1.0])
def test_mixed_runs_each_source_at_its_share(fraction):
    """Over 1000 resets the physiology share is within 4 binomial SDs of the fraction
    (sqrt(0.3 * 0.7 / 1000) = 0.0145: |share - 0.3| < 0.058); 0 and 1 are exact. Each step
    runs the reset's source, and a run seed repeats its choices."""
    def choices(seed):
        mix = MixedDynamics(Tagged(1.0), Tagged(2.0), physiology_fraction=fraction, seed=seed)
        out = []
        for s in range(1000):
            mix.reset(np.arange(2), np.zeros((2, 15)), np.zeros(2), np.random.default_rng(s))
            tag = mix.step(np.zeros((2, 15)), np.zeros((2, 2)))[0, 0]
            assert tag == (2.0 if mix.source_ == "physiology" else 1.0)
            out.append(mix.source_ == "physiology")
        assert mix.counts_["physiology"] == sum(out)
        return np.array(out)

    c = choices(7)
    assert abs(c.mean() - fraction) < 4 * np.sqrt(fraction * (1 - fraction) / 1000) + 1e-12
    np.testing.assert_array_equal(choices(7), c)
    if 0 < fraction < 1:
        assert not np.array_equal(choices(8), c)


# ------------------------------------------------------------------ end to end

@pytest.fixture(scope="module")
def sim(train):
    from vdmadrl.sim.features import make_pairs
    from vdmadrl.sim.forest import RandomForestPatientModel
    from vdmadrl.sim.simulator import Simulator
    from vdmadrl.sim.spaces import fit_action_levels, fit_state_encoder

    pairs = make_pairs(train)
    model = RandomForestPatientModel(n_estimators=3, random_state=0).fit(pairs.X, pairs.Y)
    return Simulator(model, fit_state_encoder(train, split=None),
                     fit_action_levels(train, 3, split=None), info={"concentrations": "model"})


def test_model_source_is_the_simulators_model(sim, train):
    from vdmadrl.marl.config import TrainConfig
    from vdmadrl.sim.dynamics import ModelDynamics
    from vdmadrl.sim.training import train_dynamics

    dyn = train_dynamics(sim, train, TrainConfig(), seed=0)
    assert type(dyn) is ModelDynamics and dyn.model is sim.model


@pytest.mark.parametrize("source", ["physiology", "mixed"])
def test_tiny_online_run(tmp_path, sim, train, source):
    """Two epochs of the 8 training cases, 4 per round (4 rounds) in the composed env: every
    episode runs its case's length, and mixed uses both sources (seed 0: 2 and 2)."""
    import torch

    from vdmadrl.marl.config import (
        LearnerConfig,
        OnlineConfig,
        TrainConfig,
        TrainEnvConfig,
    )
    from vdmadrl.marl.train import run_training
    from vdmadrl.sim.training import training_env

    torch.set_num_threads(1)
    cfg = TrainConfig(mode="online", seed=0, tensorboard=False,
                      learner=LearnerConfig(agent_hidden=(8,)),
                      online=OnlineConfig(n_epochs=2, batch_size=8, updates_per_case=1,
                                          learning_starts=8, buffer_capacity=1000),
                      env=TrainEnvConfig(source=source, physiology_fraction=0.5))
    env = training_env(sim, train, cfg, batch_size=4, seed=cfg.seed)
    ids = np.unique(train["caseid"].to_numpy())
    res = run_training(cfg, tmp_path, env=env, case_ids=ids)
    assert res.episodes == 2 * len(ids)
    assert res.env_steps == 2 * int(env.cases.n_steps.sum())
    assert res.n_updates > 0
    if source == "mixed":
        assert env.dynamics.counts_["model"] > 0 and env.dynamics.counts_["physiology"] > 0
    else:
        assert isinstance(env.dynamics, RandomizedPatientDynamics)
