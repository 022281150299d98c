"""Loss terms as pure tensor functions (no modules, no state).

Shapes: ``B`` samples, ``N`` agents, ``K`` actions per agent, ``J = K**N`` joint actions.
Every mean is a masked mean: ``sum(mask * x) / max(sum(mask), 1)`` (pitfall 5 of
``docs/references.md`` §M3: normalise by the number of valid transitions).
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import torch

__all__ = [
    "bcq_behaviour_loss",
    "bcq_support",
    "cw_qmix_weights",
    "joint_actions",
    "joint_cql_penalty",
    "joint_index",
    "joint_levels",
    "masked_mean",
    "masked_q",
    "ow_qmix_weights",
    "qtran_penalties",
    "td_loss",
    "td_target",
]


def _check_same(name: str, a: torch.Tensor, ref: torch.Tensor) -> None:
    if a.shape != ref.shape:
        raise ValueError(f"{name} must have shape {tuple(ref.shape)}, got {tuple(a.shape)}")


def td_target(reward: torch.Tensor, next_value: torch.Tensor, terminated: torch.Tensor,
              gamma: float, discount: torch.Tensor | None = None) -> torch.Tensor:
    """1-step target ``y = r + gamma (1 - terminated) V(s')`` (no gradient); with
    ``discount``, the multi-step one ``y = R + discount (1 - terminated) V(s_{t+h})``.

    Only ``terminated`` (a true end of the MDP) stops the bootstrap. A time-limit end
    (``truncated``, e.g. the end of a recorded case) still bootstraps from ``s'``
    (pymarl issue #11), which is why ``truncated`` is not an argument.

    Args:
        reward: ``(B,)``.
        next_value: ``(B,)``, the target network's value at ``s'`` (double-Q action).
        terminated: ``(B,)`` bool.
        gamma: discount in [0, 1].
        discount: ``(B,)`` each target's bootstrap factor (``gamma**h`` for an ``h``-step
            return in ``reward``, :func:`vdmadrl.marl.buffer.n_step_transitions`); None:
            ``gamma``.
    Returns:
        ``(B,)``, detached.
    """
    _check_same("next_value", next_value, reward)
    _check_same("terminated", terminated, reward)
    if terminated.dtype != torch.bool:
        raise ValueError(f"terminated must be bool, got {terminated.dtype}")
    not_done = (~terminated).to(reward.dtype)
    if discount is None:
        return (reward + gamma * not_done * next_value).detach()
    _check_same("discount", discount, reward)
    return (reward + discount * not_done * next_value).detach()


def masked_mean(x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Mean of ``x (B,)`` over ``mask (B,)`` (1 = valid); plain mean if mask is None."""
    if mask is None:
        return x.mean()
    _check_same("mask", mask, x)
    m = mask.to(x.dtype)
    return (x * m).sum() / m.sum().clamp(min=1.0)


def td_loss(q: torch.Tensor, target: torch.Tensor, *, weights: torch.Tensor | None = None,
            mask: torch.Tensor | None = None) -> torch.Tensor:
    """Masked (weighted) mean squared TD error ``mean(w (q - y)^2)``.

    Args:
        q: ``(B,)`` current estimate (carries the gradient).
        target: ``(B,)`` detached target.
        weights: ``(B,)`` per-sample weights, used detached (WQMIX).
        mask: ``(B,)`` 1 for valid samples.
    """
    _check_same("target", target, q)
    sq = (q - target.detach()) ** 2
    if weights is not None:
        _check_same("weights", weights, q)
        sq = weights.detach() * sq
    return masked_mean(sq, mask)


def ow_qmix_weights(q_tot: torch.Tensor, target: torch.Tensor, *, is_greedy: torch.Tensor,
                    central_target_greedy: torch.Tensor | None, alpha: float) -> torch.Tensor:
    """OW-QMIX weights: 1 where ``Q_tot(s, u) < y`` (under-estimate), else ``alpha``.

    ``is_greedy`` and ``central_target_greedy`` are accepted for a common signature with
    :func:`cw_qmix_weights` and ignored (the learner passes None for the latter and does not
    compute it). Returns ``(B,)``, detached.
    """
    _check_same("target", target, q_tot)
    w = torch.where(q_tot.detach() < target.detach(), 1.0, alpha)
    return w.to(q_tot.dtype).detach()


def cw_qmix_weights(q_tot: torch.Tensor, target: torch.Tensor, *, is_greedy: torch.Tensor,
                    central_target_greedy: torch.Tensor, alpha: float) -> torch.Tensor:
    """CW-QMIX weights: 1 where the taken joint action is QMIX's greedy one, or where
    ``y > Q*_target(s, u_hat)``; else ``alpha``.

    Args:
        q_tot: ``(B,)`` (only its shape and dtype are used).
        target: ``(B,)`` y.
        is_greedy: ``(B,)`` bool, every agent's taken action equals its greedy action.
        central_target_greedy: ``(B,)`` target central ``Q*(s, u_hat)``.
        alpha: weight of the other samples.
    Returns:
        ``(B,)``, detached.
    """
    _check_same("target", target, q_tot)
    _check_same("is_greedy", is_greedy, q_tot)
    _check_same("central_target_greedy", central_target_greedy, q_tot)
    full = is_greedy | (target.detach() > central_target_greedy.detach())
    return torch.where(full, 1.0, alpha).to(q_tot.dtype).detach()


def qtran_penalties(*, sum_max_q: torch.Tensor, q_jt_greedy: torch.Tensor, v_jt: torch.Tensor,
                    sum_chosen_q: torch.Tensor, q_jt_chosen: torch.Tensor,
                    mask: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """QTRAN-base consistency penalties (Son et al. 2019, Theorem 1; pymarl ``qtran_learner``).

    * ``L_opt  = mean((sum_i max Q_i(s) - stopgrad(Q_jt(s, u_bar)) + V_jt(s))^2)``
    * ``L_nopt = mean(min(sum_i Q_i(s, u_i) - stopgrad(Q_jt(s, u)) + V_jt(s), 0)^2)``

    Q_jt is detached inside both, so they train only the agents and V_jt.

    Args (all ``(B,)``):
        sum_max_q: ``sum_i max_u Q_i(s, u)`` (grad to the agents).
        q_jt_greedy: ``Q_jt(s, u_bar)`` at the agents' greedy joint action.
        v_jt: ``V_jt(s)``.
        sum_chosen_q: ``sum_i Q_i(s, u_i)`` at the taken actions.
        q_jt_chosen: ``Q_jt(s, u)`` at the taken actions.
        mask: valid samples.
    Returns:
        ``(L_opt, L_nopt)`` scalars.
    """
    for name, t in (("q_jt_greedy", q_jt_greedy), ("v_jt", v_jt), ("sum_chosen_q", sum_chosen_q),
                    ("q_jt_chosen", q_jt_chosen)):
        _check_same(name, t, sum_max_q)
    opt = sum_max_q - q_jt_greedy.detach() + v_jt
    nopt = (sum_chosen_q - q_jt_chosen.detach() + v_jt).clamp(max=0.0)
    return masked_mean(opt**2, mask), masked_mean(nopt**2, mask)


def joint_actions(n_agents: int, n_actions: int, *, max_joint: int = 4096) -> torch.Tensor:
    """All ``K**N`` joint actions in row-major order (agent 0 slowest): ``(J, N)`` int64.

    Raises:
        ValueError: when ``K**N`` exceeds ``max_joint`` (the enumeration grows exponentially
            with the number of agents; 2 agents with 10 levels is 100).
    """
    if n_agents < 1 or n_actions < 1:
        raise ValueError("n_agents and n_actions must be >= 1")
    j = n_actions**n_agents
    if j > max_joint:
        raise ValueError(
            f"enumerating {n_actions}**{n_agents} = {j} joint actions exceeds max_joint={max_joint}"
        )
    return torch.tensor(list(itertools.product(range(n_actions), repeat=n_agents)),
                        dtype=torch.int64).reshape(j, n_agents)


def joint_index(actions: np.ndarray, n_levels: int) -> np.ndarray:
    """Row-major joint index of per-agent levels: ``(N, n) -> (N,)``, agent 0 slowest
    (``a0 * K + a1`` for two agents), the order of :func:`joint_actions`.

    Example:
        >>> joint_index(np.array([[0, 0], [0, 4], [1, 0], [4, 4]]), 5).tolist()
        [0, 4, 5, 24]
    """
    a = np.asarray(actions, dtype=np.int64)
    if a.ndim != 2:
        raise ValueError(f"actions must be (N, n_agents), got shape {a.shape}")
    if a.size and (a.min() < 0 or a.max() >= n_levels):
        raise ValueError(f"levels must be in [0, {n_levels - 1}], got {a.min()}..{a.max()}")
    return np.ravel_multi_index(tuple(a.T), (n_levels,) * a.shape[1]).astype(np.int64)


def joint_levels(index: np.ndarray, n_levels: int, n_agents: int = 2) -> np.ndarray:
    """Per-agent levels of joint indices, the inverse of :func:`joint_index`:
    ``(M,) -> (M, n_agents)`` int64.

    Example:
        >>> joint_levels(np.array([0, 4, 5, 24]), 5).tolist()
        [[0, 0], [0, 4], [1, 0], [4, 4]]
    """
    idx = np.asarray(index, dtype=np.int64)
    if idx.ndim != 1:
        raise ValueError(f"index must be (M,), got shape {idx.shape}")
    if idx.size and (idx.min() < 0 or idx.max() >= n_levels**n_agents):
        raise ValueError(f"joint indices must be in [0, {n_levels**n_agents - 1}], got "
                         f"{idx.min()}..{idx.max()}")
    return np.stack(np.unravel_index(idx, (n_levels,) * n_agents), axis=1).astype(np.int64)


def joint_cql_penalty(q_all: torch.Tensor, q_data: torch.Tensor, *,
                      valid: torch.Tensor | None = None,
                      mask: torch.Tensor | None = None) -> torch.Tensor:
    """Joint conservative penalty ``mean_s[logsumexp_u Q_tot(s, u) - Q_tot(s, u_data)]``
    (CQL(H), Kumar et al. 2020, applied to the joint Q_tot; exact enumeration of u).

    Pushes down the joint actions the data never contain relative to the recorded ones.

    Args:
        q_all: ``(B, J)`` Q_tot of every joint action.
        q_data: ``(B,)`` Q_tot of the recorded joint action.
        valid: ``(J,)`` or ``(B, J)`` bool, joint actions that exist (padded levels excluded).
        mask: ``(B,)`` valid samples.
    """
    if q_all.ndim != 2 or q_all.shape[0] != q_data.shape[0] or q_data.ndim != 1:
        raise ValueError(f"q_all must be (B, J) and q_data (B,), got {tuple(q_all.shape)}, "
                         f"{tuple(q_data.shape)}")
    if valid is not None:
        q_all = q_all.masked_fill(~valid.expand_as(q_all), float("-inf"))
    return masked_mean(torch.logsumexp(q_all, dim=1) - q_data, mask)


def masked_q(q: torch.Tensor, avail_actions: torch.Tensor,
             allowed: torch.Tensor | None = None) -> torch.Tensor:
    """``q (B, N, K)`` with unavailable (padded) levels ``avail_actions (N, K)``, and those
    outside ``allowed (B, N, K)`` bool when given, at -inf (for max/argmax)."""
    keep = avail_actions if allowed is None else avail_actions & allowed
    return q.masked_fill(~keep, float("-inf"))


def bcq_support(logits: torch.Tensor, avail_actions: torch.Tensor, threshold: float) -> torch.Tensor:
    """Discrete BCQ's allowed levels ``(B, N, K)`` bool from the behaviour model's logits
    ``(B, N, K)`` (padded levels at -inf): ``pi_b(u|s) / max_u pi_b(u|s) >= tau``, computed
    as ``logit_u - max_u logit_u >= log tau`` (the softmax normaliser cancels; tau = 0 allows
    every available level). Each agent's most likely level is always allowed; padded levels
    ``~avail_actions (N, K)`` never are."""
    log_tau = math.log(threshold) if threshold > 0 else float("-inf")
    return ((logits - logits.max(dim=-1, keepdim=True).values) >= log_tau) & avail_actions


def bcq_behaviour_loss(logits: torch.Tensor, actions: torch.Tensor,
                       mask: torch.Tensor | None = None) -> torch.Tensor:
    """The behaviour model's cross-entropy on the recorded actions: logits ``(B, N, K)``
    (padded levels at -inf), ``actions (B, N)`` -> ``mean_b sum_i -log pi_b(a_i | s)``
    (masked mean over samples), a scalar."""
    logp = torch.log_softmax(logits, dim=-1)                                # (B, N, K)
    nll = -logp.gather(2, actions.unsqueeze(2)).squeeze(2).sum(dim=1)       # (B,)
    return masked_mean(nll, mask)
