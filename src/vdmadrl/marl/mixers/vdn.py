"""VDN (Sunehag et al. 2018, arXiv:1706.05296): ``Q_tot = sum_i Q_i``."""

from __future__ import annotations

import torch

from vdmadrl.marl.mixers.base import Mixer

__all__ = ["VDNMixer"]


class VDNMixer(Mixer):
    """Value decomposition by summation; no parameters, ignores the state.

    Under uniform data VDN learns the least-squares additive fit
    ``row_mean + col_mean - grand_mean`` of the targets (``docs/references.md`` §M2).

    Example:
        >>> VDNMixer(2, 3, 4)(torch.tensor([[1.0, 2.0]]), torch.zeros(1, 3))
        tensor([3.])
    """

    is_monotonic = True
    satisfies_igm = True

    def mix(self, agent_qs: torch.Tensor, state: torch.Tensor, *,
            actions_onehot: torch.Tensor | None, max_agent_qs: torch.Tensor | None) -> torch.Tensor:
        return agent_qs.sum(dim=1)
