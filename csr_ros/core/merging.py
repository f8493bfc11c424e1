"""M_CSR's merge: how a matched frame is written into the scene graph's node and edge rows.

Matched local nodes are averaged into their global node, unmatched ones appended as new nodes, and every
ordered local pair written as an edge (averaged when it exists, added when not).

Averaging (same rule for node scene features, node object features and edge features):
- "ema" (official CSR code): new = normalize((old + x) / 2), old the current normalised feature.
- "mean": the running SUM of the normalised observations is kept; the feature is normalize(sum), i.e. the
  direction of the arithmetic mean of all observations. The sums are stored (float64) and persisted.
- "first" freezes every feature at first sight: the No-Update baseline of the tracking evaluation.
If the combined vector has (near) zero norm (x exactly opposite to the feature), the feature falls back to
the latest observation x, because a zero vector has no direction.

A node's room-frame position and extent are the coordinate-wise median of its last POSITION_WINDOW valid
observations (robust to a stray depth reading).

Storage: node arrays and edge arrays are growable buffers (`RowStore`) with capacity doubling; edges are
sparse (a dict (u, v) -> row), so memory grows with the observed edges, not N^2.
"""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np

from csr_ros.core.local_graph import LocalGraph, edge_pairs

__all__ = [
    "AVERAGING_MODES",
    "POSITION_WINDOW",
    "RowStore",
    "edge_columns",
    "merge_edges",
    "merge_nodes",
    "node_columns",
    "observe_positions",
]

AVERAGING_MODES: tuple[str, ...] = ("ema", "mean", "first")
DEFAULT_AVERAGING = "ema"  # the official CSR code's merge; SceneGraph and MapConfig default to it
# Valid position observations per node whose median is the node's position.
POSITION_WINDOW = 15

# Below this norm the averaged vector is treated as zero (see the module docstring).
_ZERO_NORM = 1e-6

ColumnSpecs = dict[str, tuple[tuple[int, ...], np.dtype[Any]]]


def node_columns(feature_dim: int, object_feature_dim: int, averaging: str) -> ColumnSpecs:
    """The node store's columns: name -> (shape of one row, dtype)."""
    L, Lo = feature_dim, object_feature_dim  # noqa: N806 (paper notation)
    i64 = np.dtype(np.int64)
    f32 = np.dtype(np.float32)
    f64 = np.dtype(np.float64)
    specs: ColumnSpecs = {
        "feature": ((L,), f32),
        "object_feature": ((Lo,), f32),
        "count": ((), i64),
        "first": ((), i64),
        "last": ((), i64),
        "position": ((3,), f64),
        "extent": ((), f32),
        "position_valid": ((), np.dtype(bool)),
        "position_observations": ((POSITION_WINDOW, 3), f64),
        "extent_observations": ((POSITION_WINDOW,), f32),
        "position_count": ((), i64),
    }
    if averaging == "mean":
        specs["feature_sum"] = ((L,), f64)
        specs["object_feature_sum"] = ((Lo,), f64)
    return specs


def edge_columns(feature_dim: int, averaging: str) -> ColumnSpecs:
    """The edge store's columns: name -> (shape of one row, dtype)."""
    i64 = np.dtype(np.int64)
    specs: ColumnSpecs = {
        "source": ((), i64),
        "target": ((), i64),
        "feature": ((feature_dim,), np.dtype(np.float32)),
        "count": ((), i64),
        "first": ((), i64),
        "last": ((), i64),
    }
    if averaging == "mean":
        specs["feature_sum"] = ((feature_dim,), np.dtype(np.float64))
    return specs


class RowStore:
    """Growable row store: named arrays sharing one row count, capacity doubling."""

    __slots__ = ("arrays", "size")

    def __init__(self, specs: ColumnSpecs, capacity: int) -> None:
        self.arrays: dict[str, np.ndarray] = {
            name: np.zeros((capacity, *shape), dtype=dtype) for name, (shape, dtype) in specs.items()
        }
        self.size = 0

    @property
    def capacity(self) -> int:
        return next(iter(self.arrays.values())).shape[0]

    def reserve(self, total: int) -> None:
        cap = self.capacity
        if total <= cap:
            return
        new_cap = max(cap, 1)
        while new_cap < total:
            new_cap *= 2
        for name, arr in self.arrays.items():
            grown = np.zeros((new_cap, *arr.shape[1:]), dtype=arr.dtype)
            grown[: self.size] = arr[: self.size]
            self.arrays[name] = grown

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in self.arrays.values())

    def copy(self) -> RowStore:
        """An independent deep copy with the same capacity."""
        other = RowStore.__new__(RowStore)
        other.arrays = {k: v.copy() for k, v in self.arrays.items()}
        other.size = self.size
        return other


def _normalize_or_fallback(combined: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """Row-normalise float64 `combined` to float32; rows with ~zero norm take `fallback` instead."""
    norms = np.sqrt(np.einsum("ij,ij->i", combined, combined))
    small = norms < _ZERO_NORM
    if np.any(small):
        norms = np.where(small, 1.0, norms)
        out = (combined / norms[:, None]).astype(np.float32)
        out[small] = fallback[small]
        return out
    return (combined / norms[:, None]).astype(np.float32)


def _average(
    store: dict[str, np.ndarray], name: str, rows: np.ndarray, obs: np.ndarray, averaging: str
) -> None:
    """Average normalised observations `obs` into feature `name` at `rows` (rows are distinct)."""
    if averaging == "first":
        return
    if averaging == "ema":
        combined = (store[name][rows].astype(np.float64) + obs) * 0.5
    else:
        sums = store[name + "_sum"]
        combined = sums[rows] + obs
        sums[rows] = combined
    store[name][rows] = _normalize_or_fallback(combined, obs)


def _append(store: dict[str, np.ndarray], name: str, sl: slice, obs: np.ndarray, averaging: str) -> None:
    store[name][sl] = obs
    if averaging == "mean":
        store[name + "_sum"][sl] = obs


def merge_nodes(
    nodes: RowStore, assignment: np.ndarray, local: LocalGraph, averaging: str
) -> tuple[np.ndarray, np.ndarray]:
    """Average the matched local nodes into their rows and append the others as new nodes.

    assignment: (n,) global id per local node, -1 for a new one; the new ids are written into it. Returns
    (the local indices of the matched nodes, the new nodes' global ids).
    """
    x = local.node_features
    xo = local.object_features
    step = local.step
    matched = np.flatnonzero(assignment >= 0)
    new = np.flatnonzero(assignment < 0)
    first_new = nodes.size
    new_ids = np.arange(first_new, first_new + new.size, dtype=np.int64)
    assignment[new] = new_ids
    nodes.reserve(first_new + new.size)
    a = nodes.arrays
    if matched.size:
        rows = assignment[matched]
        _average(a, "feature", rows, x[matched], averaging)
        _average(a, "object_feature", rows, xo[matched], averaging)
        a["count"][rows] += 1
        # min/max so out-of-order frames never give first_step > last_step.
        a["first"][rows] = np.minimum(a["first"][rows], step)
        a["last"][rows] = np.maximum(a["last"][rows], step)
    if new.size:
        sl = slice(first_new, first_new + new.size)
        _append(a, "feature", sl, x[new], averaging)
        _append(a, "object_feature", sl, xo[new], averaging)
        a["count"][sl] = 1
        a["first"][sl] = step
        a["last"][sl] = step
        nodes.size = first_new + new.size
    return matched, new_ids


def observe_positions(nodes: RowStore, assignment: np.ndarray, local: LocalGraph) -> None:
    """Add the valid local positions to their nodes' windows; a node's position is the window's median."""
    valid = np.flatnonzero(local.position_valid)
    if valid.size == 0:
        return
    a = nodes.arrays
    rows = assignment[valid]
    slots = a["position_count"][rows] % POSITION_WINDOW
    a["position_observations"][rows, slots] = local.positions[valid]
    a["extent_observations"][rows, slots] = local.extents[valid]
    a["position_count"][rows] += 1
    for row in rows.tolist():
        k = min(int(a["position_count"][row]), POSITION_WINDOW)
        a["position"][row] = np.median(a["position_observations"][row, :k], axis=0)
        a["extent"][row] = np.median(a["extent_observations"][row, :k])
        a["position_valid"][row] = True


def merge_edges(
    edges: RowStore,
    edge_rows: dict[tuple[int, int], int],
    assignment: np.ndarray,
    local: LocalGraph,
    averaging: str,
) -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
    """Write every ordered local pair as an edge: averaged into its row when seen before, added when not.

    assignment: (n,) global id of every local node (injective, so the keys are distinct); `edge_rows`
    (u, v) -> row is updated with the added edges. Returns (updated keys, added keys), in local-pair order.
    """
    step = local.step
    pairs = edge_pairs(local.num_nodes)
    g = assignment[pairs]
    keys = list(zip(g[:, 0].tolist(), g[:, 1].tolist(), strict=True))
    lookup = edge_rows.get
    row_list = [lookup(k, -1) for k in keys]
    rows_all = np.fromiter(row_list, dtype=np.int64, count=len(row_list))
    seen = rows_all >= 0
    seen_list = seen.tolist()
    ef = local.edge_features
    a = edges.arrays
    updated: list[tuple[int, int]] = []
    added_keys: list[tuple[int, int]] = []
    if seen.any():
        rows = rows_all[seen]
        _average(a, "feature", rows, ef[seen], averaging)
        a["count"][rows] += 1
        a["first"][rows] = np.minimum(a["first"][rows], step)
        a["last"][rows] = np.maximum(a["last"][rows], step)
        updated = list(itertools.compress(keys, seen_list))
    unseen = ~seen
    n_add = int(unseen.sum())
    if n_add:
        first_row = edges.size
        edges.reserve(first_row + n_add)
        a = edges.arrays
        sl = slice(first_row, first_row + n_add)
        added = g[unseen]
        a["source"][sl] = added[:, 0]
        a["target"][sl] = added[:, 1]
        _append(a, "feature", sl, ef[unseen], averaging)
        a["count"][sl] = 1
        a["first"][sl] = step
        a["last"][sl] = step
        edges.size = first_row + n_add
        added_keys = list(itertools.compress(keys, unseen.tolist()))
        edge_rows.update(zip(added_keys, range(first_row, first_row + n_add), strict=True))
    return updated, added_keys
