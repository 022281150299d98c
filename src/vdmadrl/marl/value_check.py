"""Has the run trained enough? Q_tot at the start of a case against the return it earns.

Every ``TrainConfig.value_check_every`` gradient steps, :func:`run_training
<vdmadrl.marl.train.run_training>` calls :func:`value_check`: the greedy joint policy
(epsilon 0, each agent's argmax) is rolled out in an env from the first record of a fixed set
of training cases, and two numbers are compared, both in the training reward's units:

* ``q_tot_start``: the mean over the cases of ``Q_tot(s_0, u_0)``, u_0 the greedy joint
  action at the first state, from the **online** agents and the **online** mixer (the
  networks that act; the targets lag them by up to ``target_update_interval`` steps). For
  QTRAN it is Q_jt, for CW-/OW-QMIX the QMIX Q_tot (not the central Q*);
* ``mc_return_start``: the mean discounted return ``sum_t gamma^t r_t`` of that rollout, with
  the learner's gamma, until the case's end;

and ``value_ratio = q_tot_start / mc_return_start`` (NaN when the return is 0). A ratio near 1
says the value has converged to the greedy policy's own return (in this env); well above 1,
over-estimation (the usual failure of offline Q-learning, or too few steps for the
bootstrap to come down from its initialisation); well below, not yet propagated.

The return stops at the case's end (a time limit) where the TD target bootstraps through it,
so a converged Q_tot exceeds the return by about ``gamma^T V(s_T)``; ``mc_tail_discount``
(the mean ``gamma^T`` of the cases that end by truncation, 0 for a termination) says how much
that can be: 0.99^240 = 0.09 for a two-hour case.

The rollout resets the env with a fixed seed and draws nothing from the run's generators,
and it runs without gradients, so a run with the check learns exactly what it learns
without, and a resumed run redoes the same checks.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

__all__ = ["VALUE_CHECK_COLUMNS", "VALUE_CHECK_FILE", "greedy_q_tot", "value_check"]

VALUE_CHECK_FILE = "value_check.csv"
VALUE_CHECK_COLUMNS: tuple[str, ...] = (
    "update", "n_cases", "q_tot_start", "mc_return_start", "value_ratio", "mc_tail_discount")
"""The columns of ``value_check.csv`` (one row per check)."""


@torch.no_grad()
def greedy_q_tot(learner: Any, state: np.ndarray,
                 last_actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The greedy joint action and its Q_tot from the online agents and mixer.

    Args:
        learner: a :class:`~vdmadrl.marl.learner.Learner`.
        state: (B, S) float32 encoded states.
        last_actions: (B, N) int64 the agents' previous levels.
    Returns:
        ``(q_tot (B,) float64, actions (B, N) int64)``, actions as
        :meth:`~vdmadrl.marl.learner.Learner.greedy_actions`.
    """
    s = torch.from_numpy(np.ascontiguousarray(state, dtype=np.float32))
    la = torch.from_numpy(np.ascontiguousarray(last_actions, dtype=np.int64))
    u = learner.greedy_actions(s, la)
    q = learner.agent_qs(s, la)                                           # (B, N, K)
    chosen = q.gather(2, u.unsqueeze(2)).squeeze(2)                       # (B, N)
    max_q = q.masked_fill(~learner.avail_actions, float("-inf")).max(dim=-1).values
    q_tot = learner.mixer(chosen, s, actions=u, max_agent_qs=max_q).reshape(-1)
    return q_tot.double().numpy(), u.numpy().astype(np.int64)


@torch.no_grad()
def value_check(env: Any, learner: Any, case_ids: np.ndarray, *, seed: int = 0) -> dict[str, float]:
    """Q_tot at the first state against the discounted greedy return (module docstring).

    Args:
        env: a batched env (:class:`~vdmadrl.marl.online.BatchedEnv`) over ``case_ids``;
            it is reset (B cases at a time, a short last batch padded and masked).
        learner: the learner (its gamma discounts the return).
        case_ids: (C,) the cases, each rolled out once from its first record.
        seed: passed to every ``env.reset``.
    Returns:
        ``n_cases``, ``q_tot_start``, ``mc_return_start``, ``value_ratio``,
        ``mc_tail_discount`` (floats).
    """
    case_ids = np.asarray(case_ids, dtype=np.int64).ravel()
    if case_ids.size == 0:
        raise ValueError("value_check needs at least one case")
    gamma = float(learner.config.gamma)
    b = int(env.batch_size)
    q0, ret, tail = [], [], []
    for i in range(0, case_ids.size, b):
        chunk = case_ids[i:i + b]
        active = np.arange(b) < chunk.size
        state = env.reset(np.resize(chunk, b), seed=seed)
        last = np.array(env.last_actions, dtype=np.int64)
        q, _ = greedy_q_tot(learner, state, last)
        live = active.copy()
        g = np.zeros(b)
        end_weight = np.zeros(b)
        disc = 1.0
        while live.any():
            u = learner.greedy_actions(torch.from_numpy(np.asarray(state, np.float32)),
                                       torch.from_numpy(last)).numpy().astype(np.int64)
            state, reward, terminated, truncated, _ = env.step(u)
            g[live] += disc * np.asarray(reward, dtype=np.float64)[live]
            disc *= gamma
            ended = live & (np.asarray(terminated) | np.asarray(truncated))
            end_weight[ended & ~np.asarray(terminated)] = disc
            live &= ~ended
            last = u
        q0.append(q[active])
        ret.append(g[active])
        tail.append(end_weight[active])
    q_mean = float(np.mean(np.concatenate(q0)))
    mc_mean = float(np.mean(np.concatenate(ret)))
    return {"n_cases": float(case_ids.size), "q_tot_start": q_mean, "mc_return_start": mc_mean,
            "value_ratio": q_mean / mc_mean if mc_mean != 0 else float("nan"),
            "mc_tail_discount": float(np.mean(np.concatenate(tail)))}
