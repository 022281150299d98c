"""Fitted Q evaluation (Le, Voloshin & Yue, ICML 2019, arXiv:1903.08738) with averagers:
:func:`fqe_tabular` (a cell per logged state-action) and :func:`fqe` (a fixed-structure
extra-trees partition over ``(s, l, a)``); :class:`FQEResult` carries the support
diagnostics that every estimate must be read with. See :mod:`vdmadrl.eval.ope`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numba
import numpy as np

from vdmadrl.eval.ope.logged import (
    Horizon,
    TargetPolicy,
    _case_horizons,
    _check_horizon,
    _discount_sum,
    _Logged,
    _logged,
    _target,
)

__all__ = ["FQEResult", "TreePartition", "fit_tree_partition", "fqe", "fqe_tabular"]

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class FQEResult:
    """An FQE estimate.

    Attributes:
        value: mean over cases of the estimated return ``sum_{t < H_c} gamma^t r_t`` of the
            target policy from the case's first state (CR's units with ``gamma = 1``).
        per_step: mean over cases of ``values / sum_{t < H_c} gamma^t`` (reward per step).
        values: (n_cases,) per-case estimates, in ``caseid`` order.
        caseid: (n_cases,) the cases.
        horizons: (n_cases,) H_c (float, ``inf`` for the infinite horizon).
        gamma: the discount.
        n_iterations: backups run.
        converged: False only when an infinite-horizon run hit ``max_iter``.
        n_transitions: logged transitions used.
        n_unsupported: transitions whose ``(s', pi(s'))``, and cases whose ``(s_0,
            pi(s_0))``, have no data (tabular only; the values that depend on them are NaN:
            FQE has nothing to regress there).
        policy_match: fraction of transitions whose logged action is ``pi``'s.
        support: fraction of the backups' queries ``(s', pi(s'))`` (and of the cases'
            ``(s_0, pi(s_0))``) that land in a cell where the data hold ``pi``'s joint
            action, averaged over the trees (tabular: the cell itself was logged). Low
            support means the estimate is borrowed from other doses: do not trust it.
        init_support: the same over the cases' first queries only (e.g. no infusion at
            an awake first state, which the records never show after step 0).
        method: the regressor, e.g. ``"tabular"`` or ``"extra_trees(20, leaf 5)"``.
    """

    value: float
    per_step: float
    values: np.ndarray
    caseid: np.ndarray
    horizons: np.ndarray
    gamma: float
    n_iterations: int
    converged: bool
    n_transitions: int
    n_unsupported: int
    policy_match: float
    support: float
    init_support: float
    method: str



def _averager_fqe(
    train_cells: np.ndarray, next_cells: np.ndarray, init_cells: np.ndarray,
    reward: np.ndarray, not_done: np.ndarray, gamma: float, horizons: np.ndarray,
    max_iter: int, tol: float,
) -> tuple[np.ndarray, int, bool]:
    """FQE with a fixed averager over M partitions of the data: ``Q(x) = (1/M) sum_m
    mu[cell_m(x)]``, ``mu_l`` = mean of the targets of the training points in cell l.

    Args:
        train_cells: (N, M) the cell of training point i in partition m (cell ids are
            global: each partition has its own).
        next_cells: (N, M) the same for the points ``(s'_i, pi(s'_i))``.
        init_cells: (n0, M) the same for the cases' ``(s_0, pi(s_0))``.
        reward, not_done: (N,).
        horizons: (n0,) backups per case (inf: iterate to convergence).

    Returns:
        (n0,) values, iterations run, converged.

    Each backup ``mu <- C (r + gamma * not_done * (A_next mu))``, with C the cell means of
    the training points and A_next the mean over partitions at the next points, is a
    gamma-contraction in the sup norm (C and A_next average), so for gamma < 1 the error
    after stopping is at most ``gamma / (1 - gamma) * max|dmu|``; iteration stops when that
    bound is below ``tol``. Cells with no training point get NaN and make every value that
    reaches them NaN.

    The backups run in :func:`_backups` (numba): each is two passes over the N x M cell
    ids, a scatter-add of the targets into their cells and a gather at the next points,
    partition by partition so that one partition's cell sums stay in cache. The obvious
    form, two scipy sparse products per backup, gives the same values to rounding and makes
    a policy's FQE 3.1x slower at the paper's size (``benchmarks/ope.py``: 17.8 s against
    5.7 s at 38,531 transitions, 100 trees, 499 backups).
    """
    # renumber the cells that occur (a tree's internal nodes never do) densely, so the
    # means that one backup reads are packed together
    ids = np.concatenate([train_cells.ravel(), next_cells.ravel(), init_cells.ravel()])
    used = np.zeros(int(ids.max()) + 1 if ids.size else 0, bool)
    used[ids] = True
    dense = np.cumsum(used) - 1
    n_cells = int(used.sum())
    train, nxt, init = (np.ascontiguousarray(dense[c].T, dtype=np.int32)
                        for c in (train_cells, next_cells, init_cells))
    count = np.bincount(train.ravel(), minlength=n_cells).astype(np.float64)
    # partition m's cells are the ids [block[m], block[m + 1]) (ids are numbered partition
    # by partition)
    lo = np.minimum(np.minimum(train.min(axis=1), nxt.min(axis=1)), init.min(axis=1))
    block = np.append(lo, n_cells).astype(np.int64)
    if np.any(np.diff(block) < 0) or block[0] != 0:
        raise ValueError("the cells must be numbered partition by partition")
    finite = np.isfinite(horizons)
    n_iter = int(horizons[finite].max()) if finite.all() and finite.size else max_iter
    h_int = np.where(finite, horizons, -1.0).astype(np.int64)
    values, h, converged = _backups(
        train, count, block, nxt, init, np.asarray(reward, np.float64), np.asarray(not_done) > 0,
        float(gamma), h_int, n_iter, bool(finite.all()), float(tol))
    if not converged:
        log.warning("FQE: no convergence in %d iterations (gamma %.4g)", max_iter, gamma)
    return values, h, converged


@numba.njit(cache=True, nogil=True)
def _gather_mean(mu: np.ndarray, cells_t: np.ndarray, out: np.ndarray) -> None:
    """``out[i] = mean_m mu[cells_t[m, i]]``, partition by partition."""
    m, n = cells_t.shape
    out[:] = 0.0
    for t in range(m):
        for i in range(n):
            out[i] += mu[cells_t[t, i]]
    out /= m


@numba.njit(cache=True, nogil=True)
def _backups(train_t, count, block, next_t, init_t, reward, cont, gamma, horizons, n_iter,
             finite, tol):
    """The backups of :func:`_averager_fqe`: ``train_t``, ``next_t`` / ``init_t`` (M, N) /
    (M, n0) the cells of the training, next and initial points, partition m's cells the ids
    ``[block[m], block[m + 1])``, ``count`` (n_cells,) the training points per cell,
    ``horizons`` (n0,) the finite horizons (-1: infinite, with ``finite`` False). Returns
    (values, iterations, converged)."""
    n_cells, n, n0 = count.size, reward.size, init_t.shape[1]
    mu = np.zeros(n_cells)
    mu_new = np.empty(n_cells)
    q = np.zeros(n)
    y = np.empty(n)
    at_init = np.empty(n0)
    values = np.full(n0, np.nan)
    h = 0
    converged = finite
    for h in range(1, n_iter + 1):
        for i in range(n):
            y[i] = reward[i] + gamma * q[i] if cont[i] else reward[i] + gamma * 0.0
        for t in range(train_t.shape[0]):  # one partition's block at a time, in cache
            mu_new[block[t]:block[t + 1]] = 0.0
            for i in range(n):
                mu_new[train_t[t, i]] += y[i]
            for c in range(block[t], block[t + 1]):
                mu_new[c] = mu_new[c] / count[c] if count[c] > 0 else np.nan
        _gather_mean(mu_new, next_t, q)
        done = False
        for j in range(n0):
            if horizons[j] == h:
                done = True
        if done:
            _gather_mean(mu_new, init_t, at_init)
            for j in range(n0):
                if horizons[j] == h:
                    values[j] = at_init[j]
        if not finite:
            delta = 0.0
            for c in range(n_cells):
                d = abs(mu_new[c] - mu[c])
                if d > delta:  # False for NaN, as nanmax skips it
                    delta = d
            mu, mu_new = mu_new, mu
            if gamma / (1.0 - gamma) * delta <= tol:
                converged = True
                break
        else:
            mu, mu_new = mu_new, mu
    if not finite:
        _gather_mean(mu, init_t, at_init)
        for j in range(n0):
            if horizons[j] < 0:
                values[j] = at_init[j]
    return values, h, converged


def _result(d: _Logged, values: np.ndarray, horizons: np.ndarray, gamma: float, n_iter: int,
            converged: bool, n_unsupported: int, match: float,
            support: tuple[float, float], method: str) -> FQEResult:
    per_step = values / _discount_sum(gamma, horizons)
    return FQEResult(
        value=float(values.mean()), per_step=float(per_step.mean()), values=values,
        caseid=d.caseid[d.first_row], horizons=horizons, gamma=gamma, n_iterations=n_iter,
        converged=converged, n_transitions=len(d.reward), n_unsupported=n_unsupported,
        policy_match=match, support=support[0], init_support=support[1], method=method)


def _policy_inputs(d: _Logged, pi: TargetPolicy) -> tuple[np.ndarray, np.ndarray, float]:
    """``pi(s', l' = a)`` for every transition, ``pi(s_0, l_0)`` per case, and the fraction
    of logged actions equal to ``pi(s, l)``."""
    a_next = pi(d.next_state, d.actions)
    a_here = pi(d.state, d.last_actions)
    a_init = a_here[d.first_row]
    match = float(np.mean(np.all(a_here == d.actions, axis=1)))
    return a_next, a_init, match


def fqe_tabular(
    transitions: Any, policy: Any, *, gamma: float = 1.0, horizon: Horizon = "case",
    max_iter: int = 100_000, tol: float = 1e-9,
) -> FQEResult:
    """Tabular FQE: every distinct (state row, joint action) is its own cell.

    The regression of each backup is the mean target per cell, so the fixed point is the
    value of ``pi`` in the maximum-likelihood (certainty-equivalence) MDP of the data, and
    it equals the exact value when the data's transition frequencies are the true ones. The
    state must be Markov on its own (the previous levels are not part of the cell). For
    known-answer tests and small discrete problems; the patient data need :func:`fqe`.

    Args:
        transitions: logged transitions (module docstring).
        policy: the target policy (:func:`as_target_policy` accepts it).
        gamma: discount in [0, 1].
        horizon: ``"case"``, an int or ``None`` (:data:`Horizon`).
        max_iter, tol: for ``horizon=None`` (absolute tolerance on the values).

    Returns:
        :class:`FQEResult`; NaN values where ``pi`` reaches a state-action without data
        (``n_unsupported`` counts those transitions).
    """
    _check_horizon(gamma, horizon)
    d, pi = _logged(transitions), _target(policy)
    a_next, a_init, match = _policy_inputs(d, pi)
    keys = np.vstack([
        np.hstack([d.state, d.actions]),
        np.hstack([d.next_state, a_next]),
        np.hstack([d.state[d.first_row], a_init]),
    ]).astype(np.float64)
    _, ids = np.unique(keys, axis=0, return_inverse=True)
    ids = ids.ravel()
    n = len(d.reward)
    train, nxt, init = ids[:n], ids[n:2 * n], ids[2 * n:]
    n_cells = int(ids.max()) + 1
    seen = np.zeros(n_cells, bool)
    seen[train] = True
    not_done = (~d.terminated).astype(np.float64)
    queried = np.r_[seen[nxt][not_done > 0], seen[init]]
    n_unsupported = int(np.sum(~queried))
    horizons = _case_horizons(d, horizon)
    values, n_iter, conv = _averager_fqe(
        train[:, None], nxt[:, None], init[:, None], d.reward, not_done, gamma, horizons,
        max_iter, tol)
    return _result(d, values, horizons, gamma, n_iter, conv, n_unsupported, match,
                   (float(queried.mean()), float(seen[init].mean())), "tabular")


@dataclass(frozen=True, eq=False)
class TreePartition:
    """The fixed extra-trees structure of :func:`fqe`, grown once from logged transitions.

    It depends on the data and the seed only, not on the target policy, so one partition
    serves every policy evaluated on the same transitions (:func:`fit_tree_partition`);
    :func:`fqe` with it gives exactly what :func:`fqe` grows itself with the same settings.

    Attributes:
        forest: the fitted :class:`sklearn.ensemble.ExtraTreesRegressor`.
        offsets: (M + 1,) first cell id of each tree (cells numbered across trees).
        leaf_train: (N, M) the cell of every logged ``(s, l, a)`` in each tree.
        fingerprint: a digest of the features it was grown on (checked by :func:`fqe`).
        method: e.g. ``"extra_trees(20, leaf 5)"``.
    """

    forest: Any
    offsets: np.ndarray
    leaf_train: np.ndarray
    fingerprint: str
    method: str

    @property
    def n_cells(self) -> int:
        return int(self.offsets[-1])

    def cells(self, x: np.ndarray) -> np.ndarray:
        """(n, M) cell ids of the feature rows ``x`` (n, S + 2 n_agents)."""
        return self.forest.apply(x) + self.offsets[:-1][None, :]


def _features(d: _Logged) -> np.ndarray:
    return np.hstack([d.state, d.last_actions, d.actions]).astype(np.float32)


def _fingerprint(x: np.ndarray) -> str:
    import hashlib

    return hashlib.sha256(np.ascontiguousarray(x).tobytes()).hexdigest()[:16]


def fit_tree_partition(transitions: Any, *, n_trees: int = 20, min_samples_leaf: int = 5,
                       random_state: int = 0, n_jobs: int | None = 1) -> TreePartition:
    """Grow :func:`fqe`'s tree structure on ``transitions`` (see :func:`fqe` for what the
    trees predict and why); pass it as ``fqe(..., partition=...)`` to evaluate several
    policies on the same data without growing it again."""
    from sklearn.ensemble import ExtraTreesRegressor

    d = transitions if isinstance(transitions, _Logged) else _logged(transitions)
    x = _features(d)
    delta = (d.next_state - d.state).astype(np.float64)
    delta = delta[:, delta.std(axis=0) > 0]
    delta = delta / delta.std(axis=0) if delta.size else delta
    r_sd = d.reward.std()
    r_col = (d.reward / r_sd if r_sd > 0 else d.reward) * np.sqrt(max(delta.shape[1], 1))
    y = np.column_stack([r_col, delta])
    forest = ExtraTreesRegressor(n_estimators=n_trees, min_samples_leaf=min_samples_leaf,
                                 max_features=1.0, random_state=random_state, n_jobs=n_jobs)
    forest.fit(x, y if y.shape[1] > 1 else y.ravel())
    offsets = np.cumsum([0] + [e.tree_.node_count for e in forest.estimators_])
    return TreePartition(forest=forest, offsets=offsets,
                         leaf_train=forest.apply(x) + offsets[:-1][None, :],
                         fingerprint=_fingerprint(x),
                         method=f"extra_trees({n_trees}, leaf {min_samples_leaf})")


def fqe(
    transitions: Any, policy: Any, *, gamma: float = 1.0, horizon: Horizon = "case",
    n_trees: int = 20, min_samples_leaf: int = 5, max_iter: int = 20_000, tol: float = 1e-6,
    random_state: int = 0, n_jobs: int | None = 1, partition: TreePartition | None = None,
) -> FQEResult:
    """FQE with a fixed-structure extra-trees averager over ``(s, l, a)``.

    The regressor: ``n_trees`` extremely randomised trees (Geurts, Ernst & Wehenkel, Mach
    Learn 63:3, 2006; :class:`sklearn.ensemble.ExtraTreesRegressor`, every feature tried at
    each split) on the features ``[state, last_actions, actions]`` (levels as numbers: they
    are ordered doses). The trees are grown **once** and their structure kept for every
    backup; each backup only refreshes the leaf means. A fixed partition makes the fitted
    iteration a kernel averager, which converges (Ernst, Geurts & Wehenkel, JMLR 6:503,
    2005, who get the same guarantee from totally randomised trees; Gordon 1995), and
    makes a backup two sparse products instead of a forest fit, so the hundreds of backups
    of a finite horizon take seconds. The structure is grown to predict, from ``(s, l,
    a)``, the reward and the state change ``s' - s`` (each column standardised, the reward
    given as much weight as all state columns together): the two things a Bellman backup
    of *any* policy depends on, so leaves separate the actions that change the next state
    or the reward, with no reference to the behaviour policy's returns.

    Extrapolation: a leaf covers neighbouring states and doses, so ``Q(s', pi(s'))`` for a
    dose the clinicians never gave near ``s'`` is borrowed from the doses they did give
    there, and so is the next state (and with it the previous level ``pi`` sees next).
    ``support`` and ``init_support`` measure this; read them with every estimate. On the
    toy cohort (:func:`vdmadrl.sim.toy.toy_dataset`, 300 cases of 150 steps, an induction
    bolus at steps 0-1) a policy that never infuses got 0.35 per step, with support 0.44
    and init_support 0.16, where its true value is about 0.08 (BIS stays near 95 without
    drug): the number is wrong and the diagnostics say so.

    Like any FQE it assumes the logged dynamics are stationary given ``(s, l, a)`` (the
    time in the case matters only through the state).

    Args:
        transitions: logged transitions (module docstring), e.g. the training split's
            :func:`~vdmadrl.sim.spaces.transitions_from_dataset` (or the test split's, to
            evaluate on held-out patients).
        policy: the target policy (:func:`as_target_policy` accepts it).
        gamma: discount in [0, 1] (1: CR's undiscounted sum).
        horizon: ``"case"`` (each case for its own T_c, the default), an int H, or ``None``
            (infinite, needs gamma < 1).
        n_trees, min_samples_leaf: the ensemble (more trees: smoother; larger leaves: less
            variance, more bias toward the logged actions' values: on the continuous test
            problem of ``tests/eval/test_ope.py`` leaves of 5, 10, 20 gave -0.2 %, -1 %,
            -2 % with 500 cases).
        max_iter, tol: for ``horizon=None`` (absolute tolerance on the values).
        random_state, n_jobs: for the tree fit.
        partition: a structure already grown on these transitions
            (:func:`fit_tree_partition`); ``n_trees``, ``min_samples_leaf``,
            ``random_state`` and ``n_jobs`` are then those it was grown with.

    Returns:
        :class:`FQEResult`.
    """
    _check_horizon(gamma, horizon)
    d, pi = _logged(transitions), _target(policy)
    if partition is None:
        partition = fit_tree_partition(d, n_trees=n_trees, min_samples_leaf=min_samples_leaf,
                                       random_state=random_state, n_jobs=n_jobs)
    elif partition.fingerprint != _fingerprint(_features(d)):
        raise ValueError("the partition was grown on other transitions")
    a_next, a_init, match = _policy_inputs(d, pi)
    x_next = np.hstack([d.next_state, d.actions, a_next]).astype(np.float32)
    x_init = np.hstack([d.state[d.first_row], d.last_actions[d.first_row],
                        a_init]).astype(np.float32)
    n_cells = partition.n_cells
    leaf = [partition.leaf_train, partition.cells(x_next), partition.cells(x_init)]
    not_done = (~d.terminated).astype(np.float64)
    support = _tree_support(leaf, (d.actions, a_next, a_init), n_cells, not_done > 0)
    horizons = _case_horizons(d, horizon)
    values, n_iter, conv = _averager_fqe(*leaf, d.reward, not_done, gamma, horizons,
                                         max_iter, tol)
    return _result(d, values, horizons, gamma, n_iter, conv, 0, match, support,
                   partition.method)


def _tree_support(leaf: list[np.ndarray], actions: tuple[np.ndarray, ...], n_cells: int,
                  cont: np.ndarray) -> tuple[float, float]:
    """Mean (all queries; initial ones only) over queries and trees of 1[the query's leaf holds a logged row with the
    query's joint action]. ``leaf``: cell ids (n, M) of the training, next and initial
    points; ``actions``: their joint actions (n, n_agents); ``cont``: (N,) not terminated."""
    _, jid = np.unique(np.vstack(actions), axis=0, return_inverse=True)
    jid = jid.ravel()
    n_train, n_next = len(actions[0]), len(actions[1])
    j_train, j_next, j_init = np.split(jid, [n_train, n_train + n_next])
    present = np.zeros((n_cells, int(jid.max()) + 1), bool)
    present[leaf[0], j_train[:, None]] = True
    hit_next = present[leaf[1], j_next[:, None]].mean(axis=1)[cont]
    hit_init = present[leaf[2], j_init[:, None]].mean(axis=1)
    return float(np.r_[hit_next, hit_init].mean()), float(hit_init.mean())

