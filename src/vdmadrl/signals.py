"""The canonical signal table: one row per signal the project uses.

Every other module names signals by their canonical lowercase name (``bis``, ``mbp``, ...)
and asks this module for the VitalDB track, the unit and the valid range. Units are fixed
at the I/O boundary; nothing downstream converts.

Sources (``docs/references.md`` §V1): track names and units from the VitalDB open-dataset
overview and ``vitaldb.TRACK_INFO`` (vitaldb 1.7.2). Valid ranges are physiological plausibility
limits used to turn artefacts into NaN (they are not alarm limits):

* BIS is defined on 0-100; 0 means "no signal" on the BIS Vista and is treated as missing.
* MBP 20-200 mmHg: below 20 is a flush/zeroing artefact of the arterial line, above 200 a
  flush spike.
* HR 20-220 /min, BT 25-42 degC (an unplaced probe reads room temperature), RR 0-60 /min
  (0 is a valid ventilator reading only before intubation; it is kept).
* Orchestra CP/CE are the pump's model predictions, limited by its display (propofol
  <= 20 ug/mL, remifentanil <= 50 ng/mL); VOL is cumulative mL of one syringe (<= 60 mL).
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    "ACTIONS",
    "DEMOGRAPHICS",
    "NEXT_STATE",
    "PHYSIO",
    "PUMP_MAX_ML_PER_STEP",
    "SIGNALS",
    "STATE",
    "STEP_S",
    "SYRINGE_CONC",
    "TRACK_SIGNALS",
    "TRACK_UNITS",
    "Signal",
    "signal",
    "track_candidates",
]


@dataclass(frozen=True)
class Signal:
    """One canonical signal.

    Attributes:
        name: canonical lowercase name.
        tracks: VitalDB ``Device/TRACK`` names, the primary first, then fallbacks in order
            of preference. Empty for clinical-table covariates.
        unit: the unit of the stored values, in this project's spelling (ug/mL, degC; the
            string a VitalDB file carries is :data:`TRACK_UNITS`).
        lo, hi: valid physiological range (inclusive); values outside become NaN.
        interval_s: nominal native sampling interval of the primary track (``None`` for
            sparse or per-case values).
        zero_is_missing: the device writes 0 when it has no signal (BIS).
        description: a short human description.
    """

    name: str
    tracks: tuple[str, ...]
    unit: str
    lo: float
    hi: float
    interval_s: float | None
    zero_is_missing: bool = False
    description: str = ""

    @property
    def track(self) -> str:
        """The primary VitalDB track name."""
        if not self.tracks:
            raise ValueError(f"signal {self.name!r} comes from the clinical table, not a track")
        return self.tracks[0]


_TABLE: tuple[Signal, ...] = (
    # --- clinical-table covariates (per case) ---
    Signal("age", (), "yr", 18.0, 110.0, None, description="age at surgery"),
    Signal("sex", (), "1=M, 0=F", 0.0, 1.0, None, description="sex, male = 1"),
    Signal("weight", (), "kg", 25.0, 250.0, None, description="body weight"),
    Signal("height", (), "cm", 120.0, 220.0, None, description="body height"),
    # --- monitored signals ---
    Signal("bis", ("BIS/BIS",), "0-100", 1.0, 100.0, 1.0, zero_is_missing=True,
           description="bispectral index"),
    Signal("mbp", ("Solar8000/ART_MBP", "Solar8000/NIBP_MBP"), "mmHg", 20.0, 200.0, 2.0,
           description="mean arterial blood pressure (invasive, else cuff)"),
    Signal("hr", ("Solar8000/HR",), "/min", 20.0, 220.0, 2.0, description="heart rate"),
    Signal("bt", ("Solar8000/BT",), "degC", 25.0, 42.0, 2.0, description="body temperature"),
    Signal("rr", ("Solar8000/RR_CO2", "Solar8000/VENT_RR", "Primus/RR_CO2"), "/min", 0.0,
           60.0, 2.0, description="respiratory rate (capnography, else ventilator)"),
    # --- Orchestra TCI pump (model predictions and infused volume) ---
    Signal("ppf_cp", ("Orchestra/PPF20_CP",), "ug/mL", 0.0, 20.0, 1.0,
           description="propofol plasma concentration (pump model)"),
    Signal("ppf_ce", ("Orchestra/PPF20_CE",), "ug/mL", 0.0, 20.0, 1.0,
           description="propofol effect-site concentration (pump model)"),
    Signal("rftn_cp", ("Orchestra/RFTN20_CP",), "ng/mL", 0.0, 50.0, 1.0,
           description="remifentanil plasma concentration (pump model)"),
    Signal("rftn_ce", ("Orchestra/RFTN20_CE",), "ng/mL", 0.0, 50.0, 1.0,
           description="remifentanil effect-site concentration (pump model)"),
    Signal("ppf_vol", ("Orchestra/PPF20_VOL",), "mL", 0.0, 60.0, 1.0,
           description="propofol 20 mg/mL infused volume of the current syringe"),
    Signal("rftn_vol", ("Orchestra/RFTN20_VOL",), "mL", 0.0, 60.0, 1.0,
           description="remifentanil 20 ug/mL infused volume of the current syringe"),
)

SIGNALS: dict[str, Signal] = {s.name: s for s in _TABLE}

DEMOGRAPHICS: tuple[str, ...] = ("age", "sex", "weight", "height")
"""Per-case covariates from the clinical table."""

PHYSIO: tuple[str, ...] = ("bis", "mbp", "hr", "bt", "rr")
"""Monitored vital signs."""

NEXT_STATE: tuple[str, ...] = (*PHYSIO, "ppf_cp", "ppf_ce", "rftn_cp", "rftn_ce")
"""The 9 signals a patient model predicts at t+1."""

STATE: tuple[str, ...] = (*DEMOGRAPHICS, *NEXT_STATE, "ppf_vol", "rftn_vol")
"""The 15-feature state of the Markov game, in order. Volumes are the
unwrapped cumulative mL since the start of the case."""

ACTIONS: tuple[str, ...] = ("ppf_dose", "rftn_dose")
"""Per-step actions: mL of each syringe infused over the next 30 s."""

TRACK_SIGNALS: tuple[str, ...] = tuple(s.name for s in _TABLE if s.tracks)
"""Signals that come from VitalDB tracks (all but the demographics)."""

SYRINGE_CONC: dict[str, float] = {"ppf": 20.0, "rftn": 20.0}
"""Syringe concentrations: propofol 20 mg/mL, remifentanil 20 ug/mL (PPF20 / RFTN20)."""

STEP_S: float = 30.0
"""The control interval and the dataset's resampling step, s (the paper's 30 s)."""

PUMP_MAX_ML_PER_STEP: float = 1200.0 * STEP_S / 3600.0
"""The Orchestra syringe pump's maximum rate, 1200 mL/h, over one step: 10 mL. Recorded
steps above it are artefacts; no action level exceeds it."""

TRACK_UNITS: dict[str, str] = {
    "BIS/BIS": "", "BIS/SQI": "%",
    "Solar8000/HR": "/min", "Solar8000/BT": "C", "Solar8000/RR_CO2": "/min",
    "Solar8000/VENT_RR": "/min", "Primus/RR_CO2": "/min",
    "Solar8000/ART_MBP": "mmHg", "Solar8000/NIBP_MBP": "mmHg",
    **{f"Orchestra/PPF20_{k}": u for k, u in
       (("CP", "mcg/mL"), ("CE", "mcg/mL"), ("CT", "mcg/mL"), ("RATE", "mL/h"), ("VOL", "mL"))},
    **{f"Orchestra/RFTN20_{k}": u for k, u in
       (("CP", "ng/mL"), ("CE", "ng/mL"), ("CT", "ng/mL"), ("RATE", "mL/h"), ("VOL", "mL"))},
}
"""The unit string of each VitalDB track, as VitalDB writes it (the synthetic cohort's and
the test fixtures' ``.vital`` files take it from here): ``vitaldb.TRACK_INFO`` (``C`` for
BT, none for BIS), and for CP/CE/CT, which it leaves blank, VitalDB's web overview (propofol
``mcg/mL``, remifentanil ``ng/mL``). :attr:`Signal.unit` names the same units in this
project's spelling (ug/mL, degC)."""


def signal(name: str) -> Signal:
    """Return the :class:`Signal` called ``name``, with a clear error for unknown names."""
    try:
        return SIGNALS[name]
    except KeyError:
        raise KeyError(f"unknown signal {name!r}; known: {', '.join(SIGNALS)}") from None


def track_candidates(name: str) -> tuple[str, ...]:
    """The VitalDB track names for signal ``name``, primary first."""
    return signal(name).tracks
