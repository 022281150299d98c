"""The tables of the stages before the evaluation: the patient-model comparison (the paper's
Tables I/II, each feature's winner) and the cohort funnel. Pure builders, DataFrame in,
:class:`~vdmadrl.eval.report.Table` out; ``sim compare`` and the ``reproduce`` report use them.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import pandas as pd

from vdmadrl.eval.report import Table
from vdmadrl.eval.tables import format_number
from vdmadrl.signals import SIGNALS
from vdmadrl.sim.compare import column_contenders, column_winners, complete_rows

__all__ = [
    "column_contenders",  # the winners' rule (vdmadrl.sim.compare), handed on
    "column_winners",
    "complete_rows",
    "funnel_table",
    "patient_model_table",
    "patient_model_tables",
]


def patient_model_table(name: str, title: str, table: pd.DataFrame, *, best: str,
                        fmt: str = ".4f", partial: str = "", caption: str = "") -> Table:
    """A ``sim compare`` table (models x features) with each feature's winner marked.

    Args:
        name, title, caption: as :class:`Table`.
        table: models x features (and optionally ``"total"``), numbers.
        best: ``"min"`` or ``"max"``: the winners are :func:`column_winners`'s.
        fmt: the format spec of a cell (``".3f"``, ``".3g"``); a model without a value for
            a feature (PK/PD predicts BIS, CP and CE only) shows :data:`~vdmadrl.eval.tables.DASH`.
        partial: text appended to the total of a model that lacks some features (its total
            covers fewer features and does not compete), e.g. ``" (partial)"``.
    """
    table = table.astype(float).rename_axis(table.index.name or "model")
    winners = column_winners(table, best)
    marks = pd.DataFrame("", index=table.index, columns=table.columns)
    for col, model in winners.items():
        marks.loc[model, col] = "best"
    data = table.map(lambda x: format_number(x, fmt))
    if partial and "total" in table.columns:
        part = table.index.difference(complete_rows(table))
        has = table.loc[part, "total"].notna()
        data.loc[has.index[has], "total"] += partial
    return Table(name, title, data, marks=marks, numeric=table, caption=caption)


_COMPARE_TABLES: tuple[tuple[str, str, str, str], ...] = (
    ("rmse_scaled", "Table I: RMSE on the authors' scale (global min-max)", "min", ".3g"),
    ("rmse", "RMSE in physical units", "min", ".3f"),
    ("r2", "Table II: R^2 (per case, averaged over cases)", "max", ".3f"),
    ("r2_pooled", "R^2 pooled over all test rows", "max", ".3f"),
    ("rmse_open_loop", "Open-loop RMSE in physical units (model fed its own predictions)",
     "min", ".3f"),
)


def patient_model_tables(tables: Mapping[str, pd.DataFrame], winners: pd.DataFrame) -> list[Table]:
    """The tables of ``sim compare``'s ``tables.md``.

    Args:
        tables: ``rmse_scaled`` (Table I), ``rmse`` (physical units), ``r2`` (Table II),
            ``r2_pooled``, ``rmse_open_loop``: models x features
            (:func:`vdmadrl.sim.compare.score_predictions`).
        winners: one row per feature: ``feature``, ``best_rmse``, ``best_r2`` (model names).

    Returns:
        The five tables (:func:`patient_model_table`: winners marked, a partial total marked
        "(partial)"), then the best model per feature.
    """
    units = "Units: " + ", ".join(f"{c} {SIGNALS[c].unit}" for c in tables["rmse"].columns) + "."
    out = [patient_model_table(key, title, tables[key], best=best, fmt=fmt, partial=" (partial)",
                               caption=units if key == "rmse" else "")
           for key, title, best, fmt in _COMPARE_TABLES]
    best = winners.set_index("feature")[["best_rmse", "best_r2"]].rename(
        columns={"best_rmse": "lowest RMSE", "best_r2": "highest R^2"})
    return [*out, Table("winners", "Best model per feature", best)]


def funnel_table(department: str, facts: Mapping[str, Any]) -> Table:
    """The cohort funnel of one department from the data stage's facts.

    ``facts``: ``funnel`` (``[(rule, cases left), ...]``), ``n_kept``, ``n_selected``,
    ``n_steps`` (30-s steps kept) and ``dropped`` (stage -> cases); missing keys count 0."""
    funnel = pd.DataFrame(facts.get("funnel", []),
                          columns=["rule", "cases left"]).set_index("rule")
    return Table(f"funnel_{department}", f"Cohort funnel, {department}", funnel,
                 caption=f"Preprocessing kept {facts.get('n_kept', 0)} of "
                         f"{facts.get('n_selected', 0)} selected cases "
                         f"({facts.get('n_steps', 0)} steps of 30 s); dropped by stage: "
                         f"{facts.get('dropped', {})}. Every case's fate: "
                         f"data/{department}.report.md.")
