"""Rendered depth and the camera pose: planar depth (REP 118) aligned with the RGB, the REP 103 optical frame
agreeing with RoomWorld.project and CameraInfo's K, and the environment's observations carrying both."""

from __future__ import annotations

import math

import numpy as np
import pytest

from csr_ros.bag.episode_bag import camera_matrix
from csr_ros.core.types import AgentPose, Phase
from csr_ros.sim.agent import GridNavigator
from csr_ros.sim.depth_noise import DepthNoise
from csr_ros.sim.env import RearrangementEnv
from csr_ros.sim.episode import make_episode
from csr_ros.sim.gl import mujoco
from csr_ros.sim.rooms import generate_room
from csr_ros.sim.world import RoomWorld, camera_axes, optical_pose

SEED = 3


@pytest.fixture(scope="module")
def world():
    w = RoomWorld(generate_room(SEED))
    yield w
    w.close()


def facing_pose(world: RoomWorld, rec: int, horizon: float = 30.0) -> AgentPose:
    """The free grid pose nearest to a receptacle, yawed toward it."""
    cells = np.array(GridNavigator(world.spec).largest_component())
    x0, y0, x1, y1 = world.spec.receptacles[rec].footprint
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    c = cells[np.argmin(np.hypot(cells[:, 0] - cx, cells[:, 1] - cy))]
    yaw = (round(math.degrees(math.atan2(cy - c[1], cx - c[0])) / 90) * 90) % 360
    return AgentPose(float(c[0]), float(c[1]), float(yaw), horizon)


def back_project(t_room_camera: np.ndarray, k: np.ndarray, u: float, v: float, z: float) -> np.ndarray:
    p_cam = np.array([(u - k[0, 2]) * z / k[0, 0], (v - k[1, 2]) * z / k[1, 1], z, 1.0])
    return (t_room_camera @ p_cam)[:3]


def test_optical_pose_is_a_rep103_frame() -> None:
    pose = AgentPose(1.25, 2.5, 90.0, 30.0)
    t = optical_pose(pose, 1.5)
    assert t.shape == (4, 4) and t.dtype == np.float64
    np.testing.assert_allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3), atol=1e-12)
    assert np.linalg.det(t[:3, :3]) == pytest.approx(1.0)
    np.testing.assert_allclose(t[:3, 3], [1.25, 2.5, 1.5])
    np.testing.assert_allclose(t[3], [0, 0, 0, 1])
    fwd, right, up = camera_axes(pose)
    np.testing.assert_allclose(t[:3, 0], right)  # x right
    np.testing.assert_allclose(t[:3, 1], -up)  # y down
    np.testing.assert_allclose(t[:3, 2], fwd)  # z forward
    assert t[2, 2] < 0  # looking 30 deg down: forward has a negative room z


def test_optical_pose_projects_exactly_like_world_project(world: RoomWorld) -> None:
    rng = np.random.default_rng(0)
    k = camera_matrix(world.image_size, world.image_size, world.fov_deg)
    for yaw in (0.0, 90.0, 180.0, 270.0, 33.0):
        for horizon in (-30.0, 0.0, 30.0, 60.0):
            pose = AgentPose(float(rng.uniform(0.5, 3)), float(rng.uniform(0.5, 3)), yaw, horizon)
            t = optical_pose(pose, world.eye_height)
            p_cam = np.column_stack([rng.uniform(-2, 2, 50), rng.uniform(-2, 2, 50), rng.uniform(0.2, 5, 50)])
            points = p_cam @ t[:3, :3].T + t[:3, 3]
            uv, front = world.project(pose, points)
            assert front.all()
            u = k[0, 2] + k[0, 0] * p_cam[:, 0] / p_cam[:, 2]
            v = k[1, 2] + k[1, 1] * p_cam[:, 1] / p_cam[:, 2]
            np.testing.assert_allclose(uv[:, 0], u, atol=1e-6)
            np.testing.assert_allclose(uv[:, 1], v, atol=1e-6)
    np.testing.assert_array_equal(world.camera_pose(pose), optical_pose(pose, world.eye_height))


def test_depth_is_planar_and_aligned_with_the_rgb(world: RoomWorld) -> None:
    pose = facing_pose(world, 1)
    rgb, mask, depth = world.render_rgbd(pose)
    assert depth.shape == rgb.shape[:2] and depth.dtype == np.float32
    assert np.isfinite(depth).all() and (depth > 0).all()  # a closed room: every pixel hits something
    np.testing.assert_array_equal(world.render(pose)[1], mask)  # the same frame as render()
    fwd, _, _ = camera_axes(pose)
    eye = world.eye(pose)
    geom = np.zeros(1, np.int32)
    planar_err, ray_gap = [], []
    for row, col in [(0, 0), (0, 223), (223, 0), (223, 223), (112, 112), (40, 170), (190, 60)]:
        ray = world.pixel_ray(pose, col + 0.5, row + 0.5)  # pixel centres: the pixel-edge convention
        dist = mujoco.mj_ray(world.model, world.data, eye, ray, None, 1, -1, geom)
        assert dist > 0
        planar_err.append(abs(dist * float(ray @ fwd) - float(depth[row, col])))
        ray_gap.append(abs(dist - float(depth[row, col])))
    assert max(planar_err) < 2e-3, planar_err  # z along the optical axis ...
    assert max(ray_gap) > 0.2, ray_gap  # ... not the distance along the ray (that differs at the corners)


def test_a_box_centre_back_projects_onto_its_object(world: RoomWorld) -> None:
    k = camera_matrix(world.image_size, world.image_size, world.fov_deg)
    checked = 0
    for rec in world.receptacle_ids:
        pose = facing_pose(world, rec)
        _, mask, depth = world.render_rgbd(pose)
        t = optical_pose(pose, world.eye_height)
        for inst in sorted(set(np.unique(mask)) - {-1}):
            corners = world.object_pose(int(inst)).box_corners
            uv, front = world.project(pose, corners.mean(axis=0)[None])
            col, row = int(math.floor(uv[0, 0])), int(math.floor(uv[0, 1]))
            if not (front[0] and 0 <= col < 224 and 0 <= row < 224 and mask[row, col] == inst):
                continue  # the centre is hidden or off-image
            p = back_project(t, k, col + 0.5, row + 0.5, float(depth[row, col]))
            # On the object's surface: inside its 3D box (1 cm slack) and in front of its centre.
            centre = corners.mean(axis=0)
            axes = corners[[4, 2, 1]] - corners[0]  # corner order is x-major: +x at 4, +y at 2, +z at 1
            local = np.array([(p - corners[0]) @ a / (a @ a) for a in axes])
            slack = np.array([0.01 / np.linalg.norm(a) for a in axes])
            assert ((local >= -slack) & (local <= 1 + slack)).all(), (inst, local)
            assert np.linalg.norm(p - world.eye(pose)) <= np.linalg.norm(centre - world.eye(pose)) + 0.01
            checked += 1
    assert checked >= 3


@pytest.fixture(scope="module")
def env_run():
    episode = make_episode(200000)
    env = RearrangementEnv()
    a = [env.reset(episode, Phase.WALKTHROUGH), env.step("RotateRight"), env.step("MoveAhead")]
    b = [env.reset(episode, Phase.WALKTHROUGH), env.step("RotateRight"), env.step("MoveAhead")]
    u = env.reset(episode, Phase.UNSHUFFLE)
    perfect = RearrangementEnv(depth_noise=None)
    p = perfect.reset(episode, Phase.WALKTHROUGH)
    yield env, a, b, u, p
    env.close()
    perfect.close()


def test_observations_carry_depth_and_camera_pose(env_run) -> None:
    env, a, _, _, perfect = env_run
    for obs in a:
        assert obs.depth.shape == (224, 224) and obs.depth.dtype == np.float32
        assert obs.depth_true.shape == (224, 224) and obs.depth_true.dtype == np.float32
        assert np.isfinite(obs.depth).all() and np.isfinite(obs.depth_true).all()
        assert (obs.depth == 0).any() and not np.array_equal(obs.depth, obs.depth_true)
        reading = obs.depth > 0
        # The noisy depth stays near the truth (a few sigma_z at most) where it reads.
        err = np.abs(obs.depth[reading] - obs.depth_true[reading])
        assert np.median(err) < 0.02 and (err < 0.25).all()
        np.testing.assert_array_equal(obs.camera_pose, optical_pose(obs.pose, env.eye_height))
    np.testing.assert_array_equal(perfect.depth, perfect.depth_true)  # depth_noise=None: perfect depth
    np.testing.assert_array_equal(perfect.depth_true, a[0].depth_true)


def test_depth_noise_is_seeded_by_episode_phase_and_step(env_run) -> None:
    _, a, b, u, _ = env_run
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.depth, y.depth)  # the same episode gives the same depth
    assert not np.array_equal(a[0].depth, a[1].depth)
    # The start pose is the same in both phases; the noise differs (the rng is seeded by the phase).
    assert a[0].pose == u.pose and not np.array_equal(a[0].depth, u.depth)
    expected = DepthNoise().apply(a[0].depth_true, np.random.default_rng([200000, 200000, 0, 0]))
    np.testing.assert_array_equal(a[0].depth, expected)
