"""Weighted QMIX (Rashid et al. 2020, arXiv:2006.10800): QMIX plus an unrestricted central Q*.

Shared by :class:`~vdmadrl.marl.mixers.cw_qmix.CWQMixer` and
:class:`~vdmadrl.marl.mixers.ow_qmix.OWQMixer`, which differ only in their weighting function.
Following oxwhirl/wqmix (``max_q_learner.py``, ``qmix_central_no_hyper.py``):

* ``forward`` is plain QMIX (monotonic ``Q_tot``, greedy = per-agent argmax).
* Q* has its **own** agent heads (same input as the agents: state + own last action) and a
  feed-forward central mixer on ``[state, chosen central utilities]``:
  ``Linear(S+N, 256)-ReLU-Linear(256, 256)-ReLU-Linear(256, 256)-ReLU-Linear(256, 1)`` plus
  ``V(s) = Linear(S, 256)-ReLU-Linear(256, 1)``; no abs(), not monotonic.
* The learner regresses both Q_tot (weighted, weights detached) and Q* on
  ``y = r + gamma (1 - terminated) Q*_target(s', u_hat')`` with ``u_hat'`` QMIX's greedy
  next action (see ``Learner.update``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import ClassVar

import torch
from torch import nn

from vdmadrl.marl.mixers.qmix import QMixer
from vdmadrl.marl.networks import AgentQNetworks

__all__ = ["WeightedQMixer"]


class WeightedQMixer(QMixer):
    """QMIX with a central Q*; subclasses set ``weighting`` (a function of ``losses``).

    Args:
        n_agents, state_dim, n_actions, embed_dim, hypernet_dim: see :class:`QMixer`.
        central_embed_dim: width of the central mixer's three hidden layers (256).
        central_agent_hidden: hidden widths of the central agent heads.
        central_share_params: share one central agent MLP (with agent id) across agents.
    """

    has_central_q = True
    weighting: ClassVar[Callable[..., torch.Tensor]]
    weighting_needs_central_greedy: ClassVar[bool] = True
    """``weighting`` reads ``Q*_target(s, u_hat)`` (CW); False (OW): the learner passes None
    and skips that evaluation of Q*, one of its three per update."""

    def __init__(self, n_agents: int, state_dim: int, n_actions: int, *,
                 embed_dim: int = 32, hypernet_dim: int = 64, central_embed_dim: int = 256,
                 central_agent_hidden: Sequence[int] = (64, 64),
                 central_share_params: bool = False):
        super().__init__(n_agents, state_dim, n_actions, embed_dim=embed_dim,
                         hypernet_dim=hypernet_dim)
        c = central_embed_dim
        self.central_agents = AgentQNetworks(n_agents, state_dim, n_actions,
                                             hidden=tuple(central_agent_hidden),
                                             share_params=central_share_params)
        self.central_net = nn.Sequential(
            nn.Linear(state_dim + n_agents, c), nn.ReLU(), nn.Linear(c, c), nn.ReLU(),
            nn.Linear(c, c), nn.ReLU(), nn.Linear(c, 1),
        )
        self.central_value = nn.Sequential(nn.Linear(state_dim, c), nn.ReLU(), nn.Linear(c, 1))

    def central_agent_qs(self, state: torch.Tensor, last_actions: torch.Tensor) -> torch.Tensor:
        """Central utilities of every action: ``(B, S), (B, N) -> (B, N, K)``."""
        return self.central_agents(state, last_actions)

    def central_mix(self, central_chosen: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """Q*(s, u) from the chosen central utilities: ``(B, N), (B, S) -> (B,)``."""
        if central_chosen.ndim != 2 or central_chosen.shape[1] != self.n_agents:
            raise ValueError(f"central_chosen must be (B, N={self.n_agents}), got "
                             f"{tuple(central_chosen.shape)}")
        if state.shape != (central_chosen.shape[0], self.state_dim):
            raise ValueError(f"state must be (B, S={self.state_dim}), got {tuple(state.shape)}")
        x = torch.cat([state, central_chosen], dim=1)
        return (self.central_net(x) + self.central_value(state)).squeeze(1)

    def central_q(self, state: torch.Tensor, last_actions: torch.Tensor,
                  actions: torch.Tensor) -> torch.Tensor:
        """Q*(s, u): ``(B, S), (B, N) last, (B, N) int64 -> (B,)``."""
        qs = self.central_agent_qs(state, last_actions)
        chosen = qs.gather(2, actions.unsqueeze(2)).squeeze(2)
        return self.central_mix(chosen, state)
