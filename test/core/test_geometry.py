"""3D grounding in the core (csr_ros.core.geometry): back-projection, depth edge cases, views, visibility."""

from __future__ import annotations

import math

import numpy as np
import pytest

from csr_ros.core.geometry import (
    CameraView,
    Intrinsics,
    LiftConfig,
    check_pose,
    coarse_depth,
    ground_frame,
    lift_boxes,
    place_views,
    pose_from_quaternion,
    quaternion_from_pose,
)

W = H = 224
K = Intrinsics(112.0, 112.0, 112.0, 112.0, W, H)  # 90 degree field of view


def looking_along_x(eye: tuple[float, float, float] = (0.0, 0.0, 1.5)) -> np.ndarray:
    """T_room_camera of a level camera at `eye` looking along +x (optical x right = -y, y down = -z)."""
    t = np.eye(4)
    t[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    t[:3, 3] = eye
    return t


def flat(z: float) -> np.ndarray:
    return np.full((H, W), z, np.float32)


# ---------------------------------------------------------------------------------------- back-projection
def test_a_box_on_a_flat_wall_lifts_to_its_analytic_position() -> None:
    # A box centred at pixel (150, 60) on a wall 2 m ahead: x_cam = (150 - 112) * 2 / 112, likewise y_cam.
    box = np.array([[140.0, 50.0, 160.0, 70.0]])
    lifted = lift_boxes(box, flat(2.0), K, looking_along_x())
    assert lifted.valid.tolist() == [True]
    x_cam, y_cam = (150 - 112) * 2 / 112, (60 - 112) * 2 / 112
    # room = eye + z * forward + x_cam * right + y_cam * down; right = -y, down = -z
    expected = np.array([2.0, -x_cam, 1.5 - y_cam])
    np.testing.assert_allclose(lifted.positions[0], expected, atol=1e-9)
    # extent: the box diagonal at 2 m
    assert lifted.extents[0] == pytest.approx(math.hypot(20 * 2 / 112, 20 * 2 / 112), rel=1e-6)


def test_rotation_and_translation_of_the_camera_pose_are_applied() -> None:
    t = looking_along_x((1.0, 2.0, 0.5))
    box = np.array([[102.0, 102.0, 122.0, 122.0]])  # centred: on the optical axis
    lifted = lift_boxes(box, flat(3.0), K, t)
    np.testing.assert_allclose(lifted.positions[0], [4.0, 2.0, 0.5], atol=1e-9)


def test_the_object_in_front_of_the_background_wins_the_median() -> None:
    depth = flat(4.0)
    depth[90:134, 90:134] = 1.0  # an object 1 m away fills the box centre
    lifted = lift_boxes(np.array([[80.0, 80.0, 144.0, 144.0]]), depth, K, looking_along_x())
    assert lifted.positions[0][0] == pytest.approx(1.0, abs=1e-6)


def test_pose_quaternion_round_trip() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = rng.standard_normal(4)
        q /= np.linalg.norm(q)
        t = pose_from_quaternion(rng.standard_normal(3), q)
        p, q2 = quaternion_from_pose(t)
        np.testing.assert_allclose(pose_from_quaternion(p, q2), t, atol=1e-12)
    # The 180-degree turns, where w = 0 and naive formulas divide by zero.
    for rot in (np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])):
        t = np.eye(4)
        t[:3, :3] = rot
        np.testing.assert_allclose(pose_from_quaternion(*quaternion_from_pose(t)), t, atol=1e-12)
    with pytest.raises(ValueError, match="unit length"):
        pose_from_quaternion(np.zeros(3), np.zeros(4))
    with pytest.raises(ValueError, match="NaN"):
        pose_from_quaternion(np.array([np.nan, 0, 0]), np.array([0, 0, 0, 1.0]))
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(ValueError, match="rotation"):
        check_pose(bad)


# ---------------------------------------------------------------------------------------- depth edge cases
@pytest.mark.parametrize("fill", [0.0, np.nan, np.inf, -1.0, 50.0])
def test_no_reading_in_the_box_gives_an_invalid_flag_never_nan(fill: float) -> None:
    lifted = lift_boxes(np.array([[10.0, 10.0, 60.0, 60.0]]), flat(fill), K, looking_along_x())
    assert lifted.valid.tolist() == [False]
    assert lifted.positions.tolist() == [[0.0, 0.0, 0.0]] and lifted.extents.tolist() == [0.0]


def test_holes_are_ignored_until_too_few_readings_are_left() -> None:
    depth = flat(2.0)
    depth[::2, :] = 0.0  # half the rows are holes: still enough readings
    assert lift_boxes(np.array([[100.0, 100.0, 140.0, 140.0]]), depth, K, looking_along_x()).valid[0]
    sparse = np.zeros((H, W), np.float32)
    sparse[120, 120] = 2.0  # one reading in the centre: under min_valid_pixels
    assert not lift_boxes(np.array([[100.0, 100.0, 140.0, 140.0]]), sparse, K, looking_along_x()).valid[0]


def test_boxes_on_and_beyond_the_image_border_are_clipped() -> None:
    boxes = np.array([[-30.0, -30.0, 10.0, 10.0], [200.0, 210.0, 260.0, 300.0], [0.0, 0.0, 224.0, 224.0]])
    lifted = lift_boxes(boxes, flat(1.5), K, looking_along_x())
    assert lifted.valid.all() and np.isfinite(lifted.positions).all()
    np.testing.assert_allclose(lifted.positions[:, 0], 1.5)


def test_inconsistent_inputs_are_refused() -> None:
    with pytest.raises(ValueError, match="intrinsics are for"):
        lift_boxes(np.zeros((1, 4)), np.ones((10, 10), np.float32), K, looking_along_x())
    with pytest.raises(ValueError, match="2-D float"):
        lift_boxes(np.zeros((1, 4)), np.ones((H, W), np.uint16), K, looking_along_x())
    with pytest.raises(ValueError, match="NaN"):
        lift_boxes(np.array([[np.nan, 0, 1, 1]]), flat(1.0), K, looking_along_x())
    with pytest.raises(ValueError, match="4x4"):
        lift_boxes(np.zeros((1, 4)), flat(1.0), K, np.eye(3))
    with pytest.raises(ValueError):
        Intrinsics(0.0, 1.0, 1.0, 1.0, 10, 10)
    with pytest.raises(ValueError):
        Intrinsics(math.nan, 1.0, 1.0, 1.0, 10, 10)
    assert lift_boxes(np.zeros((0, 4)), flat(1.0), K, looking_along_x()).valid.shape == (0,)


def test_coarse_depth_is_a_median_per_cell_and_zero_for_holes() -> None:
    depth = flat(2.0)
    depth[:7, :7] = 0.0  # the first cell is all holes
    depth[7:14, :7] = np.nan
    depth[:7, 7:14] = np.linspace(1, 3, 49, dtype=np.float32).reshape(7, 7)
    grid = coarse_depth(depth, (32, 32))
    assert grid.shape == (32, 32) and grid.dtype == np.float32
    assert grid[0, 0] == 0.0 and grid[1, 0] == 0.0
    assert grid[0, 1] == pytest.approx(2.0)
    assert grid[5, 5] == pytest.approx(2.0)
    odd = coarse_depth(np.full((50, 70), 1.25, np.float32), (8, 8))  # sizes that do not divide
    np.testing.assert_allclose(odd, 1.25)


# ---------------------------------------------------------------------------------------- visibility
def seen_views(points: np.ndarray, views: list[CameraView], tolerance_m: float = 0.1) -> np.ndarray:
    return place_views(points, views, tolerance_m)[0]


def view_at(depth: np.ndarray, pose: np.ndarray | None = None) -> CameraView:
    _, view = ground_frame(np.zeros((0, 4)), depth, K, looking_along_x() if pose is None else pose)
    return view


def test_a_place_in_view_with_depth_behind_it_is_seen() -> None:
    place = np.array([[2.0, 0.0, 1.5]])  # on the optical axis, 2 m ahead
    assert seen_views(place, [view_at(flat(2.05))]).tolist() == [1]  # the wall behind the place
    assert seen_views(place, [view_at(flat(3.0)), view_at(flat(2.5))]).tolist() == [2]


def test_a_place_is_seen_free_only_when_the_depth_reads_beyond_it() -> None:
    place = np.array([[2.0, 0.0, 1.5]])  # 2 m ahead on the optical axis
    views = [view_at(flat(2.0)), view_at(flat(1.97)), view_at(flat(2.3)), view_at(flat(2.04))]
    # an object still at the place reads at its surface (2.0, 1.97): seen, not free; the wall 0.3 m behind
    # is free space; 4 cm behind is within the 5 cm margin
    seen, free = place_views(place, views, 0.1, free_margin_m=0.05)
    assert seen.tolist() == [4] and free.tolist() == [1]
    assert place_views(place, views, 0.1, free_margin_m=0.02)[1].tolist() == [2]
    occluded = flat(3.0)
    occluded[80:144, 80:144] = 1.0
    assert place_views(place, [view_at(occluded)], 0.1)[1].tolist() == [0]  # free needs seen


def test_the_free_space_margin_is_per_place() -> None:
    # Two places on the same ray, 2 m and 2.1 m ahead, a wall at 2.3 m: with margins 0.05 and 0.25 (a large
    # object's far side can read that far beyond its centre) only the first is seen free.
    places = np.array([[2.0, 0.0, 1.5], [2.1, 0.0, 1.5]])
    seen, free = place_views(places, [view_at(flat(2.3))], 0.1, free_margin_m=np.array([0.05, 0.25]))
    assert seen.tolist() == [1, 1] and free.tolist() == [1, 0]


def test_an_occluded_place_is_not_evidence() -> None:
    place = np.array([[2.0, 0.0, 1.5]])
    occluder = flat(3.0)
    occluder[80:144, 80:144] = 1.0  # something stands 1 m in front of the place
    assert seen_views(place, [view_at(occluder)], tolerance_m=0.1).tolist() == [0]


def test_places_out_of_view_behind_or_without_depth_are_not_seen() -> None:
    places = np.array([[-2.0, 0.0, 1.5], [2.0, 5.0, 1.5], [20.0, 0.0, 1.5], [2.0, 0.0, 1.5]])
    holes = flat(2.0)
    holes[100:124, 100:124] = 0.0  # the depth at the last place is a hole
    assert seen_views(places, [view_at(holes)]).tolist() == [0, 0, 0, 0]
    assert seen_views(places, []).tolist() == [0, 0, 0, 0]


def test_views_are_whole_millimetres_and_validated() -> None:
    view = view_at(flat(1.23456))
    assert view.depth[0, 0] == np.float32(1.235)
    with pytest.raises(ValueError):
        CameraView(np.eye(4), K, np.full((4, 4), np.nan, np.float32))
    with pytest.raises(ValueError):
        CameraView(np.eye(4), K, np.full((4, 4), -1.0, np.float32))
    with pytest.raises(ValueError):
        LiftConfig(view_grid=65)


def test_two_depth_layers_of_equal_size_give_a_position_on_one_of_them() -> None:
    depth = flat(1.0)
    depth[:, 112:] = 3.0  # the central region is half at 1 m, half at 3 m: the mean median matches neither
    lifted = lift_boxes(np.array([[92.0, 92.0, 132.0, 132.0]]), depth, K, looking_along_x())
    assert lifted.valid[0] and np.isfinite(lifted.positions).all()
    assert lifted.positions[0][0] == pytest.approx(1.0) or lifted.positions[0][0] == pytest.approx(3.0)
