"""The stage key leaves out config fields at their defaults."""

from dataclasses import dataclass, field

from vdmadrl.stages import stable_hash


@dataclass(frozen=True)
class Old:
    a: int = 1
    b: tuple[int, ...] = (1, 2)


@dataclass(frozen=True)
class New:  # Old plus a field added later, with a default
    a: int = 1
    b: tuple[int, ...] = (1, 2)
    c: dict = field(default_factory=dict)


def test_a_field_added_with_its_default_keeps_the_key():
    assert stable_hash({"config": Old(a=3)}) == stable_hash({"config": New(a=3)})


def test_a_changed_value_changes_the_key():
    assert stable_hash({"config": New(a=3)}) != stable_hash({"config": New(a=3, c={"x": 1})})
    assert stable_hash({"config": Old()}) != stable_hash({"config": Old(b=(1,))})
