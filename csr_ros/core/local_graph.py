"""The local graph of one frame: boxes, node/edge features of all ordered box pairs, object features.

The encoder embeds every ordered pair (i, j) of the n boxes of a frame: i == j gives the node (scene)
feature of box i, i != j the edge feature of (i, j). Edges are stored in ONE fixed ordering, the row-major
ordering of the off-diagonal pairs (see `edge_pairs`); messages and the global graph use it too.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import numpy as np

from csr_ros.core.geometry import CameraView

__all__ = ["LocalGraph", "edge_index", "edge_pairs", "normalize_rows"]


@functools.lru_cache(maxsize=64)
def _edge_pairs_cached(n: int) -> np.ndarray:
    idx = np.arange(n * n, dtype=np.int64)
    rows, cols = np.divmod(idx, n) if n > 0 else (idx, idx)
    keep = rows != cols
    pairs = np.stack([rows[keep], cols[keep]], axis=1).astype(np.int64, copy=False)
    # Shared between callers through the cache, so it must not be writable.
    pairs.setflags(write=False)
    return pairs


def edge_pairs(n: int) -> np.ndarray:
    """Ordered pairs (i, j), i != j, of n nodes in row-major order; shape (n*(n-1), 2), int64.

    The returned array is read-only (it is cached); copy it before modifying.
    """
    n = _check_count(n, "n")
    return _edge_pairs_cached(n)


def edge_index(i: int, j: int, n: int) -> int:
    """Row of the ordered pair (i, j) in the `edge_pairs(n)` ordering."""
    n = _check_count(n, "n")
    i = _check_count(i, "i")
    j = _check_count(j, "j")
    if i >= n or j >= n:
        raise ValueError(f"edge ({i}, {j}) out of range for n={n}")
    if i == j:
        raise ValueError(f"edge ({i}, {j}) is a node (i == j), not an edge")
    return i * (n - 1) + j - (1 if j > i else 0)


def _check_count(value: int, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ValueError(f"{name} must be an integer, got {type(value).__name__}")
    if value < 0:
        raise ValueError(f"{name} must be >= 0, got {value}")
    return int(value)


def normalize_rows(x: np.ndarray, name: str = "features") -> np.ndarray:
    """L2-normalise the rows of a finite 2-D array; float32 result; ValueError on NaN/Inf or zero-norm rows.

    The norms are computed in float64. Rows whose squared norm overflows or underflows (only possible for
    float64 input) are rescaled by their max-abs value first, so no finite non-zero row is rejected.
    """
    x = np.asarray(x)
    if x.ndim != 2:
        raise ValueError(f"{name} must be 2-D, got shape {x.shape}")
    if x.shape[0] == 0:
        return np.zeros(x.shape, dtype=np.float32)
    if x.dtype == np.float32:
        # Fast path for encoder output: float64 norms, float32 arithmetic (no float64 copy of x).
        sq32 = np.einsum("ij,ij->i", x, x, dtype=np.float64)
        if np.all((sq32 > 0.0) & (sq32 < np.inf)):
            return x * (1.0 / np.sqrt(sq32)).astype(np.float32)[:, None]
    x = x.astype(np.float64, copy=False)
    sq = np.einsum("ij,ij->i", x, x)
    # One pass covers the common case; NaN/Inf in x make sq non-finite and are sorted out below.
    odd = ~((sq > 1e-280) & (sq < 1e280))
    if not odd.any():
        return (x / np.sqrt(sq)[:, None]).astype(np.float32)
    rows = np.flatnonzero(odd)
    sub = x[rows]
    finite = np.all(np.isfinite(sub), axis=1)
    if not finite.all():
        raise ValueError(f"{name} contains NaN or Inf (first in row {int(rows[~finite][0])})")
    scale = np.max(np.abs(sub), axis=1) if sub.shape[1] else np.zeros(rows.size)
    if np.any(scale == 0.0):
        raise ValueError(f"{name} row {int(rows[scale == 0.0][0])} has zero norm and cannot be L2-normalised")
    sub = sub / scale[:, None]
    sub /= np.sqrt(np.einsum("ij,ij->i", sub, sub))[:, None]
    out = np.empty(x.shape, dtype=np.float32)
    ok = ~odd
    out[ok] = x[ok] / np.sqrt(sq[ok])[:, None]
    out[rows] = sub
    return out


def _numeric_2d(value: object, name: str, cols: int | None = None) -> np.ndarray:
    arr = np.asarray(value)
    if arr.dtype.kind not in "fiu":
        raise ValueError(f"{name} must be a numeric array, got dtype {arr.dtype}")
    if arr.ndim != 2:
        raise ValueError(f"{name} must be 2-D, got shape {arr.shape}")
    if cols is not None and arr.shape[1] != cols:
        raise ValueError(f"{name} must have {cols} columns, got shape {arr.shape}")
    return arr


def _readonly(arr: np.ndarray) -> np.ndarray:
    arr.setflags(write=False)
    return arr


def _check_grounding(
    n: int, positions: object, extents: object, valid: object
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validated (positions, extents, valid); all None means no grounding (every node invalid)."""
    given = [x is not None for x in (positions, extents, valid)]
    if not any(given):
        return _readonly(np.zeros((n, 3))), _readonly(np.zeros(n, np.float32)), _readonly(np.zeros(n, bool))
    if not all(given):
        raise ValueError("positions, extents and position_valid come together")
    p = np.asarray(positions, dtype=np.float64).reshape(-1, 3) if np.size(positions) else np.zeros((0, 3))
    e = np.asarray(extents, dtype=np.float64).reshape(-1)
    v = np.asarray(valid).reshape(-1)
    if p.shape != (n, 3) or e.shape != (n,) or v.shape != (n,):
        raise ValueError(
            f"grounding must have {n} rows: positions {p.shape}, extents {e.shape}, position_valid {v.shape}"
        )
    if v.dtype != bool:
        raise ValueError(f"position_valid must be bool, got {v.dtype}")
    if not (np.all(np.isfinite(p[v])) and np.all(np.isfinite(e[v]))):
        raise ValueError("positions or extents hold NaN or Inf where position_valid is set")
    if (e[v] < 0).any() or (np.abs(p[v]) > 1e6).any():
        raise ValueError("extents must be >= 0 and positions within 1e6 m")
    p = np.where(v[:, None], p, 0.0)
    e = np.where(v, e, 0.0).astype(np.float32)
    return _readonly(p), _readonly(e), _readonly(v.copy())


class LocalGraph:
    """One frame's local graph (immutable; arrays are read-only).

    boxes: (n, 4) [x_min, y_min, x_max, y_max] pixels (x_max > x_min, y_max > y_min; not clipped to the
    image here). node_features: (n, L), the (i, i) pair features. edge_features: (n*(n-1), L) in the
    `edge_pairs(n)` ordering. object_features: (n, Lo). step: frame index in its trajectory (>= 0).
    instance_ids: optional (n,) ground-truth instance ids, -1 = unknown.
    Features are stored L2-normalised per row as float32.
    3D grounding (optional, see csr_ros.core.geometry): positions (n, 3) room-frame metres, extents (n,)
    metres, position_valid (n,) bool (False: no usable depth; that node's position and extent are 0); view:
    the frame's CameraView (pose and coarse depth), used for visibility. Without them every node is
    appearance-only.
    """

    __slots__ = (
        "_boxes", "_node_features", "_edge_features", "_object_features", "_step", "_instance_ids",
        "_positions", "_extents", "_position_valid", "_view",
    )  # fmt: skip

    def __init__(
        self,
        boxes: np.ndarray | Sequence[Sequence[float]],
        node_features: np.ndarray,
        edge_features: np.ndarray,
        object_features: np.ndarray,
        step: int,
        instance_ids: np.ndarray | Sequence[int] | None = None,
        positions: np.ndarray | None = None,
        extents: np.ndarray | None = None,
        position_valid: np.ndarray | None = None,
        view: CameraView | None = None,
    ) -> None:
        if isinstance(step, bool) or not isinstance(step, int | np.integer):
            raise ValueError(f"step must be an integer, got {type(step).__name__}")
        if step < 0:
            raise ValueError(f"step must be >= 0, got {step}")

        b = _numeric_2d(boxes, "boxes", cols=4).astype(np.float64)
        nf = _numeric_2d(node_features, "node_features")
        ef = _numeric_2d(edge_features, "edge_features")
        of = _numeric_2d(object_features, "object_features")
        n = b.shape[0]
        if nf.shape[0] != n:
            raise ValueError(f"node_features has {nf.shape[0]} rows but there are {n} boxes")
        if of.shape[0] != n:
            raise ValueError(f"object_features has {of.shape[0]} rows but there are {n} boxes")
        if ef.shape[0] != n * (n - 1):
            raise ValueError(
                f"edge_features has {ef.shape[0]} rows but {n} nodes need n*(n-1) = {n * (n - 1)}"
            )
        if nf.shape[1] < 1 or of.shape[1] < 1:
            raise ValueError(f"feature dims must be >= 1, got node {nf.shape[1]} and object {of.shape[1]}")
        if ef.shape[1] != nf.shape[1]:
            raise ValueError(f"edge_features dim {ef.shape[1]} differs from node_features dim {nf.shape[1]}")
        if not np.all(np.isfinite(b)):
            raise ValueError("boxes contain NaN or Inf")
        bad = np.flatnonzero((b[:, 2] <= b[:, 0]) | (b[:, 3] <= b[:, 1]))
        if bad.size:
            raise ValueError(
                f"box {int(bad[0])} is empty or inverted (need x_max > x_min and y_max > y_min): "
                f"{b[bad[0]].tolist()}"
            )

        ids = None
        if instance_ids is not None:
            ids_arr = np.asarray(instance_ids)
            if ids_arr.size == 0 and n == 0:
                ids_arr = ids_arr.reshape(0).astype(np.int64)
            if ids_arr.dtype.kind not in "iu":
                raise ValueError(f"instance_ids must be integers, got dtype {ids_arr.dtype}")
            if ids_arr.shape != (n,):
                raise ValueError(f"instance_ids must have shape ({n},), got {ids_arr.shape}")
            ids_arr = ids_arr.astype(np.int64)
            if np.any(ids_arr < -1):
                raise ValueError("instance_ids must be >= -1 (-1 = unknown)")
            ids = _readonly(ids_arr)

        self._positions, self._extents, self._position_valid = _check_grounding(
            n, positions, extents, position_valid
        )
        if view is not None and not isinstance(view, CameraView):
            raise ValueError(f"view must be a CameraView, got {type(view).__name__}")
        self._view = view
        self._step = int(step)
        self._boxes = _readonly(b.astype(np.float32))
        self._node_features = _readonly(normalize_rows(nf, "node_features"))
        self._edge_features = _readonly(normalize_rows(ef, "edge_features"))
        self._object_features = _readonly(normalize_rows(of, "object_features"))
        self._instance_ids = ids

    @classmethod
    def empty(cls, step: int, feature_dim: int, object_feature_dim: int) -> LocalGraph:
        """A frame without detections."""
        return cls(
            np.zeros((0, 4), np.float32),
            np.zeros((0, feature_dim), np.float32),
            np.zeros((0, feature_dim), np.float32),
            np.zeros((0, object_feature_dim), np.float32),
            step,
        )

    @property
    def boxes(self) -> np.ndarray:
        """(n, 4) float32 boxes [x_min, y_min, x_max, y_max]."""
        return self._boxes

    @property
    def node_features(self) -> np.ndarray:
        """(n, L) float32, L2-normalised rows."""
        return self._node_features

    @property
    def edge_features(self) -> np.ndarray:
        """(n*(n-1), L) float32, L2-normalised rows, `edge_pairs(n)` ordering."""
        return self._edge_features

    @property
    def object_features(self) -> np.ndarray:
        """(n, Lo) float32, L2-normalised rows."""
        return self._object_features

    @property
    def step(self) -> int:
        """Step index of the frame in its trajectory."""
        return self._step

    @property
    def instance_ids(self) -> np.ndarray | None:
        """(n,) int64 ground-truth instance ids (-1 = unknown), or None."""
        return self._instance_ids

    @property
    def positions(self) -> np.ndarray:
        """(n, 3) float64 room-frame positions; rows where `position_valid` is False are 0."""
        return self._positions

    @property
    def extents(self) -> np.ndarray:
        """(n,) float32 extents in metres (0 where the position is invalid)."""
        return self._extents

    @property
    def position_valid(self) -> np.ndarray:
        """(n,) bool: the node has a 3D position."""
        return self._position_valid

    @property
    def view(self) -> CameraView | None:
        """The frame's camera view (pose and coarse depth), or None without depth."""
        return self._view

    @property
    def num_nodes(self) -> int:
        return int(self._boxes.shape[0])

    @property
    def num_edges(self) -> int:
        return int(self._edge_features.shape[0])

    @property
    def feature_dim(self) -> int:
        return int(self._node_features.shape[1])

    @property
    def object_feature_dim(self) -> int:
        return int(self._object_features.shape[1])

    def edge_feature(self, i: int, j: int) -> np.ndarray:
        """Feature of the ordered pair (i, j), i != j."""
        return self._edge_features[edge_index(i, j, self.num_nodes)]

    def __repr__(self) -> str:
        return (
            f"LocalGraph(step={self._step}, nodes={self.num_nodes}, L={self.feature_dim}, "
            f"Lo={self.object_feature_dim})"
        )
