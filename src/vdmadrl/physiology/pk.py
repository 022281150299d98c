"""Batched mammillary three-compartment pharmacokinetics with an effect site.

For ``B`` patients at once, the drug amounts in the central (1), fast peripheral (2) and
slow peripheral (3) compartments and the effect-site concentration follow

    dA1/dt = -(k10 + k12 + k13)·A1 + k21·A2 + k31·A3 + u
    dA2/dt = k12·A1 - k21·A2
    dA3/dt = k13·A1 - k31·A3
    dCe/dt = ke0·(A1/V1 - Ce)

with k10 = CL1/V1, k12 = CL2/V1, k21 = CL2/V2, k13 = CL3/V1, k31 = CL3/V3. An optional fifth
state is a first-order lag of the effect site, ``dCd/dt = (Ce - Cd)/tau``, used by the true
patient for the BIS monitor's processing delay (:mod:`vdmadrl.physiology.pd`).

Units, fixed throughout the package:

* propofol: infusion ``u`` in **mg/s**, amounts in mg, volumes in L, so Cp and Ce are in
  mg/L = **ug/mL**;
* remifentanil: ``u`` in **ug/s**, amounts in ug, so Cp and Ce are in ug/L = **ng/mL**;
* covariates: age in years, weight in kg, height in cm, sex 1 = male / 0 = female;
* clearances in L/min and ke0 in 1/min, as published; the system matrices are in 1/s.

The system is advanced with **exact zero-order-hold steps**: for an infusion held constant
over a step of ``dt`` seconds, ``x(t + dt) = Ad·x(t) + Bd·u`` with ``Ad = exp(A·dt)`` and
``Bd = A^-1 (Ad - I) b``, both read off the exponential of the augmented matrix
``[[A, b], [0, 0]]·dt`` (Van Loan 1978). The exponential is a batched Padé-13
scaling-and-squaring (Higham 2005), written in numpy because ``scipy.linalg.expm`` loops
over a batch in Python; it agrees with ``scipy.linalg.expm`` to ~1e-15. ``(Ad, Bd)`` are
cached per step length, so any step length is exact and costs one matrix-vector product.

Models (parameters as published, listed in ``docs/references.md`` §P1; the oracle test
compares Schnider, Marsh and Minto with the ``tivatci`` package):

* propofol ``schnider`` (Schnider et al. Anesthesiology 1998;88:1170, ke0 0.456 /min from
  Schnider et al. 1999;90:1502), ``marsh`` (Marsh et al. BJA 1991;67:41, Diprifusor rate
  constants, ke0 0.26 /min), ``modified_marsh`` (Marsh with ke0 1.21 /min, Struys et al.
  Anesthesiology 2000;92:399), ``eleveld`` (Eleveld et al. BJA 2018;120:942);
* remifentanil ``minto`` (Minto et al. Anesthesiology 1997;86:10) and ``eleveld`` (Eleveld
  et al. Anesthesiology 2017;126:1005).

Schnider and Minto use the James lean body mass, Eleveld the Al-Sallami fat-free mass.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, fields
from typing import Literal

import numba
import numpy as np

from vdmadrl.physiology.covariates import Covariates, _as_1d, al_sallami_ffm, james_lbm

__all__ = [
    "PPF_MODELS",
    "RFTN_MODELS",
    "PKParams",
    "PKSystem",
    "expm_batched",
    "pk_params",
]

log = logging.getLogger(__name__)

PPF_MODELS: tuple[str, ...] = ("schnider", "marsh", "modified_marsh", "eleveld")
"""Propofol PK models known to :func:`pk_params`."""
RFTN_MODELS: tuple[str, ...] = ("minto", "eleveld")
"""Remifentanil PK models known to :func:`pk_params`."""

Drug = Literal["propofol", "remifentanil"]



def _sig(x: np.ndarray | float, e50: float, gamma: float) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    return x**gamma / (x**gamma + e50**gamma)


# --------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------

PK_PARAM_NAMES: tuple[str, ...] = ("v1", "v2", "v3", "cl1", "cl2", "cl3", "ke0")


@dataclass(frozen=True, eq=False)
class PKParams:
    """Three-compartment + effect-site parameters for ``B`` patients, each ``(B,)``.

    Attributes:
        v1, v2, v3: compartment volumes, L.
        cl1: elimination clearance, L/min.
        cl2, cl3: inter-compartmental clearances to compartments 2 and 3, L/min.
        ke0: effect-site equilibration rate, 1/min.
    """

    v1: np.ndarray
    v2: np.ndarray
    v3: np.ndarray
    cl1: np.ndarray
    cl2: np.ndarray
    cl3: np.ndarray
    ke0: np.ndarray

    def __post_init__(self) -> None:
        arrays = {f.name: _as_1d(f.name, getattr(self, f.name)) for f in fields(self)}
        n = max(a.shape[0] for a in arrays.values())
        for name, a in arrays.items():
            if a.shape[0] not in (1, n):
                raise ValueError(f"PK parameter {name} has {a.shape[0]} values, expected 1 or {n}")
            a = np.broadcast_to(a, (n,)).copy()
            if not np.all(np.isfinite(a)) or np.any(a <= 0):
                bad = a[~(np.isfinite(a) & (a > 0))]
                raise ValueError(f"PK parameter {name} must be finite and > 0, got {bad[:5]}")
            object.__setattr__(self, name, a)

    def __len__(self) -> int:
        return int(self.v1.shape[0])

    @classmethod
    def from_rate_constants(
        cls, v1: object, k10: object, k12: object, k13: object, k21: object, k31: object,
        ke0: object,
    ) -> PKParams:
        """Build from V1 (L) and rate constants (1/min), as Marsh is published."""
        v1 = _as_1d("v1", v1)
        k12, k13 = _as_1d("k12", k12), _as_1d("k13", k13)
        return cls(
            v1=v1, v2=k12 * v1 / _as_1d("k21", k21), v3=k13 * v1 / _as_1d("k31", k31),
            cl1=_as_1d("k10", k10) * v1, cl2=k12 * v1, cl3=k13 * v1, ke0=_as_1d("ke0", ke0),
        )

    @property
    def k10(self) -> np.ndarray:
        """Elimination rate constant, 1/min."""
        return self.cl1 / self.v1

    @property
    def k12(self) -> np.ndarray:
        """1 -> 2 rate constant, 1/min."""
        return self.cl2 / self.v1

    @property
    def k13(self) -> np.ndarray:
        """1 -> 3 rate constant, 1/min."""
        return self.cl3 / self.v1

    @property
    def k21(self) -> np.ndarray:
        """2 -> 1 rate constant, 1/min."""
        return self.cl2 / self.v2

    @property
    def k31(self) -> np.ndarray:
        """3 -> 1 rate constant, 1/min."""
        return self.cl3 / self.v3

    def as_dict(self) -> dict[str, np.ndarray]:
        """The seven parameters by name (copies)."""
        return {k: getattr(self, k).copy() for k in PK_PARAM_NAMES}

    def take(self, idx: np.ndarray | slice) -> PKParams:
        """The parameters of the patients ``idx``."""
        return PKParams(**{k: getattr(self, k)[idx] for k in PK_PARAM_NAMES})

    def scaled(self, factors: dict[str, np.ndarray]) -> PKParams:
        """A copy with parameters multiplied by ``factors`` (name -> ``(B,)`` or scalar)."""
        unknown = set(factors) - set(PK_PARAM_NAMES)
        if unknown:
            raise ValueError(f"unknown PK parameter(s) {sorted(unknown)}; known {PK_PARAM_NAMES}")
        d = self.as_dict()
        for k, f in factors.items():
            d[k] = d[k] * np.asarray(f, dtype=np.float64)
        return PKParams(**d)

    def system(self, lag_s: np.ndarray | float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Continuous-time system matrices in 1/s.

        Args:
            lag_s: time constant (s) of an extra first-order lag of Ce (state 5), ``(B,)``
                or scalar; ``None`` for the plain 4-state system.

        Returns:
            ``A`` of shape ``(B, n, n)`` and ``b`` of shape ``(B, n)`` (input enters A1),
            with ``n`` = 4 or 5. States: A1, A2, A3 (amounts), Ce, [Cd] (concentrations).
        """
        per_s = 1.0 / 60.0
        k10, k12, k13 = self.k10 * per_s, self.k12 * per_s, self.k13 * per_s
        k21, k31, ke0 = self.k21 * per_s, self.k31 * per_s, self.ke0 * per_s
        n = 4 if lag_s is None else 5
        B = len(self)
        A = np.zeros((B, n, n))
        A[:, 0, 0] = -(k10 + k12 + k13)
        A[:, 0, 1] = k21
        A[:, 0, 2] = k31
        A[:, 1, 0] = k12
        A[:, 1, 1] = -k21
        A[:, 2, 0] = k13
        A[:, 2, 2] = -k31
        A[:, 3, 0] = ke0 / self.v1
        A[:, 3, 3] = -ke0
        if lag_s is not None:
            lag = np.broadcast_to(np.asarray(lag_s, dtype=np.float64), (B,))
            if np.any(lag <= 0):
                raise ValueError("lag_s must be > 0 s")
            A[:, 4, 3] = 1.0 / lag
            A[:, 4, 4] = -1.0 / lag
        b = np.zeros((B, n))
        b[:, 0] = 1.0
        return A, b


def pk_params(
    model: str, cov: Covariates, *, drug: Drug | None = None, sampling: str = "arterial",
    opioids: bool = True,
) -> PKParams:
    """Typical (population) PK parameters of ``model`` for the covariates ``cov``.

    Args:
        model: one of :data:`PPF_MODELS` (propofol) or :data:`RFTN_MODELS` (remifentanil).
            ``"eleveld"`` is ambiguous, so it needs ``drug``.
        cov: covariates of ``B`` patients.
        drug: "propofol" or "remifentanil"; required for ``"eleveld"``, checked otherwise.
        sampling: Eleveld propofol only: "arterial" (V1, Q2 and ke0 of arterial samples,
            ke0 0.146 /min) or "venous" (V1·(1 + 1.42·(1 - f_central)), Q2·0.68, ke0 1.24).
        opioids: Eleveld propofol only: remifentanil is co-administered (the f_opiates
            terms on V3 and CL apply). Always true in this project's TIVA.

    Returns:
        :class:`PKParams` of length ``B``.
    """
    model = model.lower().replace(" ", "_")
    propofol_only = {"schnider", "marsh", "modified_marsh"}
    if model == "eleveld" and drug is None:
        raise ValueError('model "eleveld" exists for both drugs: pass drug="propofol" or '
                         '"remifentanil"')
    if drug is None:
        drug = "propofol" if model in propofol_only else "remifentanil"
    if drug == "propofol" and model not in PPF_MODELS:
        raise ValueError(f"unknown propofol PK model {model!r}; known: {PPF_MODELS}")
    if drug == "remifentanil" and model not in RFTN_MODELS:
        raise ValueError(f"unknown remifentanil PK model {model!r}; known: {RFTN_MODELS}")
    if drug not in ("propofol", "remifentanil"):
        raise ValueError(f"drug must be 'propofol' or 'remifentanil', got {drug!r}")
    age, w, h, sex = cov.age, cov.weight, cov.height, cov.sex
    one = np.ones(len(cov))

    if model == "schnider":
        lbm = james_lbm(w, h, sex)
        return PKParams(
            v1=4.27 * one, v2=18.9 - 0.391 * (age - 53.0), v3=238.0 * one,
            cl1=1.89 + 0.0456 * (w - 77.0) - 0.0681 * (lbm - 59.0) + 0.0264 * (h - 177.0),
            cl2=1.29 - 0.024 * (age - 53.0), cl3=0.836 * one, ke0=0.456 * one,
        )
    if model in ("marsh", "modified_marsh"):
        ke0 = 0.26 if model == "marsh" else 1.21
        return PKParams.from_rate_constants(
            v1=0.228 * w, k10=0.119 * one, k12=0.114 * one, k13=0.0419 * one,
            k21=0.055 * one, k31=0.0033 * one, ke0=ke0 * one,
        )
    if model == "minto":
        lbm = james_lbm(w, h, sex)
        return PKParams(
            v1=5.1 - 0.0201 * (age - 40.0) + 0.072 * (lbm - 55.0),
            v2=9.82 - 0.0811 * (age - 40.0) + 0.108 * (lbm - 55.0),
            v3=5.42 * one,
            cl1=2.6 - 0.0162 * (age - 40.0) + 0.0191 * (lbm - 55.0),
            cl2=2.05 - 0.0301 * (age - 40.0),
            cl3=0.076 - 0.00113 * (age - 40.0),
            ke0=0.595 - 0.007 * (age - 40.0),
        )
    if drug == "propofol":  # Eleveld 2018
        return _eleveld_propofol(cov, sampling=sampling, opioids=opioids)
    return _eleveld_remifentanil(cov)


def _eleveld_propofol(cov: Covariates, *, sampling: str, opioids: bool) -> PKParams:
    if sampling not in ("arterial", "venous"):
        raise ValueError(f"sampling must be 'arterial' or 'venous', got {sampling!r}")
    age, w, h, sex = cov.age, cov.weight, cov.height, cov.sex
    age_ref, w_ref, h_ref = 35.0, 70.0, 170.0
    pma, pma_ref = age * 52.0 + 40.0, age_ref * 52.0 + 40.0  # post-menstrual age, weeks
    ffm = al_sallami_ffm(w, h, age, sex)
    ffm_ref = al_sallami_ffm(w_ref, h_ref, age_ref, 1.0)
    f_central = _sig(w, 33.55, 1.0)
    f_opi_v3 = np.exp(-0.0138 * age) if opioids else 1.0
    f_opi_cl = np.exp(-0.00286 * age) if opioids else 1.0
    q3mat, q3mat_ref = _sig(pma, 68.28, 1.0), _sig(pma_ref, 68.28, 1.0)
    v1 = 6.28 * f_central / _sig(w_ref, 33.55, 1.0)
    v2 = 25.5 * (w / w_ref) * np.exp(-0.0156 * (age - age_ref))
    v3 = 273.0 * (ffm / ffm_ref) * f_opi_v3
    cl1 = np.where(sex == 1.0, 1.79, 2.10) * (w / w_ref) ** 0.75
    cl1 = cl1 * _sig(pma, 42.28, 9.05) / _sig(pma_ref, 42.28, 9.05) * f_opi_cl
    cl2 = 1.75 * (v2 / 25.5) ** 0.75 * (1.0 + 1.30 * (1.0 - q3mat))
    cl3 = 1.11 * (v3 / 273.0) ** 0.75 * (q3mat / q3mat_ref)
    ke0 = 0.146 * (w / w_ref) ** -0.25
    if sampling == "venous":
        v1 = v1 * (1.0 + 1.42 * (1.0 - f_central))
        cl2 = cl2 * 0.68
        ke0 = 1.24 * (w / w_ref) ** -0.25
    return PKParams(v1=v1, v2=v2, v3=v3, cl1=cl1, cl2=cl2, cl3=cl3, ke0=ke0)


def _eleveld_remifentanil(cov: Covariates) -> PKParams:
    age, w, h, sex = cov.age, cov.weight, cov.height, cov.sex
    ffm = al_sallami_ffm(w, h, age, sex)
    size = ffm / al_sallami_ffm(70.0, 170.0, 35.0, 1.0)
    kmat, kmat_ref = _sig(w, 2.88, 2.0), _sig(70.0, 2.88, 2.0)
    ksex = np.where(sex == 1.0, 1.0,
                    1.0 + 0.470 * _sig(age, 12.0, 6.0) * (1.0 - _sig(age, 45.0, 6.0)))

    def f_aging(x: float) -> np.ndarray:
        return np.exp(x * (age - 35.0))

    v1 = 5.81 * size * f_aging(-0.00554)
    v2 = 8.82 * size * f_aging(-0.00327) * ksex
    v3 = 5.03 * size * f_aging(-0.0315) * np.exp(-0.0260 * (w - 70.0))
    cl1 = 2.58 * size**0.75 * (kmat / kmat_ref) * ksex * f_aging(-0.00327)
    cl2 = 1.72 * (v2 / 8.82) ** 0.75 * f_aging(-0.00554) * ksex
    cl3 = 0.124 * (v3 / 5.03) ** 0.75 * f_aging(-0.00554)
    ke0 = 1.09 * f_aging(-0.0289)
    return PKParams(v1=v1, v2=v2, v3=v3, cl1=cl1, cl2=cl2, cl3=cl3, ke0=ke0)


# --------------------------------------------------------------------------------------
# Exact ZOH stepping
# --------------------------------------------------------------------------------------

_PADE13 = (
    64764752532480000.0, 32382376266240000.0, 7771770303897600.0, 1187353796428800.0,
    129060195264000.0, 10559470521600.0, 670442572800.0, 33522128640.0, 1323241920.0,
    40840800.0, 960960.0, 16380.0, 182.0, 1.0,
)
_THETA13 = 5.371920351148152


def expm_batched(M: np.ndarray) -> np.ndarray:
    """Matrix exponential of a batch ``(B, n, n)`` by Padé-13 scaling and squaring.

    Higham, SIAM J Matrix Anal Appl 26:1179 (2005), with one scaling power per matrix
    (chosen from its 1-norm). Vectorized over the batch; agrees with
    ``scipy.linalg.expm`` to a few ulps for the well-conditioned PK matrices here.
    """
    M = np.asarray(M, dtype=np.float64)
    if M.ndim != 3 or M.shape[1] != M.shape[2]:
        raise ValueError(f"expm_batched needs (B, n, n), got {M.shape}")
    norm = np.abs(M).sum(axis=1).max(axis=1)  # 1-norm per matrix
    with np.errstate(divide="ignore"):
        s = np.maximum(0, np.ceil(np.log2(np.maximum(norm, 1e-300) / _THETA13))).astype(int)
    A = M / (2.0 ** s)[:, None, None]
    b = _PADE13
    eye = np.broadcast_to(np.eye(M.shape[1]), M.shape)
    A2 = A @ A
    A4 = A2 @ A2
    A6 = A4 @ A2
    U = A @ (A6 @ (b[13] * A6 + b[11] * A4 + b[9] * A2) + b[7] * A6 + b[5] * A4 + b[3] * A2
             + b[1] * eye)
    V = A6 @ (b[12] * A6 + b[10] * A4 + b[8] * A2) + b[6] * A6 + b[4] * A4 + b[2] * A2 \
        + b[0] * eye
    R = np.linalg.solve(V - U, V + U)
    for k in range(int(s.max()) if s.size else 0):
        sq = s > k
        R[sq] = R[sq] @ R[sq]
    return R


class PKSystem:
    """Linear PK system of ``B`` patients advanced by exact zero-order-hold steps.

    Args:
        params: PK parameters, length ``B``.
        lag_s: optional time constant (s) of a fifth state lagging Ce (see
            :meth:`PKParams.system`), scalar or ``(B,)``.

    The state ``x`` is ``(B, n)``: A1, A2, A3 in mg (propofol) or ug (remifentanil), Ce
    (and Cd) in ug/mL or ng/mL. Inputs ``u`` are ``(B,)`` in mg/s or ug/s, held constant
    over each step.

    Example:
        >>> cov = Covariates(age=45, weight=70, height=170, sex=1)
        >>> sysm = PKSystem(pk_params("schnider", cov))
        >>> x = sysm.zeros()
        >>> x = sysm.step(x, np.array([70 * 8 / 3600]), dt_s=3600.0)  # 8 mg/kg/h, 1 h
        >>> round(float(sysm.ce(x)[0]), 2)
        3.79
    """

    def __init__(self, params: PKParams, *, lag_s: np.ndarray | float | None = None) -> None:
        self.params = params
        self.lag_s = None if lag_s is None else np.broadcast_to(
            np.asarray(lag_s, dtype=np.float64), (len(params),)).copy()
        self.A, self.b = params.system(self.lag_s)
        self.n_states = self.A.shape[1]
        self._cache: dict[float, tuple[np.ndarray, np.ndarray]] = {}

    def __len__(self) -> int:
        return len(self.params)

    def zeros(self) -> np.ndarray:
        """A drug-free state, ``(B, n)``."""
        return np.zeros((len(self), self.n_states))

    def zoh(self, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """``(Ad, Bd)`` for a step of ``dt_s`` seconds: ``(B, n, n)`` and ``(B, n)`` (cached)."""
        dt = float(dt_s)
        if not dt > 0 or not np.isfinite(dt):
            raise ValueError(f"dt_s must be a finite number > 0, got {dt_s}")
        hit = self._cache.get(dt)
        if hit is None:
            B, n = self.b.shape
            M = np.zeros((B, n + 1, n + 1))
            M[:, :n, :n] = self.A * dt
            M[:, :n, n] = self.b * dt
            E = expm_batched(M)
            hit = (np.ascontiguousarray(E[:, :n, :n]), np.ascontiguousarray(E[:, :n, n]))
            self._cache[dt] = hit
        return hit

    def step(self, x: np.ndarray, u: np.ndarray | float, dt_s: float) -> np.ndarray:
        """Advance ``x`` ``(B, n)`` by ``dt_s`` with the infusion ``u`` ``(B,)`` held constant."""
        Ad, Bd = self.zoh(dt_s)
        x = np.asarray(x, dtype=np.float64)
        u = np.broadcast_to(np.asarray(u, dtype=np.float64), (x.shape[0],))
        if x.ndim != 2 or x.shape != Bd.shape:
            raise ValueError(f"state must be {Bd.shape}, got {x.shape}")
        out = np.empty_like(x)
        kernel = _zoh_step4 if self.n_states == 4 else _zoh_step5
        kernel(Ad, Bd, np.ascontiguousarray(x), np.ascontiguousarray(u), out)
        return out

    def cp(self, x: np.ndarray) -> np.ndarray:
        """Plasma (central) concentration, ``(B,)``: ug/mL (propofol) or ng/mL (remi)."""
        return x[..., 0] / self.params.v1

    @staticmethod
    def ce(x: np.ndarray) -> np.ndarray:
        """Effect-site concentration, ``(B,)``."""
        return x[..., 3]

    def simulate(
        self, u: np.ndarray, dt_s: float, x0: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Run a whole infusion profile.

        Args:
            u: ``(B, T)`` infusion rates (mg/s or ug/s), ``u[:, k]`` held over step ``k``.
            dt_s: step length, s.
            x0: initial state ``(B, n)``; drug-free when ``None``.

        Returns:
            ``cp``, ``ce`` of shape ``(B, T)`` at the end of each step, and the final state.
        """
        u = np.asarray(u, dtype=np.float64)
        if u.ndim != 2 or u.shape[0] != len(self):
            raise ValueError(f"u must be (B={len(self)}, T), got {u.shape}")
        x = self.zeros() if x0 is None else np.array(x0, dtype=np.float64)
        cp = np.empty(u.shape)
        ce = np.empty(u.shape)
        for k in range(u.shape[1]):
            x = self.step(x, u[:, k], dt_s)
            cp[:, k] = self.cp(x)
            ce[:, k] = self.ce(x)
        return cp, ce, x

    def take(self, idx: np.ndarray | slice) -> PKSystem:
        """The subsystem of the patients ``idx`` (the ZOH cache is sliced, not recomputed)."""
        sub = PKSystem(self.params.take(idx), lag_s=None if self.lag_s is None else
                       self.lag_s[idx])
        sub._cache = {dt: (Ad[idx], Bd[idx]) for dt, (Ad, Bd) in self._cache.items()}
        return sub


@numba.njit(cache=True, nogil=True, fastmath=True)
def _zoh_step4(Ad, Bd, x, u, out):  # pragma: no cover - compiled
    """out[b] = Ad[b] @ x[b] + Bd[b] * u[b] for 4 states (unrolled)."""
    for b in range(x.shape[0]):
        x0, x1, x2, x3, ub = x[b, 0], x[b, 1], x[b, 2], x[b, 3], u[b]
        for i in range(4):
            out[b, i] = (Bd[b, i] * ub + Ad[b, i, 0] * x0 + Ad[b, i, 1] * x1
                         + Ad[b, i, 2] * x2 + Ad[b, i, 3] * x3)


@numba.njit(cache=True, nogil=True, fastmath=True)
def _zoh_step5(Ad, Bd, x, u, out):  # pragma: no cover - compiled
    """out[b] = Ad[b] @ x[b] + Bd[b] * u[b] for 5 states (unrolled)."""
    for b in range(x.shape[0]):
        x0, x1, x2, x3, x4, ub = x[b, 0], x[b, 1], x[b, 2], x[b, 3], x[b, 4], u[b]
        for i in range(5):
            out[b, i] = (Bd[b, i] * ub + Ad[b, i, 0] * x0 + Ad[b, i, 1] * x1
                         + Ad[b, i, 2] * x2 + Ad[b, i, 3] * x3 + Ad[b, i, 4] * x4)
