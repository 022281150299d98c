"""The ablation summary and its targets, on per-case metrics whose answers are known."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from vdmadrl.eval.ablation import (
    SUMMARY_COLUMNS,
    ablation_report,
    ablation_summary,
    dedupe_references,
    target_rows,
    variant_effects,
)

N = 12  # cases; 101 rows (100 rewarded steps) each, so CR per step = CR / 100


def _rows(policy: str, mixer: str, mode: str, seed: int, env: str, cr: np.ndarray,
          **metrics: float) -> pd.DataFrame:
    method = (policy.rsplit("/", 1)[0] if mixer else policy)
    base = {"mdape_pct": 10.0, "abs_mdpe_pct": 5.0, "bis_40_60_frac": 0.8, "bis_lt40_min": 3.0,
            "map_lt65_min": 4.0, "ppf_mg_kg_h": 6.0, "rftn_ug_kg_min": 0.1}
    base.update(metrics)
    return pd.DataFrame({"policy": policy, "mixer": mixer, "mode": mode, "seed": seed,
                         "env": env, "department": "general", "caseid": np.arange(N),
                         "method": method, "n_steps": 101, "cr": cr, **base})


def _frame() -> pd.DataFrame:
    """True patient: the PID scores 80 per case, the clinician 70, the agent (two seeds)
    90 and 92 with MDAPE 8 % (PID 10 %), BIS 40-60 95 %, MAP<65 3 min (clinician 4 min).
    Learned model: the agent scores 5 more than on the true patient (gap +5 and +5)."""
    cr = np.full(N, 1.0)
    true = [_rows("pid", "", "", -1, "true", 80 * cr),
            _rows("clinician", "", "", -1, "true", 70 * cr),
            *[_rows(f"opt:vdn/online/seed{s}", "vdn", "online", s, "true", (90 + 2 * s) * cr,
                    mdape_pct=8.0, bis_40_60_frac=0.95, map_lt65_min=3.0) for s in (0, 1)]]
    learned = [_rows("pid", "", "", -1, "learned", 85 * cr),
               _rows("clinician", "", "", -1, "learned", 75 * cr),
               *[_rows(f"opt:vdn/online/seed{s}", "vdn", "online", s, "learned",
                       (95 + 2 * s) * cr) for s in (0, 1)]]
    return pd.concat([*true, *learned], ignore_index=True)


def test_summary_means_gap_and_paired_differences():
    """CR per step: agent (0.90 + 0.92) / 2 = 0.91; PID 0.80, so the paired difference is
    +0.11 with every bootstrap resample between the seeds' +0.10 and +0.12 (CI above 0);
    to the clinician +0.21. Gap: learned - true = +5 for every case and seed."""
    s = ablation_summary(_frame(), n_resamples=500)
    assert list(s.columns) == list(SUMMARY_COLUMNS)
    assert s["method"].tolist()[:2] == ["pid", "clinician"]   # references first
    a = s.set_index("method").loc["opt:vdn/online"]
    assert a["variant"] == "opt" and a["n_cases"] == N and a["n_seeds"] == 2
    assert a["cr_per_step"] == pytest.approx(0.91)
    assert a["d_pid"] == pytest.approx(0.11)
    assert 0.10 - 1e-9 <= a["d_pid_lo"] <= a["d_pid_hi"] <= 0.12 + 1e-9
    assert a["d_clinician"] == pytest.approx(0.21)
    assert a["gap_cr"] == pytest.approx(5.0)
    assert a["bis_40_60_pct"] == pytest.approx(95.0)
    assert s.set_index("method").loc["pid", "gap_cr"] == pytest.approx(5.0)


def test_targets_of_the_best_method():
    """The agent beats both references (CIs above 0), has MDAPE 8 <= 10, 95 % >= 90 % in
    band, 3 <= 4 min at MAP < 65 and a gap of +5 (within 10): every target met. Raising its
    MDAPE to 12 % misses exactly the MDAPE target."""
    t = target_rows(ablation_summary(_frame(), n_resamples=500))
    assert set(t["method"]) == {"opt:vdn/online"}
    assert t["met"].all() and len(t) == 6
    f = _frame()
    f.loc[f["method"] == "opt:vdn/online", "mdape_pct"] = 12.0
    t = target_rows(ablation_summary(f, n_resamples=500)).set_index("target")
    assert not t.loc["mdape", "met"] and t.drop(index="mdape")["met"].all()


def test_references_repeated_by_each_variant_are_counted_once():
    f = _frame()
    twice = pd.concat([f, f[f["mixer"] == ""]], ignore_index=True)
    assert len(dedupe_references(twice)) == len(f)
    s = ablation_summary(twice, n_resamples=200).set_index("method")
    assert s.loc["pid", "n_cases"] == N and s.loc["pid", "cr_per_step"] == pytest.approx(0.8)


def test_report_reads_the_targets():
    rep = ablation_report(_frame(), title="t", versions={})
    assert "meets 6 of 6 targets" in rep.reading
    assert [t.name for t in rep.tables] == ["targets", "ablation_general"]  # no paper variant
    assert [f.name for f in rep.figures] == ["ablation_forest_general"]


def test_variant_effects_are_paired_by_mixer_mode_seed_and_case():
    """Variant "opt" scores 0.90/0.92 (seeds 0/1); a "paper" variant of the same mixer and
    mode 0.85/0.86 on the true patient: the change is +0.05 and +0.06 per seed, +0.055 on
    average, and every resample lies between the two (CI within [0.05, 0.06])."""
    f = _frame()
    paper = f[f["mixer"] != ""].copy()
    paper["policy"] = paper["policy"].str.replace("opt:", "paper:")
    paper["method"] = paper["method"].str.replace("opt:", "paper:")
    paper.loc[paper["env"] == "true", "cr"] = np.where(
        paper.loc[paper["env"] == "true", "seed"] == 0, 85.0, 86.0)
    e = variant_effects(pd.concat([f, paper], ignore_index=True), n_resamples=300)
    assert set(e["variant"]) == {"opt"} and set(e["mixer"]) == {"vdn", "all"}
    pooled = e[e["mixer"] == "all"].iloc[0]
    assert pooled["mean_diff"] == pytest.approx(0.055)
    assert 0.05 - 1e-9 <= pooled["lo"] <= pooled["hi"] <= 0.06 + 1e-9
    assert (pooled["n_cases"], pooled["n_seeds"]) == (N, 2)
    rep = ablation_report(pd.concat([f, paper], ignore_index=True), title="t", versions={})
    assert [t.name for t in rep.tables] == ["targets", "effects_general", "ablation_general"]


def test_the_ablation_csv_holds_the_budget_and_value_check_columns(tmp_path):
    """Issue 25, item 11: the table's CSV carries the numbers behind its Budget and
    Q_tot(s0) / MC return columns (before: only in report.md): 3,000 updates and 12,000 env
    steps, a value check of 4.5 against 5.0, and NaN for the references (no budget)."""
    from vdmadrl.eval.ablation import BUDGET_COLUMNS
    from vdmadrl.eval.report import write_report

    budgets = {("general", "opt:vdn/online"): {"n_updates": 3000.0, "env_steps": 12000.0,
                                               "q_tot_start": 4.5, "mc_return_start": 5.0}}
    rep = ablation_report(_frame(), title="t", versions={}, budgets=budgets)
    write_report(rep, tmp_path)
    csv = pd.read_csv(tmp_path / "tables" / "ablation_general.csv")
    assert set(BUDGET_COLUMNS) <= set(csv.columns)
    row = csv.set_index("method").loc["opt:vdn/online"]
    assert (row["n_updates"], row["env_steps"], row["q_tot_start"], row["mc_return_start"]) == \
        (3000.0, 12000.0, 4.5, 5.0)
    assert csv.set_index("method").loc["pid", list(BUDGET_COLUMNS)].isna().all()
    md = (tmp_path / "report.md").read_text()
    assert "3,000 / 12,000" in md and "4.5 / 5.0" in md
