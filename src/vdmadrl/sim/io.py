"""Saving and loading fitted patient models without unpickling.

A saved model is a directory::

    model.json     {"format": "vdmadrl.patient_model", "version": 1, "model": "rf",
                    "class": "RandomForestPatientModel", "params": {...hyperparameters},
                    "feature_set": {...FeatureSet.to_dict()}, "n_features_in": 17,
                    "n_outputs": 9, "vdmadrl_version": "...", "payload": {...}}
    <payload>      written by the model (each file atomically, model.json last): forest.npz (flat arrays, random forest),
                   model.skops (GBR, SVR; loaded with skops's trusted-type check),
                   xgb.json (XGBoost's own format), weights.npz (torch state as arrays),
                   or nothing (PK/PD: its parameters are in "payload").

:func:`load_model` rebuilds the estimator from ``params``, checks the stored feature set
against the one the caller needs and raises
:class:`~vdmadrl.sim.features.FeatureSetMismatchError` with both feature sets named if they
differ.
"""

from __future__ import annotations

from importlib import metadata
from pathlib import Path
from typing import Any

from vdmadrl.io import read_json, write_json
from vdmadrl.sim.base import PatientModel
from vdmadrl.sim.features import FeatureSet, FeatureSetMismatchError
from vdmadrl.sim.registry import model_class

__all__ = ["FORMAT", "load_model", "read_model_meta", "save_model"]

FORMAT = "vdmadrl.patient_model"
VERSION = 1
META_FILE = "model.json"


def _jsonable(value: Any) -> Any:
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    if hasattr(value, "item"):  # numpy scalar
        return value.item()
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    raise TypeError(f"hyperparameter value {value!r} is not JSON-serializable")


def _version() -> str:
    try:
        return metadata.version("vdmadrl")
    except metadata.PackageNotFoundError:  # pragma: no cover
        return "unknown"


def save_model(model: PatientModel, directory: str | Path) -> Path:
    """Write a fitted model to ``directory`` (created); returns the directory."""
    if not getattr(model, "feature_set_", None):
        raise ValueError(f"{type(model).__name__} is not fitted")
    if not model.name:
        raise ValueError(f"{type(model).__name__} has no registry name and cannot be saved")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    (directory / META_FILE).unlink(missing_ok=True)  # written last: a cut write is no model
    payload = model._save_payload(directory)
    meta = {
        "format": FORMAT,
        "version": VERSION,
        "model": model.name,
        "class": type(model).__name__,
        "params": {k: _jsonable(v) for k, v in model.get_params(deep=False).items()},
        "feature_set": model.feature_set_.to_dict(),
        "n_features_in": int(model.n_features_in_),
        "n_outputs": int(model.n_outputs_),
        "vdmadrl_version": _version(),
        "payload": payload,
    }
    write_json(directory / META_FILE, meta)
    return directory


def read_model_meta(directory: str | Path) -> dict[str, Any]:
    """The ``model.json`` of a saved model, checked for format and version."""
    path = Path(directory) / META_FILE
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist; is {directory} a saved patient model?")
    meta = read_json(path, what="patient-model metadata", required=())
    if meta.get("format") != FORMAT or meta.get("version") != VERSION:
        raise ValueError(
            f"{path}: format {meta.get('format')!r} version {meta.get('version')!r}; "
            f"expected {FORMAT!r} version {VERSION}"
        )
    return meta


def load_model(
    directory: str | Path, *, feature_set: FeatureSet | str | None = None
) -> PatientModel:
    """Load a model written by :func:`save_model`.

    Args:
        directory: the model directory.
        feature_set: the feature set the caller will feed; a model fitted on another one
            raises :class:`FeatureSetMismatchError`. ``None`` accepts the stored one.
    """
    directory = Path(directory)
    meta = read_model_meta(directory)
    try:
        stored = FeatureSet.from_dict(meta["feature_set"])
    except FeatureSetMismatchError as e:
        raise FeatureSetMismatchError(f"{directory}: {e}") from None
    if feature_set is not None:
        try:
            FeatureSet.coerce(feature_set).check(stored, what=f"model in {directory}")
        except FeatureSetMismatchError as e:
            raise FeatureSetMismatchError(str(e)) from None
    cls = model_class(meta["model"])
    if cls.__name__ != meta["class"]:
        raise ValueError(f"{directory}: model {meta['model']!r} is now {cls.__name__}, the file "
                         f"was written by {meta['class']}")
    model = cls(**meta["params"])
    model.feature_set_ = stored
    model.n_features_in_ = meta["n_features_in"]
    model.n_outputs_ = meta["n_outputs"]
    model._load_payload(directory, meta["payload"])
    return model
