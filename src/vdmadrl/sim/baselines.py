"""The paper's baseline patient models, behind the :class:`~vdmadrl.sim.base.PatientModel`
contract (so they compare with the random forest in one loop and can drive the env).

Tabular (one row of ``X`` -> ``Y``):

* :class:`GBRPatientModel`: scikit-learn ``GradientBoostingRegressor``, one per output
  (sklearn's GBR is single-output).
* :class:`XGBPatientModel`: XGBoost, one multi-output model (``hist`` trees, one tree per
  output per round).
* :class:`SVRPatientModel`: RBF ``SVR`` per output, on standardized inputs and targets. Kernel
  SVR costs O(n^2) memory and more in time, so it is fitted on a random subsample of
  ``max_train_rows`` rows (default 5,000; ``None`` uses all rows).

Sequence models (PyTorch, over a window of the last ``window`` input rows, see
:func:`~vdmadrl.sim.features.make_windows`; inputs and targets standardized on the training
data; Adam, MSE, a short default schedule of ``epochs`` passes):

* :class:`GRUPatientModel`: a GRU over the window, a linear head on its last output;
* :class:`TransformerPatientModel`: a linear embedding plus learned positions, a
  Transformer encoder, a linear head on the last position;
* :class:`GRUTransformerPatientModel`: a GRU whose output sequence feeds a Transformer encoder.

Mechanistic:

* :class:`PKPDPatientModel`: the nominal pump PK model (Schnider propofol, Minto remifentanil
  by default; :mod:`vdmadrl.physiology.pk`) on the case covariates gives CP and CE; a Greco
  response surface of the two effect-site concentrations, fitted on the training data, gives
  BIS. Like the paper's PK/PD baseline it predicts BIS, CP and CE only (the other outputs are
  NaN).

Saving never unpickles: GBR and SVR use skops with an explicit allow-list of types, XGBoost its
own JSON format, the torch models their weights as arrays in an ``.npz``, PK/PD a JSON document.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from vdmadrl.io import atomic_path, load_npz
from vdmadrl.physiology.pd import greco_bis
from vdmadrl.signals import NEXT_STATE, STATE
from vdmadrl.sim.base import PatientModel
from vdmadrl.sim.features import STATE_INDEX
from vdmadrl.sim.pump import PUMP_SIGNALS, NominalPump, PumpState

__all__ = [
    "GBRPatientModel",
    "GRUPatientModel",
    "GRUTransformerPatientModel",
    "PKPDPatientModel",
    "PumpState",
    "SVRPatientModel",
    "TransformerPatientModel",
    "XGBPatientModel",
]

log = logging.getLogger(__name__)

# skops: types beyond skops's defaults that our own saved files legitimately contain
_SKOPS_ALLOWED = {"sklearn.tree._tree.Tree"}


def _skops_dump(est: Any, path: Path) -> None:
    import skops.io as sio

    with atomic_path(path) as tmp:
        sio.dump(est, tmp)


def _skops_load(path: Path) -> Any:
    import skops.io as sio

    untrusted = set(sio.get_untrusted_types(file=path))
    unexpected = untrusted - _SKOPS_ALLOWED
    if unexpected:
        raise ValueError(f"{path}: refusing to load unexpected types {sorted(unexpected)}")
    return sio.load(path, trusted=sorted(untrusted))


def _subsample(n: int, max_rows: int | None, random_state: int | None) -> np.ndarray | None:
    if max_rows is None or n <= max_rows:
        return None
    rng = np.random.default_rng(random_state)
    return np.sort(rng.choice(n, size=max_rows, replace=False))


def _subsample_rows(model: str, X: np.ndarray, Y: np.ndarray, max_rows: int | None,
                    random_state: int | None, *, what: str = "rows") -> tuple[np.ndarray, np.ndarray]:
    """A seeded random subset of at most ``max_rows`` training rows (logged when it applies)."""
    idx = _subsample(len(X), max_rows, random_state)
    if idx is None:
        return X, Y
    log.info("%s: fitting on a random subsample of %d of %d %s", model, len(idx), len(X), what)
    return X[idx], Y[idx]


def _held_out_cases(groups: np.ndarray, fraction: float, random_state: int | None) -> np.ndarray:
    """(N,) bool: the rows of a seeded ``fraction`` of the cases in ``groups`` (at least one
    case, and at least one left to train on)."""
    cases = np.unique(groups)
    if cases.size < 2:
        raise ValueError(f"early stopping needs at least 2 training cases, got {cases.size}")
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"val_fraction must be in (0, 1), got {fraction}")
    n = min(max(1, round(fraction * cases.size)), cases.size - 1)
    held = np.random.default_rng(random_state).choice(cases, size=n, replace=False)
    return np.isin(groups, held)


# ---------------------------------------------------------------------------------------------
# tabular
# ---------------------------------------------------------------------------------------------


class GBRPatientModel(PatientModel):
    """Gradient-boosted regression trees, one sklearn ``GradientBoostingRegressor`` per output.

    Args:
        n_estimators, learning_rate, max_depth, subsample: as in sklearn (defaults are
            sklearn's: 100 rounds of depth-3 trees at rate 0.1).
        max_train_rows: fit on a random subsample of this many rows (None: all).
        target, feature_set, random_state: see :class:`~vdmadrl.sim.base.PatientModel`.
    """

    name = "gbr"

    def __init__(self, *, n_estimators: int = 100, learning_rate: float = 0.1,
                 max_depth: int = 3, subsample: float = 1.0, max_train_rows: int | None = None,
                 target: str = "delta", feature_set: str = "dose",
                 random_state: int | None = None) -> None:
        self.n_estimators = n_estimators
        self.learning_rate = learning_rate
        self.max_depth = max_depth
        self.subsample = subsample
        self.max_train_rows = max_train_rows
        self.target = target
        self.feature_set = feature_set
        self.random_state = random_state

    def _fit(self, X: np.ndarray, Y: np.ndarray) -> None:
        from sklearn.ensemble import GradientBoostingRegressor
        from sklearn.multioutput import MultiOutputRegressor

        X = self._rows(X)
        X, Y = _subsample_rows("GBR", X, Y, self.max_train_rows, self.random_state)
        self.n_train_rows_ = len(X)
        gbr = GradientBoostingRegressor(
            n_estimators=self.n_estimators, learning_rate=self.learning_rate,
            max_depth=self.max_depth, subsample=self.subsample, random_state=self.random_state)
        self.estimator_ = MultiOutputRegressor(gbr).fit(X, Y)
        self.feature_importances_ = np.mean(
            [e.feature_importances_ for e in self.estimator_.estimators_], axis=0)

    def _predict(self, X: np.ndarray) -> np.ndarray:
        return self.estimator_.predict(self._rows(X))

    def _save_payload(self, directory: Path) -> dict[str, Any]:
        _skops_dump(self.estimator_, directory / "model.skops")
        return {"payload": "model.skops", "n_train_rows": self.n_train_rows_,
                "feature_importances": self.feature_importances_.tolist()}

    def _load_payload(self, directory: Path, meta: dict[str, Any]) -> None:
        self.estimator_ = _skops_load(directory / meta["payload"])
        self.feature_importances_ = np.asarray(meta["feature_importances"])
        self.n_train_rows_ = meta["n_train_rows"]


class XGBPatientModel(PatientModel):
    """XGBoost, one multi-output model (``tree_method="hist"``).

    Args:
        n_estimators, max_depth, learning_rate, subsample: XGBoost's (200 rounds of depth-6
            trees at rate 0.1 by default).
        n_jobs: threads for fitting and prediction.
        target, feature_set, random_state: see :class:`~vdmadrl.sim.base.PatientModel`.
    """

    name = "xgb"

    def __init__(self, *, n_estimators: int = 200, max_depth: int = 6,
                 learning_rate: float = 0.1, subsample: float = 1.0, n_jobs: int = 1,
                 target: str = "delta", feature_set: str = "dose",
                 random_state: int | None = None) -> None:
        self.n_estimators = n_estimators
        self.max_depth = max_depth
        self.learning_rate = learning_rate
        self.subsample = subsample
        self.n_jobs = n_jobs
        self.target = target
        self.feature_set = feature_set
        self.random_state = random_state

    def _make(self) -> Any:
        from xgboost import XGBRegressor

        return XGBRegressor(
            n_estimators=self.n_estimators, max_depth=self.max_depth,
            learning_rate=self.learning_rate, subsample=self.subsample, tree_method="hist",
            n_jobs=self.n_jobs, random_state=0 if self.random_state is None else self.random_state,
            importance_type="gain")

    def _fit(self, X: np.ndarray, Y: np.ndarray) -> None:
        self.estimator_ = self._make().fit(self._rows(X), Y)
        self.feature_importances_ = np.asarray(self.estimator_.feature_importances_, dtype=float)

    def _predict(self, X: np.ndarray) -> np.ndarray:
        return np.asarray(self.estimator_.predict(self._rows(X)), dtype=np.float64).reshape(
            len(X), -1)

    def _save_payload(self, directory: Path) -> dict[str, Any]:
        with atomic_path(directory / "xgb.json") as tmp:
            self.estimator_.save_model(tmp)
        return {"payload": "xgb.json", "feature_importances": self.feature_importances_.tolist()}

    def _load_payload(self, directory: Path, meta: dict[str, Any]) -> None:
        est = self._make()
        est.load_model(directory / meta["payload"])
        self.estimator_ = est
        self.feature_importances_ = np.asarray(meta["feature_importances"])


class SVRPatientModel(PatientModel):
    """RBF support-vector regression per output, on standardized inputs and targets.

    Args:
        C, epsilon, gamma: sklearn ``SVR``'s (epsilon in standardized target units).
        max_train_rows: fit on a random subsample of this many rows (default 5,000: kernel
            SVR is quadratic in the rows); None uses all rows.
        target, feature_set, random_state: see :class:`~vdmadrl.sim.base.PatientModel`.
    """

    name = "svr"

    def __init__(self, *, C: float = 1.0, epsilon: float = 0.05, gamma: str | float = "scale",
                 max_train_rows: int | None = 5000, target: str = "delta",
                 feature_set: str = "dose", random_state: int | None = None) -> None:
        self.C = C
        self.epsilon = epsilon
        self.gamma = gamma
        self.max_train_rows = max_train_rows
        self.target = target
        self.feature_set = feature_set
        self.random_state = random_state

    def _fit(self, X: np.ndarray, Y: np.ndarray) -> None:
        from sklearn.multioutput import MultiOutputRegressor
        from sklearn.pipeline import make_pipeline
        from sklearn.preprocessing import StandardScaler
        from sklearn.svm import SVR

        X = self._rows(X)
        X, Y = _subsample_rows("SVR", X, Y, self.max_train_rows, self.random_state)
        self.n_train_rows_ = len(X)
        self.y_mean_ = Y.mean(axis=0)
        self.y_scale_ = np.where(Y.std(axis=0) > 1e-12, Y.std(axis=0), 1.0)
        svr = SVR(C=self.C, epsilon=self.epsilon, gamma=self.gamma)
        self.estimator_ = make_pipeline(StandardScaler(), MultiOutputRegressor(svr)).fit(
            X, (Y - self.y_mean_) / self.y_scale_)

    def _predict(self, X: np.ndarray) -> np.ndarray:
        return self.estimator_.predict(self._rows(X)) * self.y_scale_ + self.y_mean_

    def _save_payload(self, directory: Path) -> dict[str, Any]:
        _skops_dump(self.estimator_, directory / "model.skops")
        return {"payload": "model.skops", "y_mean": self.y_mean_.tolist(),
                "y_scale": self.y_scale_.tolist(), "n_train_rows": self.n_train_rows_}

    def _load_payload(self, directory: Path, meta: dict[str, Any]) -> None:
        self.estimator_ = _skops_load(directory / meta["payload"])
        self.y_mean_ = np.asarray(meta["y_mean"])
        self.y_scale_ = np.asarray(meta["y_scale"])
        self.n_train_rows_ = meta["n_train_rows"]


# ---------------------------------------------------------------------------------------------
# sequence models (torch)
# ---------------------------------------------------------------------------------------------


def _build_network(kind: str, n_in: int, n_out: int, window: int, hidden: int, n_layers: int,
                   n_heads: int, dropout: float) -> Any:
    import torch
    from torch import nn

    class Head(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.kind = kind
            if kind in ("gru", "gru_trans"):
                self.gru = nn.GRU(n_in, hidden, num_layers=1 if kind == "gru_trans" else n_layers,
                                  batch_first=True)
            else:
                self.embed = nn.Linear(n_in, hidden)
                self.pos = nn.Parameter(torch.zeros(1, window, hidden))
            if kind in ("transformer", "gru_trans"):
                layer = nn.TransformerEncoderLayer(hidden, n_heads, dim_feedforward=2 * hidden,
                                                   dropout=dropout, batch_first=True)
                self.encoder = nn.TransformerEncoder(layer, n_layers, enable_nested_tensor=False)
            self.out = nn.Linear(hidden, n_out)

        def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, W, F) -> (B, n_out)
            if self.kind == "gru":
                h, _ = self.gru(x)
            elif self.kind == "transformer":
                h = self.encoder(self.embed(x) + self.pos[:, -x.shape[1]:])
            else:
                h, _ = self.gru(x)
                h = self.encoder(h)
            return self.out(h[:, -1])

    return Head()


class _SequencePatientModel(PatientModel):
    """Shared fit/predict/save of the torch sequence models.

    Training runs ``epochs`` passes of Adam on the MSE. With ``patience`` (default None: all
    ``epochs``, the short fixed schedule) a seeded ``val_fraction`` of the training *cases*
    (the ``groups`` of :meth:`~vdmadrl.sim.base.PatientModel.fit_pairs`) is held out: after
    each epoch the validation MSE is measured, training stops once it has not improved for
    ``patience`` epochs, and the weights of the best epoch are kept (``val_curve_``,
    ``best_epoch_``; ``epochs_run_`` counts the epochs trained). The held-out cases are not
    trained on.
    """

    kind: ClassVar[str] = ""
    uses_groups: ClassVar[bool] = True

    def __init__(self, *, window: int = 10, hidden: int = 64, n_layers: int = 2,
                 n_heads: int = 4, dropout: float = 0.0, epochs: int = 10,
                 batch_size: int = 256, lr: float = 1e-3, weight_decay: float = 0.0,
                 max_train_rows: int | None = None, patience: int | None = None,
                 val_fraction: float = 0.1, target: str = "delta",
                 feature_set: str = "dose", random_state: int | None = None) -> None:
        self.patience = patience
        self.val_fraction = val_fraction
        self.window = window
        self.hidden = hidden
        self.n_layers = n_layers
        self.n_heads = n_heads
        self.dropout = dropout
        self.epochs = epochs
        self.batch_size = batch_size
        self.lr = lr
        self.weight_decay = weight_decay
        self.max_train_rows = max_train_rows
        self.target = target
        self.feature_set = feature_set
        self.random_state = random_state

    def _network(self) -> Any:
        fs = self._feature_set()
        return _build_network(self.kind, fs.n_inputs, fs.n_outputs, self.window, self.hidden,
                              self.n_layers, self.n_heads, self.dropout)

    # The network's class is local to _build_network (torch is imported on first use), so
    # pickle cannot name it: a pickle carries its weights and unpickling rebuilds it.
    def __getstate__(self) -> dict[str, Any]:
        state = super().__getstate__()
        if "network_" in state:
            state = {**state, "network_": self.network_.state_dict()}
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        weights = state.get("network_")
        super().__setstate__(state)
        if weights is not None:
            net = self._network()
            net.load_state_dict(weights, strict=True)
            net.eval()
            self.network_ = net

    def _fit(self, X: np.ndarray, Y: np.ndarray, groups: np.ndarray | None = None) -> None:
        import torch

        if self.window < 1 or self.epochs < 1:
            raise ValueError("window and epochs must be >= 1")
        if self.patience is not None and self.patience < 1:
            raise ValueError(f"patience must be >= 1 or None, got {self.patience}")
        W = self._windows(X)
        val = None
        if self.patience is not None:
            if groups is None:
                raise ValueError(f"{self.name}: patience needs the training cases to hold some "
                                 "out; fit with fit_pairs(pairs) (or fit(..., groups=caseids))")
            held = _held_out_cases(np.asarray(groups), self.val_fraction, self.random_state)
            val, (W, Y) = (W[held], Y[held]), (W[~held], Y[~held])
            log.info("%s: %d windows of %d held-out cases for early stopping", self.name,
                     len(val[0]), np.unique(np.asarray(groups)[held]).size)
        W, Y = _subsample_rows(self.name, W, Y, self.max_train_rows, self.random_state,
                               what="windows")
        self.n_train_rows_ = len(W)
        rows = W.reshape(-1, W.shape[-1])
        self.x_mean_ = rows.mean(axis=0).astype(np.float64)
        self.x_scale_ = np.where(rows.std(axis=0) > 1e-12, rows.std(axis=0), 1.0)
        self.y_mean_ = Y.mean(axis=0)
        self.y_scale_ = np.where(Y.std(axis=0) > 1e-12, Y.std(axis=0), 1.0)
        seed = 0 if self.random_state is None else int(self.random_state)
        torch.manual_seed(seed)
        gen = torch.Generator().manual_seed(seed)
        net = self._network()
        xt = torch.from_numpy(((W - self.x_mean_) / self.x_scale_).astype(np.float32))
        yt = torch.from_numpy(((Y - self.y_mean_) / self.y_scale_).astype(np.float32))
        opt = torch.optim.Adam(net.parameters(), lr=self.lr, weight_decay=self.weight_decay)
        self.loss_curve_, self.val_curve_ = [], []
        self.best_epoch_, best, best_state = None, np.inf, None
        if val is not None:
            xv = torch.from_numpy(((val[0] - self.x_mean_) / self.x_scale_).astype(np.float32))
            yv = torch.from_numpy(((val[1] - self.y_mean_) / self.y_scale_).astype(np.float32))
        t0 = time.perf_counter()
        net.train()
        for epoch in range(self.epochs):
            perm = torch.randperm(len(xt), generator=gen)
            total = 0.0
            for s in range(0, len(xt), self.batch_size):
                b = perm[s : s + self.batch_size]
                opt.zero_grad()
                loss = torch.nn.functional.mse_loss(net(xt[b]), yt[b])
                loss.backward()
                opt.step()
                total += float(loss.detach()) * len(b)
            self.loss_curve_.append(total / len(xt))
            log.info("%s epoch %d/%d: train MSE %.4f (%.0f s)", self.name, epoch + 1,
                     self.epochs, self.loss_curve_[-1], time.perf_counter() - t0)
            if val is None:
                continue
            net.eval()
            with torch.no_grad():
                mse = sum(float(torch.nn.functional.mse_loss(net(xv[s:s + 4096]), yv[s:s + 4096],
                                                             reduction="sum"))
                          for s in range(0, len(xv), 4096)) / max(yv.numel(), 1)
            net.train()
            self.val_curve_.append(mse)
            if mse < best:
                best, self.best_epoch_ = mse, epoch + 1
                best_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
            elif epoch + 1 - self.best_epoch_ >= self.patience:
                log.info("%s: stopped after epoch %d, best validation MSE %.4f at epoch %d",
                         self.name, epoch + 1, best, self.best_epoch_)
                break
        self.epochs_run_ = len(self.loss_curve_)
        if best_state is not None:
            net.load_state_dict(best_state)
        net.eval()
        self.network_ = net

    def _predict(self, X: np.ndarray) -> np.ndarray:
        import torch

        W = self._windows(X)
        xt = torch.from_numpy(((W - self.x_mean_) / self.x_scale_).astype(np.float32))
        out = []
        with torch.no_grad():
            for s in range(0, len(xt), 4096):
                out.append(self.network_(xt[s : s + 4096]).numpy())
        return np.concatenate(out).astype(np.float64) * self.y_scale_ + self.y_mean_

    def _save_payload(self, directory: Path) -> dict[str, Any]:
        state = {k: v.detach().cpu().numpy() for k, v in self.network_.state_dict().items()}
        with atomic_path(directory / "weights.npz") as tmp:
            np.savez(tmp, **state)
        return {"payload": "weights.npz", "x_mean": self.x_mean_.tolist(),
                "x_scale": self.x_scale_.tolist(), "y_mean": self.y_mean_.tolist(),
                "y_scale": self.y_scale_.tolist(), "loss_curve": self.loss_curve_,
                "val_curve": self.val_curve_, "best_epoch": self.best_epoch_,
                "n_train_rows": self.n_train_rows_}

    def _load_payload(self, directory: Path, meta: dict[str, Any]) -> None:
        import torch

        net = self._network()
        state = {k: torch.from_numpy(v) for k, v in
                 load_npz(directory / meta["payload"], what="network weights file").items()}
        net.load_state_dict(state, strict=True)
        net.eval()
        self.network_ = net
        for k in ("x_mean", "x_scale", "y_mean", "y_scale"):
            setattr(self, k + "_", np.asarray(meta[k]))
        self.loss_curve_ = list(meta["loss_curve"])
        self.val_curve_ = list(meta.get("val_curve", []))  # models saved before patience
        self.best_epoch_ = meta.get("best_epoch")
        self.epochs_run_ = len(self.loss_curve_)
        self.n_train_rows_ = meta["n_train_rows"]


class GRUPatientModel(_SequencePatientModel):
    """A GRU over the last ``window`` steps (``n_layers`` layers of ``hidden`` units)."""

    name = "gru"
    kind = "gru"


class TransformerPatientModel(_SequencePatientModel):
    """A Transformer encoder over the last ``window`` steps (``n_layers`` layers, ``n_heads``
    heads, model width ``hidden``, learned positional embedding)."""

    name = "transformer"
    kind = "transformer"


class GRUTransformerPatientModel(_SequencePatientModel):
    """A one-layer GRU whose outputs feed a Transformer encoder of ``n_layers`` layers."""

    name = "gru_trans"
    kind = "gru_trans"


# ---------------------------------------------------------------------------------------------
# PK/PD
# ---------------------------------------------------------------------------------------------

# X is the state (STATE order) followed by the step's doses (make_inputs, feature set "dose")
_CONC_IN_X = [STATE_INDEX[n] for n in PUMP_SIGNALS]
_DOSES_IN_X = [len(STATE), len(STATE) + 1]
_OUT = {n: NEXT_STATE.index(n) for n in ("bis", *PUMP_SIGNALS)}


class PKPDPatientModel(PatientModel):
    """Nominal pump PK (CP, CE) plus a fitted Greco BIS surface; predicts BIS, CP, CE only.

    PK: :class:`NominalPump` of ``ppf_model``/``rftn_model`` on each row's covariates. The
    central amount and the effect site come from the row's CP and CE; the peripheral
    compartments, which ``X`` does not contain, come from the model's own simulation when
    stepping along a case (:meth:`advance`, used by the env and the comparison: the model is
    *stateful*) and are assumed equilibrated with the plasma (peripheral concentration = CP)
    for a single row given to :meth:`predict`.

    PD: BIS(t+1) = :func:`vdmadrl.physiology.pd.greco_bis` (CE_p(t+1), CE_r(t+1)) with E0,
    Emax, C50p, C50r, gamma and beta fitted by least squares on the training rows' recorded
    next CE and BIS (at most ``max_train_rows`` rows).
    """

    name = "pkpd"
    predicts = ("bis", "ppf_cp", "ppf_ce", "rftn_cp", "rftn_ce")
    stateful = True

    def __init__(self, *, ppf_model: str = "schnider", rftn_model: str = "minto",
                 max_train_rows: int | None = 200_000, feature_set: str = "dose",
                 random_state: int | None = None) -> None:
        self.ppf_model = ppf_model
        self.rftn_model = rftn_model
        self.max_train_rows = max_train_rows
        self.feature_set = feature_set
        self.random_state = random_state

    def _fit(self, X: np.ndarray, Y: np.ndarray) -> None:
        from scipy.optimize import least_squares

        if self._feature_set().volume_input != "dose":
            raise ValueError("PKPDPatientModel needs feature_set='dose' (it reads the doses)")
        idx = _subsample(len(Y), self.max_train_rows, self.random_state)
        y = Y if idx is None else Y[idx]
        ce_p, ce_r, bis = y[:, _OUT["ppf_ce"]], y[:, _OUT["rftn_ce"]], y[:, _OUT["bis"]]
        # log-parametrize the positive parameters; start from Bouillon-like values
        x0 = np.array([np.log(95.0), np.log(0.7), np.log(4.0), np.log(20.0), np.log(2.0), 0.0])

        def resid(p: np.ndarray) -> np.ndarray:
            e0 = np.exp(p[0])
            return greco_bis(ce_p, ce_r, e0=e0, emax=e0 / (1.0 + np.exp(-p[1])),
                             c50p=np.exp(p[2]), c50r=np.exp(p[3]), gamma=np.exp(p[4]),
                             beta=p[5]) - bis

        # bounded far outside the published ranges (docs/references.md §P2: E0 85-100, C50p
        # 3.4-6.0 ug/mL, C50r 8.8-25 ng/mL, gamma 1.1-3.4, beta 0.12-2.13): unbounded, the
        # search on small synthetic sets wandered to values whose products overflow
        lo = np.array([np.log(40.0), -np.inf, np.log(0.1), np.log(0.1), np.log(0.2), -1.0])
        hi = np.array([np.log(120.0), np.inf, np.log(50.0), np.log(1000.0), np.log(20.0), 20.0])
        sol = least_squares(resid, x0, method="trf", loss="soft_l1", f_scale=10.0,
                            bounds=(lo, hi))
        p = sol.x
        e0 = float(np.exp(p[0]))
        self.pd_params_ = {"e0": e0, "emax": float(e0 / (1.0 + np.exp(-p[1]))),
                           "c50p": float(np.exp(p[2])), "c50r": float(np.exp(p[3])),
                           "gamma": float(np.exp(p[4])), "beta": float(p[5])}
        log.info("PK/PD: fitted BIS surface %s", self.pd_params_)

    def _pump(self) -> NominalPump:
        return NominalPump(self.ppf_model, self.rftn_model)

    def _pump_start(self, X: np.ndarray) -> PumpState:
        return self._pump().start(X[:, :4], X[:, _CONC_IN_X])

    def _step(self, state: PumpState, X: np.ndarray) -> np.ndarray:
        conc = self._pump().step(state, X[:, _CONC_IN_X],
                                 X[:, _DOSES_IN_X])
        y = np.full((len(X), len(NEXT_STATE)), np.nan)
        for k, name in enumerate(PUMP_SIGNALS):
            y[:, _OUT[name]] = conc[:, k]
        y[:, _OUT["bis"]] = greco_bis(conc[:, 1], conc[:, 3], **self.pd_params_)
        return y

    def _predict(self, X: np.ndarray) -> np.ndarray:
        X = self._rows(X).astype(np.float64)
        return self._step(self._pump_start(X), X)

    def begin(self, batch_size: int) -> Any:
        return None

    def advance(self, carry: Any, X: np.ndarray) -> tuple[np.ndarray, Any]:
        X = self._check_X(X, self.feature_set_).astype(np.float64)
        state = self._pump_start(X) if carry is None else carry
        return self._step(state, X), state

    def _save_payload(self, directory: Path) -> dict[str, Any]:
        return {"pd_params": self.pd_params_}

    def _load_payload(self, directory: Path, meta: dict[str, Any]) -> None:
        self.pd_params_ = {k: float(v) for k, v in meta["pd_params"].items()}
