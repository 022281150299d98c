"""The synthetic anesthesiologist: a batched policy that sets TCI targets.

**[assumption]** throughout: a rule-based model of SNUH-style propofol/remifentanil
effect-site TCI practice, calibrated so that the synthetic cohort's statistics match
VitalDB (``docs/references.md`` §V3; checked by :func:`vdmadrl.physiology.simulate.
cohort_statistics`). What it does, per case:

1. **Induction** (at the timeline's ``induction``): propofol CT 3.5-6 ug/mL, remifentanil
   CT 2-4 ng/mL.
2. **Intubation**: ``intubation_lead_s`` before the timeline's ``intubation`` it raises
   remifentanil to its intubation CT (e.g. 4-5 ng/mL); ``post_intubation_s`` after it sets
   its maintenance CTs (propofol lower than at induction, remifentanil 1.5-3 ng/mL).
3. **Incision**: ``incision_lead_s`` before ``opstart`` it raises remifentanil by 0.5-2
   ng/mL.
4. **Titration**, from ``titrate_after_s`` after induction until it stops the drugs: it
   watches a 15-s moving view of the monitored BIS, MAP and HR (what a clinician reads
   off the screen: never the true state) and, after a reaction delay, changes a target by
   one step, then leaves that drug alone for a refractory period:

   * BIS above ``bis_high`` for ``react_high_s``: propofol +0.5 ug/mL (+1.0 when BIS is
     more than 10 above);
   * BIS below ``bis_low`` for ``react_low_s`` (clinicians tolerate deep more than light,
     so this delay is longer): propofol -0.5 ug/mL;
   * MAP below ``map_low`` for ``react_map_s``: remifentanil -``rftn_step`` (and propofol
     -0.5 if BIS < 50);
   * MAP above ``map_high`` or HR above ``hr_high`` for ``react_map_s``: remifentanil
     +``rftn_step``.

5. **Emergence**: propofol to 0 ``stop_before_aneend_s`` before ``aneend`` (not before
   ``opend`` - 10 min), remifentanil to 0 ``rftn_stop_delay_s`` later.

CTs move in real-practice steps: propofol 0.5 ug/mL, remifentanil 0.5 or 1 ng/mL. Styles
(:class:`ClinicianStyle`) are sampled per case, so clinicians differ. As a policy it
depends only on the time, the case timeline and the monitored values, so it can be replayed
on any patient (:class:`ClinicianPolicy` adds the pumps and returns mL per step).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import pandas as pd

from vdmadrl.physiology.covariates import Covariates
from vdmadrl.physiology.tci import PumpConfig, TCIPump
from vdmadrl.signals import STEP_S

__all__ = ["ClinicianPolicy", "ClinicianStyle", "SyntheticClinician"]

PPF_CT_MAX = 8.0
PPF_CT_MIN = 1.5
RFTN_CT_MAX = 8.0
RFTN_CT_MIN = 1.0


@dataclass(frozen=True, eq=False)
class ClinicianStyle:
    """Per-case style of the synthetic clinician, each field ``(B,)``.

    Targets in ug/mL (propofol) and ng/mL (remifentanil), times in seconds, MAP in mmHg,
    HR in /min. See the module docstring for how each is used; :meth:`sample` says the
    distributions.
    """

    ppf_induction_ct: np.ndarray
    rftn_induction_ct: np.ndarray
    rftn_intubation_ct: np.ndarray
    ppf_maintenance_ct: np.ndarray
    rftn_maintenance_ct: np.ndarray
    rftn_incision_boost: np.ndarray
    intubation_lead_s: np.ndarray
    post_intubation_s: np.ndarray
    incision_lead_s: np.ndarray
    titrate_after_s: np.ndarray
    bis_low: np.ndarray
    bis_high: np.ndarray
    react_high_s: np.ndarray
    react_low_s: np.ndarray
    react_map_s: np.ndarray
    refractory_s: np.ndarray
    rftn_step: np.ndarray
    map_low: np.ndarray
    map_high: np.ndarray
    hr_high: np.ndarray
    stop_before_aneend_s: np.ndarray
    rftn_stop_delay_s: np.ndarray

    def __post_init__(self) -> None:
        n = None
        for f in fields(self):
            a = np.atleast_1d(np.asarray(getattr(self, f.name), dtype=np.float64))
            if a.ndim != 1 or not np.all(np.isfinite(a)):
                raise ValueError(f"ClinicianStyle.{f.name} must be a finite 1-D array")
            n = a.shape[0] if n is None else n
            if a.shape[0] != n:
                raise ValueError(f"ClinicianStyle.{f.name} has {a.shape[0]} values, expected {n}")
            object.__setattr__(self, f.name, a)

    def __len__(self) -> int:
        return int(self.bis_low.shape[0])

    @classmethod
    def sample(cls, n: int, rng: np.random.Generator) -> ClinicianStyle:
        """``n`` clinicians' styles. **[assumption]** distributions, calibrated to VitalDB."""
        def ch(values, p=None):
            return rng.choice(np.asarray(values, dtype=np.float64), size=n, p=p)

        ppf_ind = ch([3.5, 4.0, 4.5, 5.0, 5.5, 6.0], [0.10, 0.25, 0.25, 0.20, 0.12, 0.08])
        rftn_ind = ch([2.0, 2.5, 3.0, 3.5, 4.0], [0.15, 0.2, 0.3, 0.2, 0.15])
        rftn_int = np.maximum(rftn_ind, ch([3.0, 3.5, 4.0, 4.5, 5.0, 6.0],
                                           [0.1, 0.15, 0.3, 0.15, 0.2, 0.1]))
        ppf_maint = np.maximum(ppf_ind - ch([1.0, 1.5, 2.0], [0.35, 0.4, 0.25]), 2.0)
        return cls(
            ppf_induction_ct=ppf_ind,
            rftn_induction_ct=rftn_ind,
            rftn_intubation_ct=rftn_int,
            ppf_maintenance_ct=ppf_maint,
            rftn_maintenance_ct=ch([1.5, 2.0, 2.5, 3.0, 3.5], [0.1, 0.25, 0.3, 0.25, 0.1]),
            rftn_incision_boost=ch([0.5, 1.0, 1.5, 2.0], [0.25, 0.4, 0.2, 0.15]),
            intubation_lead_s=rng.uniform(30, 120, n),
            post_intubation_s=rng.uniform(60, 240, n),
            incision_lead_s=rng.uniform(60, 300, n),
            titrate_after_s=rng.uniform(120, 240, n),
            bis_low=rng.uniform(32, 40, n),
            bis_high=rng.uniform(56, 62, n),
            react_high_s=60.0 * np.exp(rng.normal(0, 0.4, n)),
            react_low_s=360.0 * np.exp(rng.normal(0, 0.5, n)),
            react_map_s=120.0 * np.exp(rng.normal(0, 0.3, n)),
            refractory_s=rng.uniform(180, 420, n),
            rftn_step=ch([0.5, 1.0], [0.6, 0.4]),
            map_low=rng.uniform(58, 68, n),
            map_high=rng.uniform(100, 115, n),
            hr_high=rng.uniform(90, 105, n),
            stop_before_aneend_s=rng.uniform(420, 900, n),
            rftn_stop_delay_s=rng.uniform(-60, 240, n),
        )

    def take(self, idx: np.ndarray | slice) -> ClinicianStyle:
        """The styles of the cases ``idx``."""
        return ClinicianStyle(**{f.name: getattr(self, f.name)[idx] for f in fields(self)})

    def to_frame(self) -> pd.DataFrame:
        """One row per case, columns ``clin_<field>``."""
        return pd.DataFrame({f"clin_{f.name}": getattr(self, f.name) for f in fields(self)})

    @classmethod
    def from_frame(cls, df: pd.DataFrame) -> ClinicianStyle:
        """Inverse of :meth:`to_frame`."""
        missing = [f"clin_{f.name}" for f in fields(cls) if f"clin_{f.name}" not in df.columns]
        if missing:
            raise ValueError(f"clinician frame lacks columns {missing}")
        return cls(**{f.name: df[f"clin_{f.name}"].to_numpy(np.float64) for f in fields(cls)})


class SyntheticClinician:
    """The batched rule-based clinician (module docstring).

    Args:
        style: per-case styles, length ``B``.
        induction_s, intubation_s, opstart_s, opend_s, aneend_s: ``(B,)`` case timeline,
            s from casestart.
        view_tau_s: time constant of the clinician's moving view of the monitor.

    Call :meth:`act` at increasing times ``t_s`` (any step length) with the monitored
    values; it returns the propofol and remifentanil targets to hold until the next call.
    """

    def __init__(self, style: ClinicianStyle, *, induction_s: np.ndarray,
                 intubation_s: np.ndarray, opstart_s: np.ndarray, opend_s: np.ndarray,
                 aneend_s: np.ndarray, view_tau_s: float = 15.0) -> None:
        n = len(style)
        self.style = style
        self.t_ind, self.t_int, self.t_op, self.t_opend, self.t_aneend = (
            np.broadcast_to(np.asarray(a, dtype=np.float64), (n,)).copy()
            for a in (induction_s, intubation_s, opstart_s, opend_s, aneend_s))
        s = style
        self.t_stop_ppf = np.maximum(self.t_aneend - s.stop_before_aneend_s,
                                     self.t_opend - 600.0)
        self.t_stop_ppf = np.minimum(self.t_stop_ppf, self.t_aneend - 120.0)
        self.t_stop_rftn = np.minimum(self.t_stop_ppf + s.rftn_stop_delay_s,
                                      self.t_aneend - 60.0)
        self.view_tau_s = float(view_tau_s)
        self.reset()

    def __len__(self) -> int:
        return len(self.style)

    def reset(self) -> None:
        """Forget everything (targets 0, no events done)."""
        n = len(self)
        self.ppf_ct = np.zeros(n)
        self.rftn_ct = np.zeros(n)
        self._done = {k: np.zeros(n, dtype=bool) for k in ("ind", "intub", "maint", "inc")}
        self._view = {k: np.full(n, np.nan) for k in ("bis", "mbp", "hr")}
        self._timers = {k: np.zeros(n) for k in ("high", "low", "map_low", "map_high")}
        self._last_ppf = np.full(n, -np.inf)
        self._last_rftn = np.full(n, -np.inf)

    def _update_view(self, name: str, value: np.ndarray, dt_s: float) -> np.ndarray:
        v = self._view[name]
        value = np.asarray(value, dtype=np.float64)
        a = 1.0 - np.exp(-dt_s / self.view_tau_s)
        new = np.where(np.isnan(v), value, v + a * (value - v))
        new = np.where(np.isnan(value), v, new)  # a dropout leaves the view unchanged
        self._view[name] = new
        return new

    def act(self, t_s: float | np.ndarray, bis: np.ndarray, mbp: np.ndarray, hr: np.ndarray,
            dt_s: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """Targets at time ``t_s`` given the monitored values (``(B,)`` each, NaN = none).

        Args:
            t_s: time, s from casestart (a float, or ``(B,)``: each case's own clock).
            bis, mbp, hr: what the monitors show now (BIS 0-100, mmHg, /min).
            dt_s: time since the previous call (for the view and the reaction timers).

        Returns:
            ``(ppf_ct, rftn_ct)``, ``(B,)`` each, in ug/mL and ng/mL.
        """
        s = self.style
        t = np.asarray(t_s, dtype=np.float64)  # one clock, or (B,): each case its own
        bis_v = self._update_view("bis", bis, dt_s)
        mbp_v = self._update_view("mbp", mbp, dt_s)
        hr_v = self._update_view("hr", hr, dt_s)

        # --- scheduled events
        d = self._done
        go = ~d["ind"] & (t >= self.t_ind)
        self.ppf_ct = np.where(go, s.ppf_induction_ct, self.ppf_ct)
        self.rftn_ct = np.where(go, s.rftn_induction_ct, self.rftn_ct)
        d["ind"] |= go
        go = d["ind"] & ~d["intub"] & (t >= self.t_int - s.intubation_lead_s)
        self.rftn_ct = np.where(go, np.maximum(self.rftn_ct, s.rftn_intubation_ct), self.rftn_ct)
        d["intub"] |= go
        go = d["intub"] & ~d["maint"] & (t >= self.t_int + s.post_intubation_s)
        self.ppf_ct = np.where(go, np.minimum(self.ppf_ct, s.ppf_maintenance_ct), self.ppf_ct)
        self.rftn_ct = np.where(go, s.rftn_maintenance_ct, self.rftn_ct)
        d["maint"] |= go
        go = d["maint"] & ~d["inc"] & (t >= self.t_op - s.incision_lead_s)
        self.rftn_ct = np.where(go, np.minimum(self.rftn_ct + s.rftn_incision_boost,
                                               RFTN_CT_MAX), self.rftn_ct)
        d["inc"] |= go

        # --- titration on what the monitors show
        active = d["ind"] & (t >= self.t_ind + s.titrate_after_s) & (t < self.t_stop_ppf)
        tm = self._timers

        def timer(name: str, cond: np.ndarray) -> np.ndarray:
            tm[name] = np.where(active & cond, tm[name] + dt_s, 0.0)
            return tm[name]

        with np.errstate(invalid="ignore"):
            high = timer("high", bis_v > s.bis_high)
            low = timer("low", bis_v < s.bis_low)
            map_low = timer("map_low", mbp_v < s.map_low)
            map_high = timer("map_high", (mbp_v > s.map_high) | (hr_v > s.hr_high))
            bis_lt50 = bis_v < 50
            big = bis_v > s.bis_high + 10
        ppf_free = t - self._last_ppf >= s.refractory_s
        rftn_free = t - self._last_rftn >= s.refractory_s

        up = ppf_free & (high >= s.react_high_s)
        down = ppf_free & ~up & (low >= s.react_low_s)
        r_down = rftn_free & d["maint"] & (map_low >= s.react_map_s)
        r_up = rftn_free & ~r_down & (map_high >= s.react_map_s)
        down |= ppf_free & ~up & r_down & bis_lt50
        ppf_new = self.ppf_ct + np.where(up, np.where(big, 1.0, 0.5), 0.0) - np.where(down, 0.5,
                                                                                     0.0)
        rftn_new = self.rftn_ct + np.where(r_up, s.rftn_step, 0.0) - np.where(r_down, s.rftn_step,
                                                                           0.0)
        ppf_new = np.clip(ppf_new, PPF_CT_MIN, PPF_CT_MAX)
        rftn_new = np.clip(rftn_new, RFTN_CT_MIN, RFTN_CT_MAX)
        ch_p = up | down
        ch_r = r_up | r_down
        self.ppf_ct = np.where(ch_p, ppf_new, self.ppf_ct)
        self.rftn_ct = np.where(ch_r, rftn_new, self.rftn_ct)
        self._last_ppf = np.where(ch_p, t, self._last_ppf)
        self._last_rftn = np.where(ch_r, t, self._last_rftn)
        for name, ch in (("high", up), ("low", down), ("map_low", r_down), ("map_high", r_up)):
            tm[name] = np.where(ch, 0.0, tm[name])

        # --- emergence
        self.ppf_ct = np.where(t >= self.t_stop_ppf, 0.0, self.ppf_ct)
        self.rftn_ct = np.where(t >= self.t_stop_rftn, 0.0, self.rftn_ct)
        return self.ppf_ct.copy(), self.rftn_ct.copy()


class ClinicianPolicy:
    """The synthetic clinician with its two TCI pumps, as a dosing policy.

    It returns what an RL agent returns: mL of each syringe to infuse over the next step.
    The pumps run at ``pump_dt_s`` (1 s) inside the step, with the targets the clinician
    set at its start, exactly as in :func:`vdmadrl.physiology.simulate.simulate_cases`.

    Args:
        clinician: the clinician (styles and timelines of ``B`` cases).
        covariates: the cases' covariates (the pumps' nominal models use them).
        pump_config: pump settings.
    """

    def __init__(self, clinician: SyntheticClinician, covariates: Covariates, *,
                 pump_config: PumpConfig | None = None, pump_dt_s: float = 1.0) -> None:
        self.clinician = clinician
        self.ppf_pump = TCIPump.propofol(covariates, config=pump_config)
        self.rftn_pump = TCIPump.remifentanil(covariates, config=pump_config)
        self.pump_dt_s = float(pump_dt_s)

    def reset(self) -> None:
        """Reset the clinician and empty the pumps."""
        self.clinician.reset()
        self.ppf_pump.reset()
        self.rftn_pump.reset()

    def act(self, t_s: float | np.ndarray, bis: np.ndarray, mbp: np.ndarray, hr: np.ndarray,
            dt_s: float = STEP_S) -> tuple[np.ndarray, np.ndarray]:
        """mL of propofol (20 mg/mL) and remifentanil (20 ug/mL) for ``[t_s, t_s + dt_s)``."""
        n_sub = round(dt_s / self.pump_dt_s)
        if n_sub < 1 or abs(n_sub * self.pump_dt_s - dt_s) > 1e-9:
            raise ValueError(f"dt_s={dt_s} must be a multiple of pump_dt_s={self.pump_dt_s}")
        ppf_ct, rftn_ct = self.clinician.act(t_s, bis, mbp, hr, dt_s=dt_s)
        v0p, v0r = self.ppf_pump.volume_ml.copy(), self.rftn_pump.volume_ml.copy()
        for _ in range(n_sub):
            self.ppf_pump.step(ppf_ct, self.pump_dt_s)
            self.rftn_pump.step(rftn_ct, self.pump_dt_s)
        return self.ppf_pump.volume_ml - v0p, self.rftn_pump.volume_ml - v0r
