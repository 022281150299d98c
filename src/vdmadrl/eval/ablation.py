"""The ablation of the robust-agent options: one row per variant x mixer x mode, judged on the
true patient and paired with the PID and the clinician.

A ``reproduce`` run with ``variants`` (the ``robust`` preset) trains the same mixer x mode x
seed grid once per variant, with the same seeds, and evaluates every variant on the same
patients with the same seed (:func:`vdmadrl.pipeline.reproduce`). This module turns their
per-case metrics (:func:`vdmadrl.eval.metrics.case_metrics`) into:

* :func:`ablation_summary`: per department and method (``"<variant>:<mixer>/<mode>"``,
  seeds pooled), on the second environment (the true patient; for real data the population
  physiology): CR per step, MDAPE, \\|MDPE\\|, time in BIS 40-60, minutes at BIS < 40 and at
  MAP < 65, drug use, the learned-minus-true CR gap, and the paired difference of CR per
  step to the PID and to the clinician with its 95 % CI (seeds as the outer level of the
  bootstrap, :func:`vdmadrl.eval.paired.paired_comparisons`);
* :func:`target_rows`: the targets of the robust-agent study for the best method of each
  department (the highest CR per step on the true patient), each with its measured value;
* :func:`ablation_report`: both as a report.

The references (PID, PID on the agents' levels, clinician) appear once per department:
every variant's evaluation runs them on the same patients with the same seed, so their rows
are the same in each and duplicates are dropped (:func:`dedupe_references`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd

from vdmadrl.eval.metrics import CASE_KEYS
from vdmadrl.eval.paired import PAIRED_SEED, paired_comparisons
from vdmadrl.eval.report import FigureItem, Report, Table
from vdmadrl.eval.stats import cr_per_step
from vdmadrl.eval.tables import present_envs

__all__ = [
    "SUMMARY_COLUMNS",
    "TARGETS",
    "ablation_figures",
    "ablation_report",
    "ablation_summary",
    "ablation_tables",
    "dedupe_references",
    "effects_table",
    "target_rows",
    "variant_effects",
]

REFERENCES: tuple[str, ...] = ("pid", "pid_levels", "clinician")
_MEANS = {  # summary column <- case-metrics column (mean over cases and seeds)
    "cr_per_step": "cr_per_step", "mdape_pct": "mdape_pct", "abs_mdpe_pct": "abs_mdpe_pct",
    "bis_40_60_pct": "bis_40_60_frac", "bis_lt40_min": "bis_lt40_min",
    "map_lt65_min": "map_lt65_min", "ppf_mg_kg_h": "ppf_mg_kg_h",
    "rftn_ug_kg_min": "rftn_ug_kg_min",
}
SUMMARY_COLUMNS: tuple[str, ...] = (
    "department", "env", "method", "variant", "mixer", "mode", "n_cases", "n_seeds",
    *_MEANS, "gap_cr", "d_pid", "d_pid_lo", "d_pid_hi", "d_clinician", "d_clinician_lo",
    "d_clinician_hi",
)
"""Columns of :func:`ablation_summary` (``bis_40_60_pct`` in %, the others in the units of
:data:`vdmadrl.eval.metrics.METRICS`; ``gap_cr`` in CR; ``d_*`` in CR per step)."""

TARGETS: tuple[tuple[str, str], ...] = (
    ("cr_vs_pid", "CR per step above the PID's, paired 95 % CI above 0"),
    ("cr_vs_clinician", "CR per step above the clinician's, paired 95 % CI above 0"),
    ("mdape", "MDAPE at or below the PID's"),
    ("band", "time in BIS 40-60 at least 90 %"),
    ("hypotension", "minutes at MAP < 65 no more than the clinician's"),
    ("gap", "learned-minus-true CR gap within +-10"),
)
"""The targets of the best configuration (the robust-agent issue), key -> wording."""


def dedupe_references(case_metrics: pd.DataFrame) -> pd.DataFrame:
    """Drop repeated rows of the same policy x env x case (the references, which every
    variant's evaluation runs identically); trained agents' rows are never repeated."""
    return case_metrics.drop_duplicates(list(CASE_KEYS), keep="first").reset_index(drop=True)


def _variant(method: str) -> str:
    return method.split(":", 1)[0] if ":" in method else ""


def _gap(cm: pd.DataFrame, first: str, second: str) -> pd.Series:
    """Per method: mean over (seed, case) pairs of CR(first env) - CR(second env)."""
    key = ["department", "method", "seed", "caseid"]
    a = cm[cm["env"] == first].set_index(key)["cr"]
    b = cm[cm["env"] == second].set_index(key)["cr"]
    d = (a - b).dropna()
    return d.groupby(level=["department", "method"]).mean()


def ablation_summary(case_metrics: pd.DataFrame, *, env: str | None = None,
                     seed: int = PAIRED_SEED, n_resamples: int = 10_000) -> pd.DataFrame:
    """One row per department x method on ``env`` (default: the last rollout env, the true
    patient), columns :data:`SUMMARY_COLUMNS`, references first, then the trained methods in
    the order of the case metrics.

    Args:
        case_metrics: case metrics of every variant's evaluation (deduplicated here).
        env: the environment to judge in.
        seed, n_resamples: of the paired bootstrap.
    """
    cm = dedupe_references(case_metrics)
    cm = cm[cm["env"] != "recorded"].copy()
    cm["cr_per_step"] = cr_per_step(cm)
    envs = present_envs(cm)
    env = envs[-1] if env is None else env
    if env not in envs:
        raise ValueError(f"env {env!r} is not in the case metrics (present: {envs})")
    on = cm[cm["env"] == env]
    gap = _gap(cm, envs[0], env) if len(envs) > 1 and envs[0] != env else pd.Series(dtype=float)
    refs = [r for r in ("pid", "clinician") if r in set(on["method"])]
    diffs = paired_comparisons(on, references=refs, envs=[env], seed=seed,
                               n_resamples=n_resamples)
    diffs = diffs[(diffs["metric"] == "cr_per_step") & (diffs["policy_env"] == env)]
    d = {(r.department, r.policy, r.reference): r for r in diffs.itertuples()}
    rows = []
    for (dep, method), g in on.groupby(["department", "method"], sort=False):
        row: dict[str, Any] = {
            "department": dep, "env": env, "method": method, "variant": _variant(method),
            "mixer": g["mixer"].iloc[0], "mode": g["mode"].iloc[0],
            "n_cases": int(g["caseid"].nunique()), "n_seeds": int(g["seed"].nunique())}
        for out, col in _MEANS.items():
            row[out] = float(g[col].mean()) * (100.0 if out == "bis_40_60_pct" else 1.0) \
                if col in g else np.nan
        row["gap_cr"] = float(gap.get((dep, method), np.nan))
        for ref, name in (("pid", "d_pid"), ("clinician", "d_clinician")):
            r = d.get((dep, method, ref))
            row[name], row[f"{name}_lo"], row[f"{name}_hi"] = \
                (r.mean_diff, r.lo, r.hi) if r is not None else (np.nan,) * 3
        rows.append(row)
    out = pd.DataFrame(rows, columns=list(SUMMARY_COLUMNS))
    is_ref = out["method"].isin(REFERENCES)
    return pd.concat([out[is_ref], out[~is_ref]], ignore_index=True)


def _ci(m: float, lo: float, hi: float) -> str:
    if not np.isfinite(m):
        return ""
    mark = " ▲" if lo > 0 else (" ▼" if hi < 0 else "")
    return f"{m:+.3f} [{lo:+.3f}, {hi:+.3f}]{mark}"


def _f(x: float, spec: str) -> str:
    return "" if not np.isfinite(x) else format(x, spec)


BUDGET_COLUMNS: tuple[str, ...] = ("n_updates", "env_steps", "q_tot_start", "mc_return_start")
"""The per-method numbers behind the Budget and Q_tot(s0) / MC return columns, in the CSV:
mean gradient steps and training env steps per run, and the runs' last value check (NaN
where a run has none)."""


def ablation_tables(summary: pd.DataFrame,
                    budgets: Mapping[tuple[str, str], Mapping[str, float]] | None = None
                    ) -> list[Table]:
    """One table per department from :func:`ablation_summary`; ``budgets`` maps (department,
    method) to the mean ``n_updates`` and ``env_steps`` of its runs (the budget column)."""
    tables = []
    budgets = budgets or {}
    for dep, s in summary.groupby("department", sort=True):
        env = s["env"].iloc[0]
        data = pd.DataFrame({
            "Variant": [v or ("reference" if m in REFERENCES else "paper") for v, m in
                        zip(s["variant"], s["method"], strict=True)],
            "Method": [m.split(":", 1)[-1] for m in s["method"]],
            "n": [f"{c} x {k}" for c, k in zip(s["n_cases"], s["n_seeds"], strict=True)],
            "CR/step": [_f(x, ".3f") for x in s["cr_per_step"]],
            "MDAPE %": [_f(x, ".1f") for x in s["mdape_pct"]],
            "|MDPE| %": [_f(x, ".1f") for x in s["abs_mdpe_pct"]],
            "BIS 40-60 %": [_f(x, ".1f") for x in s["bis_40_60_pct"]],
            "min BIS<40": [_f(x, ".1f") for x in s["bis_lt40_min"]],
            "min MAP<65": [_f(x, ".1f") for x in s["map_lt65_min"]],
            "Propofol mg/kg/h": [_f(x, ".2f") for x in s["ppf_mg_kg_h"]],
            "Remi ug/kg/min": [_f(x, ".3f") for x in s["rftn_ug_kg_min"]],
            "Learned-true CR": [_f(x, "+.1f") for x in s["gap_cr"]],
            "vs PID [95% CI]": [_ci(*v) for v in s[["d_pid", "d_pid_lo", "d_pid_hi"]].to_numpy()],
            "vs clinician [95% CI]": [_ci(*v) for v in
                                      s[["d_clinician", "d_clinician_lo", "d_clinician_hi"]].to_numpy()],
            "Budget (updates / env steps)": [
                _budget(budgets.get((dep, m))) for m in s["method"]],
            "Q_tot(s0) / MC return": [_value(budgets.get((dep, m))) for m in s["method"]],
        })
        numeric = s.reset_index(drop=True)
        for col in BUDGET_COLUMNS:  # the CSV holds the budget and value-check columns too
            numeric[col] = [float(budgets.get((dep, m), {}).get(col, np.nan))
                            for m in numeric["method"]]
        tables.append(Table(
            f"ablation_{dep}", f"Ablation, {dep}: on the {_env_name(env)}",
            data.set_index("Variant"), numeric=numeric,
            caption=(f"Each row pools the seeds of one variant x mixer x mode; n = cases x "
                     f"seeds. CR per step is the paper's reward per 30-s step on the "
                     f"{_env_name(env)}; the paired differences are CR per step minus the "
                     "PID's and the clinician's on the same cases, 95 % paired bootstrap CI "
                     "with seeds as the outer level (▲ / ▼: CI above / below 0). "
                     "Learned-true CR: the same policy's CR in the learned model minus on the "
                     "true patient, mean over cases. Budget: gradient steps and training env "
                     "steps per run. Q_tot(s0) / MC return: the last value check of the runs "
                     "(mean Q_tot at the training cases' first step against the discounted "
                     "return of the greedy policy in the training env; equal when the value "
                     "estimates have converged, up to the return's missing tail beyond the "
                     "case's end).")))
    return tables


def _budget(b: Mapping[str, float] | None) -> str:
    if not b:
        return ""
    return f"{b.get('n_updates', np.nan):,.0f} / {b.get('env_steps', np.nan):,.0f}"


def _value(b: Mapping[str, float] | None) -> str:
    """The runs' last value check (:mod:`vdmadrl.marl.value_check`): mean Q_tot at the
    cases' first step against the mean discounted Monte Carlo return of the greedy policy in
    the training env."""
    if not b or not np.isfinite(b.get("q_tot_start", np.nan)):
        return ""
    return f"{b['q_tot_start']:.1f} / {b['mc_return_start']:.1f}"


def _env_name(env: str) -> str:
    return {"true": "true patient", "population": "population physiology",
            "learned": "learned model"}.get(env, env)


def target_rows(summary: pd.DataFrame) -> pd.DataFrame:
    """Per department, the best trained method (highest CR per step) and each target of
    :data:`TARGETS`: ``department``, ``method``, ``target``, ``wording``, ``value``,
    ``threshold``, ``met`` (bool)."""
    rows = []
    for dep, s in summary.groupby("department", sort=True):
        agents = s[~s["method"].isin(REFERENCES)]
        if agents.empty:
            continue
        best = agents.loc[agents["cr_per_step"].idxmax()]
        ref = s.set_index("method")
        pid_mdape = ref["mdape_pct"].get("pid", np.nan)
        clin_map = ref["map_lt65_min"].get("clinician", np.nan)
        checks = {
            "cr_vs_pid": (f"{best['d_pid']:+.3f} [{best['d_pid_lo']:+.3f}, {best['d_pid_hi']:+.3f}]",
                          "CI > 0", best["d_pid_lo"] > 0),
            "cr_vs_clinician": (f"{best['d_clinician']:+.3f} [{best['d_clinician_lo']:+.3f}, "
                                f"{best['d_clinician_hi']:+.3f}]", "CI > 0",
                                best["d_clinician_lo"] > 0),
            "mdape": (f"{best['mdape_pct']:.1f} %", f"<= {pid_mdape:.1f} % (PID)",
                      best["mdape_pct"] <= pid_mdape),
            "band": (f"{best['bis_40_60_pct']:.1f} %", ">= 90 %", best["bis_40_60_pct"] >= 90.0),
            "hypotension": (f"{best['map_lt65_min']:.1f} min", f"<= {clin_map:.1f} min "
                            "(clinician)", best["map_lt65_min"] <= clin_map),
            "gap": (f"{best['gap_cr']:+.1f} CR", "within +-10", abs(best["gap_cr"]) <= 10.0),
        }
        for key, wording in TARGETS:
            value, threshold, met = checks[key]
            rows.append({"department": dep, "method": best["method"], "target": key,
                         "wording": wording, "value": value, "threshold": threshold,
                         "met": bool(met)})
    return pd.DataFrame(rows, columns=["department", "method", "target", "wording", "value",
                                       "threshold", "met"])


EFFECT_COLUMNS: tuple[str, ...] = ("department", "env", "variant", "mixer", "mode", "mean_diff",
                                   "lo", "hi", "n_cases", "n_seeds")
"""Columns of :func:`variant_effects` (``mean_diff`` in CR per step)."""


def variant_effects(case_metrics: pd.DataFrame, *, baseline: str = "paper",
                    env: str | None = None, seed: int = PAIRED_SEED,
                    n_resamples: int = 10_000) -> pd.DataFrame:
    """What each variant changes against the ``baseline`` variant, paired by mixer, mode,
    seed and case (the variants share their seeds and patients): CR per step of the
    variant minus the baseline's, with a 95 % paired bootstrap CI
    (:func:`vdmadrl.eval.stats.paired_bootstrap_ci`, seeds crossed with cases).

    One row per department x variant x mixer x mode, and a pooled row per department x
    variant (``mixer = mode = "all"``: every mixer x mode x seed of the variant as a row of
    the crossed design). Variants without a method of the baseline (the d3rlpy references)
    have no rows.
    """
    from vdmadrl.eval.stats import paired_bootstrap_ci

    cm = dedupe_references(case_metrics)
    cm = cm[cm["mixer"] != ""].copy()
    envs = present_envs(cm)
    env = envs[-1] if env is None else env
    cm = cm[cm["env"] == env]
    cm["cr_per_step"] = cr_per_step(cm)
    cm["variant"] = [_variant(m) for m in cm["method"]]
    rows = []
    for dep, d in cm.groupby("department", sort=True):
        table = d.pivot_table(index=["variant", "mixer", "mode", "seed"], columns="caseid",
                              values="cr_per_step")
        if baseline not in table.index.get_level_values("variant"):
            continue
        base = table.xs(baseline, level="variant")
        for variant in dict.fromkeys(d["variant"]):
            if variant == baseline:
                continue
            mine = table.xs(variant, level="variant")
            common = mine.index.intersection(base.index)
            if common.empty:
                continue
            diff = mine.loc[common] - base.loc[common]
            parts = [((mixer, mode), diff.xs((mixer, mode), level=("mixer", "mode")))
                     for mixer, mode in dict.fromkeys((m, o) for m, o, _ in common)]
            for (mixer, mode), cells in [*parts, (("all", "all"), diff)]:
                ci = paired_bootstrap_ci(cells.to_numpy(np.float64), n_resamples=n_resamples,
                                         rng=np.random.default_rng([seed, len(rows)]))
                rows.append({"department": dep, "env": env, "variant": variant,
                             "mixer": mixer, "mode": mode, "mean_diff": ci.mean, "lo": ci.lo,
                             "hi": ci.hi, "n_cases": ci.n_cases, "n_seeds": ci.n_seeds})
    return pd.DataFrame(rows, columns=list(EFFECT_COLUMNS))


def effects_table(effects: pd.DataFrame) -> list[Table]:
    """One table per department: per variant, the pooled change of CR per step against the
    paper's variant and how many of its mixer x mode methods it improves or worsens (CI
    above / below 0)."""
    tables = []
    for dep, e in effects.groupby("department", sort=True):
        pooled = e[e["mixer"] == "all"].set_index("variant")
        each = e[e["mixer"] != "all"]
        up = each.groupby("variant")["lo"].apply(lambda x: int((x > 0).sum()))
        down = each.groupby("variant")["hi"].apply(lambda x: int((x < 0).sum()))
        n = each.groupby("variant").size()
        data = pd.DataFrame({
            "Change of CR/step vs paper [95% CI]": [
                _ci(r.mean_diff, r.lo, r.hi) for r in pooled.itertuples()],
            "Methods better / worse / all": [
                f"{up.get(v, 0)} / {down.get(v, 0)} / {n.get(v, 0)}" for v in pooled.index],
        }, index=pooled.index.rename("Variant"))
        tables.append(Table(
            f"effects_{dep}", f"What each option changes, {dep} ({_env_name(e['env'].iloc[0])})",
            data, numeric=e.reset_index(drop=True),
            caption="CR per step of each variant minus the paper's variant, paired by mixer, "
                    "mode, seed and case; pooled over the variant's mixers and modes (their "
                    "seeds as rows of the crossed bootstrap), 95 % CI. Methods better / worse: "
                    "the variant's mixer x mode methods whose own paired CI is above / below 0."))
    return tables


def ablation_figures(summary: pd.DataFrame) -> list[FigureItem]:
    """Per department, a forest plot of every method's paired difference of CR per step to
    the PID and to the clinician on the true patient (:func:`vdmadrl.eval.figures.forest_plot`)."""
    from vdmadrl.eval.figures import forest_plot
    from vdmadrl.eval.paired import MIN_CASES_TO_MARK

    items = []
    for dep, s in summary.groupby("department", sort=True):
        env = s["env"].iloc[0]
        rows = []
        for r in s.itertuples():
            for ref, col in (("pid", "d_pid"), ("clinician", "d_clinician")):
                m, lo, hi = getattr(r, col), getattr(r, f"{col}_lo"), getattr(r, f"{col}_hi")
                if not np.isfinite(m):
                    continue
                sign = 1 if lo > 0 else (-1 if hi < 0 else 0)
                rows.append({"env": env, "policy": r.method, "policy_env": env, "reference": ref,
                             "metric": "cr_per_step", "mean_diff": m, "lo": lo, "hi": hi,
                             "mark": sign if r.n_cases >= MIN_CASES_TO_MARK else 0})
        if not rows:
            continue
        labels = {m: m for m in s["method"]}
        fig = forest_plot(pd.DataFrame(rows), labels, metric="cr_per_step",
                          metric_label="CR per step", references=["pid", "clinician"],
                          reference_names={"pid": "PID", "clinician": "clinician"},
                          agents=[m for m in s["method"] if m not in REFERENCES],
                          title=f"{dep}: paired difference to the PID and the clinician, "
                                f"{_env_name(env)}")
        items.append(FigureItem(f"ablation_forest_{dep}", f"Ablation, {dep}: paired differences",
                                fig, caption="Each method's mean per-case difference of CR per "
                                "step to the reference, with its 95 % paired bootstrap CI "
                                "(filled: the CI excludes 0)."))
    return items


def _reading(summary: pd.DataFrame, targets: pd.DataFrame) -> str:
    parts = []
    for dep, t in targets.groupby("department", sort=True):
        s = summary[summary["department"] == dep]
        agents = s[~s["method"].isin(REFERENCES)]
        n_pid = int((agents["d_pid_lo"] > 0).sum())
        n_clin = int((agents["d_clinician_lo"] > 0).sum())
        met = t[t["met"]]["target"].tolist()
        missed = t[~t["met"]]
        parts.append(
            f"**{dep}.** Of {len(agents)} trained methods, {n_pid} beat the PID and {n_clin} "
            f"the clinician on CR per step with a paired CI above 0 on the "
            f"{_env_name(s['env'].iloc[0])}. The best, {t['method'].iloc[0]}, meets "
            f"{len(met)} of {len(t)} targets"
            + ("" if missed.empty else "; it misses: " + "; ".join(
                f"{r.wording} ({r.value}, needed {r.threshold})" for r in missed.itertuples()))
            + ".")
    return "\n\n".join(parts)


def ablation_report(case_metrics: pd.DataFrame, *, title: str, intro: str = "",
                    budgets: Mapping[tuple[str, str], Mapping[str, float]] | None = None,
                    config: Mapping[str, Any] | None = None,
                    timings: Mapping[str, float] | None = None,
                    versions: Mapping[str, str] | None = None,
                    extra_tables: Sequence[Table] = ()) -> Report:
    """The ablation report: the reading (targets met and missed), the targets table, per
    department what each option changes against the paper's variant
    (:func:`variant_effects`), one ablation table and one forest plot, and
    ``extra_tables``."""
    from vdmadrl.eval.report import package_versions

    summary = ablation_summary(case_metrics)
    targets = target_rows(summary)
    effects = variant_effects(case_metrics)
    t_data = targets.assign(met=np.where(targets["met"], "yes", "no")).set_index("department")
    tables = [Table("targets", "Targets of the best configuration (true patient)",
                    t_data[["method", "wording", "value", "threshold", "met"]],
                    numeric=targets,
                    caption="Per department, the trained method with the highest CR per step "
                            "on the true patient, against each target of the robust-agent "
                            "study."),
              *effects_table(effects), *ablation_tables(summary, budgets), *extra_tables]
    return Report(title, _reading(summary, targets), tables, ablation_figures(summary),
                  config=dict(config or {}),
                  versions=package_versions() if versions is None else dict(versions),
                  timings_s=dict(timings or {}), intro=intro)
