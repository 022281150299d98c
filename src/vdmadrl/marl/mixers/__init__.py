"""Value-decomposition mixers: one file each, one base class, one registry.

``MIXERS`` maps the lower-case registry key to its class (a live, read-only view of
:mod:`vdmadrl.marl.registry`, the torch-free list of keys and labels); :func:`make_mixer` is
the only place a string becomes a mixer. Adding a mixer is one file here and one line in
``vdmadrl/marl/registry.py``; the parametrized tests pick it up.

Modules:

* :mod:`~vdmadrl.marl.mixers.base`: the ``Mixer`` contract (shape checks, capability flags);
* :mod:`~vdmadrl.marl.mixers.vdn`: VDN, the sum;
* :mod:`~vdmadrl.marl.mixers.qmix`: QMIX, a monotonic mixing network from hypernetworks;
* :mod:`~vdmadrl.marl.mixers.wqmix`: Weighted QMIX, QMIX plus an unrestricted central Q*;
* :mod:`~vdmadrl.marl.mixers.cw_qmix`: CW-QMIX (central weighting);
* :mod:`~vdmadrl.marl.mixers.ow_qmix`: OW-QMIX (optimistic weighting);
* :mod:`~vdmadrl.marl.mixers.qplex`: QPLEX, duplex dueling with attention weights;
* :mod:`~vdmadrl.marl.mixers.qtran`: QTRAN-base with a joint one-hot Q_jt;
* :mod:`~vdmadrl.marl.mixers.qatten`: Qatten, multi-head attention over agents.
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from typing import Any

from vdmadrl.marl import registry
from vdmadrl.marl.mixers.base import Mixer
from vdmadrl.marl.mixers.cw_qmix import CWQMixer
from vdmadrl.marl.mixers.ow_qmix import OWQMixer
from vdmadrl.marl.mixers.qatten import QattenMixer
from vdmadrl.marl.mixers.qmix import QMixer
from vdmadrl.marl.mixers.qplex import QPLEXMixer
from vdmadrl.marl.mixers.qtran import QTRANMixer
from vdmadrl.marl.mixers.vdn import VDNMixer
from vdmadrl.marl.mixers.wqmix import WeightedQMixer

__all__ = [
    "MIXERS",
    "CWQMixer",
    "Mixer",
    "OWQMixer",
    "QMixer",
    "QPLEXMixer",
    "QTRANMixer",
    "QattenMixer",
    "VDNMixer",
    "WeightedQMixer",
    "make_mixer",
    "mixer_class",
]

MIXERS: Mapping[str, type[Mixer]] = registry.MIXER_REGISTRY
"""Registry key -> mixer class (the paper's seven, plus any registered later)."""


def mixer_class(name: str) -> type[Mixer]:
    """The class registered under ``name``; ValueError naming the known keys otherwise."""
    cls = registry.mixer_class(name)
    if not (isinstance(cls, type) and issubclass(cls, Mixer)):
        raise ValueError(f"mixer {name!r} is registered as {cls!r}, not a Mixer subclass")
    return cls


def make_mixer(name: str, *, n_agents: int, state_dim: int, n_actions: int,
               **kwargs: Any) -> Mixer:
    """Build the mixer ``name``; keyword arguments go to its constructor.

    Raises:
        ValueError: unknown name, or a keyword the mixer class does not accept.
    """
    cls = mixer_class(name)
    params = inspect.signature(cls.__init__).parameters
    allowed = {p for p, v in params.items() if v.kind is inspect.Parameter.KEYWORD_ONLY}
    unknown = sorted(set(kwargs) - allowed)
    if unknown:
        raise ValueError(f"mixer {name!r} does not accept {unknown}; it accepts {sorted(allowed)}")
    return cls(n_agents, state_dim, n_actions, **kwargs)
