"""scikit-learn's estimator checks on every registered patient model (sim/registry.py), and by
hand the part of them that cannot reach a patient model.

A patient model is a scikit-learn estimator (the contract is in sim/base.py) but not a plain
regressor: ``fit(X, Y)`` needs ``X`` in the layout of its feature set (17 columns for the
default ``"dose"`` set, the 9 signals at t in columns 4-12, so that ``target="delta"`` can add
them back) and ``Y`` with the 9 signals at t+1. scikit-learn's checks fit on synthetic data
of their own: ``X`` of 1 to 10 columns and a one-column ``y``. So:

* The checks that do not fit apply and must pass: construction with defaults, ``__init__``
  that only stores its arguments, ``get_params``/``set_params``, ``clone``, ``repr``, tags,
  ``predict`` before ``fit`` raising ``NotFittedError``, and ``fit`` refusing 1-D, sparse,
  complex, one-row and column-less ``X`` with scikit-learn's messages (``fit`` validates
  ``X`` with ``check_array`` before the layout check for this).
* Every check that needs a fitted model stops at the layout check with "expects X of shape
  (N, 17)". Each is listed, with the reason, in ``EXPECTED_FAILURES``, and the test asserts
  that it fails there: a check that should pass and fails, an expected failure that starts
  passing, or one that fails for another reason, fails the run. The list is the same for the eight models because no check gets as far as
  a model's own ``_fit``; the PK/PD model, which reads only ``Y`` in ``_fit`` and predicts 5
  of the 9 signals, is no exception.
* ``check_array_api_input`` skips itself unless ``SCIPY_ARRAY_API=1`` is set.

What the fitting checks assert is then checked by hand on the toy cohort's pairs, for every
model: ``fit`` returns ``self``, sets only trailing-underscore state and leaves the
hyperparameters as they were; refitting gives the same predictions; a pickled model predicts
the same and a clone has no learned state; NaN and inf in ``X`` or ``Y`` refused; another width of ``X`` refused after ``fit``;
predictions that do not depend on the rows' order or batching; ``predict`` that leaves the
model as it was.
"""

from __future__ import annotations

import pickle
from collections.abc import Callable
from functools import partial

import joblib
import numpy as np
import pytest
import torch
from simkit import FAST
from sklearn.base import clone
from sklearn.exceptions import NotFittedError
from sklearn.utils.estimator_checks import estimator_checks_generator

from vdmadrl.signals import NEXT_STATE
from vdmadrl.sim.registry import MODEL_NAMES, make_model

torch.set_num_threads(1)

LAYOUT_ERROR = "expects X of shape (N, 17)"
"""What every expected failure below fails on: PatientModel's check of the feature set's
layout (sim/base.py), somewhere in the exception's chain."""

_NEEDS_LAYOUT = ("fits on scikit-learn's synthetic X (not the feature set's 17 columns) and "
                 "a one-column y (not the 9 signals); checked by hand below")
_CHECKS_NEEDING_A_FIT = (
    "check_fit_score_takes_y", "check_estimators_overwrite_params",
    "check_dont_overwrite_parameters", "check_estimators_fit_returns_self",
    "check_readonly_memmap_input", "check_n_features_in_after_fitting",
    "check_estimators_dtypes", "check_dtype_object", "check_pipeline_consistency",
    "check_estimators_nan_inf", "check_estimators_pickle", "check_f_contiguous_array_estimator",
    "check_methods_sample_order_invariance", "check_methods_subset_invariance",
    "check_dict_unchanged", "check_fit_idempotent", "check_fit_check_is_fitted",
    "check_n_features_in", "check_fit2d_predict1d",
)
_NOT_APPLICABLE = {
    "check_positive_only_tag_during_fit": "fits on negative synthetic X; signals, covariates "
                                          "and doses are not bounded by a tag, the layout is",
    "check_fit2d_1feature": "wants '1 feature(s)' in the message; a patient model's width is "
                            "fixed by its feature set and its message names the 17 it expects",
}
EXPECTED_FAILURES: dict[str, dict[str, str]] = {
    name: {**dict.fromkeys(_CHECKS_NEEDING_A_FIT, _NEEDS_LAYOUT), **_NOT_APPLICABLE}
    for name in MODEL_NAMES
}
"""Per registry key: the scikit-learn checks that do not apply, with the reason."""


def _check_name(check: Callable) -> str:
    """``check_estimators_pickle(readonly_memmap=True)`` for the generator's
    ``partial(partial(check_estimators_pickle, readonly_memmap=True), name)``."""
    keywords = {}
    while isinstance(check, partial):
        keywords |= check.keywords
        check = check.func
    return check.__name__ + (f"({', '.join(f'{k}={v}' for k, v in keywords.items())})"
                             if keywords else "")


CHECKS = [(est, check) for n in MODEL_NAMES
          for est, check in estimator_checks_generator(make_model(n, **FAST[n]))]


@pytest.mark.parametrize(("estimator", "check"), CHECKS,
                         ids=[f"{e.name}-{_check_name(c)}" for e, c in CHECKS])
def test_sklearn_check(estimator, check):
    """A check that applies passes; one in EXPECTED_FAILURES fails, and at the layout check
    (so a check that starts passing, or fails for another reason, fails this test). Written
    out rather than as strict xfails: pytest formats the traceback of every xfail, ~0.3 s
    each, 176 of them."""
    reason = EXPECTED_FAILURES[estimator.name].get(_check_name(check).split("(")[0])
    if reason is None:
        check(estimator)
        return
    with pytest.raises(Exception) as info:  # which one: the chain is checked below
        check(estimator)
    chain, e = [], info.value
    while e is not None:
        chain.append(str(e))
        e = e.__cause__ or e.__context__
    assert any(LAYOUT_ERROR in m for m in chain), (reason, chain)


# ---- by hand, on the toy cohort's pairs ------------------------------------------------------

N_ROWS = 300


@pytest.fixture(scope="module")
def xy(train_pairs):
    return train_pairs.X[:N_ROWS], train_pairs.Y[:N_ROWS]


@pytest.fixture(scope="module")
def fitted(xy):
    return {n: make_model(n, random_state=0, **FAST[n]).fit(*xy) for n in MODEL_NAMES}


def _predicted(model, Y: np.ndarray) -> np.ndarray:
    """The columns of ``Y`` (N, 9) that ``model`` predicts (the others are NaN)."""
    return Y[:, [NEXT_STATE.index(c) for c in model.predicts]]


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_fit_returns_self_adds_only_learned_state_and_refits_alike(name, xy):
    """check_estimators_fit_returns_self, check_dont_overwrite_parameters,
    check_estimators_overwrite_params, check_n_features_in, check_fit_check_is_fitted and
    check_fit_idempotent: fitting the fitted model again on the same rows, with the same
    random_state, gives the same predictions."""
    m = make_model(name, random_state=0, **FAST[name])
    params, before = joblib.hash(m.get_params()), set(vars(m))
    with pytest.raises(NotFittedError):
        m.predict(xy[0])
    assert m.fit(*xy) is m
    added = set(vars(m)) - before
    assert added and all(k.endswith("_") or k.startswith("_") for k in added), sorted(added)
    assert joblib.hash(m.get_params()) == params
    assert (m.n_features_in_, m.n_outputs_) == (xy[0].shape[1], 9)
    first = m.predict(xy[0][:50])
    np.testing.assert_array_equal(m.fit(*xy).predict(xy[0][:50]), first)


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_pickle_and_clone(name, xy, fitted):
    """check_estimators_pickle and check_estimator_cloneable on a fitted model: the pickle
    predicts the same; the clone has the same hyperparameters and no learned state."""
    m = fitted[name]
    back = pickle.loads(pickle.dumps(m))
    np.testing.assert_array_equal(back.predict(xy[0][:50]), m.predict(xy[0][:50]))
    c = clone(m)
    assert c.get_params() == m.get_params() and not hasattr(c, "feature_set_")
    c.set_params(**m.get_params())
    assert c.get_params() == m.get_params()


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_nan_and_inf_are_refused(name, xy, fitted):
    """check_estimators_nan_inf, on the model's own layout: NaN or inf in X (fit and
    predict) or in Y (fit) raise ValueError."""
    X, Y = xy
    for bad in (np.nan, np.inf):
        Xb, Yb = X.copy(), Y.copy()
        Xb[3, 5], Yb[3, 0] = bad, bad
        m = make_model(name, **FAST[name])
        with pytest.raises(ValueError, match="X contains NaN or infinite"):
            m.fit(Xb, Y)
        with pytest.raises(ValueError, match="Y contains NaN or infinite"):
            m.fit(X, Yb)
        with pytest.raises(ValueError, match="X contains NaN or infinite"):
            fitted[name].predict(Xb)


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_other_widths_are_refused_after_fit(name, xy, fitted):
    """check_n_features_in_after_fitting and check_fit2d_predict1d: X with 16 or 18 columns,
    or one row as a 1-D array, raise ValueError naming the 17 columns expected."""
    X = xy[0]
    for other in (X[:5, :16], np.hstack([X[:5], X[:5, :1]]), X[0]):
        with pytest.raises(ValueError, match=r"\(N, 17\)"):
            fitted[name].predict(other)


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_rows_are_predicted_independently(name, xy, fitted):
    """check_methods_sample_order_invariance and check_methods_subset_invariance: a row's
    prediction does not depend on the other rows of the call (permuted, or in batches of 7).
    The torch models multiply in float32 with batch-dependent kernels: to 1e-5 relative."""
    m, X = fitted[name], xy[0][:60]
    whole = _predicted(m, m.predict(X))
    perm = np.random.default_rng(0).permutation(len(X))
    batches = np.vstack([m.predict(X[s:s + 7]) for s in range(0, len(X), 7)])
    np.testing.assert_allclose(_predicted(m, m.predict(X[perm])), whole[perm], rtol=1e-5)
    np.testing.assert_allclose(_predicted(m, batches), whole, rtol=1e-5)


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_predict_leaves_the_model_unchanged(name, xy, fitted):
    """check_dict_unchanged: predict changes no attribute of the fitted model (its pickle,
    network weights included, hashes the same)."""
    m = fitted[name]
    before = joblib.hash(m)
    m.predict(xy[0][:20])
    assert joblib.hash(m) == before
