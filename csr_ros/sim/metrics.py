"""RoomR rearrangement metrics on our simulator: per-object energy, Success, %FixedStrict, %Misplaced, %E.

The paper (CSR, Gadre et al. 2022) evaluates with the RoomR benchmark, whose metric code is AI2-THOR's
ai2thor-rearrangement. This module is our own re-statement of those metrics from their description (3D-box
IoU with a 0.5 threshold, the distance between corresponding box corners bounded by a 2.0 m barrier), written
for plain ObjectPose data: no AI2-THOR code is used and the energy formula is ours (see object_energy), so
values are comparable across runs of this project, not digit-for-digit with AI2-THOR's.

Pure numpy/scipy; boxes are (8, 3) corner arrays in the room frame (ObjectPose.box_corners).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linprog
from scipy.spatial import ConvexHull, HalfspaceIntersection, QhullError

from csr_ros.sim.types import ObjectPose

DEFAULT_MIN_IOU = 0.5
DEFAULT_POSITION_BARRIER_M = 2.0
# Boxes thinner than this (relative to their size) are degenerate; overlaps thinner than this count as none.
_RELATIVE_EPS = 1e-9


def _box_hull(corners: np.ndarray, name: str) -> ConvexHull:
    corners = np.asarray(corners, dtype=np.float64)
    if corners.shape != (8, 3):
        raise ValueError(f"{name} must be (8, 3) box corners, got shape {corners.shape}")
    if not np.all(np.isfinite(corners)):
        raise ValueError(f"{name} has non-finite corners")
    extent = float(np.ptp(corners, axis=0).max())
    try:
        hull = ConvexHull(corners)
    except QhullError as exc:  # all corners coplanar, collinear or equal
        raise ValueError(f"{name} is a degenerate box (flat or a point)") from exc
    if extent == 0.0 or hull.volume <= _RELATIVE_EPS * extent**3:
        raise ValueError(f"{name} is a degenerate box (volume {hull.volume:g} m^3)")
    return hull


def _unique_rows(rows: np.ndarray) -> np.ndarray:
    _, keep = np.unique(np.round(rows, 9), axis=0, return_index=True)
    return rows[np.sort(keep)]


def _halfspaces(hull: ConvexHull) -> np.ndarray:
    # Each facet row [n, c] means n.x + c <= 0 inside. A triangulated box repeats each face plane (and two
    # equal boxes share planes); repeats are harmless for the LP but make the dual hull of
    # HalfspaceIntersection degenerate, so they are dropped.
    return _unique_rows(hull.equations)


def box_iou_3d(corners_a: np.ndarray, corners_b: np.ndarray) -> float:
    """Exact intersection-over-union of two convex (e.g. oriented) 3D boxes given by their 8 corners.

    The intersection is the polytope of both boxes' halfspaces (scipy HalfspaceIntersection, seeded with the
    Chebyshev centre found by linprog); volumes come from convex hulls. Boxes that only touch or are
    disjoint give 0. Raises ValueError for a malformed or degenerate (zero-volume) box.
    """
    hull_a = _box_hull(corners_a, "corners_a")
    hull_b = _box_hull(corners_b, "corners_b")
    # Disjoint axis-aligned extents: no LP (it can fail numerically for a box parked far away, e.g. held).
    lo_a, hi_a = hull_a.points.min(axis=0), hull_a.points.max(axis=0)
    lo_b, hi_b = hull_b.points.min(axis=0), hull_b.points.max(axis=0)
    if (lo_a >= hi_b).any() or (lo_b >= hi_a).any():
        return 0.0
    halfspaces = _unique_rows(np.vstack([_halfspaces(hull_a), _halfspaces(hull_b)]))
    normals, offsets = halfspaces[:, :3], halfspaces[:, 3]
    norms = np.linalg.norm(normals, axis=1)
    # Chebyshev centre: maximise r subject to n_i.x + r |n_i| <= -c_i (the largest ball inside both).
    result = linprog(
        c=[0.0, 0.0, 0.0, -1.0],
        A_ub=np.hstack([normals, norms[:, None]]),
        b_ub=-offsets,
        bounds=[(None, None)] * 3 + [(0.0, None)],
        method="highs",
    )
    if result.status == 2:  # infeasible even for r = 0: the boxes are disjoint
        return 0.0
    if result.status != 0:
        raise RuntimeError(f"Chebyshev-centre LP failed: {result.message}")
    radius = float(result.x[3])
    scale = max(float(np.ptp(hull_a.points, axis=0).max()), float(np.ptp(hull_b.points, axis=0).max()))
    if radius <= _RELATIVE_EPS * scale:
        return 0.0
    try:
        vertices = HalfspaceIntersection(halfspaces, result.x[:3]).intersections
        intersection = float(ConvexHull(vertices).volume)
    except QhullError:
        # Only a sliver so thin that qhull cannot triangulate it gets here; its volume is ~0.
        return 0.0
    union = hull_a.volume + hull_b.volume - intersection
    return float(np.clip(intersection / union, 0.0, 1.0))


@dataclass(frozen=True)
class PoseDifference:
    """How far an object is from its goal: box IoU, mean corner distance (m) and the resulting energy."""

    iou: float
    mean_corner_distance_m: float
    energy: float


def pose_difference(
    goal: ObjectPose,
    current: ObjectPose,
    min_iou: float = DEFAULT_MIN_IOU,
    position_barrier_m: float = DEFAULT_POSITION_BARRIER_M,
) -> PoseDifference:
    """IoU, mean corner distance and energy of ``current`` against ``goal`` (see object_energy)."""
    if not 0.0 < min_iou <= 1.0:
        raise ValueError(f"min_iou must be in (0, 1], got {min_iou}")
    if not position_barrier_m > 0.0:
        raise ValueError(f"position_barrier_m must be > 0, got {position_barrier_m}")
    iou = box_iou_3d(goal.box_corners, current.box_corners)
    goal_corners = np.asarray(goal.box_corners, dtype=np.float64)
    current_corners = np.asarray(current.box_corners, dtype=np.float64)
    # Corner i of one box corresponds to corner i of the other (same object, same corner order), so a turned
    # object is far from its goal even when its box overlaps the goal box.
    distance = float(np.linalg.norm(goal_corners - current_corners, axis=1).mean())
    if iou >= min_iou:
        energy = 0.0
    else:
        energy = 0.5 * (1.0 - iou) + 0.5 * min(1.0, distance / position_barrier_m)
    return PoseDifference(iou=iou, mean_corner_distance_m=distance, energy=float(energy))


def object_energy(
    goal: ObjectPose,
    current: ObjectPose,
    min_iou: float = DEFAULT_MIN_IOU,
    position_barrier_m: float = DEFAULT_POSITION_BARRIER_M,
) -> float:
    """Energy in [0, 1] of an object's current pose against its goal pose; 0 means "in place".

    RoomR's ingredients (ai2thor-rearrangement), re-stated by us: an object whose 3D box overlaps its goal
    box with IoU >= min_iou (0.5) has energy 0. Otherwise the energy is
    ``0.5 * (1 - IoU) + 0.5 * min(1, mean_corner_distance / position_barrier_m)``: half from the missing
    overlap, half from how far the box corners are from their goal positions, saturating at the 2.0 m
    barrier. It is therefore > 0.25 for every misplaced object, and 1 for one >= 2 m away with no overlap.
    """
    return pose_difference(goal, current, min_iou, position_barrier_m).energy


@dataclass(frozen=True)
class ObjectMetrics:
    """Per-object start and end state of an episode."""

    start_energy: float
    end_energy: float
    start_iou: float
    end_iou: float
    misplaced_at_start: bool
    misplaced_at_end: bool

    @property
    def fixed(self) -> bool:
        """Misplaced at the start and in place at the end."""
        return self.misplaced_at_start and not self.misplaced_at_end


@dataclass(frozen=True)
class RoomRMetrics:
    """RoomR episode metrics. Rates are fractions in [0, 1] (x100 for the paper's percentages).

    success: no object misplaced at the end. fixed_strict: fraction of the start-misplaced objects in place at
    the end, 0 if any object that was in place at the start is misplaced at the end. misplaced: end-misplaced
    count / start-misplaced count (can exceed 1). energy_fraction: total end energy / total start energy.
    When nothing was misplaced at the start, the ratios divide by 1 instead of 0: fixed_strict is 1.0 (0.0 if
    something became misplaced), misplaced is the end-misplaced count and energy_fraction the end energy,
    both 0 when the room is still in order.
    """

    success: bool
    fixed_strict: float
    misplaced: float
    energy_fraction: float
    num_start_misplaced: int
    num_end_misplaced: int
    newly_misplaced: tuple[int, ...]
    per_object: dict[int, ObjectMetrics]


def episode_metrics(
    goal: Mapping[int, ObjectPose],
    start: Mapping[int, ObjectPose],
    end: Mapping[int, ObjectPose],
    min_iou: float = DEFAULT_MIN_IOU,
    position_barrier_m: float = DEFAULT_POSITION_BARRIER_M,
) -> RoomRMetrics:
    """RoomR metrics of one episode from object poses keyed by instance id.

    goal: the walkthrough (goal) configuration; start: the unshuffle configuration the agent started from;
    end: where the objects are when the agent stops. All three must hold the same ids (else ValueError).
    """
    ids = set(goal)
    if set(start) != ids or set(end) != ids:
        problems = []
        for name, poses in (("start", start), ("end", end)):
            if missing := sorted(ids - set(poses)):
                problems.append(f"{name} lacks {missing}")
            if extra := sorted(set(poses) - ids):
                problems.append(f"{name} has ids not in goal {extra}")
        raise ValueError("object id sets differ: " + "; ".join(problems))
    per_object: dict[int, ObjectMetrics] = {}
    for object_id in sorted(ids):
        before = pose_difference(goal[object_id], start[object_id], min_iou, position_barrier_m)
        after = pose_difference(goal[object_id], end[object_id], min_iou, position_barrier_m)
        per_object[object_id] = ObjectMetrics(
            start_energy=before.energy,
            end_energy=after.energy,
            start_iou=before.iou,
            end_iou=after.iou,
            misplaced_at_start=before.energy > 0.0,
            misplaced_at_end=after.energy > 0.0,
        )
    objects = per_object.values()
    num_start = sum(m.misplaced_at_start for m in objects)
    num_end = sum(m.misplaced_at_end for m in objects)
    num_fixed = sum(m.fixed for m in objects)
    newly = tuple(i for i, m in per_object.items() if m.misplaced_at_end and not m.misplaced_at_start)
    start_energy = sum(m.start_energy for m in objects)
    end_energy = sum(m.end_energy for m in objects)
    if newly:
        fixed_strict = 0.0
    else:
        fixed_strict = num_fixed / num_start if num_start else 1.0
    return RoomRMetrics(
        success=num_end == 0,
        fixed_strict=float(fixed_strict),
        misplaced=num_end / max(num_start, 1),
        energy_fraction=end_energy / start_energy if start_energy > 0.0 else end_energy,
        num_start_misplaced=num_start,
        num_end_misplaced=num_end,
        newly_misplaced=newly,
        per_object=per_object,
    )
