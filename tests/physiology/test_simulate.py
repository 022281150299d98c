"""The closed-loop engine, the 30-s true-patient stepper, scenarios, the clinician."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from vdmadrl.physiology.clinician import ClinicianPolicy, ClinicianStyle, SyntheticClinician
from vdmadrl.physiology.patient import PatientCohort, sample_cohort
from vdmadrl.physiology.pk import PKSystem, pk_params
from vdmadrl.physiology.simulate import (
    SIGNALS_30S,
    SIM_OUTPUTS,
    Scenario,
    TruePatientDynamics,
    TruePatientSim,
    cohort_statistics,
    simulate_cases,
)
from vdmadrl.physiology.timeline import load_cohort_summary, sample_timelines
from vdmadrl.signals import NEXT_STATE


def _timeline(n: int, *, induction=120.0, intubation=360.0, opstart=1200.0, opend=2400.0,
              aneend=3000.0, caseend=3120.0) -> pd.DataFrame:
    return pd.DataFrame({"casestart": 0.0, "induction": induction, "intubation": intubation,
                         "opstart": opstart, "opend": opend, "aneend": aneend,
                         "caseend": caseend, "anestart": -300.0}, index=range(n))


@pytest.fixture(scope="module")
def small():
    """Four short cases, simulated once for several tests."""
    summary = load_cohort_summary()
    rng = np.random.default_rng(0)
    cohort = sample_cohort(summary, "general", 4, rng)
    frame = cohort.to_frame()
    frame["c50p_drift_sd"] = 0.0  # so that a replay from another seed has the same physiology
    cohort = PatientCohort.from_frame(frame)
    scenario = Scenario.sample(_timeline(4), rng)
    style = ClinicianStyle.sample(4, rng)
    res = simulate_cases(cohort, scenario, style, seed=3)
    return cohort, scenario, style, res


def test_outputs_shapes_ranges_and_nan_after_caseend(small):
    cohort, scenario, style, res = small
    T = len(res["t_s"])
    assert T == 3120 and set(SIM_OUTPUTS) <= set(res)
    for k in SIM_OUTPUTS:
        assert res[k].shape == (4, T) and res[k].dtype == np.float32
    ind = int(scenario.induction_s[0])
    assert np.all(res["ppf_rate"][:, :ind] == 0) and np.all(res["ppf_ct"][:, :ind] == 0)
    assert np.all(res["rr"][:, :int(scenario.intubation_s[0])] == 0)
    assert np.all((res["bis"] >= 0) & (res["bis"] <= 100))
    assert res["ppf_rate"].max() <= 1200 and res["rftn_rate"].max() <= 1200
    # cumulative volume integrates the rate (mL/h held for 1 s)
    np.testing.assert_allclose(res["ppf_vol"][:, -1],
                               res["ppf_rate"][:, :-1].astype(np.float64).sum(1) / 3600,
                               rtol=1e-4)
    # CT moves in clinical steps
    ct = res["ppf_ct"]
    assert np.allclose(ct * 2, np.round(ct * 2))
    short = scenario.take(np.array([0]))
    assert len(short) == 1


def test_same_seed_same_cases(small):
    cohort, scenario, style, res = small
    sub = np.array([1, 2])
    again = simulate_cases(cohort.take(sub), scenario.take(sub), style.take(sub), seed=3,
                           duration_s=600)
    other = simulate_cases(cohort.take(sub), scenario.take(sub), style.take(sub), seed=3,
                           duration_s=600)
    for k in SIM_OUTPUTS:
        np.testing.assert_array_equal(again[k], other[k])
    noisy = simulate_cases(cohort.take(sub), scenario.take(sub), style.take(sub), seed=4,
                           duration_s=600)
    assert not np.array_equal(noisy["bis"], again["bis"])
    np.testing.assert_array_equal(noisy["bt"], again["bt"])  # exogenous, no noise


def test_true_patient_sim_replays_the_1s_engine(small):
    # Doses of the 1-s closed loop, summed per 30 s, replayed on the same patients at 30-s
    # steps: the same physiology to within what 30-s averaging of the rate changes.
    cohort, scenario, style, res = small
    vol_p = res["ppf_vol"].astype(np.float64)
    vol_r = res["rftn_vol"].astype(np.float64)
    n = (vol_p.shape[1] - 1) // 30
    sim = TruePatientSim(cohort, scenario, dt_s=30.0, noise=False, seed=0)
    obs = sim.reset(0.0)
    assert tuple(obs) == SIGNALS_30S == NEXT_STATE
    err = {k: [] for k in ("bis", "mbp", "hr", "ppf_ce", "rftn_ce")}
    ref = {"bis": "bis_true", "mbp": "mbp_true", "hr": "hr_true", "ppf_ce": "ppf_ce",
           "rftn_ce": "rftn_ce"}
    for j in range(n - 1):
        k0, k1 = 30 * j, 30 * (j + 1)
        obs = sim.step(vol_p[:, k1] - vol_p[:, k0], vol_r[:, k1] - vol_r[:, k0])
        for name in err:
            err[name].append(np.abs(obs[name] - res[ref[name]][:, k1]))
    err = {k: np.array(v) for k, v in err.items()}
    assert np.quantile(err["bis"], 0.95) < 1.0 and np.max(err["bis"]) < 6.0
    assert np.quantile(err["mbp"], 0.95) < 0.5 and np.max(err["mbp"]) < 3.0
    assert np.max(err["hr"]) < 1.0
    # the displayed Ce: 30-s averaging only matters within a minute of a bolus
    for k in ("ppf_ce", "rftn_ce"):
        assert np.median(err[k]) < 0.01 and np.quantile(err[k], 0.95) < 0.15, k
    assert np.allclose(obs["bt"], res["bt"][:, 30 * (n - 1)], atol=1e-4)
    assert np.array_equal(obs["rr"], res["rr"][:, 30 * (n - 1)])


def test_displayed_bis_noise_is_the_monitor_smoothed_noise_at_any_step():
    summary = load_cohort_summary()
    n = 4000
    cohort = sample_cohort(summary, "general", n, np.random.default_rng(4))
    dyn = TruePatientDynamics(cohort, Scenario.neutral(n))
    zero = np.zeros(n)
    ends = []
    for dt, steps in ((1.0, 60), (30.0, 2)):
        state = dyn.initial_state(np.random.default_rng(8))
        start = state.noise[:, 0].copy()
        for _ in range(steps):
            dyn.advance(state, dt, zero, zero, np.random.default_rng(int(dt) + _))
        ends.append((start, state.noise[:, 0]))
    shown = 4.0 * np.sqrt(20.0 / 35.0)  # raw SD 4, tau 20 s, 15-s smoothing: ~3.0
    for start, end in ends:
        assert start.std() == pytest.approx(shown, rel=0.05)
        assert end.std() == pytest.approx(shown, rel=0.05)
        acf60 = (20 * np.exp(-60 / 20) - 15 * np.exp(-60 / 15)) / 5
        assert np.corrcoef(start, end)[0, 1] == pytest.approx(acf60, abs=0.05)


def test_true_patient_sim_display_is_the_nominal_model():
    summary = load_cohort_summary()
    cohort = sample_cohort(summary, "thoracic", 3, np.random.default_rng(8))
    sim = TruePatientSim(cohort, dt_s=30.0, seed=1)
    obs = sim.reset()
    assert obs["rr"].tolist() == [12.0] * 3 and np.all(obs["ppf_cp"] == 0)
    doses = np.array([[6.0, 0.5], [2.0, 0.3], [1.0, 0.2], [0.0, 0.0]])
    for ppf_ml, rftn_ml in doses:
        obs = sim.step(np.full(3, ppf_ml), np.full(3, rftn_ml))
    nominal = PKSystem(pk_params("schnider", cohort.covariates))
    u = np.repeat(doses[:, 0][None, :] * 20.0 / 30.0, 3, axis=0)
    cp, ce, _ = nominal.simulate(u, dt_s=30.0)
    np.testing.assert_allclose(obs["ppf_cp"], cp[:, -1])
    np.testing.assert_allclose(obs["ppf_ce"], ce[:, -1])
    assert np.all(obs["bis"] < 90)  # 140 mg of propofol puts anyone to sleep
    with pytest.raises(ValueError, match=">= 0"):
        sim.step(np.full(3, -1.0), np.zeros(3))
    with pytest.raises(RuntimeError, match="reset"):
        TruePatientSim(cohort).step(np.zeros(3), np.zeros(3))


def test_scenario_frame_round_trip(tmp_path):
    rng = np.random.default_rng(2)
    tl = sample_timelines(load_cohort_summary(), "general", 20, rng)
    scn = Scenario.sample(tl, rng)
    path = tmp_path / "scn.parquet"
    scn.to_frame().to_parquet(path)
    back = Scenario.from_frame(pd.read_parquet(path))
    for t in (0.0, 1000.0, 3000.0, 9000.0):
        from vdmadrl.physiology.pd import stimulus_intensity, ventilator_rr
        np.testing.assert_allclose(stimulus_intensity(back.events, t),
                                   stimulus_intensity(scn.events, t))
        rr_kw = lambda s: dict(on_s=s.rr_on_s, off_s=s.rr_off_s, change_s=s.rr_change_s,  # noqa: E731
                               rr_set=s.rr_set)
        np.testing.assert_array_equal(ventilator_rr(t, **rr_kw(back)),
                                      ventilator_rr(t, **rr_kw(scn)))
    np.testing.assert_array_equal(back.opstart_s, scn.opstart_s)
    with pytest.raises(ValueError, match="timeline must satisfy"):
        Scenario.sample(_timeline(2, opstart=100.0), rng)


def test_true_patients_and_scenarios_go_together_in_one_frame(small, tmp_path):
    cohort, scenario, _, _ = small
    df = pd.concat([cohort.to_frame(), scenario.to_frame()], axis=1)
    df.to_parquet(tmp_path / "true_patients.parquet")
    back = pd.read_parquet(tmp_path / "true_patients.parquet")
    c2, s2 = PatientCohort.from_frame(back), Scenario.from_frame(back)
    a = TruePatientSim(cohort, scenario, seed=5, noise=False)
    b = TruePatientSim(c2, s2, seed=5, noise=False)
    oa, ob = a.reset(), b.reset()
    for _ in range(20):
        oa, ob = a.step(np.full(4, 1.5), np.full(4, 0.2)), b.step(np.full(4, 1.5),
                                                                   np.full(4, 0.2))
    for k in SIGNALS_30S:
        np.testing.assert_array_equal(oa[k], ob[k])


# ---------------------------------------------------------------------------- clinician


def _style(n=1, **over):
    s = ClinicianStyle.sample(n, np.random.default_rng(0)).to_frame()
    for k, v in over.items():
        s[f"clin_{k}"] = v
    return ClinicianStyle.from_frame(s)


def test_clinician_schedule_and_titration_on_scripted_monitors():
    st = _style(ppf_induction_ct=5.0, rftn_induction_ct=3.0, rftn_intubation_ct=4.5,
                ppf_maintenance_ct=3.5, rftn_maintenance_ct=2.5, rftn_incision_boost=1.0,
                intubation_lead_s=60.0, post_intubation_s=120.0, incision_lead_s=120.0,
                titrate_after_s=180.0, bis_low=40.0, bis_high=60.0, react_high_s=60.0,
                react_low_s=240.0, react_map_s=120.0, refractory_s=300.0, rftn_step=0.5,
                map_low=65.0, map_high=110.0, hr_high=100.0, stop_before_aneend_s=600.0,
                rftn_stop_delay_s=120.0)
    clin = SyntheticClinician(st, induction_s=100.0, intubation_s=400.0, opstart_s=1200.0,
                              opend_s=5000.0, aneend_s=6000.0)
    log = {}
    for t in range(0, 6100, 5):
        # awake, asleep in range, too light (70), too deep (30), in range again
        bis = (95.0 if t < 200 else 50.0 if t < 1500 else 70.0 if t < 2400 else 30.0
               if t < 3000 else 50.0)
        mbp = 55.0 if 3600 <= t < 4200 else 80.0
        log[t] = clin.act(float(t), np.array([bis]), np.array([mbp]), np.array([70.0]), 5.0)
    p = {t: v[0][0] for t, v in log.items()}
    r = {t: v[1][0] for t, v in log.items()}
    assert p[95] == 0 and p[100] == 5.0 and r[100] == 3.0
    assert r[340] == 4.5  # raised 60 s before intubation
    assert p[520] == 3.5 and r[520] == 2.5  # maintenance after intubation
    assert r[1080] == 3.5  # incision boost 120 s before opstart
    # BIS 70 from 1500 s: the view crosses 60 within ~15 s, +1.0 (BIS > 70 is not > 70)
    # after 60 s, then +0.5 every 300 s (refractory) while it stays light
    first_up = min(t for t in p if t >= 1500 and p[t] > 3.5)
    assert 1560 <= first_up <= 1600 and p[first_up] == 4.0
    assert p[2395] > 4.0
    # too deep from 2400 s: decreases after 240 s, in 0.5 steps
    first_down = min(t for t in p if t > 2400 and p[t] < p[2395])
    assert 2640 <= first_down <= 2700 and p[2395] - p[first_down] == 0.5
    # low MAP from 3600 s: remifentanil down by one step after ~120 s
    assert r[3590] - r[3800] == 0.5
    # emergence: propofol off 600 s before aneend, remifentanil 120 s later
    assert p[5395] > 0 and p[5400] == 0 and r[5515] > 0 and r[5520] == 0
    for v in p.values():
        assert v * 2 == round(v * 2)


def test_clinician_policy_replays_on_the_true_patient():
    summary = load_cohort_summary()
    rng = np.random.default_rng(11)
    cohort = sample_cohort(summary, "general", 6, rng)
    scn = Scenario.sample(_timeline(6), rng)
    st = ClinicianStyle.sample(6, rng)
    clin = SyntheticClinician(st, induction_s=scn.induction_s, intubation_s=scn.intubation_s,
                              opstart_s=scn.opstart_s, opend_s=scn.opend_s,
                              aneend_s=scn.aneend_s)
    policy = ClinicianPolicy(clin, cohort.covariates)
    sim = TruePatientSim(cohort, scn, dt_s=30.0, seed=2)
    obs = sim.reset()
    bis = []
    for j in range(2400 // 30):
        ppf_ml, rftn_ml = policy.act(30.0 * j, obs["bis"], obs["mbp"], obs["hr"], 30.0)
        assert np.all(ppf_ml >= 0) and np.all(ppf_ml <= 10.0 + 1e-9)  # 1200 mL/h x 30 s
        obs = sim.step(ppf_ml, rftn_ml)
        bis.append(obs["bis"])
    # the sim's display (rate averaged over 30 s) agrees with the pumps' own (1-s rates)
    np.testing.assert_allclose(obs["ppf_ce"], policy.ppf_pump.ce, rtol=0.02, atol=0.02)
    np.testing.assert_allclose(obs["rftn_ce"], policy.rftn_pump.ce, rtol=0.02, atol=0.02)
    bis = np.array(bis)
    assert np.all(bis[:3].min(axis=0) > 80)  # awake before induction (120 s)
    assert np.median(bis[30:80]) < 60  # asleep during surgery
    assert np.mean((bis[30:80] >= 35) & (bis[30:80] <= 65)) > 0.7


# ---------------------------------------------------------------------------- calibration


def _calibration(department: str, n: int, seed: int):
    summary = load_cohort_summary()
    rng = np.random.default_rng(seed)
    r1, r2, r3, r4 = rng.spawn(4)
    tl = sample_timelines(summary, department, n, r1)
    tl["caseend"] = np.minimum(tl["caseend"], tl["opstart"] + 3 * 3600)
    tl["opend"] = np.minimum(tl["opend"], tl["caseend"] - 1200)
    tl["aneend"] = np.minimum(tl["aneend"], tl["caseend"] - 60)
    tl["opend"] = np.maximum(tl["opend"], tl["opstart"] + 600)
    tl["aneend"] = np.maximum(tl["aneend"], tl["opend"] + 300)
    tl["caseend"] = np.maximum(tl["caseend"], tl["aneend"] + 60)
    cohort = sample_cohort(summary, department, n, r2)
    scn = Scenario.sample(tl, r3)
    res = simulate_cases(cohort, scn, ClinicianStyle.sample(n, r4), seed=seed)
    return cohort_statistics(res, scn, cohort)


def _check_vitaldb_like(st: pd.DataFrame):
    med = st.median()
    assert np.mean(st["induction_s"] <= 360) > 0.8  # BIS <= 60 within ~5 min of induction
    assert 40 <= med["bis_maint_median"] <= 50
    assert 0.6 <= st["bis_in_40_60"].mean() <= 0.8
    assert 0.20 <= med["map_fall"] <= 0.35
    assert 65 <= med["map_maint_median"] <= 95 and st["map_in_65_95"].mean() > 0.6
    assert 55 <= med["hr_maint_median"] <= 85
    assert 4 <= med["ppf_mg_kg_h"] <= 8
    assert 0.08 <= med["rftn_ug_kg_min"] <= 0.17


def test_calibration_smoke():
    st = _calibration("general", 12, seed=21)
    assert np.mean(st["induction_s"] <= 420) > 0.7
    assert 35 <= st["bis_maint_median"].median() <= 55
    assert 3 <= st["ppf_mg_kg_h"].median() <= 10


@pytest.mark.slow
@pytest.mark.parametrize("department", ["general", "thoracic"])
def test_calibration_matches_vitaldb(department):
    _check_vitaldb_like(_calibration(department, 200, seed=7))


def test_stimulation_raises_bis_map_hr_and_remifentanil_blunts_it():
    summary = load_cohort_summary()
    base = sample_cohort(summary, "general", 1, np.random.default_rng(3)).to_frame()
    base["c50p_drift_sd"] = 0.0
    cohort = PatientCohort.from_frame(pd.concat([base] * 4, ignore_index=True))
    n = 4
    quiet = Scenario.neutral(n)
    stim = Scenario.neutral(n).to_frame()
    stim["scn_ev_onset_s"] = [[1800.0]] * n  # one laryngoscopy-sized stimulus at 30 min
    stim["scn_ev_duration_s"] = [[300.0]] * n
    stim["scn_ev_amplitude"] = [[1.0]] * n
    stim["scn_ev_tau_on_s"] = [[15.0]] * n
    stim["scn_ev_tau_off_s"] = [[150.0]] * n
    stim = Scenario.from_frame(stim)
    ppf = np.array([6.0] + [0.2] * 200)  # mL per 30 s: 120 mg bolus, then 480 mg/h
    rftn_lo, rftn_hi = 0.02, 0.3  # 0.8 vs 12 ug/min: ~0.4 vs ~5.5 ng/mL
    out = {}
    for name, scn in (("quiet", quiet), ("stim", stim)):
        sim = TruePatientSim(cohort, scn, noise=False)
        sim.reset()
        for k in range(65):  # to 32.5 min: 2.5 min into the stimulus
            r = np.array([rftn_lo, rftn_lo, rftn_hi, rftn_hi])
            obs = sim.step(np.full(n, ppf[k]), r)
        out[name] = obs
    d = {k: out["stim"][k] - out["quiet"][k] for k in ("bis", "mbp", "hr")}
    for k in d:  # patients 0, 1: little remifentanil; 2, 3: a lot
        assert np.all(d[k][:2] > 0), k
        assert np.all(d[k][2:] < 0.6 * d[k][:2]), k
    assert d["bis"][0] > 4 and d["mbp"][0] > 0.1 * out["quiet"]["mbp"][0] and d["hr"][0] > 5
