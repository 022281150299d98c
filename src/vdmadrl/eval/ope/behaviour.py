"""The behaviour model: a multinomial logistic model of the logged joint dose level, the
``mu`` of :func:`~vdmadrl.eval.ope.importance.wis`. See :mod:`vdmadrl.eval.ope`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from vdmadrl.marl.losses import joint_index

__all__ = ["BehaviourModel", "fit_behaviour_model"]


class BehaviourModel:
    """A multinomial logistic model of the logged joint dose level ``mu(a | s, l)``.

    Features: the encoded state (standardised) and the one-hot previous level of each
    agent (recorded doses persist from step to step, so the previous level is the
    strongest predictor). Classes: the ``K**n`` joint levels in :func:`joint_index` order;
    a joint level absent from the fitting data gets probability 0 before the floor.

    The floor: probabilities are raised to at least ``floor`` and renormalised, so every
    per-step importance ratio ``1 / mu`` is at most about ``1 / floor``. It trades a
    little bias for bounded weights; Gottesman et al. (Nat Med 25:16, 2019) ask for the
    behaviour model to be checked: see :meth:`log_loss` on held-out cases.

    Follows the scikit-learn contract: ``__init__`` stores, ``fit`` returns ``self``,
    learned state ends in ``_``.

    Args:
        n_levels: K, levels per agent.
        floor: lower bound of each probability, in (0, 1 / K**n).
        C: inverse L2 strength of the logistic regression.
        max_iter: lbfgs iterations.
    """

    def __init__(self, n_levels: int, *, floor: float = 1e-3, C: float = 1.0,
                 max_iter: int = 1000) -> None:
        self.n_levels = n_levels
        self.floor = floor
        self.C = C
        self.max_iter = max_iter

    def _features(self, state: np.ndarray, last_actions: np.ndarray) -> np.ndarray:
        s = (np.asarray(state, np.float64) - self.mean_) / self.scale_
        la = np.asarray(last_actions, np.int64)
        onehot = np.zeros((len(la), la.shape[1] * self.n_levels))
        onehot[np.arange(len(la))[:, None],
               np.arange(la.shape[1])[None, :] * self.n_levels + la] = 1.0
        return np.hstack([s, onehot])

    def fit(self, state: np.ndarray, last_actions: np.ndarray,
            actions: np.ndarray) -> BehaviourModel:
        """Fit on ``state (N, S)``, ``last_actions (N, n)`` and logged ``actions (N, n)``."""
        from sklearn.linear_model import LogisticRegression

        actions = np.asarray(actions, np.int64)
        self.n_agents_ = actions.shape[1]
        self.n_joint_ = self.n_levels**self.n_agents_
        if not 0.0 < self.floor < 1.0 / self.n_joint_:
            raise ValueError(f"floor must be in (0, {1.0 / self.n_joint_:.4g}), got {self.floor}")
        joint_index(np.asarray(last_actions), self.n_levels)  # range check
        y = joint_index(actions, self.n_levels)
        s = np.asarray(state, np.float64)
        self.mean_ = s.mean(axis=0)
        sd = s.std(axis=0)
        self.scale_ = np.where(sd > 0, sd, 1.0)
        self.classes_ = np.unique(y)
        if self.classes_.size == 1:
            self.model_ = None
        else:
            self.model_ = LogisticRegression(C=self.C, max_iter=self.max_iter).fit(
                self._features(s, last_actions), y)
        return self

    def predict_proba(self, state: np.ndarray, last_actions: np.ndarray) -> np.ndarray:
        """``mu(a | s, l)``: ``(N, K**n)``, floored and renormalised, rows sum to 1."""
        if not hasattr(self, "classes_"):
            raise RuntimeError("BehaviourModel.predict_proba before fit")
        n = len(state)
        p = np.zeros((n, self.n_joint_))
        if self.model_ is None:
            p[:, self.classes_[0]] = 1.0
        else:
            p[:, self.model_.classes_] = self.model_.predict_proba(
                self._features(state, last_actions))
        p = np.maximum(p, self.floor)
        return p / p.sum(axis=1, keepdims=True)

    def log_loss(self, state: np.ndarray, last_actions: np.ndarray,
                 actions: np.ndarray) -> float:
        """Mean ``-log mu(a | s, l)`` of the logged actions (nats; ``log K**n`` = uniform)."""
        p = self.predict_proba(state, last_actions)
        j = joint_index(actions, self.n_levels)
        return float(-np.mean(np.log(p[np.arange(len(j)), j])))


def fit_behaviour_model(transitions: Any, n_levels: int, **kwargs: Any) -> BehaviourModel:
    """:class:`BehaviourModel` fitted on ``transitions`` (fit it on the training split);
    ``kwargs`` go to its constructor."""
    return BehaviourModel(n_levels, **kwargs).fit(
        transitions.state, transitions.last_actions, transitions.actions)

