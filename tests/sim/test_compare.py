from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
import torch

from vdmadrl.eval.model_report import compare_models, write_tables
from vdmadrl.signals import NEXT_STATE
from vdmadrl.sim.compare import (
    Predictions,
    column_winners,
    fit_model,
    open_loop,
    per_case_metrics,
    score_predictions,
)
from vdmadrl.sim.registry import MODEL_NAMES
from vdmadrl.sim.simulator import load_simulator

torch.set_num_threads(1)

TINY = {
    "rf": dict(n_estimators=5),
    "gbr": dict(n_estimators=10, max_train_rows=1000),
    "xgb": dict(n_estimators=10),
    "svr": dict(max_train_rows=300),
    "gru": dict(epochs=1, window=3, hidden=8, n_layers=1, max_train_rows=1000),
    "transformer": dict(epochs=1, window=3, hidden=8, n_layers=1, max_train_rows=1000),
    "gru_trans": dict(epochs=1, window=3, hidden=8, n_layers=1, max_train_rows=1000),
    "pkpd": dict(),
}


def test_per_case_metrics_known_values():
    y = np.zeros((4, 9))
    y[:, 0] = [1.0, 3.0, 10.0, 10.0]  # case 1: bis 1, 3; case 2: constant 10
    p = y.copy()
    p[:, 0] = [2.0, 2.0, 11.0, 9.0]
    p[:, 1:] = np.nan
    m = per_case_metrics(y, p, np.array([1, 1, 2, 2]), scale=10.0)
    assert m.feature.tolist() == ["bis", "bis"]
    np.testing.assert_allclose(m.rmse, [1.0, 1.0])
    np.testing.assert_allclose(m.rmse_scaled, [0.1, 0.1])
    # case 1: SST = 2, SSE = 2 -> R^2 = 0; case 2 is constant -> no R^2
    assert m.r2.iloc[0] == pytest.approx(0.0) and np.isnan(m.r2.iloc[1])


def test_open_loop_of_a_perfect_model_equals_truth(hand_df):
    from vdmadrl.sim.features import make_pairs

    class Oracle:  # replays the recorded next signals in order
        feature_set_ = make_pairs(hand_df).feature_set
        predicts = NEXT_STATE

        def __init__(self, p):
            self.p, self.t = p, 0

        def begin(self, b):
            self.t = 0
            return None

        def advance(self, carry, x):
            starts = np.flatnonzero(np.r_[True, self.p.segment[1:] != self.p.segment[:-1]])
            lengths = np.r_[starts[1:], len(self.p)] - starts
            idx = starts + np.minimum(self.t, lengths - 1)
            self.t += 1
            return self.p.Y[idx], None

    p = make_pairs(hand_df)
    np.testing.assert_allclose(open_loop(Oracle(p), p), p.Y)
    assert np.isnan(open_loop(Oracle(p), p, horizon=1)[[1]]).all()


@pytest.mark.filterwarnings("ignore:invalid value:RuntimeWarning")  # pooled R^2 of constant MBP
def test_score_and_write_known_predictions(hand_df, tmp_path):
    from vdmadrl.sim.features import make_pairs

    p = make_pairs(hand_df)
    off = p.Y.copy()
    off[:, 0] += 2.0                     # BIS 2 off everywhere, the other signals exact
    preds = Predictions(one_step={"exact": p.Y, "off": off}, open_loop={"exact": p.Y, "off": off},
                        importances={}, fit_times=pd.DataFrame(
                            {"model": ["exact", "off"], "fit_s": [0.0, 0.0],
                             "predict_s": [0.0, 0.0], "n_train_rows": [10, 4], "params": "{}"}))
    res = score_predictions(p, preds, scale=10.0)
    rmse = res.tables["rmse"]
    assert rmse.loc["off", "bis"] == pytest.approx(2.0) and rmse.loc["exact", "bis"] == 0.0
    assert res.tables["rmse_scaled"].loc["off", "bis"] == pytest.approx(0.2)
    assert res.tables["rmse_open_loop"].loc["off", "bis"] == pytest.approx(2.0)
    assert res.tables["r2"].loc["exact", "bis"] == pytest.approx(1.0)
    assert np.isnan(res.tables["r2"].loc["exact", "mbp"])    # constant MBP: no R^2
    assert res.winners.set_index("feature").loc["bis", "best_rmse"] == "exact"
    assert list(res.per_case.drop_duplicates(["model", "mode"])[["model", "mode"]].itertuples(
        index=False, name=None)) == [("exact", "one_step"), ("exact", "open_loop"),
                                     ("off", "one_step"), ("off", "open_loop")]
    assert res.paths == {}
    paths = write_tables(res, tmp_path, scale=(0.0, 10.0), n_train_rows=10, n_test_cases=2)
    assert paths["markdown"] == tmp_path / "tables.md"
    md = paths["markdown"].read_text()
    assert "off was fitted on a random subsample of 4 of the 10 training rows." in md
    assert "| exact | **0.000** (best) |" in md       # RMSE in physical units, BIS
    assert "| bis | exact | exact |" in md            # best model per feature
    back = pd.read_csv(paths["rmse"], index_col="model")
    assert back.loc["off", "bis"] == pytest.approx(2.0)


@pytest.mark.filterwarnings("ignore:invalid value:RuntimeWarning")  # pooled R^2 of constant MBP
@pytest.mark.parametrize("epochs_run,says", [
    (3, "it stopped after 3 of 10 epochs and kept the weights of epoch 1"),
    (10, "it ran all 10 epochs (early stopping did not trigger) and kept the weights of epoch 1"),
])
def test_the_tables_say_how_early_stopping_went(hand_df, tmp_path, epochs_run, says):
    """A sequence model fitted with early stopping on 8 of 10 rows (the rest held out as
    validation cases): the note says so, not "a random subsample", and says whether it
    stopped before its 10 epochs."""
    from vdmadrl.sim.features import make_pairs

    p = make_pairs(hand_df)
    preds = Predictions(one_step={"seq": p.Y}, open_loop={"seq": p.Y}, importances={},
                        fit_times=pd.DataFrame({
                            "model": ["seq"], "fit_s": [0.0], "predict_s": [0.0],
                            "n_train_rows": [8], "epochs_run": [epochs_run], "best_epoch": [1],
                            "params": json.dumps({"epochs": 10})}))
    res = score_predictions(p, preds, scale=10.0)
    md = write_tables(res, tmp_path, scale=(0.0, 10.0), n_train_rows=10,
                      n_test_cases=2)["markdown"].read_text()
    assert ("seq was fitted on 8 of the 10 training rows, the rest (whole training cases) held "
            f"out for early stopping: {says} (the best validation MSE).") in md
    assert "random subsample" not in md


def test_compare_models_writes_the_paper_tables(toy_df, tmp_path):
    calls = []
    res = compare_models(toy_df, tmp_path, params=TINY, horizon=40,
                         progress=lambda done, total: calls.append((done, total)))
    n = len(MODEL_NAMES)
    assert calls == [(i, n) for i in range(n + 1)]         # before each model, and at the end
    t = res.tables
    assert list(t["rmse_scaled"].index) == list(MODEL_NAMES)
    assert list(t["rmse_scaled"].columns) == [*NEXT_STATE, "total"]
    # PK/PD predicts BIS, CP and CE only
    assert np.isnan(t["rmse"].loc["pkpd", ["mbp", "hr", "bt", "rr"]].astype(float)).all()
    assert t["rmse"].loc["pkpd", ["bis", "ppf_ce"]].notna().all()
    # the authors' scale is one global range for every column
    cfg = json.loads((tmp_path / "compare.json").read_text())
    lo, hi = cfg["authors_scale"]
    ratio = t["rmse_scaled"].loc["rf", list(NEXT_STATE)] / t["rmse"].loc["rf"]
    np.testing.assert_allclose(ratio.astype(float), 1.0 / (hi - lo), rtol=1e-9)
    assert t["r2"].loc["rf", "bis"] > 0.3 and t["r2_pooled"].loc["rf", "bis"] > 0.8
    w = res.winners.set_index("feature")
    assert w.loc["bis", "best_rmse"] == t["rmse_scaled"]["bis"].idxmin()
    for f in ("tables.md", "table_rmse.csv", "table_r2.csv", "winners.csv",
              "fig5_feature_importance.png", "fig6_one_step.png", "fig7_open_loop.png",
              "metrics_per_case.csv", "trajectories.csv"):
        assert (tmp_path / f).stat().st_size > 0, f
    md = (tmp_path / "tables.md").read_text()
    assert "Table I" in md and "**" in md
    assert "svr was fitted on a random subsample of 300" in md
    assert "(partial)" in md  # PK/PD's total covers 5 features only
    back = pd.read_csv(tmp_path / "table_r2.csv", index_col="model")
    assert back.loc["rf", "bis"] == pytest.approx(t["r2"].loc["rf", "bis"])
    # open-loop predictions stop at the horizon
    traj = res.trajectories
    assert traj[(traj["mode"] == "open_loop") & (traj.source == "rf")]["bis"].notna().sum() == 40


def test_fit_model_writes_a_simulator(toy_df, tmp_path):
    d = fit_model(toy_df, "rf", tmp_path / "sim", params={"n_estimators": 3}, n_levels=4)
    sim = load_simulator(d)
    assert sim.model.name == "rf" and sim.levels.n_levels == 4
    env = sim.batched_env(toy_df, 2, split="test")
    s = env.reset(env.cases.caseid[:2])
    assert s.shape == (2, 15)
    s2, r, term, trunc, info = env.step(np.array([[1, 1], [0, 0]]))
    assert r.shape == (2,) and info["active"].all()
    pz = sim.parallel_env(toy_df)
    obs, _ = pz.reset(seed=0)
    assert set(obs) == {"propofol", "remifentanil"}
    with pytest.raises(FileNotFoundError, match="sim fit"):
        load_simulator(tmp_path / "none")


def test_simulator_says_where_the_concentrations_come_from(toy_df, tmp_path):
    import json

    d = fit_model(toy_df, "rf", tmp_path / "nominal", params={"n_estimators": 3})
    sim = load_simulator(d)
    assert sim.concentrations == "nominal" and sim.info["pump_models"] == ["schnider", "minto"]
    assert sim.dynamics().pump is not None
    d2 = fit_model(toy_df, "rf", tmp_path / "model", params={"n_estimators": 3},
                   concentrations="model")
    assert load_simulator(d2).dynamics().pump is None
    meta = json.loads((d2 / "simulator.json").read_text())
    del meta["concentrations"]  # a simulator written before the option existed
    (d2 / "simulator.json").write_text(json.dumps(meta))
    assert load_simulator(d2).concentrations == "model"
    with pytest.raises(ValueError, match="concentrations must be one of"):
        fit_model(toy_df, "rf", tmp_path / "bad", params={"n_estimators": 3},
                  concentrations="learned")


def test_column_winners_leave_partial_totals_out():
    t = pd.DataFrame({"bis": [3.5, 3.4, 10.2], "mbp": [2.7, 2.8, np.nan],
                      "total": [0.0063, 0.0062, 0.0001]}, index=["rf", "gbr", "pkpd"])
    assert column_winners(t, "min") == {"bis": "gbr", "mbp": "rf", "total": "gbr"}
    assert column_winners(t, "max") == {"bis": "pkpd", "mbp": "gbr", "total": "rf"}
    assert column_winners(t[["mbp"]].iloc[[0, 2]], "min") == {}  # one contender: no winner
    with pytest.raises(ValueError, match="best"):
        column_winners(t, "lowest")
