"""Closed-loop simulation of true patients: the engine behind the synthetic VitalDB.

Three layers, all batched over cases:

* :class:`~vdmadrl.physiology.scenario.Scenario` (its own module): the exogenous part of
  each case, sampled from its timeline: noxious-stimulus events, temperature-probe and
  ventilator settings; it round-trips through a DataFrame, so the very case can be replayed.
* :class:`TruePatientDynamics`: one patient cohort + scenario. ``advance`` moves the state
  by ``dt`` seconds under constant infusions (exact ZOH PK, Heun hemodynamics, exact OU
  noise); ``observe`` returns the signals at the state's time.
* the two drivers: :func:`simulate_cases` (patient + TCI pumps + synthetic clinician at a
  1-s base step, per-second arrays for the ``.vital`` writer) and :class:`TruePatientSim`
  (30-s steps driven by mL doses, for replaying any policy on a synthetic case's patient).

Signals (per case, per time): ``bis``, ``mbp``, ``hr`` are what the monitors show (true
value plus measurement noise, BIS clipped to 0-100), ``bis_true``, ``mbp_true``,
``hr_true`` the noise-free physiology; ``bt`` and ``rr`` carry no noise. ``ppf_cp``,
``ppf_ce``, ``rftn_cp``, ``rftn_ce`` are the pump's **displayed** nominal-model values,
never the patient's true concentrations (which are ``true_ppf_ce`` etc. in
:func:`simulate_cases`'s output for diagnostics).

Noise and drift: the raw BIS index noise is an OU process (SD ~4, τ 20 s) that the monitor
displays through its 15-s smoothing (:class:`~vdmadrl.physiology.pd.SmoothedOU`: displayed
SD ~3), MAP/HR noise OU (1.5 mmHg, 1 /min, τ 30 s), and ln C50p drifts as OU (SD 0.2,
τ 20 min); all exactly discretized, so their statistics do not depend on the step length.
Draws come from one generator per driver, in a fixed order, so a seed gives the same result
on the same machine.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from vdmadrl.physiology.clinician import ClinicianStyle, SyntheticClinician
from vdmadrl.physiology.patient import PatientCohort
from vdmadrl.physiology.pd import (
    SmoothedOU,
    body_temperature,
    bouillon_bis,
    opioid_blockade,
    ventilator_rr,
)
from vdmadrl.physiology.pk import PKSystem, pk_params
from vdmadrl.physiology.scenario import _EV, Scenario, ScenarioConfig, _stim_now
from vdmadrl.physiology.tci import (
    PPF_CONC_MG_PER_ML,
    RFTN_CONC_UG_PER_ML,
    PumpConfig,
    TCIPump,
)
from vdmadrl.signals import STEP_S

__all__ = [
    "SIGNALS_30S",
    "RowStreams",
    "Scenario",
    "ScenarioConfig",
    "TruePatientDynamics",
    "TruePatientSim",
    "TruePatientState",
    "cohort_statistics",
    "simulate_cases",
]

log = logging.getLogger(__name__)

SIGNALS_30S: tuple[str, ...] = ("bis", "mbp", "hr", "bt", "rr", "ppf_cp", "ppf_ce", "rftn_cp",
                                "rftn_ce")
"""What :meth:`TruePatientSim.step` returns, in the order of ``signals.NEXT_STATE``."""


# --------------------------------------------------------------------------------------
# True-patient dynamics
# --------------------------------------------------------------------------------------


@dataclass(eq=False)
class TruePatientState:
    """Mutable state of ``B`` true patients at time ``t_s``.

    Attributes:
        t_s: time, s from casestart: one clock for the batch (a float), or each patient's
            own clock (``(B,)``, patients whose cases start at different times).
        x_ppf, x_rftn: ``(B, 5)`` PK states (A1, A2, A3 in mg / ug; Ce and the BIS-lagged Cd
            in ug/mL / ng/mL).
        x_hemo: ``(B, 3)`` TPR, SV*, HR* at ``t_hemo_s``.
        c50_drift: ``(B,)`` OU drift of ln C50p.
        noise: ``(B, 3)`` measurement noise of BIS (as displayed, i.e. smoothed), MAP, HR.
        bis_raw_noise: ``(B,)`` the raw (unsmoothed) BIS index noise behind ``noise[:, 0]``
            (:class:`~vdmadrl.physiology.pd.SmoothedOU`).
        t_hemo_s: time of ``x_hemo`` (the hemodynamics advance in steps of at least
            ``TruePatientDynamics.hemo_step_s``).
        eff_hemo: the drug effects of the true plasma concentrations at ``t_hemo_s``
            (:meth:`~vdmadrl.physiology.pd.Hemodynamics.effects`), the start of the next
            hemodynamic step.
    """

    t_s: float | np.ndarray
    x_ppf: np.ndarray
    x_rftn: np.ndarray
    x_hemo: np.ndarray
    c50_drift: np.ndarray
    noise: np.ndarray
    bis_raw_noise: np.ndarray
    t_hemo_s: float | np.ndarray
    eff_hemo: tuple[np.ndarray, np.ndarray]


def _clock(t_s: float | np.ndarray, n: int) -> float | np.ndarray:
    """A float clock for the batch, or a ``(n,)`` float64 copy of per-patient clocks."""
    if np.ndim(t_s) == 0:
        return float(t_s)
    t = np.array(t_s, dtype=np.float64)
    if t.shape != (n,):
        raise ValueError(f"t_s must be a float or have shape ({n},), got {t.shape}")
    return t


class TruePatientDynamics:
    """The physiology of a :class:`PatientCohort` in a :class:`Scenario` (same length ``B``).

    Inputs to :meth:`advance` are infusion rates in mg/s (propofol) and ug/s
    (remifentanil), constant over the step. PK (exact ZOH) and noise (exact OU) advance
    with every step. The hemodynamic turnover is slow (time constant ~14 min), so it is
    advanced by one Heun step once at least ``hemo_step_s`` seconds have accumulated, with
    the true plasma concentrations at both ends; its outputs then carry the per-second
    TDE and stimulation terms. At 1-s steps this costs a fifth of stepping it every
    second and changes MAP by < 0.1 mmHg.
    """

    def __init__(self, cohort: PatientCohort, scenario: Scenario, *,
                 hemo_step_s: float = 5.0) -> None:
        if len(cohort) != len(scenario):
            raise ValueError(f"cohort has {len(cohort)} patients but the scenario "
                             f"{len(scenario)} cases")
        self.cohort = cohort
        self.scenario = scenario
        self.sys_ppf, self.sys_rftn = cohort.pk_systems()
        self.hemo = cohort.hemodynamics()
        p = cohort.params
        self._p = p
        self._bis_noise = SmoothedOU(p["bis_noise_sd"], p["bis_noise_tau_s"],
                                     p["bis_smoothing_s"])
        self._noise_sd = np.stack([p["mbp_noise_sd"], p["hr_noise_sd"]], 1)
        self._noise_tau = np.stack([p["vital_noise_tau_s"], p["vital_noise_tau_s"]], 1)
        ev = scenario.events
        self._ev = tuple(np.ascontiguousarray(getattr(ev, k)) for k in _EV)
        self._stim = np.empty(len(cohort))
        self._k_tde = cohort.hemo.k_tde / 60.0
        self.hemo_step_s = float(hemo_step_s)
        self._ou: dict[float, tuple[np.ndarray, ...]] = {}

    def __len__(self) -> int:
        return len(self.cohort)

    def initial_state(self, rng: np.random.Generator,
                      t_s: float | np.ndarray = 0.0) -> TruePatientState:
        """Drug-free, awake, stationary patients at ``t_s`` (a float, or ``(B,)`` for a clock
        per patient; noise drawn stationary; the hemodynamics at the fixed point of the
        stress effect left at ``t_s``)."""
        t_s = _clock(t_s, len(self))
        B = len(self)
        drift = self._p["c50p_drift_sd"] * rng.standard_normal(B)
        z = rng.standard_normal((B, 4))
        bis_raw, bis_shown = self._bis_noise.stationary((z[:, 0], z[:, 1]))
        noise = np.column_stack([bis_shown, self._noise_sd * z[:, 2:]])
        return TruePatientState(t_s=t_s, x_ppf=self.sys_ppf.zeros(),
                                x_rftn=self.sys_rftn.zeros(),
                                x_hemo=self.hemo.awake_state(self.tde_fraction(t_s)),
                                c50_drift=drift, noise=noise, bis_raw_noise=bis_raw,
                                t_hemo_s=t_s,
                                eff_hemo=self.hemo.effects(np.zeros(B), np.zeros(B)))

    def _ou_coefficients(self, dt_s: float) -> tuple[np.ndarray, ...]:
        hit = self._ou.get(dt_s)
        if hit is None:
            p = self._p
            rho_d = np.exp(-dt_s / p["c50p_drift_tau_s"])
            rho_n = np.exp(-dt_s / self._noise_tau)
            hit = (rho_d, p["c50p_drift_sd"] * np.sqrt(1 - rho_d**2), rho_n,
                   self._noise_sd * np.sqrt(1 - rho_n**2), self._bis_noise.coefficients(dt_s))
            self._ou[dt_s] = hit
        return hit

    def tde_fraction(self, t_s: float | np.ndarray) -> np.ndarray:
        """Remaining fraction of the pre-induction stress effect at ``t_s``, ``(B,)``."""
        return np.exp(-self._k_tde * np.maximum(t_s - self.scenario.induction_s, 0.0))

    def advance(self, state: TruePatientState, dt_s: float, u_ppf_mg_s: np.ndarray,
                u_rftn_ug_s: np.ndarray, rng: np.random.Generator) -> TruePatientState:
        """Advance ``state`` in place by ``dt_s`` under constant infusions; returns it.

        Draws one ``(B, 5)`` standard normal block per call (C50 drift; raw and displayed
        BIS noise, :class:`~vdmadrl.physiology.pd.SmoothedOU`; MAP/HR noise, the exact OU
        update of :func:`vdmadrl.physiology.pd.ou_step`).
        """
        dt_s = float(dt_s)
        state.x_ppf = self.sys_ppf.step(state.x_ppf, u_ppf_mg_s, dt_s)
        state.x_rftn = self.sys_rftn.step(state.x_rftn, u_rftn_ug_s, dt_s)
        state.t_s = state.t_s + dt_s
        # every patient's clock advances by the same dt_s, so they are due together
        if np.any(state.t_s - state.t_hemo_s >= self.hemo_step_s - 1e-9):
            cp_p1 = self.sys_ppf.cp(state.x_ppf)
            cp_r1 = self.sys_rftn.cp(state.x_rftn)
            h = state.t_s - state.t_hemo_s
            h = h[:, None] if np.ndim(h) else h  # per-patient clocks: (B, 1) against (B, 3)
            eff1 = self.hemo.effects(cp_p1, cp_r1)
            state.x_hemo = self.hemo.step_effects(
                state.x_hemo, h, state.eff_hemo, eff1, self.tde_fraction(state.t_hemo_s),
                self.tde_fraction(state.t_s))
            state.eff_hemo = eff1
            state.t_hemo_s = state.t_s
        z = rng.standard_normal((len(self), 5))
        rho_d, s_d, rho_n, s_n, bis_coef = self._ou_coefficients(dt_s)
        state.c50_drift = state.c50_drift * rho_d + s_d * z[:, 0]
        bis_raw, bis_shown = SmoothedOU.step(state.bis_raw_noise, state.noise[:, 0], bis_coef,
                                             z[:, 1], z[:, 2])
        state.bis_raw_noise = bis_raw
        state.noise = np.column_stack([bis_shown, state.noise[:, 1:] * rho_n + s_n * z[:, 3:]])
        return state

    def stimulus(self, t_s: float | np.ndarray) -> np.ndarray:
        """Stimulus intensity S(t) of every case, ``(B,)`` (``t_s`` a float or ``(B,)``)."""
        t = np.ascontiguousarray(np.broadcast_to(np.asarray(t_s, dtype=np.float64), (len(self),)))
        _stim_now(t, *self._ev, self._stim)
        return self._stim.copy()

    def observe(self, state: TruePatientState) -> dict[str, np.ndarray]:
        """Signals at ``state.t_s``: ``bis``, ``mbp``, ``hr`` (monitored), ``bis_true``,
        ``mbp_true``, ``hr_true``, ``bt``, ``rr``, ``stim``, and the true ``cp``/``ce``
        (``true_ppf_cp``, ``true_ppf_ce``, ``true_rftn_cp``, ``true_rftn_ce``), ``(B,)`` each."""
        p = self._p
        t = state.t_s
        sc = self.scenario
        ce_r = state.x_rftn[:, 3]
        stim = self.stimulus(t)
        eff = stim * (1.0 - opioid_blockade(ce_r, p["stim_c50r"], max_block=p["stim_max_block"]))
        bis_true = bouillon_bis(
            np.maximum(state.x_ppf[:, 4], 0.0), np.maximum(state.x_rftn[:, 4], 0.0),
            c50p=p["bis_c50p"] * np.exp(state.c50_drift), c50r=p["bis_c50r"],
            gamma=p["bis_gamma"], e0=p["bis_e0"], emax=p["bis_e0"], arousal=p["stim_bis"] * eff,
        )
        mbp_h, hr_h = self.hemo.outputs(state.x_hemo, self.tde_fraction(t))
        mbp_true = mbp_h * (1.0 + p["stim_map"] * eff)
        hr_true = hr_h + p["stim_hr"] * eff
        return {
            "bis": np.clip(bis_true + state.noise[:, 0], 0.0, 100.0),
            "mbp": mbp_true + state.noise[:, 1],
            "hr": hr_true + state.noise[:, 2],
            "bis_true": bis_true, "mbp_true": mbp_true, "hr_true": hr_true,
            "bt": body_temperature(t, probe_on_s=sc.probe_on_s, t_probe0=sc.t_probe0,
                                   t_eq=sc.t_eq, tau_probe_s=sc.tau_probe_s,
                                   drift_per_h=sc.drift_per_h),
            "rr": ventilator_rr(t, on_s=sc.rr_on_s, off_s=sc.rr_off_s,
                                change_s=sc.rr_change_s, rr_set=sc.rr_set),
            "stim": stim,
            "true_ppf_cp": self.sys_ppf.cp(state.x_ppf), "true_ppf_ce": state.x_ppf[:, 3],
            "true_rftn_cp": self.sys_rftn.cp(state.x_rftn), "true_rftn_ce": ce_r,
        }


# --------------------------------------------------------------------------------------
# Closed loop at 1 s
# --------------------------------------------------------------------------------------

SIM_OUTPUTS: tuple[str, ...] = (
    "bis", "mbp", "hr", "bt", "rr", "bis_true", "mbp_true", "hr_true",
    "ppf_rate", "ppf_cp", "ppf_ce", "ppf_ct", "ppf_vol",
    "rftn_rate", "rftn_cp", "rftn_ce", "rftn_ct", "rftn_vol",
    "true_ppf_ce", "true_rftn_ce", "stim",
)
"""Arrays returned by :func:`simulate_cases` (besides ``t_s``)."""


def simulate_cases(
    cohort: PatientCohort, scenario: Scenario, style: ClinicianStyle, seed: int, *,
    dt_s: float = 1.0, duration_s: float | None = None, pump_config: PumpConfig | None = None,
    clinician_every_s: float = 5.0, progress: Callable[[float], None] | None = None,
) -> dict[str, np.ndarray]:
    """Simulate ``B`` cases closed-loop: true patient + Orchestra-like pumps + clinician.

    Args:
        cohort: the true patients (length ``B``).
        scenario: their cases' events (length ``B``).
        style: the clinicians (length ``B``).
        seed: seeds the noise/drift generator.
        dt_s: base step, s (1 s: the Orchestra and BIS record every second).
        duration_s: simulate ``[0, duration_s)``; default ``max(caseend)``.
        pump_config: pump settings.
        clinician_every_s: the clinician looks at the monitors (and may change a target)
            every this many seconds; targets are held in between.
        progress: optional callback with the fraction done (called every ~5 %).

    Returns:
        ``t_s`` ``(T,)`` (s from casestart) and, for each name in :data:`SIM_OUTPUTS`, a
        ``(B, T)`` float32 array; sample ``k`` is the state at ``t_s[k]``, except ``*_rate``
        (mL/h held over ``[t_s[k], t_s[k] + dt_s)``) and ``*_ct`` (the target set at
        ``t_s[k]``). ``*_vol`` is cumulative mL since casestart (no syringe changes),
        ``ppf_cp``/``ppf_ce``/``rftn_cp``/``rftn_ce`` are the pumps' displayed values.
        Samples at or after a case's ``caseend`` are NaN.
        Memory: 21 x 4 bytes x B x T (1000 three-hour cases: ~0.9 GB): simulate in chunks.
    """
    B = len(cohort)
    if len(scenario) != B or len(style) != B:
        raise ValueError(f"cohort ({B}), scenario ({len(scenario)}) and style ({len(style)}) "
                         "must have the same length")
    T = int(np.ceil((float(np.max(scenario.caseend_s)) if duration_s is None else duration_s)
                    / dt_s))
    rng = np.random.default_rng(seed)
    dyn = TruePatientDynamics(cohort, scenario)
    state = dyn.initial_state(rng, 0.0)
    clin = SyntheticClinician(style, induction_s=scenario.induction_s,
                              intubation_s=scenario.intubation_s, opstart_s=scenario.opstart_s,
                              opend_s=scenario.opend_s, aneend_s=scenario.aneend_s)
    cov = cohort.covariates
    pump_p = TCIPump.propofol(cov, config=pump_config)
    pump_r = TCIPump.remifentanil(cov, config=pump_config)
    out = {k: np.empty((T, B), dtype=np.float32) for k in SIM_OUTPUTS}
    every = max(T // 20, 1)
    look = max(round(clinician_every_s / dt_s), 1)
    for k in range(T):
        t = k * dt_s
        obs = dyn.observe(state)
        if k % look == 0:
            ct_p, ct_r = clin.act(t, obs["bis"], obs["mbp"], obs["hr"], look * dt_s)
        for name in ("bis", "mbp", "hr", "bt", "rr", "bis_true", "mbp_true", "hr_true",
                     "true_ppf_ce", "true_rftn_ce", "stim"):
            out[name][k] = obs[name]
        out["ppf_cp"][k], out["ppf_ce"][k], out["ppf_vol"][k] = pump_p.cp, pump_p.ce, \
            pump_p.volume_ml
        out["rftn_cp"][k], out["rftn_ce"][k], out["rftn_vol"][k] = pump_r.cp, pump_r.ce, \
            pump_r.volume_ml
        out["ppf_ct"][k], out["rftn_ct"][k] = ct_p, ct_r
        rate_p = pump_p.step(ct_p, dt_s)
        rate_r = pump_r.step(ct_r, dt_s)
        out["ppf_rate"][k], out["rftn_rate"][k] = rate_p, rate_r
        dyn.advance(state, dt_s, rate_p * (PPF_CONC_MG_PER_ML / 3600.0),
                    rate_r * (RFTN_CONC_UG_PER_ML / 3600.0), rng)
        if progress is not None and (k + 1) % every == 0:
            progress((k + 1) / T)
    t_s = np.arange(T) * dt_s
    after = t_s[None, :] >= scenario.caseend_s[:, None]
    result: dict[str, np.ndarray] = {"t_s": t_s}
    for name in list(out):  # transpose one array at a time: peak memory ~ one extra array
        a = np.ascontiguousarray(out.pop(name).T)
        a[after] = np.nan
        result[name] = a
    return result


# --------------------------------------------------------------------------------------
# 30-s stepping for policy evaluation
# --------------------------------------------------------------------------------------


class RowStreams:
    """Independent random streams for groups of rows of one batch.

    ``standard_normal(size)`` with ``size[0] == B`` fills each group's rows from that group's
    own generator, exactly as a batch of those rows alone would draw them. One simulator can
    so step patients that were simulated in separate batches (each with its own generator)
    and give the very same numbers.

    Args:
        groups: ``(rows, generator)`` pairs; the rows of all groups partition ``range(B)``.
    """

    def __init__(self, groups: Sequence[tuple[np.ndarray, np.random.Generator]]) -> None:
        rows = np.concatenate([np.asarray(r, dtype=np.int64) for r, _ in groups]) if groups \
            else np.zeros(0, dtype=np.int64)
        if not np.array_equal(np.sort(rows), np.arange(len(rows))):
            raise ValueError("the groups' rows must partition range(B)")
        self.groups = [(np.asarray(r, dtype=np.int64), g) for r, g in groups]
        self.n = len(rows)

    def standard_normal(self, size: int | tuple[int, ...]) -> np.ndarray:
        shape = (size,) if np.ndim(size) == 0 else tuple(size)
        if shape[0] != self.n:
            raise ValueError(f"RowStreams draws {self.n} rows, asked for shape {shape}")
        out = np.empty(shape)
        for rows, gen in self.groups:
            out[rows] = gen.standard_normal((len(rows), *shape[1:]))
        return out


class TruePatientSim:
    """Step true patients with mL doses, as the RL environment does (30-s steps).

    The patients are a :class:`PatientCohort` (e.g. ``PatientCohort.from_frame`` of a
    synthetic cohort's ``true_patients.parquet``) in a :class:`Scenario` (the same file's
    ``scn_*`` columns via ``Scenario.from_frame``, or :meth:`Scenario.neutral` outside any
    case). A dose of ``ml`` over a step is infused at the constant rate ``ml/dt``: exact
    for the PK (ZOH), so any dose history can be replayed.

    Returned signals (:data:`SIGNALS_30S`, ``(B,)`` each): ``bis``, ``mbp``, ``hr`` as the
    monitors show them (with noise unless ``noise=False``), ``bt``, ``rr``, and the pump
    display ``ppf_cp``/``ppf_ce``/``rftn_cp``/``rftn_ce``: the **nominal** model
    (Schnider/Minto on the covariates) on the doses given, i.e. what the Orchestra would
    show, not the true concentrations.

    Args:
        cohort: ``B`` true patients.
        scenario: their events; ``None`` = :meth:`Scenario.neutral`.
        dt_s: step length, s.
        seed: seeds noise and C50 drift (reset may reseed).
        noise: add measurement noise to bis/mbp/hr (the physiology's C50 drift stays).
        ppf_display_model, rftn_display_model: the pump's models.

    Example:
        >>> sim = TruePatientSim(cohort)            # doctest: +SKIP
        >>> obs = sim.reset(start_s=0.0)            # doctest: +SKIP
        >>> obs = sim.step(np.full(len(cohort), 2.0), np.full(len(cohort), 0.2))  # +SKIP
    """

    def __init__(self, cohort: PatientCohort, scenario: Scenario | None = None, *,
                 dt_s: float = STEP_S, seed: int = 0, noise: bool = True,
                 ppf_display_model: str = "schnider", rftn_display_model: str = "minto") -> None:
        if not dt_s > 0:
            raise ValueError(f"dt_s must be > 0, got {dt_s}")
        self.cohort = cohort
        self.scenario = Scenario.neutral(len(cohort)) if scenario is None else scenario
        self.dt_s = float(dt_s)
        self.noise = bool(noise)
        self.dynamics = TruePatientDynamics(cohort, self.scenario)
        cov = cohort.covariates
        self.display_ppf = PKSystem(pk_params(ppf_display_model, cov, drug="propofol"))
        self.display_rftn = PKSystem(pk_params(rftn_display_model, cov, drug="remifentanil"))
        self._seed = seed
        self.state: TruePatientState | None = None

    def __len__(self) -> int:
        return len(self.cohort)

    def reset(self, start_s: float | np.ndarray = 0.0, *, seed: int | None = None,
              rng: np.random.Generator | RowStreams | None = None) -> dict[str, np.ndarray]:
        """Drug-free, awake patients at ``start_s`` (s from casestart; a float, or ``(B,)``
        for cases that start at different times: each patient then runs its own clock);
        returns the signals.

        The patients start drug-free and stationary (their hemodynamics at the fixed point of
        the pre-induction stress effect left at ``start_s``), which is the case's state
        only up to its first dose. To begin an episode on a patient who has already been
        dosed, reset at 0 and :meth:`step` through the recorded doses first.

        ``rng`` (a generator, or :class:`RowStreams` for one stream per group of patients)
        replaces the generator ``seed`` would make.
        """
        if rng is not None and seed is not None:
            raise ValueError("pass seed or rng, not both")
        self._rng = rng if rng is not None else np.random.default_rng(
            self._seed if seed is None else seed)
        self.state = self.dynamics.initial_state(self._rng, start_s)
        self._xd_ppf = self.display_ppf.zeros()
        self._xd_rftn = self.display_rftn.zeros()
        self.ppf_vol_ml = np.zeros(len(self))
        self.rftn_vol_ml = np.zeros(len(self))
        return self._signals()

    def step(self, ppf_ml: np.ndarray, rftn_ml: np.ndarray) -> dict[str, np.ndarray]:
        """Infuse ``ppf_ml`` mL of propofol 20 mg/mL and ``rftn_ml`` mL of remifentanil
        20 ug/mL (``(B,)`` each, >= 0) over the next ``dt_s``; return the signals after it."""
        if self.state is None:
            raise RuntimeError("call reset() before step()")
        ppf_ml = np.broadcast_to(np.asarray(ppf_ml, dtype=np.float64), (len(self),))
        rftn_ml = np.broadcast_to(np.asarray(rftn_ml, dtype=np.float64), (len(self),))
        if np.any(ppf_ml < 0) or np.any(rftn_ml < 0):
            raise ValueError("doses must be >= 0 mL")
        u_p = ppf_ml * (PPF_CONC_MG_PER_ML / self.dt_s)
        u_r = rftn_ml * (RFTN_CONC_UG_PER_ML / self.dt_s)
        self.dynamics.advance(self.state, self.dt_s, u_p, u_r, self._rng)
        self._xd_ppf = self.display_ppf.step(self._xd_ppf, u_p, self.dt_s)
        self._xd_rftn = self.display_rftn.step(self._xd_rftn, u_r, self.dt_s)
        self.ppf_vol_ml = self.ppf_vol_ml + ppf_ml
        self.rftn_vol_ml = self.rftn_vol_ml + rftn_ml
        return self._signals()

    def _signals(self) -> dict[str, np.ndarray]:
        obs = self.dynamics.observe(self.state)
        sfx = "" if self.noise else "_true"
        return {
            "bis": obs["bis" + sfx], "mbp": obs["mbp" + sfx], "hr": obs["hr" + sfx],
            "bt": obs["bt"], "rr": obs["rr"],
            "ppf_cp": self.display_ppf.cp(self._xd_ppf), "ppf_ce": self._xd_ppf[:, 3].copy(),
            "rftn_cp": self.display_rftn.cp(self._xd_rftn),
            "rftn_ce": self._xd_rftn[:, 3].copy(),
        }


# --------------------------------------------------------------------------------------
# Calibration statistics
# --------------------------------------------------------------------------------------


def cohort_statistics(result: Mapping[str, np.ndarray], scenario: Scenario,
                      cohort: PatientCohort) -> pd.DataFrame:
    """Per-case statistics of a :func:`simulate_cases` run, to compare with VitalDB.

    The reference values (``docs/references.md`` §V3, derived from VitalDB: Lee HC et al. Sci Data
    2022;9:279, CC BY-NC-SA 4.0, and from the clinical literature cited there) are
    checked per department by ``tests/physiology/test_simulate.py``
    (``test_calibration_matches_vitaldb``, marked slow).

    Phases: awake = ``[0, induction)``; pre-incision = ``[induction + 5 min, opstart)``;
    maintenance = ``[opstart, opend)``. Columns:

    * ``induction_s``: time from induction to the first monitored BIS <= 60 (s);
      ``bis_awake``: median monitored BIS while awake;
    * ``bis_maint_median``, ``bis_in_40_60``: median BIS and fraction of maintenance with
      BIS in [40, 60], ``bis_below_40``;
    * ``map_awake``, ``map_fall``: 1 - median MAP pre-incision / median MAP awake;
      ``map_maint_median``, ``map_in_65_95`` (fraction of maintenance);
    * ``hr_maint_median``, ``hr_in_55_85``;
    * ``ppf_mg_kg_h``, ``rftn_ug_kg_min``: mean rates over maintenance;
    * ``ppf_ce_maint``, ``rftn_ce_maint``: median displayed CE over maintenance;
    * ``bt_maint_median``.
    """
    t = result["t_s"]
    w = cohort.covariates.weight
    rows = []
    for i in range(len(scenario)):
        ind, op, opend = scenario.induction_s[i], scenario.opstart_s[i], scenario.opend_s[i]
        awake = t < ind
        pre = (t >= ind + 300) & (t < op)
        maint = (t >= op) & (t < opend)
        bis, mbp, hr = result["bis"][i], result["mbp"][i], result["hr"][i]
        after = np.flatnonzero((t >= ind) & (bis <= 60))
        rb = bis[maint]
        rows.append({
            "induction_s": float(t[after[0]] - ind) if after.size else np.nan,
            "bis_awake": float(np.median(bis[awake])) if awake.any() else np.nan,
            "bis_maint_median": float(np.median(rb)),
            "bis_in_40_60": float(np.mean((rb >= 40) & (rb <= 60))),
            "bis_below_40": float(np.mean(rb < 40)),
            "map_awake": float(np.median(mbp[awake])) if awake.any() else np.nan,
            "map_fall": float(1 - np.median(mbp[pre]) / np.median(mbp[awake]))
            if awake.any() and pre.any() else np.nan,
            "map_maint_median": float(np.median(mbp[maint])),
            "map_in_65_95": float(np.mean((mbp[maint] >= 65) & (mbp[maint] <= 95))),
            "hr_maint_median": float(np.median(hr[maint])),
            "hr_in_55_85": float(np.mean((hr[maint] >= 55) & (hr[maint] <= 85))),
            "ppf_mg_kg_h": float(np.mean(result["ppf_rate"][i][maint]) * PPF_CONC_MG_PER_ML
                                 / w[i]),
            "rftn_ug_kg_min": float(np.mean(result["rftn_rate"][i][maint]) * RFTN_CONC_UG_PER_ML
                                    / 60.0 / w[i]),
            "ppf_ce_maint": float(np.median(result["ppf_ce"][i][maint])),
            "rftn_ce_maint": float(np.median(result["rftn_ce"][i][maint])),
            "bt_maint_median": float(np.median(result["bt"][i][maint])),
        })
    return pd.DataFrame(rows)
