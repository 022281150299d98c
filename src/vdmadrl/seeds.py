"""One master seed, a named child seed for every stage.

``reproduce --seed S`` is the only seed a user gives. Every stage that draws random numbers
(the synthetic cohort of a department, its train/test split, the patient-model comparison,
the training simulator, each training run, the evaluation) gets its own child seed, derived
from ``S`` and the stage's name with :class:`numpy.random.SeedSequence` (the name's hash is
the spawn key, so a child does not depend on which other stages exist or in which order
they run). The resolved seeds are written into ``config.json`` next to the results.

>>> plan = SeedPlan(0)
>>> plan.seed("split/general") == SeedPlan(0).seed("split/general")
True
>>> plan.seed("split/general") != plan.seed("split/thoracic")
True
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np

__all__ = ["MAX_SEED", "SeedPlan", "child_seed"]

MAX_SEED = 2**32 - 1
"""The largest seed a user may give (a master seed, a run's, a model's ``random_state``): the
range every consumer takes (scikit-learn's ``random_state``, numpy's legacy generators,
``torch.manual_seed``); the child seeds are below 2**31."""


def _name_key(name: str) -> int:
    """A stable 32-bit integer for ``name`` (the first 4 bytes of its SHA-256)."""
    return int.from_bytes(hashlib.sha256(name.encode()).digest()[:4], "little")


def child_seed(master: int, name: str) -> int:
    """The seed of stage ``name`` under ``master``: a non-negative int below 2**31.

    ``SeedSequence(master, spawn_key=(key(name),))`` is the child that
    ``SeedSequence(master).spawn`` would give at position ``key(name)``, i.e. an independent
    stream for every name.
    """
    if int(master) < 0:
        raise ValueError(f"the master seed must be >= 0, got {master}")
    if not name:
        raise ValueError("a child seed needs a non-empty name")
    ss = np.random.SeedSequence(int(master), spawn_key=(_name_key(name),))
    return int(ss.generate_state(1, np.uint32)[0] & 0x7FFFFFFF)


@dataclass
class SeedPlan:
    """The master seed and every child seed handed out so far (for ``config.json``).

    Attributes:
        master: the master seed.
        resolved: stage name -> its seed, in the order they were asked for.
    """

    master: int
    resolved: dict[str, int] = field(default_factory=dict)

    def seed(self, name: str) -> int:
        """The seed of stage ``name`` (recorded in :attr:`resolved`)."""
        s = child_seed(self.master, name)
        self.resolved[name] = s
        return s

    def to_dict(self) -> dict:
        return {"master": int(self.master), "stages": dict(self.resolved)}
