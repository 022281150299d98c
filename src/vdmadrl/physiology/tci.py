"""Effect-site target-controlled infusion (TCI) pumps, batched, like the Orchestra.

VitalDB's Orchestra pumps (Fresenius) run effect-site TCI with 20 mg/mL propofol (PPF20,
Schnider model) and 20 ug/mL remifentanil (RFTN20, Minto model). What a pump records, and
what this module returns per step, is:

* ``rate_ml_h``: the infusion rate, mL/h, at most 1200 mL/h;
* ``cp``, ``ce``: the **nominal** model's plasma and effect-site predictions (ug/mL for
  propofol, ng/mL for remifentanil) on the case's covariates: what the pump displays. They
  are not the patient's true concentrations (``docs/references.md`` §P6);
* ``volume_ml``: the cumulative infused volume, mL (never reset here; syringe changes are
  the writer's business).

The rate law is the effect-site "peak" method of Shafer & Gregg (J Pharmacokinet Biopharm
20:147, 1992), as in tivatci's ``Model.tci``, in closed form for a batch. Every
``update_s`` seconds (10 s) and whenever the target changes, the pump picks the constant
rate ``r`` for the next ``update_s`` seconds such that, if nothing more were infused
afterwards, the predicted effect site would peak exactly at the target:

    r* = min over t in [check_from_s, check_from_s + horizon_s] of (CT - Ce_free(t)) / U(t),
    r = clip(r*, 0, max rate),

where ``Ce_free`` is the nominal model's free evolution from its current state and ``U``
the effect-site response to a unit rate held for ``update_s``. Both are linear in the state,
so they are precomputed on a grid (``grid_s``) from the exact matrix exponential. With
``r*`` every grid point stays at or below the target, so Ce rises to CT without overshoot
(to the grid's resolution); a target below the current Ce gives a rate of 0 until the
predicted Ce has fallen to it; a far-away target saturates the rate at 1200 mL/h (the
induction "bolus").

``check_from_s`` (15 s) is this module's one addition to the textbook method: checking
the peak from the end of the 10-s pulse (``update_s``) makes the controller deadbeat on
Ce 10 s ahead, and because Ce lags Cp that rings (rates alternating by ~±20 % for many
minutes, unlike real pump records); starting 5 s later removes the ringing and costs an
overshoot below 0.1 %.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from vdmadrl.physiology.covariates import Covariates
from vdmadrl.physiology.pk import PKSystem, pk_params
from vdmadrl.signals import SYRINGE_CONC

__all__ = [
    "PPF_CONC_MG_PER_ML",
    "RFTN_CONC_UG_PER_ML",
    "PumpConfig",
    "TCIPump",
    "ml_per_h_to_amount_per_s",
]

PPF_CONC_MG_PER_ML: float = SYRINGE_CONC["ppf"]
"""Propofol syringe concentration, mg/mL (PPF20)."""
RFTN_CONC_UG_PER_ML: float = SYRINGE_CONC["rftn"]
"""Remifentanil syringe concentration, ug/mL (RFTN20)."""


def ml_per_h_to_amount_per_s(rate_ml_h: np.ndarray | float, conc_per_ml: float) -> np.ndarray:
    """mL/h of a syringe of ``conc_per_ml`` (mg/mL or ug/mL) -> mg/s or ug/s."""
    return np.asarray(rate_ml_h, dtype=np.float64) * (conc_per_ml / 3600.0)


@dataclass(frozen=True)
class PumpConfig:
    """Settings of a TCI pump.

    Attributes:
        max_rate_ml_h: the pump's maximum rate, mL/h (Orchestra: 1200).
        update_s: the rate is recomputed at this period, s, and held in between.
        check_from_s: the predicted Ce must stay <= CT from this time after the update
            (>= ``update_s``; module docstring).
        horizon_s: how far ahead the peak is searched, s (past the effect-site peak of
            both drugs' models, ~1.6-2.5 min, with margin).
        grid_s: resolution of the peak search, s.
    """

    max_rate_ml_h: float = 1200.0
    update_s: float = 10.0
    check_from_s: float = 15.0
    horizon_s: float = 360.0
    grid_s: float = 3.0

    def __post_init__(self) -> None:
        for name in ("max_rate_ml_h", "update_s", "check_from_s", "horizon_s", "grid_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"PumpConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.check_from_s < self.update_s:
            raise ValueError("PumpConfig.check_from_s must be >= update_s")


class TCIPump:
    """``B`` effect-site TCI pumps of one drug, driven by the nominal model.

    Args:
        nominal: the pump's PK model (4 states, no lag), one patient per pump.
        conc_per_ml: syringe concentration (mg/mL propofol, ug/mL remifentanil).
        config: pump settings.

    Use :meth:`propofol` / :meth:`remifentanil` to build Orchestra-like pumps from
    covariates. Call :meth:`step` once per base step with the current targets.

    Example:
        >>> cov = Covariates(age=45, weight=70, height=170, sex=1)
        >>> pump = TCIPump.propofol(cov)
        >>> for _ in range(600):
        ...     rate = pump.step(np.array([3.0]), dt_s=1.0)
        >>> round(float(pump.ce[0]), 2), float(rate[0]) < 1200
        (3.0, True)
    """

    def __init__(self, nominal: PKSystem, *, conc_per_ml: float,
                 config: PumpConfig | None = None) -> None:
        if nominal.n_states != 4:
            raise ValueError("the pump's nominal model must be the plain 4-state system")
        if not conc_per_ml > 0:
            raise ValueError(f"conc_per_ml must be > 0, got {conc_per_ml}")
        self.nominal = nominal
        self.conc_per_ml = float(conc_per_ml)
        self.config = config or PumpConfig()
        self._build_predictor()
        self.reset()

    @classmethod
    def propofol(cls, cov: Covariates, *, model: str = "schnider",
                 config: PumpConfig | None = None) -> TCIPump:
        """PPF20 pumps (20 mg/mL) with the ``model`` (Schnider) nominal model."""
        return cls(PKSystem(pk_params(model, cov, drug="propofol")),
                   conc_per_ml=PPF_CONC_MG_PER_ML, config=config)

    @classmethod
    def remifentanil(cls, cov: Covariates, *, model: str = "minto",
                     config: PumpConfig | None = None) -> TCIPump:
        """RFTN20 pumps (20 ug/mL) with the ``model`` (Minto) nominal model."""
        return cls(PKSystem(pk_params(model, cov, drug="remifentanil")),
                   conc_per_ml=RFTN_CONC_UG_PER_ML, config=config)

    def __len__(self) -> int:
        return len(self.nominal)

    # ------------------------------------------------------------------ predictor

    def _build_predictor(self) -> None:
        cfg = self.config
        n_grid = int(np.ceil(cfg.horizon_s / cfg.grid_s)) + 1
        Ah, _ = self.nominal.zoh(cfg.grid_s)
        self._Ad_up, Bd_up = self.nominal.zoh(cfg.update_s)
        lead = cfg.check_from_s - cfg.update_s  # first checked time after the pulse
        Alead = self.nominal.zoh(lead)[0] if lead > 0 else None
        B = len(self)
        G = np.empty((B, n_grid, 4))
        row = np.zeros((B, 4))
        row[:, 3] = 1.0  # Ce = e4' x
        if Alead is not None:
            row = np.einsum("bi,bij->bj", row, Alead)
        for j in range(n_grid):  # G[:, j] = e4' exp(A (lead + j h))
            G[:, j] = row
            row = np.einsum("bi,bij->bj", row, Ah)
        self._G = G
        self._U = np.einsum("bji,bi->bj", G, Bd_up)  # Ce per unit rate held for update_s
        self._max_amount_s = ml_per_h_to_amount_per_s(cfg.max_rate_ml_h, self.conc_per_ml)

    def required_rate(self, target: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        """The peak-method rate (drug units/s, clipped to the pump's range) for ``target``.

        Args:
            target: ``(B,)`` effect-site targets.
            mask: optional ``(B,)`` booleans; rows outside it return 0 and cost nothing.
        """
        target = np.ascontiguousarray(np.broadcast_to(target, (len(self),)), dtype=np.float64)
        mask = np.ones(len(self), dtype=np.bool_) if mask is None else np.asarray(mask, bool)
        out = np.zeros(len(self))
        _peak_rate(self._G, self._U, self._Ad_up, self.x, target, self._max_amount_s, mask, out)
        return out

    # ------------------------------------------------------------------ stepping

    def reset(self) -> None:
        """Empty the nominal model, zero the rate, volume and targets."""
        B = len(self)
        self.x = self.nominal.zeros()
        self.rate_ml_h = np.zeros(B)
        self.volume_ml = np.zeros(B)
        self.target = np.zeros(B)
        self._since_update = np.full(B, np.inf)

    def step(self, target: np.ndarray, dt_s: float = 1.0) -> np.ndarray:
        """Set the targets, (re)compute the rate where due, infuse for ``dt_s`` seconds.

        Args:
            target: ``(B,)`` effect-site targets (ug/mL or ng/mL), >= 0.
            dt_s: step length, s; at most ``update_s``.

        Returns:
            The rate used over this step, mL/h, ``(B,)``. Afterwards :attr:`cp`,
            :attr:`ce` and :attr:`volume_ml` describe the end of the step.
        """
        target = np.broadcast_to(np.asarray(target, dtype=np.float64), (len(self),))
        if np.any(target < 0) or not np.all(np.isfinite(target)):
            raise ValueError("TCI targets must be finite and >= 0")
        if dt_s > self.config.update_s:
            raise ValueError(f"dt_s={dt_s} exceeds the pump's update period "
                             f"{self.config.update_s} s")
        due = (target != self.target) | (self._since_update >= self.config.update_s - 1e-9)
        if np.any(due):
            # A zero target needs no prediction: the rate is 0 (r* <= -Ce_free/U <= 0).
            r = self.required_rate(target, due & (target > 0))
            self.rate_ml_h = np.where(due, r * (3600.0 / self.conc_per_ml), self.rate_ml_h)
            self._since_update = np.where(due, 0.0, self._since_update)
        self.target = target.copy()
        u = ml_per_h_to_amount_per_s(self.rate_ml_h, self.conc_per_ml)
        self.x = self.nominal.step(self.x, u, dt_s)
        self.volume_ml = self.volume_ml + self.rate_ml_h * (dt_s / 3600.0)
        self._since_update = self._since_update + dt_s
        return self.rate_ml_h.copy()

    @property
    def cp(self) -> np.ndarray:
        """Displayed plasma concentration (nominal model), ``(B,)``."""
        return self.nominal.cp(self.x)

    @property
    def ce(self) -> np.ndarray:
        """Displayed effect-site concentration (nominal model), ``(B,)``."""
        return self.nominal.ce(self.x)


@numba.njit(cache=True, nogil=True)
def _peak_rate(G, U, Ad, x, ct, rmax, mask, out):  # pragma: no cover - compiled
    """out[b] = clip(min_j (ct[b] - G[b, j] . (Ad[b] x[b])) / U[b, j], 0, rmax) where mask."""
    B, J, n = G.shape
    y = np.empty(n)
    for b in range(B):
        if not mask[b]:
            continue
        for i in range(n):
            s = 0.0
            for k in range(n):
                s += Ad[b, i, k] * x[b, k]
            y[i] = s
        best = np.inf
        for j in range(J):
            c = 0.0
            for i in range(n):
                c += G[b, j, i] * y[i]
            r = (ct[b] - c) / U[b, j]
            if r < best:
                best = r
        out[b] = min(max(best, 0.0), rmax)
