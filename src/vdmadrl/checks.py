"""Range checks of settings, shared by every layer's configuration (``marl.config``,
``sim.inputs``, ``sim.training``, the ``reproduce`` config): a bad value is a ValueError
naming the setting and its range, raised before any work."""

from __future__ import annotations

from typing import Any

__all__ = ["positive", "within"]


def positive(name: str, value: float) -> None:
    """``value`` must be > 0; else a ValueError naming ``name``."""
    if not value > 0:
        raise ValueError(f"{name} must be > 0, got {value!r}")


def within(name: str, value: Any, lo: float, hi: float) -> None:
    """``value`` (a number, not a bool) must be in ``[lo, hi]``; else a ValueError naming
    ``name`` and the range (the plausible ranges of sizes and budgets: a size of 1e12 is
    refused here, before any work, not by a ``MemoryError`` hours later)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{name} must be a number in [{lo:,}, {hi:,}], got {value!r}")
    if not value >= lo:
        raise ValueError(f"{name} must be >= {lo:,}, got {value!r}")
    if not value <= hi:
        raise ValueError(f"{name} must be in [{lo:,}, {hi:,}], got {value!r}")
