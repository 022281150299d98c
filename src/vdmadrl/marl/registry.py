"""The mixer registry: registry key -> where the class lives and how reports name it.

This module imports neither torch nor the mixers, so configuration, the CLI and the report
can list and validate mixer names cheaply; :func:`mixer_class` imports a class on first
use. Adding a mixer is one file under ``vdmadrl/marl/mixers/`` and one line in
:data:`MIXER_REGISTRY` below; the parametrized tests, the config, the CLI and the report read the
registry and pick it up. :func:`register_mixer` adds one at run time (a plugin, a test).

>>> mixer_keys()[:3]
('vdn', 'qmix', 'cw_qmix')
>>> mixer_label("cw_qmix")
'CW-QMIX'
"""

from __future__ import annotations

from typing import Any

from vdmadrl.registry import Entry, Registry

__all__ = ["MIXER_REGISTRY", "mixer_class", "mixer_keys", "mixer_label", "paper_mixers",
           "register_mixer", "unregister_mixer"]


def _paper(key: str, target: str, label: str) -> Entry:
    return Entry(key, f"vdmadrl.marl.mixers.{target}", label, {"paper": True})


MIXER_REGISTRY = Registry("mixer", [
    _paper("vdn", "vdn:VDNMixer", "VDN"),
    _paper("qmix", "qmix:QMixer", "QMIX"),
    _paper("cw_qmix", "cw_qmix:CWQMixer", "CW-QMIX"),
    _paper("ow_qmix", "ow_qmix:OWQMixer", "OW-QMIX"),
    _paper("qplex", "qplex:QPLEXMixer", "QPLEX"),
    _paper("qtran", "qtran:QTRANMixer", "QTRAN"),
    _paper("qatten", "qatten:QattenMixer", "Qatten"),
])
"""Registry key -> the :class:`~vdmadrl.marl.mixers.base.Mixer` subclass (``"module:Class"``),
its label (the paper's spelling) and whether it is one of the paper's seven (tag
``paper``: the default grid of ``reproduce``)."""


def mixer_keys() -> tuple[str, ...]:
    """Every registered key, in registration order (the paper's seven first)."""
    return MIXER_REGISTRY.keys()


def paper_mixers() -> tuple[str, ...]:
    """The paper's seven keys, in the paper's order."""
    return tuple(k for k in MIXER_REGISTRY.keys() if MIXER_REGISTRY.entry(k).tags.get("paper"))


def mixer_label(key: str) -> str:
    """The display label of ``key`` (an unknown key raises ValueError)."""
    return MIXER_REGISTRY.label(key)


def mixer_class(key: str) -> Any:
    """The mixer class registered as ``key`` (imported on first use)."""
    return MIXER_REGISTRY.load(key)


def register_mixer(key: str, target: str, label: str, *, replace: bool = False) -> Entry:
    """Register a mixer at run time; ``target`` is ``"module:Class"``.

    Raises:
        ValueError: a key that is not a lower-case identifier, a malformed target, or a key
            already registered (unless ``replace``).
    """
    return MIXER_REGISTRY.register(Entry(key, target, label), replace=replace)


def unregister_mixer(key: str) -> None:
    """Remove a run-time registration (tests)."""
    MIXER_REGISTRY.unregister(key)
