"""True-patient cohort: covariates like VitalDB, bounded IIV, DataFrame round trip."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from vdmadrl.physiology.patient import (
    PARAMETERS,
    CohortConfig,
    PatientCohort,
    sample_cohort,
    sample_covariates,
    true_patients,
    typical_values,
)
from vdmadrl.physiology.pk import PKSystem, pk_params
from vdmadrl.physiology.timeline import department_summary, load_cohort_summary


@pytest.fixture(scope="module")
def summary():
    return load_cohort_summary()


@pytest.mark.parametrize("department", ["general", "thoracic"])
def test_covariates_follow_the_cohort_summary(summary, department):
    dep = department_summary(summary, department)
    cov, asa = sample_covariates(summary, department, 20000, np.random.default_rng(1))
    for name in ("age", "weight", "height"):
        x = getattr(cov, name)
        for q, key in ((0.25, "q25"), (0.5, "q50"), (0.75, "q75")):
            assert np.quantile(x, q) == pytest.approx(dep[name][key], rel=0.02), (name, key)
        assert x.min() >= dep[name]["min"] - 0.5 and x.max() <= dep[name]["max"] + 0.5
    corr = dep["corr_age_weight_height"]
    got = np.corrcoef(np.stack([cov.age, cov.weight, cov.height]))
    for i, a in enumerate(("age", "weight", "height")):
        for j, b in enumerate(("age", "weight", "height")):
            assert got[i, j] == pytest.approx(corr[a][b], abs=0.04), (a, b)
    bmi = cov.bmi
    assert np.median(bmi) == pytest.approx(dep["bmi"]["q50"], rel=0.04)
    n_sex = sum(dep["sex_counts"].values())
    assert cov.sex.mean() == pytest.approx(dep["sex_counts"]["M"] / n_sex, abs=0.015)
    # men are taller than women (the latent-score model): ~12 cm in Korean adults
    gap = cov.height[cov.sex == 1].mean() - cov.height[cov.sex == 0].mean()
    assert 8 < gap < 16
    total = sum(dep["asa_counts"].values())
    for k, v in dep["asa_counts"].items():
        assert np.mean(asa == float(k)) == pytest.approx(v / total, abs=0.015), k
    assert asa[cov.age > 70].mean() > asa[cov.age < 45].mean()


def test_every_parameter_1_99_range_within_0_3x_3x_of_typical(summary):
    cov, _ = sample_covariates(summary, "general", 20000, np.random.default_rng(2))
    cohort = true_patients(cov, np.random.default_rng(3))
    typ = typical_values(cov)
    cfg = CohortConfig()
    for spec in PARAMETERS:
        ratio = cohort[spec.name] / typ[spec.name]
        lo, hi = np.quantile(ratio, [0.01, 0.99])
        assert 0.3 <= lo and hi <= 3.0, (spec.name, lo, hi)
        w = spec.omega(cfg)
        if spec.name != "bis_e0":  # E0 is capped at 99
            assert np.std(np.log(ratio)) == pytest.approx(w, rel=0.05, abs=1e-3), spec.name
    # the reading of the published numbers: examples
    omegas = cfg.omegas()
    assert omegas["ppf_v3"] == pytest.approx(0.5 * np.sqrt(0.597))  # ω² 0.597, scaled by 0.5
    assert omegas["bis_c50p"] == pytest.approx(np.sqrt(np.log(1 + 0.182**2)))  # CV 18.2 %
    assert omegas["bis_c50r"] == cfg.omega_cap  # CV 88.8 % is capped
    assert cohort["bis_e0"].max() <= 99.0


def test_true_pk_differs_from_the_pumps_nominal_model(summary):
    cohort = sample_cohort(summary, "general", 200, np.random.default_rng(4))
    cov = cohort.covariates
    rate = np.full((len(cohort), 3600 // 30), 6.0 * cov.weight[0] / 3600)  # ~6 mg/kg/h
    rate[:, :] = (6.0 * cov.weight / 3600)[:, None]
    _, ce_true, _ = PKSystem(cohort.pk("propofol")).simulate(rate, dt_s=30.0)
    _, ce_nom, _ = PKSystem(pk_params("schnider", cov)).simulate(rate, dt_s=30.0)
    rel = ce_true[:, -1] / ce_nom[:, -1]
    assert np.median(np.abs(np.log(rel))) > 0.1  # typically > 10 % apart
    assert 0.5 < np.median(rel) < 2.0


def test_frame_round_trip_and_parquet(summary, tmp_path):
    cohort = sample_cohort(summary, "thoracic", 50, np.random.default_rng(5))
    df = cohort.to_frame()
    assert len(df) == 50 and df["department"].dtype == "string"
    path = tmp_path / "true_patients.parquet"
    df.to_parquet(path)
    back = PatientCohort.from_frame(pd.read_parquet(path))
    for k, v in cohort.params.items():
        np.testing.assert_array_equal(back[k], v)
    for k in ("age", "weight", "height", "sex"):
        np.testing.assert_array_equal(getattr(back.covariates, k), getattr(cohort.covariates, k))
    np.testing.assert_array_equal(back.asa, cohort.asa)
    assert back.hemo == cohort.hemo and back.ppf_model == "eleveld"
    assert list(back.department) == list(cohort.department)
    sub = cohort.take(np.array([3, 7]))
    np.testing.assert_array_equal(sub["ppf_v1"], cohort["ppf_v1"][[3, 7]])
    with pytest.raises(ValueError, match="lacks columns"):
        PatientCohort.from_frame(df.drop(columns=["ppf_v1"]))
    # a cohort file written before the BIS display smoothing existed had none
    old = PatientCohort.from_frame(df.drop(columns=["bis_smoothing_s"]))
    np.testing.assert_array_equal(old["bis_smoothing_s"], 0.0)
    assert np.all(cohort["bis_smoothing_s"] == 15.0)


def test_same_seed_same_cohort(summary):
    a = sample_cohort(summary, "general", 30, np.random.default_rng(9)).to_frame()
    b = sample_cohort(summary, "general", 30, np.random.default_rng(9)).to_frame()
    pd.testing.assert_frame_equal(a, b)
