"""The patient model's features: the ONE place both the env and the offline dataset build
the model's inputs and targets, and the state layout (indices into the 15-feature state).

Patient-model features
----------------------
A patient model maps ``X`` at step t to ``Y`` at step t+1, with pairs built inside each case
only (and only across consecutive steps):

* ``X`` (17 columns): the 15 state features of :data:`vdmadrl.signals.STATE` at t (age, sex,
  weight, height, bis, mbp, hr, bt, rr, ppf_cp, ppf_ce, rftn_cp, rftn_ce, ppf_vol, rftn_vol)
  followed by two dose columns that carry the action of step t;
* ``Y`` (9 columns): :data:`vdmadrl.signals.NEXT_STATE` at t+1.

How the action enters ``X`` is the :class:`FeatureSet`'s ``volume_input``:

* ``"dose"`` (default): the per-step volumes ``ppf_dose, rftn_dose`` (mL infused over the
  next 30 s). The authors' code feeds the per-step volume besides the cumulative volumes of the
  state; this is that variant.
* ``"cumulative"``: the cumulative volumes *after* the step, ``ppf_vol + ppf_dose`` and
  ``rftn_vol + rftn_dose`` (columns ``ppf_vol_next, rftn_vol_next``). The paper's text
  describes the inputs as cumulative volumes only; a model that sees only cumulative volumes
  can see the action only through the volume at the end of the step, which is this variant.

Both carry the same information (one is a linear function of the other and the state); trees
split on single columns, so the fitted models differ. A fitted model records its feature set
and refuses inputs built with another one (:class:`FeatureSetMismatchError`).

The agents' spaces (state encoding, action levels, offline transitions) are in
:mod:`vdmadrl.sim.spaces`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
import pandas as pd

from vdmadrl.signals import ACTIONS, DEMOGRAPHICS, NEXT_STATE, STATE

__all__ = [
    "NEXT_STATE_IN_STATE",
    "STATE_INDEX",
    "VOLUME_INPUTS",
    "VOL_IN_STATE",
    "FeatureSet",
    "FeatureSetMismatchError",
    "Pairs",
    "make_inputs",
    "make_pairs",
    "make_windows",
]

log = logging.getLogger(__name__)


VOLUME_INPUTS: tuple[str, ...] = ("dose", "cumulative")
"""Allowed values of :attr:`FeatureSet.volume_input`."""

STATE_INDEX: dict[str, int] = {name: i for i, name in enumerate(STATE)}
NEXT_STATE_IN_STATE: np.ndarray = np.array([STATE_INDEX[n] for n in NEXT_STATE], dtype=np.int64)
"""Positions of the 9 predicted signals inside the 15-feature state."""
VOL_IN_STATE: np.ndarray = np.array([STATE_INDEX["ppf_vol"], STATE_INDEX["rftn_vol"]])
N_DEMOGRAPHICS = len(DEMOGRAPHICS)


class FeatureSetMismatchError(ValueError):
    """A model, encoder or input was built with a different feature set than expected."""


@dataclass(frozen=True)
class FeatureSet:
    """Which columns a patient model reads and predicts.

    Attributes:
        volume_input: ``"dose"`` (per-step mL, default) or ``"cumulative"`` (cumulative mL
            after the step); see the module docstring.
    """

    volume_input: str = "dose"
    VERSION: ClassVar[int] = 1

    def __post_init__(self) -> None:
        if self.volume_input not in VOLUME_INPUTS:
            raise ValueError(
                f"volume_input must be one of {VOLUME_INPUTS}, got {self.volume_input!r}"
            )

    @property
    def name(self) -> str:
        """A short identifier, e.g. ``"state15+dose"``."""
        return f"state15+{self.volume_input}"

    @property
    def inputs(self) -> tuple[str, ...]:
        """Names of the ``X`` columns, in order."""
        extra = ACTIONS if self.volume_input == "dose" else ("ppf_vol_next", "rftn_vol_next")
        return (*STATE, *extra)

    @property
    def outputs(self) -> tuple[str, ...]:
        """Names of the ``Y`` columns (the 9 signals at t+1), in order."""
        return NEXT_STATE

    @property
    def n_inputs(self) -> int:
        return len(self.inputs)

    @property
    def n_outputs(self) -> int:
        return len(self.outputs)

    def to_dict(self) -> dict[str, Any]:
        return {
            "version": self.VERSION,
            "name": self.name,
            "volume_input": self.volume_input,
            "inputs": list(self.inputs),
            "outputs": list(self.outputs),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FeatureSet:
        """Rebuild from :meth:`to_dict`, checking the stored column lists still match."""
        if d.get("version") != cls.VERSION:
            raise FeatureSetMismatchError(
                f"feature-set version {d.get('version')!r} is not supported (expected "
                f"{cls.VERSION}); refit the model"
            )
        fs = cls(volume_input=d["volume_input"])
        if list(d.get("inputs", [])) != list(fs.inputs) or list(d.get("outputs", [])) != list(
            fs.outputs
        ):
            raise FeatureSetMismatchError(
                f"stored feature set {d.get('name')!r} lists inputs {d.get('inputs')} and "
                f"outputs {d.get('outputs')}, but this version of vdmadrl builds "
                f"{list(fs.inputs)} -> {list(fs.outputs)}; refit the model"
            )
        return fs

    def check(self, other: FeatureSet, *, what: str = "model") -> None:
        """Raise :class:`FeatureSetMismatchError` unless ``other`` equals this feature set."""
        if other != self:
            raise FeatureSetMismatchError(
                f"the {what} was fitted on feature set {other.name!r} "
                f"(inputs {list(other.inputs)}), but feature set {self.name!r} "
                f"(inputs {list(self.inputs)}) is required here"
            )

    @classmethod
    def coerce(cls, value: FeatureSet | str | dict[str, Any]) -> FeatureSet:
        """Accept a :class:`FeatureSet`, a ``volume_input`` string or a stored dict."""
        if isinstance(value, FeatureSet):
            return value
        if isinstance(value, str):
            return cls(volume_input=value)
        if isinstance(value, dict):
            return cls.from_dict(value)
        raise TypeError(f"cannot make a FeatureSet from {type(value).__name__}")


# ---------------------------------------------------------------------------------------------
# model inputs / pairs
# ---------------------------------------------------------------------------------------------


def _as_2d(a: np.ndarray, n_cols: int, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != n_cols:
        raise ValueError(f"{name} must have shape (N, {n_cols}), got {a.shape}")
    return a


def make_inputs(
    state_raw: np.ndarray, doses_ml: np.ndarray, feature_set: FeatureSet | str = "dose"
) -> np.ndarray:
    """Build the patient-model input ``X`` from raw states and the step's doses.

    Args:
        state_raw: (N, 15) the state of :data:`~vdmadrl.signals.STATE` in physical units.
        doses_ml: (N, 2) mL of propofol / remifentanil syringe infused over the next 30 s.
        feature_set: the :class:`FeatureSet` (or its ``volume_input``).

    Returns:
        (N, 17) float32.
    """
    fs = FeatureSet.coerce(feature_set)
    state_raw = _as_2d(state_raw, len(STATE), "state_raw")
    doses_ml = _as_2d(doses_ml, len(ACTIONS), "doses_ml")
    if len(state_raw) != len(doses_ml):
        raise ValueError(f"state_raw has {len(state_raw)} rows but doses_ml has {len(doses_ml)}")
    out = np.empty((len(state_raw), fs.n_inputs), dtype=np.float32)
    out[:, : len(STATE)] = state_raw
    if fs.volume_input == "dose":
        out[:, len(STATE):] = doses_ml
    else:
        out[:, len(STATE):] = state_raw[:, VOL_IN_STATE] + doses_ml
    return out


@dataclass(frozen=True, eq=False)
class Pairs:
    """(t, t+1) pairs from a dataset, in (caseid, step) order.

    Attributes:
        X: (N, F) float32 model inputs (:func:`make_inputs`).
        Y: (N, 9) float64 the signals of :data:`~vdmadrl.signals.NEXT_STATE` at t+1.
        state: (N, 15) raw state at t; next_state: (N, 15) raw state at t+1.
        doses_ml: (N, 2) the recorded doses of step t.
        caseid, step: (N,) int64 identify the row at t.
        segment: (N,) int64 id of the run of consecutive pairs the row belongs to (a case
            with a gap in ``step`` has several runs); sequence windows never cross runs.
        last: (N,) bool, the last pair of its run (the episode's time limit).
        feature_set: the feature set ``X`` was built with.
    """

    X: np.ndarray
    Y: np.ndarray
    state: np.ndarray
    next_state: np.ndarray
    doses_ml: np.ndarray
    caseid: np.ndarray
    step: np.ndarray
    segment: np.ndarray
    last: np.ndarray
    feature_set: FeatureSet = field(default_factory=FeatureSet)

    def __len__(self) -> int:
        return len(self.X)

    def subset(self, mask: np.ndarray) -> Pairs:
        """The pairs where boolean ``mask`` (N,) is true."""
        return Pairs(
            X=self.X[mask], Y=self.Y[mask], state=self.state[mask],
            next_state=self.next_state[mask], doses_ml=self.doses_ml[mask],
            caseid=self.caseid[mask], step=self.step[mask], segment=self.segment[mask],
            last=self.last[mask], feature_set=self.feature_set,
        )


def _select_split(df: pd.DataFrame, split: str | None) -> pd.DataFrame:
    if split is None:
        return df
    if split not in ("train", "test"):
        raise ValueError(f"split must be 'train', 'test' or None, got {split!r}")
    if "split" not in df.columns:
        raise ValueError("the frame has no 'split' column; pass split=None")
    out = df[df["split"] == split]
    if out.empty:
        raise ValueError(f"the dataset has no rows in split {split!r}")
    return out


def _check_columns(df: pd.DataFrame, cols: tuple[str, ...]) -> None:
    missing = [c for c in cols if c not in df.columns]
    if missing:
        raise ValueError(f"dataset is missing columns {missing}")


def make_pairs(
    df: pd.DataFrame, feature_set: FeatureSet | str = "dose", *, split: str | None = None
) -> Pairs:
    """Build (t, t+1) pairs within each case, from consecutive steps only.

    Pairs with a missing value in ``X`` or ``Y`` are dropped (the count is logged); a drop, like
    a gap in ``step``, starts a new run (:attr:`Pairs.segment`).

    Args:
        df: a frame in the :mod:`vdmadrl.data.dataset` schema.
        feature_set: the :class:`FeatureSet` for ``X``.
        split: ``"train"``/``"test"`` to use one split, ``None`` for all rows.
    """
    fs = FeatureSet.coerce(feature_set)
    _check_columns(df, ("caseid", "step", *STATE, *ACTIONS))
    df = _select_split(df, split).sort_values(["caseid", "step"], kind="stable")
    caseid = df["caseid"].to_numpy(np.int64)
    step = df["step"].to_numpy(np.int64)
    state = df.loc[:, list(STATE)].to_numpy(np.float64)
    doses = df.loc[:, list(ACTIONS)].to_numpy(np.float64)
    if len(df) < 2:
        raise ValueError("need at least 2 rows to build pairs")
    ok = (caseid[1:] == caseid[:-1]) & (step[1:] == step[:-1] + 1)
    i = np.nonzero(ok)[0]
    X = make_inputs(state[i], doses[i], fs)
    nxt = state[i + 1]
    Y = nxt[:, NEXT_STATE_IN_STATE]
    finite = np.isfinite(X).all(axis=1) & np.isfinite(Y).all(axis=1)
    if not finite.all():
        log.info("make_pairs: dropped %d of %d pairs with missing values", (~finite).sum(), len(i))
    i, X, Y, nxt = i[finite], X[finite], Y[finite], nxt[finite]
    if len(i) == 0:
        raise ValueError("the dataset yields no complete (t, t+1) pairs")
    # a new run starts where the previous pair is not the row just before
    new_run = np.ones(len(i), dtype=bool)
    new_run[1:] = (i[1:] != i[:-1] + 1) | (caseid[i[1:]] != caseid[i[:-1]])
    segment = np.cumsum(new_run) - 1
    last = np.ones(len(i), dtype=bool)
    last[:-1] = new_run[1:]
    return Pairs(
        X=X, Y=Y, state=state[i], next_state=nxt, doses_ml=doses[i], caseid=caseid[i],
        step=step[i], segment=segment.astype(np.int64), last=last, feature_set=fs,
    )


def make_windows(X: np.ndarray, segment: np.ndarray, window: int) -> np.ndarray:
    """Stack each row with the ``window - 1`` rows before it in the same run.

    Rows before the start of a run are filled with the run's first row (a patient that was in
    its initial state before the record began).

    Args:
        X: (N, F) rows in time order within each run.
        segment: (N,) run id per row (:attr:`Pairs.segment`); runs are contiguous.
        window: W >= 1.

    Returns:
        (N, W, F), the current row last.
    """
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    X = np.asarray(X)
    segment = np.asarray(segment)
    n = len(X)
    if segment.shape != (n,):
        raise ValueError(f"segment must have shape ({n},), got {segment.shape}")
    starts = np.ones(n, dtype=bool)
    starts[1:] = segment[1:] != segment[:-1]
    first = np.maximum.accumulate(np.where(starts, np.arange(n), 0))
    lags = np.arange(window - 1, -1, -1)
    idx = np.maximum(np.arange(n)[:, None] - lags[None, :], first[:, None])
    return X[idx]
