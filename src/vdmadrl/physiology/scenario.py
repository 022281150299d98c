"""The exogenous part of a synthetic case: noxious stimuli, temperature probe, ventilator.

:class:`Scenario` holds, for ``B`` cases, what happens to the patient regardless of the
drugs, sampled from each case's timeline (:func:`vdmadrl.physiology.timeline.sample_timelines`)
with :class:`ScenarioConfig`. It round-trips through a DataFrame (``scn_*`` columns, kept in
``true_patients.parquet``), so the very case can be replayed;
:mod:`vdmadrl.physiology.simulate` drives the patient through it.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numba
import numpy as np
import pandas as pd

from vdmadrl.physiology.pd import StimulusEvents

__all__ = ["Scenario", "ScenarioConfig"]



@dataclass(frozen=True)
class ScenarioConfig:
    """How a case's exogenous events are sampled. **[assumption]** throughout.

    Stimulus intensities are in arbitrary units where 1 is a laryngoscopy; durations in s.

    Attributes:
        intubation_amp, incision_amp: median amplitudes (log-normal, SD 0.3 of ln).
        surgery_amp: sustained surgical stimulation between opstart and opend, U(lo, hi).
        event_rate_per_h: random surgical events per hour of surgery (Poisson).
        event_amp: U(lo, hi) amplitudes; event_median_s: median duration (log-normal 0.6).
        emergence_amp: stimulation around extubation (suction, tube), ending at aneend.
        rr_choices, rr_probs: the ventilator setting; rr_change_rate_per_h: its changes.
        probe_after_intubation_s, t_probe0, t_eq_mean, t_eq_sd, tau_probe_s, drift_per_h:
            the temperature probe (see :func:`vdmadrl.physiology.pd.body_temperature`).
    """

    intubation_amp: float = 1.0
    incision_amp: float = 0.8
    surgery_amp: tuple[float, float] = (0.4, 0.9)
    event_rate_per_h: float = 2.0
    event_amp: tuple[float, float] = (0.2, 0.8)
    event_median_s: float = 240.0
    emergence_amp: float = 1.0
    rr_choices: tuple[float, ...] = (10.0, 11.0, 12.0, 13.0, 14.0)
    rr_probs: tuple[float, ...] = (0.15, 0.15, 0.4, 0.15, 0.15)
    rr_change_rate_per_h: float = 0.3
    probe_after_intubation_s: tuple[float, float] = (30.0, 600.0)
    t_probe0: tuple[float, float] = (32.0, 35.5)
    t_eq_mean: float = 36.3
    t_eq_sd: float = 0.3
    tau_probe_s: tuple[float, float] = (240.0, 900.0)
    drift_per_h: float = 0.2


_TIMES = ("induction_s", "intubation_s", "opstart_s", "opend_s", "aneend_s", "caseend_s")
_BT = ("probe_on_s", "t_probe0", "t_eq", "tau_probe_s", "drift_per_h")
_EV = ("onset_s", "duration_s", "amplitude", "tau_on_s", "tau_off_s")


@dataclass(frozen=True, eq=False)
class Scenario:
    """Exogenous events of ``B`` cases.

    Attributes:
        induction_s, intubation_s, opstart_s, opend_s, aneend_s, caseend_s: ``(B,)`` case
            timeline in s from casestart.
        events: noxious stimuli, ``(B, E)``.
        probe_on_s, t_probe0, t_eq, tau_probe_s, drift_per_h: temperature probe, ``(B,)``.
        rr_on_s, rr_off_s: ventilation on (after intubation) and off (extubation), ``(B,)``.
        rr_change_s: ``(B, K)`` times of ventilator changes (``inf`` = unused).
        rr_set: ``(B, K + 1)`` successive settings, /min.
    """

    induction_s: np.ndarray
    intubation_s: np.ndarray
    opstart_s: np.ndarray
    opend_s: np.ndarray
    aneend_s: np.ndarray
    caseend_s: np.ndarray
    events: StimulusEvents
    probe_on_s: np.ndarray
    t_probe0: np.ndarray
    t_eq: np.ndarray
    tau_probe_s: np.ndarray
    drift_per_h: np.ndarray
    rr_on_s: np.ndarray
    rr_off_s: np.ndarray
    rr_change_s: np.ndarray
    rr_set: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.events)
        for name in (*_TIMES, *_BT, "rr_on_s", "rr_off_s"):
            a = np.broadcast_to(np.asarray(getattr(self, name), dtype=np.float64), (n,)).copy()
            object.__setattr__(self, name, a)
        for name in ("rr_change_s", "rr_set"):
            a = np.atleast_2d(np.asarray(getattr(self, name), dtype=np.float64))
            if a.shape[0] != n:
                raise ValueError(f"Scenario.{name} has {a.shape[0]} rows, expected {n}")
            object.__setattr__(self, name, a)
        if self.rr_set.shape[1] != self.rr_change_s.shape[1] + 1:
            raise ValueError("Scenario.rr_set needs one more column than rr_change_s")
        order = np.all(np.diff(np.stack([self.induction_s, self.intubation_s, self.opstart_s,
                                         self.opend_s, self.aneend_s]), axis=0) >= 0, axis=0)
        if not np.all(order):
            bad = np.flatnonzero(~order)[:5]
            raise ValueError(f"cases {bad.tolist()}: timeline must satisfy induction <= "
                             "intubation <= opstart <= opend <= aneend")

    def __len__(self) -> int:
        return len(self.events)

    # ------------------------------------------------------------------ sampling

    @classmethod
    def sample(cls, timeline: pd.DataFrame, rng: np.random.Generator,
               config: ScenarioConfig | None = None) -> Scenario:
        """Sample the events of each case of ``timeline``.

        Args:
            timeline: one row per case with columns ``induction``, ``intubation``,
                ``opstart``, ``opend``, ``aneend``, ``caseend`` (s from casestart), as
                written by :func:`vdmadrl.physiology.timeline.sample_timelines`.
            rng: the generator all draws come from.
            config: event distributions.
        """
        cfg = config or ScenarioConfig()
        need = ("induction", "intubation", "opstart", "opend", "aneend", "caseend")
        missing = [c for c in need if c not in timeline.columns]
        if missing:
            raise ValueError(f"timeline lacks columns {missing}")
        tl = {c: timeline[c].to_numpy(np.float64) for c in need}
        n = len(timeline)
        ln = rng.standard_normal
        rows: list[list[tuple[float, ...]]] = []
        op_h = np.maximum(tl["opend"] - tl["opstart"], 0.0) / 3600.0
        n_ev = rng.poisson(cfg.event_rate_per_h * op_h)
        surg_amp = rng.uniform(*cfg.surgery_amp, n)
        int_amp = cfg.intubation_amp * np.exp(0.3 * ln(n))
        inc_amp = cfg.incision_amp * np.exp(0.3 * ln(n))
        for i in range(n):
            ev = [
                (tl["intubation"][i], 60.0, int_amp[i], 15.0, 150.0),
                (tl["opstart"][i], 120.0, inc_amp[i], 20.0, 300.0),
                (tl["opstart"][i], tl["opend"][i] - tl["opstart"][i], surg_amp[i], 300.0,
                 600.0),
                (tl["aneend"][i] - 180.0, 180.0, cfg.emergence_amp, 20.0, 120.0),
            ]
            onsets = np.sort(rng.uniform(tl["opstart"][i], tl["opend"][i], n_ev[i]))
            amps = rng.uniform(*cfg.event_amp, n_ev[i])
            durs = cfg.event_median_s * np.exp(0.6 * rng.standard_normal(n_ev[i]))
            ev += [(o, d, a, 30.0, 120.0) for o, d, a in zip(onsets, durs, amps, strict=True)]
            rows.append(ev)
        events = _pad_events(rows)
        probe_on = tl["intubation"] + rng.uniform(*cfg.probe_after_intubation_s, n)
        bt = dict(probe_on_s=probe_on, t_probe0=rng.uniform(*cfg.t_probe0, n),
                  t_eq=cfg.t_eq_mean + cfg.t_eq_sd * ln(n),
                  tau_probe_s=rng.uniform(*cfg.tau_probe_s, n),
                  drift_per_h=cfg.drift_per_h * np.exp(0.4 * ln(n)))
        rr_on = tl["intubation"] + rng.uniform(10.0, 60.0, n)
        rr_off = tl["aneend"]
        n_ch = rng.poisson(cfg.rr_change_rate_per_h * np.maximum(rr_off - rr_on, 0) / 3600.0)
        K = max(int(n_ch.max()) if n else 0, 1)
        change = np.full((n, K), np.inf)
        rr_set = np.empty((n, K + 1))
        rr_set[:, 0] = rng.choice(np.asarray(cfg.rr_choices), size=n, p=np.asarray(cfg.rr_probs))
        for i in range(n):
            k = n_ch[i]
            change[i, :k] = np.sort(rng.uniform(rr_on[i], rr_off[i], k))
            steps = rng.choice([-2.0, -1.0, 1.0, 2.0], size=K)
            for j in range(K):
                nxt = rr_set[i, j] + (steps[j] if j < k else 0.0)
                rr_set[i, j + 1] = float(np.clip(nxt, 8.0, 18.0))
        return cls(induction_s=tl["induction"], intubation_s=tl["intubation"],
                   opstart_s=tl["opstart"], opend_s=tl["opend"], aneend_s=tl["aneend"],
                   caseend_s=tl["caseend"], events=events, rr_on_s=rr_on, rr_off_s=rr_off,
                   rr_change_s=change, rr_set=rr_set, **bt)

    @classmethod
    def neutral(cls, n: int, *, rr: float = 12.0, t_eq: float = 36.3,
                duration_s: float = 1e9) -> Scenario:
        """No stimulation, BT at ``t_eq``, ventilator at ``rr`` from time 0: for replaying a
        patient outside any case."""
        z = np.zeros(n)
        events = StimulusEvents(onset_s=np.zeros((n, 1)), duration_s=np.zeros((n, 1)),
                                amplitude=np.zeros((n, 1)), tau_on_s=np.ones((n, 1)),
                                tau_off_s=np.ones((n, 1)))
        return cls(induction_s=z, intubation_s=z, opstart_s=z, opend_s=z,
                   aneend_s=z + duration_s, caseend_s=z + duration_s, events=events,
                   probe_on_s=z - 1e6, t_probe0=z + t_eq, t_eq=z + t_eq, tau_probe_s=z + 1.0,
                   drift_per_h=z, rr_on_s=z, rr_off_s=z + duration_s,
                   rr_change_s=np.full((n, 1), np.inf), rr_set=np.full((n, 2), rr))

    def take(self, idx: np.ndarray | slice) -> Scenario:
        """The cases ``idx``."""
        kw = {f.name: getattr(self, f.name)[idx] for f in fields(self) if f.name != "events"}
        return Scenario(events=self.events.take(idx), **kw)

    # ------------------------------------------------------------------ DataFrame

    def to_frame(self) -> pd.DataFrame:
        """One row per case, ``scn_*`` columns; events and ventilator changes as lists."""
        data: dict[str, object] = {f"scn_{k}": getattr(self, k)
                                   for k in (*_TIMES, *_BT, "rr_on_s", "rr_off_s")}
        keep = self.events.amplitude > 0
        for k in _EV:
            a = getattr(self.events, k)
            data[f"scn_ev_{k}"] = [a[i, keep[i]].tolist() for i in range(len(self))]
        used = np.isfinite(self.rr_change_s)
        data["scn_rr_change_s"] = [self.rr_change_s[i, used[i]].tolist() for i in
                                   range(len(self))]
        data["scn_rr_set"] = [self.rr_set[i, :used[i].sum() + 1].tolist() for i in
                              range(len(self))]
        return pd.DataFrame(data)

    @classmethod
    def from_frame(cls, df: pd.DataFrame) -> Scenario:
        """Inverse of :meth:`to_frame` (extra columns are ignored)."""
        scalar = (*_TIMES, *_BT, "rr_on_s", "rr_off_s")
        lists = (*(f"ev_{k}" for k in _EV), "rr_change_s", "rr_set")
        missing = [f"scn_{k}" for k in (*scalar, *lists) if f"scn_{k}" not in df.columns]
        if missing:
            raise ValueError(f"scenario frame lacks columns {missing}")
        n = len(df)
        ev_rows = [list(zip(*(list(df[f"scn_ev_{k}"].iloc[i]) for k in _EV), strict=True))
                   for i in range(n)]
        events = _pad_events(ev_rows)
        ch = [np.asarray(df["scn_rr_change_s"].iloc[i], dtype=np.float64) for i in range(n)]
        K = max([len(c) for c in ch] + [1])
        change = np.full((n, K), np.inf)
        rr_set = np.empty((n, K + 1))
        for i in range(n):
            sets = np.asarray(df["scn_rr_set"].iloc[i], dtype=np.float64)
            change[i, :len(ch[i])] = ch[i]
            rr_set[i, :len(sets)] = sets
            rr_set[i, len(sets):] = sets[-1]
        kw = {k: df[f"scn_{k}"].to_numpy(np.float64) for k in scalar}
        return cls(events=events, rr_change_s=change, rr_set=rr_set, **kw)


def _pad_events(rows: list[list[tuple[float, ...]]]) -> StimulusEvents:
    n = len(rows)
    E = max([len(r) for r in rows] + [1])
    a = np.zeros((5, n, E))
    a[3:] = 1.0  # time constants of padding events (amplitude 0)
    for i, r in enumerate(rows):
        if r:
            a[:, i, :len(r)] = np.asarray(r, dtype=np.float64).T
    return StimulusEvents(*a)


@numba.njit(cache=True, nogil=True)
def _stim_now(t, onset, dur, amp, ton, toff, out):  # pragma: no cover - compiled
    """Numba twin of :func:`vdmadrl.physiology.pd.stimulus_intensity` at each case's own
    time ``t`` ``(B,)``."""
    B, E = onset.shape
    for b in range(B):
        s = 0.0
        for e in range(E):
            a = amp[b, e]
            tau = t[b] - onset[b, e]
            if a == 0.0 or tau <= 0.0:
                continue
            d = dur[b, e]
            if tau < d:
                s += a * (1.0 - np.exp(-tau / ton[b, e]))
            else:
                after = (tau - d) / toff[b, e]
                if after < 40.0:
                    s += a * (1.0 - np.exp(-d / ton[b, e])) * np.exp(-after)
        out[b] = s
