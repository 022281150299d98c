"""From raw VitalDB records to one synchronized 30-s trajectory per case (VD-MADRL §III-B).

Pure functions: arrays or records in, arrays or frames out; no I/O. :func:`process_case`
chains them for one case and returns a :class:`CaseOutcome` that says either "kept (n
steps)" or the stage and the reason the case was dropped, so every input case is accounted
for.

Per track, before anything else (:func:`clean_records`): non-finite values are removed,
records are sorted by time (a backward timestamp is moved into place) and of several records
with one timestamp the last one in the file is kept, as VitalDB's own pipelines do.

**Resampling to 30 s** (grid ``t_k = t_0 + 30 k``; the state at step ``k`` is what the monitor
showed at ``t_k``):

* 1-s tracks (``BIS/BIS`` and the Orchestra CP, CE, VOL tracks) are downsampled directly: the
  value at ``t_k`` is the **last** record in ``(t_k - 30 s, t_k]`` (:func:`sample_last`). The
  last value is the one the clinician saw at the decision time and keeps CP/CE/VOL causal
  (a mean would mix in the half-minute before); for VOL it makes ``vol[k+1] - vol[k]``
  exactly the volume infused over the step.
* 2-s tracks (Solar8000 HR, BT, RR_CO2, ART_MBP; also Primus' 7-s RR) go through the paper's
  15-s intermediate step (:func:`resample_via_intermediate`): the **median** of the records
  in each 15-s bin ``(t - 15, t]`` (about seven records; the median rejects single-sample
  artefacts such as arterial-line flushes and absorbs jitter and repeated timestamps), then
  the 30-s value is the **last** 15-s bin, the one ending at ``t_k`` (or, when that bin is
  empty, the one before), to stay aligned with the 1-s tracks' instant.
* Sparse tracks (``Solar8000/NIBP_MBP``, one value per cuff cycle) are forward-filled
  (:func:`forward_fill`): the last measurement at or before ``t_k``, if it is at most
  ``sparse_ffill_s`` old.

**Syringe resets**: the cumulative VOL tracks drop to 0 at a syringe change;
:func:`unwrap_volume` unwraps them on the raw records before resampling, so cumulative volume
and the per-step volume count every syringe.

**Alignment** (the paper's Steps 1-5, :func:`align_case`):

1. Per indicator, the leading rows with values <= 0 before the first positive value are
   dropped, but the first zero row is kept: it marks when the device started reporting. For
   signals where 0 is a physical value (drug CP/CE/VOL before the infusion starts, RR before
   ventilation) the signal then reads 0 until it rises, so that zero run is kept as data.
   Where 0 means "no signal" (BIS) every leading zero goes: BIS starts at its first valid
   reading.
2. The valid start ``t_0`` is BIS's earliest time. A case is kept only if every other feature
   starts at or before ``t_0`` within a ``start_tolerance_s`` (30 s) tolerance; all features
   are truncated to start at ``t_0`` (a feature that starts up to the tolerance after ``t_0``
   is back-filled for those first seconds).
3. All features are truncated to the shortest feature's length.
4. The features are merged column-wise on the grid.
5. A case is kept if all its features start before ``max_start_s`` (300 s) and its length is
   ``min_steps`` .. ``max_steps`` (120-1000) steps. The paper calls this "1 to 9 hours";
   note that 120 steps of 30 s is 1 h but 1000 steps is 8.3 h, so both bounds are config.

**Invalid values** (:func:`mark_invalid`, :func:`fill_gaps`): BIS 0 (no signal) and values
outside the valid ranges of :mod:`vdmadrl.signals` become missing; gaps up to
``max_gap_s`` are linearly interpolated (at the edges, the nearest value is carried); a case
with a longer gap in any signal is dropped with the signal and the gap's time as the reason.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import numpy as np
import pandas as pd

from vdmadrl.data.vitaldb import CaseRecords
from vdmadrl.signals import (
    DEMOGRAPHICS,
    PUMP_MAX_ML_PER_STEP,
    SIGNALS,
    STATE,
    STEP_S,
    TRACK_SIGNALS,
)

__all__ = [
    "CaseOutcome",
    "PreprocessConfig",
    "align_case",
    "clean_records",
    "drop_leading_nonpositive",
    "fill_gaps",
    "forward_fill",
    "mark_invalid",
    "parse_demographics",
    "process_case",
    "resample_via_intermediate",
    "sample_last",
    "unwrap_volume",
]

VOLUME_SIGNALS = ("ppf_vol", "rftn_vol")


@dataclass(frozen=True)
class PreprocessConfig:
    """Settings of the preprocessing (defaults reproduce the paper's §III-B).

    Attributes:
        step_s: the decision interval (30 s).
        intermediate_s: the intermediate grid of the 2-s tracks (15 s).
        start_tolerance_s: Step 2's tolerance on feature start times relative to BIS.
        max_start_s: Step 5: every feature must start before this time from casestart.
        min_steps, max_steps: Step 5: allowed case length in steps (inclusive).
        max_gap_s: longest gap that is interpolated; a longer gap drops the case.
        sparse_ffill_s: how long a cuff (NIBP) value is carried forward.
        reset_drop_ml: a VOL step down by more than this is a syringe change.
        max_dose_ml: physical maximum per step (1200 mL/h for 30 s = 10 mL); larger
            per-step volumes are artefacts and are clipped, with a warning.
    """

    step_s: float = STEP_S
    intermediate_s: float = 15.0
    start_tolerance_s: float = 30.0
    max_start_s: float = 300.0
    min_steps: int = 120
    max_steps: int = 1000
    max_gap_s: float = 120.0
    sparse_ffill_s: float = 600.0
    reset_drop_ml: float = 1.0
    max_dose_ml: float = PUMP_MAX_ML_PER_STEP

    def __post_init__(self) -> None:
        for name in ("step_s", "intermediate_s", "max_start_s", "max_gap_s", "sparse_ffill_s",
                     "reset_drop_ml", "max_dose_ml"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be > 0, got {value!r}")
        if not (math.isfinite(self.start_tolerance_s) and self.start_tolerance_s >= 0):
            raise ValueError(f"start_tolerance_s must be >= 0, got {self.start_tolerance_s!r}")
        if self.step_s % self.intermediate_s:
            raise ValueError(f"step_s ({self.step_s:g}) must be a multiple of intermediate_s "
                             f"({self.intermediate_s:g})")
        if self.min_steps < 1:
            raise ValueError(f"min_steps must be >= 1, got {self.min_steps!r}")
        if self.max_steps < self.min_steps:
            raise ValueError(f"max_steps must be >= min_steps ({self.min_steps}), got {self.max_steps!r}")


@dataclass
class CaseOutcome:
    """What happened to one input case.

    Attributes:
        caseid: the case.
        kept: whether the case is in the dataset.
        stage: where it was dropped ("cohort", "read", "demographics", "tracks", "values",
            "align", "filter", "gaps"), or "kept".
        reason: a human sentence naming the track/signal and the numbers involved.
        n_steps: steps in the dataset (0 if dropped).
        warnings: things that were repaired (duplicate timestamps, clipped artefacts, ...).
        tracks: signal -> the VitalDB track used.
        frame: the case's rows (only when kept; not serialized).
    """

    caseid: int
    kept: bool
    stage: str
    reason: str = ""
    n_steps: int = 0
    warnings: list[str] = field(default_factory=list)
    tracks: dict[str, str] = field(default_factory=dict)
    frame: pd.DataFrame | None = None

    def summary(self) -> str:
        return f"kept ({self.n_steps} steps)" if self.kept else f"dropped at {self.stage}: {self.reason}"

    def to_dict(self) -> dict:
        """JSON-ready fields (everything but ``frame``)."""
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "frame"}


class _Drop(Exception):
    def __init__(self, stage: str, reason: str, signal: str | None = None) -> None:
        super().__init__(reason)
        self.stage = stage
        self.reason = reason
        self.signal = signal  # the signal whose start or end decided it, if one did


# --------------------------------------------------------------------------- records


def clean_records(t: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    """Drop non-finite records, sort by time, keep the last record per timestamp.

    Returns ``(t, v, counts)`` with ``counts`` of ``nonfinite``, ``backward`` (records that
    were earlier than the one before them in the file) and ``duplicate`` timestamps.
    """
    t = np.asarray(t, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    if t.shape != v.shape or t.ndim != 1:
        raise ValueError(f"t and v must be 1-D arrays of one length, got {t.shape} and {v.shape}")
    ok = np.isfinite(t) & np.isfinite(v)
    counts = {"nonfinite": int((~ok).sum())}
    t, v = t[ok], v[ok]
    counts["backward"] = int((np.diff(t) < 0).sum())
    if counts["backward"]:
        order = np.argsort(t, kind="stable")
        t, v = t[order], v[order]
    last = np.ones(len(t), dtype=bool)
    if len(t) > 1:
        last[:-1] = t[1:] != t[:-1]
    counts["duplicate"] = int((~last).sum())
    return t[last], v[last], counts


def drop_leading_nonpositive(t: np.ndarray, v: np.ndarray, *, zero_is_value: bool) -> tuple[np.ndarray, np.ndarray]:
    """Step 1: drop the leading rows with ``v <= 0`` before the first positive value.

    With ``zero_is_value`` the first zero row before the first positive value is kept, and
    the zeros after it with it (the signal reads 0 until it rises); negative leading rows
    are dropped. Without it (BIS: 0 = no signal) the track starts at its first positive
    value. A track with no positive value becomes empty.
    """
    pos = np.flatnonzero(v > 0)
    if len(pos) == 0:
        return t[:0], v[:0]
    first = int(pos[0])
    if zero_is_value:
        zeros = np.flatnonzero(v[:first] == 0)
        if len(zeros):
            first = int(zeros[0])
            keep = np.r_[v[first:int(pos[0])] >= 0, np.ones(len(v) - int(pos[0]), dtype=bool)]
            return t[first:][keep], v[first:][keep]
    return t[first:], v[first:]


def unwrap_volume(v: np.ndarray, *, reset_drop_ml: float = 1.0) -> tuple[np.ndarray, int]:
    """Unwrap a cumulative syringe volume (mL) across syringe changes.

    A drop of more than ``reset_drop_ml`` between consecutive records is a syringe change:
    the old syringe's last volume is added to every later record (so the new syringe's
    counting from 0 continues the total). Smaller steps down are read-out jitter and are
    removed by a running maximum. Returns ``(unwrapped, n_resets)``; the result is
    non-decreasing.
    """
    v = np.asarray(v, dtype=np.float64)
    if len(v) == 0:
        return v.copy(), 0
    d = np.diff(v)
    resets = np.flatnonzero(d < -reset_drop_ml) + 1
    offset = np.zeros_like(v)
    if len(resets):
        add = np.zeros_like(v)
        add[resets] = v[resets - 1]
        offset = np.cumsum(add)
    return np.maximum.accumulate(v + offset), len(resets)


def mark_invalid(name: str, v: np.ndarray) -> np.ndarray:
    """Boolean mask of valid values of signal ``name`` (BIS 0 and out-of-range are invalid)."""
    sig = SIGNALS[name]
    ok = (v >= sig.lo) & (v <= sig.hi)
    if sig.zero_is_missing:
        ok &= v != 0
    return ok


# --------------------------------------------------------------------------- resampling


def sample_last(t: np.ndarray, v: np.ndarray, grid: np.ndarray, window_s: float) -> np.ndarray:
    """The last record in ``(g - window_s, g]`` for every grid time ``g``; NaN if none.

    ``t`` must be sorted (see :func:`clean_records`).
    """
    out = np.full(len(grid), np.nan)
    if len(t) == 0:
        return out
    idx = np.searchsorted(t, grid, side="right") - 1
    ok = idx >= 0
    ok[ok] = t[idx[ok]] > grid[ok] - window_s
    out[ok] = v[idx[ok]]
    return out


def forward_fill(t: np.ndarray, v: np.ndarray, grid: np.ndarray, limit_s: float) -> np.ndarray:
    """The last record at or before each grid time, if at most ``limit_s`` old; else NaN."""
    return sample_last(t, v, grid, window_s=limit_s + 1e-9)


def _bin_median(t: np.ndarray, v: np.ndarray, origin: float, width: float) -> tuple[np.ndarray, np.ndarray]:
    """Median of the records in each bin ``(origin + (j-1) w, origin + j w]``.

    Returns ``(bin index j, median)`` for the non-empty bins.
    """
    j = np.ceil((t - origin) / width - 1e-9).astype(np.int64)
    order = np.lexsort((v, j))
    js, vs = j[order], v[order]
    starts = np.flatnonzero(np.r_[True, js[1:] != js[:-1]])
    ends = np.r_[starts[1:], len(js)]
    n = ends - starts
    lo = starts + (n - 1) // 2
    hi = starts + n // 2
    return js[starts], 0.5 * (vs[lo] + vs[hi])


def resample_via_intermediate(t: np.ndarray, v: np.ndarray, grid: np.ndarray, *, step_s: float = STEP_S,
                              intermediate_s: float = 15.0) -> np.ndarray:
    """2-s tracks: 15-s bin medians, then the last 15-s bin ending at each 30-s grid point.

    ``grid`` must be evenly spaced by ``step_s`` (a multiple of ``intermediate_s``). When the
    bin ending at ``t_k`` is empty, the bins before it within the same 30 s are tried.
    """
    out = np.full(len(grid), np.nan)
    if len(t) == 0 or len(grid) == 0:
        return out
    origin = float(grid[0])
    bins, med = _bin_median(t, v, origin, intermediate_s)
    ratio = round(step_s / intermediate_s)
    for back in range(ratio):  # the bin ending at t_k first, then earlier ones
        want = np.arange(len(grid), dtype=np.int64) * ratio - back
        pos = np.searchsorted(bins, want)
        pos = np.minimum(pos, len(bins) - 1)
        hit = (bins[pos] == want) & np.isnan(out)
        out[hit] = med[pos[hit]]
    return out


def fill_gaps(x: np.ndarray, max_gap_steps: int) -> tuple[np.ndarray, int, int]:
    """Interpolate NaN runs of at most ``max_gap_steps``; carry the nearest value at the edges.

    Returns ``(filled, longest_run_left, start_index_of_that_run)``; runs longer than the
    limit are left NaN and reported (``longest_run_left`` 0 when none is left).
    """
    x = np.asarray(x, dtype=np.float64).copy()
    nan = np.isnan(x)
    if not nan.any():
        return x, 0, -1
    if nan.all():
        return x, len(x), 0
    edges = np.flatnonzero(np.diff(np.r_[0, nan.astype(np.int8), 0]))
    starts, ends = edges[::2], edges[1::2]
    valid = np.flatnonzero(~nan)
    worst, worst_at = 0, -1
    fill = np.zeros(len(x), dtype=bool)
    for s, e in zip(starts, ends, strict=True):
        if e - s <= max_gap_steps:
            fill[s:e] = True
        elif e - s > worst:
            worst, worst_at = int(e - s), int(s)
    if fill.any():
        idx = np.flatnonzero(fill)
        x[idx] = np.interp(idx, valid, x[valid])  # np.interp holds the edge values
    return x, worst, worst_at


# --------------------------------------------------------------------------- a case


def parse_demographics(row: pd.Series | dict | None) -> dict[str, float]:
    """age (yr), sex (1 = M, 0 = F), weight (kg), height (cm) from a clinical-table row.

    Raises ``ValueError`` naming the missing or implausible item.
    """
    if row is None:
        raise ValueError("no row in the clinical table")
    out: dict[str, float] = {}
    sex = row.get("sex")
    if sex is None or (not isinstance(sex, str) and pd.isna(sex)) or not str(sex).strip():
        raise ValueError("sex is missing")
    if isinstance(sex, str) and sex.strip().upper() in ("M", "F"):
        out["sex"] = 1.0 if sex.strip().upper() == "M" else 0.0
    else:
        raise ValueError(f"sex is {sex!r}, expected 'M' or 'F'")
    for name in ("age", "weight", "height"):
        val = row.get(name)
        try:
            val = float(val)
        except (TypeError, ValueError):
            val = math.nan
        sig = SIGNALS[name]
        if not math.isfinite(val):
            raise ValueError(f"{name} is missing")
        if not sig.lo <= val <= sig.hi:
            raise ValueError(f"{name} = {val:g} {sig.unit} is outside {sig.lo:g}-{sig.hi:g}")
        out[name] = val
    return {k: out[k] for k in DEMOGRAPHICS}


def _choose_track(name: str, records: CaseRecords) -> str | None:
    """The first of the signal's candidate tracks that has at least one valid record."""
    for trk in SIGNALS[name].tracks:
        if trk in records.tracks:
            _t, v = records.tracks[trk]
            if len(v) and mark_invalid(name, np.asarray(v, dtype=np.float64)).any():
                return trk
    for trk in SIGNALS[name].tracks:  # present but never valid: report that track
        if trk in records.tracks:
            return trk
    return None


def _method(track: str) -> str:
    if track.endswith("NIBP_MBP"):
        return "sparse"
    if track.startswith(("Solar8000/", "Primus/")):
        return "intermediate"
    return "direct"


def align_case(starts: dict[str, float], ends: dict[str, float], config: PreprocessConfig) -> tuple[float, int]:
    """Steps 2, 3 and 5 on the per-feature start/end times (s from casestart).

    Returns ``(t0, n_steps)``; raises ``_Drop`` with the reason when the case fails.
    """
    t0 = starts["bis"]
    late = {k: s - t0 for k, s in starts.items() if s > t0 + config.start_tolerance_s}
    if late:
        k = max(late, key=late.get)
        raise _Drop("align", f"{k} starts {late[k]:.0f} s after BIS (tolerance "
                             f"{config.start_tolerance_s:g} s)", k)
    first_late = {k: s for k, s in starts.items() if s >= config.max_start_s}
    if first_late:
        k = max(first_late, key=first_late.get)
        raise _Drop("filter", f"{k} starts at {first_late[k]:.0f} s, not before "
                              f"{config.max_start_s:g} s", k)
    end = min(ends.values())
    shortest = min(ends, key=ends.get)
    n = math.floor((end - t0) / config.step_s + 1e-9) + 1 if end >= t0 else 0
    if n < config.min_steps:
        raise _Drop("filter", f"too short: {n} steps (< {config.min_steps}; {shortest} ends at "
                              f"{end:.0f} s)", shortest)
    if n > config.max_steps:
        raise _Drop("filter", f"too long: {n} steps (> {config.max_steps})")
    return t0, n


def process_case(records: CaseRecords, demographics: dict[str, float], *, department: str,
                 config: PreprocessConfig | None = None) -> CaseOutcome:
    """Resample, align and filter one case (this module's docstring has the rules).

    Args:
        records: the case's raw tracks (:class:`vdmadrl.data.vitaldb.CaseRecords`).
        demographics: from :func:`parse_demographics`.
        department: "general" or "thoracic" (stored in the rows).
        config: the settings.

    Returns:
        A :class:`CaseOutcome`; when kept, ``frame`` holds the rows of the dataset schema
        (without ``split``).
    """
    cfg = config or PreprocessConfig()
    out = CaseOutcome(records.caseid, False, "")
    try:
        frame = _process(records, demographics, department, cfg, out)
    except _Drop as d:
        out.stage, out.reason = d.stage, d.reason
        return out
    out.kept, out.stage, out.n_steps, out.frame = True, "kept", len(frame), frame
    return out


def _why_none(v: np.ndarray, n_inf: int) -> str:
    """Why a track's values ``v`` (its finite ones, or all of them) leave no valid record:
    ``"all 12 values are +-inf"``, ``"all 40 values negative"``, ``"all 40 values zero"``..."""
    n = len(v)
    if n == 0:
        return "the track has no record"
    finite = v[np.isfinite(v)]
    if len(finite) == 0:
        if n_inf == n:
            return f"all {n} values are +-inf"
        return f"all {n} values are missing (NaN)" if not n_inf else \
            f"all {n} values are +-inf ({n_inf}) or missing (NaN)"
    neg, zero = int((finite < 0).sum()), int((finite == 0).sum())
    inf = f"; {n_inf} more +-inf" if n_inf else ""
    if neg == len(finite):
        return f"all {len(finite)} values negative{inf}"
    if zero == len(finite):
        return f"all {len(finite)} values zero{inf}"
    if neg + zero == len(finite):
        return f"all {len(finite)} values zero ({zero}) or negative ({neg}){inf}"
    return f"no value in the valid range{inf}"


def _process(records: CaseRecords, demo: dict[str, float], department: str,
             cfg: PreprocessConfig, out: CaseOutcome) -> pd.DataFrame:
    cid = records.caseid
    series: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    starts: dict[str, float] = {}
    ends: dict[str, float] = {}
    invalid: dict[str, str] = {}  # signal -> note, where invalid values moved its start or end
    for name in TRACK_SIGNALS:
        trk = _choose_track(name, records)
        if trk is None:
            raise _Drop("tracks", f"no {' / '.join(SIGNALS[name].tracks)} track in the file")
        out.tracks[name] = trk
        raw = np.asarray(records.tracks[trk][1], dtype=np.float64)
        n_inf = int(np.isinf(raw).sum())  # +-inf: out of every range (NaN: a missing sample)
        t, v, counts = clean_records(*records.tracks[trk])
        sig = SIGNALS[name]
        if len(v) == 0:
            raise _Drop("values", f"{trk}: no valid record ({_why_none(raw, n_inf)})")
        if n_inf:
            out.warnings.append(f"{trk}: {n_inf} of {len(raw)} values infinite (+-inf) set to "
                                "missing")
        if counts["backward"] or counts["duplicate"]:
            out.warnings.append(f"{trk}: {counts['backward']} backward and {counts['duplicate']} "
                                f"duplicate timestamps repaired")
        finite = v
        t, v = drop_leading_nonpositive(t, v, zero_is_value=not sig.zero_is_missing)
        ok = mark_invalid(name, v)
        bad = int((~ok).sum()) - (int((v == 0).sum()) if sig.zero_is_missing else 0)
        if len(v) and not ok.any():
            unit = records.units.get(trk, "")
            stored = f"; the file's unit is {unit!r}" if unit else ""
            raise _Drop("values", f"{trk}: all {len(v)} values outside {sig.lo:g}-{sig.hi:g} "
                                  f"{sig.unit} (wrong unit?{stored})")
        if bad > 0:
            note = (f"{trk}: {bad} of {len(v)} values outside {sig.lo:g}-{sig.hi:g} {sig.unit} "
                    f"set to missing")
            out.warnings.append(note)
            t_ok = t[ok]
            if t_ok[0] > t[0] + cfg.step_s or t_ok[-1] < t[-1] - cfg.step_s:
                invalid[name] = f"; {note} (wrong unit?)"
        if name in VOLUME_SIGNALS:
            v_ok, t_ok = v[ok], t[ok]
            v_ok, n_resets = unwrap_volume(v_ok, reset_drop_ml=cfg.reset_drop_ml)
            if n_resets:
                out.warnings.append(f"{trk}: {n_resets} syringe change(s) unwrapped")
            t, v = t_ok, v_ok
        else:
            t, v = t[ok], v[ok]
        if len(t) == 0:
            raise _Drop("values", f"{trk}: no valid record ({_why_none(finite, n_inf)})")
        series[name] = (t, v)
        starts[name] = float(t[0])
        ends[name] = float(t[-1])

    try:
        t0, n = align_case(starts, ends, cfg)
    except _Drop as d:  # name the real cause when invalid values cut the deciding signal
        d.reason += invalid.get(d.signal or "", "")
        raise
    grid = t0 + cfg.step_s * np.arange(n + 1)  # one extra point for the last step's dose
    max_gap = int(cfg.max_gap_s // cfg.step_s)
    lead = math.ceil(cfg.start_tolerance_s / cfg.step_s)
    cols: dict[str, np.ndarray] = {}
    for name, (t, v) in series.items():
        trk = out.tracks[name]
        method = _method(trk)
        if method == "direct":
            x = sample_last(t, v, grid, cfg.step_s)
        elif method == "intermediate":
            x = resample_via_intermediate(t, v, grid, step_s=cfg.step_s, intermediate_s=cfg.intermediate_s)
        else:
            x = forward_fill(t, v, grid, cfg.sparse_ffill_s)
        extra = x[n]
        x = x[:n]
        # Step 2's tolerance: a feature that starts just after t0 is back-filled.
        if np.isnan(x[0]) and starts[name] <= t0 + cfg.start_tolerance_s:
            first = np.flatnonzero(~np.isnan(x[: lead + 1]))
            if len(first):
                x[: first[0]] = x[first[0]]
        x, worst, at = fill_gaps(x, max_gap)
        if worst:
            raise _Drop("gaps", f"{trk}: gap of {worst * cfg.step_s / 60:.1f} min at "
                                f"t = {grid[at]:.0f} s (longest allowed {cfg.max_gap_s / 60:g} min)")
        if name in VOLUME_SIGNALS:
            cols[name + "_next"] = np.r_[x[1:], extra if np.isfinite(extra) else x[-1]]
        cols[name] = x

    frame = pd.DataFrame({
        "caseid": np.full(n, cid, dtype=np.int64),
        "step": np.arange(n, dtype=np.int64),
        "t_s": grid[:n],
        "department": department,
    })
    for k in DEMOGRAPHICS:
        frame[k] = float(demo[k])
    doses: dict[str, np.ndarray] = {}
    for drug in ("ppf", "rftn"):
        dose = cols[f"{drug}_vol_next"] - cols[f"{drug}_vol"]
        big = dose > cfg.max_dose_ml
        if big.any():
            out.warnings.append(f"{drug}_dose: {int(big.sum())} steps above {cfg.max_dose_ml:g} mL "
                                f"per {cfg.step_s:g} s clipped (pump maximum)")
        doses[drug] = np.clip(dose, 0.0, cfg.max_dose_ml)
        # cumulative volume since t0, consistent with the doses: vol[k+1] = vol[k] + dose[k]
        cols[f"{drug}_vol"] = np.r_[0.0, np.cumsum(doses[drug][:-1])]
    for name in STATE:
        if name not in DEMOGRAPHICS:
            frame[name] = cols[name]
    frame["ppf_dose"] = doses["ppf"]
    frame["rftn_dose"] = doses["rftn"]
    return frame
