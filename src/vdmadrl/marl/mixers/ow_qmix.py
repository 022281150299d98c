"""OW-QMIX (optimistically weighted QMIX, Rashid et al. 2020; ``hysteretic_qmix`` in wqmix).

The QMIX loss gets weight 1 where Q_tot under-estimates the target (``Q_tot < y``), alpha
elsewhere: :func:`vdmadrl.marl.losses.ow_qmix_weights`.
"""

from __future__ import annotations

from vdmadrl.marl import losses
from vdmadrl.marl.mixers.wqmix import WeightedQMixer

__all__ = ["OWQMixer"]


class OWQMixer(WeightedQMixer):
    """QMIX + central Q* with optimistic weighting (see :class:`WeightedQMixer`)."""

    weighting = staticmethod(losses.ow_qmix_weights)
    weighting_needs_central_greedy = False
