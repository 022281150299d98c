"""QPLEX (Wang et al. 2021, ICLR, arXiv:2008.01062): duplex dueling with attention weights.

Follows wjh720/QPLEX ``dmaq_general.py`` + ``dmaq_si_weight.py`` (``weighted_head: True``,
``is_minus_one: True``):

1. Transformation, per agent, positive and state-conditioned:
   ``w_i(s) = |Linear(S, 64)-ReLU-Linear(64, N)| + 1e-10``,
   ``b_i(s) = Linear(S, 64)-ReLU-Linear(64, N)``;
   ``Q_i' = w_i Q_i + b_i``, ``V_i' = w_i max_u Q_i + b_i``, ``A_i' = Q_i' - V_i' <= 0``.
2. ``lambda_i(s, u) > 0`` from ``n_kernels`` attention heads, each with three extractors
   (MLPs of ``adv_hypernet_layers`` layers of width 64): a key ``|f_k(s)| + 1e-10``, an agent
   gate ``sigmoid(g_k(s))`` and an action gate ``sigmoid(h_k([s, one-hot joint action]))``;
   ``lambda_i = sum_k key_k * agentgate_k,i * actiongate_k,i``.
3. ``Q_tot = sum_i V_i' + sum_i lambda_i A_i'``, computed as
   ``sum_i Q_i' + sum_i (lambda_i - 1) * stopgrad(A_i')``: same value, but the advantage is
   detached in the lambda term, so the agents learn only through ``sum_i Q_i'`` and the
   lambda network only through the weighted advantages.

IGM holds by construction (``A_i' <= 0``, ``lambda_i > 0``): the per-agent argmax is a joint
argmax. Matrix-game pitfall (measured, ``docs/references.md`` §M2): short full-batch runs can
stall; noisy minibatches of 32 over ~1.5e4 updates find the optimum of the non-monotonic game.
"""

from __future__ import annotations

import torch
from torch import nn

from vdmadrl.marl.mixers.base import Mixer
from vdmadrl.marl.networks import GroupedMLP

__all__ = ["QPLEXMixer"]


class QPLEXMixer(Mixer):
    """Duplex dueling mixer.

    Args:
        n_agents, state_dim, n_actions: see :class:`Mixer`.
        hypernet_dim: hidden width of the transformation hypernetworks (64).
        n_kernels: attention heads of the lambda network (10 for matrix games, 4 on SMAC).
        adv_hypernet_layers: layers of each lambda extractor MLP (3 for matrix games).
        adv_hypernet_dim: hidden width of the lambda extractors (64).
    """

    needs_actions = True
    needs_max_agent_qs = True
    satisfies_igm = True

    def __init__(self, n_agents: int, state_dim: int, n_actions: int, *,
                 hypernet_dim: int = 64, n_kernels: int = 10, adv_hypernet_layers: int = 3,
                 adv_hypernet_dim: int = 64):
        super().__init__(n_agents, state_dim, n_actions)
        if n_kernels < 1 or adv_hypernet_layers < 1:
            raise ValueError("QPLEXMixer: n_kernels and adv_hypernet_layers must be >= 1")
        self.n_kernels = n_kernels
        self.hyper_w = nn.Sequential(nn.Linear(state_dim, hypernet_dim), nn.ReLU(),
                                     nn.Linear(hypernet_dim, n_agents))
        self.hyper_b = nn.Sequential(nn.Linear(state_dim, hypernet_dim), nn.ReLU(),
                                     nn.Linear(hypernet_dim, n_agents))
        hidden = (adv_hypernet_dim,) * (adv_hypernet_layers - 1)
        self.key_extractor = GroupedMLP(n_kernels, state_dim, hidden, 1)
        self.agent_extractor = GroupedMLP(n_kernels, state_dim, hidden, n_agents)
        self.action_extractor = GroupedMLP(n_kernels, state_dim + n_agents * n_actions, hidden,
                                           n_agents)

    def lambdas(self, state: torch.Tensor, actions_onehot: torch.Tensor) -> torch.Tensor:
        """``lambda_i(s, u) > 0``: ``(B, S), (B, N, K) -> (B, N)``."""
        b = state.shape[0]
        xs = state.unsqueeze(0).expand(self.n_kernels, b, self.state_dim)
        xa = torch.cat([state, actions_onehot.reshape(b, -1)], dim=1)
        xa = xa.unsqueeze(0).expand(self.n_kernels, b, xa.shape[1])
        key = torch.abs(self.key_extractor(xs)) + 1e-10          # (K, B, 1)
        agent_gate = torch.sigmoid(self.agent_extractor(xs))      # (K, B, N)
        action_gate = torch.sigmoid(self.action_extractor(xa))    # (K, B, N)
        return (key * agent_gate * action_gate).sum(dim=0)

    def transform(self, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Positive scale ``w (B, N)`` and offset ``b (B, N)`` of the per-agent transformation."""
        return torch.abs(self.hyper_w(state)) + 1e-10, self.hyper_b(state)

    def mix(self, agent_qs: torch.Tensor, state: torch.Tensor, *,
            actions_onehot: torch.Tensor | None, max_agent_qs: torch.Tensor | None) -> torch.Tensor:
        assert actions_onehot is not None and max_agent_qs is not None
        w, bias = self.transform(state)
        q_t = w * agent_qs + bias
        v_t = w * max_agent_qs + bias
        adv = (q_t - v_t).detach()
        lam = self.lambdas(state, actions_onehot)
        return q_t.sum(dim=1) + ((lam - 1.0) * adv).sum(dim=1)
