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


# -- energy --------


def test_energy_zero_in_place_and_above_the_iou_threshold() -> None:
    goal = pose([1, 1, 0.5])
    assert object_energy(goal, goal) == 0.0
    # Moved 2 cm of a 20 cm cube: IoU 0.18 / 0.22 = 0.82 >= 0.5.
    assert object_energy(goal, pose([1.02, 1, 0.5])) == 0.0


def test_energy_of_a_far_object_is_one() -> None:
    assert object_energy(pose([0, 0, 0.5]), pose([3, 0, 0.5])) == pytest.approx(1.0)


def test_energy_formula_below_threshold() -> None:
    goal, current = pose([0, 0, 0.5]), pose([0.5, 0, 0.5])
    diff = pose_difference(goal, current)
    assert diff.iou == 0.0
    assert diff.mean_corner_distance_m == pytest.approx(0.5)
    assert diff.energy == pytest.approx(0.5 * 1.0 + 0.5 * 0.5 / 2.0)


def test_energy_of_a_partial_overlap_below_threshold() -> None:
    goal, current = pose([0, 0, 0.5]), pose([0.1, 0, 0.5])  # IoU 1/3
    diff = pose_difference(goal, current)
    assert diff.iou == pytest.approx(1 / 3)
    assert diff.energy == pytest.approx(0.5 * (2 / 3) + 0.5 * 0.1 / 2.0)
    assert 0.25 < diff.energy < 1.0


def test_energy_grows_with_distance_and_saturates_at_the_barrier() -> None:
    goal = pose([0, 0, 0.5])
    energies = [object_energy(goal, pose([d, 0, 0.5])) for d in (0.5, 1.0, 1.5, 2.0, 4.0)]
    assert energies == sorted(energies)
    assert energies[-2] == pytest.approx(1.0) and energies[-1] == pytest.approx(1.0)


def test_energy_parameters() -> None:
    goal, current = pose([0, 0, 0.5]), pose([0.1, 0, 0.5])  # IoU 1/3
    assert object_energy(goal, current, min_iou=0.3) == 0.0
    assert object_energy(goal, current, position_barrier_m=0.1) == pytest.approx(0.5 * (2 / 3) + 0.5)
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
