"""RoomR metrics: exact 3D-box IoU, per-object energy and episode metrics on constructed episodes."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from csr_ros.sim.metrics import (
    box_iou_3d,
    episode_metrics,
    object_energy,
    pose_difference,
    pose_unchanged,
    rotation_distance_deg,
)
from csr_ros.sim.types import ObjectPose

UNIT_CORNERS = np.array(list(itertools.product([-0.5, 0.5], repeat=3)), dtype=np.float64)


def box(center, size=(1.0, 1.0, 1.0), rotation: Rotation | None = None) -> np.ndarray:
    """(8, 3) corners of a box with the given centre, size and orientation (fixed corner order)."""
    corners = UNIT_CORNERS * np.asarray(size, dtype=np.float64)
    if rotation is not None:
        corners = rotation.apply(corners)
    return corners + np.asarray(center, dtype=np.float64)


def pose(center, size=(0.2, 0.2, 0.2), yaw_deg: float = 0.0) -> ObjectPose:
    rotation = Rotation.from_euler("z", yaw_deg, degrees=True)
    wxyz = np.roll(rotation.as_quat(), 1)
    return ObjectPose(np.asarray(center, float), wxyz, box(center, size, rotation))


def inside(points: np.ndarray, corners: np.ndarray, rotation: Rotation, size) -> np.ndarray:
    """Which points lie inside the box with these corners (centre = corner mean)."""
    local = rotation.inv().apply(points - corners.mean(axis=0))
    return np.all(np.abs(local) <= np.asarray(size) / 2, axis=1)


# -- IoU --------


def test_iou_identical_boxes_is_one() -> None:
    corners = box([1.0, 2.0, 0.5], (0.3, 0.5, 0.7), Rotation.from_euler("xyz", [10, 20, 30], degrees=True))
    assert box_iou_3d(corners, corners) == pytest.approx(1.0, abs=1e-9)


def test_iou_corner_order_does_not_matter() -> None:
    corners = box([0, 0, 0], (1, 2, 3))
    shuffled = corners[np.random.default_rng(0).permutation(8)]
    assert box_iou_3d(corners, shuffled) == pytest.approx(1.0, abs=1e-9)


@pytest.mark.parametrize("offset", [(2.0, 0, 0), (0, 5.0, 0), (0, 0, -1.5), (1.0, 0, 0), (3, 3, 3)])
def test_iou_disjoint_or_touching_is_zero(offset) -> None:
    assert box_iou_3d(box([0, 0, 0]), box(offset)) == 0.0


def test_iou_half_overlapping_cubes_is_one_third() -> None:
    # Overlap 0.5 of each unit cube: 0.5 / (1 + 1 - 0.5).
    assert box_iou_3d(box([0, 0, 0]), box([0.5, 0, 0])) == pytest.approx(1 / 3, abs=1e-9)


def test_iou_contained_box() -> None:
    assert box_iou_3d(box([0, 0, 0], (2, 2, 2)), box([0.2, 0.1, 0], (1, 1, 1))) == pytest.approx(1 / 8)


def test_iou_cube_rotated_45_deg_about_its_axis() -> None:
    # A unit square and the same square turned 45 deg overlap in a regular octagon of area 2 (sqrt 2 - 1).
    octagon = 2 * (np.sqrt(2) - 1)
    expected = octagon / (2 - octagon)
    rotated = box([0, 0, 0], rotation=Rotation.from_euler("z", 45, degrees=True))
    assert box_iou_3d(box([0, 0, 0]), rotated) == pytest.approx(expected, abs=1e-9)


def test_iou_oriented_boxes_match_monte_carlo() -> None:
    rng = np.random.default_rng(7)
    rot_a = Rotation.from_euler("xyz", [15, -30, 50], degrees=True)
    rot_b = Rotation.from_euler("xyz", [-40, 10, 5], degrees=True)
    size_a, size_b = (1.0, 0.6, 0.8), (0.7, 1.1, 0.5)
    a = box([0, 0, 0], size_a, rot_a)
    b = box([0.3, -0.2, 0.15], size_b, rot_b)
    lo = np.minimum(a.min(0), b.min(0))
    hi = np.maximum(a.max(0), b.max(0))
    points = rng.uniform(lo, hi, size=(400_000, 3))
    in_a = inside(points, a, rot_a, size_a)
    in_b = inside(points, b, rot_b, size_b)
    estimate = np.sum(in_a & in_b) / np.sum(in_a | in_b)
    assert 0.1 < estimate < 0.9  # a genuine partial overlap
    assert box_iou_3d(a, b) == pytest.approx(estimate, abs=0.01)


def test_iou_is_symmetric() -> None:
    a = box([0, 0, 0], (1, 2, 1), Rotation.from_euler("z", 20, degrees=True))
    b = box([0.4, 0.3, 0.2], (1.5, 0.5, 1), Rotation.from_euler("y", 35, degrees=True))
    assert box_iou_3d(a, b) == pytest.approx(box_iou_3d(b, a), abs=1e-12)


@pytest.mark.parametrize(
    "bad",
    [
        box([0, 0, 0], (1, 1, 0)),  # flat
        np.zeros((8, 3)),  # a point
        np.zeros((6, 3)),  # wrong shape
        np.full((8, 3), np.nan),
    ],
)
def test_iou_degenerate_boxes_raise(bad) -> None:
    with pytest.raises(ValueError):
        box_iou_3d(bad, box([0, 0, 0]))
    with pytest.raises(ValueError):
        box_iou_3d(box([0, 0, 0]), bad)


# -- energy: RoomR's definition on constructed cases --------
#
# Expected values come from closed forms (IoU of shifted or crossed boxes, corner distances), not from the
# code under test: energy = 0.5 * max(1 - IoU / 0.5, 0) + (IoU == 0) * 0.5 * min(c / 2.0, 1), c the smallest
# corner-to-corner distance, and 0 for a pose moved < 1 cm and turned < 10 by the benchmark's measure.

CUBE = (0.2, 0.2, 0.2)
PLATE = (0.25, 0.25, 0.02)
STICK = (0.4, 0.01, 0.01)


def official_iou_energy(iou: float) -> float:
    return 0.5 * max(1.0 - iou / 0.5, 0.0)


def rotated_pose(center, size, rotation: Rotation) -> ObjectPose:
    wxyz = np.roll(rotation.as_quat(), 1)
    return ObjectPose(np.asarray(center, float), wxyz, box(center, size, rotation))


def test_energy_zero_at_the_goal() -> None:
    goal = pose([1, 1, 0.5])
    diff = pose_difference(goal, goal)
    assert diff.unchanged and diff.iou == 1.0 and diff.energy == 0.0


def test_plate_9_mm_above_its_goal_is_unchanged() -> None:
    goal, current = pose([1, 1, 0.8], PLATE), pose([1, 1, 0.809], PLATE)
    # Without the 1 cm rule it would be misplaced: the 2 cm plates overlap 11 of 29 mm, IoU 0.38 < 0.5.
    assert box_iou_3d(goal.box_corners, current.box_corners) == pytest.approx(11 / 29, abs=1e-9)
    assert pose_unchanged(goal, current)
    diff = pose_difference(goal, current)
    assert diff.unchanged and diff.energy == 0.0


@pytest.mark.parametrize(("dz", "unchanged"), [(0.0099, True), (0.0101, False)])
def test_the_1_cm_rule_is_strict(dz: float, unchanged: bool) -> None:
    goal, current = pose([0, 0, 0.8], PLATE), pose([0, 0, 0.8 + dz], PLATE)
    iou = (0.02 - dz) / (0.02 + dz)
    diff = pose_difference(goal, current)
    assert diff.unchanged is unchanged
    assert diff.energy == pytest.approx(0.0 if unchanged else official_iou_energy(iou), abs=1e-6)
    assert unchanged or diff.energy > 0.15


@pytest.mark.parametrize("dz", [0.02, 0.05])
def test_plate_2_and_5_cm_above_its_goal_is_misplaced(dz: float) -> None:
    # A 2 cm plate lifted 2 cm sits on its goal box (touching: IoU 0, coinciding corners), 5 cm leaves 3 cm.
    goal, current = pose([1, 1, 0.8], PLATE), pose([1, 1, 0.8 + dz], PLATE)
    diff = pose_difference(goal, current)
    assert not diff.unchanged and diff.iou == 0.0
    corner = dz - PLATE[2]
    assert diff.min_corner_distance_m == pytest.approx(corner, abs=1e-9)
    assert diff.energy == pytest.approx(0.5 + 0.5 * corner / 2.0, abs=1e-6)


def test_cube_2_cm_sideways_is_in_place_by_iou() -> None:
    goal, current = pose([1, 1, 0.5]), pose([1.02, 1, 0.5])
    diff = pose_difference(goal, current)
    assert not diff.unchanged  # 2 cm is past the 1 cm rule ...
    assert diff.iou == pytest.approx(0.18 / 0.22)  # ... but the IoU is >= 0.5
    assert diff.energy == 0.0


@pytest.mark.parametrize(
    ("yaw_deg", "unchanged"),
    # The benchmark's rotation measure is half the angle for a turn about one axis: < 10 up to 20 degrees.
    [(5.0, True), (15.0, True), (19.0, True), (21.0, False), (25.0, False), (60.0, False)],
)
def test_a_thin_stick_turned_in_place(yaw_deg: float, unchanged: bool) -> None:
    goal = pose([1, 1, 0.8], STICK)
    current = pose([1, 1, 0.8], STICK, yaw_deg=yaw_deg)
    diff = pose_difference(goal, current)
    assert diff.rotation_distance_deg == pytest.approx(yaw_deg / 2)
    assert diff.unchanged is unchanged
    # Two crossed sticks (width w, length L, same height) overlap in a w x w / sin(a) parallelogram.
    length, width = STICK[0], STICK[1]
    cross = width**2 / np.sin(np.radians(yaw_deg))
    iou = cross / (2 * length * width - cross)
    assert iou < 0.5  # the rule, not the IoU, is what puts a turned stick in place
    if not unchanged:
        assert diff.iou == pytest.approx(iou, rel=1e-6)
    assert diff.energy == pytest.approx(0.0 if unchanged else official_iou_energy(iou), abs=1e-6)


def test_rotation_distance_is_the_benchmark_measure() -> None:
    identity = np.array([1.0, 0.0, 0.0, 0.0])
    yaw = np.roll(Rotation.from_euler("z", 30, degrees=True).as_quat(), 1)
    assert rotation_distance_deg(identity, yaw) == pytest.approx(15.0)
    assert rotation_distance_deg(yaw, identity) == pytest.approx(15.0)
    assert rotation_distance_deg(yaw, -yaw) == pytest.approx(0.0, abs=1e-9)  # q and -q: the same rotation
    # About an oblique axis the L1 norm of the rotation vector counts: sqrt(3) / 2 of the angle here.
    oblique = Rotation.from_rotvec(np.radians(10.0) * np.ones(3) / np.sqrt(3))
    assert rotation_distance_deg(identity, np.roll(oblique.as_quat(), 1)) == pytest.approx(5 * np.sqrt(3))
    # A 2 mm move with that 10 degree oblique turn: 8.66 < 10, unchanged.
    goal = pose([0, 0, 0.8], STICK)
    assert pose_unchanged(goal, rotated_pose([0.002, 0, 0.8], STICK, oblique))
    assert not pose_unchanged(goal, rotated_pose([0.002, 0, 0.8], STICK, oblique * oblique))


@pytest.mark.parametrize("gap", [1e-3, 1e-4, 1e-5])
def test_energy_is_continuous_at_iou_one_half(gap: float) -> None:
    # Cubes of side a shifted by s along x: IoU (a - s) / (a + s), 0.5 at s = a / 3.
    goal, side = pose([0, 0, 0.5]), CUBE[0]
    for s in (side / 3 - gap, side / 3, side / 3 + gap):
        iou = (side - s) / (side + s)
        diff = pose_difference(goal, pose([s, 0, 0.5]))
        assert diff.iou == pytest.approx(iou, abs=1e-9)
        assert diff.energy == pytest.approx(official_iou_energy(iou), abs=1e-6)
    below = object_energy(goal, pose([side / 3 + gap, 0, 0.5]))
    above = object_energy(goal, pose([side / 3 - gap, 0, 0.5]))
    assert above == 0.0
    assert 0.0 < below < 10 * gap  # no jump below the threshold


@pytest.mark.parametrize("s", [0.02, 0.05, 0.08, 0.1, 0.15, 0.19, 0.199])
def test_energy_of_partial_overlaps_is_the_iou_term_only(s: float) -> None:
    goal, side = pose([0, 0, 0.5]), CUBE[0]
    iou = (side - s) / (side + s)
    diff = pose_difference(goal, pose([s, 0, 0.5]))
    assert diff.iou == pytest.approx(iou, abs=1e-9)
    assert diff.energy == pytest.approx(official_iou_energy(iou), abs=1e-6)
    assert diff.energy < 0.5  # no distance term while the boxes overlap


@pytest.mark.parametrize("centre_distance", [0.2, 0.3, 0.7, 1.2, 2.2, 5.0])
def test_energy_with_no_overlap_adds_the_corner_distance_term(centre_distance: float) -> None:
    # Cubes side by side along x: the nearest corners face each other, centre_distance - side apart.
    goal = pose([0, 0, 0.5])
    gap = centre_distance - CUBE[0]
    diff = pose_difference(goal, pose([centre_distance, 0, 0.5]))
    assert diff.iou == 0.0
    assert diff.min_corner_distance_m == pytest.approx(gap)
    assert diff.energy == pytest.approx(0.5 + 0.5 * min(gap / 2.0, 1.0), abs=1e-6)


@pytest.mark.parametrize("offset", [0.25, 0.6, 1.0])
def test_energy_with_no_overlap_on_a_diagonal(offset: float) -> None:
    # Moved diagonally in x and y: the nearest corners are sqrt(2) (offset - side) apart.
    goal = pose([0, 0, 0.5])
    corner = np.sqrt(2) * (offset - CUBE[0])
    diff = pose_difference(goal, pose([offset, offset, 0.5]))
    assert diff.iou == 0.0
    assert diff.min_corner_distance_m == pytest.approx(corner)
    assert diff.energy == pytest.approx(0.5 + 0.5 * min(corner / 2.0, 1.0), abs=1e-6)


def test_energy_parameters() -> None:
    goal, current = pose([0, 0, 0.5]), pose([0.1, 0, 0.5])  # IoU 1/3
    assert object_energy(goal, current) == pytest.approx(0.5 * (1 - (1 / 3) / 0.5))
    assert object_energy(goal, current, min_iou=0.3) == 0.0
    assert object_energy(goal, current, min_iou=0.4) == pytest.approx(0.5 * (1 - (1 / 3) / 0.4))
    far = pose([0.5, 0, 0.5])  # no overlap, nearest corners 0.3 m apart
    assert object_energy(goal, far, position_barrier_m=1.0) == pytest.approx(0.5 + 0.5 * 0.3)
    assert object_energy(goal, far, position_barrier_m=0.1) == pytest.approx(1.0)
    with pytest.raises(ValueError):
        object_energy(goal, current, min_iou=0.0)
    with pytest.raises(ValueError):
        object_energy(goal, current, position_barrier_m=0.0)


# -- episodes --------

GOAL = {1: pose([0, 0, 0.5]), 2: pose([1, 0, 0.5]), 3: pose([2, 0, 0.5]), 4: pose([3, 0, 0.5])}


def shuffled(*moved: int, dx: float = 1.0) -> dict[int, ObjectPose]:
    """GOAL with the given ids moved dx along y (far enough to have zero IoU)."""
    poses = dict(GOAL)
    for i in moved:
        center = GOAL[i].position + np.array([0.0, dx, 0.0])
        poses[i] = pose(center)
    return poses


def test_episode_nothing_moved() -> None:
    m = episode_metrics(GOAL, GOAL, GOAL)
    assert m.success and m.fixed_strict == 1.0 and m.misplaced == 0.0 and m.energy_fraction == 0.0
    assert m.num_start_misplaced == 0 and m.num_end_misplaced == 0 and m.newly_misplaced == ()


def test_episode_nothing_misplaced_at_start_but_agent_breaks_something() -> None:
    m = episode_metrics(GOAL, GOAL, shuffled(2))
    assert not m.success and m.fixed_strict == 0.0 and m.newly_misplaced == (2,)
    assert m.misplaced == 1.0  # divided by 1, not 0
    assert m.energy_fraction == pytest.approx(m.per_object[2].end_energy)


def test_episode_all_fixed() -> None:
    m = episode_metrics(GOAL, shuffled(1, 3), GOAL)
    assert m.success and m.fixed_strict == 1.0 and m.misplaced == 0.0 and m.energy_fraction == 0.0
    assert m.num_start_misplaced == 2 and m.num_end_misplaced == 0
    assert m.per_object[1].fixed and m.per_object[3].fixed and not m.per_object[2].fixed


def test_episode_fixed_to_within_the_iou_threshold_counts_as_fixed() -> None:
    nearly = dict(GOAL)
    nearly[1] = pose(GOAL[1].position + [0.02, 0.0, 0.0])
    m = episode_metrics(GOAL, shuffled(1), nearly)
    assert m.success and m.fixed_strict == 1.0


def test_episode_none_fixed() -> None:
    start = shuffled(1, 2)
    m = episode_metrics(GOAL, start, start)
    assert not m.success and m.fixed_strict == 0.0
    assert m.misplaced == 1.0 and m.energy_fraction == pytest.approx(1.0)
    assert m.num_start_misplaced == 2 and m.num_end_misplaced == 2 and m.newly_misplaced == ()


def test_episode_one_fixed_one_made_worse_is_strictly_zero() -> None:
    start = shuffled(1)
    end = shuffled(3)  # 1 put back, 3 (in place at the start) knocked away
    m = episode_metrics(GOAL, start, end)
    assert not m.success
    assert m.fixed_strict == 0.0
    assert m.newly_misplaced == (3,)
    assert m.misplaced == 1.0
    assert m.per_object[1].fixed


def test_episode_partial() -> None:
    start = shuffled(1, 2, 3, 4)
    end = dict(start)
    end[1] = GOAL[1]  # fixed
    end[2] = pose(GOAL[2].position + [0.0, 0.3, 0.0])  # closer, still misplaced
    m = episode_metrics(GOAL, start, end)
    assert not m.success
    assert m.fixed_strict == pytest.approx(1 / 4)
    assert m.misplaced == pytest.approx(3 / 4)
    start_e = sum(p.start_energy for p in m.per_object.values())
    end_e = sum(p.end_energy for p in m.per_object.values())
    assert m.energy_fraction == pytest.approx(end_e / start_e)
    assert 0.0 < m.energy_fraction < 3 / 4  # object 2 got closer
    assert m.per_object[2].end_energy < m.per_object[2].start_energy


def test_episode_misplaced_can_exceed_one() -> None:
    m = episode_metrics(GOAL, shuffled(1), shuffled(1, 2, 3))
    assert m.misplaced == 3.0 and m.fixed_strict == 0.0 and m.newly_misplaced == (2, 3)


def test_episode_mismatched_ids_raise() -> None:
    fewer = {k: v for k, v in GOAL.items() if k != 4}
    with pytest.raises(ValueError, match="start lacks \\[4\\]"):
        episode_metrics(GOAL, fewer, GOAL)
    with pytest.raises(ValueError, match="end has ids not in goal \\[9\\]"):
        episode_metrics(GOAL, GOAL, {**GOAL, 9: GOAL[1]})


def test_iou_with_a_box_parked_far_away_is_zero() -> None:
    # A held object is parked far outside the room; the LP used to fail numerically on such pairs.
    small = box([1.2, 3.4, 0.8], size=(0.1, 0.07, 0.12), rotation=Rotation.from_euler("z", 33, degrees=True))
    parked = box([1000.0, 1000.0, -50.0], size=(0.1, 0.07, 0.12))
    assert box_iou_3d(small, parked) == 0.0
    assert object_energy(pose([1.2, 3.4, 0.8]), pose([1000.0, 1000.0, -50.0])) == pytest.approx(1.0)


def handmade_episode(knock_object_5: bool) -> tuple[dict, dict, dict]:
    """Cubes 1, 3, 4, 5 and plate 2 in a row; 1-4 shuffled 1 m along y; 5 optionally knocked 0.5 m."""
    goal = {i: pose([float(i), 0.0, 0.5], PLATE if i == 2 else CUBE) for i in range(1, 6)}
    start = dict(goal)
    for i in range(1, 5):
        start[i] = pose(goal[i].position + [0.0, 1.0, 0.0], PLATE if i == 2 else CUBE)
    end = dict(start)
    end[1] = goal[1]  # put back exactly
    end[2] = pose(goal[2].position + [0.0, 0.0, 0.009], PLATE)  # 9 mm above: unchanged
    end[3] = pose(goal[3].position + [0.1, 0.0, 0.0])  # IoU 1/3: still misplaced
    if knock_object_5:
        end[5] = pose(goal[5].position + [0.0, 0.5, 0.0])
    return goal, start, end


@pytest.mark.parametrize("knock_object_5", [False, True])
def test_episode_fractions_on_a_handmade_episode(knock_object_5: bool) -> None:
    m = episode_metrics(*handmade_episode(knock_object_5))
    # Start: the cubes 1 m off have nearest corners 0.8 m away, the plate 0.75 m.
    cube_far, plate_far = 0.5 + 0.5 * 0.8 / 2, 0.5 + 0.5 * 0.75 / 2
    start_energy = 3 * cube_far + plate_far
    # End: 1 and 2 in place, 3 at IoU 1/3, 4 where it started, 5 knocked 0.5 m (nearest corners 0.3 m).
    end_energies = {1: 0.0, 2: 0.0, 3: 0.5 * (1 - (1 / 3) / 0.5), 4: cube_far}
    end_energies[5] = 0.5 + 0.5 * 0.3 / 2 if knock_object_5 else 0.0
    for i, energy in end_energies.items():
        assert m.per_object[i].end_energy == pytest.approx(energy, abs=1e-9)
    assert m.per_object[2].end_iou == 1.0 and m.per_object[2].fixed  # by the 1 cm rule
    assert m.num_start_misplaced == 4
    assert m.energy_fraction == pytest.approx(sum(end_energies.values()) / start_energy, abs=1e-6)
    assert not m.success
    if knock_object_5:
        assert m.newly_misplaced == (5,) and m.fixed_strict == 0.0
        assert m.misplaced == pytest.approx(3 / 4)
    else:
        assert m.newly_misplaced == () and m.fixed_strict == pytest.approx(2 / 4)
        assert m.misplaced == pytest.approx(2 / 4)


def test_episode_all_back_within_the_rules_is_a_success() -> None:
    goal, start, _ = handmade_episode(False)
    end = dict(goal)
    end[2] = pose(goal[2].position + [0.0, 0.0, 0.009], PLATE)  # unchanged by the 1 cm rule
    end[3] = pose(goal[3].position + [0.05, 0.0, 0.0])  # IoU 0.15 / 0.25 = 0.6 >= 0.5
    m = episode_metrics(goal, start, end)
    assert m.success and m.fixed_strict == 1.0 and m.misplaced == 0.0 and m.energy_fraction == 0.0
