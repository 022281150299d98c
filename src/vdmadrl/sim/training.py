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

from typing import Any

import pandas as pd

from vdmadrl.sim.inputs import AgentInputs, InputsEnv, with_logged_inputs
from vdmadrl.sim.reward import RewardFn, get_reward
from vdmadrl.sim.spaces import ActionLevels, Transitions, transitions_from_dataset

__all__ = ["run_levels", "seed_free", "train_dynamics", "train_reward", "training_env",
           "training_transitions", "value_check_env", "wrap_env"]


def run_levels(sim: Any, train: pd.DataFrame, config: Any) -> ActionLevels:
    """The run's action levels: the simulator's unless the config asks for others."""
    env = config.env
    if env.n_levels is None and not env.levels_per_kg:
        return sim.levels
    from vdmadrl.sim.levels import fit_run_levels

    return fit_run_levels(sim.levels, train, n_levels=env.n_levels, per_kg=env.levels_per_kg)


def train_dynamics(sim: Any, train: pd.DataFrame, config: Any, *, seed: int) -> Any:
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


def seed_free(config: Any) -> bool:
    """Whether the online training env's transitions ignore the run seed: the learned model
    alone (no physiology, ensemble or residual noise), so that the envs of several runs can be
    one env of all their slots (:func:`vdmadrl.commands.train_runs_stacked`)."""
    env = config.env
    return env.source == "model" and env.ensemble == 1 and not env.residual_noise


def train_reward(config: Any) -> RewardFn:
    """The reward the agents learn from: the Gaussian BIS reward with the run's sigma."""
    sigma = float(config.env.reward_sigma)
    return get_reward("gaussian") if sigma == 20.0 else get_reward("gaussian", sigma=sigma)


def wrap_env(env: Any, config: Any) -> Any:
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


def training_env(sim: Any, train: pd.DataFrame, config: Any, *, batch_size: int,
                 seed: int) -> Any:
    """The online training env of a run over the cases of ``train``."""
    from vdmadrl.sim.env import BatchedAnesthesiaEnv, CaseTable

    env = BatchedAnesthesiaEnv(train_dynamics(sim, train, config, seed=seed),
                               CaseTable.from_dataset(train), sim.encoder,
                               run_levels(sim, train, config), batch_size=batch_size,
                               reward_fn=train_reward(config))
    return wrap_env(env, config)


def training_transitions(sim: Any, train: pd.DataFrame, config: Any) -> Transitions:
    """The offline transitions of a run: the recorded cases with the run's levels, reward and
    agent inputs. ``config.env.source`` does not apply: the offline data are the record."""
    from vdmadrl.sim.shaping import penalize_transitions

    tr = transitions_from_dataset(train, sim.encoder, run_levels(sim, train, config),
                                  train_reward(config))
    tr = penalize_transitions(tr, config.env.action_change_penalty)  # from tr.last_actions
    return with_logged_inputs(tr, train, sim.encoder, AgentInputs.from_config(config.inputs))


def value_check_env(sim: Any, train: pd.DataFrame, config: Any, *, batch_size: int,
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

