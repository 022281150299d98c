"""The training side of a run: its env (online) and its transitions (offline), built from the
run's :class:`~vdmadrl.marl.config.TrainConfig` in one place.

The paper's run is the default of every option: the simulator's fitted model as the
dynamics, the Gaussian BIS reward with sigma 20, the simulator's action levels and the
encoded state as the agents' input. The options of the robust-agent study
(:class:`~vdmadrl.marl.config.TrainEnvConfig`, :class:`~vdmadrl.marl.config.InputsConfig`)
each enter at one step of the composition below:

1. :func:`run_levels`: the action levels of the run (the simulator's, or refitted);
2. :func:`train_dynamics`: what moves the patients (the model, an ensemble, the physiology
   engine on virtual patients, or a mix);
3. :func:`train_reward`: the reward the agents learn from;
4. :func:`wrap_env`: wrappers over the batched env (uncertainty penalty and halting, action
   change penalty, extra agent inputs).

:func:`training_env` and :func:`training_transitions` compose them for the online and the
offline mode; :func:`value_check_env` is the env the value check rolls the greedy policy out
in (:mod:`vdmadrl.marl.value_check`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal, Protocol

import pandas as pd

from vdmadrl.checks import positive, within
from vdmadrl.sim.inputs import AgentInputs, InputsConfig, InputsEnv, with_logged_inputs
from vdmadrl.sim.reward import RewardFn, get_reward
from vdmadrl.sim.spaces import ActionLevels, Transitions, transitions_from_dataset

__all__ = ["ENV_SOURCES", "MAX_ENSEMBLE", "MAX_LEVELS", "RunSettings", "TrainEnvConfig",
           "run_levels", "seed_free", "train_dynamics", "train_reward", "training_env",
           "training_transitions", "value_check_env", "wrap_env"]

MAX_ENSEMBLE = 100
"""The most patient models in an ensemble."""
MAX_LEVELS = 64
"""The most action levels per drug (64 x 64 joint actions: ``max_joint_actions``'s default)."""
ENV_SOURCES: tuple[str, ...] = ("model", "physiology", "mixed")
"""Where online training episodes run (:class:`TrainEnvConfig`)."""


@dataclass(frozen=True)
class TrainEnvConfig:
    """The training environment and reward (the paper: the one fitted forest, deterministic,
    the Gaussian BIS reward with sigma 20, the simulator's action levels).

    The evaluation always scores with the paper's reward on the simulator's doses in mL, so
    these options change what the agents learn from, never what they are judged on.
    """

    source: str = "model"
    """Online episodes run in: ``"model"`` (the fitted patient model, the paper),
    ``"physiology"`` (the physiology engine on virtual patients drawn from the population
    priors, with surgical stimulation and monitor noise, never a test case's true patient:
    domain randomization, :mod:`vdmadrl.sim.randomized`) or ``"mixed"`` (each round in one
    or the other). Offline runs ignore it: their data are the record."""
    physiology_fraction: float = 0.5
    """``"mixed"``: the probability that a round of episodes runs in the physiology engine."""
    ensemble: int = 1
    """Patient models the env draws one from per episode (1: the simulator's own model; more
    need a simulator fitted with at least that many members)."""
    mopo_lambda: float = 0.0
    """MOPO (Yu et al. 2020): reward minus ``mopo_lambda`` times the ensemble's disagreement
    on the next BIS (its SD across members, in BIS points / 50); needs ``ensemble >= 2``."""
    morel_threshold: float | None = None
    """MOReL (Kidambi et al. 2020): halt an episode (a termination) where the ensemble's
    disagreement on BIS passes this many BIS points; None: never."""
    morel_penalty: float = 0.0
    """Reward of the halting step (MOReL's absorbing penalty, as a reward, e.g. -10)."""
    residual_noise: bool = False
    """A stochastic one-step model: add to each prediction a residual drawn from the model's
    own training residuals, per signal."""
    reward_sigma: float = 20.0
    """Sigma of the Gaussian BIS reward the agents learn from (the paper: 20)."""
    action_change_penalty: float = 0.0
    """Reward minus this times the number of level changes of the step (summed over agents,
    in levels)."""
    n_levels: int | None = None
    """Action levels per drug for this run (None: the simulator's)."""
    levels_per_kg: bool = False
    """Levels in mL per kg of body weight (fitted on the recorded per-kg doses) instead of mL."""

    def __post_init__(self) -> None:
        if self.source not in ENV_SOURCES:
            raise ValueError(f"source must be one of {ENV_SOURCES}, got {self.source!r}")
        if not 0.0 <= self.physiology_fraction <= 1.0:
            raise ValueError(f"physiology_fraction must be in [0, 1], got {self.physiology_fraction}")
        if self.ensemble < 1:
            raise ValueError(f"ensemble must be >= 1, got {self.ensemble}")
        if self.mopo_lambda < 0:
            raise ValueError(f"mopo_lambda must be >= 0, got {self.mopo_lambda}")
        if (self.mopo_lambda > 0 or self.morel_threshold is not None) and self.ensemble < 2:
            raise ValueError("mopo_lambda and morel_threshold need an ensemble (ensemble >= 2)")
        if self.source != "model" and (self.mopo_lambda > 0 or self.morel_threshold is not None):
            raise ValueError("mopo_lambda and morel_threshold need source='model' (the "
                             "physiology engine has no ensemble to disagree)")
        if self.source == "physiology" and (self.ensemble > 1 or self.residual_noise):
            raise ValueError("ensemble and residual_noise change the learned model; with "
                             "source='physiology' there is none")
        if self.morel_threshold is not None and not self.morel_threshold > 0:
            raise ValueError(f"morel_threshold must be > 0 or None, got {self.morel_threshold}")
        positive("reward_sigma", self.reward_sigma)
        if self.action_change_penalty < 0:
            raise ValueError(f"action_change_penalty must be >= 0, got {self.action_change_penalty}")
        if self.n_levels is not None and self.n_levels < 2:
            raise ValueError(f"n_levels must be >= 2 or None, got {self.n_levels}")
        within("ensemble", self.ensemble, 1, MAX_ENSEMBLE)
        if self.n_levels is not None:
            within("n_levels", self.n_levels, 2, MAX_LEVELS)


class RunSettings(Protocol):
    """What this module reads of a run's settings: a
    :class:`vdmadrl.marl.config.TrainConfig`, which composes this module's
    :class:`TrainEnvConfig` and :mod:`~vdmadrl.sim.inputs`' :class:`InputsConfig`."""

    @property
    def mode(self) -> Literal["online", "offline"]: ...
    @property
    def env(self) -> TrainEnvConfig: ...
    @property
    def inputs(self) -> InputsConfig: ...


def run_levels(sim: Any, train: pd.DataFrame, config: RunSettings) -> ActionLevels:
    """The run's action levels: the simulator's unless the config asks for others."""
    env = config.env
    if env.n_levels is None and not env.levels_per_kg:
        return sim.levels
    from vdmadrl.sim.levels import fit_run_levels

    return fit_run_levels(sim.levels, train, n_levels=env.n_levels, per_kg=env.levels_per_kg)


def train_dynamics(sim: Any, train: pd.DataFrame, config: RunSettings, *, seed: int) -> Any:
    """The dynamics of the online training env (a :class:`~vdmadrl.sim.dynamics.Dynamics`).

    ``config.env.source``: ``"model"`` the simulator's model; ``"physiology"`` fresh virtual
    patients of the physiology engine on the training cases' covariates at every reset
    (:class:`~vdmadrl.sim.randomized.RandomizedPatientDynamics`, seeded by ``seed``, the run
    seed); ``"mixed"`` one or the other per reset
    (:class:`~vdmadrl.sim.randomized.MixedDynamics`, ``physiology_fraction``).
    """
    env = config.env
    if env.ensemble > 1 or env.residual_noise:  # the learned model's part
        from vdmadrl.sim.uncertainty import ensemble_dynamics

        model = ensemble_dynamics(sim, n_members=env.ensemble, residual_noise=env.residual_noise)
    else:
        model = sim.dynamics()
    if env.source == "model":
        return model
    from vdmadrl.sim.randomized import MixedDynamics, RandomizedPatientDynamics

    physiology = RandomizedPatientDynamics.from_dataset(train, seed=seed)
    if env.source == "physiology":
        return physiology
    return MixedDynamics(model, physiology, physiology_fraction=env.physiology_fraction,
                         seed=seed)


def seed_free(config: RunSettings) -> bool:
    """Whether the online training env's transitions ignore the run seed: the learned model
    alone (no physiology, ensemble or residual noise), so that the envs of several runs can be
    one env of all their slots (:func:`vdmadrl.commands.train_runs_stacked`)."""
    env = config.env
    return env.source == "model" and env.ensemble == 1 and not env.residual_noise


def train_reward(config: RunSettings) -> RewardFn:
    """The reward the agents learn from: the Gaussian BIS reward with the run's sigma."""
    sigma = float(config.env.reward_sigma)
    return get_reward("gaussian") if sigma == 20.0 else get_reward("gaussian", sigma=sigma)


def wrap_env(env: Any, config: RunSettings) -> Any:
    """The wrappers the config asks for, over a batched env."""
    e = config.env
    if e.mopo_lambda > 0 or e.morel_threshold is not None:
        from vdmadrl.sim.uncertainty import UncertaintyPenaltyEnv

        env = UncertaintyPenaltyEnv(env, mopo_lambda=e.mopo_lambda,
                                    morel_threshold=e.morel_threshold,
                                    morel_penalty=e.morel_penalty)
    if e.action_change_penalty > 0:  # it reads the env's own last levels
        from vdmadrl.sim.shaping import ActionChangePenaltyEnv

        env = ActionChangePenaltyEnv(env, e.action_change_penalty)
    inputs = AgentInputs.from_config(config.inputs)
    if not inputs.is_identity:  # the agents' extra inputs (sim/inputs.py), outermost
        env = InputsEnv(env, inputs)
    return env


def training_env(sim: Any, train: pd.DataFrame, config: RunSettings, *, batch_size: int,
                 seed: int) -> Any:
    """The online training env of a run over the cases of ``train``."""
    from vdmadrl.sim.env import BatchedAnesthesiaEnv, CaseTable

    env = BatchedAnesthesiaEnv(train_dynamics(sim, train, config, seed=seed),
                               CaseTable.from_dataset(train), sim.encoder,
                               run_levels(sim, train, config), batch_size=batch_size,
                               reward_fn=train_reward(config))
    return wrap_env(env, config)


def training_transitions(sim: Any, train: pd.DataFrame, config: RunSettings) -> Transitions:
    """The offline transitions of a run: the recorded cases with the run's levels, reward and
    agent inputs. ``config.env.source`` does not apply: the offline data are the record."""
    from vdmadrl.sim.shaping import penalize_transitions

    tr = transitions_from_dataset(train, sim.encoder, run_levels(sim, train, config),
                                  train_reward(config))
    tr = penalize_transitions(tr, config.env.action_change_penalty)  # from tr.last_actions
    return with_logged_inputs(tr, train, sim.encoder, AgentInputs.from_config(config.inputs))


def value_check_env(sim: Any, train: pd.DataFrame, config: RunSettings, *, batch_size: int,
                    seed: int) -> Any:
    """The env the value check of :func:`vdmadrl.marl.train.run_training` rolls the greedy
    policy out in: online, a second instance of the run's training env; offline, the
    simulator's learned model over the cases of ``train`` with the run's levels, reward and
    wrappers (what the offline transitions stand for; MOPO/MOReL are online options)."""
    import dataclasses

    from vdmadrl.sim.env import BatchedAnesthesiaEnv, CaseTable

    if config.mode == "online":
        return training_env(sim, train, config, batch_size=batch_size, seed=seed)
    env = BatchedAnesthesiaEnv(sim.dynamics(), CaseTable.from_dataset(train), sim.encoder,
                               run_levels(sim, train, config), batch_size=batch_size,
                               reward_fn=train_reward(config))
    plain_env = dataclasses.replace(config.env, ensemble=1, mopo_lambda=0.0,
                                    morel_threshold=None, residual_noise=False, source="model")
    return wrap_env(env, dataclasses.replace(config, env=plain_env))

