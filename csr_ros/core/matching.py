"""M_CSR's matching: which node of a frame's local graph is which node of the scene graph.

Hungarian matching (maximise) of the cosine similarity between local and global node features, a match iff
sim > match_threshold (strictly); an unmatched local node becomes a new global node (see merging.py).

3D grounding (issue: geometric matching). With a `GeometricMatching`, M_CSR scores a local node i against a
global node j, both with positions, as cos(i, j) - distance_weight * |p_i - p_j|, and refuses the pair
outright when the distance exceeds the gate max(gate_m, gate_extent_factor * min(extent_i, extent_j)) (large
objects are seen in parts, so their lifted positions spread by about their size; the smaller extent keeps a
small object off a large one's node); such a pair matches when the score is above
geometry.match_threshold. Beyond that gate a pair is still allowed within wide_gate_extent_factor * the
LARGER extent, if that extent is at least wide_min_extent_m and the smaller one at least
wide_min_smaller_extent_m, when its cosine is above wide_match_threshold: two partial views of a bed or a
counter lift to places up to its size apart, and only a near-identical appearance lets the wider gate in (a
cup on a table does not look like the table). A partial view of a large object is itself not cup-sized,
while the learned detector's box on a cup is, and its features can look like the table's under it. A pair
where either position is missing is scored by appearance alone against match_threshold, exactly as without
geometry.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from csr_ros.core.local_graph import LocalGraph

__all__ = ["GeometricMatching", "check_assignment", "hungarian_match", "match_nodes", "validate_threshold"]

# A pair refused by the gate scores this, far below any threshold, so Hungarian never needs it.
_REFUSED = -1e3
# M_CSR's match threshold: the paper's is 0.5; 0.65 is calibrated on val for the shipped encoder
# (calibrate_thresholds, docs/encoders.md). SceneGraph and MapConfig default to it.
MATCH_THRESHOLD = 0.65


def validate_threshold(value: object, name: str) -> float:
    """A similarity threshold as float; ValueError unless it is a finite number in [-1, 1]."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"{name} must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value) or not -1.0 <= value <= 1.0:
        raise ValueError(f"{name} must be finite and in [-1, 1], got {value!r}")
    return value


@dataclass(frozen=True)
class GeometricMatching:
    """M_CSR's 3D gate and weight (see the module docstring); the graph_builder's geometry parameters."""

    match_threshold: float = 0.4  # calibrate_geometry: best moved-object F1 near the best tracking ARI
    distance_weight: float = 0.0  # score lost per metre of distance
    gate_m: float = 0.1
    gate_extent_factor: float = 1.0
    wide_gate_extent_factor: float = 0.75  # 0: no wide gate
    wide_match_threshold: float = 0.7
    wide_min_extent_m: float = 0.6
    wide_min_smaller_extent_m: float = 0.3  # val rooms (stop 39): fewer small objects absorbed by furniture

    def __post_init__(self) -> None:
        validate_threshold(self.match_threshold, "geometry match_threshold")
        validate_threshold(self.wide_match_threshold, "geometry wide_match_threshold")
        for name in ("distance_weight", "gate_m", "gate_extent_factor", "wide_gate_extent_factor",
                     "wide_min_extent_m", "wide_min_smaller_extent_m"):  # fmt: skip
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

    def wide_gates(self, extents_a: np.ndarray, extents_b: np.ndarray) -> np.ndarray:
        """(n, m) wide gate distances: from the LARGER extent, for near-identical pairs only; -1 (none) where
        the larger extent is under wide_min_extent_m or the smaller under wide_min_smaller_extent_m."""
        a = np.asarray(extents_a, np.float64)[:, None]
        b = np.asarray(extents_b, np.float64)[None]
        larger, smaller = np.maximum(a, b), np.minimum(a, b)
        wide = (larger >= self.wide_min_extent_m) & (smaller >= self.wide_min_smaller_extent_m)
        return np.where(wide, self.wide_gate_extent_factor * larger, -1.0)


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


def match_nodes(
    x: np.ndarray,
    nodes: Mapping[str, np.ndarray],
    match_threshold: float,
    geometry: GeometricMatching | None = None,
    local: LocalGraph | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """M_CSR's assignment of L2-normalised local node features x (n, L) to the global nodes.

    nodes: the global nodes' columns "feature" (N, L), "position" (N, 3), "extent" (N,) and "position_valid"
    (N,). Without geometry or without the local graph (its positions) the match is by appearance alone.
    Returns (assignment (n,) int64 with -1 = a new node, similarity (n,) float32 with NaN where -1).
    """
    n_global = nodes["feature"].shape[0]
    if x.shape[0] == 0 or n_global == 0:
        return hungarian_match(np.zeros((x.shape[0], n_global), np.float32), match_threshold)
    similarity = x @ nodes["feature"].T
    g = geometry
    if g is None or local is None:
        return hungarian_match(similarity, match_threshold)
    both = local.position_valid[:, None] & nodes["position_valid"][None, :]
    if not both.any():
        return hungarian_match(similarity, match_threshold)
    distance = np.linalg.norm(local.positions[:, None, :] - nodes["position"][None], axis=2)
    wide = (distance <= g.wide_gates(local.extents, nodes["extent"])) & (similarity > g.wide_match_threshold)
    gated = both & (distance > g.gates(local.extents, nodes["extent"])) & ~wide
    score = np.where(both, similarity - g.distance_weight * distance, similarity)
    score = np.where(gated, _REFUSED, score)
    threshold = np.where(both, g.match_threshold, match_threshold)
    rows, cols = linear_sum_assignment(score, maximize=True)
    ok = score[rows, cols] > threshold[rows, cols]
    assignment = np.full(x.shape[0], -1, dtype=np.int64)
    sims = np.full(x.shape[0], np.nan, dtype=np.float32)
    assignment[rows[ok]] = cols[ok]
    sims[rows[ok]] = similarity[rows[ok], cols[ok]]
    return assignment, sims


def check_assignment(
    assignment: np.ndarray, x: np.ndarray, features: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """An oracle's matching instead of M_CSR's, validated against the N global node `features` (N, L).

    Per local node an existing global id or -1 for a new node, no global id twice; ValueError otherwise.
    Returns (a copy of the assignment as int64, the cosine similarity (n,) float32 of each matched pair).
    """
    n_global = features.shape[0]
    a = np.asarray(assignment)
    if a.shape != (x.shape[0],) or a.dtype.kind not in "iu":
        raise ValueError(f"assignment must be ({x.shape[0]},) integers, got {a.shape} {a.dtype}")
    a = a.astype(np.int64)
    known = a[a >= 0]
    if (a < -1).any() or (known >= n_global).any() or np.unique(known).size != known.size:
        raise ValueError(
            f"assignment entries must be -1 or distinct node ids below {n_global}, got {a.tolist()}"
        )
    sims = np.full(a.shape, np.nan, np.float32)
    if known.size:
        sims[a >= 0] = np.einsum("ij,ij->i", x[a >= 0], features[known])
    return a.copy(), sims
