"""What moves B patients forward by one 30-s step: the env's pluggable dynamics.

:class:`ModelDynamics` runs any fitted :class:`~vdmadrl.sim.base.PatientModel` (the random
forest, a baseline, PK/PD), optionally with the pump's nominal CP/CE
(:class:`~vdmadrl.sim.pump.NominalPump`); :class:`TruePatientDynamics` runs the true-patient
physiology of a synthetic case (or, for real data, a population patient on the case's
covariates). Both satisfy :class:`Dynamics`, which
:class:`~vdmadrl.sim.env.BatchedAnesthesiaEnv` steps.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np
import pandas as pd

from vdmadrl.signals import NEXT_STATE, SIGNALS, STEP_S
from vdmadrl.sim.base import PatientModel
from vdmadrl.sim.features import NEXT_STATE_IN_STATE, STATE_INDEX, FeatureSet, make_inputs
from vdmadrl.sim.pump import PUMP_SIGNALS, NominalPump

__all__ = ["Dynamics", "ModelDynamics", "TruePatientDynamics"]

_LO = np.array([SIGNALS[n].lo for n in NEXT_STATE])
_HI = np.array([SIGNALS[n].hi for n in NEXT_STATE])
_PUMP_IN_STATE = [STATE_INDEX[n] for n in PUMP_SIGNALS]
_PUMP_IN_NEXT = [NEXT_STATE.index(n) for n in PUMP_SIGNALS]
_COV_IN_STATE = [STATE_INDEX[n] for n in ("age", "sex", "weight", "height")]




@runtime_checkable
class Dynamics(Protocol):
    """What moves B patients forward by one 30-s step.

    ``reset`` is called with the cases of a new batch (ids (B,), their first records'
    raw states (B, 15) and times ``t0_s`` (B,), s from casestart) and returns the initial raw
    states (B, 15) (a model keeps the dataset's; a true patient may substitute its own signals);
    ``step`` maps raw states (B, 15) and doses (B, 2) mL to the 9 signals of
    :data:`~vdmadrl.signals.NEXT_STATE` at t+1, (B, 9) in physical units.
    """

    def reset(self, case_ids: np.ndarray, initial_state: np.ndarray, t0_s: np.ndarray,
              rng: np.random.Generator) -> np.ndarray: ...

    def step(self, state_raw: np.ndarray, doses_ml: np.ndarray) -> np.ndarray: ...


class ModelDynamics:
    """Dynamics from a fitted :class:`~vdmadrl.sim.base.PatientModel`.

    Inputs are built with :func:`~vdmadrl.sim.features.make_inputs` in the model's feature set
    (pass ``feature_set`` to insist on one: a model fitted on another raises). Signals the
    model does not predict (NaN, e.g. MBP for PK/PD) keep their current values. Predictions
    are clipped to the valid ranges of :mod:`vdmadrl.signals` when ``clip`` is true.

    With a ``pump`` (:class:`~vdmadrl.sim.pump.NominalPump`) the four displayed
    concentrations (CP, CE of each drug) come from the pump's PK models on the doses, not from
    the learned model: they are deterministic functions of the dose history in the data too,
    and a one-step model fed its own predictions lets them drift (the 50-tree forest of the
    quick preset takes propofol CE to 0 within 20 min of a constant infusion). The model still
    predicts BIS, MAP, HR, BT and RR from the state, pump values included.
    """

    def __init__(self, model: PatientModel, *, feature_set: FeatureSet | str | None = None,
                 clip: bool = True, pump: NominalPump | None = None) -> None:
        fs = getattr(model, "feature_set_", None)
        if fs is None:
            raise ValueError(f"{type(model).__name__} is not fitted")
        if feature_set is not None:
            FeatureSet.coerce(feature_set).check(fs, what=f"{type(model).__name__} model")
        self.model = model
        self.feature_set = fs
        self.clip = clip
        self.pump = pump
        self._carry: Any = None
        self._pump_state: Any = None

    def reset(self, case_ids: np.ndarray, initial_state: np.ndarray, t0_s: np.ndarray,
              rng: np.random.Generator) -> np.ndarray:
        self._carry = self.model.begin(len(case_ids))
        self._pump_state = None
        return initial_state

    def step(self, state_raw: np.ndarray, doses_ml: np.ndarray) -> np.ndarray:
        x = make_inputs(state_raw, doses_ml, self.feature_set)
        y, self._carry = self.model.advance(self._carry, x)
        cur = state_raw[:, NEXT_STATE_IN_STATE]
        y = np.where(np.isnan(y), cur, y)
        if self.pump is not None:
            conc = state_raw[:, _PUMP_IN_STATE]
            if self._pump_state is None:
                self._pump_state = self.pump.start(state_raw[:, _COV_IN_STATE], conc)
            y[:, _PUMP_IN_NEXT] = self.pump.step(self._pump_state, conc, doses_ml)
        if self.clip:
            np.clip(y, _LO, _HI, out=y)
        return y


class TruePatientDynamics:
    """Dynamics from the true-patient physiology of synthetic cases.

    The simulators are batched: ``make_sim(case_ids, rng)`` returns an object with
    ``reset(start_s=(B,) s, rng=...) -> dict`` (each patient's own start time; ``rng`` has
    ``standard_normal``) and ``step(ppf_ml, rftn_ml) -> dict``, the dicts
    holding (B,) arrays of the 9 signals of :data:`~vdmadrl.signals.NEXT_STATE` (now, and 30 s
    later at those doses). :class:`vdmadrl.physiology.simulate.TruePatientSim` is one;
    :meth:`from_true_patients` builds them from a synthetic cohort's ``true_patients`` table.

    Each slot's patient starts drug-free and awake at its case's first record time
    (:attr:`vdmadrl.sim.env.CaseTable.t0_s`), and the signals it shows then replace the
    dataset's first record (the demographics and cumulative volumes stay). One simulator
    steps the whole batch, each patient on its own clock. The random streams are those of
    one simulator per distinct start time (the form this class had first): the slots that
    share a start time draw their noise from one generator, seeded from ``rng`` in the
    order of the start times (:class:`~vdmadrl.physiology.simulate.RowStreams`), so
    batching changed no number.

    Args:
        make_sim: the simulator factory (see above).
    """

    def __init__(self, make_sim: Callable[[np.ndarray, np.random.Generator], Any]) -> None:
        self.make_sim = make_sim
        self._sim: Any = None
        self._b = 0

    @classmethod
    def from_true_patients(cls, true_patients: pd.DataFrame, *, noise: bool = True,
                           dt_s: float = STEP_S) -> TruePatientDynamics:
        """From the rows of a synthetic cohort's ``true_patients.parquet`` (one per case,
        with ``caseid``, the patient parameters and the ``scn_*`` scenario columns)."""
        from vdmadrl.physiology.patient import PatientCohort
        from vdmadrl.physiology.simulate import Scenario, TruePatientSim

        if "caseid" not in true_patients.columns:
            raise ValueError("true_patients has no 'caseid' column")
        table = true_patients.reset_index(drop=True)
        ids = table["caseid"].to_numpy(np.int64)

        def make_sim(case_ids: np.ndarray, rng: np.random.Generator) -> Any:
            pos = {int(c): i for i, c in enumerate(ids)}
            missing = [int(c) for c in case_ids if int(c) not in pos]
            if missing:
                raise ValueError(f"cases {missing[:5]} have no true patient in the table")
            rows = table.iloc[[pos[int(c)] for c in case_ids]].reset_index(drop=True)
            return TruePatientSim(PatientCohort.from_frame(rows), Scenario.from_frame(rows),
                                  dt_s=dt_s, seed=int(rng.integers(2**31)), noise=noise)

        return cls(make_sim)

    @classmethod
    def from_population(cls, dataset: pd.DataFrame, *, seed: int | Sequence[int] = 0,
                        dt_s: float = STEP_S) -> TruePatientDynamics:
        """For real data, which has no true patient: a "population physiology" stand-in.

        Each case's patient is drawn from the population PK/PD with sampled inter-individual
        variability on that case's covariates (age, weight, height, sex of its first record in
        ``dataset``), under a neutral stimulation scenario. It is a plausible patient with
        those covariates, not the patient of the record. Each case's draw is seeded by
        ``[*seed, case id]``, so a case gets the same patient whatever batch it is in.
        """
        from vdmadrl.physiology.covariates import Covariates
        from vdmadrl.physiology.patient import PatientCohort, true_patients
        from vdmadrl.physiology.simulate import Scenario, TruePatientSim

        first = dataset.sort_values(["caseid", "step"]).groupby("caseid").first()
        base = [int(seed)] if np.isscalar(seed) else [int(x) for x in seed]

        def make_sim(case_ids: np.ndarray, rng: np.random.Generator) -> Any:
            ids = np.asarray(case_ids, dtype=np.int64)
            missing = [int(c) for c in ids if int(c) not in first.index]
            if missing:
                raise ValueError(f"cases {missing[:5]} are not in the dataset")
            rows = first.loc[ids]
            cov = Covariates(age=rows["age"].to_numpy(float), weight=rows["weight"].to_numpy(float),
                             height=rows["height"].to_numpy(float), sex=rows["sex"].to_numpy(float))
            # each case's patient from its own stream: the same whatever batch it is in
            parts = [true_patients(cov.take([i]), np.random.default_rng([*base, int(c)]))
                     for i, c in enumerate(ids)]
            cohort = PatientCohort.from_frame(pd.concat([p.to_frame() for p in parts],
                                                        ignore_index=True))
            return TruePatientSim(cohort, Scenario.neutral(len(ids)), dt_s=dt_s,
                                  seed=int(rng.integers(2**31)))

        return cls(make_sim)

    @staticmethod
    def _stack(obs: dict[str, np.ndarray]) -> np.ndarray:
        missing = [n for n in NEXT_STATE if n not in obs]
        if missing:
            raise ValueError(f"the true-patient simulator did not return {missing}")
        return np.stack([np.asarray(obs[n], dtype=np.float64) for n in NEXT_STATE], axis=1)

    def reset(self, case_ids: np.ndarray, initial_state: np.ndarray, t0_s: np.ndarray,
              rng: np.random.Generator) -> np.ndarray:
        from vdmadrl.physiology.simulate import RowStreams

        case_ids = np.asarray(case_ids, dtype=np.int64)
        t0 = np.asarray(t0_s, dtype=np.float64)
        state = np.array(initial_state, dtype=np.float64, copy=True)
        streams, sim_seed = [], None
        for start in np.unique(t0):  # one stream per start time, seeded in their order
            seed_sim = int(rng.integers(2**31))
            seed_noise = int(rng.integers(2**31))
            sim_seed = seed_sim if sim_seed is None else sim_seed
            streams.append((np.flatnonzero(t0 == start), np.random.default_rng(seed_noise)))
        self._sim = self.make_sim(case_ids, np.random.default_rng(sim_seed))
        obs = self._sim.reset(start_s=t0, rng=RowStreams(streams))
        state[:, NEXT_STATE_IN_STATE] = self._stack(obs)
        self._b = len(case_ids)
        return state

    def step(self, state_raw: np.ndarray, doses_ml: np.ndarray) -> np.ndarray:
        if self._b != len(state_raw) or self._sim is None:
            raise RuntimeError("TruePatientDynamics.step before reset")
        return self._stack(self._sim.step(doses_ml[:, 0], doses_ml[:, 1]))
