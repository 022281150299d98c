"""The mixer contract: validate shapes once, let subclasses write ``mix()``.

A mixer turns the chosen per-agent values ``Q_i(s, u_i)`` ``(B, N)`` and the global state
``(B, S)`` into one team value per sample ``(B,)``. Keyword-only extras absorb the
differences between mixers: ``actions`` (QPLEX's lambda and QTRAN's joint network need the
joint action) and ``max_agent_qs`` (QPLEX's V_i = max_u Q_i).

An algorithm is a mixer plus its loss. Class-level capability flags tell the learner which
loss terms apply; the learner never branches on a mixer's name.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import ClassVar

import torch
from torch import nn

__all__ = ["Mixer"]


class Mixer(nn.Module, ABC):
    """Base class of every value-decomposition mixer.

    Capability flags (class attributes):

    * ``needs_actions``: ``mix`` uses the joint action (one-hot ``(B, N, K)``).
    * ``needs_max_agent_qs``: ``mix`` uses ``max_u Q_i(s, u)`` ``(B, N)``.
    * ``is_monotonic``: ``dQ_tot / dQ_i >= 0`` everywhere (hence IGM).
    * ``satisfies_igm``: the per-agent argmax is a joint argmax of the output by construction.
    * ``has_central_q``: the mixer also carries an unrestricted central ``Q*`` with its own
      agent heads (WQMIX); provides ``central_agent_qs``, ``central_mix`` and ``weighting``
      (with ``weighting_needs_central_greedy``: whether the weights read ``Q*_target(s, u_hat)``).
    * ``has_state_value``: the mixer's output is QTRAN's ``Q_jt`` and it provides
      ``state_value(state) -> V_jt (B,)``; the agents are trained by the QTRAN penalties.

    Args:
        n_agents: N.
        state_dim: S.
        n_actions: K (the common, padded number of action levels).
    """

    needs_actions: ClassVar[bool] = False
    needs_max_agent_qs: ClassVar[bool] = False
    is_monotonic: ClassVar[bool] = False
    satisfies_igm: ClassVar[bool] = False
    has_central_q: ClassVar[bool] = False
    has_state_value: ClassVar[bool] = False

    def __init__(self, n_agents: int, state_dim: int, n_actions: int):
        super().__init__()
        for name, v in (("n_agents", n_agents), ("state_dim", state_dim), ("n_actions", n_actions)):
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{type(self).__name__}: {name} must be an int >= 1, got {v!r}")
        self.n_agents, self.state_dim, self.n_actions = n_agents, state_dim, n_actions

    def forward(self, agent_qs: torch.Tensor, state: torch.Tensor, *,
                actions: torch.Tensor | None = None,
                max_agent_qs: torch.Tensor | None = None) -> torch.Tensor:
        """Team value ``Q_tot(s, u)``.

        Args:
            agent_qs: ``(B, N)`` float, each agent's value of its chosen action.
            state: ``(B, S)`` float, the global state.
            actions: the joint action, ``(B, N)`` int64 indices or ``(B, N, K)`` one-hot;
                required when ``needs_actions``.
            max_agent_qs: ``(B, N)`` float, ``max_u Q_i(s, u)``; required when
                ``needs_max_agent_qs``.
        Returns:
            ``(B,)`` float.
        """
        name = type(self).__name__
        if not torch.is_tensor(agent_qs) or agent_qs.ndim != 2 or agent_qs.shape[1] != self.n_agents:
            shape = tuple(agent_qs.shape) if torch.is_tensor(agent_qs) else type(agent_qs).__name__
            raise ValueError(f"{name}: agent_qs must be (B, N={self.n_agents}), got {shape}")
        if not agent_qs.is_floating_point():
            raise ValueError(f"{name}: agent_qs must be floating point, got {agent_qs.dtype}")
        b = agent_qs.shape[0]
        if not torch.is_tensor(state) or state.shape != (b, self.state_dim):
            shape = tuple(state.shape) if torch.is_tensor(state) else type(state).__name__
            raise ValueError(f"{name}: state must be (B={b}, S={self.state_dim}), got {shape}")
        onehot = None
        if self.needs_actions:
            if actions is None:
                raise ValueError(f"{name} needs the joint action: pass actions=(B, N) indices")
            onehot = self._actions_onehot(actions, b)
        max_qs = None
        if self.needs_max_agent_qs:
            if max_agent_qs is None:
                raise ValueError(f"{name} needs max_agent_qs=(B, N), the agents' max over actions")
            if max_agent_qs.shape != agent_qs.shape:
                raise ValueError(
                    f"{name}: max_agent_qs must be (B, N) = {tuple(agent_qs.shape)}, "
                    f"got {tuple(max_agent_qs.shape)}"
                )
            max_qs = max_agent_qs
        out = self.mix(agent_qs, state, actions_onehot=onehot, max_agent_qs=max_qs)
        return out

    def _actions_onehot(self, actions: torch.Tensor, b: int) -> torch.Tensor:
        name = type(self).__name__
        n, k = self.n_agents, self.n_actions
        if actions.shape == (b, n) and not actions.is_floating_point():
            if actions.numel() and (int(actions.min()) < 0 or int(actions.max()) >= k):
                raise ValueError(f"{name}: action indices must be in [0, {k}), got "
                                 f"[{int(actions.min())}, {int(actions.max())}]")
            return torch.nn.functional.one_hot(actions, k).to(torch.float32)
        if actions.shape == (b, n, k):
            return actions.to(torch.float32)
        raise ValueError(
            f"{name}: actions must be (B, N) = ({b}, {n}) int64 or one-hot (B, N, K) = "
            f"({b}, {n}, {k}), got {tuple(actions.shape)} {actions.dtype}"
        )

    @abstractmethod
    def mix(self, agent_qs: torch.Tensor, state: torch.Tensor, *,
            actions_onehot: torch.Tensor | None,
            max_agent_qs: torch.Tensor | None) -> torch.Tensor:
        """Subclasses: ``(B, N), (B, S) [, (B, N, K), (B, N)] -> (B,)``; inputs are validated."""
