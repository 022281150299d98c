"""The syringe pump's display: CP and CE of its nominal PK models, stepped with the doses.

Part of the training env's dynamics (:class:`vdmadrl.sim.dynamics.ModelDynamics` with a pump:
the displayed concentrations come from here, the learned model predicts the vital signs)
and of the PK/PD baseline (:class:`vdmadrl.sim.baselines.PKPDPatientModel`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from vdmadrl.signals import STEP_S, SYRINGE_CONC

__all__ = ["PUMP_SIGNALS", "NominalPump", "PumpState"]

PUMP_SIGNALS: tuple[str, ...] = ("ppf_cp", "ppf_ce", "rftn_cp", "rftn_ce")
"""The four signals :class:`NominalPump` computes, in this order."""


@dataclass(eq=False)
class PumpState:
    """The nominal PK systems of ``B`` patients and their compartment states."""

    systems: tuple[Any, Any]
    x: tuple[np.ndarray, np.ndarray]


class NominalPump:
    """What the TCI pump displays: CP and CE of nominal PK models on each patient's covariates.

    VitalDB's ``PPF20_CP/CE`` and ``RFTN20_CP/CE`` are the Orchestra's model predictions, not
    measurements (``docs/references.md`` §P6), so given the doses they follow exactly
    from the covariates: :func:`vdmadrl.physiology.pk.pk_params` of ``ppf_model`` /
    ``rftn_model``, advanced 30 s with exact zero-order hold at the step's doses (mL -> mg or
    ug through the 20 mg/mL and 20 ug/mL syringes). The synthetic cohort's pumps display
    Schnider / Minto, the defaults; real VitalDB cases mix Schnider and modified Marsh for
    propofol.

    :meth:`start` places the patients at CP/CE with the peripheral compartments equilibrated
    with the plasma (the only assumption: the state holds no peripheral amounts); :meth:`step`
    takes the current CP/CE (which override the central amount and the effect site, so a
    caller may feed back other values) and the doses, and returns the next CP/CE.
    """

    def __init__(self, ppf_model: str = "schnider", rftn_model: str = "minto") -> None:
        self.ppf_model = ppf_model
        self.rftn_model = rftn_model

    def start(self, covariates: np.ndarray, conc: np.ndarray) -> PumpState:
        """``covariates`` (B, 4): age, sex, weight, height; ``conc`` (B, 4): :data:`PUMP_SIGNALS`."""
        from vdmadrl.physiology.covariates import Covariates
        from vdmadrl.physiology.pk import PKSystem, pk_params

        cov = np.asarray(covariates, dtype=np.float64)
        c = Covariates(age=cov[:, 0], sex=np.round(cov[:, 1]), weight=cov[:, 2],
                       height=cov[:, 3])
        systems = (PKSystem(pk_params(self.ppf_model, c, drug="propofol")),
                   PKSystem(pk_params(self.rftn_model, c, drug="remifentanil")))
        conc = np.asarray(conc, dtype=np.float64)
        xs = []
        for sysm, cp, ce in ((systems[0], conc[:, 0], conc[:, 1]),
                             (systems[1], conc[:, 2], conc[:, 3])):
            p = sysm.params
            x = sysm.zeros()
            x[:, 0], x[:, 1], x[:, 2], x[:, 3] = cp * p.v1, cp * p.v2, cp * p.v3, ce
            xs.append(x)
        return PumpState(systems, (xs[0], xs[1]))

    def step(self, state: PumpState, conc: np.ndarray, doses_ml: np.ndarray) -> np.ndarray:
        """Advance ``state`` in place by one step (30 s); returns the next :data:`PUMP_SIGNALS` (B, 4)."""
        conc = np.asarray(conc, dtype=np.float64)
        doses_ml = np.asarray(doses_ml, dtype=np.float64)
        out = np.empty((len(conc), 4))
        new = []
        for k, (sysm, x, mg_per_ml) in enumerate(zip(
                state.systems, state.x, (SYRINGE_CONC["ppf"], SYRINGE_CONC["rftn"]),
                strict=True)):
            x = x.copy()
            x[:, 0], x[:, 3] = conc[:, 2 * k] * sysm.params.v1, conc[:, 2 * k + 1]
            x = np.maximum(sysm.step(x, doses_ml[:, k] * mg_per_ml / STEP_S, STEP_S), 0.0)
            out[:, 2 * k], out[:, 2 * k + 1] = sysm.cp(x), sysm.ce(x)
            new.append(x)
        state.x = (new[0], new[1])
        return out
