"""Fit and compare the patient models: the paper's Tables I/II and Figs. 5-7.

:func:`compare` fits every model on the training split and evaluates it on the test split
(cases never seen in training), in two steps: :func:`fit_and_predict` and
:func:`score_predictions` (pure: predictions in, tables out). The comparison's files (its
CSVs, ``tables.md`` and Figs. 5-7) are written by :mod:`vdmadrl.eval.model_report`, whose
:func:`~vdmadrl.eval.model_report.compare_models` is `vdmadrl sim compare`. Predictions are

* **one-step** predictions: each test row's next 9 signals given the recorded history up to
  it (:meth:`~vdmadrl.sim.base.PatientModel.predict_runs`; PK/PD and the sequence models use
  the case's history, the tabular models only the row);
* **open-loop** rollouts: from each test case's first record, the model is fed its own
  predictions and the recorded doses (the env's view), for ``horizon`` steps or the whole case.

Metrics (Tables I/II): per test case and feature, RMSE and R^2 of the one-step predictions,
then averaged over test cases (cases where a feature is constant have no R^2 and are left out
of that average; ``n_cases`` counts the rest). RMSE is given

* in physical units (``rmse``), and
* on the authors' scale (``rmse_scaled``): the paper min-max scales all feature columns with
  ONE global minimum and maximum taken over all of them together (which is why its RMSEs
  look like 0.0045); here the minimum and maximum are taken over every column of the
  training split's model inputs ``X`` (demographics, the state, the doses), and
  ``rmse_scaled = rmse / (max - min)``.

"Total" is the RMSE over all predicted features together on the authors' scale (physical units
do not pool) and the mean R^2 over the predicted features. PK/PD predicts BIS, CP and CE only;
its total covers those. The pooled R^2 over all test rows is reported too (it is what
``sklearn.metrics.r2_score`` gives on the stacked test set).
"""

from __future__ import annotations

import itertools
import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from vdmadrl.signals import NEXT_STATE
from vdmadrl.sim.base import PatientModel
from vdmadrl.sim.features import NEXT_STATE_IN_STATE, VOL_IN_STATE, FeatureSet, Pairs, make_pairs
from vdmadrl.sim.registry import MODEL_NAMES, make_model
from vdmadrl.sim.spaces import fit_action_levels, fit_state_encoder

__all__ = [
    "CompareResult",
    "Comparison",
    "Predictions",
    "authors_scale",
    "column_contenders",
    "column_winners",
    "compare",
    "complete_rows",
    "fit_and_predict",
    "fit_model",
    "open_loop",
    "per_case_metrics",
    "score_predictions",
]

log = logging.getLogger(__name__)

DT_MIN = 0.5


# ---------------------------------------------------------------------------------------------
# fitting one model (vdmadrl sim fit)
# ---------------------------------------------------------------------------------------------


def fit_model(
    df: pd.DataFrame,
    name: str,
    out_dir: str | Path,
    *,
    params: dict[str, Any] | None = None,
    feature_set: str = "dose",
    n_levels: int = 5,
    level_method: str = "quantile",
    encoder: str = "minmax",
    seed: int = 0,
    concentrations: str = "nominal",
    pump_models: tuple[str, str] = ("schnider", "minto"),
    ensemble: int = 1,
) -> Path:
    """Fit patient model ``name`` on the training split and save it as a simulator directory.

    Writes the model, the state encoder and the action levels (all fitted on the training
    split) to ``out_dir`` (:mod:`vdmadrl.sim.simulator`); returns ``out_dir``.

    Args:
        df: the dataset (:mod:`vdmadrl.data.dataset` schema).
        name: a registry key (:data:`vdmadrl.sim.registry.MODEL_NAMES`).
        params: hyperparameters of the model (unknown ones raise).
        feature_set: ``"dose"`` or ``"cumulative"`` (:class:`~vdmadrl.sim.features.FeatureSet`).
        n_levels, level_method: the action levels (:func:`~vdmadrl.sim.spaces.fit_action_levels`).
        encoder: ``"minmax"`` or ``"standard"``.
        seed: the model's ``random_state``.
        concentrations: ``"nominal"``: the env's CP/CE come from the pump's PK models
            ``pump_models`` (propofol, remifentanil) on the doses; ``"model"``: from the
            patient model, the paper's form (:mod:`vdmadrl.sim.simulator`).
        ensemble: M, the patient models of the ensemble (:mod:`vdmadrl.sim.uncertainty`):
            the model above is member 0 (unchanged); M - 1 more are fitted on bootstrap
            resamples of the training cases. The model's training residuals are stored for
            every M.
    """
    from vdmadrl.sim.simulator import CONCENTRATIONS, Simulator, save_simulator
    from vdmadrl.sim.uncertainty import fit_members, fit_with_residuals, write_ensemble

    if concentrations not in CONCENTRATIONS:
        raise ValueError(f"concentrations must be one of {CONCENTRATIONS}, got {concentrations!r}")
    if ensemble < 1:
        raise ValueError(f"ensemble must be >= 1, got {ensemble}")

    params = dict(params or {})
    params.setdefault("random_state", seed)
    model = make_model(name, feature_set=feature_set, **params)
    pairs = make_pairs(df, feature_set, split="train")
    t0 = time.perf_counter()
    residuals = fit_with_residuals(model, pairs)  # model.fit_pairs(pairs), and residuals
    fit_s = time.perf_counter() - t0
    info = {"dataset": {"n_train_pairs": len(pairs), "n_train_cases": len(np.unique(pairs.caseid)),
                        "departments": sorted(map(str, df["department"].unique()))},
            "fit_s": fit_s, "seed": seed, "concentrations": concentrations}
    if concentrations == "nominal":
        info["pump_models"] = list(pump_models)
    log.info("fitted %s on %d pairs in %.0f s", name, len(pairs), fit_s)
    members = fit_members(name, pairs, n_members=ensemble, seed=seed, params=params,
                          feature_set=feature_set)
    out_dir = Path(out_dir)
    (out_dir / "simulator.json").unlink(missing_ok=True)  # written last, by save_simulator
    info.update(write_ensemble(out_dir, members, residuals))
    sim = Simulator(model=model, encoder=fit_state_encoder(df, encoder),
                    levels=fit_action_levels(df, n_levels, method=level_method), info=info)
    return save_simulator(sim, out_dir)


# ---------------------------------------------------------------------------------------------
# metrics
# ---------------------------------------------------------------------------------------------


def authors_scale(train_pairs: Pairs) -> tuple[float, float]:
    """The paper's global min-max: (min, max) over every column of the training ``X``."""
    x = train_pairs.X.astype(np.float64)
    return float(x.min()), float(x.max())


def per_case_metrics(y_true: np.ndarray, y_pred: np.ndarray, caseid: np.ndarray,
                     scale: float) -> pd.DataFrame:
    """RMSE (physical and ``/ scale``) and R^2 per (case, feature).

    Args:
        y_true, y_pred: (N, 9). NaN columns of ``y_pred`` (not predicted) are skipped.
        caseid: (N,) the case of each row.
        scale: the authors' global range (max - min).

    Returns:
        A long frame: caseid, feature, n, rmse, rmse_scaled, r2 (NaN for a constant feature).
    """
    rows = []
    order = np.argsort(caseid, kind="stable")
    cid = caseid[order]
    yt, yp = y_true[order], y_pred[order]
    bounds = np.flatnonzero(np.r_[True, cid[1:] != cid[:-1], True])
    for a, b in itertools.pairwise(bounds):
        for j, feat in enumerate(NEXT_STATE):
            p = yp[a:b, j]
            if np.isnan(p).all():
                continue
            t = yt[a:b, j]
            err = p - t
            sse = float(np.sum(err**2))
            sst = float(np.sum((t - t.mean()) ** 2))
            rmse = float(np.sqrt(sse / len(t)))
            rows.append({"caseid": int(cid[a]), "feature": feat, "n": int(b - a), "rmse": rmse,
                         "rmse_scaled": rmse / scale,
                         "r2": 1.0 - sse / sst if sst > 1e-12 * len(t) else np.nan,
                         "sse_scaled": sse / scale**2})
    return pd.DataFrame(rows)


def _summaries(pc: pd.DataFrame) -> dict[str, pd.DataFrame]:
    """Average per-case metrics over cases into model x feature tables (+ total)."""
    g = pc.groupby(["model", "feature"], sort=False)
    rmse = g["rmse"].mean().unstack()
    rmse_s = g["rmse_scaled"].mean().unstack()
    r2 = g["r2"].mean().unstack()
    n_r2 = g["r2"].count().unstack()
    # totals: per case, RMSE over all predicted features on the authors' scale; mean R^2
    per_case = pc.groupby(["model", "caseid"]).agg(sse=("sse_scaled", "sum"), n=("n", "sum"))
    per_case["rmse"] = np.sqrt(per_case["sse"] / per_case["n"])
    rmse_s["total"] = per_case.groupby("model")["rmse"].mean()
    r2["total"] = r2.mean(axis=1, skipna=True)
    cols = [c for c in NEXT_STATE if c in rmse.columns]
    return {
        "rmse": rmse[cols],
        "rmse_scaled": rmse_s[[*cols, "total"]],
        "r2": r2[[*cols, "total"]],
        "n_cases_r2": n_r2[cols],
    }


def _pooled_r2(y_true: np.ndarray, preds: dict[str, np.ndarray]) -> pd.DataFrame:
    out = {}
    for name, yp in preds.items():
        row = {}
        for j, feat in enumerate(NEXT_STATE):
            if np.isnan(yp[:, j]).all():
                continue
            t = y_true[:, j]
            row[feat] = 1.0 - np.sum((yp[:, j] - t) ** 2) / np.sum((t - t.mean()) ** 2)
        out[name] = row
    df = pd.DataFrame(out).T
    df["total"] = df.mean(axis=1, skipna=True)
    return df[[c for c in (*NEXT_STATE, "total") if c in df.columns]]


def _winners(tables: dict[str, pd.DataFrame]) -> pd.DataFrame:
    """Best model per feature (lowest mean RMSE, highest mean R^2), :func:`column_winners`'s
    rule."""
    rows = []
    for feat in tables["rmse_scaled"].columns:
        rm = column_contenders(tables["rmse_scaled"], feat)
        r2 = column_contenders(tables["r2"], feat)
        rows.append({"feature": feat,
                     "best_rmse": rm.idxmin() if len(rm) else "",
                     "best_rmse_value": rm.min() if len(rm) else np.nan,
                     "best_r2": r2.idxmax() if len(r2) else "",
                     "best_r2_value": r2.max() if len(r2) else np.nan})
    return pd.DataFrame(rows)


# ---------------------------------------------------------------------------------------------
# open-loop rollouts
# ---------------------------------------------------------------------------------------------


def open_loop(model: PatientModel, pairs: Pairs, *, horizon: int | None = None) -> np.ndarray:
    """Open-loop predictions: each run starts at its first recorded state and is then fed the
    model's own predictions (signals the model does not predict keep their value) with the
    recorded doses, as in the env.

    Returns:
        (N, 9): for each pair row, the prediction of the signals at t+1 after ``t - t0 + 1``
        model steps; NaN beyond ``horizon`` steps from the run start (None: whole runs).
    """
    from vdmadrl.sim.dynamics import ModelDynamics  # the env's step: the one place a prediction
    #                                           becomes the next state (NaN kept, clipped)

    seg = pairs.segment
    starts = np.flatnonzero(np.r_[True, seg[1:] != seg[:-1]])
    lengths = np.r_[starts[1:], len(seg)] - starts
    t_max = int(lengths.max()) if horizon is None else min(int(lengths.max()), int(horizon))
    state = pairs.state[starts].copy()
    out = np.full((len(pairs), len(NEXT_STATE)), np.nan)
    dynamics = ModelDynamics(model)
    dynamics.reset(pairs.caseid[starts], state, np.zeros(len(starts)), np.random.default_rng(0))
    for t in range(t_max):
        idx = starts + np.minimum(t, lengths - 1)
        doses = pairs.doses_ml[idx]
        y = dynamics.step(state, doses)
        valid = t < lengths
        out[idx[valid]] = np.where(np.isnan(model_nan_mask(model))[None, :], np.nan, y[valid])
        state[:, NEXT_STATE_IN_STATE] = y
        state[:, VOL_IN_STATE] += doses
    return out


def model_nan_mask(model: PatientModel) -> np.ndarray:
    """(9,) 0.0 where the model predicts the signal, NaN where it does not."""
    return np.array([0.0 if n in model.predicts else np.nan for n in NEXT_STATE])


# ---------------------------------------------------------------------------------------------
# the comparison
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class CompareResult:
    """Everything :func:`compare` computed (:mod:`vdmadrl.eval.model_report` writes it):
    :func:`score_predictions`' tables, plus the files written (``paths``)."""

    tables: dict[str, pd.DataFrame]
    per_case: pd.DataFrame
    winners: pd.DataFrame
    fit_times: pd.DataFrame
    trajectories: pd.DataFrame
    paths: dict[str, Path] = field(default_factory=dict)


def _trajectories(pairs: Pairs, preds: dict[str, np.ndarray], mode: str) -> pd.DataFrame:
    """Mean over test cases, by steps since the case start, of truth and predictions.

    Rows where a model has no prediction (beyond the open-loop horizon) are left out of the
    truth too, so both curves average the same cases; ``n_cases`` counts them.
    """
    first = pd.Series(pairs.step).groupby(pairs.caseid).transform("min").to_numpy()
    k = pairs.step - first + 1  # the predicted record is k steps after the case start
    has = np.zeros(len(pairs), dtype=bool)
    for yp in preds.values():
        has |= ~np.isnan(yp).all(axis=1)
    frames = [pd.DataFrame(pairs.Y[has], columns=list(NEXT_STATE)).assign(
        k=k[has], caseid=pairs.caseid[has], source="truth")]
    for name, yp in preds.items():
        ok = ~np.isnan(yp).all(axis=1)
        frames.append(pd.DataFrame(yp[ok], columns=list(NEXT_STATE)).assign(
            k=k[ok], caseid=pairs.caseid[ok], source=name))
    df = pd.concat(frames, ignore_index=True)
    g = df.groupby(["source", "k"], sort=False)
    mean = g[list(NEXT_STATE)].mean()
    mean["n_cases"] = g["caseid"].nunique()
    mean = mean.reset_index()
    mean["minutes"] = mean["k"] * DT_MIN
    mean["mode"] = mode
    return mean


@dataclass(frozen=True, eq=False)
class Predictions:
    """Every model's predictions on the test pairs (:func:`fit_and_predict`).

    Attributes:
        one_step, open_loop: model -> (N, 9) predictions of the test pairs' next signals
            (NaN where the model predicts nothing: a signal it lacks, beyond the horizon).
        importances: model -> (F,) feature importances, for the models that have them.
        fit_times: one row per model: fit_s, predict_s (s), n_train_rows, epochs_run and
            best_epoch (sequence models; best_epoch with early stopping), params (JSON).
    """

    one_step: dict[str, np.ndarray]
    open_loop: dict[str, np.ndarray]
    importances: dict[str, np.ndarray]
    fit_times: pd.DataFrame


def fit_and_predict(train: Pairs, test: Pairs, models: tuple[str, ...] | list[str], *,
                    params: dict[str, dict[str, Any]], feature_set: FeatureSet,
                    horizon: int | None = None, seed: int = 0, save_dir: Path | None = None,
                    progress: Callable[[int, int], None] | None = None) -> Predictions:
    """Fit each of ``models`` on ``train`` and predict ``test`` one step ahead and open loop.

    Args:
        train, test: the pairs of the training and test splits.
        models: registry keys; ``params``: their hyperparameters.
        feature_set: the inputs; ``horizon``: open-loop steps (:func:`open_loop`).
        seed: every model's ``random_state``.
        save_dir: also save each fitted model under ``save_dir/NAME``.
        progress: ``progress(models fitted, len(models))``, before each model and at the end.
    """
    one_step, rollout, importances, fit_rows = {}, {}, {}, []
    for i, name in enumerate(models):
        if progress is not None:
            progress(i, len(models))
        log.info("compare: fitting %s", name)
        kw = {"random_state": seed, **params.get(name, {})}
        model = make_model(name, feature_set=feature_set.volume_input, **kw)
        t0 = time.perf_counter()
        model.fit_pairs(train)  # the windows of a sequence model, as predict_runs builds
        fit_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        one_step[name] = model.predict_runs(test.X, test.segment)
        pred_s = time.perf_counter() - t0
        rollout[name] = open_loop(model, test, horizon=horizon)
        if hasattr(model, "feature_importances_"):
            importances[name] = np.asarray(model.feature_importances_)
        fit_rows.append({"model": name, "fit_s": fit_s, "predict_s": pred_s,
                         "n_train_rows": int(getattr(model, "n_train_rows_", len(train))),
                         "epochs_run": getattr(model, "epochs_run_", None),
                         "best_epoch": getattr(model, "best_epoch_", None),
                         "params": json.dumps(model.get_params(deep=False), default=str)})
        if save_dir is not None:
            from vdmadrl.sim.io import save_model

            save_model(model, Path(save_dir) / name)
        log.info("compare: %s fitted in %.1f s", name, fit_s)
    if progress is not None:
        progress(len(models), len(models))
    return Predictions(one_step, rollout, importances, pd.DataFrame(fit_rows))


def score_predictions(test: Pairs, predictions: Predictions, scale: float) -> CompareResult:
    """The comparison tables of ``predictions`` against the test pairs' truth.

    ``scale`` is the authors' global range (max - min, :func:`authors_scale`). Returns a
    :class:`CompareResult` without ``paths``: tables ``rmse``, ``rmse_scaled``, ``r2``,
    ``n_cases_r2`` (one-step, per case averaged over cases), ``r2_pooled``,
    ``rmse_open_loop``; the per-case metrics of both modes; the winners per feature; the
    fit times; the mean trajectories behind Figs. 6-7.
    """
    per_case = []
    for name in predictions.one_step:
        for mode, yp in (("one_step", predictions.one_step[name]),
                         ("open_loop", predictions.open_loop[name])):
            ok = ~np.isnan(yp).all(axis=1)
            m = per_case_metrics(test.Y[ok], yp[ok], test.caseid[ok], scale)
            per_case.append(m.assign(model=name, mode=mode))
    pc = pd.concat(per_case, ignore_index=True)
    tables = _summaries(pc[pc["mode"] == "one_step"])
    tables["r2_pooled"] = _pooled_r2(test.Y, predictions.one_step)
    tables["rmse_open_loop"] = _summaries(pc[pc["mode"] == "open_loop"])["rmse"]
    traj = pd.concat([_trajectories(test, predictions.one_step, "one_step"),
                      _trajectories(test, predictions.open_loop, "open_loop")], ignore_index=True)
    return CompareResult(tables=tables, per_case=pc, winners=_winners(tables),
                         fit_times=predictions.fit_times, trajectories=traj)


@dataclass(frozen=True)
class Comparison:
    """What :func:`compare` found, with what its report needs
    (:func:`vdmadrl.eval.model_report.write_comparison`)."""

    result: CompareResult
    importances: dict[str, np.ndarray]
    """Feature importances of the models that have them (RF, GBR, XGB), by model."""
    inputs: tuple[str, ...]
    """The models' input names, in the importances' order."""
    scale: tuple[float, float]
    """The authors' (min, max) over the training split's inputs (:func:`authors_scale`)."""
    n_train_rows: int
    n_test_cases: int
    config: dict[str, Any]
    """The comparison's settings and sizes (``compare.json``)."""


def compare(
    df: pd.DataFrame,
    *,
    models: tuple[str, ...] | list[str] = MODEL_NAMES,
    params: dict[str, dict[str, Any]] | None = None,
    feature_set: str = "dose",
    horizon: int | None = None,
    seed: int = 0,
    save_dir: str | Path | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> Comparison:
    """Fit ``models`` on the training split and score them on the test split:
    :func:`fit_and_predict`, then :func:`score_predictions`. Writes nothing but the fitted
    models (with ``save_dir``); `sim compare`'s files are
    :func:`vdmadrl.eval.model_report.compare_models`'.

    Args:
        df: the dataset (:mod:`vdmadrl.data.dataset` schema, with a train/test split).
        models: registry keys, in table order.
        params: per-model hyperparameters, e.g. ``{"rf": {"n_estimators": 50}}``.
        feature_set: ``"dose"`` or ``"cumulative"``.
        horizon: open-loop steps from each test case's start (None: whole cases).
        seed: every model's ``random_state``.
        save_dir: also save each fitted model under ``save_dir/NAME``.
        progress: ``progress(models fitted, len(models))`` (:func:`fit_and_predict`).
    """
    params = params or {}
    unknown = sorted(set(params) - set(models))
    if unknown:
        raise ValueError(f"params given for models not compared: {unknown}")
    fs = FeatureSet.coerce(feature_set)
    train = make_pairs(df, fs, split="train")
    test = make_pairs(df, fs, split="test")
    lo, hi = authors_scale(train)
    log.info("compare: %d train / %d test pairs; authors' scale [%.3g, %.3g]", len(train),
             len(test), lo, hi)
    preds = fit_and_predict(train, test, models, params=params, feature_set=fs, horizon=horizon,
                            seed=seed, save_dir=save_dir, progress=progress)
    result = score_predictions(test, preds, hi - lo)
    n_test_cases = len(np.unique(test.caseid))
    config = {"models": list(models), "params": params, "feature_set": fs.to_dict(),
              "horizon": horizon, "seed": seed, "authors_scale": [lo, hi],
              "n_train_pairs": len(train), "n_test_pairs": len(test),
              "n_train_cases": len(np.unique(train.caseid)), "n_test_cases": n_test_cases}
    return Comparison(result, preds.importances, tuple(fs.inputs), (lo, hi), len(train),
                      n_test_cases, config)


# ---------------------------------------------------------------------------------------------
# the winners' rule (the report's tables mark them)
# ---------------------------------------------------------------------------------------------


def complete_rows(table: pd.DataFrame) -> pd.Index:
    """Models (rows) with a value for every feature column: their ``"total"`` is comparable."""
    feats = [c for c in table.columns if c != "total"]
    return table.index[table[feats].notna().all(axis=1)]


def column_contenders(table: pd.DataFrame, column: str) -> pd.Series:
    """The values competing in ``column``: the models with one; the ``"total"`` is
    contested only by the models that predict every feature (:func:`complete_rows`)."""
    col = table[column].dropna()
    return col[col.index.isin(complete_rows(table))] if column == "total" else col


def column_winners(table: pd.DataFrame, best: str) -> dict[str, str]:
    """The winning model of each feature column of a comparison table (models x features):
    ``best`` is "min" (RMSE) or "max" (R^2). A column with fewer than two contenders, or
    where all tie, has no winner."""
    if best not in ("min", "max"):
        raise ValueError(f"best must be 'min' or 'max', got {best!r}")
    out = {}
    for feat in table.columns:
        col = column_contenders(table, feat)
        if len(col) >= 2 and col.max() != col.min():
            out[feat] = str(col.idxmin() if best == "min" else col.idxmax())
    return out
