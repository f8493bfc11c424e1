"""The scene graph's array form (`SceneGraph.to_arrays` / `SceneGraph.from_arrays`) and its validation.

JSON-able metadata (format name and version, dims, threshold, averaging, revision, counts, the 3D gate, the
number of views) plus plain numeric arrays: node_* (N rows), edge_* (E rows, insertion order), the float64
*_sums of "mean" averaging, and the camera views (view_poses, view_intrinsics, view_depths). Version 1 files
(before 3D grounding) still load: their nodes have no positions and there are no views.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from csr_ros.core.geometry import CameraView, Intrinsics
from csr_ros.core.matching import GeometricMatching
from csr_ros.core.merging import AVERAGING_MODES, POSITION_WINDOW

if TYPE_CHECKING:
    from csr_ros.core.scene_graph import SceneGraph

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "MAX_VIEWS",
    "MAX_VIEW_GRID",
    "LoadedArrays",
    "array_names",
    "graphs_equal",
    "read_arrays",
    "read_header",
    "views_to_arrays",
]

FORMAT_NAME = "csr_scene_graph"
FORMAT_VERSION = 2
_READABLE_VERSIONS = (1, 2)
# Tolerance on the unit norm of loaded feature rows (float32 rounding is ~1e-7).
_UNIT_NORM_TOL = 1e-4
# At most this many views per graph, of at most MAX_VIEW_GRID^2 cells: 20,000 views of 32 x 32 are 80 MB.
MAX_VIEWS = 20_000
MAX_VIEW_GRID = 64

_REQUIRED_META = (
    "format", "format_version", "feature_dim", "object_feature_dim", "match_threshold",
    "averaging", "revision", "num_nodes", "num_edges",
)  # fmt: skip


def array_names(averaging: str) -> dict[str, tuple[str, str, np.dtype[Any]]]:
    """Persisted array name -> (store "nodes" or "edges", column, dtype)."""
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
    if averaging == "mean":
        names["node_feature_sums"] = ("nodes", "feature_sum", np.dtype(np.float64))
        names["node_object_feature_sums"] = ("nodes", "object_feature_sum", np.dtype(np.float64))
        names["edge_feature_sums"] = ("edges", "feature_sum", np.dtype(np.float64))
    return names


def views_to_arrays(views: list[CameraView]) -> dict[str, np.ndarray]:
    """view_poses (V, 4, 4), view_intrinsics (V, 6) float64 and view_depths (V, gh, gw) float32."""
    grid = views[0].depth.shape if views else (1, 1)
    return {
        "view_poses": np.array([v.pose for v in views], np.float64).reshape(-1, 4, 4),
        "view_intrinsics": np.array([v.intrinsics.as_array() for v in views], np.float64).reshape(-1, 6),
        "view_depths": np.array([v.depth for v in views], np.float32).reshape(-1, *grid),
    }


def read_header(meta: Mapping[str, Any]) -> tuple[int, str, GeometricMatching | None]:
    """(format_version, averaging, geometry) of array-form metadata; ValueError with the reason."""
    if not isinstance(meta, Mapping):
        raise ValueError(f"meta must be a mapping, got {type(meta).__name__}")
    missing = [k for k in _REQUIRED_META if k not in meta]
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
    return version, averaging, geometry


@dataclass
class LoadedArrays:
    """A validated array form: persisted name -> array (rows trimmed to the counts), the edge index and the
    views, ready to fill a graph's stores."""

    revision: int
    num_nodes: int
    num_edges: int
    arrays: dict[str, np.ndarray]
    edge_rows: dict[tuple[int, int], int]
    views: list[CameraView]


def read_arrays(
    meta: Mapping[str, Any],
    arrays: Mapping[str, np.ndarray],
    version: int,
    averaging: str,
    feature_dim: int,
    object_feature_dim: int,
) -> LoadedArrays:
    """Validate the counts of `meta` and every array against them and the dims; ValueError with the reason."""
    revision = meta["revision"]
    n_nodes = meta["num_nodes"]
    n_edges = meta["num_edges"]
    for name, value in (("revision", revision), ("num_nodes", n_nodes), ("num_edges", n_edges)):
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 0:
            raise ValueError(f"metadata {name} must be a non-negative integer, got {value!r}")
    n_nodes, n_edges = int(n_nodes), int(n_edges)

    names = array_names(averaging)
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

    L, Lo = feature_dim, object_feature_dim  # noqa: N806 (paper notation)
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
                raise ValueError(f"array {key} row {int(bad[0])} is not unit-norm (norm {norms[bad[0]]:.6g})")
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
    return LoadedArrays(int(revision), n_nodes, n_edges, loaded, edge_rows, views)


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
