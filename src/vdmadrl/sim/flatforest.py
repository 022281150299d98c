"""Fast inference for a fitted scikit-learn regression forest: flat arrays + numba.

A fitted ``RandomForestRegressor`` (or a single ``DecisionTreeRegressor``) is compiled into

* ``nodes`` (M, 4) int32, one 16-byte row per node of all trees (so a node is one cache-line
  access): ``[feature, threshold bits, left, right]`` for a split, where ``threshold bits`` is
  the float32 threshold reinterpreted as int32, and ``left``/``right`` are absolute row
  indices; a leaf is ``[0, +inf bits, self, leaf row]``: it compares true and loops to itself,
  and ``right`` points at its row of ``values``;
* ``values`` (L, n_outputs) float64, the leaf means (``tree_.value``);
* ``roots`` (T,) int64 the root row of each tree, and ``depths`` (T,) int64 each tree's depth.

Thresholds as sklearn compares them: sklearn casts ``X`` to float32 and tests
``x <= threshold`` with a float64 threshold. For a float32 ``x`` that equals
``x <= t32`` where ``t32`` is the largest float32 not above the float64 threshold, which is
what is stored; the traversal therefore takes the same branch as sklearn for every input, and
predictions agree up to the float64 summation of the leaf values (<1e-12 relative).

Traversal (:func:`_predict_forest`): trees in the outer loop, so a tree's upper levels stay in
cache across the batch; inside a tree, ``group`` samples (default 64) walk in lock-step for
exactly ``depth`` levels (leaves loop to themselves), and each sample's next node is
software-prefetched as soon as it is known, so the cache misses of the group overlap instead
of queueing; the leaf rows are prefetched before they are summed. The arrays live in memory
backed by transparent huge pages where Linux allows it (``madvise(MADV_HUGEPAGE)``): a
250 MB forest then needs ~125 TLB entries instead of ~60k, and the page walks that limit
overlapping misses mostly disappear. Measured with ``benchmarks/env_throughput.py`` on the 100-tree, 240k-row toy forest (4.85M
nodes, 252 MB) on this 2-core VM, one core, B = 512: sklearn ``predict`` 10.5k rows/s, this
traversal 83k rows/s (B = 64: 4.7k vs 80k; one patient at a time with sklearn: 159 steps/s).
On the loaded machine, in CPU time, the same kernel without prefetch and huge pages gave
36k/s and with both 72k/s.
Compiled lazily on the first call; ``cache=True`` keeps the machine code between processes.

Format on disk (:meth:`FlatForest.save`): one ``.npz`` (no pickles; loaded with
``allow_pickle=False``) holding ``nodes``, ``values``, ``roots``, ``depths`` and ``meta``, a
UTF-8 JSON document as a uint8 array with ``format`` = ``"vdmadrl.flatforest"``,
``version``, ``n_features``, ``n_outputs``.
"""

from __future__ import annotations

import ctypes
import json
import logging
import mmap
from pathlib import Path
from typing import Any

import llvmlite
import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

from vdmadrl.io import atomic_path, damaged, load_npz

__all__ = ["FlatForest"]

log = logging.getLogger(__name__)

FORMAT = "vdmadrl.flatforest"
VERSION = 1
_INF_BITS = np.array([np.inf], dtype=np.float32).view(np.int32)[0]


_PREFETCH = "llvm.prefetch.p0" if llvmlite.binding.llvm_version_info[0] >= 15 else "llvm.prefetch.p0i8"
_HUGE_PAGE = 2 << 20


@intrinsic
def _prefetch_row(typingctx, arr, row):  # pragma: no cover - compiled
    """Prefetch the cache line holding ``arr[row, 0]`` (a hint; never faults)."""
    sig = types.void(arr, row)

    def codegen(context, builder, signature, args):
        aryty = signature.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        i = context.cast(builder, args[1], signature.args[1], types.intp)
        ptr = cgutils.get_item_pointer2(
            context, builder, data=ary.data, shape=cgutils.unpack_tuple(builder, ary.shape),
            strides=cgutils.unpack_tuple(builder, ary.strides), layout=aryty.layout,
            inds=[i, context.get_constant(types.intp, 0)])
        i8p = ir.IntType(8).as_pointer()
        i32 = ir.IntType(32)
        fn = cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(ir.VoidType(), [i8p, i32, i32, i32]), _PREFETCH)
        # read, high temporal locality, data cache
        builder.call(fn, [builder.bitcast(ptr, i8p), ir.Constant(i32, 0), ir.Constant(i32, 3),
                          ir.Constant(i32, 1)])
        return context.get_dummy_value()

    return sig, codegen


@numba.njit(cache=True, nogil=True)
def _predict_forest(x, nodes, thr, values, roots, depths, out, group):  # pragma: no cover
    n = x.shape[0]
    n_out = values.shape[1]
    n_trees = roots.shape[0]
    cur = np.empty(group, dtype=np.int64)
    for i in range(n):
        for k in range(n_out):
            out[i, k] = 0.0
    for t in range(n_trees):
        root = roots[t]
        depth = depths[t]
        for s0 in range(0, n, group):
            g = min(group, n - s0)
            for j in range(g):
                cur[j] = root
            for _ in range(depth):
                for j in range(g):
                    nd = cur[j]
                    if x[s0 + j, nodes[nd, 0]] <= thr[nd, 1]:
                        c = nodes[nd, 2]
                    else:
                        c = nodes[nd, 3]
                    cur[j] = c
                    _prefetch_row(nodes, c)
            for j in range(g):
                _prefetch_row(values, nodes[cur[j], 3])
            for j in range(g):
                leaf = nodes[cur[j], 3]
                for k in range(n_out):
                    out[s0 + j, k] += values[leaf, k]
    inv = 1.0 / n_trees
    for i in range(n):
        for k in range(n_out):
            out[i, k] *= inv


def _huge_page_copy(a: np.ndarray) -> np.ndarray:
    """A C-contiguous copy of ``a``, in transparent-huge-page memory where Linux allows it."""
    a = np.ascontiguousarray(a)
    if a.nbytes < 4 * _HUGE_PAGE or not hasattr(mmap, "MADV_HUGEPAGE"):
        return a.copy()
    try:
        size = (a.nbytes // _HUGE_PAGE + 2) * _HUGE_PAGE
        buf = mmap.mmap(-1, size, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)
        addr = ctypes.addressof(ctypes.c_char.from_buffer(buf))
        off = (-addr) % _HUGE_PAGE
        buf.madvise(mmap.MADV_HUGEPAGE, off, size - off)
        out = np.frombuffer(buf, dtype=a.dtype, count=a.size, offset=off).reshape(a.shape)
        out[...] = a
        return out
    except (OSError, ValueError, AttributeError) as e:  # pragma: no cover - platform
        log.debug("huge pages unavailable (%s); using ordinary memory", e)
        return a.copy()


def _threshold32(t64: np.ndarray) -> np.ndarray:
    """Largest float32 <= each float64 threshold (see the module docstring)."""
    t32 = t64.astype(np.float32)
    above = t32.astype(np.float64) > t64
    t32[above] = np.nextafter(t32[above], np.float32(-np.inf))
    return t32


class FlatForest:
    """A regression forest as flat arrays, with a numba traversal (see the module docstring).

    Build one with :meth:`from_sklearn`; :meth:`predict` matches the sklearn model's
    ``predict`` to float64 rounding. ``huge_pages=False`` keeps the arrays in ordinary memory.
    """

    def __init__(
        self,
        nodes: np.ndarray,
        values: np.ndarray,
        roots: np.ndarray,
        depths: np.ndarray,
        n_features: int,
        *,
        huge_pages: bool = True,
    ) -> None:
        nodes = np.ascontiguousarray(nodes, dtype=np.int32)
        values = np.ascontiguousarray(values, dtype=np.float64)
        roots = np.ascontiguousarray(roots, dtype=np.int64)
        depths = np.ascontiguousarray(depths, dtype=np.int64)
        if nodes.ndim != 2 or nodes.shape[1] != 4:
            raise ValueError(f"nodes must have shape (M, 4), got {nodes.shape}")
        if values.ndim != 2:
            raise ValueError(f"values must have shape (L, n_outputs), got {values.shape}")
        if roots.shape != depths.shape or roots.ndim != 1 or len(roots) == 0:
            raise ValueError("roots and depths must be non-empty (T,) arrays")
        m = len(nodes)
        if roots.min() < 0 or roots.max() >= m:
            raise ValueError("a root index is out of range")
        split = nodes[:, 2] != np.arange(m)
        if (nodes[split, 0].min(initial=0) < 0) or (nodes[split, 0].max(initial=0) >= n_features):
            raise ValueError("a split feature index is out of range")
        if nodes[:, 2].min() < 0 or nodes[:, 2].max() >= m:
            raise ValueError("a left child index is out of range")
        if nodes[split, 3].min(initial=0) < 0 or nodes[split, 3].max(initial=0) >= m:
            raise ValueError("a right child index is out of range")
        leaf_rows = nodes[~split, 3]
        if len(leaf_rows) and (leaf_rows.min() < 0 or leaf_rows.max() >= len(values)):
            raise ValueError("a leaf value index is out of range")
        if huge_pages:
            nodes, values = _huge_page_copy(nodes), _huge_page_copy(values)
        self.nodes = nodes
        self.values = values
        self.roots = roots
        self.depths = depths
        self.n_features = int(n_features)
        self._thr = nodes.view(np.float32)

    # ---- construction ----------------------------------------------------------------------

    @classmethod
    def from_sklearn(cls, estimator: Any) -> FlatForest:
        """Compile a fitted ``RandomForestRegressor``/``ExtraTreesRegressor`` or a single
        ``DecisionTreeRegressor`` (single- or multi-output)."""
        trees = getattr(estimator, "estimators_", None)
        if trees is None:
            trees = [estimator]
        if len(trees) == 0 or not hasattr(trees[0], "tree_"):
            raise ValueError("estimator is not a fitted sklearn tree or forest")
        node_blocks, value_blocks, roots, depths = [], [], [], []
        n_nodes_total = 0
        n_leaves_total = 0
        for est in trees:
            tr = est.tree_
            n = tr.node_count
            left = tr.children_left.astype(np.int64)
            right = tr.children_right.astype(np.int64)
            is_leaf = left == -1
            leaf_ids = np.flatnonzero(is_leaf)
            leaf_row = np.full(n, -1, dtype=np.int64)
            leaf_row[leaf_ids] = np.arange(len(leaf_ids)) + n_leaves_total
            block = np.empty((n, 4), dtype=np.int32)
            block[:, 0] = np.where(is_leaf, 0, tr.feature)
            thr = _threshold32(tr.threshold)
            thr[is_leaf] = np.inf
            block[:, 1] = thr.view(np.int32)
            own = np.arange(n, dtype=np.int64) + n_nodes_total
            block[:, 2] = np.where(is_leaf, own, left + n_nodes_total)
            block[:, 3] = np.where(is_leaf, leaf_row, right + n_nodes_total)
            node_blocks.append(block)
            value_blocks.append(tr.value[leaf_ids, :, 0].astype(np.float64))
            roots.append(n_nodes_total)
            depths.append(tr.max_depth)
            n_nodes_total += n
            n_leaves_total += len(leaf_ids)
        if n_nodes_total >= np.iinfo(np.int32).max:
            raise ValueError("forest too large for int32 node indices")
        return cls(
            nodes=np.concatenate(node_blocks),
            values=np.concatenate(value_blocks),
            roots=np.asarray(roots),
            depths=np.asarray(depths),
            n_features=int(trees[0].n_features_in_),
        )

    # ---- inference -------------------------------------------------------------------------

    @property
    def n_trees(self) -> int:
        return len(self.roots)

    @property
    def n_outputs(self) -> int:
        return int(self.values.shape[1])

    @property
    def n_nodes(self) -> int:
        return len(self.nodes)

    @property
    def nbytes(self) -> int:
        """Memory of the arrays, in bytes."""
        return int(self.nodes.nbytes + self.values.nbytes + self.roots.nbytes + self.depths.nbytes)

    def predict(self, X: np.ndarray, *, group: int = 64, out: np.ndarray | None = None) -> np.ndarray:
        """Mean of the trees' leaf values: (N, n_features) -> (N, n_outputs) float64.

        ``X`` is cast to float32, as sklearn does. ``group`` is the number of samples walked
        through a tree together. ``out`` may be a preallocated (N, n_outputs) float64 array.
        """
        x = np.ascontiguousarray(X, dtype=np.float32)
        if x.ndim != 2 or x.shape[1] != self.n_features:
            raise ValueError(f"X must have shape (N, {self.n_features}), got {np.shape(X)}")
        if not np.isfinite(x).all():
            raise ValueError("X contains NaN or infinite values")
        if group < 1:
            raise ValueError(f"group must be >= 1, got {group}")
        if out is None:
            out = np.empty((len(x), self.n_outputs), dtype=np.float64)
        elif out.shape != (len(x), self.n_outputs) or out.dtype != np.float64:
            raise ValueError(f"out must be a ({len(x)}, {self.n_outputs}) float64 array")
        if len(x):
            _predict_forest(x, self.nodes, self._thr, self.values, self.roots, self.depths,
                            out, int(group))
        return out

    # ---- persistence -----------------------------------------------------------------------

    def save(self, path: str | Path, *, meta: dict[str, Any] | None = None) -> Path:
        """Write the arrays to one ``.npz`` (see the module docstring); returns the path."""
        path = Path(path)
        doc = {"format": FORMAT, "version": VERSION, "n_features": self.n_features,
               "n_outputs": self.n_outputs, "n_trees": self.n_trees, **(meta or {})}
        blob = np.frombuffer(json.dumps(doc).encode("utf-8"), dtype=np.uint8)
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp, tmp.open("wb") as fh:
            np.savez(fh, nodes=self.nodes, values=self.values, roots=self.roots,
                     depths=self.depths, meta=blob)
        return path

    @classmethod
    def load(cls, path: str | Path) -> tuple[FlatForest, dict[str, Any]]:
        """Read a file written by :meth:`save`; returns ``(forest, meta)``. Never unpickles."""
        path = Path(path)
        z = load_npz(path, what=f"{FORMAT} file",
                     required=("nodes", "values", "roots", "depths", "meta"))
        try:
            meta = json.loads(z["meta"].tobytes().decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise damaged(path, f"{FORMAT} file", f"its meta is not JSON: {exc}") from None
        if not isinstance(meta, dict) or meta.get("format") != FORMAT or \
                meta.get("version") != VERSION:
            meta = meta if isinstance(meta, dict) else {}
            raise ValueError(
                f"{path}: format {meta.get('format')!r} version {meta.get('version')!r}, "
                f"expected {FORMAT!r} version {VERSION}"
            )
        try:
            forest = cls(z["nodes"], z["values"], z["roots"], z["depths"], meta["n_features"])
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise damaged(path, f"{FORMAT} file", exc) from None
        if forest.n_outputs != meta["n_outputs"]:
            raise ValueError(f"{path}: values have {forest.n_outputs} outputs, meta says "
                             f"{meta['n_outputs']}")
        return forest, meta
