"""The global scene graph (the CSR) and its update M_CSR.

Nodes are objects, edges are ordered object pairs seen together in one frame. `SceneGraph.update` merges a
`LocalGraph` into the global graph: Hungarian matching (maximise) of the cosine similarity between local and
global node features, a match iff sim > match_threshold (strictly), matched features averaged into the global
node, unmatched local nodes appended as new nodes, and every ordered local pair written as an edge (averaged
when it exists, added when not).

Averaging (same rule for node scene features, node object features and edge features):
- "ema" (official CSR code): new = normalize((old + x) / 2), old the current normalised feature.
- "mean": the running SUM of the normalised observations is kept; the feature is normalize(sum), i.e. the
  direction of the arithmetic mean of all observations. The sums are stored (float64) and persisted.
If the combined vector has (near) zero norm (x exactly opposite to the feature), the feature falls back to
the latest observation x, because a zero vector has no direction.

3D grounding (issue: geometric matching). A node also has a room-frame position and an extent when some of
its observations had depth: the coordinate-wise median of its last POSITION_WINDOW valid observations (robust
to a stray depth reading). With a `GeometricMatching`, M_CSR scores a local node i against a global node j,
both with positions, as cos(i, j) - distance_weight * |p_i - p_j|, and refuses the pair outright when the
distance exceeds the gate max(gate_m, gate_extent_factor * min(extent_i, extent_j)) (large objects are seen
in parts, so their lifted positions spread by about their size; the smaller extent keeps a small object
off a large one's node); such a pair matches when the score is above
geometry.match_threshold. A pair where either position is missing is scored by appearance alone against
match_threshold, exactly as without geometry. The graph also keeps the camera views of its frames
(`CameraView`: pose and coarse depth), which change detection uses to decide what was seen.

Storage: node arrays and edge arrays are growable buffers with capacity doubling; edges are sparse (a dict
(u, v) -> row), so memory grows with the observed edges, not N^2.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator, Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

from csr_ros.core.geometry import CameraView, Intrinsics
from csr_ros.core.local_graph import LocalGraph, edge_pairs, normalize_rows

__all__ = [
    "AVERAGING_MODES",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "GeometricMatching",
    "GraphDelta",
    "SceneEdge",
    "SceneGraph",
    "SceneNode",
    "UpdateResult",
    "graphs_equal",
    "hungarian_match",
    "validate_threshold",
]

# "first" freezes every feature at first sight: the No-Update baseline of the tracking evaluation.
AVERAGING_MODES: tuple[str, ...] = ("ema", "mean", "first")
FORMAT_NAME = "csr_scene_graph"
FORMAT_VERSION = 2
# Version 1 files (before 3D grounding) still load: their nodes have no positions and there are no views.
_READABLE_VERSIONS = (1, 2)
# Valid position observations per node whose median is the node's position.
POSITION_WINDOW = 15
# A pair refused by the gate scores this, far below any threshold, so Hungarian never needs it.
_REFUSED = -1e3

# Below this norm the averaged vector is treated as zero (see the module docstring).
_ZERO_NORM = 1e-6
# Tolerance on the unit norm of loaded feature rows (float32 rounding is ~1e-7).
_UNIT_NORM_TOL = 1e-4
_INITIAL_NODE_CAPACITY = 16
_INITIAL_EDGE_CAPACITY = 64


@dataclass(frozen=True)
class GeometricMatching:
    """M_CSR's 3D gate and weight (see the module docstring); the graph_builder's geometry parameters."""

    match_threshold: float = 0.2
    distance_weight: float = 0.0  # score lost per metre of distance
    gate_m: float = 0.1
    gate_extent_factor: float = 1.0

    def __post_init__(self) -> None:
        validate_threshold(self.match_threshold, "geometry match_threshold")
        for name in ("distance_weight", "gate_m", "gate_extent_factor"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v < 0:
                raise ValueError(f"geometry {name} must be a finite number >= 0, got {v!r}")

    def gates(self, extents_a: np.ndarray, extents_b: np.ndarray) -> np.ndarray:
        """(n, m) gate distances of every pair: from the SMALLER extent, so a cup is never close enough to a
        table's node because the table is large, while two views of the table may differ by its size."""
        smaller = np.minimum(
            np.asarray(extents_a, np.float64)[:, None], np.asarray(extents_b, np.float64)[None]
        )
        return np.maximum(self.gate_m, self.gate_extent_factor * smaller)


@dataclass(frozen=True, eq=False)
class SceneNode:
    """A global node (object). Features are copies, L2-normalised. position (3,) room-frame metres and extent
    are 0 when position_valid is False (never seen with depth)."""

    id: int
    feature: np.ndarray
    object_feature: np.ndarray
    observation_count: int
    first_step: int
    last_step: int
    position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    extent: float = 0.0
    position_valid: bool = False


@dataclass(frozen=True, eq=False)
class SceneEdge:
    """A global ordered edge (source, target). The feature is a copy, L2-normalised."""

    source: int
    target: int
    feature: np.ndarray
    observation_count: int
    first_step: int
    last_step: int


@dataclass
class GraphDelta:
    """What one update changed; ids are global, edges ordered (u, v), in local-frame order."""

    added_nodes: list[int] = field(default_factory=list)
    updated_nodes: list[int] = field(default_factory=list)
    added_edges: list[tuple[int, int]] = field(default_factory=list)
    updated_edges: list[tuple[int, int]] = field(default_factory=list)

    @property
    def empty(self) -> bool:
        return not (self.added_nodes or self.updated_nodes or self.added_edges or self.updated_edges)


@dataclass(eq=False)
class UpdateResult:
    """Outcome of `SceneGraph.update`.

    assignment: (n,) int64 global id of each local node. similarities: (n,) float32 cosine to the matched
    global node, NaN for nodes that became new. revision: the graph revision after the update.
    """

    assignment: np.ndarray
    similarities: np.ndarray
    delta: GraphDelta
    revision: int


def _check_dim(value: object, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def validate_threshold(value: object, name: str) -> float:
    """A similarity threshold as float; ValueError unless it is a finite number in [-1, 1]."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"{name} must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value) or not -1.0 <= value <= 1.0:
        raise ValueError(f"{name} must be finite and in [-1, 1], got {value!r}")
    return value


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


def hungarian_match(similarity: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """Maximum-weight assignment of the rows of `similarity` (n, m), kept where sim > threshold strictly.

    Returns (assignment (n,) int64 with -1 = unmatched, similarity (n,) float32 with NaN = unmatched).
    The comparison is done in float64 so a float32 similarity is compared with the exact threshold.
    """
    n, m = similarity.shape
    assignment = np.full(n, -1, dtype=np.int64)
    sims = np.full(n, np.nan, dtype=np.float32)
    if n == 0 or m == 0:
        return assignment, sims
    rows, cols = linear_sum_assignment(similarity, maximize=True)
    values = similarity[rows, cols]
    ok = values.astype(np.float64) > threshold
    assignment[rows[ok]] = cols[ok]
    sims[rows[ok]] = values[ok]
    return assignment, sims


class _Store:
    """Growable row store: named arrays sharing one row count, capacity doubling."""

    __slots__ = ("arrays", "size")

    def __init__(self, specs: dict[str, tuple[tuple[int, ...], np.dtype[Any]]], capacity: int) -> None:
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


class SceneGraph:
    """The global CSR: nodes (objects) with scene and object features, sparse ordered edges.

    Node ids are consecutive from 0 and equal their row. All feature rows are L2-normalised float32.
    """

    def __init__(
        self,
        feature_dim: int,
        object_feature_dim: int,
        match_threshold: float = 0.5,
        averaging: str = "ema",
        geometry: GeometricMatching | None = None,
    ) -> None:
        if geometry is not None and not isinstance(geometry, GeometricMatching):
            raise ValueError(f"geometry must be a GeometricMatching or None, got {type(geometry).__name__}")
        self._geometry = geometry
        self._views: list[CameraView] = []
        self._feature_dim = _check_dim(feature_dim, "feature_dim")
        self._object_feature_dim = _check_dim(object_feature_dim, "object_feature_dim")
        self._match_threshold = validate_threshold(match_threshold, "match_threshold")
        if averaging not in AVERAGING_MODES:
            raise ValueError(f"averaging must be one of {AVERAGING_MODES}, got {averaging!r}")
        self._averaging = averaging
        self._revision = 0
        L, Lo = self._feature_dim, self._object_feature_dim  # noqa: N806 (paper notation)
        i64 = np.dtype(np.int64)
        f32 = np.dtype(np.float32)
        f64 = np.dtype(np.float64)
        node_specs: dict[str, tuple[tuple[int, ...], np.dtype[Any]]] = {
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
        edge_specs: dict[str, tuple[tuple[int, ...], np.dtype[Any]]] = {
            "source": ((), i64),
            "target": ((), i64),
            "feature": ((L,), f32),
            "count": ((), i64),
            "first": ((), i64),
            "last": ((), i64),
        }
        if averaging == "mean":
            node_specs["feature_sum"] = ((L,), f64)
            node_specs["object_feature_sum"] = ((Lo,), f64)
            edge_specs["feature_sum"] = ((L,), f64)
        self._nodes = _Store(node_specs, _INITIAL_NODE_CAPACITY)
        self._edges = _Store(edge_specs, _INITIAL_EDGE_CAPACITY)
        self._edge_rows: dict[tuple[int, int], int] = {}

    # ------------------------------------------------------------------ read API
    @property
    def feature_dim(self) -> int:
        return self._feature_dim

    @property
    def object_feature_dim(self) -> int:
        return self._object_feature_dim

    @property
    def match_threshold(self) -> float:
        return self._match_threshold

    @property
    def averaging(self) -> str:
        return self._averaging

    @property
    def geometry(self) -> GeometricMatching | None:
        """The 3D gate of M_CSR, or None for appearance-only matching (the paper's)."""
        return self._geometry

    @property
    def positions(self) -> np.ndarray:
        """(N, 3) float64 robust node positions, room frame (0 where `position_valid` is False; a copy)."""
        return self._node_col("position").copy()

    @property
    def extents(self) -> np.ndarray:
        """(N,) float32 node extents in metres (a copy)."""
        return self._node_col("extent").copy()

    @property
    def position_valid(self) -> np.ndarray:
        """(N,) bool: the node has a position (a copy)."""
        return self._node_col("position_valid").copy()

    @property
    def views(self) -> list[CameraView]:
        """The camera views of the frames merged so far (with depth), oldest first."""
        return list(self._views)

    def add_view(self, view: CameraView) -> None:
        """Record one frame's camera view (every frame with depth, with or without detections). A graph keeps
        the latest MAX_VIEWS: the oldest evidence goes first, so a long run never stops merging frames."""
        self.check_view(view)
        if len(self._views) >= MAX_VIEWS:
            del self._views[0]
        self._views.append(view)

    def check_view(self, view: CameraView) -> None:
        """ValueError unless `add_view(view)` would be accepted."""
        if not isinstance(view, CameraView):
            raise ValueError(f"view must be a CameraView, got {type(view).__name__}")
        if self._views and view.depth.shape != self._views[0].depth.shape:
            raise ValueError(
                f"view depth grid {view.depth.shape} differs from this graph's {self._views[0].depth.shape}"
            )
        if max(view.depth.shape) > MAX_VIEW_GRID:
            raise ValueError(f"view depth grid {view.depth.shape} exceeds {MAX_VIEW_GRID} cells a side")

    @property
    def revision(self) -> int:
        """Number of non-empty frames merged so far (persisted)."""
        return self._revision

    @property
    def num_nodes(self) -> int:
        return self._nodes.size

    @property
    def num_edges(self) -> int:
        return self._edges.size

    def _node_col(self, name: str) -> np.ndarray:
        return self._nodes.arrays[name][: self._nodes.size]

    def _edge_col(self, name: str) -> np.ndarray:
        return self._edges.arrays[name][: self._edges.size]

    @property
    def node_features(self) -> np.ndarray:
        """(N, L) float32 scene features (a copy)."""
        return self._node_col("feature").copy()

    @property
    def object_features(self) -> np.ndarray:
        """(N, Lo) float32 object features (a copy)."""
        return self._node_col("object_feature").copy()

    @property
    def observation_counts(self) -> np.ndarray:
        """(N,) int64 (a copy)."""
        return self._node_col("count").copy()

    @property
    def first_steps(self) -> np.ndarray:
        """(N,) int64 smallest step a node was seen at (a copy)."""
        return self._node_col("first").copy()

    @property
    def last_steps(self) -> np.ndarray:
        """(N,) int64 largest step a node was seen at (a copy)."""
        return self._node_col("last").copy()

    @property
    def nbytes(self) -> int:
        """Bytes of all stored numpy arrays including unused capacity (the edge dict is not counted)."""
        return self._nodes.nbytes + self._edges.nbytes

    def node(self, node_id: int) -> SceneNode:
        """The node with that id; IndexError when out of range."""
        if isinstance(node_id, bool) or not isinstance(node_id, int | np.integer):
            raise TypeError(f"node id must be an integer, got {type(node_id).__name__}")
        if not 0 <= node_id < self._nodes.size:
            raise IndexError(f"node {node_id} out of range (graph has {self._nodes.size} nodes)")
        a = self._nodes.arrays
        i = int(node_id)
        return SceneNode(
            id=i,
            feature=a["feature"][i].copy(),
            object_feature=a["object_feature"][i].copy(),
            observation_count=int(a["count"][i]),
            first_step=int(a["first"][i]),
            last_step=int(a["last"][i]),
            position=a["position"][i].copy(),
            extent=float(a["extent"][i]),
            position_valid=bool(a["position_valid"][i]),
        )

    def _edge_at(self, row: int) -> SceneEdge:
        a = self._edges.arrays
        return SceneEdge(
            source=int(a["source"][row]),
            target=int(a["target"][row]),
            feature=a["feature"][row].copy(),
            observation_count=int(a["count"][row]),
            first_step=int(a["first"][row]),
            last_step=int(a["last"][row]),
        )

    def edge(self, source: int, target: int) -> SceneEdge | None:
        """The ordered edge (source, target), or None when it was never observed."""
        row = self._edge_rows.get((int(source), int(target)))
        return None if row is None else self._edge_at(row)

    def has_edge(self, source: int, target: int) -> bool:
        return (int(source), int(target)) in self._edge_rows

    def edges(self) -> Iterator[SceneEdge]:
        """All edges in insertion order."""
        for row in range(self._edges.size):
            yield self._edge_at(row)

    def edge_keys(self) -> np.ndarray:
        """(E, 2) int64 (source, target) in insertion order."""
        return np.stack([self._edge_col("source"), self._edge_col("target")], axis=1)

    @property
    def edge_features(self) -> np.ndarray:
        """(E, L) float32 edge features in `edge_keys()` order (a copy)."""
        return self._edge_col("feature").copy()

    def match(self, node_features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Match local node features (n, L) against the graph without changing it (appearance only).

        Rows are L2-normalised first. Returns (assignment (n,) int64 with -1 = would become a new node,
        similarity (n,) float32 with NaN where -1).
        """
        x = np.asarray(node_features)
        if x.ndim != 2 or x.shape[1] != self._feature_dim:
            raise ValueError(f"node_features must have shape (n, {self._feature_dim}), got {x.shape}")
        return self._match(normalize_rows(x, "node_features"))

    def _match(self, x: np.ndarray, local: LocalGraph | None = None) -> tuple[np.ndarray, np.ndarray]:
        n_global = self._nodes.size
        if x.shape[0] == 0 or n_global == 0:
            return hungarian_match(np.zeros((x.shape[0], n_global), np.float32), self._match_threshold)
        similarity = x @ self._node_col("feature").T
        g = self._geometry
        if g is None or local is None:
            return hungarian_match(similarity, self._match_threshold)
        both = local.position_valid[:, None] & self._node_col("position_valid")[None, :]
        if not both.any():
            return hungarian_match(similarity, self._match_threshold)
        distance = np.linalg.norm(local.positions[:, None, :] - self._node_col("position")[None], axis=2)
        gated = both & (distance > g.gates(local.extents, self._node_col("extent")))
        score = np.where(both, similarity - g.distance_weight * distance, similarity)
        score = np.where(gated, _REFUSED, score)
        threshold = np.where(both, g.match_threshold, self._match_threshold)
        rows, cols = linear_sum_assignment(score, maximize=True)
        ok = score[rows, cols] > threshold[rows, cols]
        assignment = np.full(x.shape[0], -1, dtype=np.int64)
        sims = np.full(x.shape[0], np.nan, dtype=np.float32)
        assignment[rows[ok]] = cols[ok]
        sims[rows[ok]] = similarity[rows[ok], cols[ok]]
        return assignment, sims

    # ------------------------------------------------------------------ update (M_CSR)
    def update(self, local: LocalGraph, assignment: np.ndarray | None = None) -> UpdateResult:
        """Merge one frame into the graph (M_CSR). An empty frame changes nothing.

        assignment: an oracle's matching instead of M_CSR's (the evaluation's ground-truth matching): per
        local node an existing global id or -1 for a new node, no global id twice.
        """
        if not isinstance(local, LocalGraph):
            raise TypeError(f"update expects a LocalGraph, got {type(local).__name__}")
        if local.feature_dim != self._feature_dim or local.object_feature_dim != self._object_feature_dim:
            raise ValueError(
                f"local graph dims (L={local.feature_dim}, Lo={local.object_feature_dim}) differ from the "
                f"scene graph's (L={self._feature_dim}, Lo={self._object_feature_dim})"
            )
        n = local.num_nodes
        step = local.step
        if n == 0:
            return UpdateResult(np.zeros(0, np.int64), np.zeros(0, np.float32), GraphDelta(), self._revision)

        x = local.node_features
        xo = local.object_features
        if assignment is None:
            assignment, sims = self._match(x, local)
        else:
            assignment, sims = self._check_assignment(assignment, x)

        # Nodes: matched ones are averaged, the others appended.
        matched = np.flatnonzero(assignment >= 0)
        new = np.flatnonzero(assignment < 0)
        first_new = self._nodes.size
        new_ids = np.arange(first_new, first_new + new.size, dtype=np.int64)
        assignment[new] = new_ids
        self._nodes.reserve(first_new + new.size)
        nodes = self._nodes.arrays
        if matched.size:
            rows = assignment[matched]
            self._average(nodes, "feature", rows, x[matched])
            self._average(nodes, "object_feature", rows, xo[matched])
            nodes["count"][rows] += 1
            # min/max so out-of-order frames never give first_step > last_step.
            nodes["first"][rows] = np.minimum(nodes["first"][rows], step)
            nodes["last"][rows] = np.maximum(nodes["last"][rows], step)
        if new.size:
            sl = slice(first_new, first_new + new.size)
            self._append(nodes, "feature", sl, x[new])
            self._append(nodes, "object_feature", sl, xo[new])
            nodes["count"][sl] = 1
            nodes["first"][sl] = step
            nodes["last"][sl] = step
            self._nodes.size = first_new + new.size
        self._observe_positions(assignment, local)

        # Edges: every ordered local pair; the assignment is injective, so the keys are distinct.
        delta = GraphDelta(added_nodes=new_ids.tolist(), updated_nodes=assignment[matched].tolist())
        if n > 1:
            pairs = edge_pairs(n)
            g = assignment[pairs]
            keys = list(zip(g[:, 0].tolist(), g[:, 1].tolist(), strict=True))
            lookup = self._edge_rows.get
            row_list = [lookup(k, -1) for k in keys]
            rows_all = np.fromiter(row_list, dtype=np.int64, count=len(row_list))
            seen = rows_all >= 0
            seen_list = seen.tolist()
            ef = local.edge_features
            edges = self._edges.arrays
            if seen.any():
                rows = rows_all[seen]
                self._average(edges, "feature", rows, ef[seen])
                edges["count"][rows] += 1
                edges["first"][rows] = np.minimum(edges["first"][rows], step)
                edges["last"][rows] = np.maximum(edges["last"][rows], step)
                delta.updated_edges = list(itertools.compress(keys, seen_list))
            unseen = ~seen
            n_add = int(unseen.sum())
            if n_add:
                first_row = self._edges.size
                self._edges.reserve(first_row + n_add)
                edges = self._edges.arrays
                sl = slice(first_row, first_row + n_add)
                added = g[unseen]
                edges["source"][sl] = added[:, 0]
                edges["target"][sl] = added[:, 1]
                self._append(edges, "feature", sl, ef[unseen])
                edges["count"][sl] = 1
                edges["first"][sl] = step
                edges["last"][sl] = step
                self._edges.size = first_row + n_add
                added_keys = list(itertools.compress(keys, unseen.tolist()))
                self._edge_rows.update(zip(added_keys, range(first_row, first_row + n_add), strict=True))
                delta.added_edges = added_keys

        self._revision += 1
        return UpdateResult(assignment, sims, delta, self._revision)

    def _check_assignment(self, assignment: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a = np.asarray(assignment)
        if a.shape != (x.shape[0],) or a.dtype.kind not in "iu":
            raise ValueError(f"assignment must be ({x.shape[0]},) integers, got {a.shape} {a.dtype}")
        a = a.astype(np.int64)
        known = a[a >= 0]
        if (a < -1).any() or (known >= self._nodes.size).any() or np.unique(known).size != known.size:
            raise ValueError(
                f"assignment entries must be -1 or distinct node ids below {self._nodes.size}, "
                f"got {a.tolist()}"
            )
        sims = np.full(a.shape, np.nan, np.float32)
        if known.size:
            sims[a >= 0] = np.einsum("ij,ij->i", x[a >= 0], self._node_col("feature")[known])
        return a.copy(), sims

    def _observe_positions(self, assignment: np.ndarray, local: LocalGraph) -> None:
        """Add the valid local positions to their nodes' windows; a node's position is the window's median."""
        valid = np.flatnonzero(local.position_valid)
        if valid.size == 0:
            return
        a = self._nodes.arrays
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

    def _average(self, store: dict[str, np.ndarray], name: str, rows: np.ndarray, obs: np.ndarray) -> None:
        """Average normalised observations `obs` into feature `name` at `rows` (rows are distinct)."""
        if self._averaging == "first":
            return
        if self._averaging == "ema":
            combined = (store[name][rows].astype(np.float64) + obs) * 0.5
        else:
            sums = store[name + "_sum"]
            combined = sums[rows] + obs
            sums[rows] = combined
        store[name][rows] = _normalize_or_fallback(combined, obs)

    def _append(self, store: dict[str, np.ndarray], name: str, sl: slice, obs: np.ndarray) -> None:
        store[name][sl] = obs
        if self._averaging == "mean":
            store[name + "_sum"][sl] = obs

    # ------------------------------------------------------------------ copies and persistence
    def reserve(self, nodes: int, edges: int) -> None:
        """Pre-allocate room for at least `nodes` nodes and `edges` edges (capacity never shrinks)."""
        if nodes < 0 or edges < 0:
            raise ValueError(f"reserve needs non-negative sizes, got nodes={nodes}, edges={edges}")
        self._nodes.reserve(int(nodes))
        self._edges.reserve(int(edges))

    def copy(self) -> SceneGraph:
        """An independent deep copy (same capacity, same behaviour)."""
        other = SceneGraph.__new__(SceneGraph)
        other._feature_dim = self._feature_dim
        other._object_feature_dim = self._object_feature_dim
        other._match_threshold = self._match_threshold
        other._averaging = self._averaging
        other._geometry = self._geometry
        other._views = list(self._views)  # views are immutable
        other._revision = self._revision
        for attr in ("_nodes", "_edges"):
            src: _Store = getattr(self, attr)
            dst = _Store.__new__(_Store)
            dst.arrays = {k: v.copy() for k, v in src.arrays.items()}
            dst.size = src.size
            setattr(other, attr, dst)
        other._edge_rows = dict(self._edge_rows)
        return other

    def _array_names(self) -> dict[str, tuple[str, str, np.dtype[Any]]]:
        """Persisted array name -> (store, column, dtype)."""
        names: dict[str, tuple[str, str, np.dtype[Any]]] = {
            "node_features": ("nodes", "feature", np.dtype(np.float32)),
            "node_object_features": ("nodes", "object_feature", np.dtype(np.float32)),
            "node_observation_counts": ("nodes", "count", np.dtype(np.int64)),
            "node_first_steps": ("nodes", "first", np.dtype(np.int64)),
            "node_last_steps": ("nodes", "last", np.dtype(np.int64)),
            "edge_sources": ("edges", "source", np.dtype(np.int64)),
            "edge_targets": ("edges", "target", np.dtype(np.int64)),
            "edge_features": ("edges", "feature", np.dtype(np.float32)),
            "edge_observation_counts": ("edges", "count", np.dtype(np.int64)),
            "edge_first_steps": ("edges", "first", np.dtype(np.int64)),
            "edge_last_steps": ("edges", "last", np.dtype(np.int64)),
            "node_positions": ("nodes", "position", np.dtype(np.float64)),
            "node_extents": ("nodes", "extent", np.dtype(np.float32)),
            "node_position_valid": ("nodes", "position_valid", np.dtype(bool)),
            "node_position_observations": ("nodes", "position_observations", np.dtype(np.float64)),
            "node_extent_observations": ("nodes", "extent_observations", np.dtype(np.float32)),
            "node_position_counts": ("nodes", "position_count", np.dtype(np.int64)),
        }
        if self._averaging == "mean":
            names["node_feature_sums"] = ("nodes", "feature_sum", np.dtype(np.float64))
            names["node_object_feature_sums"] = ("nodes", "object_feature_sum", np.dtype(np.float64))
            names["edge_feature_sums"] = ("edges", "feature_sum", np.dtype(np.float64))
        return names

    def to_arrays(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """(JSON-able metadata, plain numeric arrays trimmed to size) for persistence.

        Arrays: node_* (N rows), edge_* (E rows, insertion order; edge_sources/edge_targets are the keys);
        with averaging "mean" also the float64 *_sums. `from_arrays` inverts this exactly.
        """
        meta: dict[str, Any] = {
            "format": FORMAT_NAME,
            "format_version": FORMAT_VERSION,
            "feature_dim": self._feature_dim,
            "object_feature_dim": self._object_feature_dim,
            "match_threshold": self._match_threshold,
            "averaging": self._averaging,
            "revision": self._revision,
            "num_nodes": self._nodes.size,
            "num_edges": self._edges.size,
            "geometry": None if self._geometry is None else asdict(self._geometry),
            "num_views": len(self._views),
        }
        arrays: dict[str, np.ndarray] = {}
        for key, (store, col, _) in self._array_names().items():
            s: _Store = self._nodes if store == "nodes" else self._edges
            arrays[key] = s.arrays[col][: s.size].copy()
        grid = self._views[0].depth.shape if self._views else (1, 1)
        arrays["view_poses"] = np.array([v.pose for v in self._views], np.float64).reshape(-1, 4, 4)
        arrays["view_intrinsics"] = np.array(
            [v.intrinsics.as_array() for v in self._views], np.float64
        ).reshape(-1, 6)
        arrays["view_depths"] = np.array([v.depth for v in self._views], np.float32).reshape(-1, *grid)
        return meta, arrays

    @classmethod
    def from_arrays(cls, meta: Mapping[str, Any], arrays: Mapping[str, np.ndarray]) -> SceneGraph:
        """Rebuild a graph from `to_arrays` output; ValueError with the reason on any inconsistency."""
        if not isinstance(meta, Mapping):
            raise ValueError(f"meta must be a mapping, got {type(meta).__name__}")
        required = (
            "format", "format_version", "feature_dim", "object_feature_dim", "match_threshold",
            "averaging", "revision", "num_nodes", "num_edges",
        )  # fmt: skip
        missing = [k for k in required if k not in meta]
        if missing:
            raise ValueError(f"scene graph metadata is missing {missing}")
        if meta["format"] != FORMAT_NAME:
            raise ValueError(f"metadata format is {meta['format']!r}, expected {FORMAT_NAME!r}")
        version = meta["format_version"]
        if isinstance(version, bool) or version not in _READABLE_VERSIONS:
            raise ValueError(
                f"unsupported scene graph format_version {version!r} (this code reads {_READABLE_VERSIONS})"
            )
        averaging = meta["averaging"]
        if averaging not in AVERAGING_MODES:
            raise ValueError(f"metadata averaging must be one of {AVERAGING_MODES}, got {averaging!r}")
        geometry = meta.get("geometry")
        if geometry is not None:
            if not isinstance(geometry, Mapping):
                raise ValueError(f"metadata geometry must be a mapping or null, got {geometry!r}")
            try:
                geometry = GeometricMatching(**geometry)
            except TypeError as exc:
                raise ValueError(f"metadata geometry is invalid: {exc}") from None
        graph = cls(
            meta["feature_dim"], meta["object_feature_dim"], meta["match_threshold"], averaging, geometry
        )
        revision = meta["revision"]
        n_nodes = meta["num_nodes"]
        n_edges = meta["num_edges"]
        for name, value in (("revision", revision), ("num_nodes", n_nodes), ("num_edges", n_edges)):
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 0:
                raise ValueError(f"metadata {name} must be a non-negative integer, got {value!r}")
        n_nodes, n_edges = int(n_nodes), int(n_edges)

        names = graph._array_names()
        if not isinstance(arrays, Mapping):
            raise ValueError(f"arrays must be a mapping, got {type(arrays).__name__}")
        arrays = dict(arrays)
        views = _views_from_arrays(meta, arrays, version)
        if version == 1:  # no grounding yet: every node without a position
            arrays.update(_ungrounded_arrays(n_nodes))
        missing = sorted(set(names) - set(arrays))
        if missing:
            raise ValueError(f"scene graph arrays are missing {missing}")
        extra = sorted(set(arrays) - set(names))
        if extra:
            raise ValueError(f"unexpected scene graph arrays {extra} for averaging {averaging!r}")

        L, Lo = graph._feature_dim, graph._object_feature_dim  # noqa: N806 (paper notation)
        widths: dict[str, tuple[int, ...]] = {
            "feature": (L,), "object_feature": (Lo,), "feature_sum": (L,), "object_feature_sum": (Lo,),
            "position": (3,), "position_observations": (POSITION_WINDOW, 3),
            "extent_observations": (POSITION_WINDOW,),
        }  # fmt: skip
        loaded: dict[str, np.ndarray] = {}
        for key, (store, col, dtype) in names.items():
            arr = np.asarray(arrays[key])
            rows = n_nodes if store == "nodes" else n_edges
            shape = (rows, *widths.get(col, ()))
            if arr.dtype != dtype:
                raise ValueError(f"array {key} must have dtype {dtype}, got {arr.dtype}")
            if arr.shape != shape:
                raise ValueError(f"array {key} must have shape {shape}, got {arr.shape}")
            if dtype.kind == "f" and not np.all(np.isfinite(arr)):
                raise ValueError(f"array {key} contains NaN or Inf")
            loaded[key] = arr

        for key in ("node_features", "node_object_features", "edge_features"):
            arr = loaded[key]
            if arr.shape[0]:
                norms = np.linalg.norm(arr.astype(np.float64), axis=1)
                bad = np.flatnonzero(np.abs(norms - 1.0) > _UNIT_NORM_TOL)
                if bad.size:
                    raise ValueError(
                        f"array {key} row {int(bad[0])} is not unit-norm (norm {norms[bad[0]]:.6g})"
                    )
        for prefix in ("node", "edge"):
            counts = loaded[f"{prefix}_observation_counts"]
            first = loaded[f"{prefix}_first_steps"]
            last = loaded[f"{prefix}_last_steps"]
            if counts.size and counts.min() < 1:
                raise ValueError(f"{prefix} observation counts must be >= 1 (row {int(np.argmin(counts))})")
            if first.size and first.min() < 0:
                raise ValueError(f"{prefix} first steps must be >= 0 (row {int(np.argmin(first))})")
            later = np.flatnonzero(first > last)
            if later.size:
                raise ValueError(f"{prefix} row {int(later[0])} has first_step > last_step")
        src, dst = loaded["edge_sources"], loaded["edge_targets"]
        if n_edges:
            out = np.flatnonzero((src < 0) | (src >= n_nodes) | (dst < 0) | (dst >= n_nodes))
            if out.size:
                r = int(out[0])
                raise ValueError(
                    f"edge row {r} ({int(src[r])}, {int(dst[r])}) refers to a node out of range "
                    f"(graph has {n_nodes} nodes)"
                )
            loops = np.flatnonzero(src == dst)
            if loops.size:
                raise ValueError(f"edge row {int(loops[0])} is a self loop ({int(src[loops[0]])})")
        _check_grounding_arrays(loaded)
        keys = list(zip(src.tolist(), dst.tolist(), strict=True))
        edge_rows = {k: r for r, k in enumerate(keys)}
        if len(edge_rows) != n_edges:
            for r, k in enumerate(keys):
                if edge_rows[k] != r:
                    raise ValueError(f"edge {k} appears more than once (rows {r} and {edge_rows[k]})")
        graph._nodes.reserve(n_nodes)
        graph._edges.reserve(n_edges)
        for key, (store, col, _) in names.items():
            s: _Store = graph._nodes if store == "nodes" else graph._edges
            s.arrays[col][: loaded[key].shape[0]] = loaded[key]
        graph._nodes.size = n_nodes
        graph._edges.size = n_edges
        graph._edge_rows = edge_rows
        graph._revision = int(revision)
        graph._views = views
        return graph

    def __repr__(self) -> str:
        return (
            f"SceneGraph(nodes={self.num_nodes}, edges={self.num_edges}, revision={self._revision}, "
            f"L={self._feature_dim}, Lo={self._object_feature_dim}, threshold={self._match_threshold}, "
            f"averaging={self._averaging!r}, geometry={self._geometry is not None}, views={len(self._views)})"
        )


def _ungrounded_arrays(n: int) -> dict[str, np.ndarray]:
    return {
        "node_positions": np.zeros((n, 3)),
        "node_extents": np.zeros(n, np.float32),
        "node_position_valid": np.zeros(n, bool),
        "node_position_observations": np.zeros((n, POSITION_WINDOW, 3)),
        "node_extent_observations": np.zeros((n, POSITION_WINDOW), np.float32),
        "node_position_counts": np.zeros(n, np.int64),
    }


def _check_grounding_arrays(loaded: dict[str, np.ndarray]) -> None:
    """Positions only where valid, bounded, and the window consistent with its count."""
    valid = loaded["node_position_valid"]
    counts = loaded["node_position_counts"]
    if (counts < 0).any():
        raise ValueError("node position counts must be >= 0")
    if not np.array_equal(valid, counts > 0):
        raise ValueError("node_position_valid must be set exactly where a node has position observations")
    for key in ("node_positions", "node_position_observations"):
        if (np.abs(loaded[key]) > 1e6).any():
            raise ValueError(f"array {key} holds positions beyond 1e6 m")
    for key in ("node_extents", "node_extent_observations"):
        if (loaded[key] < 0).any():
            raise ValueError(f"array {key} holds negative extents")


# At most this many views per graph, of at most MAX_VIEW_GRID^2 cells: 20,000 views of 32 x 32 are 80 MB.
MAX_VIEWS = 20_000
MAX_VIEW_GRID = 64


def _views_from_arrays(
    meta: Mapping[str, Any], arrays: dict[str, np.ndarray], version: int
) -> list[CameraView]:
    """The views of a persisted graph (none in version 1 files); ValueError with the reason."""
    names = ("view_poses", "view_intrinsics", "view_depths")
    if version == 1:
        return []
    if missing := [k for k in names if k not in arrays]:
        raise ValueError(f"scene graph arrays are missing {missing}")
    poses, intr, depths = (np.asarray(arrays.pop(k)) for k in names)
    count = meta.get("num_views")
    if isinstance(count, bool) or not isinstance(count, int | np.integer) or not 0 <= count <= MAX_VIEWS:
        raise ValueError(f"metadata num_views must be an integer in [0, {MAX_VIEWS}], got {count!r}")
    if depths.ndim != 3 or not (
        1 <= depths.shape[1] <= MAX_VIEW_GRID and 1 <= depths.shape[2] <= MAX_VIEW_GRID
    ):
        raise ValueError(
            f"view_depths must be (V, gh, gw) with a grid of at most {MAX_VIEW_GRID}, got {depths.shape}"
        )
    if poses.shape != (count, 4, 4) or intr.shape != (count, 6) or depths.shape[0] != count:
        raise ValueError(
            f"view arrays must have {count} rows: poses {poses.shape}, intrinsics {intr.shape}, "
            f"depths {depths.shape}"
        )
    if poses.dtype != np.float64 or intr.dtype != np.float64 or depths.dtype != np.float32:
        raise ValueError("view arrays must be float64 poses and intrinsics and float32 depths")
    views = []
    for k in range(count):
        try:
            views.append(CameraView(poses[k], Intrinsics.from_array(intr[k]), depths[k]))
        except ValueError as exc:
            raise ValueError(f"view {k}: {exc}") from None
    return views


def graphs_equal(a: SceneGraph, b: SceneGraph) -> bool:
    """Exact (bitwise) equality of two graphs' persisted state; a helper for tests."""
    meta_a, arr_a = a.to_arrays()
    meta_b, arr_b = b.to_arrays()
    if meta_a != meta_b or arr_a.keys() != arr_b.keys():
        return False
    return all(
        arr_a[k].dtype == arr_b[k].dtype
        and arr_a[k].shape == arr_b[k].shape
        and arr_a[k].tobytes() == arr_b[k].tobytes()
        for k in arr_a
    )
