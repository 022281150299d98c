"""Metrics against hand-computed values (``docs/references.md`` §P7: Varvel 1992; Liu 2006)."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from vdmadrl.eval import metrics as M
from vdmadrl.eval.rollout import FRAME_COLUMNS
from vdmadrl.signals import NEXT_STATE

# BIS 40, 50, 60, 70, 80 at 0, 15, 30, 45, 60 min:
#   PE = -20, 0, 20, 40, 60 %; MDPE = 20; |PE| = 20, 0, 20, 40, 60 -> MDAPE = 20;
#   |PE - 20| = 40, 20, 0, 20, 40 -> wobble = 20;
#   slope of |PE| on t (h): t - 0.5 = -.5,-.25,0,.25,.5; |PE| - 28 = -8,-28,-8,12,32;
#   sum = 4 + 7 + 0 + 3 + 16 = 30; sum (t - 0.5)^2 = 0.625 -> divergence = 48 %/h.
BIS = np.array([40.0, 50.0, 60.0, 70.0, 80.0])
T_S = np.array([0.0, 900.0, 1800.0, 2700.0, 3600.0])


def test_varvel_family_by_hand():
    np.testing.assert_allclose(M.performance_error(BIS), [-20, 0, 20, 40, 60])
    assert M.mdpe(BIS) == pytest.approx(20.0)
    assert M.mdape(BIS) == pytest.approx(20.0)
    assert M.wobble(BIS) == pytest.approx(20.0)
    assert M.divergence(BIS, T_S) == pytest.approx(48.0)
    # %/h -> the same series over 2 h diverges half as fast
    assert M.divergence(BIS, 2 * T_S) == pytest.approx(24.0)


def test_varvel_even_count_and_nan_skipped():
    # PE: -40, -10, (nan), 10, 80 -> median of 4 = 0; |PE| 40,10,10,80 -> 25; wobble 25
    bis = np.array([30.0, 45.0, np.nan, 55.0, 90.0])
    assert M.mdpe(bis) == pytest.approx(0.0)
    assert M.mdape(bis) == pytest.approx(25.0)
    assert M.wobble(bis) == pytest.approx(25.0)
    assert math.isnan(M.mdpe(np.array([np.nan])))
    assert math.isnan(M.divergence(np.array([50.0]), np.array([0.0])))
    with pytest.raises(ValueError, match="same shape"):
        M.divergence(BIS, T_S[:3])


def test_time_in_band_and_map():
    band = M.time_in_band(BIS, dt_s=30.0)
    assert band["in_frac"] == pytest.approx(0.6)          # 40, 50, 60 (bounds inclusive)
    assert band["below_frac"] == 0.0
    assert band["above_frac"] == pytest.approx(0.4)
    assert band["in_min"] == pytest.approx(1.5)           # 3 samples x 30 s
    assert band["above_min"] == pytest.approx(1.0)
    b2 = M.time_in_band(np.array([39.9, 40.0, 60.0, 60.1, np.nan]))
    assert (b2["below_frac"], b2["in_frac"], b2["above_frac"]) == (0.25, 0.5, 0.25)
    frac, mins = M.time_below(np.array([60.0, 64.9, 65.0, 80.0]), 65.0)
    assert (frac, mins) == (0.5, 1.0)                     # strict: 65.0 is not hypotension


def test_drug_use_units():
    # 6 mg/kg/h for 70 kg = 420 mg/h = 21 mL/h of 20 mg/mL = 0.175 mL per 30 s
    assert M.propofol_mg_kg_h(np.full(120, 0.175), 70.0) == pytest.approx(6.0)
    # 4 x 1 mL of 20 mg/mL over 2 min, 80 kg: 80 mg / 80 kg / (1/30 h) = 30 mg/kg/h
    assert M.propofol_mg_kg_h(np.array([1.0, 1.0, 1.0, 1.0, np.nan]), 80.0) == pytest.approx(30.0)
    # 4 x 0.5 mL of 20 ug/mL = 40 ug over 2 min, 80 kg -> 0.25 ug/kg/min
    assert M.remifentanil_ug_kg_min(np.full(4, 0.5), 80.0) == pytest.approx(0.25)
    # 0.15 ug/kg/min for 70 kg = 10.5 ug/min = 0.2625 mL per 30 s
    assert M.remifentanil_ug_kg_min(np.full(10, 0.2625), 70.0) == pytest.approx(0.15)
    with pytest.raises(ValueError, match="weight"):
        M.propofol_mg_kg_h(np.ones(3), 0.0)


def test_cumulative_reward_and_global_score():
    assert M.cumulative_reward(np.array([0.5, 1.0, np.nan])) == pytest.approx(1.5)
    assert math.isnan(M.cumulative_reward(np.array([np.nan])))
    # Liu 2006: (MDAPE + wobble) / fraction in 40-60; (20 + 20) / 0.6
    assert M.global_score(20.0, 20.0, 0.6) == pytest.approx(66.6667, abs=1e-3)
    # on the published scale: MDAPE 12, wobble 9.3 at 82 % in band -> ~26 (Liu 2011)
    assert M.global_score(12.0, 9.3, 0.82) == pytest.approx(25.98, abs=0.01)
    assert math.isnan(M.global_score(10.0, 5.0, 0.0))   # never in 40-60: not defined
    with pytest.raises(ValueError, match="fraction"):
        M.global_score(10.0, 5.0, 82.0)


def test_global_score_median_counts_cases_never_in_band_as_the_worst():
    nan, inf = math.nan, math.inf
    # 10, 30 and a case never in 40-60 (no score; worse than any): the middle one is 30
    assert M.global_score_median([10.0, 30.0, nan], [0.5, 0.4, 0.0]) == (30.0, 3, 1)
    # 10, 20, 30, never: (20 + 30) / 2; a case without BIS (fraction NaN) is left out
    assert M.global_score_median([10.0, 20.0, 30.0, nan, nan],
                                 [0.5, 0.5, 0.5, 0.0, nan]) == (25.0, 4, 1)
    # half or more never in band: the median is not defined (inf)
    assert M.global_score_median([10.0, nan], [0.5, 0.0]) == (inf, 2, 1)
    assert M.global_score_median([10.0, nan, nan], [0.5, 0.0, 0.0]) == (inf, 3, 2)
    # inf, as tables written before the fix stored it, reads as never in band
    assert M.global_score_median([10.0, 20.0, inf], [0.5, 0.5, 0.0]) == (20.0, 3, 1)
    med, n, never = M.global_score_median([nan], [nan])
    assert math.isnan(med) and (n, never) == (0, 0)


def _frame(policy, bis, *, mixer="", mode="", seed=-1, env="learned", caseid=1,
           dose=(1.0, 0.5), weight=80.0, mbp=None, department="general"):
    n = len(bis)
    f = pd.DataFrame({"policy": policy, "mixer": mixer, "mode": mode, "seed": np.int64(seed),
                      "env": env, "department": department, "caseid": np.int64(caseid),
                      "step": np.arange(n, dtype=np.int64), "t_s": 30.0 * np.arange(n)})
    for c in NEXT_STATE:
        f[c] = 1.0
    f["bis"] = bis
    f["mbp"] = 80.0 if mbp is None else mbp
    f["ppf_dose"], f["rftn_dose"] = dose
    f.loc[n - 1, ["ppf_dose", "rftn_dose"]] = np.nan
    f["ppf_vol"] = f["ppf_dose"].fillna(0).cumsum().shift(fill_value=0.0)
    f["rftn_vol"] = f["rftn_dose"].fillna(0).cumsum().shift(fill_value=0.0)
    r = np.exp(-((np.asarray(bis, float) - 50) ** 2) / 800.0)
    f["reward"] = np.append(r[1:], np.nan)
    f["weight"] = weight
    f["seed"] = f["seed"].astype(np.int64)
    return f[list(FRAME_COLUMNS)]


def test_case_metrics_one_row_per_case():
    f = pd.concat([
        _frame("human", BIS, env="recorded"),
        _frame("qmix/online/seed0", BIS, mixer="qmix", mode="online", seed=0,
               mbp=[60.0, 64.9, 65.0, 80.0, 90.0]),
    ], ignore_index=True)
    cm = M.case_metrics(f).set_index("policy")
    assert list(cm["method"]) == ["human", "qmix/online"]
    q = cm.loc["qmix/online/seed0"]
    assert q["mdpe_pct"] == pytest.approx(20.0)
    assert q["mdape_pct"] == pytest.approx(20.0)
    assert q["wobble_pct"] == pytest.approx(20.0)
    # 5 records 30 s apart: |PE| slope on time in hours
    assert q["divergence_pct_h"] == pytest.approx(48.0 * 3600 / 120, rel=1e-9)
    assert q["bis_40_60_frac"] == pytest.approx(0.6)
    assert q["global_score"] == pytest.approx(40 / 0.6)
    r = np.exp(-((BIS[1:] - 50) ** 2) / 800.0).sum()
    assert q["cr"] == pytest.approx(r)
    assert q["ppf_mg_kg_h"] == pytest.approx(30.0)     # 4 x 1 mL, 80 kg, 2 min
    assert q["rftn_ug_kg_min"] == pytest.approx(0.25)
    assert q["map_lt65_frac"] == pytest.approx(0.4)
    assert q["duration_min"] == pytest.approx(2.0)
    assert q["n_steps"] == 5
    assert cm.loc["human", "env"] == "recorded"


def test_summarize_stats_and_seed_ci():
    rows = []
    # 3 seeds x 2 cases; per-seed means of cr: 1, 2, 3
    for seed, vals in ((0, (0.5, 1.5)), (1, (1.0, 3.0)), (2, (3.0, 3.0))):
        for cid, v in zip((1, 2), vals, strict=True):
            rows.append({"method": "vdn/online", "env": "learned", "department": "general",
                         "seed": seed, "caseid": cid, "cr": v})
    rows.append({"method": "human", "env": "recorded", "department": "general", "seed": -1,
                 "caseid": 1, "cr": 4.0})
    s = M.summarize(pd.DataFrame(rows), metrics=["cr"]).set_index("method")
    v = s.loc["vdn/online"]
    data = np.array([0.5, 1.5, 1.0, 3.0, 3.0, 3.0])
    assert v["n_cases"] == 6
    assert v["mean"] == pytest.approx(data.mean())
    assert v["std"] == pytest.approx(data.std(ddof=1))
    assert (v["min"], v["max"]) == (0.5, 3.0)
    assert v["n_seeds"] == 3
    assert v["seed_mean"] == pytest.approx(2.0)
    half = 4.302652729749464 * 1.0 / math.sqrt(3)      # t_{0.975, 2} * SD(1, 2, 3) / sqrt(3)
    assert v["ci95_low"] == pytest.approx(2.0 - half)
    assert v["ci95_high"] == pytest.approx(2.0 + half)
    h = s.loc["human"]
    assert h["n_seeds"] == 0 and math.isnan(h["ci95_low"]) and math.isnan(h["std"])
    with pytest.raises(ValueError, match="unknown metric"):
        M.summarize(pd.DataFrame(rows), metrics=["nope"])
