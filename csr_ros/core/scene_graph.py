"""The global scene graph (the CSR): its nodes, edges and camera views, and its update M_CSR.

Nodes are objects, edges are ordered object pairs seen together in one frame. `SceneGraph.update` merges a
`LocalGraph` into the global graph: M_CSR's matching (matching.py: Hungarian matching of the cosine
similarity between local and global node features, with an optional 3D gate) decides which local node is
which global node, and M_CSR's merge (merging.py) averages the matched features into their global nodes,
appends the unmatched local nodes as new nodes and writes every ordered local pair as an edge.

3D grounding (issue: geometric matching). A node also has a room-frame position and an extent when some of
its observations had depth: the median of its last POSITION_WINDOW valid observations (merging.py). The
graph also keeps the camera views of its frames (`CameraView`: pose and coarse depth), which change
detection uses to decide what was seen. The array form used for persistence (`to_arrays` / `from_arrays`)
is described and validated in scene_graph_arrays.py.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from csr_ros.core.geometry import CameraView
from csr_ros.core.local_graph import LocalGraph, normalize_rows
from csr_ros.core.matching import (
    MATCH_THRESHOLD,
    GeometricMatching,
    check_assignment,
    match_nodes,
    validate_threshold,
)
from csr_ros.core.merging import (
    AVERAGING_MODES,
    DEFAULT_AVERAGING,
    RowStore,
    edge_columns,
    merge_edges,
    merge_nodes,
    node_columns,
    observe_positions,
)
from csr_ros.core.scene_graph_arrays import (
    FORMAT_NAME,
    FORMAT_VERSION,
    MAX_VIEW_GRID,
    MAX_VIEWS,
    array_names,
    read_arrays,
    read_header,
    views_to_arrays,
)

__all__ = ["GraphDelta", "SceneEdge", "SceneGraph", "SceneNode", "UpdateResult"]

_INITIAL_NODE_CAPACITY = 16
_INITIAL_EDGE_CAPACITY = 64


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


class SceneGraph:
    """The global CSR: nodes (objects) with scene and object features, sparse ordered edges.

    Node ids are consecutive from 0 and equal their row. All feature rows are L2-normalised float32.
    """

    def __init__(
        self,
        feature_dim: int,
        object_feature_dim: int,
        match_threshold: float = MATCH_THRESHOLD,
        averaging: str = DEFAULT_AVERAGING,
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
        node_specs = node_columns(self._feature_dim, self._object_feature_dim, averaging)
        self._nodes = RowStore(node_specs, _INITIAL_NODE_CAPACITY)
        self._edges = RowStore(edge_columns(self._feature_dim, averaging), _INITIAL_EDGE_CAPACITY)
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
        nodes = {c: self._node_col(c) for c in ("feature", "position", "extent", "position_valid")}
        return match_nodes(x, nodes, self._match_threshold, self._geometry, local)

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
        if n == 0:
            return UpdateResult(np.zeros(0, np.int64), np.zeros(0, np.float32), GraphDelta(), self._revision)

        x = local.node_features
        if assignment is None:
            assignment, sims = self._match(x, local)
        else:
            assignment, sims = check_assignment(assignment, x, self._node_col("feature"))

        # Nodes: matched ones are averaged, the others appended.
        matched, new_ids = merge_nodes(self._nodes, assignment, local, self._averaging)
        observe_positions(self._nodes, assignment, local)

        # Edges: every ordered local pair; the assignment is injective, so the keys are distinct.
        delta = GraphDelta(added_nodes=new_ids.tolist(), updated_nodes=assignment[matched].tolist())
        if n > 1:
            delta.updated_edges, delta.added_edges = merge_edges(
                self._edges, self._edge_rows, assignment, local, self._averaging
            )

        self._revision += 1
        return UpdateResult(assignment, sims, delta, self._revision)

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
        other._nodes = self._nodes.copy()
        other._edges = self._edges.copy()
        other._edge_rows = dict(self._edge_rows)
        return other

    def to_arrays(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """(JSON-able metadata, plain numeric arrays trimmed to size) for persistence.

        Arrays: node_* (N rows), edge_* (E rows, insertion order; edge_sources/edge_targets are the keys);
        with averaging "mean" also the float64 *_sums; then the views. `from_arrays` inverts this exactly.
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
        for key, (store, col, _) in array_names(self._averaging).items():
            s = self._nodes if store == "nodes" else self._edges
            arrays[key] = s.arrays[col][: s.size].copy()
        arrays.update(views_to_arrays(self._views))
        return meta, arrays

    @classmethod
    def from_arrays(cls, meta: Mapping[str, Any], arrays: Mapping[str, np.ndarray]) -> SceneGraph:
        """Rebuild a graph from `to_arrays` output; ValueError with the reason on any inconsistency."""
        version, averaging, geometry = read_header(meta)
        graph = cls(
            meta["feature_dim"], meta["object_feature_dim"], meta["match_threshold"], averaging, geometry
        )
        loaded = read_arrays(meta, arrays, version, averaging, graph._feature_dim, graph._object_feature_dim)
        graph._nodes.reserve(loaded.num_nodes)
        graph._edges.reserve(loaded.num_edges)
        for key, (store, col, _) in array_names(averaging).items():
            s = graph._nodes if store == "nodes" else graph._edges
            s.arrays[col][: loaded.arrays[key].shape[0]] = loaded.arrays[key]
        graph._nodes.size = loaded.num_nodes
        graph._edges.size = loaded.num_edges
        graph._edge_rows = loaded.edge_rows
        graph._revision = loaded.revision
        graph._views = loaded.views
        return graph

    def __repr__(self) -> str:
        return (
            f"SceneGraph(nodes={self.num_nodes}, edges={self.num_edges}, revision={self._revision}, "
            f"L={self._feature_dim}, Lo={self._object_feature_dim}, threshold={self._match_threshold}, "
            f"averaging={self._averaging!r}, geometry={self._geometry is not None}, views={len(self._views)})"
        )
