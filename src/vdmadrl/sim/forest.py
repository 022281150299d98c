"""The paper's patient model: a multi-output random forest with bootstrap.

Li et al. (arXiv:2504.04765) fit one scikit-learn ``RandomForestRegressor`` that maps the
17 inputs (demographics, the state at t, the step's doses) to the 9 signals at t+1, with
bootstrap resampling of the rows.

Defaults, and why:

* ``n_estimators=100``: the paper's forest size.
* ``min_samples_leaf=5`` (sklearn's default is 1): it keeps the model in memory. On 240k
  smooth synthetic rows a 100-tree forest is about 4 GB at leaf size 1 and about 0.65 GB at
  leaf size 5, with the same held-out R^2 (0.7896 vs 0.7894 at 10 trees; 6.3x fewer nodes);
  measured for this project, ``docs/references.md`` §F1. Fewer nodes also make inference faster.
* ``max_features=1.0`` (all features per split, sklearn's regression default), ``bootstrap=True``,
  ``max_depth=None`` (leaf-5 trees stop at depth ~20 on their own).
* ``target="delta"``: the forest learns the change of each signal from t (predictions are
  still absolute values). The paper describes the next values themselves
  (``target="absolute"``), but a multi-output forest's split criterion is then dominated by
  the outputs with the largest variance in their units and fits BT, CP and CE poorly: on the
  synthetic General cohort the mean one-step R^2 over the 9 signals is 0.66 absolute vs 0.95
  delta (BIS 0.74 vs 0.77, ppf_cp 0.58 vs 0.98); see :mod:`vdmadrl.sim.base`.
* ``n_jobs=1``: fitting is parallel over trees only if asked; inference never uses sklearn.

Inference goes through :class:`~vdmadrl.sim.flatforest.FlatForest`, the fitted forest compiled
into flat arrays and traversed with numba; it takes the same branches as sklearn and agrees
with ``RandomForestRegressor.predict`` to float64 rounding. The sklearn object is dropped after
fitting unless ``keep_sklearn=True`` (it would double the memory); impurity feature importances
are kept in ``feature_importances_``.

Saved as ``forest.npz`` (flat arrays, no pickles; format in :mod:`vdmadrl.sim.flatforest`)
plus the JSON metadata written by :func:`vdmadrl.sim.io.save_model`.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
from sklearn.ensemble import RandomForestRegressor

from vdmadrl.sim.base import PatientModel
from vdmadrl.sim.flatforest import FlatForest

__all__ = ["RandomForestPatientModel"]

log = logging.getLogger(__name__)


class RandomForestPatientModel(PatientModel):
    """Multi-output random forest patient model (the paper's).

    Args:
        n_estimators: number of trees.
        min_samples_leaf: minimum rows per leaf (5 keeps a 240k-row forest at ~0.65 GB).
        max_depth: depth limit (None: grow until ``min_samples_leaf``).
        max_features: features tried per split (float fraction, int or "sqrt").
        bootstrap: resample rows per tree (the paper's setting).
        max_samples: rows per bootstrap sample (None: N).
        n_jobs: fitting threads.
        keep_sklearn: keep the fitted ``RandomForestRegressor`` in ``sklearn_``.
        target: ``"delta"`` (default) or ``"absolute"`` (the paper's literal form); see
            :mod:`vdmadrl.sim.base`.
        feature_set: the :class:`~vdmadrl.sim.features.FeatureSet` ``volume_input``.
        random_state: seed of the bootstrap and the split search.

    Example:
        >>> from vdmadrl.sim.toy import toy_dataset
        >>> from vdmadrl.sim.features import make_pairs
        >>> p = make_pairs(toy_dataset(6, 40), split="train")
        >>> m = RandomForestPatientModel(n_estimators=5, random_state=0).fit(p.X, p.Y)
        >>> m.predict(p.X[:3]).shape
        (3, 9)
    """

    name = "rf"

    def __init__(
        self,
        *,
        n_estimators: int = 100,
        min_samples_leaf: int = 5,
        max_depth: int | None = None,
        max_features: float | int | str = 1.0,
        bootstrap: bool = True,
        max_samples: int | float | None = None,
        n_jobs: int = 1,
        keep_sklearn: bool = False,
        target: str = "delta",
        feature_set: str = "dose",
        random_state: int | None = None,
    ) -> None:
        self.n_estimators = n_estimators
        self.min_samples_leaf = min_samples_leaf
        self.max_depth = max_depth
        self.max_features = max_features
        self.bootstrap = bootstrap
        self.max_samples = max_samples
        self.n_jobs = n_jobs
        self.keep_sklearn = keep_sklearn
        self.target = target
        self.feature_set = feature_set
        self.random_state = random_state

    def _fit(self, X: np.ndarray, Y: np.ndarray) -> None:
        rf = RandomForestRegressor(
            n_estimators=self.n_estimators,
            min_samples_leaf=self.min_samples_leaf,
            max_depth=self.max_depth,
            max_features=self.max_features,
            bootstrap=self.bootstrap,
            max_samples=self.max_samples,
            n_jobs=self.n_jobs,
            random_state=self.random_state,
        )
        rf.fit(self._rows(X), Y)
        self.forest_ = FlatForest.from_sklearn(rf)
        self.feature_importances_ = np.asarray(rf.feature_importances_, dtype=np.float64)
        if self.keep_sklearn:
            self.sklearn_ = rf
        log.info("random forest: %d trees, %d nodes, %.0f MB as flat arrays",
                 self.forest_.n_trees, self.forest_.n_nodes, self.forest_.nbytes / 1e6)

    def _predict(self, X: np.ndarray) -> np.ndarray:
        return self.forest_.predict(self._rows(X))

    def _save_payload(self, directory: Path) -> dict[str, Any]:
        self.forest_.save(directory / "forest.npz")
        return {"payload": "forest.npz",
                "feature_importances": self.feature_importances_.tolist()}

    def _load_payload(self, directory: Path, meta: dict[str, Any]) -> None:
        forest, _ = FlatForest.load(directory / meta.get("payload", "forest.npz"))
        if forest.n_features != self.n_features_in_ or forest.n_outputs != self.n_outputs_:
            raise ValueError(
                f"{directory}: forest has {forest.n_features} inputs / {forest.n_outputs} "
                f"outputs, the metadata says {self.n_features_in_} / {self.n_outputs_}"
            )
        self.forest_ = forest
        self.feature_importances_ = np.asarray(meta["feature_importances"], dtype=np.float64)
