"""The MuJoCo world: settling, instance ids, poses, rendering; boxes from masks; the GL backend choice."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from csr_ros.core.types import AgentPose
from csr_ros.sim import gl
from csr_ros.sim.agent import GridNavigator
from csr_ros.sim.boxes import boxes_from_mask
from csr_ros.sim.mjcf import build_mjcf
from csr_ros.sim.rooms import generate_room
from csr_ros.sim.world import RoomWorld

SEEDS = (1, 3, 6)


@pytest.fixture(scope="module")
def worlds():
    out = {s: RoomWorld(generate_room(s)) for s in SEEDS}
    yield out
    for w in out.values():
        w.close()


def _facing_pose(world: RoomWorld, rec: int, horizon: float = 30.0) -> AgentPose:
    """The free grid pose nearest to a receptacle, yawed toward it."""
    nav = GridNavigator(world.spec)
    cells = np.array(nav.largest_component())
    x0, y0, x1, y1 = world.spec.receptacles[rec].footprint
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    c = cells[np.argmin(np.hypot(cells[:, 0] - cx, cells[:, 1] - cy))]
    yaw = (round(math.degrees(math.atan2(cy - c[1], cx - c[0])) / 90) * 90) % 360
    return AgentPose(float(c[0]), float(c[1]), float(yaw), horizon)


# ------------------------------------------------------------------------------------------------ settling


def test_settled_objects_rest_on_receptacles(worlds) -> None:
    for seed, w in worlds.items():
        assert len(w.object_ids) >= 10, seed
        for i in w.object_ids:
            pose = w.object_pose(i)
            assert pose.box_corners[:, 2].min() > -0.005, (seed, i)  # nothing fell through the floor
            assert w.supporting_receptacle(i) in w.receptacle_ids, (seed, i)
            assert 0 < pose.position[0] < w.spec.width and 0 < pose.position[1] < w.spec.depth


def test_settled_is_at_rest(worlds) -> None:
    w = worlds[3]
    before = w.object_poses()
    state = w.snapshot()
    assert w.settle(1.0)
    after = w.object_poses()
    for i in before:
        assert np.linalg.norm(before[i].position - after[i].position) < 0.01
    w.restore(state)


def test_instance_ids(worlds) -> None:
    w = worlds[1]
    n_rec = len(w.spec.receptacles)
    assert w.receptacle_ids == list(range(n_rec))
    assert w.object_ids == list(range(n_rec, n_rec + len(w.spec.objects)))
    assert not w.is_pickupable(0) and w.is_pickupable(n_rec)
    with pytest.raises(ValueError, match="unknown instance id"):
        w.is_pickupable(10_000)
    with pytest.raises(ValueError, match="receptacle"):
        w.set_object_pose(0, (1, 1, 1), (1, 0, 0, 0))


def test_box_corners_of_a_box_object() -> None:
    spec = generate_room(3)
    world = RoomWorld(spec)
    n_rec = len(spec.receptacles)
    idx = next(k for k, o in enumerate(spec.objects) if o.family in ("box", "cube", "book"))
    size = np.array(spec.objects[idx].geoms[0].size)
    pose = world.object_pose(n_rec + idx)
    c = pose.box_corners
    assert c.shape == (8, 3)
    edges = sorted(np.linalg.norm(c[0] - c[k]) for k in (1, 2, 4))
    assert np.allclose(edges, sorted(2 * size), atol=1e-6)
    # Moving and turning the object moves its box with it.
    world.set_object_pose(n_rec + idx, (1.0, 1.0, 2.0), (math.cos(0.3), 0, 0, math.sin(0.3)))
    moved = world.object_pose(n_rec + idx)
    assert np.allclose(moved.position, (1, 1, 2))
    assert np.allclose(moved.box_corners[:, 2].min(), 2.0, atol=1e-6)


def test_dropped_object_lands_on_table(worlds) -> None:
    w = worlds[6]
    state = w.snapshot()
    rec = next(k for k, r in enumerate(w.spec.receptacles) if len(r.surfaces) == 1)
    s = w.spec.receptacles[rec].surfaces[0]
    inst = w.object_ids[0]
    w.park(inst)
    spot = w.free_spot(inst, np.random.default_rng(0), [(rec, 0)])
    assert spot is not None
    w.set_object_pose(inst, spot[1] + (0, 0, 0.2), (1, 0, 0, 0))
    w.settle()
    assert w.supporting_receptacle(inst) == rec
    assert abs(w.object_pose(inst).box_corners[:, 2].min() - s.z) < 0.01
    w.restore(state)


def test_parked_object_is_gone(worlds) -> None:
    w = worlds[1]
    state = w.snapshot()
    inst = w.object_ids[3]
    w.park(inst)
    assert w.is_parked(inst) and w.supporting_receptacle(inst) is None
    parked = w.object_pose(inst).position.copy()
    # At rest: a parked object used to fall through every settle (body_gravcomp set after compiling does
    # nothing), so settle never came to rest and ran its whole time while the rest of the room crept.
    assert w.settle()
    assert np.allclose(w.object_pose(inst).position, parked)  # still parked: it hangs still
    w.restore(state)
    assert not w.is_parked(inst)


def test_invalid_world_parameters() -> None:
    spec = generate_room(0)
    with pytest.raises(ValueError, match="image_size"):
        RoomWorld(spec, image_size=0)
    with pytest.raises(ValueError, match="fov_deg"):
        RoomWorld(spec, fov_deg=200.0)
    with pytest.raises(ValueError, match="eye_height"):
        RoomWorld(spec, eye_height=10.0)


def test_mjcf_has_no_shadows() -> None:
    xml = build_mjcf(generate_room(2))
    assert 'castshadow="true"' not in xml and xml.count('castshadow="false"') == xml.count("<light ")


# ----------------------------------------------------------------------------------------------- rendering


def test_render_shapes_and_ids(worlds) -> None:
    w = worlds[1]
    rec = 0
    pose = _facing_pose(w, rec)
    rgb, mask = w.render(pose)
    assert rgb.shape == (224, 224, 3) and rgb.dtype == np.uint8
    assert mask.shape == (224, 224) and mask.dtype == np.int32
    assert set(np.unique(mask)) <= {-1, *w.receptacle_ids, *w.object_ids}
    assert rec in mask
    assert (mask == -1).any()  # floor / walls
    assert rgb.std() > 5


def test_render_deterministic(worlds) -> None:
    w = worlds[3]
    pose = _facing_pose(w, 1)
    a = w.render(pose)
    b = w.render(pose)
    again = RoomWorld(generate_room(3))
    c = again.render(pose)
    again.close()
    for x, y in ((a, b), (a, c)):
        assert np.array_equal(x[0], y[0]) and np.array_equal(x[1], y[1])


def test_camera_geometry(worlds) -> None:
    """A point projected by the world's pinhole model lands on its own instance in the mask."""
    w = worlds[6]
    for rec in w.receptacle_ids[:3]:
        pose = _facing_pose(w, rec, horizon=30.0)
        _, mask = w.render(pose)
        top = w.spec.receptacles[rec].surfaces[-1]
        centre = np.array([(top.rect[0] + top.rect[2]) / 2, (top.rect[1] + top.rect[3]) / 2, top.z])
        uv, front = w.project(pose, centre[None])
        assert front[0]
        u, v = int(uv[0, 0]), int(uv[0, 1])
        if 0 <= u < 224 and 0 <= v < 224:
            window = mask[max(0, v - 3) : v + 4, max(0, u - 3) : u + 4]
            assert (window == rec).any() or (window >= len(w.spec.receptacles)).any()


def test_yaw_turns_view(worlds) -> None:
    w = worlds[1]
    pose = _facing_pose(w, 0, horizon=0.0)
    views = [w.render(AgentPose(pose.x, pose.y, float(y), 0.0))[0] for y in (0, 90, 180, 270)]
    assert all(not np.array_equal(views[0], v) for v in views[1:])


# -------------------------------------------------------------------------------------------------- boxes


def test_boxes_known_rectangles() -> None:
    mask = np.full((100, 120), -1, np.int32)
    mask[10:20, 30:50] = 7  # 20 x 10
    mask[50:60, 0:5] = 3  # 5 x 10 = 50 px
    mask[90:100, 110:120] = 9
    mask[95, 100] = 9  # an outlying pixel widens the box: (100..120) x (90..100)
    boxes, ids = boxes_from_mask(mask, min_fraction=0.0)
    assert ids.tolist() == [3, 7, 9] and ids.dtype == np.int64 and boxes.dtype == np.float32
    assert boxes.tolist() == [[0, 50, 5, 60], [30, 10, 50, 20], [100, 90, 120, 100]]


def test_boxes_threshold_exactly_at_boundary() -> None:
    # 100 x 100 image: 0.4% is 40 px of BOX area.
    mask = np.full((100, 100), -1, np.int32)
    mask[0:4, 0:10] = 1  # box area 40: kept
    mask[50:53, 50:63] = 2  # box area 39: dropped
    mask[80, 80] = 5
    mask[84, 89] = 5  # only 2 pixels, but the box is 10 x 5 = 50: kept (box area, not pixel area)
    boxes, ids = boxes_from_mask(mask)
    assert ids.tolist() == [1, 5]
    assert boxes.tolist() == [[0, 0, 10, 4], [80, 80, 90, 85]]
    # At 224 x 224, 0.4% is 200.704 px: a 201-px box stays, a 200-px box goes.
    big = np.full((224, 224), -1, np.int32)
    big[0:1, 0:201] = 4
    big[10:11, 0:200] = 6
    assert boxes_from_mask(big)[1].tolist() == [4]


def test_boxes_empty_and_invalid() -> None:
    boxes, ids = boxes_from_mask(np.full((8, 8), -1, np.int32))
    assert boxes.shape == (0, 4) and ids.shape == (0,)
    with pytest.raises(ValueError):
        boxes_from_mask(np.zeros((2, 2, 2), np.int32))
    with pytest.raises(ValueError):
        boxes_from_mask(np.zeros((2, 2), np.float32))
    with pytest.raises(ValueError):
        boxes_from_mask(np.zeros((2, 2), np.int32), min_fraction=2.0)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 40), st.integers(1, 40), st.floats(0.0, 0.05))
def test_boxes_match_brute_force(seed: int, h: int, w: int, frac: float) -> None:
    rng = np.random.default_rng(seed)
    mask = rng.integers(-1, 6, size=(h, w)).astype(np.int32)
    mask[rng.uniform(size=(h, w)) < 0.6] = -1
    boxes, ids = boxes_from_mask(mask, frac)
    expected = []
    for i in np.unique(mask[mask >= 0]):
        ys, xs = np.nonzero(mask == i)
        b = [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]
        if (b[2] - b[0]) * (b[3] - b[1]) >= frac * h * w - 1e-9:
            expected.append((int(i), b))
    assert ids.tolist() == [i for i, _ in expected]
    assert boxes.reshape(-1, 4).tolist() == [b for _, b in expected]


def test_boxes_on_rendered_mask(worlds) -> None:
    w = worlds[1]
    _, mask = w.render(_facing_pose(w, 0))
    boxes, ids = boxes_from_mask(mask)
    assert len(ids) >= 1 and np.all(np.diff(ids) > 0)
    for b, i in zip(boxes.astype(int), ids, strict=True):
        inside = mask[b[1] : b[3], b[0] : b[2]] == i
        assert inside[0].any() and inside[-1].any() and inside[:, 0].any() and inside[:, -1].any()
        assert (mask == i).sum() == inside.sum()


# ----------------------------------------------------------------------------------------------------- GL


def test_backend_chosen_and_user_value_respected(monkeypatch) -> None:
    # Unset, the chosen backend is exported so child processes inherit it; set, the user's value is kept.
    assert gl.BACKEND and os.environ.get("MUJOCO_GL") == gl.BACKEND
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    assert gl.choose_backend() == "osmesa"


def test_no_backend_error_names_variable(monkeypatch) -> None:
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.setattr(gl, "probe_backend", lambda backend, timeout_s=60.0: False)
    with pytest.raises(RuntimeError, match="MUJOCO_GL"):
        gl.choose_backend()


def test_probe_rejects_bogus_backend() -> None:
    assert not gl.probe_backend("no_such_backend", timeout_s=30.0)
