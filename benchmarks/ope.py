"""Tree FQE's backups: the numba kernel vs two scipy sparse products per backup.

The evaluation's off-policy estimates run, for every policy, one FQE backup per step of the
longest test case (859 in the paper preset's General test split) over a 100-tree averager
of all test transitions (~37,000 at the paper's size). A backup is a cell mean of the
targets over each tree's leaves and a mean over the trees at the next points. Measured here
in one run, on the same logged transitions, partition and target policy:

* sparse (the obvious form, and the old code): ``mu = C @ y`` and ``q = A_next @ mu`` with
  scipy CSR matrices, C the row-normalised transpose of the training points' leaf
  indicators (weights 1/M), A_next the next points' (weights 1/M); NaN written into the
  cells without training points after each backup;
* kernel: :func:`vdmadrl.eval.ope.fitted_q.fqe` (``_backups``: the leaf ids renumbered
  densely, a scatter-add and a gather tree by tree, in numba).

The transitions are toy cases (:func:`vdmadrl.sim.toy.toy_dataset`, ``--cases`` of 200-500
steps), encoded with 5 levels as the simulator would. Both sides give the same values to
rounding (the largest relative difference is printed). Single-threaded.

    .venv/bin/python benchmarks/ope.py --cases 110
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from scipy import sparse  # noqa: E402

from vdmadrl.eval.ope.estimates import _LoggedDoses  # noqa: E402
from vdmadrl.eval.ope.fitted_q import _policy_inputs, fit_tree_partition, fqe  # noqa: E402
from vdmadrl.eval.ope.logged import _case_horizons, _logged, _target  # noqa: E402
from vdmadrl.sim.spaces import (  # noqa: E402
    fit_action_levels,
    fit_state_encoder,
    transitions_from_dataset,
)
from vdmadrl.sim.toy import toy_dataset  # noqa: E402


def _indicator(cells: np.ndarray, n_cells: int) -> sparse.csr_matrix:
    n, m = cells.shape
    rows = np.repeat(np.arange(n), m)
    return sparse.csr_matrix((np.full(n * m, 1.0 / m), (rows, cells.ravel())),
                             shape=(n, n_cells))


def sparse_fqe(train_cells, next_cells, init_cells, reward, not_done, gamma, horizons, n_cells):
    """The finite-horizon averager with two scipy sparse products per backup."""
    members, at_next, at_init = (_indicator(c, n_cells)
                                 for c in (train_cells, next_cells, init_cells))
    counts = np.asarray(members.sum(axis=0)).ravel()
    empty = counts == 0
    scale = np.where(empty, 0.0, 1.0 / np.where(empty, 1.0, counts))
    smoother = (sparse.diags(scale) @ members.T).tocsr()
    values = np.full(len(horizons), np.nan)
    q_next = np.zeros(members.shape[0])
    cont = not_done > 0
    for h in range(1, int(horizons.max()) + 1):
        mu = smoother @ (reward + gamma * np.where(cont, q_next, 0.0))
        mu[empty] = np.nan
        q_next = at_next @ mu
        done = horizons == h
        if done.any():
            values[done] = (at_init @ mu)[done]
    return values


def _time(fn):
    w, c = time.perf_counter(), time.process_time()
    out = fn()
    return time.perf_counter() - w, time.process_time() - c, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=110)
    ap.add_argument("--trees", type=int, default=100)
    args = ap.parse_args()
    df = toy_dataset(args.cases, (200, 500), seed=0)
    tr = transitions_from_dataset(df, fit_state_encoder(df, split=None), fit_action_levels(df, 5))
    d = _logged(tr)
    part = fit_tree_partition(tr, n_trees=args.trees, min_samples_leaf=5, random_state=0)
    policy = _LoggedDoses(tr.state, tr.last_actions, tr.actions)
    horizons = _case_horizons(d, "case")
    n_backups = int(horizons.max())
    print(f"tree FQE | {len(d.reward)} transitions, {d.n_cases} cases, {args.trees} trees, "
          f"{part.n_cells} tree nodes, {n_backups} backups")

    a_next, a_init, _ = _policy_inputs(d, _target(policy))
    x_next = np.hstack([d.next_state, d.actions, a_next]).astype(np.float32)
    x_init = np.hstack([d.state[d.first_row], d.last_actions[d.first_row],
                        a_init]).astype(np.float32)
    cells = (part.leaf_train, part.cells(x_next), part.cells(x_init))
    not_done = (~d.terminated).astype(np.float64)
    fqe(tr, policy, partition=part)  # warm-up: numba's compile (cached on disk after)
    ws, cs, ref = _time(lambda: sparse_fqe(*cells, d.reward, not_done, 1.0, horizons,
                                           part.n_cells))
    wk, ck, res = _time(lambda: fqe(tr, policy, partition=part))
    diff = float(np.max(np.abs(res.values - ref) / np.abs(ref)))
    same = bool(np.array_equal(res.values, ref, equal_nan=True))
    print(f"{'side':<8} {'s per policy':>13} {'ms per backup':>14}   (process CPU s)")
    print(f"{'sparse':<8} {ws:>13.2f} {1e3 * ws / n_backups:>14.2f}   ({cs:.2f})")
    print(f"{'kernel':<8} {wk:>13.2f} {1e3 * wk / n_backups:>14.2f}   ({ck:.2f}; the whole "
          f"fqe call, leaf lookups included)")
    print(f"ratio {ws / wk:.1f}x; values {'bit for bit the same' if same else f'differ by {diff:.1e} at most'}")


if __name__ == "__main__":
    main()
