"""A patient model that knows where it is wrong: an ensemble, its disagreement, MOPO and MOReL.

One fitted forest is a point estimate: an agent trained in it is rewarded for steering into
states where the forest is confidently wrong (issue #12 §2). This module gives the training
env three ways to see that uncertainty (:class:`~vdmadrl.marl.config.TrainEnvConfig`
``ensemble``, ``mopo_lambda``, ``morel_threshold``, ``morel_penalty``, ``residual_noise``):

* **Ensemble** (:func:`fit_members`, :class:`EnsembleDynamics`): M patient models of the
  simulator's kind. Member 0 is the simulator's own model (``model/`` of the folder,
  unchanged: the paper's forest); members 1..M-1 are fitted on **bootstrap resamples of the
  training cases** (C cases drawn with replacement from the C training cases; a case drawn
  k times contributes its pairs k times), each with its own ``random_state``. Why cases and
  not rows or seeds: the forest already bootstraps rows per tree, and the pairs of one case
  are strongly correlated, so neither another row bootstrap nor another seed moves a
  100-tree forest much where data is thin; resampling whole patients does, which is the
  uncertainty that matters when an agent drives a patient where few recorded patients went.
  Member m's resample and seed come from ``numpy.random.default_rng([seed, m])``.
* **Disagreement**: every step :class:`EnsembleDynamics` steps all members from one
  :func:`~vdmadrl.sim.features.make_inputs` batch and reports, per slot, the SD across
  members of the next BIS (BIS points, population SD); each slot's next state is the
  prediction of its own member, drawn once per episode at ``reset``.
* **Residual noise** (:class:`Residuals`): the one-step residuals (prediction minus truth) of
  member 0 on the training pairs, stored per signal; the stochastic model adds to each step's
  prediction a residual row drawn uniformly from them (all nine signals of one training row
  together, so the per-signal distributions and their correlation are the stored ones). For
  the random forest they are out of bag (each row predicted by the trees whose bootstrap
  missed it, from sklearn's public ``estimators_samples_``; rows no tree missed are
  dropped); for the other models in sample (:meth:`~vdmadrl.sim.base.PatientModel.predict_runs`).
* **MOPO / MOReL** (:class:`UncertaintyPenaltyEnv`, over the batched env): MOPO (Yu et al.
  2020, arXiv:2005.13239) learns from ``r - lambda * u / 50`` with ``u`` the disagreement in
  BIS points; MOReL (Kidambi et al. 2020, arXiv:2005.05951) halts an episode
  (``terminated=True``: no bootstrap) at the step where ``u`` passes ``morel_threshold``
  BIS points, with reward ``morel_penalty``.

On disk, next to the simulator's files (:mod:`vdmadrl.sim.simulator`)::

    model/             member 0 (the simulator's model, as without an ensemble)
    ensemble/1/ ...    members 1..M-1 (vdmadrl.sim.io.save_model), only when M > 1
    residuals.npz      "residuals" (N, 9) float64, prediction - truth per NEXT_STATE signal

and ``simulator.json`` records ``"residuals": {"file", "kind", "n_rows", "rmse"}`` and, when
M > 1, ``"ensemble": {"n_members", "resample": "cases", "members", "random_states"}``.
"""

from __future__ import annotations

import logging
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vdmadrl.io import atomic_path, load_npz
from vdmadrl.signals import NEXT_STATE, SIGNALS
from vdmadrl.sim.base import PatientModel
from vdmadrl.sim.features import NEXT_STATE_IN_STATE, STATE_INDEX, FeatureSet, Pairs, make_inputs
from vdmadrl.sim.pump import PUMP_SIGNALS, NominalPump

__all__ = [
    "ENSEMBLE_DIR",
    "RESIDUALS_FILE",
    "EnsembleDynamics",
    "Residuals",
    "UncertaintyPenaltyEnv",
    "case_bootstrap",
    "ensemble_dynamics",
    "fit_members",
    "fit_with_residuals",
    "load_members",
    "load_residuals",
    "n_members",
    "write_ensemble",
]

log = logging.getLogger(__name__)

ENSEMBLE_DIR = "ensemble"
RESIDUALS_FILE = "residuals.npz"
BIS_SCALE = 50.0
"""MOPO's penalty unit: the disagreement in BIS points divided by this (the BIS error's scale)."""

_LO = np.array([SIGNALS[n].lo for n in NEXT_STATE])
_HI = np.array([SIGNALS[n].hi for n in NEXT_STATE])
_BIS_NEXT = NEXT_STATE.index("bis")
_PUMP_IN_STATE = [STATE_INDEX[n] for n in PUMP_SIGNALS]
_PUMP_IN_NEXT = [NEXT_STATE.index(n) for n in PUMP_SIGNALS]
_COV_IN_STATE = [STATE_INDEX[n] for n in ("age", "sex", "weight", "height")]


# ---------------------------------------------------------------------------------------------
# residuals
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Residuals:
    """One-step training residuals of a patient model, per signal.

    Attributes:
        values: (N, 9) float64, prediction minus truth for the signals of
            :data:`~vdmadrl.signals.NEXT_STATE` (physical units); NaN in a column the model
            does not predict.
        kind: ``"oob"`` (out of bag, random forest) or ``"in_sample"``.
    """

    values: np.ndarray
    kind: str

    def __post_init__(self) -> None:
        v = np.asarray(self.values, dtype=np.float64)
        if v.ndim != 2 or v.shape[1] != len(NEXT_STATE) or len(v) == 0:
            raise ValueError(f"residuals must have shape (N >= 1, {len(NEXT_STATE)}), "
                             f"got {v.shape}")
        if np.isinf(v).any():
            raise ValueError("residuals contain infinite values")
        if self.kind not in ("oob", "in_sample"):
            raise ValueError(f"residuals kind must be 'oob' or 'in_sample', got {self.kind!r}")
        object.__setattr__(self, "values", v)

    def rmse(self) -> np.ndarray:
        """(9,) root mean square residual per signal (NaN where not predicted)."""
        with np.errstate(invalid="ignore"):
            return np.sqrt(np.mean(self.values**2, axis=0))

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """(n, 9) residual rows drawn uniformly with replacement; NaN (not predicted) as 0."""
        return np.nan_to_num(self.values[rng.integers(len(self.values), size=n)], nan=0.0)

    def save(self, path: str | Path) -> Path:
        """One ``.npz`` (no pickles): ``residuals`` (N, 9) and ``kind`` (its UTF-8 bytes)."""
        path = Path(path)
        kind = np.frombuffer(self.kind.encode("utf-8"), dtype=np.uint8)
        with atomic_path(path) as tmp, tmp.open("wb") as fh:
            np.savez(fh, residuals=self.values, kind=kind)
        return path

    @classmethod
    def load(cls, path: str | Path) -> Residuals:
        path = Path(path)
        z = load_npz(path, what="residuals file", required=("residuals", "kind"))
        try:
            return cls(z["residuals"], z["kind"].tobytes().decode("utf-8"))
        except (UnicodeDecodeError, TypeError, ValueError) as exc:
            raise ValueError(f"{path} is not a residuals file or is damaged ({exc})") from None


def _oob_residuals(model: PatientModel, rf: Any, pairs: Pairs) -> Residuals | None:
    """Out-of-bag one-step residuals of a fitted forest ``model`` (its sklearn forest ``rf``)."""
    rows = model._rows(np.asarray(pairs.X, dtype=np.float32))
    n = len(rows)
    total = np.zeros((n, len(NEXT_STATE)))
    count = np.zeros(n)
    for tree, drawn in zip(rf.estimators_, rf.estimators_samples_, strict=True):
        oob = np.ones(n, dtype=bool)
        oob[drawn] = False
        if oob.any():
            pred = np.asarray(tree.predict(rows[oob]), dtype=np.float64)
            total[oob] += pred.reshape(-1, total.shape[1])
            count[oob] += 1
    ok = count > 0
    if not ok.any():
        return None
    pred = total[ok] / count[ok, None]
    if model._target() == "delta":
        pred = pred + model._current(pairs.X[ok])
    return Residuals(pred - pairs.Y[ok], "oob")


def fit_with_residuals(model: PatientModel, pairs: Pairs) -> Residuals:
    """Fit ``model`` on ``pairs`` (exactly as ``model.fit_pairs(pairs)``) and return its
    one-step training residuals: out of bag for a bootstrapped random forest, else in sample.

    The forest's sklearn object is needed for the out-of-bag predictions: it is kept through
    the public ``keep_sklearn`` hyperparameter during the fit and dropped after, so the fitted
    forest, its hyperparameters and its saved files are those of a plain fit.
    """
    from vdmadrl.sim.forest import RandomForestPatientModel

    if isinstance(model, RandomForestPatientModel) and model.bootstrap:
        keep = model.keep_sklearn
        model.set_params(keep_sklearn=True)
        try:
            model.fit_pairs(pairs)
        finally:
            model.set_params(keep_sklearn=keep)
        rf = model.sklearn_ if keep else model.__dict__.pop("sklearn_")
        res = _oob_residuals(model, rf, pairs)
        if res is not None:
            return res
    else:
        model.fit_pairs(pairs)
    pred = model.predict_runs(pairs.X, pairs.segment)
    return Residuals(pred - pairs.Y, "in_sample")


# ---------------------------------------------------------------------------------------------
# fitting and storing the ensemble
# ---------------------------------------------------------------------------------------------


def case_bootstrap(caseid: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Row indices of a bootstrap resample of the cases: C cases drawn with replacement from
    the C distinct ids of ``caseid`` (N,), each contributing all its rows (in order)."""
    caseid = np.asarray(caseid)
    cases, inverse = np.unique(caseid, return_inverse=True)
    drawn = rng.integers(len(cases), size=len(cases))
    rows_of = np.split(np.argsort(inverse, kind="stable"),
                       np.cumsum(np.bincount(inverse, minlength=len(cases)))[:-1])
    return np.concatenate([rows_of[c] for c in drawn])


def fit_members(name: str, pairs: Pairs, *, n_members: int, seed: int,
                params: dict[str, Any] | None = None,
                feature_set: FeatureSet | str = "dose") -> list[tuple[PatientModel, int]]:
    """Members 1..``n_members``-1 of an ensemble (member 0 is the simulator's own model).

    Member m is model ``name`` with hyperparameters ``params``, ``random_state`` and case
    resample drawn from ``numpy.random.default_rng([seed, m])`` (:func:`case_bootstrap`).

    Returns:
        ``[(model, random_state), ...]``, ``n_members - 1`` entries.
    """
    from vdmadrl.sim.registry import make_model

    if n_members < 1:
        raise ValueError(f"ensemble must be >= 1, got {n_members}")
    fs = FeatureSet.coerce(feature_set)
    out = []
    for m in range(1, n_members):
        rng = np.random.default_rng([int(seed), m])
        idx = case_bootstrap(pairs.caseid, rng)
        rs = int(rng.integers(2**31 - 1))
        model = make_model(name, feature_set=fs.volume_input,
                           **{**(params or {}), "random_state": rs})
        model.fit_pairs(pairs, idx)
        log.info("ensemble member %d/%d fitted on %d pairs", m, n_members - 1, len(idx))
        out.append((model, rs))
    return out


def write_ensemble(directory: str | Path, members: Sequence[tuple[PatientModel, int]],
                   residuals: Residuals) -> dict[str, Any]:
    """Write members 1.. and the residuals into a simulator folder (module docstring); returns
    the ``simulator.json`` entries. A stale ``ensemble/`` of an earlier fit is removed."""
    from vdmadrl.sim.io import save_model

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    shutil.rmtree(directory / ENSEMBLE_DIR, ignore_errors=True)
    residuals.save(directory / RESIDUALS_FILE)
    info: dict[str, Any] = {"residuals": {
        "file": RESIDUALS_FILE, "kind": residuals.kind, "n_rows": len(residuals.values),
        "rmse": [None if np.isnan(x) else float(x) for x in residuals.rmse()]}}
    if members:
        paths = [f"{ENSEMBLE_DIR}/{m}" for m in range(1, len(members) + 1)]
        for (model, _), rel in zip(members, paths, strict=True):
            save_model(model, directory / rel)
        info["ensemble"] = {"n_members": len(members) + 1, "resample": "cases",
                            "members": ["model", *paths],
                            "random_states": [None, *(rs for _, rs in members)]}
    return info


def _directory(sim: Any, what: str) -> Path:
    d = getattr(sim, "directory", None)
    if d is None:
        raise ValueError(f"{what} needs a simulator loaded from its folder (load_simulator)")
    return Path(d)


def n_members(sim: Any) -> int:
    """How many ensemble members the simulator's folder holds (1: its model only)."""
    return int(sim.info.get("ensemble", {}).get("n_members", 1))


def load_members(sim: Any, n: int) -> list[PatientModel]:
    """The first ``n`` members of a loaded simulator's ensemble; member 0 is ``sim.model``."""
    from vdmadrl.sim.io import load_model

    if n < 1:
        raise ValueError(f"ensemble must be >= 1, got {n}")
    have = n_members(sim)
    if n > have:
        raise ValueError(f"ensemble={n}, but the simulator has {have} member(s); refit it with "
                         f"`vdmadrl sim fit --ensemble {n}`")
    if n == 1:
        return [sim.model]
    directory = _directory(sim, "an ensemble")
    rel = sim.info["ensemble"]["members"]
    fs = sim.model.feature_set_
    return [sim.model, *(load_model(directory / p, feature_set=fs) for p in rel[1:n])]


def load_residuals(sim: Any) -> Residuals:
    """The training residuals stored with a loaded simulator."""
    entry = sim.info.get("residuals")
    if entry is None:
        raise ValueError("the simulator has no stored residuals (fitted before they existed); "
                         "refit it with `vdmadrl sim fit` for residual_noise")
    return Residuals.load(_directory(sim, "residual_noise") / entry["file"])


# ---------------------------------------------------------------------------------------------
# dynamics
# ---------------------------------------------------------------------------------------------


class EnsembleDynamics:
    """:class:`~vdmadrl.sim.dynamics.Dynamics` from M patient models, one per slot and episode.

    ``reset`` draws each slot's member uniformly from the reset generator (:attr:`member`,
    (B,), fixed for the episode); ``step`` predicts with every member from one
    :func:`~vdmadrl.sim.features.make_inputs` batch (signals a model does not predict keep
    their values; with a ``pump`` the four concentrations come from it; clipped to the valid
    ranges when ``clip``, as :class:`~vdmadrl.sim.dynamics.ModelDynamics`), sets
    :attr:`disagreement` (B,) to the SD across members of the next BIS, in BIS points (0 for
    one member; exactly 0 where all members agree), and returns each slot's own member's
    prediction (B, 9). With ``residuals`` a residual row drawn per slot and step (from a
    generator spawned at reset) is added to that prediction before the pump and the clip; the
    disagreement is that of the noise-free predictions. One member without residuals gives
    ``ModelDynamics``'s numbers exactly.

    Args:
        models: the M fitted members (same feature set).
        residuals: training residuals for the stochastic model (None: deterministic).
        clip: clip predictions to the valid signal ranges.
        pump: the pump's nominal CP/CE (:class:`~vdmadrl.sim.pump.NominalPump`).
    """

    def __init__(self, models: Sequence[PatientModel], *, residuals: Residuals | None = None,
                 clip: bool = True, pump: NominalPump | None = None) -> None:
        models = list(models)
        if not models:
            raise ValueError("an ensemble needs at least one model")
        fs = getattr(models[0], "feature_set_", None)
        for k, m in enumerate(models):
            mfs = getattr(m, "feature_set_", None)
            if mfs is None:
                raise ValueError(f"ensemble member {k} ({type(m).__name__}) is not fitted")
            FeatureSet.coerce(fs).check(mfs, what=f"ensemble member {k}")
        if residuals is not None and not isinstance(residuals, Residuals):
            raise ValueError(f"residuals must be a Residuals, got {type(residuals).__name__}")
        self.models = models
        self.feature_set = fs
        self.residuals = residuals
        self.clip = clip
        self.pump = pump
        self.member = np.zeros(0, dtype=np.int64)
        self.disagreement = np.zeros(0)
        self._carry: list[Any] = []
        self._pump_state: Any = None
        self._noise_rng: np.random.Generator | None = None

    @property
    def n_members(self) -> int:
        return len(self.models)

    def reset(self, case_ids: np.ndarray, initial_state: np.ndarray, t0_s: np.ndarray,
              rng: np.random.Generator) -> np.ndarray:
        b = len(case_ids)
        self._carry = [m.begin(b) for m in self.models]
        self._pump_state = None
        self.member = rng.integers(self.n_members, size=b).astype(np.int64)
        self._noise_rng = (None if self.residuals is None
                           else np.random.default_rng(rng.integers(2**63)))
        self.disagreement = np.zeros(b)
        return initial_state

    def step(self, state_raw: np.ndarray, doses_ml: np.ndarray) -> np.ndarray:
        if len(self.member) != len(state_raw):
            raise RuntimeError("EnsembleDynamics.step before reset (or with another batch size)")
        x = make_inputs(state_raw, doses_ml, self.feature_set)
        cur = state_raw[:, NEXT_STATE_IN_STATE]
        b = len(state_raw)
        ys = np.empty((self.n_members, b, len(NEXT_STATE)))
        for k, model in enumerate(self.models):
            y, self._carry[k] = model.advance(self._carry[k], x)
            ys[k] = np.where(np.isnan(y), cur, y)
        conc = None
        if self.pump is not None:
            if self._pump_state is None:
                self._pump_state = self.pump.start(state_raw[:, _COV_IN_STATE],
                                                   state_raw[:, _PUMP_IN_STATE])
            conc = self.pump.step(self._pump_state, state_raw[:, _PUMP_IN_STATE], doses_ml)
            ys[:, :, _PUMP_IN_NEXT] = conc
        y = ys[self.member, np.arange(b)]  # a copy (fancy indexing)
        if self.clip:
            np.clip(ys, _LO, _HI, out=ys)
        bis = ys[:, :, _BIS_NEXT]
        self.disagreement = np.std(bis - bis[0], axis=0)  # shift-free: exactly 0 if all agree
        if self._noise_rng is not None:
            y += self.residuals.sample(b, self._noise_rng)
            if conc is not None:
                y[:, _PUMP_IN_NEXT] = conc
        if self.clip:
            np.clip(y, _LO, _HI, out=y)
        return y


def ensemble_dynamics(sim: Any, *, n_members: int = 1, residual_noise: bool = False,
                      ) -> EnsembleDynamics:
    """:class:`EnsembleDynamics` of a loaded simulator: its first ``n_members`` members, its
    pump as :meth:`~vdmadrl.sim.simulator.Simulator.dynamics`, its residuals if asked."""
    base = sim.dynamics()
    return EnsembleDynamics(load_members(sim, n_members),
                            residuals=load_residuals(sim) if residual_noise else None,
                            clip=base.clip, pump=base.pump)


# ---------------------------------------------------------------------------------------------
# MOPO and MOReL
# ---------------------------------------------------------------------------------------------


class UncertaintyPenaltyEnv:
    """MOPO's reward penalty and MOReL's halting over a batched env (the
    :class:`~vdmadrl.marl.online.BatchedEnv` protocol), reading ``env.dynamics.disagreement``
    ((B,) BIS points, :class:`EnsembleDynamics`) after each step.

    For each slot that stepped (``info["active"]``) with disagreement ``u``:

    * MOPO (Yu et al. 2020): reward ``r - mopo_lambda * u / 50``;
    * MOReL (Kidambi et al. 2020): where ``u > morel_threshold`` the slot halts: this step
      reports ``terminated=True`` (``truncated=False``) and reward ``morel_penalty`` (in
      place of the penalized reward); the slot is then frozen in the env below like a
      finished case (its ``active`` flag cleared) and keeps reporting ``terminated=True``
      with reward 0.

    ``info`` gains ``"disagreement"`` (B,) BIS points, ``"halted"`` (B,) bool and
    ``"reward_unpenalized"`` (B,); ``info["reward"]`` becomes the penalized reward. Other
    attributes are the env's.
    """

    def __init__(self, env: Any, *, mopo_lambda: float = 0.0, morel_threshold: float | None = None,
                 morel_penalty: float = 0.0) -> None:
        if not mopo_lambda >= 0:
            raise ValueError(f"mopo_lambda must be >= 0, got {mopo_lambda!r}")
        if morel_threshold is not None and not morel_threshold > 0:
            raise ValueError(f"morel_threshold must be > 0 or None, got {morel_threshold!r}")
        if not hasattr(getattr(env, "dynamics", None), "disagreement"):
            raise ValueError("mopo_lambda / morel_threshold need dynamics that report a "
                             "disagreement (an ensemble: TrainEnvConfig.ensemble >= 2)")
        self.env = env
        self.mopo_lambda = float(mopo_lambda)
        self.morel_threshold = morel_threshold
        self.morel_penalty = float(morel_penalty)
        self.halted = np.zeros(env.batch_size, dtype=bool)

    def __getattr__(self, name: str) -> Any:
        if name == "env":
            raise AttributeError(name)
        return getattr(self.env, name)

    @property
    def batch_size(self) -> int:
        return self.env.batch_size

    @property
    def last_actions(self) -> np.ndarray:
        return self.env.last_actions

    def reset(self, case_ids: np.ndarray, *, seed: Any = None) -> np.ndarray:
        state = self.env.reset(case_ids, seed=seed)
        self.halted = np.zeros(self.env.batch_size, dtype=bool)
        return state

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                                 dict]:
        state, reward, terminated, truncated, info = self.env.step(actions)
        b = len(reward)
        active = np.asarray(info.get("active", np.ones(b, dtype=bool)), dtype=bool) & ~self.halted
        u = np.asarray(self.env.dynamics.disagreement, dtype=np.float64)
        raw = np.asarray(info.get("reward", reward), dtype=np.float64)
        r = np.where(active, raw - self.mopo_lambda * u / BIS_SCALE, 0.0)
        halt = np.zeros(b, dtype=bool)
        if self.morel_threshold is not None:
            halt = active & (u > self.morel_threshold)
            r = np.where(halt, self.morel_penalty, r)
            inner_active = getattr(self.env, "active", None)
            if isinstance(inner_active, np.ndarray) and halt.any():
                inner_active[halt] = False  # freeze the slot below, as a finished case
        self.halted |= halt
        terminated = np.asarray(terminated, dtype=bool) | self.halted
        truncated = np.asarray(truncated, dtype=bool) & ~terminated
        info = {**info, "disagreement": u.copy(), "halted": self.halted.copy(),
                "reward_unpenalized": raw, "reward": r}
        return state, r.astype(np.float32), terminated, truncated, info
