"""The evaluation report: tables and figures -> ``report.md`` and a self-contained ``report.html``.

A :class:`Report` is a list of sections: a title, an "honest reading" paragraph (text the
caller writes, or drafts with :func:`draft_reading`), :class:`Table` s, :class:`FigureItem` s,
the resolved config (a dict, shown as JSON), package versions (:func:`package_versions`) and
timings per stage. :func:`write_report` writes

* ``report.md``: GitHub markdown; figures as PNG files under ``figures/`` linked relatively;
* ``report.html``: ONE file with everything inside: figures as base64 PNG ``<img>``, tables
  as HTML, a few lines of inline CSS; no script, no external reference;
* ``tables/<name>.csv``: the numbers behind each table.

The table builders compute the paper's tables from per-case metrics
(:func:`vdmadrl.eval.metrics.case_metrics`):

* :func:`table_iii`: per department, one row per method (mixer x mode, seeds pooled) with
  human experience as the baseline row; CR and MDPE (mean +- SD [min, max] over test
  cases, and the 95 % CI over seeds when there are several) on the learned model and on the
  true patient side by side, with the difference of the means (learned - true);
* :func:`metrics_table`: per department and env, the other metrics (MDAPE, wobble,
  divergence, time in band, global score, drug use, hypotension).

Best and worst are marked among the trained agents (rows with a mixer) per column, by each
metric's direction (:data:`vdmadrl.eval.metrics.METRICS`); baselines and references (human,
clinician, PID, replay) are shown, not ranked. Marks are textual ("(best)", "(worst)") as
well as styled, so they survive copying and colour blindness.
"""

from __future__ import annotations

import base64
import html
import importlib.metadata
import io
import json
import logging
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from vdmadrl.eval.metrics import METRICS, summarize

__all__ = [
    "DEFAULT_PACKAGES",
    "MIXER_ORDER",
    "FigureItem",
    "Report",
    "Table",
    "best_and_worst",
    "default_figures",
    "draft_reading",
    "metrics_table",
    "package_versions",
    "patient_model_table",
    "render_html",
    "render_markdown",
    "table_iii",
    "write_report",
]

log = logging.getLogger(__name__)

DEFAULT_PACKAGES: tuple[str, ...] = ("vdmadrl", "numpy", "pandas", "scikit-learn", "torch",
                                     "vitaldb", "pettingzoo", "xgboost", "matplotlib")
MIXER_ORDER: tuple[str, ...] = ("vdn", "qmix", "cw_qmix", "ow_qmix", "qplex", "qtran", "qatten")
"""Row order of the agents (the paper's Table III order), online before offline."""
MIXER_LABELS: dict[str, str] = {"vdn": "VDN", "qmix": "QMIX", "cw_qmix": "CW-QMIX",
                                "ow_qmix": "OW-QMIX", "qplex": "QPLEX", "qtran": "QTRAN",
                                "qatten": "Qatten"}
REFERENCE_ORDER: tuple[str, ...] = ("clinician", "pid", "replay")
REFERENCE_LABELS: dict[str, str] = {"clinician": "clinician (synthetic, TCI)",
                                    "pid": "PID (BIS; remifentanil at a fixed ratio)",
                                    "replay": "replay (recorded doses, open loop)"}
EVAL_ENVS: tuple[str, ...] = ("learned", "true")
ENV_LABELS: dict[str, str] = {"learned": "learned model", "true": "true patient"}
_DASH = "—"


# ---------------------------------------------------------------------------------------------
# sections
# ---------------------------------------------------------------------------------------------


@dataclass(eq=False)
class Table:
    """A table as a reader sees it.

    Attributes:
        name: file-safe identifier (the CSV is ``tables/<name>.csv``).
        title: heading.
        data: the displayed cells (strings or numbers); the index is the row label.
        marks: optional frame of the same shape with ``"best"``, ``"worst"`` or ``""``.
        numeric: optional numbers behind the table (written as the CSV; default ``data``).
        caption: a sentence under the title.
    """

    name: str
    title: str
    data: pd.DataFrame
    marks: pd.DataFrame | None = None
    numeric: pd.DataFrame | None = None
    caption: str = ""

    def __post_init__(self) -> None:
        if not re.fullmatch(r"[A-Za-z0-9_.-]+", self.name):
            raise ValueError(f"table name {self.name!r} must be file-safe ([A-Za-z0-9_.-])")
        if self.marks is not None and self.marks.shape != self.data.shape:
            raise ValueError(f"table {self.name}: marks shape {self.marks.shape} != data shape "
                             f"{self.data.shape}")

    def mark(self, i: int, j: int) -> str:
        return "" if self.marks is None else str(self.marks.iat[i, j] or "")


@dataclass(eq=False)
class FigureItem:
    """A figure: a matplotlib Figure or the path of a PNG."""

    name: str
    title: str
    figure: Figure | str | Path
    caption: str = ""

    def __post_init__(self) -> None:
        if not re.fullmatch(r"[A-Za-z0-9_.-]+", self.name):
            raise ValueError(f"figure name {self.name!r} must be file-safe ([A-Za-z0-9_.-])")

    def png_bytes(self, dpi: int) -> bytes:
        if isinstance(self.figure, Figure):
            buf = io.BytesIO()
            self.figure.savefig(buf, format="png", dpi=dpi)
            return buf.getvalue()
        path = Path(self.figure)
        if not path.exists():
            raise FileNotFoundError(f"figure {self.name}: {path} does not exist")
        data = path.read_bytes()
        if not data.startswith(b"\x89PNG"):
            raise ValueError(f"figure {self.name}: {path} is not a PNG")
        return data


@dataclass(eq=False)
class Report:
    """Everything a report shows, in order.

    Attributes:
        title: the page title.
        reading: the "honest reading" paragraph(s); blank lines separate paragraphs.
        tables, figures: the sections.
        config: the resolved configuration (JSON-serialisable).
        versions: package -> version (:func:`package_versions`).
        timings_s: stage -> seconds.
        intro: optional text under the title (what was run).
    """

    title: str
    reading: str
    tables: list[Table] = field(default_factory=list)
    figures: list[FigureItem] = field(default_factory=list)
    config: Mapping[str, Any] = field(default_factory=dict)
    versions: Mapping[str, str] = field(default_factory=dict)
    timings_s: Mapping[str, float] = field(default_factory=dict)
    intro: str = ""


def package_versions(names: Sequence[str] = DEFAULT_PACKAGES) -> dict[str, str]:
    """Installed version of each distribution (``"not installed"`` when absent)."""
    out = {}
    for n in names:
        try:
            out[n] = importlib.metadata.version(n)
        except importlib.metadata.PackageNotFoundError:
            out[n] = "not installed"
    return out


# ---------------------------------------------------------------------------------------------
# method rows
# ---------------------------------------------------------------------------------------------


def _method_info(cm: pd.DataFrame) -> pd.DataFrame:
    info = cm.groupby("method", sort=False)[["mixer", "mode"]].first()
    return info


def _row_order(cm: pd.DataFrame, baseline: str) -> list[str]:
    info = _method_info(cm)
    agents = info[info["mixer"] != ""]
    mix_rank = {m: i for i, m in enumerate(MIXER_ORDER)}
    mode_rank = {"online": 0, "offline": 1, "": 2}
    agent_rows = sorted(agents.index, key=lambda m: (mix_rank.get(agents.at[m, "mixer"], 99),
                                                     agents.at[m, "mixer"],
                                                     mode_rank.get(agents.at[m, "mode"], 3), m))
    others = [m for m in info.index if m not in agents.index and m != baseline]
    ref_rank = {m: i for i, m in enumerate(REFERENCE_ORDER)}
    others = sorted(others, key=lambda m: (ref_rank.get(m, 99), m))
    head = [baseline] if baseline in info.index else []
    return [*head, *agent_rows, *others]


def _display_name(method: str, info: pd.DataFrame, baseline: str) -> str:
    if method == baseline:
        return f"{method} (recorded)"
    mixer, mode = info.at[method, "mixer"], info.at[method, "mode"]
    if mixer:
        return f"{MIXER_LABELS.get(mixer, mixer)} ({mode})" if mode else MIXER_LABELS.get(mixer, mixer)
    return REFERENCE_LABELS.get(method, method)


def _rank_marks(values: pd.Series, ranked: Sequence[str], better: str | None) -> dict[str, str]:
    """best/worst among ``ranked`` rows of ``values`` (index = method)."""
    v = values.reindex(ranked).astype(float)
    v = v[np.isfinite(v)]
    if better is None or len(v) < 2:
        return {}
    score = {"higher": -v, "lower": v, "zero": v.abs()}[better]
    if score.max() == score.min():
        return {}
    return {str(score.idxmin()): "best", str(score.idxmax()): "worst"}


def _fmt(x: float, digits: int) -> str:
    if x is None or (isinstance(x, float) and np.isnan(x)):
        return _DASH
    if np.isinf(x):
        return "inf" if x > 0 else "-inf"
    return f"{x:.{digits}f}"


def _cell(s: pd.Series | None, digits: int, scale: float = 1.0, *, full: bool = True,
          ci: bool = True) -> str:
    if s is None or s["n_cases"] == 0:
        return _DASH
    txt = f"{_fmt(s['mean'] * scale, digits)} ± {_fmt(s['std'] * scale, digits)}"
    if full:
        txt += f" [{_fmt(s['min'] * scale, digits)}, {_fmt(s['max'] * scale, digits)}]"
    if ci and s["n_seeds"] >= 2 and np.isfinite(s["ci95_low"]):
        txt += (f"; 95% CI {_fmt(s['ci95_low'] * scale, digits)} to "
                f"{_fmt(s['ci95_high'] * scale, digits)} ({int(s['n_seeds'])} seeds)")
    return txt


def _summary_lookup(summary: pd.DataFrame) -> dict[tuple[str, str, str], pd.Series]:
    return {(r["method"], r["env"], r["metric"]): r for _, r in summary.iterrows()}


def _warn_case_mismatch(cm: pd.DataFrame, baseline: str) -> list[str]:
    """Log (and return) the method/env/seed groups whose cases differ from the baseline's."""
    out = []
    for dep, d in cm.groupby("department"):
        ref = set(d.loc[d["method"] == baseline, "caseid"])
        if not ref:
            continue
        for (m, env, seed), g in d[d["method"] != baseline].groupby(["method", "env", "seed"]):
            if set(g["caseid"]) != ref:
                msg = (f"{dep}: {m} on {env} (seed {seed}) has {g['caseid'].nunique()} cases, "
                       f"the {baseline} baseline {len(ref)}; not the same test cases")
                log.warning(msg)
                out.append(msg)
    return out


# ---------------------------------------------------------------------------------------------
# Table III
# ---------------------------------------------------------------------------------------------

_TABLE_III_METRICS: tuple[tuple[str, int], ...] = (("cr", 2), ("mdpe_pct", 2))


def patient_model_table(name: str, title: str, table: pd.DataFrame, winners: Mapping[str, str],
                        *, digits: int = 4, caption: str = "") -> Table:
    """A ``sim compare`` table (models x features) with each feature's winner marked.

    ``winners`` maps a feature to its winning model
    (:func:`vdmadrl.sim.compare.column_winners`); a model without a value for a feature
    (PK/PD predicts BIS, CP and CE only) shows a dash.
    """
    table = table.astype(float)
    marks = pd.DataFrame("", index=table.index, columns=table.columns)
    for col, model in winners.items():
        marks.loc[model, col] = "best"
    data = table.map(lambda x: _fmt(x, digits))
    return Table(name, title, data, marks=marks, numeric=table, caption=caption)


def table_iii(case_metrics: pd.DataFrame, *, baseline: str = "human",
              envs: Sequence[str] = EVAL_ENVS) -> list[Table]:
    """The paper's Table III per department, on the learned model and the true patient.

    Rows: the baseline (human experience, from the record), the trained agents (mixer x
    mode, seeds pooled, in :data:`MIXER_ORDER`), then references (clinician, PID, replay).
    Columns per metric (CR, MDPE %): one per env, ``mean ± SD [min, max]`` over test cases
    (plus the 95 % CI over seeds with two or more seeds), and ``Δ`` = mean on the learned
    model - mean on the true patient. The baseline is the same record under both env
    columns (it is not a rollout), so its Δ is "—". Best/worst: highest/lowest CR, MDPE
    closest to/farthest from 0, among the agents, per env column.

    Returns:
        One :class:`Table` per department; ``numeric`` holds the numbers (columns
        ``<metric>_<env>_<stat>`` and ``<metric>_diff_mean``).
    """
    cm = case_metrics
    missing = [c for c in ("method", "env", "department", "mixer", "mode", "seed")
               if c not in cm.columns]
    if missing:
        raise ValueError(f"case_metrics lacks columns {missing}")
    metrics = [m for m, _ in _TABLE_III_METRICS]
    _warn_case_mismatch(cm, baseline)
    summary = summarize(cm, by=("method", "env", "department"), metrics=metrics)
    tables = []
    for dep in sorted(cm["department"].unique()):
        cmd = cm[cm["department"] == dep]
        info = _method_info(cmd)
        order = _row_order(cmd, baseline)
        ranked = [m for m in order if info.at[m, "mixer"] != ""]
        look = _summary_lookup(summary[summary["department"] == dep])

        def get(m: str, env: str, metric: str, look=look) -> pd.Series | None:
            return look.get((m, "recorded" if m == baseline else env, metric))

        cols, num_cols = [], []
        disp: dict[str, list[str]] = {}
        num: dict[str, list[float]] = {}
        marks: dict[str, list[str]] = {}
        for metric, digits in _TABLE_III_METRICS:
            info_m = METRICS[metric]
            unit = f" ({info_m.unit})" if info_m.unit else ""
            for env in envs:
                col = f"{info_m.label}{unit}, {ENV_LABELS.get(env, env)}"
                cols.append(col)
                disp[col] = [_cell(get(m, env, metric), digits) for m in order]
                means = pd.Series({m: (get(m, env, metric)["mean"] if get(m, env, metric)
                                       is not None else np.nan) for m in order})
                mk = _rank_marks(means, ranked, info_m.better)
                marks[col] = [mk.get(m, "") for m in order]
                for stat in ("mean", "std", "min", "max", "n_cases", "seed_mean", "ci95_low",
                             "ci95_high"):
                    key = f"{metric}_{env}_{stat}"
                    num_cols.append(key)
                    num[key] = [float(s[stat]) if (s := get(m, env, metric)) is not None
                                else np.nan for m in order]
            if len(envs) == 2:
                col = f"Δ{info_m.label} ({envs[0]} − {envs[1]})"
                cols.append(col)
                vals = []
                for m in order:
                    a, b = get(m, envs[0], metric), get(m, envs[1], metric)
                    if m == baseline or a is None or b is None:
                        vals.append(np.nan)
                    else:
                        vals.append(float(a["mean"] - b["mean"]))
                disp[col] = [_fmt(v, digits) if np.isfinite(v) else _DASH for v in vals]
                marks[col] = [""] * len(order)
                key = f"{metric}_diff_mean"
                num_cols.append(key)
                num[key] = vals
        index = pd.Index([_display_name(m, info, baseline) for m in order], name="method")
        data = pd.DataFrame({c: disp[c] for c in cols}, index=index)
        mk = pd.DataFrame({c: marks[c] for c in cols}, index=index)
        numeric = pd.DataFrame({c: num[c] for c in num_cols}, index=pd.Index(order, name="method"))
        numeric.insert(0, "department", dep)
        n_cases = int(cmd.loc[cmd["method"] == baseline, "caseid"].nunique()) \
            if baseline in info.index else int(cmd["caseid"].nunique())
        tables.append(Table(
            name=f"table_iii_{dep}",
            title=f"Table III ({dep}): cumulative reward and MDPE, learned model vs true patient",
            data=data, marks=mk, numeric=numeric,
            caption=(f"{n_cases} test cases. Cells: mean ± SD [min, max] over test cases "
                     f"(seeds pooled; 95% CI over seed means when there are several seeds). "
                     f"Human experience is the recorded trajectory, identical under both "
                     f"columns. Δ = mean on the learned model − mean on the true patient. "
                     f"Best/worst among the trained agents per column."),
        ))
    return tables


# ---------------------------------------------------------------------------------------------
# the other metrics
# ---------------------------------------------------------------------------------------------

_OTHER_METRICS: tuple[tuple[str, int, float, str], ...] = (
    ("mdape_pct", 1, 1.0, "MDAPE (%)"),
    ("abs_mdpe_pct", 1, 1.0, "|MDPE| (%)"),
    ("wobble_pct", 1, 1.0, "Wobble (%)"),
    ("divergence_pct_h", 1, 1.0, "Divergence (%/h)"),
    ("bis_40_60_frac", 1, 100.0, "BIS 40-60 (% time)"),
    ("bis_lt40_frac", 1, 100.0, "BIS < 40 (% time)"),
    ("bis_gt60_frac", 1, 100.0, "BIS > 60 (% time)"),
    ("global_score", 1, 1.0, "Global score"),
    ("ppf_mg_kg_h", 2, 1.0, "Propofol (mg/kg/h)"),
    ("rftn_ug_kg_min", 3, 1.0, "Remifentanil (ug/kg/min)"),
    ("map_lt65_frac", 1, 100.0, "MAP < 65 mmHg (% time)"),
)


def metrics_table(case_metrics: pd.DataFrame, *, baseline: str = "human",
                  envs: Sequence[str] = EVAL_ENVS) -> list[Table]:
    """The other metrics, one table per department x env: cells ``mean ± SD`` over cases.

    Columns: MDAPE, |MDPE|, wobble, divergence (%/h), % time with BIS 40-60 / < 40 / > 60,
    global score (Liu 2006), propofol mg/kg/h, remifentanil ug/kg/min, % time MAP < 65 mmHg.
    Rows and marks as :func:`table_iii` (drug use is not ranked).
    """
    metrics = [m for m, *_ in _OTHER_METRICS]
    summary = summarize(case_metrics, by=("method", "env", "department"), metrics=metrics)
    tables = []
    for dep in sorted(case_metrics["department"].unique()):
        cmd = case_metrics[case_metrics["department"] == dep]
        info = _method_info(cmd)
        order = _row_order(cmd, baseline)
        ranked = [m for m in order if info.at[m, "mixer"] != ""]
        look = _summary_lookup(summary[summary["department"] == dep])
        for env in envs:
            if env not in set(cmd["env"]):
                continue

            def get(m: str, metric: str, look=look, env=env) -> pd.Series | None:
                return look.get((m, "recorded" if m == baseline else env, metric))

            disp, marks, num = {}, {}, {}
            for metric, digits, scale, label in _OTHER_METRICS:
                disp[label] = [_cell(get(m, metric), digits, scale, full=False, ci=False)
                               for m in order]
                means = pd.Series({m: (s["mean"] if (s := get(m, metric)) is not None
                                       else np.nan) for m in order})
                mk = _rank_marks(means, ranked, METRICS[metric].better)
                marks[label] = [mk.get(m, "") for m in order]
                num[f"{metric}_mean"] = means.to_numpy()
                num[f"{metric}_std"] = [float(s["std"]) if (s := get(m, metric)) is not None
                                        else np.nan for m in order]
            index = pd.Index([_display_name(m, info, baseline) for m in order], name="method")
            numeric = pd.DataFrame(num, index=pd.Index(order, name="method"))
            numeric.insert(0, "env", env)
            numeric.insert(0, "department", dep)
            tables.append(Table(
                name=f"metrics_{dep}_{env}",
                title=f"Other metrics ({dep}, {ENV_LABELS.get(env, env)})",
                data=pd.DataFrame(disp, index=index),
                marks=pd.DataFrame(marks, index=index), numeric=numeric,
                caption=("Mean ± SD over test cases (seeds pooled). Varvel (1992) MDAPE, "
                         "wobble and divergence with PE = (BIS − 50)/50 × 100; global score "
                         "= (MDAPE + wobble) / fraction of time with BIS 40-60 (Liu 2006). "
                         "Human experience is the record. Best/worst among the trained "
                         "agents per column; drug use is not ranked."),
            ))
    return tables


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
                    caseid: int | None = None) -> list[FigureItem]:
    """The paper's figures from one evaluation: best and worst agent by mean CR on the
    learned model (the paper's protocol), then

    * ``mdape_box``: their MDAPE box plots against human experience, both envs;
    * ``trajectories_<env>_<department>``: the 12-panel figure with both, plus the
      references present (clinician, PID), on each env and department;
    * ``case_study``: one test case (``caseid``, default the first case of the first
      department) on the true patient (the learned model if there is none), best agent
      against human experience.
    """
    from vdmadrl.eval import figures as F

    best, worst = best_and_worst(case_metrics)
    pair = [best] if best == worst else [best, worst]
    present = set(case_metrics["method"])
    refs = [r for r in references if r in present]
    items = [FigureItem("mdape_box", "MDAPE of the best and worst models vs human experience",
                        F.mdape_boxplot(case_metrics, pair),
                        caption=f"Best {best}, worst {worst} (mean CR on the learned model).")]
    envs = [e for e in EVAL_ENVS if e in set(frame["env"])]
    for env in envs:
        for dep in sorted(frame["department"].unique()):
            items.append(FigureItem(
                f"trajectories_{env}_{dep}",
                f"Mean trajectories, {ENV_LABELS[env]}, {dep}",
                F.trajectory_figure(frame, [*pair, *refs], env=env, department=dep)))
    if caseid is None:
        first_dep = sorted(frame["department"].unique())[0]
        caseid = int(frame.loc[(frame["department"] == first_dep)
                               & (frame["env"] == "recorded"), "caseid"].min())
    env = "true" if "true" in envs else envs[0]
    items.append(FigureItem("case_study", f"Case {caseid}: human vs {best}",
                            F.case_study_figure(frame, caseid, [best], env=env)))
    return items


# ---------------------------------------------------------------------------------------------
# honest reading
# ---------------------------------------------------------------------------------------------


def draft_reading(case_metrics: pd.DataFrame, *, env: str = "true", baseline: str = "human",
                  references: Sequence[str] = ("clinician", "pid")) -> str:
    """A factual first draft of the "honest reading": numbers, no adjectives.

    Per department: the best agent on ``env`` by mean CR, its CR, MDAPE and time in 40-60
    against the baseline and each reference present; and the mean gap CR(learned) -
    CR(true) over the agents that were run on both. The caller edits or replaces it.
    """
    summary = summarize(case_metrics, by=("method", "env", "department"),
                        metrics=("cr", "mdape_pct", "bis_40_60_frac"))
    out = []
    for dep in sorted(case_metrics["department"].unique()):
        cmd = case_metrics[case_metrics["department"] == dep]
        info = _method_info(cmd)
        agents = [m for m in info.index if info.at[m, "mixer"] != ""]
        sub = _summary_lookup(summary[summary["department"] == dep])
        cr_env = {m: sub[(m, env, "cr")]["mean"] for m in agents if (m, env, "cr") in sub}
        if not cr_env:
            out.append(f"{dep}: no trained agent was evaluated on the {env} patient.")
            continue
        best = max(cr_env, key=cr_env.get)

        def desc(m: str, e: str, sub=sub) -> str:
            cr, md, tib = (sub.get((m, e, k)) for k in ("cr", "mdape_pct", "bis_40_60_frac"))
            if cr is None:
                return f"{m}: not evaluated"
            return (f"{m}: CR {cr['mean']:.1f}, MDAPE {md['mean']:.1f} %, BIS 40-60 "
                    f"{100 * tib['mean']:.0f} % of the time")

        parts = [f"{dep}, on the {ENV_LABELS.get(env, env)}: best agent by CR is "
                 f"{_display_name(best, info, baseline)} ({desc(best, env)})."]
        for r in references:
            if (r, env, "cr") in sub:
                parts.append(f"{desc(r, env)}.")
        if (baseline, "recorded", "cr") in sub:
            parts.append(f"Recorded {desc(baseline, 'recorded')}.")
        n_better = sum(1 for m in agents if m in cr_env and any(
            (r, env, "cr") in sub and cr_env[m] > sub[(r, env, "cr")]["mean"] for r in references))
        parts.append(f"{n_better} of {len(cr_env)} agents exceed the CR of at least one of "
                     f"{', '.join(r for r in references if (r, env, 'cr') in sub) or 'no reference'}.")
        gaps = [sub[(m, "learned", "cr")]["mean"] - sub[(m, "true", "cr")]["mean"]
                for m in agents if (m, "learned", "cr") in sub and (m, "true", "cr") in sub]
        if gaps:
            parts.append(f"Mean CR gap, learned model − true patient, over {len(gaps)} agents: "
                         f"{np.mean(gaps):+.1f} (range {np.min(gaps):+.1f} to {np.max(gaps):+.1f}).")
        out.append(" ".join(parts))
    return "\n\n".join(out)


# ---------------------------------------------------------------------------------------------
# rendering
# ---------------------------------------------------------------------------------------------

_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:2em auto;
max-width:1400px;padding:0 1em;color:#222;line-height:1.45}
h1{border-bottom:2px solid #0072B2;padding-bottom:.2em}
h2{margin-top:1.6em;border-bottom:1px solid #ccc}
table{border-collapse:collapse;margin:.6em 0 1.2em;font-size:.86em}
th,td{border:1px solid #bbb;padding:.25em .5em;text-align:right;vertical-align:top}
th{background:#eef3f8}
td.row{text-align:left;font-weight:600;white-space:nowrap}
td.best{background:#d7ecf9;font-weight:700}
td.worst{background:#fbe3d0;font-style:italic}
.caption{color:#555;font-size:.9em;max-width:70em}
figure{margin:1em 0}
img{max-width:100%;height:auto;border:1px solid #ddd}
pre{background:#f6f6f6;padding:.8em;overflow-x:auto;font-size:.85em}
.reading{background:#fff8e1;border-left:4px solid #E69F00;padding:.6em 1em}
""".strip()

_MARK_TEXT = {"best": " (best)", "worst": " (worst)"}


def _md_escape(x: Any) -> str:
    return str(x).replace("|", "\\|").replace("\n", " ")


def _md_table(t: Table) -> str:
    cols = [t.data.index.name or "", *map(str, t.data.columns)]
    lines = ["| " + " | ".join(_md_escape(c) for c in cols) + " |",
             "|" + "|".join([":---", *["---:"] * len(t.data.columns)]) + "|"]
    for i, (idx, row) in enumerate(t.data.iterrows()):
        cells = [_md_escape(idx)]
        for j, v in enumerate(row.tolist()):
            mk = t.mark(i, j)
            txt = _md_escape(v)
            if mk == "best":
                txt = f"**{txt}**{_MARK_TEXT['best']}"
            elif mk == "worst":
                txt = f"_{txt}_{_MARK_TEXT['worst']}"
            cells.append(txt)
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _html_table(t: Table) -> str:
    e = html.escape
    head = "".join(f"<th>{e(str(c))}</th>" for c in [t.data.index.name or "", *t.data.columns])
    rows = []
    for i, (idx, row) in enumerate(t.data.iterrows()):
        cells = [f'<td class="row">{e(str(idx))}</td>']
        for j, v in enumerate(row.tolist()):
            mk = t.mark(i, j)
            cls = f' class="{mk}"' if mk in _MARK_TEXT else ""
            cells.append(f"<td{cls}>{e(str(v))}{e(_MARK_TEXT.get(mk, ''))}</td>")
        rows.append("<tr>" + "".join(cells) + "</tr>")
    return (f"<table><thead><tr>{head}</tr></thead><tbody>" + "".join(rows)
            + "</tbody></table>")


def _paragraphs(text: str) -> list[str]:
    return [p.strip() for p in re.split(r"\n\s*\n", text.strip()) if p.strip()]


def _config_json(config: Mapping[str, Any]) -> str:
    return json.dumps(config, indent=2, sort_keys=True, default=str)


def _timings_rows(timings: Mapping[str, float]) -> list[tuple[str, str]]:
    rows = [(k, f"{v:.1f}") for k, v in timings.items()]
    if timings:
        rows.append(("total", f"{sum(timings.values()):.1f}"))
    return rows


def _render_pngs(report: Report, dpi: int) -> dict[str, bytes]:
    return {f.name: f.png_bytes(dpi) for f in report.figures}


def render_markdown(report: Report, out_dir: str | Path, *, figure_dir: str = "figures",
                    dpi: int = 110, pngs: Mapping[str, bytes] | None = None) -> str:
    """The markdown text; writes each figure as ``out_dir/figure_dir/<name>.png``.

    ``pngs`` (figure name -> PNG bytes) reuses figures already rendered."""
    pngs = pngs if pngs is not None else _render_pngs(report, dpi)
    out_dir = Path(out_dir)
    (out_dir / figure_dir).mkdir(parents=True, exist_ok=True)
    md = [f"# {report.title}", ""]
    if report.intro:
        md += [*_paragraphs(report.intro), ""]
    md += ["## Honest reading", ""]
    for p in _paragraphs(report.reading):
        md += [p, ""]
    for t in report.tables:
        md += [f"## {t.title}", ""]
        if t.caption:
            md += [f"_{t.caption}_", ""]
        md += [_md_table(t), ""]
    if report.figures:
        md += ["## Figures", ""]
    for f in report.figures:
        rel = f"{figure_dir}/{f.name}.png"
        (out_dir / rel).write_bytes(pngs[f.name])
        md += [f"### {f.title}", "", f"![{f.title}]({rel})", ""]
        if f.caption:
            md += [f"_{f.caption}_", ""]
    md += ["## Configuration", "", "```json", _config_json(report.config), "```", ""]
    md += ["## Package versions", "", "| package | version |", "|:---|:---|"]
    md += [f"| {_md_escape(k)} | {_md_escape(v)} |" for k, v in report.versions.items()]
    md += ["", "## Timings", "", "| stage | seconds |", "|:---|---:|"]
    md += [f"| {_md_escape(k)} | {v} |" for k, v in _timings_rows(report.timings_s)]
    return "\n".join(md) + "\n"


def render_html(report: Report, *, dpi: int = 110,
                pngs: Mapping[str, bytes] | None = None) -> str:
    """One self-contained HTML page (inline CSS, figures as base64 PNG, no external links)."""
    pngs = pngs if pngs is not None else _render_pngs(report, dpi)
    e = html.escape
    body = [f"<h1>{e(report.title)}</h1>"]
    body += [f"<p>{e(p)}</p>" for p in _paragraphs(report.intro)]
    body.append('<h2>Honest reading</h2><div class="reading">'
                + "".join(f"<p>{e(p)}</p>" for p in _paragraphs(report.reading)) + "</div>")
    for t in report.tables:
        body.append(f'<h2 id="{e(t.name)}">{e(t.title)}</h2>')
        if t.caption:
            body.append(f'<p class="caption">{e(t.caption)}</p>')
        body.append(_html_table(t))
    if report.figures:
        body.append("<h2>Figures</h2>")
    for f in report.figures:
        b64 = base64.b64encode(pngs[f.name]).decode("ascii")
        cap = f"<figcaption class=\"caption\">{e(f.caption)}</figcaption>" if f.caption else ""
        body.append(f'<figure id="{e(f.name)}"><h3>{e(f.title)}</h3>'
                    f'<img alt="{e(f.title)}" src="data:image/png;base64,{b64}">{cap}</figure>')
    body.append(f"<h2>Configuration</h2><pre>{e(_config_json(report.config))}</pre>")
    body.append("<h2>Package versions</h2><table><thead><tr><th>package</th><th>version</th>"
                "</tr></thead><tbody>" + "".join(
                    f'<tr><td class="row">{e(k)}</td><td>{e(str(v))}</td></tr>'
                    for k, v in report.versions.items()) + "</tbody></table>")
    body.append("<h2>Timings</h2><table><thead><tr><th>stage</th><th>seconds</th></tr></thead>"
                "<tbody>" + "".join(f'<tr><td class="row">{e(k)}</td><td>{e(v)}</td></tr>'
                                    for k, v in _timings_rows(report.timings_s))
                + "</tbody></table>")
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{e(report.title)}</title><style>{_CSS}</style></head><body>\n"
            + "\n".join(body) + "\n</body></html>\n")


def write_report(report: Report, out_dir: str | Path, *, dpi: int = 110) -> dict[str, Path]:
    """Write ``report.md`` (+ ``figures/*.png``), ``report.html`` and ``tables/*.csv``.

    Returns:
        ``{"md": ..., "html": ..., "tables": <dir>, "figures": <dir>}``.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    names = [t.name for t in report.tables] + [f.name for f in report.figures]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"duplicate table/figure names {dup}")
    md_path, html_path = out_dir / "report.md", out_dir / "report.html"
    pngs = _render_pngs(report, dpi)
    md_path.write_text(render_markdown(report, out_dir, pngs=pngs), encoding="utf-8")
    html_path.write_text(render_html(report, pngs=pngs), encoding="utf-8")
    tdir = out_dir / "tables"
    tdir.mkdir(exist_ok=True)
    for t in report.tables:
        (t.numeric if t.numeric is not None else t.data).to_csv(tdir / f"{t.name}.csv")
    log.info("wrote %s and %s", md_path, html_path)
    return {"md": md_path, "html": html_path, "tables": tdir, "figures": out_dir / "figures"}
