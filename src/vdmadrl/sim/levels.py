"""A run's own action levels: refitted with another K, or in mL per kg of body weight.

The simulator's levels (:class:`~vdmadrl.sim.spaces.ActionLevels`, fitted by ``vdmadrl sim
fit``) are mL per 30 s of each syringe, the same for every patient. A run may learn on
others (:class:`~vdmadrl.marl.config.TrainEnvConfig`):

* ``n_levels``: K levels per drug refitted on the training split with the simulator's method
  (:func:`~vdmadrl.sim.spaces.fit_action_levels`, ``"quantile"`` or ``"linear"``);
* ``levels_per_kg``: :class:`PerKgActionLevels`, levels of mL per kg per 30 s fitted the same
  way on the recorded per-kg doses (``dose / weight``); the dose of a level is ``level x the
  patient's body weight`` (kg), so a 50-kg and a 100-kg patient get the same mg/kg.

A run whose levels differ from the simulator's saves them as ``levels.json`` in its folder
(:func:`save_run_levels`); the evaluation's agents then give doses in mL through them
(:class:`~vdmadrl.eval.policies.GreedyAgentPolicy`), while the evaluation env keeps the
simulator's levels, reward and metrics.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pandas as pd

from vdmadrl.io import read_json, write_json
from vdmadrl.signals import ACTIONS, PUMP_MAX_ML_PER_STEP
from vdmadrl.sim.features import _as_2d, _check_columns, _select_split
from vdmadrl.sim.spaces import AGENTS, LEVEL_METHODS, ActionLevels, fit_action_levels

__all__ = [
    "LEVELS_FILE",
    "PerKgActionLevels",
    "fit_per_kg_action_levels",
    "fit_run_levels",
    "levels_from_dict",
    "load_run_levels",
    "save_run_levels",
]

log = logging.getLogger(__name__)

LEVELS_FILE = "levels.json"
"""The file of a run's own levels, in the run folder (absent: the simulator's)."""
PER_KG_UNIT = "ml/kg"


def _weights(weight_kg: Any, b: int) -> np.ndarray:
    if weight_kg is None:
        raise ValueError("per-kg levels need the patients' body weight (weight_kg=)")
    w = np.asarray(weight_kg, dtype=np.float64).reshape(-1)
    if w.shape != (b,):
        raise ValueError(f"weight_kg must have shape ({b},), got {w.shape}")
    if not (np.isfinite(w) & (w > 0)).all():
        raise ValueError(f"weight_kg must be finite and > 0, got {w[~(np.isfinite(w) & (w > 0))][:5]}")
    return w


@dataclass(frozen=True, eq=False)
class PerKgActionLevels(ActionLevels):
    """Levels in mL per kg of body weight per 30 s (row 0 propofol, row 1 remifentanil).

    ``ml`` holds mL/kg (:attr:`ml_per_kg`); :meth:`doses` and :meth:`nearest` need each
    patient's weight. A level's dose is ``ml_per_kg[agent, k] * weight_kg``, capped at the
    pump's maximum (:data:`~vdmadrl.signals.PUMP_MAX_ML_PER_STEP`, 10 mL per 30 s), the cap
    :meth:`~vdmadrl.sim.env.BatchedAnesthesiaEnv.step_doses` applies to any dose.

    Example:
        >>> lv = PerKgActionLevels(ml=np.array([[0.0, 0.01], [0.0, 0.002]]))
        >>> lv.doses(np.array([[1, 1], [1, 0]]), weight_kg=np.array([50.0, 100.0])).tolist()
        [[0.5, 0.1], [1.0, 0.0]]
    """

    per_kg: ClassVar[bool] = True

    @property
    def ml_per_kg(self) -> np.ndarray:
        """(n_agents, K) mL per kg per 30 s."""
        return self.ml

    def doses(self, actions: np.ndarray, *, weight_kg: Any = None) -> np.ndarray:
        """(B, n_agents) level indices and (B,) kg -> (B, n_agents) mL."""
        per_kg = super().doses(actions)
        w = _weights(weight_kg, per_kg.shape[0])
        return np.minimum(per_kg * w[:, None], PUMP_MAX_ML_PER_STEP)

    def nearest(self, doses_ml: np.ndarray, *, weight_kg: Any = None) -> np.ndarray:
        """(N, n_agents) mL and (N,) kg -> (N, n_agents) int64 nearest per-kg level (ties:
        lower)."""
        doses_ml = _as_2d(doses_ml, len(AGENTS), "doses_ml")
        w = _weights(weight_kg, doses_ml.shape[0])
        return super().nearest(doses_ml / w[:, None])

    def to_dict(self) -> dict[str, Any]:
        return {**super().to_dict(), "unit": PER_KG_UNIT}


def fit_per_kg_action_levels(df: pd.DataFrame, n_levels: int = 5, *, method: str = "quantile",
                             split: str | None = "train",
                             min_positive_ml: float = 1e-3) -> PerKgActionLevels:
    """K levels of mL/kg per drug, fitted like :func:`~vdmadrl.sim.spaces.fit_action_levels`
    on the recorded per-kg doses ``dose / weight``.

    A dose counts as positive when it exceeds ``min_positive_ml`` in mL (the same recorded
    steps as the mL fit); rows without a finite, positive weight are left out.
    """
    _check_columns(df, (*ACTIONS, "weight"))
    d = _select_split(df, split)
    w = d["weight"].to_numpy(np.float64)
    ok = np.isfinite(w) & (w > 0)
    if not ok.any():
        raise ValueError("no row with a finite, positive weight: cannot fit per-kg levels")
    doses = d.loc[ok, list(ACTIONS)].to_numpy(np.float64)
    per_kg = np.where(doses > min_positive_ml, doses, 0.0) / w[ok, None]
    lv = fit_action_levels(pd.DataFrame(per_kg, columns=list(ACTIONS)), n_levels, method=method,
                           split=None, min_positive_ml=0.0)
    return PerKgActionLevels(ml=lv.ml, method=method)


def fit_run_levels(sim_levels: ActionLevels, train: pd.DataFrame, *, n_levels: int | None,
                   per_kg: bool) -> ActionLevels:
    """The run's levels, refitted on the rows of ``train`` (the training split) with the
    simulator's method and ``n_levels`` (None: the simulator's K), in mL/kg if ``per_kg``.

    Levels in mL identical to the simulator's are returned as ``sim_levels`` itself (a run
    with the simulator's levels saves none). A simulator whose levels were given, not fitted
    (method ``"given"``), is refitted with ``"quantile"``.
    """
    k = sim_levels.n_levels if n_levels is None else int(n_levels)
    method = sim_levels.method if sim_levels.method in LEVEL_METHODS else "quantile"
    if method != sim_levels.method:
        log.info("the simulator's levels are %r; the run's are refitted with %r",
                 sim_levels.method, method)
    if per_kg:
        return fit_per_kg_action_levels(train, k, method=method, split=None)
    lv = fit_action_levels(train, k, method=method, split=None)
    if lv.ml.shape == sim_levels.ml.shape and np.array_equal(lv.ml, sim_levels.ml):
        return sim_levels
    return lv


def levels_from_dict(d: dict[str, Any]) -> ActionLevels:
    """:class:`PerKgActionLevels` when ``d["unit"]`` is ``"ml/kg"``, else
    :class:`~vdmadrl.sim.spaces.ActionLevels` (mL)."""
    unit = d.get("unit", "ml")
    if unit not in ("ml", PER_KG_UNIT):
        raise ValueError(f"unknown levels unit {unit!r}; known: 'ml', {PER_KG_UNIT!r}")
    return (PerKgActionLevels if unit == PER_KG_UNIT else ActionLevels).from_dict(d)


def save_run_levels(run_dir: str | Path, levels: ActionLevels) -> Path:
    """Write ``run_dir/levels.json`` (atomically)."""
    path = Path(run_dir) / LEVELS_FILE
    write_json(path, levels.to_dict(), indent=2)
    return path


def load_run_levels(run_dir: str | Path) -> ActionLevels | None:
    """The run's own levels, or None when it has none (it used the simulator's)."""
    path = Path(run_dir) / LEVELS_FILE
    if not path.exists():
        return None
    try:
        return levels_from_dict(read_json(path, what="run levels"))
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{path}: {exc}") from None
