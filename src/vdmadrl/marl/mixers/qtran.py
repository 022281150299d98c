"""QTRAN-base (Son et al. 2019, ICML, arXiv:1905.05408) with a joint one-hot Q_jt.

Following oxwhirl/pymarl ``qtran.py`` (``QTranBase``, ``qtran_arch: coma_critic``,
``mixing_embed_dim: 64``):

* ``Q_jt(s, u) = MLP([s, one-hot u_1, ..., one-hot u_N])`` with
  ``Linear(S + N K, 64)-ReLU-Linear(64, 64)-ReLU-Linear(64, 1)`` (this is ``forward``);
* ``V_jt(s) = Linear(S, 64)-ReLU-Linear(64, 64)-ReLU-Linear(64, 1)`` (``state_value``).

The learner trains Q_jt by TD and the agents and V_jt only through the penalties
``L_opt + 0.1 L_nopt`` (:func:`vdmadrl.marl.losses.qtran_penalties`, Q_jt detached inside).
The paper's ``qtran_paper`` arch (summed per-agent hidden encodings) needs the agents'
hidden states and is not provided: measured, it can stall on the additive fit, while the joint
one-hot arch learns the exact payoff (``docs/references.md`` §M2); with 2 agents the one-hot is
tiny.
"""

from __future__ import annotations

import torch
from torch import nn

from vdmadrl.marl.mixers.base import Mixer

__all__ = ["QTRANMixer"]


class QTRANMixer(Mixer):
    """Joint action-value Q_jt(s, u) and state value V_jt(s) of QTRAN-base.

    ``forward`` returns Q_jt; the ``agent_qs`` argument is validated but not used (the
    agents are tied to Q_jt only through the penalties). Greedy actions are the per-agent
    argmax, which is a joint argmax of Q_jt only once the penalties are satisfied.

    Args:
        n_agents, state_dim, n_actions: see :class:`Mixer`.
        embed_dim: hidden width of Q_jt and V_jt (64).
    """

    needs_actions = True
    has_state_value = True

    def __init__(self, n_agents: int, state_dim: int, n_actions: int, *, embed_dim: int = 64):
        super().__init__(n_agents, state_dim, n_actions)
        e = embed_dim
        self.joint_q = nn.Sequential(nn.Linear(state_dim + n_agents * n_actions, e), nn.ReLU(),
                                     nn.Linear(e, e), nn.ReLU(), nn.Linear(e, 1))
        self.joint_v = nn.Sequential(nn.Linear(state_dim, e), nn.ReLU(), nn.Linear(e, e), nn.ReLU(),
                                     nn.Linear(e, 1))

    def mix(self, agent_qs: torch.Tensor, state: torch.Tensor, *,
            actions_onehot: torch.Tensor | None, max_agent_qs: torch.Tensor | None) -> torch.Tensor:
        assert actions_onehot is not None
        x = torch.cat([state, actions_onehot.reshape(state.shape[0], -1)], dim=1)
        return self.joint_q(x).squeeze(1)

    def state_value(self, state: torch.Tensor) -> torch.Tensor:
        """V_jt(s): ``(B, S) -> (B,)``."""
        if state.ndim != 2 or state.shape[1] != self.state_dim:
            raise ValueError(f"state must be (B, S={self.state_dim}), got {tuple(state.shape)}")
        return self.joint_v(state).squeeze(1)
