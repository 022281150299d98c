from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import torch
from simkit import FAST
from sklearn.base import clone
from sklearn.metrics import r2_score

from vdmadrl.physiology.pd import greco_bis
from vdmadrl.signals import NEXT_STATE, STATE
from vdmadrl.sim.baselines import PKPDPatientModel
from vdmadrl.sim.features import FeatureSetMismatchError, make_pairs
from vdmadrl.sim.io import load_model, save_model
from vdmadrl.sim.registry import MODEL_NAMES, make_model, model_class

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def fitted(train_pairs):
    return {n: make_model(n, random_state=0, **FAST[n]).fit_pairs(train_pairs)
            for n in MODEL_NAMES}


def test_registry():
    assert MODEL_NAMES == ("rf", "gbr", "xgb", "svr", "gru", "transformer", "gru_trans", "pkpd")
    for n in MODEL_NAMES:
        assert model_class(n).name == n
    with pytest.raises(ValueError, match="unknown patient model 'lstm'"):
        model_class("lstm")
    with pytest.raises(ValueError, match="unknown hyperparameters \\['trees'\\]"):
        make_model("rf", trees=3)


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_contract_and_round_trip(name, fitted, test_pairs, tmp_path):
    m = fitted[name]
    assert clone(m).get_params() == m.get_params()
    assert m.feature_set_.name == "state15+dose" and m.n_outputs_ == 9
    y = m.predict_runs(test_pairs.X, test_pairs.segment)
    assert y.shape == (len(test_pairs), 9)
    cols = [NEXT_STATE.index(c) for c in m.predicts]
    assert np.isfinite(y[:, cols]).all()
    assert np.isnan(np.delete(y, cols, axis=1)).all()
    # saved and loaded without pickles, same predictions
    d = save_model(m, tmp_path / name)
    assert not any(p.suffix in (".pkl", ".pickle", ".joblib") for p in d.iterdir())
    m2 = load_model(d, feature_set="dose")
    np.testing.assert_allclose(m2.predict_runs(test_pairs.X, test_pairs.segment), y, rtol=1e-6,
                               atol=1e-9)
    with pytest.raises(FeatureSetMismatchError):
        load_model(d, feature_set="cumulative")


@pytest.mark.parametrize("name", ["gbr", "xgb"])
def test_boosted_models_learn_bis(name, fitted, test_pairs):
    y = fitted[name].predict(test_pairs.X)
    assert r2_score(test_pairs.Y[:, 0], y[:, 0]) > 0.8
    imp = fitted[name].feature_importances_
    assert imp.shape == (17,) and imp.sum() == pytest.approx(1.0, abs=1e-5)
    # the models learn the changes (delta): the propofol CP and dose, which drive the largest
    # change (the CP's), are among the five most important inputs
    top5 = set(np.argsort(imp)[::-1][:5].tolist())
    assert {STATE.index("ppf_cp"), 15} <= top5  # 15 = ppf_dose


def test_svr_subsamples_and_says_so(fitted):
    assert fitted["svr"].n_train_rows_ == 400


def test_sequence_models_read_the_window(fitted, test_pairs):
    m = fitted["gru"]
    assert m.window_length == 4
    with_history = m.predict_runs(test_pairs.X, test_pairs.segment)
    without = m.predict(test_pairs.X)  # each row as a window of itself
    assert np.abs(with_history - without).max() > 1e-3
    # predict_runs equals predict on explicit windows
    from vdmadrl.sim.features import make_windows

    np.testing.assert_allclose(with_history, m.predict(make_windows(test_pairs.X, test_pairs.segment, 4)))
    # the env's stateful step reproduces the same one-step predictions
    seg = test_pairs.segment == test_pairs.segment[0]
    carry, rows = m.begin(1), []
    for x in test_pairs.X[seg]:
        y, carry = m.advance(carry, x[None])
        rows.append(y[0])
    np.testing.assert_allclose(np.array(rows), with_history[seg], rtol=1e-5, atol=1e-5)


def test_sequence_training_is_deterministic(train_pairs):
    kw = dict(epochs=1, window=3, hidden=8, n_layers=1, max_train_rows=500, random_state=1)
    a = make_model("transformer", **kw).fit(train_pairs.X, train_pairs.Y)
    b = make_model("transformer", **kw).fit(train_pairs.X, train_pairs.Y)
    assert a.loss_curve_ == b.loss_curve_


def test_fit_pairs_gives_sequence_models_the_windows_predict_runs_reads(train_pairs):
    """`sim compare` used to fit the sequence models on (N, F) rows, i.e. on windows of one
    repeated row, and then predicted on real windows. fit_pairs gives ``_fit`` the windows
    of make_windows (each row's history within its run), with ``rows`` the windows of the
    full pairs at those rows (a bootstrap's repeated case keeps its own history), and the
    case ids as groups; a tabular model gets the rows themselves."""
    from vdmadrl.sim.baselines import GRUPatientModel
    from vdmadrl.sim.features import make_windows

    seen = {}

    class Spy(GRUPatientModel):
        def _fit(self, X, Y, groups=None):
            seen.update(X=X, groups=groups)
            super()._fit(X, Y, groups)

    m = Spy(epochs=1, window=4, hidden=8, n_layers=1, max_train_rows=300, random_state=0)
    windows = make_windows(train_pairs.X, train_pairs.segment, 4)
    m.fit_pairs(train_pairs)
    np.testing.assert_array_equal(seen["X"], windows)
    np.testing.assert_array_equal(seen["groups"], train_pairs.caseid)
    rows = np.array([5, 5, 0, len(train_pairs) - 1])
    m.fit_pairs(train_pairs, rows)
    np.testing.assert_array_equal(seen["X"], windows[rows])
    np.testing.assert_array_equal(seen["groups"], train_pairs.caseid[rows])
    rf = make_model("rf", n_estimators=2, random_state=0)
    np.testing.assert_array_equal(rf.fit_pairs(train_pairs, rows).predict(train_pairs.X),
                                  make_model("rf", n_estimators=2, random_state=0).fit(
                                      train_pairs.X[rows], train_pairs.Y[rows]).predict(
                                      train_pairs.X))


def test_early_stopping_holds_out_cases_and_keeps_the_best_epoch(train_pairs):
    """patience 1 over at most 8 epochs at a large learning rate (so the validation MSE turns
    up early). Expected from the rule: one validation MSE per epoch run; best_epoch_ is its
    argmin + 1; training ran all 8 epochs or stopped exactly ``patience`` epochs after the
    best; the held-out cases (``_held_out_cases`` with the model's seed) are not trained on
    (n_train_rows_ counts the other cases' windows); and the kept weights are the best
    epoch's: their MSE on the held-out windows, in standardized delta units, is
    val_curve_[best_epoch_ - 1]. Without groups it is an error naming fit_pairs."""
    from vdmadrl.sim.baselines import _held_out_cases
    from vdmadrl.sim.features import make_windows

    kw = dict(epochs=8, window=3, hidden=8, n_layers=1, lr=0.05, patience=1,
              val_fraction=0.3, random_state=4)
    m = make_model("gru", **kw).fit_pairs(train_pairs)
    assert len(m.val_curve_) == m.epochs_run_ == len(m.loss_curve_)
    assert m.best_epoch_ == int(np.argmin(m.val_curve_)) + 1
    assert m.epochs_run_ == 8 or m.epochs_run_ - m.best_epoch_ == 1
    held = _held_out_cases(train_pairs.caseid, 0.3, 4)
    assert 0 < held.sum() < len(held) and m.n_train_rows_ == int((~held).sum())
    W = make_windows(train_pairs.X, train_pairs.segment, 3)[held]
    current = W[:, -1][:, [STATE.index(c) for c in NEXT_STATE]]
    pred = (m.predict(W) - current - m.y_mean_) / m.y_scale_
    true = (train_pairs.Y[held] - current - m.y_mean_) / m.y_scale_
    assert float(np.mean((pred - true) ** 2)) == pytest.approx(m.val_curve_[m.best_epoch_ - 1],
                                                             rel=1e-4)
    with pytest.raises(ValueError, match="fit_pairs"):
        make_model("gru", **kw).fit(train_pairs.X, train_pairs.Y)
    assert _held_out_cases(np.repeat(np.arange(10), 3), 0.1, 0).sum() == 3      # 1 case
    assert _held_out_cases(np.repeat(np.arange(10), 3), 0.99, 0).sum() == 27    # 9 of 10
    with pytest.raises(ValueError, match="at least 2 training cases"):
        _held_out_cases(np.zeros(5), 0.1, 0)


def _pk_frame(n_cases: int = 6, n_steps: int = 80, seed: int = 0) -> tuple[pd.DataFrame, dict]:
    """Cases whose CP/CE are Schnider/Minto and whose BIS is a known Greco surface."""
    from vdmadrl.physiology.covariates import Covariates
    from vdmadrl.physiology.pk import PKSystem, pk_params

    rng = np.random.default_rng(seed)
    cov = Covariates(age=rng.uniform(25, 75, n_cases), weight=rng.uniform(50, 90, n_cases),
                     height=rng.uniform(155, 185, n_cases), sex=rng.integers(0, 2, n_cases))
    sp = PKSystem(pk_params("schnider", cov))
    sr = PKSystem(pk_params("minto", cov))
    ppf = rng.uniform(0, 0.6, (n_cases, n_steps))
    ppf[:, :2] = 3.0
    rftn = rng.uniform(0, 0.5, (n_cases, n_steps))
    true = dict(e0=95.0, emax=80.0, c50p=3.5, c50r=18.0, gamma=2.0, beta=0.8)
    xp, xr = sp.zeros(), sr.zeros()
    rows = []
    for t in range(n_steps):
        cpp, cep, cpr, cer = sp.cp(xp), sp.ce(xp), sr.cp(xr), sr.ce(xr)
        bis = greco_bis(cep, cer, **true)
        for i in range(n_cases):
            rows.append(dict(caseid=i + 1, step=t, t_s=30.0 * t, department="general",
                             age=cov.age[i], sex=float(cov.sex[i]), weight=cov.weight[i],
                             height=cov.height[i], bis=bis[i], mbp=80.0, hr=70.0, bt=36.5,
                             rr=12.0, ppf_cp=cpp[i], ppf_ce=cep[i], rftn_cp=cpr[i],
                             rftn_ce=cer[i], ppf_vol=ppf[i, :t].sum(), rftn_vol=rftn[i, :t].sum(),
                             ppf_dose=ppf[i, t], rftn_dose=rftn[i, t], split="train"))
        xp = sp.step(xp, ppf[:, t] * 20 / 30, 30.0)
        xr = sr.step(xr, rftn[:, t] * 20 / 30, 30.0)
    return pd.DataFrame(rows), true


def test_pkpd_known_answer():
    df, true = _pk_frame()
    p = make_pairs(df)
    m = PKPDPatientModel().fit(p.X, p.Y)
    for k, v in true.items():
        assert m.pd_params_[k] == pytest.approx(v, rel=0.02, abs=0.02), k
    y = m.predict_runs(p.X, p.segment)
    cols = [NEXT_STATE.index(c) for c in ("ppf_cp", "ppf_ce", "rftn_cp", "rftn_ce")]
    # along a case the model carries the peripheral compartments: PK is exact up to the
    # float32 inputs of the contract
    np.testing.assert_allclose(y[:, cols], p.Y[:, cols], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(y[:, 0], p.Y[:, 0], atol=0.2)
    # a single row without history assumes equilibrated peripheral compartments: not exact
    assert np.abs(m.predict(p.X)[:, cols] - p.Y[:, cols]).max() > 1e-3
    with pytest.raises(ValueError, match="feature_set='dose'"):
        PKPDPatientModel(feature_set="cumulative").fit(make_pairs(df, "cumulative").X, p.Y)
