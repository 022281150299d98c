"""The one registry helper (:mod:`vdmadrl.registry`) that the mixers, the patient models and
the d3rlpy references' algorithms share."""

from __future__ import annotations

import pytest

from vdmadrl.marl.reference import ALGOS
from vdmadrl.marl.registry import MIXER_REGISTRY
from vdmadrl.registry import Entry, Registry
from vdmadrl.sim.registry import MODEL_REGISTRY


def test_a_registry_loads_lazily_in_order_and_names_what_it_lacks():
    """Two entries: keys in registration order, labels (default: the key), the targets
    imported on ``load`` / ``[]``, and an unknown key named with the registry's noun."""
    r = Registry("widget", [Entry("b", "fractions:Fraction", "B"), Entry("a", "decimal:Decimal")])
    assert r.keys() == ("b", "a") and list(r) == ["b", "a"] and len(r) == 2
    assert r.label("b") == "B" and r.label("a") == "a"
    from decimal import Decimal
    from fractions import Fraction

    assert r.load("b") is Fraction and r["a"] is Decimal and "a" in r and "c" not in r
    with pytest.raises(ValueError, match="unknown widget 'c'; known: b, a"):
        r.load("c")
    with pytest.raises(KeyError):
        r["c"]


def test_register_refuses_clashes_and_bad_names_and_unregister_removes():
    r = Registry("widget", [Entry("a", "decimal:Decimal")])
    with pytest.raises(ValueError, match="already registered"):
        r.register(Entry("a", "fractions:Fraction"))
    r.register(Entry("a", "fractions:Fraction"), replace=True)
    assert r.load("a").__name__ == "Fraction"
    for key, target in (("A", "m:x"), ("a-b", "m:x"), ("ok", "no_colon"), ("ok", "m:x:y")):
        with pytest.raises(ValueError):
            Entry(key, target)
    r.unregister("a")
    assert r.keys() == ()
    with pytest.raises(ValueError, match="unknown widget"):
        r.unregister("a")


def test_the_package_registries_are_registries():
    """Mixers, patient models and reference algorithms go through the one helper, and each
    built-in target exists (imported here, d3rlpy's only when installed)."""
    assert MIXER_REGISTRY.keys()[:7] == ("vdn", "qmix", "cw_qmix", "ow_qmix", "qplex", "qtran",
                                         "qatten")
    for reg in (MIXER_REGISTRY, MODEL_REGISTRY):
        for key in reg.keys():
            assert isinstance(reg.load(key), type), key
    assert ALGOS.keys() == ("dqn", "double_dqn", "cql")
    pytest.importorskip("d3rlpy")
    assert all(isinstance(ALGOS.load(k), type) for k in ALGOS.keys())
