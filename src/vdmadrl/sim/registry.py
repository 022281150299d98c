"""Patient-model registry: the one place a model name becomes a class.

Keys (the CLI's ``--model``): ``rf`` (the paper's random forest), ``gbr``, ``xgb``, ``svr``,
``gru``, ``transformer``, ``gru_trans`` and ``pkpd``. Classes are imported on first use, so
importing this module does not load torch or xgboost.
"""

from __future__ import annotations

from typing import Any

from vdmadrl.registry import Entry, Registry
from vdmadrl.sim.base import PatientModel

__all__ = ["MODEL_NAMES", "MODEL_REGISTRY", "make_model", "model_class"]

MODEL_REGISTRY = Registry("patient model", [
    Entry("rf", "vdmadrl.sim.forest:RandomForestPatientModel"),
    Entry("gbr", "vdmadrl.sim.baselines:GBRPatientModel"),
    Entry("xgb", "vdmadrl.sim.baselines:XGBPatientModel"),
    Entry("svr", "vdmadrl.sim.baselines:SVRPatientModel"),
    Entry("gru", "vdmadrl.sim.baselines:GRUPatientModel"),
    Entry("transformer", "vdmadrl.sim.baselines:TransformerPatientModel"),
    Entry("gru_trans", "vdmadrl.sim.baselines:GRUTransformerPatientModel"),
    Entry("pkpd", "vdmadrl.sim.baselines:PKPDPatientModel"),
])
"""Model name -> its :class:`~vdmadrl.sim.base.PatientModel` class (``"module:Class"``)."""

MODEL_NAMES: tuple[str, ...] = MODEL_REGISTRY.keys()
"""All registered model names, the paper's random forest first."""


def model_class(name: str) -> type[PatientModel]:
    """The class registered as ``name``."""
    return MODEL_REGISTRY.load(name)


def make_model(name: str, **params: Any) -> PatientModel:
    """An unfitted model ``name`` with hyperparameters ``params`` (unknown ones raise)."""
    cls = model_class(name)
    valid = cls().get_params(deep=False)
    unknown = sorted(set(params) - set(valid))
    if unknown:
        raise ValueError(f"{name}: unknown hyperparameters {unknown}; valid: {sorted(valid)}")
    return cls(**params)
