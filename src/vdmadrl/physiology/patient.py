"""A cohort of true patients: covariates plus sampled inter-individual variability (IIV).

The synthetic VitalDB generates every case from a *true patient* whose PK/PD differs from
the pump's nominal model (``docs/references.md`` §P6): the pump shows Schnider/Minto CP/CE on
the covariates, the patient responds with Eleveld PK plus sampled IIV, an individual Bouillon
BIS surface and an individual Su hemodynamic model. That mismatch is what a learned
simulator fitted on the cohort must cope with.

Covariates (:func:`sample_covariates`), per department from ``cohort_summary.json``
(VitalDB: Lee HC et al. Sci Data 2022;9:279, doi:10.1038/s41597-022-01411-5, CC BY-NC-SA
4.0; see ``vdmadrl/resources/COHORT_SUMMARY_README.md``):

* age, weight and height through a Gaussian copula with the summary's correlation matrix
  and each variable's quantile marginal (:class:`~vdmadrl.physiology.timeline.
  QuantileDistribution`); the summary's Pearson correlations are used as the copula's
  normal-score correlations (they differ by < 0.02 for near-normal marginals);
* sex from a latent score ``z_height + 0.5·ε`` thresholded at the summary's male fraction,
  so that men are taller (the summary gives no per-sex statistics; Korean adults differ by
  ~13 cm, and this gives ~12 cm); **[assumption]**;
* ASA class from a latent ``0.5·z_age + 0.87·ε`` cut at the summary's ASA proportions, so
  older patients have higher classes; **[assumption]**.

IIV: log-normal, θ_i = θ_typical(covariates)·exp(η_i), η_i ~ N(0, ω²), independent. The
``omega`` column of :data:`PARAMETERS` is what is used, derived from the published numbers
by the stated reading:

* ``omega2``: the published number is ω² (a variance of η): ω = sqrt(value);
* ``cv``: the published number is a CV: ω = sqrt(ln(1 + CV²));
* ``assumption``: no published IIV; the ω is this project's.

Then two project rules, both in :class:`CohortConfig`: PK ω are multiplied by
``pk_omega_scale`` = 0.5 (Eleveld's ω were estimated across children, the obese and the
elderly, and AnaSim halves them to match VitalDB), and every ω is capped at ``omega_cap`` =
0.45, so that every parameter's 1-99 % range stays within 0.35-2.85x its typical value
(tested). Which parameters hit the cap is said in :data:`PARAMETERS`.

A cohort round-trips through a pandas DataFrame (:meth:`PatientCohort.to_frame`,
:meth:`PatientCohort.from_frame`): one row per patient, covariates plus every parameter
in :data:`PARAMETERS` plus the model names; that is enough to simulate the patient again
under any dosing (with a :class:`~vdmadrl.physiology.simulate.Scenario` for the case's
events).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd
from scipy.special import ndtr, ndtri

from vdmadrl.physiology.covariates import Covariates
from vdmadrl.physiology.pd import HemoConstants, Hemodynamics
from vdmadrl.physiology.pk import PKParams, PKSystem, pk_params
from vdmadrl.physiology.timeline import QuantileDistribution, department_summary

__all__ = [
    "PARAMETERS",
    "CohortConfig",
    "ParamSpec",
    "PatientCohort",
    "sample_cohort",
    "sample_covariates",
    "true_patients",
]


@dataclass(frozen=True)
class ParamSpec:
    """One true-patient parameter.

    Attributes:
        name: column name in :meth:`PatientCohort.to_frame`.
        unit: its unit.
        typical: how the typical value is computed (covariate model and source).
        published: the published IIV number (``nan`` where there is none).
        reading: how ``published`` is read: "omega2", "cv" or "assumption".
        kind: "pk" (scaled by ``pk_omega_scale``) or "pd".
    """

    name: str
    unit: str
    typical: str
    published: float
    reading: str
    kind: str

    def omega(self, config: CohortConfig) -> float:
        """The ω (SD of η) used, after the reading, the PK scaling and the cap."""
        if self.reading == "omega2":
            w = float(np.sqrt(self.published))
        elif self.reading == "cv":
            w = float(np.sqrt(np.log1p(self.published**2)))
        elif self.reading == "assumption":
            w = float(self.published)
        else:
            raise ValueError(f"unknown IIV reading {self.reading!r} for {self.name}")
        if self.kind == "pk":
            w *= config.pk_omega_scale
        return min(w, config.omega_cap)


_EL18 = "Eleveld 2018 (BJA 120:942) arterial, with opioids; IIV Table 2 read as ω² (PAS)"
_EL17 = "Eleveld 2017 (Anesthesiology 126:1005); IIV read as ω² (PAS)"

PARAMETERS: tuple[ParamSpec, ...] = (
    # --- propofol PK (true): Eleveld 2018 ---
    ParamSpec("ppf_v1", "L", _EL18, 0.610, "omega2", "pk"),
    ParamSpec("ppf_v2", "L", _EL18, 0.565, "omega2", "pk"),
    ParamSpec("ppf_v3", "L", _EL18, 0.597, "omega2", "pk"),
    ParamSpec("ppf_cl1", "L/min", _EL18, 0.265, "omega2", "pk"),
    ParamSpec("ppf_cl2", "L/min", _EL18, 0.346, "omega2", "pk"),
    ParamSpec("ppf_cl3", "L/min", _EL18, 0.209, "omega2", "pk"),
    ParamSpec("ppf_ke0", "1/min", _EL18, 0.702, "omega2", "pk"),
    # --- remifentanil PK (true): Eleveld 2017 ---
    ParamSpec("rftn_v1", "L", _EL17, 0.104, "omega2", "pk"),
    ParamSpec("rftn_v2", "L", _EL17, 0.115, "omega2", "pk"),
    ParamSpec("rftn_v3", "L", _EL17, 0.810, "omega2", "pk"),
    ParamSpec("rftn_cl1", "L/min", _EL17, 0.0197, "omega2", "pk"),
    ParamSpec("rftn_cl2", "L/min", _EL17, 0.0547, "omega2", "pk"),
    ParamSpec("rftn_cl3", "L/min", _EL17, 0.285, "omega2", "pk"),
    ParamSpec("rftn_ke0", "1/min", _EL17 + "; capped", 1.26, "omega2", "pk"),
    # --- BIS (Bouillon 2004 surface) ---
    ParamSpec("bis_c50p", "ug/mL", "Bouillon 2004 C50p 4.47 x c50p_scale (0.9, calibration) x "
              "exp(c50p_age_slope·(age-35)) [age term: Eleveld 2018 Ce50 ageing]; CV 18.2 %",
              0.182, "cv", "pd"),
    ParamSpec("bis_c50r", "ng/mL", "Bouillon 2004 C50r 19.3; CV 88.8 %, capped", 0.888, "cv",
              "pd"),
    ParamSpec("bis_gamma", "-", "Bouillon 2004 γ 1.43; CV 30.4 %", 0.304, "cv", "pd"),
    ParamSpec("bis_e0", "BIS", "awake BIS 95 [assumption; Bouillon E0 97.4, Eleveld 93]; "
              "Emax = E0", 0.02, "assumption", "pd"),
    ParamSpec("bis_lag_s", "s", "BIS delay 15 + exp(0.0517·age) s (Eleveld 2018), used as the "
              "time constant of a first-order lag of Ce", 0.2, "assumption", "pd"),
    # --- hemodynamics (Su 2023) ---
    ParamSpec("hemo_map_awake", "mmHg", "pre-induction MAP 95 + 0.3·(age-58) [assumption, "
              "VitalDB expectation 90-100]", 0.12, "assumption", "pd"),
    ParamSpec("hemo_hr_awake", "/min", "pre-induction HR 75 - 0.15·(age-58) [assumption]", 0.14,
              "assumption", "pd"),
    ParamSpec("hemo_sv_awake", "mL", "pre-induction SV 70 mL [assumption]; ω from Su base SV "
              "ω² 0.0328", 0.0328, "omega2", "pd"),
    ParamSpec("hemo_c50_tpr_prop", "ug/mL", "Su 2023 EC50 TPR,prop 3.21; ω² 0.44, capped", 0.44,
              "omega2", "pd"),
    ParamSpec("hemo_remi_tpr", "-", "multiplier of Su's E_remi,TPR, 1; Su's additive ω² 0.449 "
              "on Emax read as a log-normal ω, capped", 0.449, "omega2", "pd"),
    ParamSpec("hemo_remi_hr", "-", "multiplier of Su's E_remi,HR, 1 [assumption: Su's additive "
              "IIV on the slope would cross zero]", 0.3, "assumption", "pd"),
    ParamSpec("hemo_remi_sv", "-", "multiplier of Su's E_remi,SV, 1 [assumption, as above]", 0.3,
              "assumption", "pd"),
    # --- stimulation responses [assumption] ---
    ParamSpec("stim_bis", "-", "arousal per unit stimulus (U -> U/(1 + g·S)), 0.45", 0.3,
              "assumption", "pd"),
    ParamSpec("stim_map", "-", "fractional MAP rise per unit stimulus, 0.3", 0.3, "assumption",
              "pd"),
    ParamSpec("stim_hr", "/min", "HR rise per unit stimulus, 14 /min", 0.3, "assumption", "pd"),
    ParamSpec("stim_c50r", "ng/mL", "remifentanil Ce blocking half the response, 2.0", 0.3,
              "assumption", "pd"),
    # --- measurement noise [assumption] ---
    ParamSpec("bis_noise_sd", "BIS", "SD of the raw BIS OU noise, 4 (published: 3-5)", 0.2,
              "assumption", "pd"),
)
"""Every sampled true-patient parameter; ``PatientCohort.params`` has one ``(B,)`` array each."""

PARAM_NAMES: tuple[str, ...] = tuple(p.name for p in PARAMETERS)
_SPEC = {p.name: p for p in PARAMETERS}
_PK_NAMES = ("v1", "v2", "v3", "cl1", "cl2", "cl3", "ke0")


@dataclass(frozen=True)
class CohortConfig:
    """How true patients are made from covariates.

    Attributes:
        ppf_model: true propofol PK ("eleveld"; any of ``PPF_MODELS``).
        rftn_model: true remifentanil PK ("eleveld" or "minto").
        pk_omega_scale: factor on every PK ω (module docstring).
        omega_cap: upper bound on every ω.
        c50p_age_slope: ageing of propofol C50 per year from 35 y (Eleveld 2018: -0.00635).
        c50p_scale: **[assumption]** calibration factor on the typical C50p, so that the
            synthetic clinician's maintenance BIS and doses match VitalDB (1 = Bouillon).
        e0, stim_bis, stim_map, stim_hr, stim_c50r, bis_noise_sd: typical values.
        stim_max_block: the largest fraction of a stimulus response remifentanil can block.
        c50p_drift_sd, c50p_drift_tau_s: slow intra-patient Ornstein-Uhlenbeck drift of
            ln C50p (``docs/references.md`` §P4 suggests SD ~0.1, τ 20-40 min).
            **[assumption]** SD 0.2, τ 20 min: with the monitor's smoothing the displayed BIS
            is quieter, and this drift keeps the time in BIS 40-60 of manual TCI (`data synth
            --report`, 200 General cases: median 0.75 [IQR 0.61-0.90]; Besch 2021 manual arm
            74 [54-81] %, Liu 2006 70 ± 21 %) where SD 0.1, τ 30 min gives 0.86.
        bis_noise_tau_s: time constant of the raw BIS noise (10-30 s, ``docs/references.md`` §P5).
        bis_smoothing_s: the BIS monitor's display smoothing (s; 0 = none): the displayed
            noise SD is ``bis_noise_sd·sqrt(τ/(τ + smoothing))`` = 3.0 by default, the
            value of ``docs/references.md`` §P5 (:class:`~vdmadrl.physiology.pd.SmoothedOU`).
        mbp_noise_sd, hr_noise_sd, vital_noise_tau_s: noise of MAP (mmHg) and HR (/min).
        hemo: population constants of the hemodynamic model.
    """

    ppf_model: str = "eleveld"
    rftn_model: str = "eleveld"
    pk_omega_scale: float = 0.5
    omega_cap: float = 0.45
    c50p_age_slope: float = -0.00635
    c50p_scale: float = 0.9
    e0: float = 95.0
    stim_bis: float = 0.45
    stim_map: float = 0.3
    stim_hr: float = 14.0
    stim_c50r: float = 2.0
    stim_max_block: float = 0.7
    bis_noise_sd: float = 4.0
    bis_noise_tau_s: float = 20.0
    bis_smoothing_s: float = 15.0
    c50p_drift_sd: float = 0.2
    c50p_drift_tau_s: float = 1200.0
    mbp_noise_sd: float = 1.5
    hr_noise_sd: float = 1.0
    vital_noise_tau_s: float = 30.0
    hemo: HemoConstants = field(default_factory=HemoConstants)

    def omegas(self) -> dict[str, float]:
        """The ω used for every parameter."""
        return {p.name: p.omega(self) for p in PARAMETERS}


# --------------------------------------------------------------------------------------
# The cohort
# --------------------------------------------------------------------------------------

_CONST_COLUMNS = ("bis_noise_tau_s", "bis_smoothing_s", "c50p_drift_sd", "c50p_drift_tau_s",
                  "mbp_noise_sd", "hr_noise_sd", "vital_noise_tau_s", "stim_max_block")
_LEGACY_DEFAULTS = {"bis_smoothing_s": 0.0}
"""Columns added after a cohort format was in use, with the value older files meant."""


@dataclass(frozen=True, eq=False)
class PatientCohort:
    """``B`` true patients.

    Attributes:
        covariates: age, weight, height, sex.
        params: one ``(B,)`` float array per name in :data:`PARAMETERS`, plus the per-patient
            constants ``bis_noise_tau_s``, ``bis_smoothing_s``, ``c50p_drift_sd``,
            ``c50p_drift_tau_s``, ``mbp_noise_sd``, ``hr_noise_sd``, ``vital_noise_tau_s``,
            ``stim_max_block``.
        department: ``(B,)`` "general" / "thoracic" (or any label).
        asa: ``(B,)`` ASA physical status (float, as in VitalDB's table).
        ppf_model, rftn_model: the true PK models the ``ppf_*``/``rftn_*`` values belong to.
        hemo: the hemodynamic population constants.
    """

    covariates: Covariates
    params: Mapping[str, np.ndarray]
    department: np.ndarray
    asa: np.ndarray
    ppf_model: str = "eleveld"
    rftn_model: str = "eleveld"
    hemo: HemoConstants = field(default_factory=HemoConstants)

    def __post_init__(self) -> None:
        n = len(self.covariates)
        missing = [k for k in (*PARAM_NAMES, *_CONST_COLUMNS) if k not in self.params]
        if missing:
            raise ValueError(f"PatientCohort is missing parameters {missing}")
        params = {}
        for k, v in self.params.items():
            a = np.asarray(v, dtype=np.float64)
            if a.shape != (n,):
                raise ValueError(f"parameter {k} has shape {a.shape}, expected ({n},)")
            if not np.all(np.isfinite(a)):
                raise ValueError(f"parameter {k} has non-finite values")
            params[k] = a
        object.__setattr__(self, "params", params)
        object.__setattr__(self, "department", np.asarray(self.department, dtype=object)
                           .reshape(n) if np.ndim(self.department) else
                           np.full(n, self.department, dtype=object))
        object.__setattr__(self, "asa", np.broadcast_to(
            np.asarray(self.asa, dtype=np.float64), (n,)).copy())

    def __len__(self) -> int:
        return len(self.covariates)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.params[name]

    def pk(self, drug: str) -> PKParams:
        """True PK parameters of "propofol" or "remifentanil"."""
        prefix = {"propofol": "ppf", "remifentanil": "rftn"}.get(drug)
        if prefix is None:
            raise ValueError(f"drug must be 'propofol' or 'remifentanil', got {drug!r}")
        return PKParams(**{k: self.params[f"{prefix}_{k}"] for k in _PK_NAMES})

    def pk_systems(self) -> tuple[PKSystem, PKSystem]:
        """True propofol and remifentanil systems, each with the BIS lag as a fifth state."""
        lag = self.params["bis_lag_s"]
        return (PKSystem(self.pk("propofol"), lag_s=lag),
                PKSystem(self.pk("remifentanil"), lag_s=lag))

    def hemodynamics(self) -> Hemodynamics:
        """The patients' hemodynamic model (baselines from the awake values)."""
        c = self.hemo
        y = c.awake_ratio() ** -c.fb
        hr_a, sv_a, map_a = (self.params[k] for k in
                             ("hemo_hr_awake", "hemo_sv_awake", "hemo_map_awake"))
        base_hr = hr_a / (y + c.tde_hr)
        base_sv = sv_a / ((y + c.tde_sv) * (1 - c.hr_sv * np.log(y + c.tde_hr)))
        base_tpr = map_a / (y * hr_a * sv_a)
        return Hemodynamics(
            base_tpr=base_tpr, base_sv=base_sv, base_hr=base_hr,
            c50_tpr_prop=self.params["hemo_c50_tpr_prop"],
            remi_tpr=self.params["hemo_remi_tpr"], remi_hr=self.params["hemo_remi_hr"],
            remi_sv=self.params["hemo_remi_sv"], age=self.covariates.age, constants=c,
        )

    def take(self, idx: np.ndarray | slice) -> PatientCohort:
        """The patients ``idx``."""
        return PatientCohort(
            covariates=self.covariates.take(idx),
            params={k: v[idx] for k, v in self.params.items()},
            department=self.department[idx], asa=self.asa[idx], ppf_model=self.ppf_model,
            rftn_model=self.rftn_model, hemo=self.hemo,
        )

    # ------------------------------------------------------------------ DataFrame

    def to_frame(self) -> pd.DataFrame:
        """One row per patient: covariates, ``asa``, ``department``, every parameter, the
        model names, and the hemodynamic constants as ``hemoc_<name>`` columns."""
        cov = self.covariates
        data: dict[str, Any] = {
            "age": cov.age, "sex": cov.sex, "weight": cov.weight, "height": cov.height,
            "asa": self.asa, "department": pd.array(self.department.astype(str),
                                                    dtype="string"),
        }
        data.update({k: self.params[k] for k in (*PARAM_NAMES, *_CONST_COLUMNS)})
        data["ppf_model"] = pd.array([self.ppf_model] * len(self), dtype="string")
        data["rftn_model"] = pd.array([self.rftn_model] * len(self), dtype="string")
        for f in HemoConstants.__dataclass_fields__:
            data[f"hemoc_{f}"] = np.full(len(self), getattr(self.hemo, f), dtype=np.float64)
        return pd.DataFrame(data)

    @classmethod
    def from_frame(cls, df: pd.DataFrame) -> PatientCohort:
        """Inverse of :meth:`to_frame` (extra columns are ignored).

        A frame written before a column of ``_LEGACY_DEFAULTS`` existed gets that column's
        old meaning (cohorts simulated before the BIS display smoothing have none).
        """
        df = df.assign(**{k: v for k, v in _LEGACY_DEFAULTS.items() if k not in df.columns})
        need = ["age", "sex", "weight", "height", "asa", "department", "ppf_model",
                "rftn_model", *PARAM_NAMES, *_CONST_COLUMNS]
        missing = [c for c in need if c not in df.columns]
        if missing:
            raise ValueError(f"true-patient frame lacks columns {missing}")
        for col in ("ppf_model", "rftn_model"):
            if df[col].nunique() > 1:
                raise ValueError(f"column {col} must hold one model for the whole cohort")
        hemo_kw = {}
        for f in HemoConstants.__dataclass_fields__:
            col = f"hemoc_{f}"
            if col in df.columns:
                vals = df[col].to_numpy(dtype=np.float64)
                if len(vals) and np.any(vals != vals[0]):
                    raise ValueError(f"column {col} must be constant over the cohort")
                if len(vals):
                    hemo_kw[f] = float(vals[0])
        cov = Covariates(age=df["age"].to_numpy(np.float64), weight=df["weight"].to_numpy(
            np.float64), height=df["height"].to_numpy(np.float64),
            sex=df["sex"].to_numpy(np.float64))
        first = (lambda c: str(df[c].iloc[0])) if len(df) else (lambda c: "eleveld")
        return cls(
            covariates=cov,
            params={k: df[k].to_numpy(np.float64) for k in (*PARAM_NAMES, *_CONST_COLUMNS)},
            department=df["department"].astype(str).to_numpy(dtype=object),
            asa=df["asa"].to_numpy(np.float64), ppf_model=first("ppf_model"),
            rftn_model=first("rftn_model"), hemo=HemoConstants(**hemo_kw),
        )


# --------------------------------------------------------------------------------------
# Sampling
# --------------------------------------------------------------------------------------


def typical_values(cov: Covariates, config: CohortConfig | None = None) -> dict[str, np.ndarray]:
    """The typical (η = 0) value of every parameter in :data:`PARAMETERS`, ``(B,)`` each."""
    cfg = config or CohortConfig()
    age = cov.age
    one = np.ones(len(cov))
    out: dict[str, np.ndarray] = {}
    for prefix, drug, model in (("ppf", "propofol", cfg.ppf_model),
                                ("rftn", "remifentanil", cfg.rftn_model)):
        p = pk_params(model, cov, drug=drug)  # type: ignore[arg-type]
        out.update({f"{prefix}_{k}": getattr(p, k) for k in _PK_NAMES})
    out["bis_c50p"] = 4.47 * cfg.c50p_scale * np.exp(cfg.c50p_age_slope * (age - 35.0))
    out["bis_c50r"] = 19.3 * one
    out["bis_gamma"] = 1.43 * one
    out["bis_e0"] = cfg.e0 * one
    out["bis_lag_s"] = 15.0 + np.exp(0.0517 * age)
    out["hemo_map_awake"] = 95.0 + 0.3 * (age - 58.0)
    out["hemo_hr_awake"] = 75.0 - 0.15 * (age - 58.0)
    out["hemo_sv_awake"] = 70.0 * one
    out["hemo_c50_tpr_prop"] = cfg.hemo.c50_tpr_prop_su * one
    out["hemo_remi_tpr"] = one.copy()
    out["hemo_remi_hr"] = one.copy()
    out["hemo_remi_sv"] = one.copy()
    out["stim_bis"] = cfg.stim_bis * one
    out["stim_map"] = cfg.stim_map * one
    out["stim_hr"] = cfg.stim_hr * one
    out["stim_c50r"] = cfg.stim_c50r * one
    out["bis_noise_sd"] = cfg.bis_noise_sd * one
    return out


def true_patients(
    cov: Covariates, rng: np.random.Generator, *, department: np.ndarray | str = "general",
    asa: np.ndarray | float = 2.0, config: CohortConfig | None = None, iiv: bool = True,
) -> PatientCohort:
    """True patients for given covariates: typical values times sampled ``exp(η)``.

    Args:
        cov: covariates of ``B`` patients (any source: sampled, or a real case's).
        rng: the generator of the η draws (one ``(B,)`` draw per parameter, in the order of
            :data:`PARAMETERS`).
        department, asa: labels stored with the cohort.
        config: the IIV and typical-value settings.
        iiv: ``False`` gives the typical patients (η = 0), e.g. for tests.
    """
    cfg = config or CohortConfig()
    typ = typical_values(cov, cfg)
    omegas = cfg.omegas()
    params = {}
    for spec in PARAMETERS:
        eta = rng.standard_normal(len(cov)) if iiv else np.zeros(len(cov))
        params[spec.name] = typ[spec.name] * np.exp(omegas[spec.name] * eta)
    params["bis_e0"] = np.minimum(params["bis_e0"], 99.0)
    one = np.ones(len(cov))
    params.update(bis_noise_tau_s=cfg.bis_noise_tau_s * one,
                  bis_smoothing_s=cfg.bis_smoothing_s * one, c50p_drift_sd=cfg.c50p_drift_sd
                  * one, c50p_drift_tau_s=cfg.c50p_drift_tau_s * one,
                  mbp_noise_sd=cfg.mbp_noise_sd * one, hr_noise_sd=cfg.hr_noise_sd * one,
                  vital_noise_tau_s=cfg.vital_noise_tau_s * one,
                  stim_max_block=cfg.stim_max_block * one)
    return PatientCohort(covariates=cov, params=params, department=department, asa=asa,
                         ppf_model=cfg.ppf_model, rftn_model=cfg.rftn_model, hemo=cfg.hemo)


def sample_covariates(
    summary: Mapping[str, Any], department: str, n: int, rng: np.random.Generator
) -> tuple[Covariates, np.ndarray]:
    """Sample ``n`` patients' covariates and ASA class for ``department``.

    Args:
        summary: parsed ``cohort_summary.json``
            (:func:`vdmadrl.physiology.timeline.load_cohort_summary`).
        department: "general" or "thoracic" (or the VitalDB department name).
        n: number of patients.
        rng: the generator all draws come from.

    Returns:
        The covariates and the ``(n,)`` ASA classes (see the module docstring for the model).
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    dep = department_summary(summary, department)
    names = ("age", "weight", "height")
    corr = dep["corr_age_weight_height"]
    R = np.array([[float(corr[a][b]) for b in names] for a in names])
    L = np.linalg.cholesky(R)
    z = rng.standard_normal((n, 3)) @ L.T
    age, weight, height = (QuantileDistribution.from_summary(dep[k]).ppf(ndtr(z[:, i]))
                           for i, k in enumerate(names))
    sex_counts = {k: float(v) for k, v in dep["sex_counts"].items()}
    p_male = sex_counts.get("M", 0.0) / sum(sex_counts.values())
    score = (z[:, 2] + 0.5 * rng.standard_normal(n)) / np.sqrt(1.25)
    sex = (score > ndtri(1.0 - p_male)).astype(np.float64) if 0 < p_male < 1 else \
        np.full(n, float(p_male >= 1))
    asa_counts = {float(k): float(v) for k, v in dep["asa_counts"].items()}
    classes = np.array(sorted(asa_counts))
    cum = np.cumsum([asa_counts[c] for c in classes]) / sum(asa_counts.values())
    latent = ndtr(0.5 * z[:, 0] + np.sqrt(0.75) * rng.standard_normal(n))
    asa = classes[np.minimum(np.searchsorted(cum, latent, side="right"), len(classes) - 1)]
    return Covariates(age=np.round(age), weight=np.round(weight, 1),
                      height=np.round(height, 1), sex=sex), asa


def sample_cohort(
    summary: Mapping[str, Any], department: str, n: int, rng: np.random.Generator, *,
    config: CohortConfig | None = None,
) -> PatientCohort:
    """``n`` true patients of ``department``: :func:`sample_covariates` then
    :func:`true_patients` (two generators spawned from ``rng``)."""
    rng_cov, rng_iiv = rng.spawn(2)
    cov, asa = sample_covariates(summary, department, n, rng_cov)
    return true_patients(cov, rng_iiv, department=department, asa=asa, config=config)
