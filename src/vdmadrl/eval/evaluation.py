"""The evaluation report: which figures, the drafted reading, and the one builder.

:func:`evaluation_report` turns one evaluation (the tidy rollout frame and its per-case
metrics) into a :class:`~vdmadrl.eval.report.Report`: Table III and the other metrics
(:mod:`vdmadrl.eval.tables`), the paired same-environment comparisons to the clinician and
the PID (:mod:`vdmadrl.eval.paired`), the phases and worst cases (:mod:`vdmadrl.eval.phases`),
the paper's figures and a forest plot per department (:func:`default_figures`) and a factual
draft of the honest reading (:func:`draft_reading`). ``vdmadrl evaluate`` calls it as it is;
``vdmadrl reproduce`` adds the sections of the stages before the evaluation (the cohort
funnel, the patient-model comparison: :func:`reproduce_sections`).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from vdmadrl.eval.metrics import METRICS, summarize
from vdmadrl.eval.model_tables import funnel_table, patient_model_table
from vdmadrl.eval.paired import (
    MIN_CASES_TO_MARK,
    PAIRED_METRICS,
    REFERENCE_NAMES,
    paired_comparisons,
    paired_reading,
    paired_rows,
    paired_table,
)
from vdmadrl.eval.phases import phase_table, with_phase_metrics
from vdmadrl.eval.report import FigureItem, Report, Table, package_versions
from vdmadrl.eval.tables import (
    ENV_LABELS,
    display_name,
    metrics_table,
    present_envs,
    table_iii,
)

__all__ = [
    "best_and_worst",
    "default_figures",
    "draft_reading",
    "evaluation_report",
    "load_case_metrics",
    "load_evaluations",
    "load_ope",
    "ope_sections",
    "reproduce_intro",
    "reproduce_sections",
    "second_env_note",
]


# ---------------------------------------------------------------------------------------------
# the report
# ---------------------------------------------------------------------------------------------


def evaluation_report(frame: pd.DataFrame, case_metrics: pd.DataFrame, *,
                      title: str = "vdmadrl evaluate", intro: str = "",
                      reading: str | None = None, extra_tables: Sequence[Table] = (),
                      extra_figures: Sequence[FigureItem] = (),
                      config: Mapping[str, Any] | None = None,
                      timings: Mapping[str, float] | None = None,
                      versions: Mapping[str, str] | None = None,
                      ope: pd.DataFrame | None = None) -> Report:
    """The report of one evaluation, as ``vdmadrl evaluate`` and ``vdmadrl reproduce`` write it.

    Sections, in order: ``intro``; the honest reading (``reading``, default
    :func:`draft_reading`); ``extra_tables`` (what precedes the evaluation, e.g. the cohort
    funnel and the patient models), then :func:`~vdmadrl.eval.tables.table_iii`,
    :func:`~vdmadrl.eval.paired.paired_table`, :func:`~vdmadrl.eval.tables.metrics_table` and
    :func:`~vdmadrl.eval.phases.phase_table` (the paired comparisons are computed once, for
    the table, the forest plots and the reading; phase metrics are computed from ``frame``
    unless ``case_metrics`` has them, so an evaluation folder written before them renders
    too); :func:`default_figures`, then
    ``extra_figures``; ``config``; ``versions`` (default :func:`package_versions`);
    ``timings`` (stage -> s). With ``ope``, the OPE tables follow the metrics tables, the
    calibration figure the default figures, and the drafted reading ends with the OPE
    sentence (:func:`ope_sections`).

    Args:
        frame: the tidy rollout frame (:mod:`vdmadrl.eval.rollout`), every env and department.
        case_metrics: its per-case metrics (:func:`vdmadrl.eval.metrics.case_metrics`).
        ope: the evaluation's off-policy estimates (``ope.csv``, :func:`load_ope`); None
            (an evaluation from before OPE) leaves the OPE section out.
    """
    cm = case_metrics
    diffs = paired_comparisons(cm)  # once: the paired table, the forest plots and the reading
    ope_tables, ope_figures, ope_reading = ope_sections(ope, cm)
    tables = [*extra_tables, *table_iii(cm, ope=ope), *paired_table(cm, differences=diffs),
              *metrics_table(cm), *phase_table(with_phase_metrics(cm, frame)), *ope_tables]
    figures = [*default_figures(frame, cm, differences=diffs), *ope_figures, *extra_figures]
    if reading is None:
        reading = "\n\n".join(s for s in (draft_reading(cm, differences=diffs), ope_reading) if s)
    return Report(title, reading, tables, figures,
                  config=dict(config or {}),
                  versions=package_versions() if versions is None else dict(versions),
                  timings_s=dict(timings or {}), intro=intro)


def load_evaluations(paths: Iterable[Mapping[str, str | Path]]) -> tuple[pd.DataFrame, pd.DataFrame]:
    """``(frame, case_metrics)`` of one or more evaluation folders, concatenated.

    ``paths``: per evaluation, ``{"rollouts": <parquet>, "case_metrics": <csv>}`` (what
    :func:`vdmadrl.pipeline.evaluate_runs` returns). An agent's empty ``mixer``/``mode``
    (a baseline row) is read back as ``""``.
    """
    paths = list(paths)
    frame = pd.concat([pd.read_parquet(p["rollouts"]) for p in paths], ignore_index=True)
    return frame, load_case_metrics(paths)


def load_case_metrics(paths: Iterable[Mapping[str, str | Path]]) -> pd.DataFrame:
    """The per-case metrics of one or more evaluation folders (``p["case_metrics"]``),
    concatenated, without their rollouts; a baseline row's empty ``mixer``/``mode`` is read
    back as ``""``."""
    cm = pd.concat([pd.read_csv(p["case_metrics"], keep_default_na=False, na_values=[""])
                    for p in paths], ignore_index=True)
    for col in ("mixer", "mode"):
        cm[col] = cm[col].fillna("").astype(str)
    return cm


def load_ope(paths: Iterable[Mapping[str, str | Path]]) -> pd.DataFrame | None:
    """The off-policy estimates of one or more evaluation folders, concatenated, or None
    when none has them.

    ``paths``: as for :func:`load_evaluations`; an evaluation's ``ope.csv`` is ``p["ope"]``
    (None: OPE was not run there, nothing is read) or, without that key, next to its
    ``case_metrics``. A folder without it (written before OPE) is skipped.
    """
    found = [Path(p["ope"]) if "ope" in p else Path(p["case_metrics"]).with_name("ope.csv")
             for p in paths if p.get("ope", "") is not None]
    frames = [pd.read_csv(f, keep_default_na=False, na_values=[""]) for f in found if f.exists()]
    if not frames:
        return None
    ope = pd.concat(frames, ignore_index=True)
    for col in ("mixer", "mode"):
        ope[col] = ope[col].fillna("").astype(str)
    return ope


def ope_sections(ope: pd.DataFrame | None, case_metrics: pd.DataFrame
                 ) -> tuple[list[Table], list[FigureItem], str]:
    """The OPE section: per department the OPE table; on synthetic data (a true patient
    per case) the calibration figure, with Spearman and mean bias in its caption; and the
    reading's sentence. Nothing without ``ope``."""
    if ope is None or ope.empty:
        return [], [], ""
    from vdmadrl.eval import figures as F
    from vdmadrl.eval.ope import reporting as O

    figures = []
    points = O.calibration_points(ope, case_metrics)
    if len(points) and np.isfinite(points["truth"]).any():
        figures.append(FigureItem(
            "ope_calibration", "Off-policy estimates vs the true patients",
            F.ope_calibration_figure(points),
            caption=O.calibration_caption(O.calibration(points), points)))
    return O.ope_table(ope, case_metrics), figures, O.ope_sentences(ope, case_metrics)


_PATIENT_MODEL_TABLES: tuple[tuple[str, str, str, str], ...] = (
    ("r2", "R² per feature (one-step, test cases)", "max", ".3f"),
    ("rmse", "RMSE per feature, physical units (one-step)", "min", ".3f"),
    ("rmse_scaled", "RMSE on the authors' global min-max scale", "min", ".5f"),
)
_PATIENT_MODEL_CAPTION = (
    "Paper Tables I/II on the synthetic cohort, per test case averaged over cases; (best) "
    "marks each feature's winner. PK/PD predicts BIS, CP and CE only (its total covers those "
    "and does not compete).")
_COMPARE_FIGURES: tuple[tuple[str, str], ...] = (
    ("fig5_feature_importance", "Cumulative feature importance (Fig. 5)"),
    ("fig6_one_step", "One-step predictions vs truth (Fig. 6)"),
    ("fig7_open_loop", "Open-loop predictions vs truth (Fig. 7)"),
)


def reproduce_sections(compare_dirs: Mapping[str, str | Path],
                       prepare_facts: Mapping[str, Mapping[str, Any]]
                       ) -> tuple[list[Table], list[FigureItem]]:
    """The sections ``vdmadrl reproduce`` puts before and after the evaluation's own.

    Per department of ``compare_dirs`` (department -> a ``sim compare`` folder), in order:
    the cohort funnel (:func:`~vdmadrl.eval.model_tables.funnel_table` of ``prepare_facts[dept]``,
    the data stage's facts), the patient-model R², RMSE and authors'-scale RMSE tables
    (from the folder's ``table_*.csv``) and its Figs. 5-7 (those present).

    Returns:
        ``(tables, figures)``: the ``extra_tables`` and ``extra_figures`` of
        :func:`evaluation_report`.
    """
    tables: list[Table] = []
    figures: list[FigureItem] = []
    for dept, cmp in compare_dirs.items():
        cmp = Path(cmp)
        tables.append(funnel_table(dept, prepare_facts.get(dept, {})))
        for key, title, best, fmt in _PATIENT_MODEL_TABLES:
            t = pd.read_csv(cmp / f"table_{key}.csv", index_col=0)
            tables.append(patient_model_table(f"sim_{key}_{dept}",
                                              f"Patient models, {dept}: {title}", t,
                                              best=best, fmt=fmt, caption=_PATIENT_MODEL_CAPTION))
        for fig, title in _COMPARE_FIGURES:
            if (cmp / f"{fig}.png").exists():
                figures.append(FigureItem(f"{fig}_{dept}", f"{title}, {dept}", cmp / f"{fig}.png"))
    return tables, figures


# ---------------------------------------------------------------------------------------------
# the standard figures
# ---------------------------------------------------------------------------------------------


def best_and_worst(case_metrics: pd.DataFrame, *, metric: str = "cr", env: str = "learned",
                   department: str | None = None) -> tuple[str, str]:
    """The trained-agent methods with the best and the worst mean ``metric`` on ``env``
    (cases of all departments pooled unless ``department``), by the metric's direction."""
    cm = case_metrics[(case_metrics["env"] == env) & (case_metrics["mixer"] != "")]
    if department is not None:
        cm = cm[cm["department"] == department]
    if cm.empty:
        raise ValueError(f"no trained agent was evaluated on the {env!r} env")
    means = cm.groupby("method")[metric].mean()
    better = METRICS[metric].better
    score = {"higher": -means, "lower": means, "zero": means.abs()}.get(better)
    if score is None:
        raise ValueError(f"metric {metric!r} has no ranking direction")
    return str(score.idxmin()), str(score.idxmax())


def default_figures(frame: pd.DataFrame, case_metrics: pd.DataFrame, *,
                    references: Sequence[str] = ("clinician", "pid"),
                    caseid: int | None = None,
                    differences: pd.DataFrame | None = None) -> list[FigureItem]:
    """The paper's figures from one evaluation: best and worst agent by mean CR on the
    learned model (the paper's protocol), then

    * ``mdape_box``: their MDAPE box plots against human experience, both envs;
    * ``trajectories_<env>_<department>``: the 12-panel figure with both, plus the
      references present (clinician, PID), on each env and department;
    * ``forest_<department>``: the paired differences of CR per step of every policy to
      each reference with their CIs (:func:`~vdmadrl.eval.figures.forest_plot` of
      ``differences``, :func:`~vdmadrl.eval.paired.paired_comparisons`, computed when not
      given);
    * ``case_study``: one test case (``caseid``, default the first case of the first
      department) on the second patient (the learned model if there is none), best agent
      against human experience.
    """
    from vdmadrl.eval import figures as F

    best, worst = best_and_worst(case_metrics)
    pair = [best] if best == worst else [best, worst]
    present = set(case_metrics["method"])
    refs = [r for r in references if r in present]
    items = [FigureItem("mdape_box", "MDAPE of the best and worst models vs human experience",
                        F.mdape_boxplot(case_metrics, pair, envs=present_envs(case_metrics)),
                        caption=f"Best {best}, worst {worst} (mean CR on the learned model).")]
    envs = present_envs(frame)
    for env in envs:
        for dep in sorted(frame["department"].unique()):
            items.append(FigureItem(
                f"trajectories_{env}_{dep}",
                f"Mean trajectories, {ENV_LABELS[env]}, {dep}",
                F.trajectory_figure(frame, [*pair, *refs], env=env, department=dep)))
    if differences is None:
        differences = paired_comparisons(case_metrics, references=references)
    for dep in sorted(differences["department"].unique()):
        dd = differences[differences["department"] == dep]
        cmd = case_metrics[case_metrics["department"] == dep]
        n = dd.loc[dd["metric"] == "cr_per_step", "n_cases"]
        cases = f"{n.min()}" if n.min() == n.max() else f"{n.min()} to {n.max()}"
        seeds = int(dd["n_seeds"].max())
        items.append(FigureItem(
            f"forest_{dep}", f"Paired differences of CR per step to the references, {dep}",
            F.forest_plot(dd, paired_rows(cmd).to_dict(),
                          metric_label=PAIRED_METRICS["cr_per_step"][0],
                          reference_names=REFERENCE_NAMES,
                          agents=set(cmd.loc[cmd["mixer"] != "", "method"]),
                          title=f"{dep}: policy − reference, same case and environment"),
            caption=(f"Mean paired difference and 95% paired bootstrap CI over test cases "
                     f"(n = {cases} cases" + (f", up to {seeds} seeds" if seeds > 1 else "")
                     + f"); filled: the CI excludes 0 and rests on at least {MIN_CASES_TO_MARK} "
                     f"cases; black: the recorded human against the reference's rollout; "
                     f"grey: the other reference. The numbers: tables paired_{dep}_<env>.")))
    first_dep = sorted(frame["department"].unique())[0]
    in_dep = frame[frame["department"] == first_dep]  # case ids are unique per department
    if caseid is None:
        caseid = int(in_dep.loc[in_dep["env"] == "recorded", "caseid"].min())
    env = envs[-1]  # the second patient when there is one
    items.append(FigureItem("case_study", f"Case {caseid} ({first_dep}): human vs {best}",
                            F.case_study_figure(in_dep, caseid, [best], env=env)))
    return items


# ---------------------------------------------------------------------------------------------
# honest reading
# ---------------------------------------------------------------------------------------------


def draft_reading(case_metrics: pd.DataFrame, *, env: str | None = None,
                  baseline: str = "human", references: Sequence[str] = ("clinician", "pid"),
                  differences: pd.DataFrame | None = None) -> str:
    """A factual first draft of the "honest reading": numbers, no adjectives.

    Per department: the best agent on ``env`` (default: the second patient, the true
    patient or the population physiology) by mean CR, its CR, MDAPE and time in 40-60
    against the baseline and each reference present; and the mean gap CR(learned) -
    CR(env) over the agents that were run on both. After it, the department's paired
    paragraph (:func:`~vdmadrl.eval.paired.paired_reading`: the clinician's own
    learned-minus-second-env gap, the Spearman correlation of mean CR between the envs, how
    many agents beat each reference with a CI above 0), from ``differences``
    (:func:`~vdmadrl.eval.paired.paired_comparisons`, computed when not given). The caller
    edits or replaces it.
    """
    env = present_envs(case_metrics)[-1] if env is None else env
    summary = summarize(case_metrics, by=("method", "env", "department"),
                        metrics=("cr", "mdape_pct", "bis_40_60_frac"))
    out = []
    for dep in sorted(case_metrics["department"].unique()):
        cmd = case_metrics[case_metrics["department"] == dep]
        info = cmd.groupby("method", sort=False)[["mixer", "mode"]].first()
        agents = [m for m in info.index if info.at[m, "mixer"] != ""]
        sub = {(r["method"], r["env"], r["metric"]): r
               for _, r in summary[summary["department"] == dep].iterrows()}
        cr_env = {m: sub[(m, env, "cr")]["mean"] for m in agents if (m, env, "cr") in sub}
        if not cr_env:
            out.append(f"{dep}: no trained agent was evaluated on the {ENV_LABELS.get(env, env)}.")
            continue
        best = max(cr_env, key=cr_env.get)

        def desc(m: str, e: str, sub=sub) -> str:
            cr, md, tib = (sub.get((m, e, k)) for k in ("cr", "mdape_pct", "bis_40_60_frac"))
            if cr is None:
                return f"{m}: not evaluated"
            return (f"{m}: CR {cr['mean']:.1f}, MDAPE {md['mean']:.1f} %, BIS 40-60 "
                    f"{100 * tib['mean']:.0f} % of the time")

        parts = [f"{dep}, on the {ENV_LABELS.get(env, env)}: best agent by CR is "
                 f"{display_name(best, info, baseline)} ({desc(best, env)})."]
        for r in references:
            if (r, env, "cr") in sub:
                parts.append(f"{desc(r, env)}.")
        if (baseline, "recorded", "cr") in sub:
            parts.append(f"Recorded {desc(baseline, 'recorded')}.")
        gaps = [sub[(m, "learned", "cr")]["mean"] - sub[(m, env, "cr")]["mean"]
                for m in agents if (m, "learned", "cr") in sub and (m, env, "cr") in sub]
        if gaps and env != "learned":
            parts.append(f"Mean CR gap, learned model − {ENV_LABELS.get(env, env)}, over "
                         f"{len(gaps)} agents: "
                         f"{np.mean(gaps):+.1f} (range {np.min(gaps):+.1f} to {np.max(gaps):+.1f}).")
        out.append(" ".join(parts))
    paired = paired_reading(case_metrics, differences=differences, references=references,
                            baseline=baseline)
    deps = sorted(case_metrics["department"].unique())  # one paragraph each in ``out``
    out = [p for dep, text in zip(deps, out, strict=True) for p in (text, paired.get(dep)) if p]
    return "\n\n".join(out)


def second_env_note(synthetic: bool) -> str:
    """What the second evaluation environment is: the true patient of a synthetic case, or
    for real data the population physiology (and what that is not)."""
    if synthetic:
        return ("Agents are trained in the learned patient model (the paper's protocol) and "
                "judged there and on each test case's true patient (the physiology that "
                "generated it).")
    return ("Agents are trained in the learned patient model (the paper's protocol) and judged "
            "there and on a population physiology: for each test case, a patient drawn from "
            "published population PK/PD with inter-individual variability on the case's "
            "covariates (age, weight, height, sex). Recorded cases carry no known ground-truth "
            "physiology, so this column is an independent second model, not the recorded "
            "patient: a policy that does well in both is more credible than one that does well "
            "in the learned model alone, but neither column measures what the policy would do "
            "for the recorded patients.")


def _grid_words(config: Any) -> str:
    """What was trained, as it was: ``"7 mixers x 2 modes x 5 seed(s)"``, ``"7 mixers x 1 mode
    (offline) x 5 seed(s)"``; for an ablation the
    variants by the modes they ran in (a variant set trained online only says so), e.g.
    ``"3 variants (2 online only, 1 offline only) of 3 mixers x 3 seed(s), plus 1 d3rlpy
    reference (offline, x 3 seed(s))"``."""
    seeds = f"{len(config.seeds)} seed(s)"
    mixers = f"{len(config.mixers)} mixer{'s' if len(config.mixers) != 1 else ''}"
    if not config.variants:  # both modes: "x 2 modes"; one: named
        modes = "2 modes" if len(config.modes) == 2 else f"1 mode ({config.modes[0]})"
        return f"{mixers} x {modes} x {seeds}"
    by_modes: dict[tuple[str, ...], int] = {}
    references = 0
    for _name, _train, modes, reference in config.variant_grid():
        if reference:
            references += bool(modes)
        elif modes:
            by_modes[modes] = by_modes.get(modes, 0) + 1
    n = sum(by_modes.values())
    kinds = [f"{k} {'in both modes' if len(m) == 2 else m[0] + ' only'}"
             for m, k in sorted(by_modes.items(), key=lambda mk: (-len(mk[0]), mk[0]))]
    text = f"{n} variant{'s' if n != 1 else ''} ({', '.join(kinds)}) of {mixers} x {seeds}"
    if references:
        text += (f", plus {references} d3rlpy reference{'s' if references != 1 else ''} "
                 f"(offline, x {seeds})")
    return text


def reproduce_intro(config: Any, *, departments: Sequence[str], synthetic: bool,
                    skipped: Mapping[str, str]) -> str:
    """The first paragraph of the `reproduce` report: what was run, on which patients, and
    which departments were skipped and why."""
    counts = sorted({config.cases_of(d) for d in departments})
    data = ("cases from the given source" if not synthetic else
            f"{counts[0]} synthetic cases each" if len(counts) == 1 else
            "synthetic cases " + ", ".join(f"{config.cases_of(d)} ({d})" for d in departments))
    text = (f"Preset `{config.preset}`: {len(departments)} department(s) ({', '.join(departments)}), "
            f"{data}, patient model `{config.sim_model}`, {_grid_words(config)}. "
            + second_env_note(synthetic))
    for dept, why in skipped.items():
        text += f"\n\nDepartment {dept}: {why}."
    return text
