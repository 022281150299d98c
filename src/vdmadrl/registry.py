"""One registry helper for every "name -> class" table of the package: the mixers
(:mod:`vdmadrl.marl.registry`), the patient models (:mod:`vdmadrl.sim.registry`) and the d3rlpy
references' algorithms (:data:`vdmadrl.marl.reference.ALGOS`).

A :class:`Registry` maps a lower-case key to a ``"module:attribute"`` target, imported on
first use (so listing and validating names costs no import of torch, scikit-learn or d3rlpy),
plus a display label and free-form tags. An unknown key is a ValueError that names the
registry's noun and the known keys.

>>> r = Registry("colour", [Entry("red", "builtins:str", "Red")])
>>> r.keys(), r.label("red"), r.load("red") is str
(('red',), 'Red', True)
>>> r.load("blue")
Traceback (most recent call last):
...
ValueError: unknown colour 'blue'; known: red
"""

from __future__ import annotations

import importlib
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

__all__ = ["Entry", "Registry"]


@dataclass(frozen=True)
class Entry:
    """One registered name.

    Attributes:
        key: the registry key (a lower-case identifier, e.g. ``"cw_qmix"``).
        target: ``"module:attribute"`` of what the key stands for.
        label: how tables and figures name it (default: the key).
        tags: free-form facts about it (e.g. ``{"paper": True}``).
    """

    key: str
    target: str
    label: str = ""
    tags: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.key.isidentifier() or self.key.lower() != self.key:
            raise ValueError(f"a registry key must be a lower-case identifier, got {self.key!r}")
        module, sep, attr = self.target.partition(":")
        if not (sep and module and attr) or ":" in attr:
            raise ValueError(f"target must be 'module:attribute', got {self.target!r}")
        if not self.label:
            object.__setattr__(self, "label", self.key)


class Registry(Mapping[str, Any]):
    """Key -> lazily imported target, in registration order; a read-only ``Mapping`` of the
    loaded targets (``registry[key]``, ``key in registry``, iteration over the keys).

    Args:
        noun: what a key names, for the errors (``"mixer"``).
        entries: the built-in entries.
    """

    def __init__(self, noun: str, entries: Iterable[Entry] = ()) -> None:
        self.noun = noun
        self._entries: dict[str, Entry] = {}
        for e in entries:
            self.register(e)

    def entry(self, key: str) -> Entry:
        """The entry of ``key``; ValueError naming the known keys when there is none."""
        try:
            return self._entries[key]
        except (KeyError, TypeError):
            raise ValueError(f"unknown {self.noun} {key!r}; known: "
                             f"{', '.join(self._entries)}") from None

    def keys(self) -> tuple[str, ...]:  # type: ignore[override]
        """Every key, in registration order."""
        return tuple(self._entries)

    def label(self, key: str) -> str:
        return self.entry(key).label

    def load(self, key: str) -> Any:
        """What ``key`` stands for, imported on first use."""
        module, _, attr = self.entry(key).target.partition(":")
        return getattr(importlib.import_module(module), attr)

    def register(self, entry: Entry, *, replace: bool = False) -> Entry:
        """Add ``entry``; a key already there is refused unless ``replace``."""
        if entry.key in self._entries and not replace:
            raise ValueError(f"{self.noun} {entry.key!r} is already registered")
        self._entries[entry.key] = entry
        return entry

    def unregister(self, key: str) -> None:
        """Remove ``key`` (a run-time registration: a plugin, a test)."""
        self.entry(key)
        del self._entries[key]

    def __getitem__(self, key: str) -> Any:
        if key not in self._entries:
            raise KeyError(key)
        return self.load(key)

    def __iter__(self) -> Iterator[str]:
        return iter(tuple(self._entries))

    def __len__(self) -> int:
        return len(self._entries)

    def __contains__(self, key: object) -> bool:
        return key in self._entries
