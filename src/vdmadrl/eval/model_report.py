"""`vdmadrl sim compare`'s files: the patient-model comparison (:mod:`vdmadrl.sim.compare`)
as CSVs, ``tables.md`` (the paper's Tables I/II, through the report's renderer
:func:`~vdmadrl.eval.report.render_markdown`) and Figs. 5-7
(:mod:`vdmadrl.eval.model_figures`).

:func:`compare_models` fits, scores and writes; :func:`write_comparison` writes a
:class:`~vdmadrl.sim.compare.Comparison` already made.

Files written to ``out_dir``: ``metrics_per_case.csv`` (model, caseid, feature, rmse,
rmse_scaled, r2, mode), ``table_rmse.csv``, ``table_rmse_scaled.csv``, ``table_r2.csv``,
``table_r2_pooled.csv``, ``table_rmse_open_loop.csv``, ``winners.csv``, ``fit_times.csv``,
``tables.md`` (Markdown; the best model per feature marked "(best)"), ``fig5_feature_importance.png``
(cumulative importance for RF, GBR, XGB), ``fig6_one_step.png`` and ``fig7_open_loop.png``
(predictions vs ground truth, averaged over test cases by time since the case start),
``trajectories.csv`` (the averaged curves behind Figs. 6-7) and ``compare.json`` (the
configuration).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from vdmadrl.eval.model_figures import feature_importance_figure, prediction_figure
from vdmadrl.eval.model_tables import patient_model_tables
from vdmadrl.eval.report import Report, render_markdown
from vdmadrl.sim.compare import CompareResult, Comparison, compare
from vdmadrl.sim.registry import MODEL_NAMES

__all__ = ["compare_models", "draw_figures", "tables_report", "write_comparison", "write_tables"]


def compare_models(
    df: pd.DataFrame,
    out_dir: str | Path,
    *,
    models: tuple[str, ...] | list[str] = MODEL_NAMES,
    params: dict[str, dict[str, Any]] | None = None,
    feature_set: str = "dose",
    horizon: int | None = None,
    seed: int = 0,
    save_models: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> CompareResult:
    """`vdmadrl sim compare`: fit ``models`` on the training split, compare them on the test
    split (:func:`vdmadrl.sim.compare.compare`) and write the comparison into ``out_dir``
    (:func:`write_comparison`).

    Args:
        df: the dataset (:mod:`vdmadrl.data.dataset` schema, with a train/test split).
        out_dir: where the tables and figures go (created).
        models, params, feature_set, horizon, seed, progress: see
            :func:`~vdmadrl.sim.compare.compare`.
        save_models: also save each fitted model under ``out_dir/models/NAME``.
    Returns:
        The result, with the paths of the files written.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    comparison = compare(df, models=models, params=params, feature_set=feature_set,
                         horizon=horizon, seed=seed,
                         save_dir=out / "models" if save_models else None, progress=progress)
    return write_comparison(comparison, out)


def write_comparison(comparison: Comparison, out_dir: str | Path) -> CompareResult:
    """The comparison's tables (:func:`write_tables`), ``compare.json`` and figures
    (:func:`draw_figures`) in ``out_dir``; returns its result with their paths."""
    c, out = comparison, Path(out_dir)
    paths = write_tables(c.result, out, scale=c.scale, n_train_rows=c.n_train_rows,
                         n_test_cases=c.n_test_cases)
    (out / "compare.json").write_text(json.dumps(c.config, indent=1, default=str))
    paths |= draw_figures(c.result, out, importances=c.importances, input_names=c.inputs)
    return replace(c.result, paths=paths)


def write_tables(result: CompareResult, out_dir: str | Path, *, scale: tuple[float, float],
                 n_train_rows: int, n_test_cases: int) -> dict[str, Path]:
    """Write the comparison's CSVs and ``tables.md`` into ``out_dir``.

    Args:
        result: :func:`~vdmadrl.sim.compare.score_predictions`' result.
        scale: the authors' (min, max); ``n_train_rows``: training pairs (a model fitted on
            fewer, a subsample, gets a note); ``n_test_cases``: for the intro.

    Returns:
        ``{"rmse": table_rmse.csv, ..., "markdown": tables.md}``.
    """
    out = Path(out_dir)
    paths: dict[str, Path] = {}
    for key in ("rmse", "rmse_scaled", "r2", "r2_pooled", "rmse_open_loop", "n_cases_r2"):
        paths[key] = out / f"table_{key}.csv"
        result.tables[key].to_csv(paths[key], index_label="model")
    result.per_case.drop(columns=["sse_scaled"]).to_csv(out / "metrics_per_case.csv", index=False)
    result.winners.to_csv(out / "winners.csv", index=False)
    result.fit_times.to_csv(out / "fit_times.csv", index=False)
    result.trajectories.to_csv(out / "trajectories.csv", index=False)
    notes = []
    for r in result.fit_times.itertuples():
        if pd.notna(getattr(r, "best_epoch", None)):  # early stopping on held-out cases
            most = json.loads(r.params).get("epochs") if isinstance(r.params, str) else None
            ran = (f"stopped after {int(r.epochs_run)} of {most} epochs"
                   if most and int(r.epochs_run) < int(most) else
                   f"ran all {int(r.epochs_run)} epochs (early stopping did not trigger)")
            notes.append(f"{r.model} was fitted on {r.n_train_rows:,} of the {n_train_rows:,} "
                         f"training rows, the rest (whole training cases) held out for early "
                         f"stopping: it {ran} and kept the weights of epoch "
                         f"{int(r.best_epoch)} (the best validation MSE).")
            continue
        if r.n_train_rows < n_train_rows:
            notes.append(f"{r.model} was fitted on a random subsample of {r.n_train_rows:,} of "
                         f"the {n_train_rows:,} training rows.")
        if pd.notna(getattr(r, "epochs_run", None)):
            notes.append(f"{r.model} was trained for a fixed {int(r.epochs_run)} epochs.")
    report = tables_report(result.tables, result.winners, n_test_cases=n_test_cases,
                           scale=scale, notes=notes)
    paths["markdown"] = out / "tables.md"
    paths["markdown"].write_text(render_markdown(report, out), encoding="utf-8")
    return paths


def tables_report(tables: dict[str, pd.DataFrame], winners: pd.DataFrame, *,
                  n_test_cases: int, scale: tuple[float, float],
                  notes: list[str] | None = None) -> Report:
    """The comparison as a :class:`~vdmadrl.eval.report.Report` (``tables.md``): an intro
    (test cases, the authors' scale, ``notes``) and
    :func:`~vdmadrl.eval.model_tables.patient_model_tables`."""
    lo, hi = scale
    intro = "\n\n".join([
        f"One-step predictions on the test split ({n_test_cases} cases), metrics per case "
        "averaged over cases. The authors' scale divides by one global range over all input "
        f"columns of the training split ([{lo:.4g}, {hi:.4g}]). PK/PD predicts BIS, CP and CE "
        "only; its total covers those features and is marked (partial).", *(notes or [])])
    return Report("Patient-model comparison", intro=intro,
                  tables=patient_model_tables(tables, winners))


def draw_figures(result: CompareResult, out_dir: str | Path, *,
                 importances: dict[str, np.ndarray],
                 input_names: tuple[str, ...]) -> dict[str, Path]:
    """Save Figs. 5-7 into ``out_dir``: ``fig5_feature_importance.png`` (RF, GBR, XGB, those
    with importances), ``fig6_one_step.png``, ``fig7_open_loop.png``. Returns their paths."""
    out, paths = Path(out_dir), {}
    imp = {k: v for k, v in importances.items() if k in ("rf", "gbr", "xgb")}
    if imp:
        paths["fig5"] = out / "fig5_feature_importance.png"
        feature_importance_figure(imp, input_names).savefig(paths["fig5"], dpi=120)
    traj = result.trajectories
    for key, mode, title in (("fig6", "one_step", "one-step"), ("fig7", "open_loop", "open-loop")):
        paths[key] = out / f"{key}_{mode}.png"
        prediction_figure(traj[traj["mode"] == mode], title).savefig(paths[key], dpi=110)
    return paths
