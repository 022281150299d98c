"""Plain helpers shared by the patient-model tests (imported as ``from simkit import ...``;
fixtures live in ``conftest.py``)."""

from __future__ import annotations

FAST: dict[str, dict] = {
    "rf": dict(n_estimators=5),
    "gbr": dict(n_estimators=10, max_train_rows=1500),
    "xgb": dict(n_estimators=10),
    "svr": dict(max_train_rows=400),
    "gru": dict(epochs=1, window=4, hidden=16, max_train_rows=1500),
    "transformer": dict(epochs=1, window=4, hidden=16, n_layers=1, max_train_rows=1500),
    "gru_trans": dict(epochs=1, window=4, hidden=16, n_layers=1, max_train_rows=1500),
    "pkpd": dict(),
}
"""Hyperparameters per registry key (sim/registry.py) that fit each patient model in about a
second on the toy cohort: few trees, one epoch, 16 hidden units, capped training rows."""
