"""Rearrangement episodes: a walkthrough configuration, a shuffled (unshuffle) one, and the ground truth.

`make_episode(room_seed, episode_seed, num_shuffled)`:
1. walkthrough = the settled room of `room_seed` (RoomWorld(generate_room(room_seed))).
2. shuffle: `num_shuffled` objects (default: 1-5 drawn from the episode rng) are picked in random order; each
   is moved to a free spot on another receptacle (70%) or to a spot on the same receptacle at least
   SAME_RECEPTACLE_MIN_DISTANCE metres away (30%, or whichever of the two has room), with a random yaw,
   then the whole room is settled. A move after which any object no longer rests on a receptacle is undone
   and the next candidate object is tried.
3. moved = objects whose pose differs between the two settled configurations: position change above
   MOVED_POSITION_M (5 cm) or rotation above MOVED_ROTATION_DEG (20 deg). It is measured, not the pick
   list, because a dropped object can knock a neighbour.
4. start pose: a random grid position in the largest free region, random yaw, horizon 0 or 30; the same
   for both phases.

The episode rng is np.random.default_rng([room_seed, episode_seed]); episode_seed defaults to room_seed.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from csr_ros.core.types import AgentPose, Phase
from csr_ros.sim.agent import HORIZONS, YAWS, GridNavigator
from csr_ros.sim.rooms import MAX_SEED, SEED_SPLITS, generate_room
from csr_ros.sim.types import ObjectPose

MOVED_POSITION_M = 0.05
MOVED_ROTATION_DEG = 20.0
SAME_RECEPTACLE_MIN_DISTANCE = 0.3
MAX_SHUFFLED = 5


def rotation_angle_deg(q1: np.ndarray, q2: np.ndarray) -> float:
    """Angle in degrees of the rotation between two unit quaternions (w, x, y, z)."""
    dot = abs(float(np.dot(np.asarray(q1, float), np.asarray(q2, float))))
    return math.degrees(2.0 * math.acos(min(1.0, dot)))


def pose_changed(a: ObjectPose, b: ObjectPose) -> bool:
    """True when b differs from a by more than MOVED_POSITION_M or MOVED_ROTATION_DEG."""
    return (
        float(np.linalg.norm(np.asarray(a.position) - np.asarray(b.position))) > MOVED_POSITION_M
        or rotation_angle_deg(a.quaternion, b.quaternion) > MOVED_ROTATION_DEG
    )


def _pose_to_dict(p: ObjectPose) -> dict[str, Any]:
    return {
        "position": np.asarray(p.position, float).tolist(),
        "quaternion": np.asarray(p.quaternion, float).tolist(),
        "box_corners": np.asarray(p.box_corners, float).tolist(),
    }


def _pose_from_dict(d: dict[str, Any]) -> ObjectPose:
    return ObjectPose(
        np.array(d["position"], float), np.array(d["quaternion"], float), np.array(d["box_corners"], float)
    )


def _split_name(seed: int) -> str | None:
    for name, (lo, hi) in SEED_SPLITS.items():
        if lo <= seed < hi:
            return name
    return None


@dataclass(frozen=True, eq=False)
class Episode:
    """One rearrangement episode. `objects` maps every instance id (receptacles too) to its record:
    family (object family or receptacle kind), pickupable, and per phase name ("walkthrough", "unshuffle")
    the pose and the supporting receptacle (None for receptacles)."""

    room_seed: int
    episode_seed: int
    split: str | None
    start_pose: AgentPose
    objects: dict[int, dict[str, Any]]
    shuffled: tuple[int, ...]
    moved: tuple[int, ...]

    def poses(self, phase: Phase, pickupable_only: bool = True) -> dict[int, ObjectPose]:
        """Object poses of a phase's configuration, keyed by instance id."""
        key = _phase_key(phase)
        return {
            i: _pose_from_dict(o[key]["pose"])
            for i, o in self.objects.items()
            if o["pickupable"] or not pickupable_only
        }

    def metadata(self) -> dict[str, Any]:
        """JSON-able dict of everything in the episode."""
        return {
            "room_seed": self.room_seed,
            "episode_seed": self.episode_seed,
            "split": self.split,
            "start_pose": {
                "x": self.start_pose.x,
                "y": self.start_pose.y,
                "yaw_deg": self.start_pose.yaw_deg,
                "horizon_deg": self.start_pose.horizon_deg,
            },
            "moved_thresholds": {"position_m": MOVED_POSITION_M, "rotation_deg": MOVED_ROTATION_DEG},
            "shuffled": list(self.shuffled),
            "moved": list(self.moved),
            "objects": {str(i): o for i, o in sorted(self.objects.items())},
        }

    def to_json(self) -> str:
        """Metadata as a JSON string (floats round-trip exactly)."""
        return json.dumps(self.metadata(), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> Episode:
        """Inverse of to_json."""
        d = json.loads(text)
        return cls.from_metadata(d)

    @classmethod
    def from_metadata(cls, d: dict[str, Any]) -> Episode:
        """Inverse of metadata()."""
        sp = d["start_pose"]
        return cls(
            int(d["room_seed"]),
            int(d["episode_seed"]),
            d["split"],
            AgentPose(float(sp["x"]), float(sp["y"]), float(sp["yaw_deg"]), float(sp["horizon_deg"])),
            {int(k): v for k, v in d["objects"].items()},
            tuple(int(i) for i in d["shuffled"]),
            tuple(int(i) for i in d["moved"]),
        )


def _phase_key(phase: Phase) -> str:
    return "walkthrough" if Phase(phase) == Phase.WALKTHROUGH else "unshuffle"


def _check_int(name: str, value: object, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or not lo <= int(value) < hi:
        raise ValueError(f"{name} must be an int in [{lo}, {hi}), got {value!r}")
    return int(value)


def make_episode(room_seed: int, episode_seed: int | None = None, num_shuffled: int | None = None) -> Episode:
    """Build the room of room_seed, shuffle objects, and record both configurations (see module doc)."""
    from csr_ros.sim.mjcf import yaw_quat
    from csr_ros.sim.world import RoomWorld  # mujoco is imported only when episodes are made

    room_seed = _check_int("room_seed", room_seed, 0, MAX_SEED)
    episode_seed = (
        room_seed if episode_seed is None else _check_int("episode_seed", episode_seed, 0, MAX_SEED)
    )
    if num_shuffled is not None:
        num_shuffled = _check_int("num_shuffled", num_shuffled, 1, MAX_SHUFFLED + 1)
    spec = generate_room(room_seed)
    world = RoomWorld(spec)
    rng = np.random.default_rng([room_seed, episode_seed])
    k = int(rng.integers(1, MAX_SHUFFLED + 1)) if num_shuffled is None else num_shuffled

    walk_support = {i: world.supporting_receptacle(i) for i in world.object_ids}
    walk_poses = {i: world.object_pose(i) for i in world.object_ids + world.receptacle_ids}
    all_surfaces = [(ri, si) for ri, r in enumerate(spec.receptacles) for si in range(len(r.surfaces))]
    shuffled: list[int] = []
    for inst in rng.permutation(world.object_ids):
        inst = int(inst)
        if len(shuffled) == k:
            break
        state = world.snapshot()
        here = walk_support[inst]
        pos = world.object_pose(inst).position
        other = [s for s in all_surfaces if s[0] != here]
        same = [s for s in all_surfaces if s[0] == here]
        world.park(inst)
        options = [(other, None), (same, (float(pos[0]), float(pos[1]), SAME_RECEPTACLE_MIN_DISTANCE))]
        if rng.uniform() >= 0.7:
            options.reverse()
        spot = None
        for surfaces, avoid in options:
            spot = world.free_spot(inst, rng, surfaces, avoid) if surfaces else None
            if spot is not None:
                break
        if spot is None:
            world.restore(state)
            continue
        world.set_object_pose(inst, spot[1], yaw_quat(float(rng.uniform(0.0, 360.0))))
        world.settle()
        if not all(world.object_ok(i) for i in world.object_ids):
            world.restore(state)
            continue
        shuffled.append(inst)

    un_poses = {i: world.object_pose(i) for i in world.object_ids + world.receptacle_ids}
    moved = tuple(i for i in world.object_ids if pose_changed(walk_poses[i], un_poses[i]))
    objects: dict[int, dict[str, Any]] = {}
    for i in world.receptacle_ids + world.object_ids:
        pick = world.is_pickupable(i)
        objects[i] = {
            "family": world.family(i),
            "pickupable": pick,
            "walkthrough": {"pose": _pose_to_dict(walk_poses[i]), "receptacle": walk_support.get(i)},
            "unshuffle": {
                "pose": _pose_to_dict(un_poses[i]),
                "receptacle": world.supporting_receptacle(i) if pick else None,
            },
        }

    nav = GridNavigator(spec)
    cells = nav.largest_component()
    x, y = cells[int(rng.integers(len(cells)))]
    start = AgentPose(
        float(x),
        float(y),
        float(YAWS[int(rng.integers(len(YAWS)))]),
        float(HORIZONS[1 + int(rng.integers(2))]),
    )  # horizon 0 or 30
    world.close()
    return Episode(room_seed, episode_seed, _split_name(room_seed), start, objects, tuple(shuffled), moved)
