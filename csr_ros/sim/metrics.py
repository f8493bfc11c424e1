"""RoomR rearrangement metrics on our simulator: per-object energy, Success, %FixedStrict, %Misplaced, %E.

The paper (CSR, Gadre et al. 2022) evaluates with the RoomR benchmark (Weihs et al., "Visual Room
Rearrangement", CVPR 2021), whose metric code is AI2-THOR's ai2thor-rearrangement. This module adopts the
benchmark's definitions, written by us for plain ObjectPose data (no AI2-THOR code is used):

- a pose that moved less than 1 cm (body origin) and turned less than 10 "degrees" by the benchmark's rotation
  measure (rotation_distance_deg) is unchanged: IoU 1, energy 0, before any box is compared;
- otherwise the energy is ``0.5 * max(1 - IoU / 0.5, 0) + 0.5 * d``, where d is 0 while the boxes overlap
  (IoU > 0) and ``min(min corner distance / 2.0 m, 1)`` when they do not (object_energy);
- an object is misplaced when its energy is > 0, i.e. IoU < 0.5 and not unchanged; Success, %FixedStrict,
  %Misplaced and %E are counted from that (episode_metrics), as the benchmark's unshuffle task does. The
  benchmark's ``are_poses_equal`` (IoU strictly > 0.5) only ends its episodes early; no metric uses it.

What still differs, and why: the IoU is exact (a convex-polytope intersection, box_iou_3d) where the
benchmark samples 13^3 points of one box (off by up to ~0.16); our rooms have no openable or breakable
objects, so the openness and broken cases of the benchmark's energy never arise; and a held object is parked
far outside the room (csr_ros.sim.env), so an episode that ends with an object in hand scores it as misplaced
with energy 1, where AI2-THOR would score the pose of the object in the agent's hand.

Pure numpy/scipy; boxes are (8, 3) corner arrays in the room frame (ObjectPose.box_corners).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linprog
from scipy.spatial import ConvexHull, HalfspaceIntersection, QhullError
from scipy.spatial.transform import Rotation

from csr_ros.sim.types import ObjectPose

DEFAULT_MIN_IOU = 0.5
DEFAULT_POSITION_BARRIER_M = 2.0
# The benchmark's "unchanged pose" rule: moved less than this (m) and turned less than this (its measure).
UNCHANGED_POSITION_M = 0.01
UNCHANGED_ROTATION_DEG = 10.0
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


def rotation_distance_deg(quaternion_a: np.ndarray, quaternion_b: np.ndarray) -> float:
    """The benchmark's rotation distance between two orientations (quaternions w, x, y, z), in its "degrees".

    As allenact's ``IThorEnvironment.angle_between_rotations``, which RoomR's unchanged-pose rule uses: the L1
    norm of the rotation vector of ``R_a R_b^-1``, times 180 / (2 pi). For a turn about one coordinate axis
    (e.g. a yaw) that is HALF the turn angle in degrees, so the rule's "10 degrees" lets a single-axis turn
    of up to 20 degrees count as unchanged; about an oblique axis it is up to sqrt(3) / 2 of the angle. The
    L1 norm does not change under a signed permutation of the axes, so AI2-THOR's y-up frame gives the same
    value.
    """
    a = Rotation.from_quat(np.roll(np.asarray(quaternion_a, dtype=np.float64), -1))
    b = Rotation.from_quat(np.roll(np.asarray(quaternion_b, dtype=np.float64), -1))
    return float(np.abs((a * b.inv()).as_rotvec()).sum() * 180.0 / (2.0 * np.pi))


def _is_unchanged(position_distance_m: float, rotation_distance: float) -> bool:
    return position_distance_m < UNCHANGED_POSITION_M and rotation_distance < UNCHANGED_ROTATION_DEG


def _position_distance(goal: ObjectPose, current: ObjectPose) -> float:
    return float(
        np.linalg.norm(np.asarray(goal.position, np.float64) - np.asarray(current.position, np.float64))
    )


def pose_unchanged(goal: ObjectPose, current: ObjectPose) -> bool:
    """The benchmark's short cut: moved < 1 cm and turned < 10 (rotation_distance_deg) is unchanged."""
    return _is_unchanged(
        _position_distance(goal, current), rotation_distance_deg(goal.quaternion, current.quaternion)
    )


def min_corner_distance(corners_a: np.ndarray, corners_b: np.ndarray) -> float:
    """Smallest distance between any corner of one box and any corner of the other (8 x 8 pairs), in m."""
    a = np.asarray(corners_a, dtype=np.float64)
    b = np.asarray(corners_b, dtype=np.float64)
    return float(np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2).min())


@dataclass(frozen=True)
class PoseDifference:
    """How far an object is from its goal, as RoomR's energy sees it (see object_energy).

    unchanged: the 1 cm / 10 degree rule held (then iou is 1.0 and no box was compared, as in the benchmark);
    iou: the exact 3D-box IoU otherwise; position_distance_m: between the body origins;
    rotation_distance_deg: the benchmark's measure (rotation_distance_deg); min_corner_distance_m: the
    smallest corner-to-corner distance of the two boxes (used only when iou is 0); energy: in [0, 1].
    """

    unchanged: bool
    iou: float
    position_distance_m: float
    rotation_distance_deg: float
    min_corner_distance_m: float
    energy: float


def pose_difference(
    goal: ObjectPose,
    current: ObjectPose,
    min_iou: float = DEFAULT_MIN_IOU,
    position_barrier_m: float = DEFAULT_POSITION_BARRIER_M,
) -> PoseDifference:
    """Unchanged flag, IoU, distances and energy of ``current`` against ``goal`` (see object_energy)."""
    if not 0.0 < min_iou <= 1.0:
        raise ValueError(f"min_iou must be in (0, 1], got {min_iou}")
    if not position_barrier_m > 0.0:
        raise ValueError(f"position_barrier_m must be > 0, got {position_barrier_m}")
    position = _position_distance(goal, current)
    rotation = rotation_distance_deg(goal.quaternion, current.quaternion)
    corner = min_corner_distance(goal.box_corners, current.box_corners)
    if _is_unchanged(position, rotation):
        return PoseDifference(True, 1.0, position, rotation, corner, 0.0)
    iou = box_iou_3d(goal.box_corners, current.box_corners)
    iou_energy = max(1.0 - iou / min_iou, 0.0)
    distance_energy = 0.0 if iou > 0.0 else min(corner / position_barrier_m, 1.0)
    energy = 0.5 * iou_energy + 0.5 * distance_energy
    return PoseDifference(False, iou, position, rotation, corner, float(energy))


def object_energy(
    goal: ObjectPose,
    current: ObjectPose,
    min_iou: float = DEFAULT_MIN_IOU,
    position_barrier_m: float = DEFAULT_POSITION_BARRIER_M,
) -> float:
    """RoomR's energy in [0, 1] of an object's current pose against its goal pose; 0 means "in place".

    The definition of the RoomR benchmark (Weihs et al., CVPR 2021; ai2thor-rearrangement's
    ``pose_difference_energy`` for a pickupable object), re-stated by us:

    - 0 when the pose is unchanged (pose_unchanged: moved < 1 cm and turned < 10 by the benchmark's measure);
    - otherwise ``0.5 * max(1 - IoU / min_iou, 0) + 0.5 * d``, with ``d = 0`` when IoU > 0 and
      ``d = min(c / position_barrier_m, 1)`` when IoU = 0, c being the smallest distance between any corner of
      the goal box and any corner of the current box (min_iou 0.5, barrier 2.0 m).

    So the energy is 0 from IoU 0.5 up, rises linearly to 0.5 as the IoU falls to 0 (continuous at 0.5), and
    jumps to ``0.5 + 0.5 * d`` once the boxes no longer overlap, reaching 1 at 2 m corner distance.

    What differs from the benchmark: the IoU is exact (box_iou_3d) where the benchmark samples it; our
    objects are neither openable nor breakable (the benchmark's openness and broken energies do not arise);
    and a held object is parked far outside the room, so it has energy 1 (see the module doc).
    """
    return pose_difference(goal, current, min_iou, position_barrier_m).energy


@dataclass(frozen=True)
class ObjectMetrics:
    """Per-object start and end state of an episode (IoU 1.0 where the pose counted as unchanged)."""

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

    An object is misplaced when its energy is > 0 (object_energy), at the start and at the end, as in the
    benchmark's unshuffle task. success: no object misplaced at the end (total end energy 0). fixed_strict:
    fraction of the start-misplaced objects in place at the end, 0 if any object that was in place at the
    start is misplaced at the end. misplaced: end-misplaced count / start-misplaced count (can exceed 1).
    energy_fraction: total end energy / total start energy. When nothing was misplaced at the start, the
    ratios divide by 1 instead of 0: fixed_strict is 1.0 (0.0 if something became misplaced), misplaced is
    the end-misplaced count and energy_fraction the end energy, both 0 when the room is still in order (the
    benchmark leaves those two undefined there; every episode of ours shuffles at least one object, so the
    case does not arise in the evaluation).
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
