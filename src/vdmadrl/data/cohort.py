"""Case selection from the clinical table plus track presence, with the funnel reported.

Rules, applied in order (each case is dropped by the first rule it fails, with the value
that failed it, the clinical-table value it lacks or the tracks it lacks as the reason):

1. ``department``: the VitalDB department ("General surgery" / "Thoracic surgery").
2. ``age >= 18``.
3. ``ane_type == "General"``.
4. The TIVA tracks are present: Orchestra PPF20 and RFTN20 CP, CE and VOL, ``BIS/BIS``,
   ``Solar8000/HR`` and ``Solar8000/BT``.
5. One MBP track and one RR track are present (primary or a fallback from
   :mod:`vdmadrl.signals`).

Options (:class:`CohortConfig`), each an extra rule after those:

* ``require_art_mbp``: ``Solar8000/ART_MBP`` itself must be present (an arterial line);
* ``min_anesthesia_min``: ``aneend - anestart`` at least this long;
* ``exclude_volatile``: no volatile-agent or N2O track (``Primus/EXP_SEVO``,
  ``Primus/EXP_DES``, ``Primus/FEN2O``) and no RFTN50 syringe.

Why the options exist: on the real table, "arterial line + >= 120 min of anesthesia" gives
exactly the VD-MADRL paper's thoracic count of 459 (and 605 general cases against the
paper's 550); see ``vdmadrl/resources/COHORT_SUMMARY_README.md``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import pandas as pd

from vdmadrl.data.dataset import DEPARTMENTS
from vdmadrl.signals import SIGNALS

__all__ = ["REQUIRED_TRACKS", "VOLATILE_TRACKS", "CohortConfig", "CohortResult", "select_cohort"]

REQUIRED_TRACKS: tuple[str, ...] = (
    "Orchestra/PPF20_CP", "Orchestra/PPF20_CE", "Orchestra/PPF20_VOL",
    "Orchestra/RFTN20_CP", "Orchestra/RFTN20_CE", "Orchestra/RFTN20_VOL",
    "BIS/BIS", "Solar8000/HR", "Solar8000/BT",
)
VOLATILE_TRACKS: tuple[str, ...] = (
    "Primus/EXP_SEVO", "Primus/EXP_DES", "Primus/FEN2O", "Orchestra/RFTN50_VOL",
)


@dataclass(frozen=True)
class CohortConfig:
    """Case-selection options.

    Attributes:
        department: "general" or "thoracic".
        min_age_yr: the adult cut-off.
        require_art_mbp: require ``Solar8000/ART_MBP`` (an arterial line).
        min_anesthesia_min: minimum ``aneend - anestart`` in minutes (0 disables).
        exclude_volatile: drop cases with volatile-agent, N2O or RFTN50 tracks.
        max_cases: keep at most this many selected cases (lowest case ids), ``None`` for all.
    """

    department: str = "general"
    min_age_yr: float = 18.0
    require_art_mbp: bool = False
    min_anesthesia_min: float = 0.0
    exclude_volatile: bool = False
    max_cases: int | None = None

    def __post_init__(self) -> None:
        if self.department not in DEPARTMENTS:
            raise ValueError(f"department must be one of {list(DEPARTMENTS)}, got {self.department!r}")
        if not math.isfinite(self.min_age_yr) or self.min_age_yr < 0:
            raise ValueError(f"min_age_yr must be >= 0, got {self.min_age_yr!r}")
        if not math.isfinite(self.min_anesthesia_min) or self.min_anesthesia_min < 0:
            raise ValueError(f"min_anesthesia_min must be >= 0 (0 disables it), got "
                             f"{self.min_anesthesia_min!r}")
        if self.max_cases is not None and self.max_cases < 1:
            raise ValueError(f"max_cases must be >= 1 or None, got {self.max_cases!r}")


@dataclass
class CohortResult:
    """The selected case ids, the funnel and why each dropped case was dropped.

    Attributes:
        selected: case ids that pass every rule, ascending.
        funnel: ``[(rule, n_left_after_rule), ...]``, starting with ``("all cases", n)``.
        dropped: caseid -> the reason: the first rule it failed and the value that failed
            it (``"age >= 18: age is 16"``), or the clinical-table value the rule needs and
            the case lacks (``"age is missing (rule age >= 18)"``).
        rule: caseid -> the name of that rule, as in ``funnel``.
    """

    selected: list[int]
    funnel: list[tuple[str, int]]
    dropped: dict[int, str]
    rule: dict[int, str] = field(default_factory=dict)


_Check = Callable[[int], "str | None"]
"""A rule: caseid -> ``None`` if the case passes, else why it fails."""


class _Missing(str):
    """A failure because a clinical-table value is missing, not because of its value."""


def select_cohort(clinical: pd.DataFrame, presence: pd.DataFrame, config: CohortConfig) -> CohortResult:
    """Apply the rules of this module's docstring.

    Args:
        clinical: the normalized clinical table (:func:`vdmadrl.data.vitaldb.normalize_clinical_table`).
        presence: long table ``caseid, tname`` of the tracks each case has.
        config: the options.
    """
    has: dict[int, set[str]] = {}
    for cid, names in presence.groupby("caseid")["tname"]:
        has[int(cid)] = set(names)
    cases = clinical.set_index("caseid")
    ids = [int(c) for c in cases.index]

    def tracks_of(cid: int) -> set[str]:
        return has.get(cid, set())

    def value(c: int, col: str):
        v = cases.at[c, col] if col in cases.columns else None
        return None if v is None or pd.isna(v) else v

    def needs(*cols: str) -> Callable[[Callable[..., str | None]], _Check]:
        """A rule on clinical-table columns: a missing value is reported as missing."""
        def wrap(test: Callable[..., str | None]) -> _Check:
            def check(c: int) -> str | None:
                vals = [value(c, col) for col in cols]
                missing = [col for col, v in zip(cols, vals, strict=True) if v is None]
                if missing:
                    verb = "is" if len(missing) == 1 else "are"
                    return _Missing(f"{' and '.join(missing)} {verb} missing")
                return test(*vals)
            return check
        return wrap

    def absent(names: Sequence[str]) -> _Check:
        def check(c: int) -> str | None:
            gone = [n for n in names if n not in tracks_of(c)]
            return f"missing {', '.join(gone)}" if gone else None
        return check

    def any_of(groups: Sequence[tuple[str, Sequence[str]]]) -> _Check:
        def check(c: int) -> str | None:
            gone = [f"no {label} track ({' / '.join(names)})" for label, names in groups
                    if not tracks_of(c) & set(names)]
            return "; ".join(gone) or None
        return check

    dept = DEPARTMENTS[config.department]
    rules: list[tuple[str, _Check]] = [
        (f"department == {dept!r}",
         needs("department")(lambda d: None if d == dept else f"department is {d!r}")),
        (f"age >= {config.min_age_yr:g}",
         needs("age")(lambda a: None if a >= config.min_age_yr else f"age is {a:g}")),
        ("ane_type == 'General'",
         needs("ane_type")(lambda t: None if t == "General" else f"ane_type is {t!r}")),
        ("TIVA tracks present (PPF20/RFTN20 CP, CE, VOL; BIS; HR; BT)",
         absent(REQUIRED_TRACKS)),
        ("an MBP track and an RR track present",
         any_of([("MBP", SIGNALS["mbp"].tracks), ("RR", SIGNALS["rr"].tracks)])),
    ]
    if config.require_art_mbp:
        rules.append(("Solar8000/ART_MBP present (arterial line)",
                      absent(["Solar8000/ART_MBP"])))
    if config.min_anesthesia_min > 0:
        rules.append((f"anesthesia >= {config.min_anesthesia_min:g} min",
                      needs("anestart", "aneend")(
                          lambda a, b: None if (b - a) / 60.0 >= config.min_anesthesia_min
                          else f"anesthesia lasted {(b - a) / 60.0:.0f} min")))
    if config.exclude_volatile:
        def volatile(c: int) -> str | None:
            found = sorted(tracks_of(c) & set(VOLATILE_TRACKS))
            return f"has {', '.join(found)}" if found else None

        rules.append(("no volatile agent, N2O or RFTN50 track", volatile))

    funnel = [("all cases", len(ids))]
    dropped: dict[int, str] = {}
    failed: dict[int, str] = {}
    left = ids
    for name, rule in rules:
        keep = []
        for c in left:
            try:
                why = rule(c)
            except (KeyError, TypeError, ValueError) as exc:  # an odd value fails the rule
                why = f"cannot be checked ({type(exc).__name__}: {exc})"
            if why is None:
                keep.append(c)
            else:
                dropped[c] = f"{why} (rule {name})" if isinstance(why, _Missing) else f"{name}: {why}"
                failed[c] = name
        left = keep
        funnel.append((name, len(left)))
    if config.max_cases is not None and len(left) > config.max_cases:
        name = f"first {config.max_cases} cases"
        for c in left[config.max_cases:]:
            dropped[c] = f"beyond max_cases={config.max_cases} (the first {config.max_cases} " \
                         "selected case ids are kept)"
            failed[c] = name
        left = left[: config.max_cases]
        funnel.append((name, len(left)))
    return CohortResult(sorted(left), funnel, dropped, failed)
