"""Drug effects: BIS response surfaces, hemodynamics (MAP, HR), stimulation, BT, RR, noise.

All functions are batched: arrays of shape ``(B,)`` (one value per patient), concentrations
in ug/mL (propofol) and ng/mL (remifentanil), times in seconds. Which equation comes from
which paper is said at each function; project assumptions (no published source) are marked
**[assumption]** and their values live in the dataclass defaults, in one place.

BIS
    :func:`bouillon_bis` (Bouillon et al. Anesthesiology 2004;100:1353), the default;
    :func:`greco_bis` (Greco interaction form, as in Minto 2000 / Ionescu 2021 simulators);
    :func:`eleveld_bis` (Eleveld et al. BJA 2018;120:942, propofol alone).

MAP and HR
    :class:`Hemodynamics`: the turnover model of Su et al. BJA 2023;131:222 (TPR, SV*, HR*
    with MAP feedback and time-dependent effects), driven by the true plasma
    concentrations, with documented surgical-patient scalings.

Stimulation
    :class:`StimulusEvents` and :func:`stimulus_intensity`: a noxious-stimulus intensity
    ``S(t) >= 0`` from intubation, incision, surgery and random surgical events; its
    effects on BIS, MAP and HR are blunted by remifentanil (:func:`opioid_blockade`).

BT, RR
    :func:`body_temperature` (probe warm-up, then slow redistribution drift) and
    :func:`ventilator_rr` (a piecewise-constant ventilator setting).

Noise
    :func:`ou_step`: an Ornstein-Uhlenbeck (continuous-time AR(1)) process, exactly
    discretized, so the noise statistics do not depend on the step length.
    :class:`SmoothedOU`: an OU process seen through a first-order smoothing filter (the
    BIS monitor's display smoothing), also exactly discretized.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
from scipy.special import expit

__all__ = [
    "BOUILLON_2004",
    "HemoConstants",
    "Hemodynamics",
    "SmoothedOU",
    "StimulusEvents",
    "body_temperature",
    "bouillon_bis",
    "eleveld_bis",
    "greco_bis",
    "opioid_blockade",
    "ou_step",
    "stimulus_intensity",
    "ventilator_rr",
]


# --------------------------------------------------------------------------------------
# BIS
# --------------------------------------------------------------------------------------

BOUILLON_2004: dict[str, float] = {
    "c50p": 4.47, "c50r": 19.3, "gamma": 1.43, "beta": 0.0, "e0": 97.4, "emax": 97.4,
}
"""Bouillon et al. (Anesthesiology 2004;100:1353) BIS surface (C50p ug/mL, C50r ng/mL), as in
the Python Anesthesia Simulator, PAS (``docs/references.md`` §P2)."""


def bouillon_bis(
    ce_p: np.ndarray, ce_r: np.ndarray, *, c50p: np.ndarray | float = 4.47,
    c50r: np.ndarray | float = 19.3, gamma: np.ndarray | float = 1.43,
    beta: np.ndarray | float = 0.0, e0: np.ndarray | float = 97.4,
    emax: np.ndarray | float | None = None, arousal: np.ndarray | float = 0.0,
) -> np.ndarray:
    """BIS from the Bouillon 2004 propofol-remifentanil response surface.

    Up = Ce_p/C50p, Ur = Ce_r/C50r, θ = Up/(Up + Ur), U = (Up + Ur)/(1 - βθ + βθ²),
    BIS = E0 - Emax·U^γ/(1 + U^γ). With β = 0 (the published value) U = Up + Ur.

    Args:
        ce_p: propofol effect-site concentration, ug/mL.
        ce_r: remifentanil effect-site concentration, ng/mL.
        c50p, c50r, gamma, beta, e0, emax: surface parameters (``emax=None`` means E0).
        arousal: **[assumption]** noxious-stimulus arousal ``a >= 0`` that divides the
            potency, ``U -> U/(1 + a)`` (a stimulus raises the C50s; see
            :class:`StimulusEvents`). 0 gives the published surface.

    Returns:
        BIS, same shape as the inputs.
    """
    up = np.asarray(ce_p, dtype=np.float64) / c50p
    ur = np.asarray(ce_r, dtype=np.float64) / c50r
    s = up + ur
    if np.any(np.asarray(beta) != 0):
        theta = np.where(s > 0, up / np.where(s > 0, s, 1.0), 0.0)
        s = s / (1.0 - beta * theta + beta * theta**2)
    u = s / (1.0 + np.asarray(arousal, dtype=np.float64))
    ug = u**gamma
    return e0 - (e0 if emax is None else emax) * ug / (1.0 + ug)


def greco_bis(
    ce_p: np.ndarray, ce_r: np.ndarray, *, c50p: np.ndarray | float, c50r: np.ndarray | float,
    gamma: np.ndarray | float, beta: np.ndarray | float, e0: np.ndarray | float,
    emax: np.ndarray | float,
) -> np.ndarray:
    """BIS from a Greco-type interaction surface.

    U = Up + Ur + β·Up·Ur (Greco et al. Pharmacol Rev 1995;47:331; used for BIS by e.g.
    the Ionescu 2021 simulator), BIS = E0 - Emax·U^γ/(1 + U^γ). There are no defaults:
    published parameter sets differ (``docs/references.md`` §P2), pass the one you mean. Negative
    concentrations count as 0, U is floored at 0 (a negative β cannot make it negative,
    which matters while a fit explores β), and the fraction is computed as expit(γ·ln U), so
    a large U^γ does not overflow.
    """
    up = np.maximum(np.asarray(ce_p, dtype=np.float64), 0.0) / c50p
    ur = np.maximum(np.asarray(ce_r, dtype=np.float64), 0.0) / c50r
    u = np.maximum(up + ur + beta * up * ur, 0.0)
    with np.errstate(divide="ignore"):  # U = 0: ln U = -inf, the fraction is exactly 0
        frac = expit(gamma * np.log(u))
    return e0 - emax * frac


def eleveld_bis(ce_p: np.ndarray, age: np.ndarray | float) -> np.ndarray:
    """BIS from propofol alone, Eleveld et al. BJA 2018 (arterial ke0 model).

    Ce50 = 3.08·exp(-0.00635·(age - 35)) ug/mL, BIS = 93·(1 - Ce^γ/(Ce50^γ + Ce^γ)) with
    γ = 1.89 below Ce50 and 1.47 above. (The BIS delay, 15 + exp(0.0517·age) s, is applied
    by the caller; see :class:`vdmadrl.physiology.patient.PatientCohort`.)
    """
    ce_p = np.asarray(ce_p, dtype=np.float64)
    ce50 = 3.08 * np.exp(-0.00635 * (np.asarray(age, dtype=np.float64) - 35.0))
    gamma = np.where(ce_p <= ce50, 1.89, 1.47)
    x = (ce_p / ce50) ** gamma
    return 93.0 * (1.0 - x / (1.0 + x))


# --------------------------------------------------------------------------------------
# Hemodynamics (Su et al. 2023)
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class HemoConstants:
    """Population constants of the Su et al. 2023 hemodynamic model, with scalings.

    Published values (Su H, Koomen JV, Eleveld DJ, Struys MMRF, Colin PJ. BJA
    2023;131:222, as read in AReS and AnaSim, ``docs/references.md`` §P3): ``kout``, ``fb``,
    ``k_tde``, ``tde_hr``, ``tde_sv``, ``hr_sv``, and every ``*_su`` coefficient.

    **[assumption]** Su's volunteers received no surgery and high concentrations; applied
    unchanged to surgical patients under TCI they give a ~45 % MAP fall. The scalings
    below (``tpr_prop_scale``, ``tpr_remi_scale``, ``sv_scale``) are this project's
    calibration so that the synthetic cohort's MAP falls 20-35 % after induction as in
    VitalDB (AnaSim made the same kind of change: propofol Emax_TPR -0.5, remifentanil
    TPR Emax at a quarter). Set them to 1 to get Su's model.

    Attributes (rates in 1/min, concentrations ug/mL and ng/mL):
        kout: turnover rate of TPR, SV* and HR*.
        fb: MAP feedback exponent (RMAP^-fb).
        k_tde: decay rate of the time-dependent (pre-induction stress) effects; the decay
            starts at induction here (Su: at the start of the study).
        tde_hr, tde_sv: TDE(0) as fractions of base HR and base SV.
        hr_sv: SV = (SV* + TDE_SV)·(1 - hr_sv·ln(HR/HR0)).
        emax_tpr_prop_su, c50_tpr_prop_su, gamma_tpr_prop_su, int_tpr_su, c50_tpr_remi_su:
            E_prop,TPR = (Emax + INT·Cr/(Cr + C50r))·Cp^γ/(C50^γ + Cp^γ).
        emax_tpr_remi_su: E_remi,TPR = Emax·Cr/(Cr + C50r) (on the TPR outflow).
        sv_prop_su, sv_prop_age_su, c50_sv_prop_su:
            E_prop,SV = sv_prop·exp(sv_prop_age·(age - 35))·Cp/(Cp + C50).
        sv_remi_a_su, sv_remi_b_su: E_remi,SV = (a + b·Cp/(Cp + c50_sv_prop))·Cr.
        hr_remi_a_su, hr_remi_b_su, c50_hr_prop_su: E_remi,HR = (a + b·Cp/(Cp + C50))·Cr.
        tpr_prop_scale, tpr_remi_scale, sv_scale: the calibration scalings above.
    """

    kout: float = 0.072
    fb: float = 0.661
    k_tde: float = 0.067
    tde_hr: float = 0.121
    tde_sv: float = 0.0899
    hr_sv: float = 0.312
    emax_tpr_prop_su: float = -0.778
    c50_tpr_prop_su: float = 3.21
    gamma_tpr_prop_su: float = 1.83
    int_tpr_su: float = 1.0
    c50_tpr_remi_su: float = 4.59
    emax_tpr_remi_su: float = -1.0
    sv_prop_su: float = -0.154
    sv_prop_age_su: float = 0.0333
    c50_sv_prop_su: float = 0.44
    sv_remi_a_su: float = 0.0581
    sv_remi_b_su: float = -0.212
    hr_remi_a_su: float = 0.0327
    hr_remi_b_su: float = -0.119
    c50_hr_prop_su: float = 0.196
    tpr_prop_scale: float = 0.55
    tpr_remi_scale: float = 0.35
    sv_scale: float = 0.5

    def awake_ratio(self, tde_frac: np.ndarray | float = 1.0) -> np.ndarray | float:
        """R* = MAP/MAP0 at the drug-free fixed point with the TDE at ``tde_frac`` of TDE(0).

        Solves R = y·(y + f·tde_hr)·(y + f·tde_sv)·(1 - hr_sv·ln(y + f·tde_hr)) with
        y = R^-fb (all three turnover states at base·R^-fb) by bisection; vectorized over
        ``tde_frac``. With ``f = 1`` (before induction) R* ≈ 1.06; with ``f = 0``, 1.
        """
        f = np.asarray(tde_frac, dtype=np.float64)
        lo, hi = np.full(f.shape, 0.5), np.full(f.shape, 2.0)
        for _ in range(60):
            r = 0.5 * (lo + hi)
            y = r**-self.fb
            g = y * (y + f * self.tde_hr) * (y + f * self.tde_sv) * (
                1 - self.hr_sv * np.log(y + f * self.tde_hr)) - r
            lo, hi = np.where(g > 0, r, lo), np.where(g > 0, hi, r)
        out = 0.5 * (lo + hi)
        return float(out) if out.ndim == 0 else out


class Hemodynamics:
    """The Su 2023 turnover model for ``B`` patients.

    States (``(B, 3)``): TPR (mmHg·min/mL), SV* (mL), HR* (/min). For a turnover state X
    (Su et al. 2023, eqs. for TPR, SV, HR):

        dTPR/dt = kout·base_TPR·RMAP^-FB·(1 + E_prop,TPR) - kout·TPR·(1 - E_remi,TPR)
        dSV*/dt = kout·base_SV ·RMAP^-FB·(1 + E_prop,SV)  - kout·SV* ·(1 - E_remi,SV)
        dHR*/dt = kout·base_HR ·RMAP^-FB                   - kout·HR* ·(1 - E_remi,HR)

    Outputs: HR = HR* + TDE_HR, SV = (SV* + TDE_SV)·(1 - 0.312·ln(HR/base_HR)),
    MAP = TPR·HR·SV, RMAP = MAP/(base_TPR·base_HR·base_SV).

    Per-patient arrays (``(B,)``): ``base_tpr``, ``base_sv``, ``base_hr``, ``c50_tpr_prop``
    (ug/mL), ``remi_tpr`` (multiplier of E_remi,TPR), ``remi_hr`` and ``remi_sv``
    (multipliers of E_remi,HR and E_remi,SV), ``age`` (years).

    Integrated by Heun's method (explicit trapezoid) with the plasma concentrations at both
    ends of the step; the turnover is slow (kout = 0.072/min), so a 30-s step differs
    from 1-s steps by well under 1 mmHg (tested).
    """

    def __init__(self, *, base_tpr: np.ndarray, base_sv: np.ndarray, base_hr: np.ndarray,
                 c50_tpr_prop: np.ndarray, remi_tpr: np.ndarray, remi_hr: np.ndarray,
                 remi_sv: np.ndarray, age: np.ndarray,
                 constants: HemoConstants | None = None) -> None:
        self.c = constants or HemoConstants()
        self.base = np.ascontiguousarray(np.stack([base_tpr, base_sv, base_hr], axis=1),
                                         dtype=np.float64)
        self.map0 = base_tpr * base_sv * base_hr
        self.c50_tpr_prop = np.ascontiguousarray(c50_tpr_prop, dtype=np.float64)
        self.remi_tpr = np.ascontiguousarray(remi_tpr, dtype=np.float64)
        self.remi_hr = np.ascontiguousarray(remi_hr, dtype=np.float64)
        self.remi_sv = np.ascontiguousarray(remi_sv, dtype=np.float64)
        self.sv_age = np.ascontiguousarray(np.exp(
            self.c.sv_prop_age_su * (np.asarray(age, dtype=np.float64) - 35.0)))
        c = self.c
        self._inv_c50_tpr_prop = 1.0 / self.c50_tpr_prop
        self._k_prop_sv = c.sv_scale * c.sv_prop_su * self.sv_age
        self._k_remi_tpr = c.tpr_remi_scale * self.remi_tpr * c.emax_tpr_remi_su
        self._k_remi_sv = c.sv_scale * self.remi_sv


    def awake_state(self, tde_frac: np.ndarray | float = 1.0) -> np.ndarray:
        """The drug-free steady state, ``(B, 3)``, with the TDE at ``tde_frac`` (``(B,)`` or
        scalar; 1 = full pre-induction stress)."""
        y = np.broadcast_to(self.c.awake_ratio(tde_frac), (self.base.shape[0],)) ** -self.c.fb
        return self.base * y[:, None]

    def effects(self, cp_p: np.ndarray, cp_r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Drug effects at plasma concentrations ``cp_p`` (ug/mL), ``cp_r`` (ng/mL).

        Returns ``kin`` = (1 + E_prop,TPR, 1 + E_prop,SV, 1) and ``kout`` = (1 - E_remi,TPR,
        1 - E_remi,SV, 1 - E_remi,HR), each ``(B, 3)``; the outflow factors are kept >= 0.05
        so that a state cannot grow without bound.
        """
        c = self.c
        cp_p = np.maximum(cp_p, 0.0)
        cp_r = np.maximum(cp_r, 0.0)
        fr = cp_r / (cp_r + c.c50_tpr_remi_su)
        xg = (cp_p * self._inv_c50_tpr_prop) ** c.gamma_tpr_prop_su
        h_sv = cp_p / (cp_p + c.c50_sv_prop_su)
        h_hr = cp_p / (cp_p + c.c50_hr_prop_su)
        kin = np.empty((cp_p.shape[0], 3))
        kout = np.empty((cp_p.shape[0], 3))
        kin[:, 0] = 1.0 + c.tpr_prop_scale * (c.emax_tpr_prop_su + c.int_tpr_su * fr) * xg / (
            1.0 + xg)
        kin[:, 1] = 1.0 + self._k_prop_sv * h_sv
        kin[:, 2] = 1.0
        kout[:, 0] = 1.0 - self._k_remi_tpr * fr
        kout[:, 1] = 1.0 - self._k_remi_sv * (c.sv_remi_a_su + c.sv_remi_b_su * h_sv) * cp_r
        kout[:, 2] = 1.0 - self.remi_hr * (c.hr_remi_a_su + c.hr_remi_b_su * h_hr) * cp_r
        np.maximum(kout, 0.05, out=kout)
        return kin, kout

    def outputs(self, x: np.ndarray, tde_frac: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """MAP (mmHg) and HR (/min) of states ``x`` ``(B, 3)``; ``tde_frac`` ``(B,)`` in [0, 1]."""
        c = self.c
        hr = x[:, 2] + c.tde_hr * self.base[:, 2] * tde_frac
        sv = (x[:, 1] + c.tde_sv * self.base[:, 1] * tde_frac) * (
            1 - c.hr_sv * np.log(np.maximum(hr, 1.0) / self.base[:, 2]))
        return x[:, 0] * hr * sv, hr

    def derivative(self, x: np.ndarray, cp_p: np.ndarray, cp_r: np.ndarray,
                   tde_frac: np.ndarray) -> np.ndarray:
        """dx/dt in units per second, ``(B, 3)``."""
        return self._derivative(x, self.effects(cp_p, cp_r), tde_frac)

    def _derivative(self, x: np.ndarray, eff: tuple[np.ndarray, np.ndarray],
                    tde_frac: np.ndarray) -> np.ndarray:
        kin, kout = eff
        mbp, _ = self.outputs(x, tde_frac)
        fbk = np.maximum(mbp / self.map0, 0.05) ** -self.c.fb
        k = self.c.kout / 60.0
        return k * (self.base * fbk[:, None] * kin - x * kout)

    def step(self, x: np.ndarray, dt_s: float, cp_p0: np.ndarray, cp_r0: np.ndarray,
             cp_p1: np.ndarray, cp_r1: np.ndarray, tde0: np.ndarray,
             tde1: np.ndarray) -> np.ndarray:
        """One Heun step of ``dt_s`` seconds; ``*0`` at the start, ``*1`` at the end."""
        return self.step_effects(x, dt_s, self.effects(cp_p0, cp_r0),
                                 self.effects(cp_p1, cp_r1), tde0, tde1)

    def step_effects(self, x: np.ndarray, dt_s: float | np.ndarray, eff0: tuple[np.ndarray, np.ndarray],
                     eff1: tuple[np.ndarray, np.ndarray], tde0: np.ndarray,
                     tde1: np.ndarray) -> np.ndarray:
        """:meth:`step` with the :meth:`effects` at both ends already computed (a caller
        stepping repeatedly reuses the end of one step as the start of the next); ``dt_s`` a
        float or ``(B, 1)`` (a step length per patient)."""
        d0 = self._derivative(x, eff0, tde0)
        d1 = self._derivative(x + dt_s * d0, eff1, tde1)
        return x + 0.5 * dt_s * (d0 + d1)


# --------------------------------------------------------------------------------------
# Stimulation
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class StimulusEvents:
    """Noxious stimuli of ``B`` cases, padded to ``E`` events each: arrays ``(B, E)``.

    Each event is a plateau of ``amplitude`` from ``onset_s`` for ``duration_s`` seconds,
    reached with time constant ``tau_on_s`` and left with ``tau_off_s``; padding events
    have amplitude 0. **[assumption]**: shapes and sizes are this project's, after the
    profiles of ``docs/references.md`` §P5 (intubation pulse recovering over ~5 min,
    sustained surgery, random surgical events).
    """

    onset_s: np.ndarray
    duration_s: np.ndarray
    amplitude: np.ndarray
    tau_on_s: np.ndarray
    tau_off_s: np.ndarray

    def __post_init__(self) -> None:
        arrays = {f.name: np.atleast_2d(np.asarray(getattr(self, f.name), np.float64))
                  for f in fields(self)}
        shapes = {a.shape for a in arrays.values()}
        if len(shapes) != 1:
            raise ValueError(f"StimulusEvents arrays must share one (B, E) shape, got {shapes}")
        for name, a in arrays.items():
            object.__setattr__(self, name, a)
        if np.any(self.tau_on_s <= 0) or np.any(self.tau_off_s <= 0):
            raise ValueError("StimulusEvents time constants must be > 0 s")
        if np.any(self.duration_s < 0) or np.any(self.amplitude < 0):
            raise ValueError("StimulusEvents durations and amplitudes must be >= 0")

    def __len__(self) -> int:
        return int(self.onset_s.shape[0])

    def take(self, idx: np.ndarray | slice) -> StimulusEvents:
        """The events of the cases ``idx``."""
        return StimulusEvents(**{f.name: getattr(self, f.name)[idx] for f in fields(self)})


def stimulus_intensity(ev: StimulusEvents, t_s: float | np.ndarray) -> np.ndarray:
    """Total stimulus intensity ``S(t) >= 0`` of every case at time ``t_s``, ``(B,)``.

    Each event contributes ``A·(1 - exp(-(t - t0)/τon))`` during its plateau and
    ``A·(1 - exp(-d/τon))·exp(-(t - t0 - d)/τoff)`` afterwards: a closed form in t, so
    every step length sees the same S(t).
    """
    t = np.asarray(t_s, dtype=np.float64)
    t = t[..., None] if t.ndim == 1 else t
    tau = np.maximum(t - ev.onset_s, 0.0)
    on = tau < ev.duration_s
    rise = 1.0 - np.exp(-np.minimum(tau, ev.duration_s) / ev.tau_on_s)
    fall = np.where(on, 1.0, np.exp(-(tau - ev.duration_s) / ev.tau_off_s))
    return (ev.amplitude * rise * fall).sum(axis=-1)


def opioid_blockade(ce_r: np.ndarray, c50: np.ndarray | float, gamma: float = 2.0,
                    max_block: np.ndarray | float = 1.0) -> np.ndarray:
    """Fraction of a stimulus response blocked by remifentanil,
    ``max_block·Ce^γ/(Ce^γ + C50^γ)``.

    **[assumption]** a sigmoid in the true remifentanil effect site, in the spirit of
    Bouillon's hierarchical model of tolerance to laryngoscopy (remifentanil removes the
    stimulus before propofol acts on what is left), C50 ~2 ng/mL; ``max_block`` < 1 leaves
    a part that no opioid dose removes (AnaSim keeps a tonic surgical SVR rise that
    anaesthetics do not block).
    """
    x = np.maximum(np.asarray(ce_r, dtype=np.float64), 0.0) ** gamma
    return np.asarray(max_block, dtype=np.float64) * x / (
        x + np.asarray(c50, dtype=np.float64) ** gamma)


# --------------------------------------------------------------------------------------
# Body temperature and ventilator rate
# --------------------------------------------------------------------------------------


def body_temperature(
    t_s: float | np.ndarray, *, probe_on_s: np.ndarray, t_probe0: np.ndarray, t_eq: np.ndarray,
    tau_probe_s: np.ndarray, drift_per_h: np.ndarray,
) -> np.ndarray:
    """Temperature probe reading, degC, ``(B,)``. **[assumption]**, calibrated to VitalDB.

    Before ``probe_on_s`` (probe not yet in place) it reads ``t_probe0`` (33-35.5 degC);
    afterwards it warms up with time constant ``tau_probe_s`` towards a core temperature
    that starts at ``t_eq`` (median 36.3 degC: AnaSim's median equilibrated temperature
    of 360 VitalDB cases) and falls by ``drift_per_h`` (median 0.2 degC/h, redistribution
    hypothermia; AnaSim measured -0.17 degC at 30 min and -0.24 degC at 60 min):

        BT(t) = core(t) - (core(t) - t_probe0)·exp(-(t - probe_on)/tau_probe),
        core(t) = t_eq - drift_per_h·(t - probe_on)/3600.
    """
    since = np.maximum(t_s - probe_on_s, 0.0)
    core = t_eq - drift_per_h * since / 3600.0
    bt = core - (core - t_probe0) * np.exp(-since / tau_probe_s)
    return np.where(t_s < probe_on_s, t_probe0, bt)


def ventilator_rr(t_s: float | np.ndarray, *, on_s: np.ndarray, off_s: np.ndarray,
                  change_s: np.ndarray, rr_set: np.ndarray) -> np.ndarray:
    """Ventilator rate setting, /min, ``(B,)``: 0 before ``on_s`` and from ``off_s``.

    ``rr_set`` ``(B, K + 1)`` are the successive settings and ``change_s`` ``(B, K)`` the
    (sorted) times of the changes, ``inf`` when unused. **[assumption]**: VitalDB's
    ventilated RR is a setting of 10-14 /min with rare changes (``docs/references.md`` §V3).
    """
    rr_set = np.asarray(rr_set)
    t = np.asarray(t_s, dtype=np.float64)
    k = (np.asarray(change_s) <= (t[:, None] if t.ndim else t)).sum(axis=1)
    rr = rr_set[np.arange(rr_set.shape[0]), k]
    return np.where((t_s >= on_s) & (t_s < off_s), rr, 0.0)


# --------------------------------------------------------------------------------------
# Noise
# --------------------------------------------------------------------------------------


def ou_step(x: np.ndarray, dt_s: float, tau_s: np.ndarray | float, sd: np.ndarray | float,
            z: np.ndarray) -> np.ndarray:
    """Exact step of a zero-mean Ornstein-Uhlenbeck process (continuous-time AR(1)).

    x(t + dt) = x(t)·ρ + sd·sqrt(1 - ρ²)·z with ρ = exp(-dt/τ) and z ~ N(0, 1): the
    stationary SD is ``sd`` and the autocorrelation exp(-lag/τ) for every step length.
    """
    rho = np.exp(-dt_s / np.asarray(tau_s, dtype=np.float64))
    return x * rho + np.asarray(sd, dtype=np.float64) * np.sqrt(1.0 - rho**2) * z


@dataclass(frozen=True)
class SmoothedOU:
    """A zero-mean OU process ``x`` (SD ``sd``, time constant ``tau_s``) seen through a
    first-order smoothing filter ``y`` (time constant ``smooth_s``), exactly discretized.

    dx = -x/τ dt + sd·sqrt(2/τ) dW and dy = (x - y)/τ_f dt. This is the BIS monitor's noise:
    the raw index ``x`` fluctuates from one EEG epoch to the next and the monitor displays a
    smoothed index (BIS monitors average over a selectable 10/15/30-s window, 15 s by
    default **[unverified]**: manufacturer's documentation; ``docs/references.md`` §P5 lists the
    smoothing among the BIS measurement effects). A moving average of width W is modelled by
    its first-order equivalent τ_f = W; the drug signal itself is not filtered again here,
    because the Eleveld BIS delay was fitted on the displayed (already smoothed) BIS.

    Stationary moments: var x = sd², cov(x, y) = var y = sd²·τ/(τ + τ_f), so the displayed SD
    is ``sd·sqrt(τ/(τ + τ_f))``; the displayed autocorrelation at lag h is
    (τ·e^(-h/τ) - τ_f·e^(-h/τ_f))/(τ - τ_f). With ``smooth_s = 0`` ``y = x`` (plain OU).

    Attributes:
        sd, tau_s, smooth_s: ``(B,)`` arrays (or scalars) of the raw noise SD, its time
            constant (s) and the smoothing time constant (s, >= 0).
    """

    sd: np.ndarray
    tau_s: np.ndarray
    smooth_s: np.ndarray

    def __post_init__(self) -> None:
        for name in ("sd", "tau_s", "smooth_s"):
            object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=np.float64))
        if np.any(self.tau_s <= 0) or np.any(self.smooth_s < 0) or np.any(self.sd < 0):
            raise ValueError("SmoothedOU needs tau_s > 0, smooth_s >= 0 and sd >= 0")

    @property
    def displayed_var_fraction(self) -> np.ndarray:
        """var y / sd² = τ/(τ + τ_f)."""
        return self.tau_s / (self.tau_s + self.smooth_s)

    def stationary(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A stationary draw ``(x, y)`` from two standard-normal arrays ``z = (z0, z1)``."""
        r = self.displayed_var_fraction
        x = self.sd * z[0]
        y = r * x + self.sd * np.sqrt(r * (1.0 - r)) * z[1]
        return x, y

    def coefficients(self, dt_s: float) -> tuple[np.ndarray, ...]:
        """``(a, c, b, l11, l21, l22)``: x' = a·x + l11·z0, y' = c·x + b·y + l21·z0 + l22·z1.

        The transition is exp(F·dt) of F = [[-1/τ, 0], [1/τ_f, -1/τ_f]]; the step covariance
        Q = P - A·P·Aᵀ (P the stationary covariance) and (l11, l21, l22) its Cholesky factor.
        """
        dt = float(dt_s)
        tau, tf = np.broadcast_arrays(self.tau_s, self.smooth_s)
        a = np.exp(-dt / tau)
        smooth = tf > 0
        tf_safe = np.where(smooth, tf, 1.0)
        b = np.where(smooth, np.exp(-dt / tf_safe), 0.0)
        near = np.abs(tau - tf) < 1e-9 * tau
        c = np.where(near, dt / tf_safe * b, tau * (a - b) / np.where(near, 1.0, tau - tf))
        c = np.where(smooth, c, a)
        var = self.sd**2
        r = self.displayed_var_fraction
        q11 = var * (1.0 - a**2)
        q21 = var * (r - a * (c + r * b))
        q22 = var * (r - (c**2 + 2.0 * c * b * r + b**2 * r))
        l11 = np.sqrt(q11)
        l21 = np.where(l11 > 0, q21 / np.where(l11 > 0, l11, 1.0), 0.0)
        l22 = np.sqrt(np.maximum(q22 - l21**2, 0.0))
        return a, c, b, l11, l21, l22

    @staticmethod
    def step(x: np.ndarray, y: np.ndarray, coef: tuple[np.ndarray, ...],
             z0: np.ndarray, z1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One exact step with :meth:`coefficients` ``coef``; returns ``(x', y')``."""
        a, c, b, l11, l21, l22 = coef
        return a * x + l11 * z0, c * x + b * y + l21 * z0 + l22 * z1
