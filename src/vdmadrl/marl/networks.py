"""Per-agent Q networks.

Each agent sees the global patient state plus a one-hot of its **own** last action (zeros at
the first step of a case, encoded as action ``-1``) and outputs one Q value per action level.

Parameter sharing: by default every agent has its **own** MLP (``share_params=False``):
propofol and remifentanil are different drugs with different action meanings, so sharing
buys nothing and would need an agent id to tell them apart. With ``share_params=True`` one
MLP serves all agents and a one-hot agent id is appended to its input (pymarl's
``obs_agent_id``). Feed-forward agents suffice because both agents observe the full state
(``docs/references.md`` §M3, item 8), which also makes transition-level replay exact.

Separate networks are evaluated in one batched matrix product (:class:`GroupedLinear`), so
two agents cost about as much as one.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import torch
from torch import nn
from torch.nn import functional as F

__all__ = ["AgentQNetworks", "GroupedLinear", "GroupedMLP", "one_hot_actions"]


def one_hot_actions(actions: torch.Tensor, n_actions: int) -> torch.Tensor:
    """One-hot of integer actions; ``-1`` (no action yet) maps to all zeros.

    Args:
        actions: ``(..., N)`` int64 in ``[-1, n_actions)``.
    Returns:
        ``(..., N, n_actions)`` float32.
    """
    valid = actions >= 0
    oh = F.one_hot(actions.clamp(min=0), n_actions).to(torch.float32)
    return oh * valid.unsqueeze(-1).to(torch.float32)


class GroupedLinear(nn.Module):
    """G independent affine maps: ``x (G, B, in) -> (G, B, out)``.

    Initialised like ``nn.Linear`` (uniform in +-1/sqrt(in) for weights and biases).
    """

    def __init__(self, n_groups: int, in_features: int, out_features: int, *, bias: bool = True):
        super().__init__()
        self.n_groups, self.in_features, self.out_features = n_groups, in_features, out_features
        bound = 1.0 / math.sqrt(in_features)
        self.weight = nn.Parameter(torch.empty(n_groups, in_features, out_features).uniform_(-bound, bound))
        self.bias = (
            nn.Parameter(torch.empty(n_groups, 1, out_features).uniform_(-bound, bound)) if bias else None
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.bias is None:
            return torch.bmm(x, self.weight)
        return torch.baddbmm(self.bias, x, self.weight)


class GroupedMLP(nn.Module):
    """G independent MLPs (ReLU between layers, none after the last): ``(G, B, in) -> (G, B, out)``.

    ``hidden=()`` gives a single affine map.
    """

    def __init__(self, n_groups: int, in_features: int, hidden: Sequence[int], out_features: int,
                 *, last_bias: bool = True):
        super().__init__()
        widths = [in_features, *hidden, out_features]
        layers = [
            GroupedLinear(n_groups, a, b, bias=(i < len(widths) - 2) or last_bias)
            for i, (a, b) in enumerate(itertools.pairwise(widths))
        ]
        self.layers = nn.ModuleList(layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < len(self.layers) - 1:
                x = torch.relu(x)
        return x


class AgentQNetworks(nn.Module):
    """Q networks of all agents: ``(state (B, S), last_actions (B, N)) -> Q (B, N, K)``.

    Args:
        n_agents: N.
        state_dim: S (the normalised global state).
        n_actions: K action levels per agent (padded to the largest if they differ).
        hidden: hidden widths of each MLP (ReLU).
        share_params: one shared MLP with a one-hot agent id (True) or one MLP per agent.

    Example:
        >>> net = AgentQNetworks(2, 15, 5)
        >>> net(torch.zeros(4, 15), torch.full((4, 2), -1)).shape
        torch.Size([4, 2, 5])
    """

    def __init__(self, n_agents: int, state_dim: int, n_actions: int, *,
                 hidden: Sequence[int] = (64, 64), share_params: bool = False):
        super().__init__()
        for name, v in (("n_agents", n_agents), ("state_dim", state_dim), ("n_actions", n_actions)):
            if v < 1:
                raise ValueError(f"{name} must be >= 1, got {v}")
        self.n_agents, self.state_dim, self.n_actions = n_agents, state_dim, n_actions
        self.share_params = share_params
        in_dim = state_dim + n_actions + (n_agents if share_params else 0)
        self.mlp = GroupedMLP(1 if share_params else n_agents, in_dim, tuple(hidden), n_actions)
        if share_params:
            self.register_buffer("agent_ids", torch.eye(n_agents), persistent=False)

    def forward(self, state: torch.Tensor, last_actions: torch.Tensor) -> torch.Tensor:
        """Q values of every action for every agent.

        Args:
            state: ``(B, S)`` float32.
            last_actions: ``(B, N)`` int64, the agent's previous action; -1 = none.
        Returns:
            ``(B, N, K)`` float32.
        """
        if state.ndim != 2 or state.shape[1] != self.state_dim:
            raise ValueError(f"state must be (B, {self.state_dim}), got {tuple(state.shape)}")
        b = state.shape[0]
        if last_actions.shape != (b, self.n_agents):
            raise ValueError(
                f"last_actions must be (B, N) = ({b}, {self.n_agents}), got {tuple(last_actions.shape)}"
            )
        last_oh = one_hot_actions(last_actions, self.n_actions)  # (B, N, K)
        x = torch.cat([state.unsqueeze(1).expand(b, self.n_agents, self.state_dim), last_oh], dim=-1)
        if self.share_params:
            ids = self.agent_ids.unsqueeze(0).expand(b, -1, -1)
            x = torch.cat([x, ids], dim=-1).reshape(1, b * self.n_agents, -1)
            return self.mlp(x).reshape(b, self.n_agents, self.n_actions)
        return self.mlp(x.transpose(0, 1)).transpose(0, 1)
