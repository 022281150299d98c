"""A fitted simulator on disk: the patient model with the encoder and the action levels.

``vdmadrl sim fit`` writes, and ``vdmadrl train --sim DIR`` reads, a directory::

    simulator.json   {"format": "vdmadrl.simulator", "version": 1, "model": "rf",
                      "feature_set": {...}, "concentrations": "nominal",
                      "pump_models": ["schnider", "minto"], "dataset": {...provenance}}
    model/           the patient model (vdmadrl.sim.io.save_model)
    encoder.json     the StateEncoder fitted on the training split
    levels.json      the ActionLevels fitted on the training split
    residuals.npz    the model's one-step training residuals; ensemble/ the extra members of
                     an ensemble (both :mod:`vdmadrl.sim.uncertainty`)

so the agents trained on this simulator see states encoded, and doses discretized, exactly as
the offline transitions built from the same files (:mod:`vdmadrl.sim.features`).

``concentrations`` says where the env's displayed CP/CE come from: ``"nominal"`` (the
default of ``vdmadrl sim fit``): the pump's PK models on the doses
(:class:`~vdmadrl.sim.pump.NominalPump`), the model predicting the vital signs;
``"model"``: the patient model predicts all nine signals, the paper's literal form. A file
without the key (written before it existed) means ``"model"``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from vdmadrl.io import read_json, write_json
from vdmadrl.sim.base import PatientModel
from vdmadrl.sim.io import load_model, save_model
from vdmadrl.sim.reward import RewardFn, gaussian_bis_reward
from vdmadrl.sim.spaces import ActionLevels, StateEncoder

__all__ = ["Simulator", "load_simulator", "save_simulator"]

FORMAT = "vdmadrl.simulator"
VERSION = 1
CONCENTRATIONS = ("nominal", "model")


@dataclass(frozen=True, eq=False)
class Simulator:
    """A fitted patient model plus the encoder and action levels fitted with it."""

    model: PatientModel
    encoder: StateEncoder
    levels: ActionLevels
    info: dict[str, Any] = field(default_factory=dict)
    directory: Path | None = None
    """The folder it was loaded from (set by :func:`load_simulator`; where the ensemble
    members and residuals of :mod:`vdmadrl.sim.uncertainty` are read from); not saved."""

    def __post_init__(self) -> None:
        if self.concentrations not in CONCENTRATIONS:
            raise ValueError(f"concentrations must be one of {CONCENTRATIONS}, "
                             f"got {self.concentrations!r}")

    @property
    def concentrations(self) -> str:
        """``"nominal"`` or ``"model"`` (module docstring)."""
        return str(self.info.get("concentrations", "model"))

    def dynamics(self) -> Any:
        """The env's :class:`~vdmadrl.sim.dynamics.ModelDynamics` (with the pump when nominal)."""
        from vdmadrl.sim.dynamics import ModelDynamics
        from vdmadrl.sim.pump import NominalPump

        pump = None
        if self.concentrations == "nominal":
            pump = NominalPump(*self.info.get("pump_models", ("schnider", "minto")))
        return ModelDynamics(self.model, pump=pump)

    def batched_env(self, data: pd.DataFrame, batch_size: int, *, split: str | None = None,
                    reward_fn: RewardFn = gaussian_bis_reward) -> Any:
        """A :class:`~vdmadrl.sim.env.BatchedAnesthesiaEnv` on this model over the cases of
        ``data`` (optionally one split)."""
        from vdmadrl.sim.env import BatchedAnesthesiaEnv, CaseTable

        return BatchedAnesthesiaEnv(self.dynamics(), CaseTable.from_dataset(data, split=split),
                                    self.encoder, self.levels, batch_size=batch_size,
                                    reward_fn=reward_fn)

    def parallel_env(self, data: pd.DataFrame, *, split: str | None = None,
                     reward_fn: RewardFn = gaussian_bis_reward) -> Any:
        """The one-patient PettingZoo :class:`~vdmadrl.sim.env.AnesthesiaEnv`."""
        from vdmadrl.sim.env import AnesthesiaEnv, CaseTable

        return AnesthesiaEnv(self.dynamics(), CaseTable.from_dataset(data, split=split),
                             self.encoder, self.levels, reward_fn=reward_fn)


def save_simulator(sim: Simulator, directory: str | Path) -> Path:
    """Write ``sim`` to ``directory`` (layout in the module docstring).

    Every file is written atomically, and ``simulator.json`` is removed first and written
    last: a write killed half-way leaves a folder that :func:`load_simulator` refuses
    (no ``simulator.json``), never a mix of two fits that it would load.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "simulator.json").unlink(missing_ok=True)
    save_model(sim.model, directory / "model")
    write_json(directory / "encoder.json", sim.encoder.to_dict())
    write_json(directory / "levels.json", sim.levels.to_dict())
    meta = {"format": FORMAT, "version": VERSION, "model": sim.model.name,
            "feature_set": sim.model.feature_set_.to_dict(), **sim.info}
    write_json(directory / "simulator.json", meta)
    return directory


def load_simulator(directory: str | Path) -> Simulator:
    """Read a directory written by :func:`save_simulator`.

    Raises:
        FileNotFoundError: no ``simulator.json`` (not a simulator, or its write was cut).
        ValueError: a file of it is damaged or holds invalid values (the message names it).
    """
    directory = Path(directory)
    path = directory / "simulator.json"
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist; create it with `vdmadrl sim fit`")
    meta = read_json(path, what="simulator metadata", required=())
    if meta.get("format") != FORMAT or meta.get("version") != VERSION:
        raise ValueError(f"{path}: format {meta.get('format')!r} version {meta.get('version')!r};"
                         f" expected {FORMAT!r} version {VERSION}")
    model = load_model(directory / "model", feature_set=meta["feature_set"])
    parts = []
    for name, cls in (("encoder.json", StateEncoder), ("levels.json", ActionLevels)):
        try:
            parts.append(cls.from_dict(read_json(directory / name, what="simulator file")))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{directory / name}: {exc}") from None
    encoder, levels = parts
    info = {k: v for k, v in meta.items() if k not in ("format", "version")}
    return Simulator(model=model, encoder=encoder, levels=levels, info=info, directory=directory)
