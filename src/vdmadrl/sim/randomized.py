"""Domain randomization: online training on fresh virtual patients of the physiology engine.

The paper trains in one fitted patient model. Domain randomization (Tobin et al. 2017,
"Domain randomization for transferring deep neural networks from simulation to the real
world", IROS; Peng et al. 2018, ICRA, for dynamics) trains instead on many simulated
systems drawn from a prior, so that the policy cannot exploit one model's errors. Here the
prior is the population physiology behind the synthetic cohort (:mod:`vdmadrl.physiology`):

* :class:`RandomizedPatientDynamics`: at every reset (every round of training episodes),
  each training case gets a **new** virtual patient: Eleveld/Bouillon/Su PK/PD with sampled
  inter-individual variability (:func:`vdmadrl.physiology.patient.true_patients`) on the
  case's covariates (age, sex, weight, height of its first record: what the training split
  legitimately holds, and what the agents see in the state) or, with
  ``covariates="population"``, on covariates drawn from the department's population
  (:func:`~vdmadrl.physiology.patient.sample_covariates`, written into the state so it
  stays truthful); a surgical scenario (intubation, incision, sustained surgery, random
  surgical events, emergence, ventilator and temperature probe;
  :meth:`vdmadrl.physiology.scenario.Scenario.sample`) on a department timeline fitted to
  the case's recorded span (:func:`fit_timelines`); monitor noise and the C50 drift of
  :class:`~vdmadrl.physiology.simulate.TruePatientSim`.
* :class:`MixedDynamics`: each reset runs in the physiology engine with probability
  ``physiology_fraction``, else in the learned model.

**Never a test patient.** The virtual patients are fresh draws from a stream of the run's
own seed (``SeedSequence(seed, spawn_key=(name, reset key))``, the reset key drawn from the
env's reset generator, itself a child of the run seed); no true-patient table is read, and
the dynamics knows the training cases only (a case id it was not built with is an error).
Two slots holding the same case in one reset (the padded last round of an epoch, whose
repeats are masked) share one patient.

Episodes last their case's recorded number of steps (the env's
:class:`~vdmadrl.sim.env.CaseTable`); the patient starts drug-free and awake at the first
record (:class:`~vdmadrl.sim.dynamics.TruePatientDynamics`), and the displayed CP/CE are the
pump's nominal models on the doses. The drawn scenarios run on the episode's clock (0 at the
first record): nothing in the physiology depends on absolute time but through the scenario,
so this is the same patient as one started at the case's ``t0_s`` on a shifted scenario, and
every slot shares one clock, i.e. one batched simulator (one per distinct start time would
cost about 10x at B = 16).
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from typing import Any

import numpy as np
import pandas as pd

from vdmadrl.signals import STEP_S
from vdmadrl.sim.dynamics import Dynamics, TruePatientDynamics
from vdmadrl.sim.env import CaseTable
from vdmadrl.sim.features import STATE_INDEX

__all__ = ["COVARIATE_SOURCES", "MixedDynamics", "RandomizedPatientDynamics", "fit_timelines"]

COVARIATE_SOURCES: tuple[str, ...] = ("case", "population")
"""Where a virtual patient's covariates come from (:class:`RandomizedPatientDynamics`)."""

_COV_NAMES = ("age", "sex", "weight", "height")
_COV_IN_STATE = [STATE_INDEX[n] for n in _COV_NAMES]
_FITTED = ("induction", "intubation", "opstart", "opend", "aneend", "caseend")


def _stream_key(name: str) -> int:
    """A stable 32-bit spawn key for a named stream (the first 4 bytes of its SHA-256)."""
    return int.from_bytes(hashlib.sha256(name.encode()).digest()[:4], "little")


_PATIENT_STREAM = _stream_key("domainrand/patients")
_MIX_STREAM = _stream_key("domainrand/mixed")


def fit_timelines(candidates: pd.DataFrame, t0_s: np.ndarray, end_s: np.ndarray) -> pd.DataFrame:
    """For each case, the candidate timeline nearest its span, stretched onto it.

    A candidate's span runs from when its monitors are on, ``a = max(anestart, 0)`` (the
    recording's first valid record, see :mod:`vdmadrl.physiology.timeline`), to ``caseend``.
    Of case b's K candidates the one whose span ``L_j = caseend_j - a_j`` is nearest the
    case's ``L = end_s - t0_s`` in ratio (min ``|ln(L_j / L)|``) is mapped by
    ``tau -> t0_s + (tau - a_j) * L / L_j``: its order is kept, its monitors come on at
    ``t0_s`` and its ``caseend`` falls on ``end_s``. With 32 candidates of a department the
    stretch of a typical case is a few percent.

    Args:
        candidates: ``(B * K,)`` rows of :func:`vdmadrl.physiology.timeline.sample_timelines`
            (columns ``anestart``, ``induction``, ``intubation``, ``opstart``, ``opend``,
            ``aneend``, ``caseend``, s from casestart), case b's K in rows ``b*K .. b*K+K-1``.
        t0_s: ``(B,)`` the cases' first records, s from casestart.
        end_s: ``(B,)`` their last records, s from casestart (``> t0_s``).

    Returns:
        ``(B,)`` rows: ``casestart`` (0), ``anestart`` and the six fitted times, s.

    Example:
        >>> tl = pd.DataFrame({"anestart": [-100.0, 0.0], "induction": [100.0, 90.0],
        ...                    "intubation": [300.0, 300.0], "opstart": [1000.0, 900.0],
        ...                    "opend": [3000.0, 9000.0], "aneend": [3500.0, 9500.0],
        ...                    "caseend": [3600.0, 9600.0]})
        >>> fit_timelines(tl, np.array([60.0]), np.array([60.0 + 1800.0]))["opstart"].item()
        560.0
    """
    t0 = np.asarray(t0_s, dtype=np.float64).ravel()
    end = np.asarray(end_s, dtype=np.float64).ravel()
    if t0.shape != end.shape:
        raise ValueError(f"t0_s {t0.shape} and end_s {end.shape} differ in shape")
    if not np.all(end > t0):
        raise ValueError("end_s must be > t0_s for every case")
    missing = [c for c in ("anestart", *_FITTED) if c not in candidates.columns]
    if missing:
        raise ValueError(f"candidate timelines lack columns {missing}")
    b = len(t0)
    if b == 0 or len(candidates) % b or not len(candidates):
        raise ValueError(f"{len(candidates)} candidates cannot be split among {b} cases")
    k = len(candidates) // b
    cand = {c: candidates[c].to_numpy(np.float64).reshape(b, k) for c in ("anestart", *_FITTED)}
    a = np.maximum(cand["anestart"], 0.0)
    span = cand["caseend"] - a
    length = end - t0
    j = np.argmin(np.abs(np.log(span / length[:, None])), axis=1)
    rows = np.arange(b)
    a_j = a[rows, j]
    scale = length / span[rows, j]
    out = {"casestart": np.zeros(b)}
    for c in ("anestart", *_FITTED):
        out[c] = t0 + (cand[c][rows, j] - a_j) * scale
    out["caseend"] = end.copy()  # exactly, whatever the rounding above
    return pd.DataFrame(out)


class RandomizedPatientDynamics:
    """Fresh virtual patients of the physiology engine at every reset (module docstring).

    A :class:`~vdmadrl.sim.dynamics.Dynamics`: ``reset`` draws one patient and one scenario
    per slot, then runs them through :class:`~vdmadrl.sim.dynamics.TruePatientDynamics` (its
    ``make_sim(case_ids, rng)`` factory), whose 30-s steps take the doses in mL.

    Args:
        cases: the training cases (:meth:`from_dataset` builds them from the training split):
            their first records' covariates, length and department.
        seed: the run seed; every draw comes from its streams.
        covariates: ``"case"`` (default: the case's own age, sex, weight, height) or
            ``"population"`` (drawn per reset from the department's population; the state's
            demographics become the drawn ones).
        summary: the cohort summary (default: the packaged ``cohort_summary.json``):
            population covariates and the department's timelines.
        noise: monitor noise on BIS, MAP and HR (the C50 drift stays either way).
        cohort_config: the IIV and typical-value settings of the virtual patients.
        scenario_config: the distributions of the surgical events.
        n_candidates: department timelines drawn per case and reset; the nearest in span
            is fitted to the case (:func:`fit_timelines`).
        dt_s: step length, s.

    Attributes (after a reset):
        patients_: the :class:`~vdmadrl.physiology.patient.PatientCohort` of the B slots.
        scenario_: their :class:`~vdmadrl.physiology.scenario.Scenario`.
        timeline_: their fitted timelines, ``(B,)`` rows, s from the first record.
    """

    def __init__(self, cases: CaseTable, *, seed: int, covariates: str = "case",
                 summary: Mapping[str, Any] | None = None, noise: bool = True,
                 cohort_config: Any = None, scenario_config: Any = None,
                 n_candidates: int = 32, dt_s: float = STEP_S) -> None:
        from vdmadrl.data.dataset import DEPARTMENTS
        from vdmadrl.physiology.timeline import load_cohort_summary

        if int(seed) < 0:
            raise ValueError(f"seed must be >= 0, got {seed}")
        if covariates not in COVARIATE_SOURCES:
            raise ValueError(f"covariates must be one of {COVARIATE_SOURCES}, got {covariates!r}")
        if n_candidates < 1:
            raise ValueError(f"n_candidates must be >= 1, got {n_candidates}")
        if not dt_s > 0:
            raise ValueError(f"dt_s must be > 0, got {dt_s}")
        bad = sorted({str(d) for d in cases.department} - set(DEPARTMENTS))
        if bad:
            raise ValueError(f"cases have departments {bad}; the physiology priors know "
                             f"{list(DEPARTMENTS)}")
        self.cases = cases
        self.seed = int(seed)
        self.covariates = covariates
        self.summary = load_cohort_summary() if summary is None else summary
        self.noise = bool(noise)
        self.cohort_config = cohort_config
        self.scenario_config = scenario_config
        self.n_candidates = int(n_candidates)
        self.dt_s = float(dt_s)
        self._engine = TruePatientDynamics(self._make_sim)
        self._slot_of: dict[int, int] = {}

    @classmethod
    def from_dataset(cls, train: pd.DataFrame, **kwargs: Any) -> RandomizedPatientDynamics:
        """Over the cases of a frame in the dataset schema (the training split)."""
        return cls(CaseTable.from_dataset(train), **kwargs)

    # ------------------------------------------------------------------ draws

    def draw(self, case_ids: np.ndarray, key: int) -> tuple[Any, Any, pd.DataFrame]:
        """The virtual patients, scenarios and timelines of ``case_ids`` (B,) for reset ``key``.

        All draws come from ``SeedSequence(seed, spawn_key=(stream, key))`` (three children:
        covariates, PK/PD, timelines and scenarios), vectorized over the B slots (a case
        held by two slots gets two patients).
        """
        from vdmadrl.physiology.covariates import Covariates
        from vdmadrl.physiology.patient import sample_covariates, true_patients
        from vdmadrl.physiology.scenario import Scenario
        from vdmadrl.physiology.timeline import sample_timelines

        case_ids = np.asarray(case_ids, dtype=np.int64).ravel()
        rows = self.cases.index_of(case_ids)
        b = len(rows)
        dep = np.array([str(d) for d in self.cases.department[rows]], dtype=object)
        ss = np.random.SeedSequence(self.seed, spawn_key=(_PATIENT_STREAM, int(key)))
        g_cov, g_pat, g_scn = (np.random.default_rng(s) for s in ss.spawn(3))
        cov = self.cases.initial_state[rows][:, _COV_IN_STATE].copy()  # age, sex, weight, height
        asa = np.full(b, 2.0)
        k = self.n_candidates
        cand = pd.DataFrame(index=range(b * k), columns=["anestart", *_FITTED], dtype=np.float64)
        for d in sorted(set(dep)):
            slots = np.flatnonzero(dep == d)
            if self.covariates == "population":
                c, asa[slots] = sample_covariates(self.summary, d, len(slots), g_cov)
                cov[slots] = np.column_stack([c.age, c.sex, c.weight, c.height])
            tl = sample_timelines(self.summary, d, len(slots) * k, g_scn)
            at = (slots[:, None] * k + np.arange(k)).ravel()
            cand.iloc[at] = tl[cand.columns].to_numpy()
        covariates = Covariates(age=cov[:, 0], sex=cov[:, 1], weight=cov[:, 2], height=cov[:, 3])
        cohort = true_patients(covariates, g_pat, department=dep, asa=asa,
                               config=self.cohort_config)
        timeline = fit_timelines(cand, np.zeros(b), self.cases.n_steps[rows] * self.dt_s)
        scenario = Scenario.sample(timeline, g_scn, self.scenario_config)
        return cohort, scenario, timeline

    def _make_sim(self, case_ids: np.ndarray, rng: np.random.Generator) -> Any:
        """The factory of :class:`TruePatientDynamics`: the slots' patients of this reset."""
        from vdmadrl.physiology.simulate import TruePatientSim

        idx = np.array([self._slot_of[int(c)] for c in np.asarray(case_ids).ravel()])
        return TruePatientSim(self.patients_.take(idx), self.scenario_.take(idx),
                              dt_s=self.dt_s, seed=int(rng.integers(2**31)), noise=self.noise)

    # ------------------------------------------------------------------ Dynamics

    def reset(self, case_ids: np.ndarray, initial_state: np.ndarray, t0_s: np.ndarray,
              rng: np.random.Generator) -> np.ndarray:
        """New patients for the B slots (ids (B,), raw states (B, 15), ``t0_s`` (B,) s,
        unused: the episode's clock starts at 0, module docstring); returns the initial raw
        states (B, 15), the engine's signals in place of the record's (and, with population
        covariates, the drawn demographics)."""
        case_ids = np.asarray(case_ids, dtype=np.int64).ravel()
        key = int(rng.integers(2**63))
        cohort, scenario, timeline = self.draw(case_ids, key)
        self._slot_of = {}
        for slot, cid in enumerate(case_ids):
            self._slot_of.setdefault(int(cid), slot)
        first = np.array([self._slot_of[int(c)] for c in case_ids])  # repeats share a patient
        self.patients_, self.scenario_ = cohort.take(first), scenario.take(first)
        self.timeline_ = timeline.iloc[first].reset_index(drop=True)
        state = self._engine.reset(case_ids, initial_state, np.zeros(len(case_ids)), rng)
        if self.covariates == "population":
            cov = self.patients_.covariates
            state[:, _COV_IN_STATE] = np.column_stack([cov.age, cov.sex, cov.weight, cov.height])
        return state

    def step(self, state_raw: np.ndarray, doses_ml: np.ndarray) -> np.ndarray:
        """The 9 signals (B, 9) 30 s later at ``doses_ml`` (B, 2) mL."""
        return self._engine.step(state_raw, doses_ml)


class MixedDynamics:
    """Each reset in one of two dynamics: ``physiology`` with probability
    ``physiology_fraction``, else ``model``.

    The choice of a reset is ``u < physiology_fraction`` with ``u`` uniform on [0, 1) from
    ``SeedSequence(seed, spawn_key=(stream, key))``, ``key`` drawn from the reset's
    generator (so a run seed gives the same sequence of choices, and a resumed run the same
    choices as an uninterrupted one). 0 is always the model, 1 always the physiology.

    Args:
        model: the learned model's dynamics (e.g. :meth:`vdmadrl.sim.simulator.Simulator.dynamics`).
        physiology: e.g. a :class:`RandomizedPatientDynamics`.
        physiology_fraction: in [0, 1].
        seed: the run seed.

    Attributes:
        source_: ``"model"`` or ``"physiology"``, the source of the latest reset.
        counts_: resets per source so far.
    """

    def __init__(self, model: Dynamics, physiology: Dynamics, *, physiology_fraction: float,
                 seed: int) -> None:
        if not 0.0 <= physiology_fraction <= 1.0:
            raise ValueError(f"physiology_fraction must be in [0, 1], got {physiology_fraction}")
        if int(seed) < 0:
            raise ValueError(f"seed must be >= 0, got {seed}")
        self.model = model
        self.physiology = physiology
        self.physiology_fraction = float(physiology_fraction)
        self.seed = int(seed)
        self.source_: str | None = None
        self.counts_ = {"model": 0, "physiology": 0}
        self._active: Dynamics | None = None

    def reset(self, case_ids: np.ndarray, initial_state: np.ndarray, t0_s: np.ndarray,
              rng: np.random.Generator) -> np.ndarray:
        key = int(rng.integers(2**63))
        u = np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(_MIX_STREAM, key))
                                  ).random()
        self.source_ = "physiology" if u < self.physiology_fraction else "model"
        self.counts_[self.source_] += 1
        self._active = self.physiology if self.source_ == "physiology" else self.model
        return self._active.reset(case_ids, initial_state, t0_s, rng)

    def step(self, state_raw: np.ndarray, doses_ml: np.ndarray) -> np.ndarray:
        if self._active is None:
            raise RuntimeError("MixedDynamics.step before reset")
        return self._active.step(state_raw, doses_ml)
