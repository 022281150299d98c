"""The patient-model contract: a scikit-learn estimator from ``X`` at t to ``Y`` at t+1.

Every learned patient model (the paper's random forest and its baselines) and the PK/PD model
follow it, so they are fitted, compared and plugged into the env the same way (scikit-learn's
estimator contract, from its developer guide, "Developing scikit-learn estimators"):

* ``__init__`` only stores hyperparameters (including ``feature_set`` and ``random_state``);
* ``fit(X, Y)`` returns ``self``; learned state ends in ``_`` and includes ``feature_set_``,
  ``n_features_in_`` and ``n_outputs_``;
* ``predict(X) -> Y``: ``X`` (N, F) float, ``Y`` (N, 9) float64 in the physical units of
  :data:`vdmadrl.signals.NEXT_STATE` (columns a model does not predict are NaN, see
  :attr:`PatientModel.predicts`).

Targets: with ``target="delta"`` (the default of every learned model) a model learns the
change of the 9 signals from t to t+1 (their values at t are columns 4-12 of ``X`` in every
feature set) and :meth:`PatientModel.predict` adds the current values back, so callers always
get absolute values; with ``target="absolute"`` it learns the values at t+1 directly, as the
paper describes its random forest. Both are the same map from ``X`` to ``Y``; the delta form
matters most for the multi-output random forest, whose split criterion sums the squared
errors of all outputs in their units, so the outputs with the largest variance (BIS, MBP, HR)
decide the splits and near-identity maps of the others (BT, CP, CE) are learned poorly.
Measured (100-tree forest, one-step R^2 pooled over the test rows, absolute -> delta):

* toy cohort, 300 cases: BIS 0.96 -> 0.98, BT 0.09 -> 0.99, ppf_cp 0.67 -> 1.00;
* synthetic General cohort (178 cases, 55k training pairs): BIS 0.743 -> 0.766, HR 0.968
  -> 0.985, BT 0.375 -> 0.998, ppf_cp 0.583 -> 0.976, rftn_ce 0.599 -> 0.995; mean over the
  9 signals 0.659 -> 0.950.

Pass ``target="absolute"`` to reproduce the paper's literal parametrization.

``X`` and ``Y`` are built by :func:`vdmadrl.sim.features.make_pairs`; the feature set is part
of the fitted model and is checked on load (:func:`vdmadrl.sim.io.load_model`) and by the env.

Models that read a history (the sequence baselines) take ``X`` as (N, W, F) windows (the
current row last, see :func:`~vdmadrl.sim.features.make_windows`); given (N, F) rows they
treat each as a window of one repeated row. Models with hidden state (PK/PD) implement
:meth:`PatientModel.begin`/:meth:`PatientModel.advance`, the stateful step the env and the
multi-step comparison use; the default keeps a rolling window of past inputs.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from sklearn.base import BaseEstimator
from sklearn.utils.validation import check_array, check_is_fitted

from vdmadrl.signals import NEXT_STATE
from vdmadrl.sim.features import NEXT_STATE_IN_STATE, FeatureSet, Pairs, make_windows

__all__ = ["TARGETS", "PatientModel"]

TARGETS: tuple[str, ...] = ("absolute", "delta")
"""Allowed values of a model's ``target`` hyperparameter."""

log = logging.getLogger(__name__)


class PatientModel(BaseEstimator):
    """Base class of the patient models (see the module docstring).

    Subclasses write ``__init__`` (hyperparameters only), ``_fit(X, Y)`` and ``_predict(X)``;
    the base validates shapes and records the feature set. Class attributes:

    * ``name``: the registry key (``"rf"``, ``"gbr"``, ...);
    * ``predicts``: the outputs the model predicts (the others come back NaN);
    * ``stateful``: :meth:`advance` carries hidden state that :meth:`predict` cannot see
      (PK/PD), so one-step predictions along a case must run through :meth:`advance`;
    * ``uses_groups``: ``_fit(X, Y, groups)`` takes the rows' case ids (to hold out a
      validation split of cases); the others get ``_fit(X, Y)``.

    Fit on :class:`~vdmadrl.sim.features.Pairs` with :meth:`fit_pairs`, which builds the
    windows a model with history reads (as :meth:`predict_runs` does for prediction) and
    passes the case ids.
    """

    name: ClassVar[str] = ""
    predicts: ClassVar[tuple[str, ...]] = NEXT_STATE
    stateful: ClassVar[bool] = False
    uses_groups: ClassVar[bool] = False

    # ---- contract -------------------------------------------------------------------------

    @property
    def window_length(self) -> int:
        """W, the number of input rows per prediction (1 for tabular models)."""
        return int(getattr(self, "window", 1))

    def _feature_set(self) -> FeatureSet:
        return FeatureSet.coerce(getattr(self, "feature_set", "dose"))

    def _target(self) -> str:
        target = getattr(self, "target", "absolute")
        if target not in TARGETS:
            raise ValueError(f"target must be one of {TARGETS}, got {target!r}")
        return target

    def _current(self, X: np.ndarray) -> np.ndarray:
        """(N, 9) the values at t of the predicted signals, from (N, F) or (N, W, F) input."""
        return self._rows(X)[:, NEXT_STATE_IN_STATE].astype(np.float64)

    def fit_pairs(self, pairs: Pairs, rows: np.ndarray | None = None) -> PatientModel:
        """Fit on the pairs ``pairs`` (those at the indices ``rows``, repeats allowed: a
        bootstrap) with their history: a model of window W > 1 gets each row's window within
        its run of consecutive pairs (:func:`make_windows`, built before the rows are
        selected), the one :meth:`predict_runs` gives it; and the case ids as ``groups``."""
        X = pairs.X if self.window_length == 1 else make_windows(pairs.X, pairs.segment,
                                                                 self.window_length)
        idx = slice(None) if rows is None else np.asarray(rows)
        return self.fit(X[idx], pairs.Y[idx], groups=pairs.caseid[idx])

    def fit(self, X: np.ndarray, Y: np.ndarray, *, groups: np.ndarray | None = None
            ) -> PatientModel:
        """Fit on ``X`` (N, F) or (N, W, F) and ``Y`` (N, 9); returns ``self``. ``groups``:
        (N,) case ids, for the models that hold out cases (``uses_groups``)."""
        fs = self._feature_set()
        X = self._check_X(X, fs, min_rows=2)
        Y = np.asarray(Y, dtype=np.float64)
        if Y.ndim != 2 or Y.shape[1] != fs.n_outputs:
            raise ValueError(f"Y must have shape (N, {fs.n_outputs}), got {Y.shape}")
        if len(Y) != len(X):
            raise ValueError(f"X has {len(X)} rows but Y has {len(Y)}")
        if not np.isfinite(Y).all():
            raise ValueError("Y contains NaN or infinite values; build pairs with make_pairs")
        if groups is not None and np.shape(groups) != (len(X),):
            raise ValueError(f"groups must have shape ({len(X)},), got {np.shape(groups)}")
        if self._target() == "delta":
            Y = Y - self._current(X)
        if self.uses_groups:
            self._fit(X, Y, groups)
        else:
            self._fit(X, Y)
        self.feature_set_ = fs
        self.n_features_in_ = fs.n_inputs
        self.n_outputs_ = fs.n_outputs
        return self

    def predict(self, X: np.ndarray) -> np.ndarray:
        """Predict the 9 signals at t+1: (N, F) or (N, W, F) -> (N, 9) float64."""
        check_is_fitted(self, "feature_set_")
        X = self._check_X(X, self.feature_set_)
        if len(X) == 0:
            return np.empty((0, self.n_outputs_))
        Y = np.asarray(self._predict(X), dtype=np.float64)
        if Y.shape != (len(X), self.n_outputs_):
            raise RuntimeError(f"{type(self).__name__}._predict returned shape {Y.shape}")
        if self._target() == "delta":
            Y = Y + self._current(X)
        return Y

    def _fit(self, X: np.ndarray, Y: np.ndarray) -> None:
        raise NotImplementedError

    def _predict(self, X: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    # ---- input handling -------------------------------------------------------------------

    def _check_X(self, X: np.ndarray, fs: FeatureSet, *, min_rows: int | None = None
                 ) -> np.ndarray:
        """``X`` as float32 (N, F) or (N, W, F) of feature set ``fs``, all finite.

        With ``min_rows`` (``fit``), scikit-learn's ``check_array`` runs first, so sparse,
        complex or non-numeric input, fewer than ``min_rows`` rows and no columns fail with
        its usual messages; without (``predict`` and ``advance``, the env's hot path, where
        ``check_array`` costs ~20x a plain conversion) X is converted as it is.
        """
        if min_rows is None:
            X = np.asarray(X, dtype=np.float32)
        else:
            X = check_array(X, dtype=np.float32, allow_nd=True, ensure_min_samples=min_rows,
                            ensure_all_finite=False, estimator=self)
        if X.ndim not in (2, 3) or X.shape[-1] != fs.n_inputs:
            raise ValueError(
                f"{type(self).__name__} expects X of shape (N, {fs.n_inputs}) or "
                f"(N, W, {fs.n_inputs}) built with feature set {fs.name!r} "
                f"({', '.join(fs.inputs)}); got shape {X.shape}"
            )
        if not np.isfinite(X).all():
            raise ValueError("X contains NaN or infinite values")
        return X

    def _rows(self, X: np.ndarray) -> np.ndarray:
        """(N, F) current rows of (N, F) or (N, W, F) input."""
        return X[:, -1, :] if X.ndim == 3 else X

    def _windows(self, X: np.ndarray) -> np.ndarray:
        """(N, W, F) windows of length :attr:`window_length` from (N, F) or (N, W', F)."""
        w = self.window_length
        if X.ndim == 2:
            return np.repeat(X[:, None, :], w, axis=1)
        if X.shape[1] >= w:
            return X[:, X.shape[1] - w :, :]
        pad = np.repeat(X[:, :1, :], w - X.shape[1], axis=1)
        return np.concatenate([pad, X], axis=1)

    # ---- stateful stepping ----------------------------------------------------------------

    def begin(self, batch_size: int) -> Any:
        """Start a batch of ``batch_size`` trajectories; returns the carry for :meth:`advance`."""
        return None

    def advance(self, carry: Any, X: np.ndarray) -> tuple[np.ndarray, Any]:
        """One step of B trajectories: current rows ``X`` (B, F) -> ((B, 9), new carry).

        The default keeps a rolling window of the last W input rows (W = 1 needs no carry);
        the first call fills it with the first row, as :func:`make_windows` pads.
        """
        w = self.window_length
        X = np.asarray(X, dtype=np.float32)
        if w == 1:
            return self.predict(X), None
        if carry is None:
            buf = np.repeat(X[:, None, :], w, axis=1)
        else:
            buf = np.concatenate([carry[:, 1:, :], X[:, None, :]], axis=1)
        return self.predict(buf), buf

    def predict_runs(self, X: np.ndarray, segment: np.ndarray) -> np.ndarray:
        """One-step predictions along runs of consecutive rows, using each row's history.

        Args:
            X: (N, F) rows in time order within each run (:class:`~vdmadrl.sim.features.Pairs`).
            segment: (N,) run ids (contiguous).

        Returns:
            (N, 9): the prediction for each row given the run's rows up to and including it.
        """
        X = np.asarray(X, dtype=np.float32)
        if not self.stateful:
            if self.window_length == 1:
                return self.predict(X)
            return self.predict(make_windows(X, segment, self.window_length))
        return self._advance_along_runs(X, segment)

    def _advance_along_runs(self, X: np.ndarray, segment: np.ndarray) -> np.ndarray:
        """Drive :meth:`advance` over all runs in lock-step (runs padded with their last row)."""
        starts = np.flatnonzero(np.r_[True, segment[1:] != segment[:-1]])
        ends = np.r_[starts[1:], len(X)]
        lengths = ends - starts
        out = np.full((len(X), len(NEXT_STATE)), np.nan)
        carry = self.begin(len(starts))
        for t in range(int(lengths.max())):
            idx = starts + np.minimum(t, lengths - 1)
            y, carry = self.advance(carry, X[idx])
            valid = t < lengths
            out[idx[valid]] = y[valid]
        return out

    # ---- persistence hooks (see vdmadrl.sim.io) ---------------------------------------------

    def _save_payload(self, directory: Path) -> dict[str, Any]:
        """Write the learned state under ``directory``; return JSON-able extra metadata."""
        raise NotImplementedError(f"{type(self).__name__} cannot be saved")

    def _load_payload(self, directory: Path, meta: dict[str, Any]) -> None:
        """Restore the learned state written by :meth:`_save_payload` into ``self``."""
        raise NotImplementedError(f"{type(self).__name__} cannot be loaded")
