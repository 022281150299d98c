"""Reward shaping of the training reward: a penalty on changing the dose level.

``TrainEnvConfig.action_change_penalty = c`` makes the agents learn from

    r'_t = r_t - c * sum_i |u_{i,t} - u_{i,t-1}|

with ``u_{i,t}`` agent i's level index at step t and ``u_{i,t-1}`` its previous one (the
env's ``last_actions``; :data:`~vdmadrl.sim.spaces.NO_PREVIOUS_ACTION`, level 0, at a case's
first step, so starting an infusion at level k costs ``c k``). It is the "move suppression"
(``Delta u``) cost of model-predictive control (e.g. Camacho & Bordons, *Model Predictive
Control*, 2007, the GPC cost), in level units: it favours the few, smooth rate changes of a
clinician's pump over a greedy policy that switches levels every 30 s. Not in the VD-MADRL
paper; the evaluation never sees it: it scores with the paper's reward.

Online, :class:`ActionChangePenaltyEnv` wraps the batched env; offline,
:func:`penalize_transitions` shapes the recorded transitions with their ``last_actions``, the
same convention, so both modes learn from the same numbers.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from vdmadrl.sim.spaces import Transitions

__all__ = ["ActionChangePenaltyEnv", "action_change_penalty", "penalize_transitions"]


def action_change_penalty(actions: np.ndarray, last_actions: np.ndarray,
                          penalty: float) -> np.ndarray:
    """``penalty * sum_i |actions_i - last_actions_i|``: (B, N), (B, N) int levels -> (B,)
    float64, in the reward's units."""
    a = np.asarray(actions, dtype=np.int64)
    la = np.asarray(last_actions, dtype=np.int64)
    if a.ndim != 2 or a.shape != la.shape:
        raise ValueError(f"actions and last_actions must be (B, N) alike, got {a.shape} and "
                         f"{la.shape}")
    return float(penalty) * np.abs(a - la).sum(axis=1).astype(np.float64)


def penalize_transitions(transitions: Transitions, penalty: float) -> Transitions:
    """The transitions with ``reward - penalty * sum_i |actions_i - last_actions_i|``
    (float32, like the reward); ``penalty = 0`` returns them unchanged."""
    if penalty < 0:
        raise ValueError(f"action_change_penalty must be >= 0, got {penalty}")
    if penalty == 0:
        return transitions
    pen = action_change_penalty(transitions.actions, transitions.last_actions, penalty)
    reward = (transitions.reward.astype(np.float64) - pen).astype(np.float32)
    return dataclasses.replace(transitions, reward=reward)


class ActionChangePenaltyEnv:
    """A batched env whose reward is shaped by the action-change penalty (module docstring).

    The level change of a slot is read from the wrapped env's ``last_actions`` before and
    after the step: the levels it really applied (a frozen slot, whose case has ended,
    changes nothing and pays nothing). The returned reward is shaped (float32);
    ``info["action_change_penalty"]`` holds the (B,) penalty and ``info["reward"]``, where
    the env gives one, stays the env's own reward. Every other attribute is the wrapped env's.

    Args:
        env: a batched env (:class:`~vdmadrl.marl.online.BatchedEnv`).
        penalty: c >= 0, reward units per level changed.
    """

    def __init__(self, env: Any, penalty: float) -> None:
        if penalty < 0:
            raise ValueError(f"action_change_penalty must be >= 0, got {penalty}")
        self.env = env
        self.penalty = float(penalty)

    def __getattr__(self, name: str) -> Any:
        if name == "env":  # not set yet (copy, unpickling): no recursion
            raise AttributeError(name)
        return getattr(self.env, name)

    def with_batch_size(self, batch_size: int) -> ActionChangePenaltyEnv:
        return ActionChangePenaltyEnv(self.env.with_batch_size(batch_size), self.penalty)

    def reset(self, case_ids: np.ndarray, **kwargs: Any) -> np.ndarray:
        return self.env.reset(case_ids, **kwargs)

    def step(self, actions: np.ndarray) -> tuple:
        return self._shaped(self.env.step, actions)

    def step_doses(self, doses_ml: np.ndarray, **kwargs: Any) -> tuple:
        return self._shaped(self.env.step_doses, doses_ml, **kwargs)

    def _shaped(self, step: Any, *args: Any, **kwargs: Any) -> tuple:
        before = np.array(self.env.last_actions, dtype=np.int64, copy=True)
        state, reward, terminated, truncated, info = step(*args, **kwargs)
        pen = action_change_penalty(self.env.last_actions, before, self.penalty)
        shaped = (np.asarray(reward, dtype=np.float64) - pen).astype(np.float32)
        info = {**info, "action_change_penalty": pen}
        return state, shaped, terminated, truncated, info
