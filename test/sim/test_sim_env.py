"""Agent action semantics, episodes (shuffle, moved set, metadata, determinism) and the interactive env."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from csr_ros.core.types import NAVIGATION_ACTIONS, AgentPose, Phase
from csr_ros.sim.agent import GridNavigator
from csr_ros.sim.env import INTERACTION_DISTANCE, RearrangementEnv
from csr_ros.sim.episode import Episode, make_episode, pose_changed, rotation_angle_deg
from csr_ros.sim.rooms import generate_room

REPO = Path(__file__).resolve().parents[2]
EPISODE_SEED = 4


@pytest.fixture(scope="module")
def episode() -> Episode:
    return make_episode(EPISODE_SEED)


@pytest.fixture(scope="module")
def env(episode):
    e = RearrangementEnv()
    yield e
    e.close()


@pytest.fixture(scope="module")
def nav() -> GridNavigator:
    return GridNavigator(generate_room(EPISODE_SEED))


# --------------------------------------------------------------------------------------------- navigation


def test_moves_follow_yaw(nav) -> None:
    x, y = next(
        (x, y)
        for x, y in nav.largest_component()
        if all(nav.is_free(x + dx, y + dy) for dx in (-0.25, 0, 0.25) for dy in (-0.25, 0, 0.25))
    )
    start = AgentPose(x, y, 90.0, 0.0)  # facing +y
    expect = {
        "MoveAhead": (x, y + 0.25),
        "MoveBack": (x, y - 0.25),
        "MoveLeft": (x - 0.25, y),
        "MoveRight": (x + 0.25, y),
    }
    for action, (ex, ey) in expect.items():
        pose, ok = nav.step(start, action)
        assert ok and math.isclose(pose.x, ex) and math.isclose(pose.y, ey), action
        assert pose.yaw_deg == 90.0 and pose.horizon_deg == 0.0


def test_rotation_and_horizon_limits(nav) -> None:
    x, y = nav.largest_component()[0]
    p = AgentPose(x, y, 0.0, 0.0)
    p1, ok = nav.step(p, "RotateLeft")
    assert ok and p1.yaw_deg == 90.0
    p2, ok = nav.step(p, "RotateRight")
    assert ok and p2.yaw_deg == 270.0
    yaws = [p.yaw_deg]
    q = p
    for _ in range(4):
        q, _ = nav.step(q, "RotateLeft")
        yaws.append(q.yaw_deg)
    assert yaws == [0.0, 90.0, 180.0, 270.0, 0.0]
    q = p
    for expect in (30.0, 60.0):
        q, ok = nav.step(q, "LookDown")
        assert ok and q.horizon_deg == expect
    same, ok = nav.step(q, "LookDown")
    assert not ok and same == q
    q = AgentPose(x, y, 0.0, -30.0)
    same, ok = nav.step(q, "LookUp")
    assert not ok and same == q
    same, ok = nav.step(p, "Jump")
    assert not ok and same == p


def _blocked_case(nav: GridNavigator, by_receptacle: bool) -> AgentPose:
    """A free pose whose MoveAhead goes into a receptacle (or into a wall)."""
    for x, y in nav.largest_component():
        for yaw in (0, 90, 180, 270):
            nx = x + 0.25 * round(math.cos(math.radians(yaw)))
            ny = y + 0.25 * round(math.sin(math.radians(yaw)))
            if nav.is_free(nx, ny):
                continue
            inside = (
                nav.radius <= nx <= nav.spec.width - nav.radius
                and nav.radius <= ny <= nav.spec.depth - nav.radius
            )
            if inside == by_receptacle:
                return AgentPose(x, y, float(yaw), 0.0)
    raise AssertionError("no blocked case found")


@pytest.mark.parametrize("by_receptacle", [True, False])
def test_collisions_fail_and_keep_state(nav, by_receptacle: bool) -> None:
    pose = _blocked_case(nav, by_receptacle)
    after, ok = nav.step(pose, "MoveAhead")
    assert not ok and after == pose


def test_reachable_positions(nav) -> None:
    start = nav.largest_component()[0]
    reach = nav.reachable_positions(start)
    assert reach[0] == start and len(reach) == len(set(reach)) == len(nav.largest_component())
    assert all(nav.is_free(x, y) for x, y in reach)
    assert nav.reachable_positions((0.0, 0.0)) == []  # against the walls: not free


# ----------------------------------------------------------------------------------------------- episodes


def test_episode_moved_set_from_pose_change(episode) -> None:
    walk, un = episode.poses(Phase.WALKTHROUGH), episode.poses(Phase.UNSHUFFLE)
    assert 1 <= len(episode.shuffled) <= 5
    assert set(episode.moved) == {i for i in walk if pose_changed(walk[i], un[i])}
    assert set(episode.shuffled) <= set(episode.moved)
    for i in episode.shuffled:
        assert np.linalg.norm(walk[i].position - un[i].position) > 0.25
    for i, o in episode.objects.items():
        if o["pickupable"]:
            assert o["walkthrough"]["receptacle"] is not None and o["unshuffle"]["receptacle"] is not None, i
            assert np.asarray(o["unshuffle"]["pose"]["box_corners"]).shape == (8, 3)


def test_pose_change_thresholds() -> None:
    from csr_ros.sim.types import ObjectPose

    base = ObjectPose(np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros((8, 3)))
    near = ObjectPose(np.array([0.049, 0, 0]), base.quaternion, base.box_corners)
    far = ObjectPose(np.array([0.051, 0, 0]), base.quaternion, base.box_corners)
    h = math.radians(21) / 2
    turned = ObjectPose(np.zeros(3), np.array([math.cos(h), 0, 0, math.sin(h)]), base.box_corners)
    assert not pose_changed(base, near) and pose_changed(base, far) and pose_changed(base, turned)
    assert math.isclose(rotation_angle_deg(base.quaternion, turned.quaternion), 21.0, abs_tol=1e-6)


def test_num_shuffled_and_invalid_params() -> None:
    ep = make_episode(2, episode_seed=11, num_shuffled=3)
    assert len(ep.shuffled) == 3 and ep.episode_seed == 11 and ep.split == "train"
    for bad in (
        {"room_seed": -1},
        {"room_seed": 2, "num_shuffled": 0},
        {"room_seed": 2, "num_shuffled": 6},
        {"room_seed": 2, "episode_seed": -5},
        {"room_seed": "x"},
    ):
        with pytest.raises(ValueError):
            make_episode(**bad)


def test_episode_json_round_trip(episode) -> None:
    text = episode.to_json()
    back = Episode.from_json(text)
    assert back.to_json() == text
    meta = json.loads(text)
    assert meta["room_seed"] == EPISODE_SEED and meta["split"] == "train"
    assert set(meta["moved"]) == set(episode.moved)
    assert back.start_pose == episode.start_pose


_SUBPROCESS = """
import hashlib, json, sys
from csr_ros.sim.episode import make_episode
from csr_ros.sim.rooms import generate_room
from csr_ros.sim.world import RoomWorld
w = RoomWorld(generate_room(int(sys.argv[1])))
poses = {i: [p.position.tolist(), p.quaternion.tolist()] for i, p in w.object_poses().items()}
ep = make_episode(int(sys.argv[1]))
rgb, mask = w.render(ep.start_pose)
print(json.dumps({"poses": poses, "episode": ep.to_json(),
                  "image": hashlib.sha256(rgb.tobytes() + mask.tobytes()).hexdigest()}))
"""


def test_determinism_across_fresh_processes(episode) -> None:
    env = dict(os.environ, PYTHONPATH=str(REPO), PYTHONHASHSEED="random")
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", _SUBPROCESS, str(EPISODE_SEED)],
            cwd=REPO,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for _ in range(2)
    ]
    outs = []
    for p in procs:
        out, err = p.communicate(timeout=120)
        assert p.returncode == 0, err
        outs.append(json.loads(out.strip().splitlines()[-1]))
    assert outs[0] == outs[1]
    assert outs[0]["episode"] == episode.to_json() == make_episode(EPISODE_SEED).to_json()


# ---------------------------------------------------------------------------------------------------- env


def _find_view(env: RearrangementEnv, inst: int, lo: float, hi: float):
    """A pose from which `inst` is visible with a box, at horizontal distance in [lo, hi]."""
    centre = env.world.object_pose(inst).box_corners.mean(axis=0)
    cells = sorted(
        env.navigator.largest_component(),
        key=lambda c: abs(math.hypot(c[0] - centre[0], c[1] - centre[1]) - (lo + hi) / 2),
    )
    for x, y in cells[:40]:
        d = math.hypot(centre[0] - x, centre[1] - y)
        if not lo <= d <= hi:
            continue
        bearing = math.degrees(math.atan2(centre[1] - y, centre[0] - x))
        pitch = math.degrees(math.atan2(env.eye_height - centre[2], d))
        horizon = float(min((-30, 0, 30, 60), key=lambda h: abs(h - pitch)))
        yaw = float((round(bearing / 90) * 90) % 360)
        obs = env.set_agent_pose(AgentPose(x, y, yaw, horizon))
        if inst in obs.instance_ids:
            return obs
    return None


def test_reset_observation(env, episode) -> None:
    obs = env.reset(episode, Phase.WALKTHROUGH)
    assert obs.step == 0 and obs.action == "" and obs.action_success and obs.held_object == -1
    assert obs.pose == episode.start_pose
    assert obs.rgb.shape == (224, 224, 3) and obs.boxes.shape == (len(obs.instance_ids), 4)
    assert obs.pickupable.tolist() == [env.world.is_pickupable(int(i)) for i in obs.instance_ids]
    cur, goal = env.current_object_poses(), env.goal_object_poses()
    assert set(cur) == set(goal)
    assert all(np.allclose(cur[i].position, goal[i].position) for i in cur)
    obs = env.reset(episode, Phase.UNSHUFFLE)
    cur = env.current_object_poses()
    for i in episode.moved:
        assert not np.allclose(cur[i].position, goal[i].position)


def test_navigation_steps(env, episode) -> None:
    env.reset(episode, Phase.WALKTHROUGH)
    for k, action in enumerate(NAVIGATION_ACTIONS, start=1):
        before = env.pose
        obs = env.step(action)
        assert obs.step == k and obs.action == action
        if not obs.action_success:
            assert obs.pose == before
    obs = env.step("Fly")
    assert not obs.action_success
    with pytest.raises(ValueError):
        env.set_agent_pose(AgentPose(0.0, 0.0, 0.0, 0.0))


def test_pickup_and_place_snaps_to_goal(env, episode) -> None:
    env.reset(episode, Phase.UNSHUFFLE)
    inst = episode.shuffled[0]
    obs = _find_view(env, inst, 0.3, 1.3)
    assert obs is not None
    box = obs.boxes[list(obs.instance_ids).index(inst)]
    assert not env.step("Place").action_success  # nothing held
    obs = env.step("Pickup", box)
    assert obs.action_success and obs.held_object == inst and inst not in obs.instance_ids
    other = next(i for i in episode.moved if i != inst) if len(episode.moved) > 1 else None
    if other is not None:
        assert not env.step("Pickup", (0, 0)).action_success  # already holding
    goal = episode.poses(Phase.WALKTHROUGH)[inst]
    view = _find_view_of_point(env, goal.box_corners.mean(axis=0))
    assert view is not None
    obs = env.step("Place")
    assert obs.action_success and obs.held_object == -1
    now = env.world.object_pose(inst)
    assert not pose_changed(goal, now)


def _find_view_of_point(env: RearrangementEnv, point: np.ndarray):
    for x, y in sorted(
        env.navigator.largest_component(), key=lambda c: math.hypot(c[0] - point[0], c[1] - point[1])
    ):
        d = math.hypot(point[0] - x, point[1] - y)
        if d > INTERACTION_DISTANCE:
            break
        for yaw in (0.0, 90.0, 180.0, 270.0):
            for horizon in (30.0, 60.0, 0.0):
                pose = AgentPose(x, y, yaw, horizon)
                uv, front = env.world.project(pose, point[None])
                if front[0] and 0 <= uv[0, 0] < 224 and 0 <= uv[0, 1] < 224:
                    return env.set_agent_pose(pose)
    return None


def test_pickup_fails_far_or_on_receptacle(env, episode) -> None:
    env.reset(episode, Phase.WALKTHROUGH)
    n_rec = len(env.world.spec.receptacles)
    far = None
    spec = env.world.spec
    biggest_first = sorted(env.world.object_ids, key=lambda i: -spec.objects[i - n_rec].radius)
    for inst in biggest_first:
        far = _find_view(env, inst, INTERACTION_DISTANCE + 0.2, 3.5)
        if far is not None:
            break
    assert far is not None
    before = env.current_object_poses()
    obs = env.step("Pickup", far.boxes[list(far.instance_ids).index(inst)])
    assert not obs.action_success and obs.held_object == -1
    assert all(np.array_equal(before[i].position, p.position) for i, p in env.current_object_poses().items())
    # A pixel on a receptacle is not pickupable.
    ys, xs = np.nonzero((env.last_mask >= 0) & (env.last_mask < n_rec))
    assert len(xs)
    obs = env.step("Pickup", (float(xs[0]), float(ys[0])))
    assert not obs.action_success and obs.held_object == -1
    # A pixel on the floor / wall, and one outside the image.
    ys, xs = np.nonzero(env.last_mask == -1)
    assert not env.step("Pickup", (float(xs[0]), float(ys[0]))).action_success
    assert not env.step("Pickup", (500.0, 3.0)).action_success
    with pytest.raises(ValueError):
        env.step("Pickup", (1.0, 2.0, 3.0))


def test_place_away_from_goal_drops_in_front(env, episode) -> None:
    env.reset(episode, Phase.WALKTHROUGH)
    inst = env.world.object_ids[0]
    obs = _find_view(env, inst, 0.3, 1.3)
    assert obs is not None
    obs = env.step("Pickup", obs.boxes[list(obs.instance_ids).index(inst)])
    assert obs.action_success
    goal_centre = episode.poses(Phase.WALKTHROUGH)[inst].box_corners.mean(axis=0)
    # Turn away from the goal and look down at the floor: the object is dropped there.
    for yaw in (0.0, 90.0, 180.0, 270.0):
        pose = AgentPose(env.pose.x, env.pose.y, yaw, 60.0)
        uv, front = env.world.project(pose, goal_centre[None])
        if not (front[0] and 0 <= uv[0, 0] < 224 and 0 <= uv[0, 1] < 224):
            env.set_agent_pose(pose)
            break
    obs = env.step("Place")
    assert obs.action_success and obs.held_object == -1
    p = env.world.object_pose(inst)
    assert p.box_corners[:, 2].min() > -0.005
    assert math.hypot(p.position[0] - env.pose.x, p.position[1] - env.pose.y) <= INTERACTION_DISTANCE + 0.3
    assert pose_changed(episode.poses(Phase.WALKTHROUGH)[inst], p)
