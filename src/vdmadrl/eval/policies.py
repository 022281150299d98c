"""Policies that :func:`vdmadrl.eval.rollout.rollout` can run on a patient, one protocol for all.

A policy sees an :class:`Observation` of B patients every 30-s step and returns ``(B, 2)``
actions, column 0 propofol and column 1 remifentanil, in one of two kinds
(:attr:`Policy.output`):

* ``"levels"``: int64 indices into the env's :class:`~vdmadrl.sim.spaces.ActionLevels` (the
  trained agents; the paper's protocol);
* ``"ml"``: float mL of each syringe (20 mg/mL propofol, 20 ug/mL remifentanil) infused over
  the next 30 s, clipped by the rollout to [0, pump maximum] (the PID, the TCI clinician and
  the replay of the recorded doses; not restricted to the agents' levels).

The PID exists in both kinds: ``PIDPolicy()`` (``"pid"``, continuous mL) and
``PIDPolicy(levels=env.levels)`` (``"pid_levels"``: the same controller on the agents'
levels), so that "agents vs PID" can be read apart from "discrete vs continuous doses".

``reset(obs)`` is called once per batch with the first observation, before any ``act``. The
rollout ignores the actions of slots whose case has ended (``obs.active`` False).

Policies here:

* :class:`GreedyAgentPolicy`: a trained :class:`~vdmadrl.marl.learner.Learner`, each agent's
  greedy (argmax-Q) level, decentralised (:meth:`Learner.greedy_actions`);
* :class:`PIDPolicy`: a PID on BIS for propofol (target 50, anti-windup) with remifentanil at a
  fixed ratio (:class:`PIDConfig`), in mL or, with ``levels``, on the agents' levels;
* :class:`ClinicianAdapter`: the synthetic clinician of :mod:`vdmadrl.physiology` (effect-site
  targets through Orchestra-like TCI pumps);
* :class:`ReferencePolicy`: a d3rlpy reference over the joint action
  (:mod:`vdmadrl.marl.reference`), greedy; :func:`load_policy` loads either from a run folder;
* :class:`ReplayPolicy`: the recorded doses of each case, open loop (how far the patient
  model is from the record under the same doses).

"Human experience" (the paper's baseline) is not a policy: it is the recorded trajectory
itself, :func:`vdmadrl.eval.rollout.human_frame`.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np
import pandas as pd

from vdmadrl.io import read_json
from vdmadrl.signals import PUMP_MAX_ML_PER_STEP, STEP_S, SYRINGE_CONC
from vdmadrl.sim.features import STATE_INDEX
from vdmadrl.sim.levels import load_run_levels
from vdmadrl.sim.spaces import NO_PREVIOUS_ACTION, ActionLevels

__all__ = [
    "ClinicianAdapter",
    "GreedyAgentPolicy",
    "Observation",
    "PIDConfig",
    "PIDPolicy",
    "Policy",
    "PolicyMeta",
    "ReferencePolicy",
    "ReplayPolicy",
    "load_policy",
    "run_meta",
]

log = logging.getLogger(__name__)

_BIS = STATE_INDEX["bis"]
_WEIGHT = STATE_INDEX["weight"]


@dataclass(frozen=True, eq=False)
class Observation:
    """What every policy sees at one step, for B patients.

    Attributes:
        state: (B, 15) float32, the encoded state (what the agents were trained on).
        state_raw: (B, 15) float64, the state in physical units, :data:`vdmadrl.signals.STATE`
            order (age, sex, weight, height, bis, mbp, hr, bt, rr, ppf_cp, ppf_ce, rftn_cp,
            rftn_ce, ppf_vol, rftn_vol).
        step: (B,) int64 steps since the case's first record.
        t_s: (B,) float64 time of the record, s from casestart.
        caseid: (B,) int64.
        last_actions: (B, 2) int64 level of the previous step's action
            (:data:`~vdmadrl.sim.spaces.NO_PREVIOUS_ACTION` before the first step, as in
            training; for ``"ml"`` policies the nearest level of the dose given).
        last_doses_ml: (B, 2) float64 mL given over the previous step (0 before the first).
        active: (B,) bool, False once the slot's case has ended.
    """

    state: np.ndarray
    state_raw: np.ndarray
    step: np.ndarray
    t_s: np.ndarray
    caseid: np.ndarray
    last_actions: np.ndarray
    last_doses_ml: np.ndarray
    active: np.ndarray

    @property
    def batch_size(self) -> int:
        return int(self.state_raw.shape[0])


@dataclass(frozen=True)
class PolicyMeta:
    """How a policy's rows are labelled in the tidy frame.

    Attributes:
        name: the ``policy`` column, e.g. ``"qmix/online/seed0"``, ``"pid"``, ``"clinician"``.
        mixer: registry key of the mixer for trained agents, else ``""``.
        mode: ``"online"``/``"offline"`` for trained agents, else ``""``.
        seed: the training seed, -1 if not applicable.
    """

    name: str
    mixer: str = ""
    mode: str = ""
    seed: int = -1

    def __post_init__(self) -> None:
        if not self.name:
            raise ValueError("a policy needs a non-empty name")
        if self.mode not in ("", "online", "offline"):
            raise ValueError(f"mode must be '', 'online' or 'offline', got {self.mode!r}")


@runtime_checkable
class Policy(Protocol):
    """The policy protocol (see the module docstring)."""

    meta: PolicyMeta
    output: Literal["levels", "ml"]

    def reset(self, obs: Observation) -> None: ...

    def act(self, obs: Observation) -> np.ndarray: ...


# ---------------------------------------------------------------------------------------------
# trained agents
# ---------------------------------------------------------------------------------------------


class GreedyAgentPolicy:
    """The trained agents, greedy: ``argmax_u Q_i(s, u_prev_i, u)`` per agent (decentralised).

    Args:
        learner: a :class:`~vdmadrl.marl.learner.Learner` (anything with
            ``greedy_actions(state (B, S) tensor, last_actions (B, N) tensor) -> (B, N)``).
        meta: its labels.
        levels: None (default): the agents act on the simulator's levels and output level
            indices (``output = "levels"``). Else the run's own levels
            (:mod:`vdmadrl.sim.levels`, ``levels.json`` of the run): the agents output mL
            (``output = "ml"``), the dose of each greedy level (per-kg levels times the
            slot's weight), which the env gives as such; the evaluation's reward and metrics
            are the same as for any policy.

        inputs: the run's extra agent inputs (a :class:`~vdmadrl.sim.inputs.AgentInputs`;
            None: the encoded state alone, the paper's agents). The policy keeps their running
            state: reset at :meth:`reset` from ``obs.state_raw``, advanced at every
            :meth:`act` for the slots that stepped, so the agents see what they were trained on.

    The agents' "previous action" input is the env's (``obs.last_actions``), which starts at
    :data:`~vdmadrl.sim.spaces.NO_PREVIOUS_ACTION` as in training; with their own levels it
    is their own last level (from the same start), not the env's nearest simulator level.
    Recurrent agents (a learner with ``initial_hidden``,
    :class:`~vdmadrl.marl.recurrent.RecurrentLearner`) carry their hidden state from one
    ``act`` to the next (one step each, as in training), on the same inputs and levels;
    :meth:`reset` zeroes it.
    """

    output: Literal["levels", "ml"] = "levels"

    def __init__(self, learner: Any, meta: PolicyMeta, *, inputs: Any = None,
                 levels: ActionLevels | None = None) -> None:
        self.learner = learner
        self.meta = meta
        self.inputs = None if inputs is None or inputs.is_identity else inputs
        want = getattr(learner, "state_dim", None)
        if self.inputs is not None and want is not None and self.inputs.dim() != want:
            raise ValueError(f"inputs give {self.inputs.dim()} numbers per observation but the "
                             f"learner's state_dim is {want}")
        self._obs: np.ndarray | None = None
        self.levels = levels
        if levels is not None:
            k = getattr(learner, "n_actions", levels.n_levels)
            if k != levels.n_levels:
                raise ValueError(f"{meta.name}: the learner has {k} action levels, its levels "
                                 f"{levels.n_levels}")
            self.output = "ml"
        self._last = np.zeros((0, 2), dtype=np.int64)
        self._hidden: Any = None  # recurrent agents: (B, N, H) between two acts

    @classmethod
    def from_run(cls, run_dir: str | Path, *, name: str | None = None) -> GreedyAgentPolicy:
        """Load ``run_dir/model.pt`` and label it from ``run_dir/config.json`` (the files of
        :func:`vdmadrl.marl.train.run_training`): ``"<mixer>/<mode>/seed<seed>"``, where the
        seed is the run's replicate label in ``inputs.json`` when there is one (a run of the
        ``reproduce`` grid trains with a child seed of the master seed), prefixed by
        ``"<variant>:"`` for a run of an ablation variant."""
        from vdmadrl.marl.recurrent import load_learner

        run_dir = Path(run_dir)
        model, cfg_path = run_dir / "model.pt", run_dir / "config.json"
        for p in (model, cfg_path):
            if not p.exists():
                raise FileNotFoundError(f"{p} does not exist; is {run_dir} a finished training run?")
        cfg = read_json(cfg_path, what="run config", required=("learner", "mode", "seed"))
        try:
            mixer, mode, seed = cfg["learner"]["mixer"], cfg["mode"], int(cfg["seed"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"run config {cfg_path} is damaged or not a run config "
                             f"(learner.mixer, mode, seed: {type(exc).__name__}: {exc})") from None
        meta = run_meta(run_dir, mixer=mixer, mode=mode, seed=seed, name=name)
        return cls(load_learner(model), meta, inputs=_run_inputs(cfg),
                   levels=load_run_levels(run_dir))

    def reset(self, obs: Observation) -> None:
        self._last = np.full((obs.batch_size, 2), NO_PREVIOUS_ACTION, dtype=np.int64)
        if self.inputs is not None:
            self._obs = self.inputs.reset(obs.state_raw, obs.state)
            self._step, self._active = obs.step.copy(), obs.active.copy()
        if hasattr(self.learner, "initial_hidden"):
            self._hidden = self.learner.initial_hidden(obs.batch_size)

    def act(self, obs: Observation) -> np.ndarray:
        import torch

        state = obs.state
        if self.inputs is not None:
            if self._obs is None or len(self._obs) != obs.batch_size:
                raise RuntimeError("GreedyAgentPolicy.act before reset")
            # a slot moved on when it was active at the previous observation and time passed
            stepped = self._active & (obs.step != self._step)
            if stepped.any():
                self._obs = self.inputs.observe(obs.state_raw, obs.state, stepped)
            self._step, self._active = obs.step.copy(), obs.active.copy()
            state = self._obs
        if self.levels is not None and self._last.shape != (obs.batch_size, 2):
            raise RuntimeError("GreedyAgentPolicy.act before reset")
        last = obs.last_actions if self.levels is None else self._last
        state_t = torch.from_numpy(np.asarray(state, np.float32))
        last_t = torch.from_numpy(np.asarray(last, np.int64))
        with torch.no_grad():
            if hasattr(self.learner, "initial_hidden"):
                if self._hidden is None or self._hidden.shape[0] != obs.batch_size:
                    raise RuntimeError("GreedyAgentPolicy.act before reset")
                a, self._hidden = self.learner.greedy_step(state_t, last_t, self._hidden)
            else:
                a = self.learner.greedy_actions(state_t, last_t)
        a = np.asarray(a.cpu().numpy(), dtype=np.int64)
        if self.levels is None:
            return a
        self._last = np.where(np.asarray(obs.active)[:, None], a, self._last)
        if self.levels.per_kg:
            return self.levels.doses(a, weight_kg=obs.state_raw[:, _WEIGHT])
        return self.levels.doses(a)



class ReferencePolicy:
    """A fitted d3rlpy reference (:mod:`vdmadrl.marl.reference`) as an evaluation
    :class:`Policy`: the greedy joint action of the d3rlpy Q network, split into the two drugs' levels (``"levels"``).

    Args:
        algo: a fitted d3rlpy discrete Q-learning algorithm (``predict(obs) -> (B,)``).
        n_levels: K.
        meta: its labels.

    It also has :meth:`greedy_actions` (torch in and out, like
    :meth:`~vdmadrl.marl.learner.Learner.greedy_actions`), which is what the off-policy
    estimates call.
    """

    output: Literal["levels", "ml"] = "levels"

    def __init__(self, algo: Any, n_levels: int, meta: Any) -> None:
        self.algo = algo
        self.n_levels = int(n_levels)
        self.meta = meta

    @classmethod
    def from_run(cls, run_dir: str | Path, *, name: str | None = None) -> ReferencePolicy:
        """Load a :func:`train_reference` folder, labelled ``"d3rlpy_<algo>/offline/seed<s>"``
        (the seed: the replicate of ``inputs.json`` when there is one; ``"<variant>:"``
        before it for a run of an ablation variant)."""
        from vdmadrl.marl.reference import (
            CONFIG_FILE,
            D3RLPY_FILE,
            KIND,
            MODEL_FILE,
            is_reference_run,
            load_fitted,
        )

        run_dir = Path(run_dir)
        for f in (CONFIG_FILE, D3RLPY_FILE, MODEL_FILE):
            if not (run_dir / f).exists():
                raise FileNotFoundError(f"{run_dir / f} does not exist; is {run_dir} a finished "
                                        "reference run?")
        if not is_reference_run(run_dir):
            raise ValueError(f"{run_dir / CONFIG_FILE} is not a reference run's (kind {KIND!r})")
        cfg = read_json(run_dir / CONFIG_FILE, what="run config",
                        required=("seed", "mixer", "n_levels"))
        meta = run_meta(run_dir, mixer=cfg["mixer"], mode="offline", seed=int(cfg["seed"]),
                        name=name)
        return cls(load_fitted(run_dir), int(cfg["n_levels"]), meta)

    def joint_greedy(self, state: np.ndarray, last_actions: np.ndarray) -> np.ndarray:
        """Greedy joint indices ``(B, S), (B, N) -> (B,)``."""
        from vdmadrl.marl.reference import reference_observation

        obs = reference_observation(state, last_actions, self.n_levels)
        return np.asarray(self.algo.predict(obs), dtype=np.int64).reshape(-1)

    def greedy_levels(self, state: np.ndarray, last_actions: np.ndarray) -> np.ndarray:
        """Greedy levels ``(B, S), (B, N) -> (B, N)`` int64."""
        from vdmadrl.marl.losses import joint_levels

        n_agents = np.asarray(last_actions).shape[1]
        return joint_levels(self.joint_greedy(state, last_actions), self.n_levels, n_agents)

    def greedy_actions(self, state: Any, last_actions: Any) -> Any:
        """:meth:`greedy_levels` on torch tensors (the Learner's signature)."""
        import torch

        a = self.greedy_levels(state.detach().cpu().numpy(), last_actions.detach().cpu().numpy())
        return torch.from_numpy(a)

    def reset(self, obs: Observation) -> None:
        pass

    def act(self, obs: Observation) -> np.ndarray:
        return self.greedy_levels(obs.state, obs.last_actions)


def load_policy(run_dir: str | Path) -> GreedyAgentPolicy | ReferencePolicy:
    """The evaluation policy of a training run folder, whatever trained it: a
    :class:`ReferencePolicy` for a d3rlpy reference run (``config.json`` of kind
    ``"d3rlpy_reference"``), else the trained agents, :meth:`GreedyAgentPolicy.from_run`."""
    from vdmadrl.marl.reference import is_reference_run

    if is_reference_run(run_dir):
        return ReferencePolicy.from_run(run_dir)
    return GreedyAgentPolicy.from_run(run_dir)


def run_meta(run_dir: str | Path, *, mixer: str, mode: str, seed: int,
             name: str | None = None) -> PolicyMeta:
    """A trained run's labels: ``"<mixer>/<mode>/seed<k>"``, where ``k`` is the run's
    replicate in ``inputs.json`` when there is one (a run of a grid trains with a child seed
    of the master seed, and is labelled by its replicate), prefixed by ``"<variant>:"`` for a
    run of an ablation variant; ``name`` replaces the label."""
    inputs = Path(run_dir) / "inputs.json"
    variant = ""
    if inputs.exists():
        info = read_json(inputs, what="training-run file", required=())
        try:
            seed = int(info.get("replicate", seed))
        except (TypeError, ValueError):
            raise ValueError(f"training-run file {inputs}: replicate "
                             f"{info.get('replicate')!r} is not a number") from None
        variant = str(info.get("variant", ""))
    label = f"{mixer}/{mode}/seed{seed}"
    return PolicyMeta(name or (f"{variant}:{label}" if variant else label), mixer=mixer,
                      mode=mode, seed=seed)


def _run_inputs(cfg: dict[str, Any]) -> Any:
    """The :class:`~vdmadrl.sim.inputs.AgentInputs` of a run's ``config.json`` (None when it
    has none or they are the paper's: the encoded state alone)."""
    from vdmadrl.marl.config import InputsConfig, config_from_dict
    from vdmadrl.sim.inputs import AgentInputs

    if not cfg.get("inputs"):
        return None
    inputs = AgentInputs.from_config(config_from_dict(InputsConfig, cfg["inputs"],
                                                      _where="inputs"))
    return None if inputs.is_identity else inputs


# ---------------------------------------------------------------------------------------------
# PID
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PIDConfig:
    """A PID on BIS for propofol, remifentanil at a fixed ratio.

    The controller works in weight-normalised propofol rate (mg/kg/h) so one set of gains
    fits every patient size. The gains are this project's own tuning, not a published
    controller: on 60 simulated adults (Schnider PK, BIS = 95 (1 - Ce^2.5 / (Ce^2.5 +
    EC50^2.5)), EC50 3.4 ug/mL with 25 % log-normal variability, BIS noise SD 2, no
    stimulation) they take BIS below 60 in about 2 min, with a mean nadir of about 44 and a
    maintenance MDAPE of about 3 %; ``tests/eval/test_policies.py`` checks this loop. They
    were not tuned on the learned patient model, on the true patients of the synthetic cohort
    nor on any recorded case, and no published controller is reproduced here.

    What the PID has that the agents do not: an integral of the BIS error over the whole case
    (the agents see the current state and their previous level, no running error), a
    derivative on the previous BIS, and, in mL (``PIDPolicy()``), continuous doses from 0 to
    the pump's maximum, an induction bolus included, where the agents choose among the K
    levels of :class:`~vdmadrl.sim.spaces.ActionLevels` (fitted on recorded per-step volumes:
    their top level is far below a bolus). ``PIDPolicy(levels=...)`` takes the last
    advantage away: the same controller, its two doses rounded to the agents' levels.
    Parallel form, sampled every ``dt_s``:

        e_k   = BIS_k - target                               (> 0: too light, more propofol)
        I_k   = I_{k-1} + e_k * dt_min                       (only when not saturating, below)
        D_k   = (BIS_k - BIS_{k-1}) / dt_min                 (on the measurement: no target kick)
        u_k   = bias + kp * (e_k + I_k / ti_min + td_min * D_k)   [mg/kg/h]
        ppf_k = clip(u_k, 0, u_max) * weight / 20 mg/mL * dt_s / 3600   [mL per step]
        rftn_k = min(rftn_ml_per_ppf_ml * ppf_k, max_ml_per_step)

    Anti-windup by conditional integration (clamping): the integrator does not move when the
    output with the current integral is saturated (at 0 or at the pump maximum) and the error
    pushes further into the saturation. A missing BIS (NaN) counts as no error for that step.

    Attributes:
        target_bis: set point.
        kp: proportional gain, (mg/kg/h) per BIS unit.
        ti_min: integral time, min (``inf`` disables the integral).
        td_min: derivative time, min (0 disables the derivative).
        bias_mg_kg_h: the rate at zero error, a typical maintenance rate.
        rftn_ml_per_ppf_ml: mL of remifentanil 20 ug/mL per mL of propofol 20 mg/mL, i.e. ug
            of remifentanil per mg of propofol (1.5: 6 mg/kg/h propofol goes with 0.15
            ug/kg/min remifentanil). :meth:`PIDPolicy.ratio_from_dataset` measures it.
        max_ml_per_step: the pump's maximum per step (1200 mL/h over 30 s = 10 mL).
        dt_s: the control interval, s.
    """

    target_bis: float = 50.0
    kp: float = 0.35
    ti_min: float = 12.0
    td_min: float = 0.25
    bias_mg_kg_h: float = 6.0
    rftn_ml_per_ppf_ml: float = 1.5
    max_ml_per_step: float = PUMP_MAX_ML_PER_STEP
    dt_s: float = STEP_S

    def __post_init__(self) -> None:
        for name in ("kp", "ti_min", "max_ml_per_step", "dt_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"PIDConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("td_min", "bias_mg_kg_h", "rftn_ml_per_ppf_ml"):
            if getattr(self, name) < 0:
                raise ValueError(f"PIDConfig.{name} must be >= 0, got {getattr(self, name)}")


class PIDPolicy:
    """The PID of :class:`PIDConfig`, one independent controller per slot.

    Args:
        config: gains and limits (default :class:`PIDConfig`).
        meta: labels (default ``"pid"``, or ``"pid_levels"`` with ``levels``).
        levels: ``None`` (default): output mL, continuous. Else the agents' action levels:
            output level indices (:attr:`output` ``"levels"``), the nearest level of each
            dose (:meth:`~vdmadrl.sim.spaces.ActionLevels.nearest`, ties to the lower), so
            the PID gives exactly the doses an agent can give. Its propofol then saturates at
            the top propofol level instead of the pump's maximum, and the anti-windup clamps
            there (a PID that did not know its actuator's range would wind up during
            induction, where it asks for more than the top level); remifentanil follows the
            propofol command at the fixed ratio before its own rounding. Otherwise the two
            controllers are the same.
    """

    def __init__(self, config: PIDConfig | None = None, meta: PolicyMeta | None = None, *,
                 levels: ActionLevels | None = None) -> None:
        self.config = config or PIDConfig()
        self.levels = levels
        self.output: Literal["levels", "ml"] = "ml" if levels is None else "levels"
        self.meta = meta or PolicyMeta("pid" if levels is None else "pid_levels")
        self._integral = np.zeros(0)
        self._prev_bis = np.zeros(0)

    @staticmethod
    def ratio_from_dataset(df: pd.DataFrame) -> float:
        """Remifentanil-to-propofol mL ratio of the recorded doses: ``sum rftn_dose /
        sum ppf_dose`` over the rows of ``df`` (e.g. the training split)."""
        ppf, rftn = np.nansum(df["ppf_dose"].to_numpy()), np.nansum(df["rftn_dose"].to_numpy())
        if not ppf > 0:
            raise ValueError("no propofol in the data: cannot measure the dose ratio")
        return float(rftn / ppf)

    def reset(self, obs: Observation) -> None:
        b = obs.batch_size
        self._integral = np.zeros(b)
        self._prev_bis = np.asarray(obs.state_raw[:, _BIS], dtype=np.float64).copy()

    def act(self, obs: Observation) -> np.ndarray:
        c = self.config
        if self._integral.shape != (obs.batch_size,):
            raise RuntimeError("PIDPolicy.act before reset")
        dt_min = c.dt_s / 60.0
        bis = np.asarray(obs.state_raw[:, _BIS], dtype=np.float64)
        weight = np.asarray(obs.state_raw[:, _WEIGHT], dtype=np.float64)
        e = np.nan_to_num(bis - c.target_bis)
        prev = np.where(np.isfinite(self._prev_bis), self._prev_bis, bis)
        d = np.nan_to_num((bis - prev) / dt_min)
        mg_kg_h_per_ml = SYRINGE_CONC["ppf"] / weight / (c.dt_s / 3600.0)
        ppf_max_ml = (c.max_ml_per_step if self.levels is None
                      else min(c.max_ml_per_step, float(self.levels.ml[0, -1])))
        u_max = ppf_max_ml * mg_kg_h_per_ml
        u_old = c.bias_mg_kg_h + c.kp * (e + self._integral / c.ti_min + c.td_min * d)
        wind = ((u_old >= u_max) & (e > 0)) | ((u_old <= 0) & (e < 0))
        integral = np.where(wind, self._integral, self._integral + e * dt_min)
        u = c.bias_mg_kg_h + c.kp * (e + integral / c.ti_min + c.td_min * d)
        u = np.clip(u, 0.0, u_max)
        self._integral = integral
        self._prev_bis = np.where(np.isfinite(bis), bis, self._prev_bis)
        ppf = u / mg_kg_h_per_ml
        rftn = np.minimum(c.rftn_ml_per_ppf_ml * ppf, c.max_ml_per_step)
        doses = np.stack([ppf, rftn], axis=1)
        return doses if self.levels is None else self.levels.nearest(doses)


# ---------------------------------------------------------------------------------------------
# synthetic clinician
# ---------------------------------------------------------------------------------------------


class ClinicianAdapter:
    """The synthetic clinician with its TCI pumps as a :class:`Policy` (outputs mL).

    Wraps the physiology's :class:`~vdmadrl.physiology.clinician.ClinicianPolicy` (the
    rule-based clinician setting effect-site targets, plus its propofol and remifentanil
    Orchestra pumps): anything with ``reset()`` and ``act(t_s: float, bis, mbp, hr, dt_s)
    -> (ppf_ml (n,), rftn_ml (n,))``, ``t_s`` a float or each case's own time ``(n,)``. The
    adapter builds one for the batch with ``make(case_ids)`` and calls it with each case's
    time and the monitored BIS, MAP and HR.

    Args:
        make: ``make(case_ids (n,)) -> ClinicianPolicy`` for those cases, in that order
            (their clinician styles, timelines and covariates, e.g. from the synthetic
            cohort's ``true_patients.parquet``).
        meta: labels (default ``"clinician"``).
        dt_s: the step, s.
    """

    output: Literal["levels", "ml"] = "ml"

    def __init__(self, make: Callable[[np.ndarray], Any], meta: PolicyMeta | None = None, *,
                 dt_s: float = STEP_S) -> None:
        self.make = make
        self.meta = meta or PolicyMeta("clinician")
        self.dt_s = float(dt_s)
        self._policy: Any = None

    @classmethod
    def from_true_patients(cls, true_patients: pd.DataFrame,
                           meta: PolicyMeta | None = None) -> ClinicianAdapter:
        """From a synthetic cohort's ``true_patients`` table (one row per case: ``caseid``,
        the covariates, the ``clin_*`` style and the timeline columns ``induction``,
        ``intubation``, ``opstart``, ``opend``, ``aneend``, s from casestart): each case
        gets its own clinician style and timeline, the pumps its covariates."""
        from vdmadrl.physiology.clinician import ClinicianPolicy, ClinicianStyle, SyntheticClinician
        from vdmadrl.physiology.covariates import Covariates

        need = ["caseid", "age", "weight", "height", "sex", "induction", "intubation", "opstart",
                "opend", "aneend"]
        missing = [c for c in need if c not in true_patients.columns]
        if missing:
            raise ValueError(f"true_patients lacks columns {missing}")
        table = true_patients.set_index("caseid", drop=False)

        def make(case_ids: np.ndarray) -> Any:
            absent = [int(c) for c in case_ids if int(c) not in table.index]
            if absent:
                raise ValueError(f"cases {absent[:5]} have no row in true_patients")
            rows = table.loc[np.asarray(case_ids, dtype=np.int64)]
            col = {c: rows[c].to_numpy(np.float64) for c in need[1:]}
            clinician = SyntheticClinician(
                ClinicianStyle.from_frame(rows), induction_s=col["induction"],
                intubation_s=col["intubation"], opstart_s=col["opstart"],
                opend_s=col["opend"], aneend_s=col["aneend"])
            cov = Covariates(age=col["age"], weight=col["weight"], height=col["height"],
                             sex=col["sex"])
            return ClinicianPolicy(clinician, cov)

        return cls(make, meta)

    def reset(self, obs: Observation) -> None:
        self._policy = self.make(obs.caseid.copy())
        self._policy.reset()

    def act(self, obs: Observation) -> np.ndarray:
        if self._policy is None:
            raise RuntimeError("ClinicianAdapter.act before reset")
        s = obs.state_raw
        ppf, rftn = self._policy.act(np.asarray(obs.t_s, dtype=np.float64), s[:, _BIS],
                                     s[:, STATE_INDEX["mbp"]], s[:, STATE_INDEX["hr"]],
                                     dt_s=self.dt_s)
        return np.column_stack([ppf, rftn])


# ---------------------------------------------------------------------------------------------
# replay
# ---------------------------------------------------------------------------------------------


class ReplayPolicy:
    """The recorded doses of each case, in order, open loop; outputs mL.

    Step k of a case gets the recorded dose of its (k + first step)-th record; a step the
    record lacks (a gap) repeats the last recorded dose before it.

    Args:
        dataset: rows in the dataset schema (``caseid, step, ppf_dose, rftn_dose``).
        meta: labels (default ``"replay"``).
    """

    output: Literal["levels", "ml"] = "ml"

    def __init__(self, dataset: pd.DataFrame, meta: PolicyMeta | None = None) -> None:
        self.meta = meta or PolicyMeta("replay")
        self._doses: dict[int, np.ndarray] = {}
        df = dataset.sort_values(["caseid", "step"], kind="stable")
        for cid, g in df.groupby("caseid", sort=False):
            steps = g["step"].to_numpy(np.int64)
            steps = steps - steps.min()
            d = np.full((int(steps.max()) + 1, 2), np.nan)
            d[steps] = g[["ppf_dose", "rftn_dose"]].to_numpy(np.float64)
            d = pd.DataFrame(d).ffill().fillna(0.0).to_numpy()
            self._doses[int(cid)] = d

    def reset(self, obs: Observation) -> None:
        missing = [int(c) for c in obs.caseid if int(c) not in self._doses]
        if missing:
            raise ValueError(f"ReplayPolicy has no record of cases {missing[:5]}")

    def act(self, obs: Observation) -> np.ndarray:
        out = np.zeros((obs.batch_size, 2))
        for i, (c, k) in enumerate(zip(obs.caseid, obs.step, strict=True)):
            d = self._doses[int(c)]
            out[i] = d[min(int(k), len(d) - 1)]
        return out
