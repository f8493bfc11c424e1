"""Random-pose captures for encoder training: per room, several configurations, random poses in each.

The paper trains on 5 randomised configurations per room with 20 random views each. A configuration
(`rooms.configure_room`) keeps the room's furniture and object instances and re-places the objects, with new
floor, wall and light settings. Instance ids are the same across configurations, which gives the object
encoder its positives (the same instance in another configuration) and the scene encoder its positives (the
same pair of instances in the same configuration from another pose).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from csr_ros.core.types import AgentPose
from csr_ros.sim.agent import GRID_STEP, GridNavigator
from csr_ros.sim.boxes import boxes_from_mask
from csr_ros.sim.rooms import configure_room, generate_room
from csr_ros.sim.trajectories import random_poses, receptacle_viewpoints
from csr_ros.sim.world import RoomWorld

DEFAULT_CONFIGURATIONS = 5
DEFAULT_POSES = 20
RECEPTACLE_VIEW_FRACTION = 0.75


@dataclass(frozen=True, eq=False)
class Capture:
    """One frame: which room, configuration and pose, the RGB image and its ground-truth boxes."""

    room_seed: int
    configuration: int
    pose: AgentPose
    rgb: np.ndarray
    boxes: np.ndarray
    instance_ids: np.ndarray
    pickupable: np.ndarray


def training_poses(
    navigator: GridNavigator, floor: list[tuple[float, float]], rng: np.random.Generator, count: int
) -> list[AgentPose]:
    """`count` distinct poses: most of them at or next to a receptacle viewpoint, the rest uniform."""
    views = [v for per in receptacle_viewpoints(floor, navigator.spec.receptacles) for v in per]
    near: list[AgentPose] = []
    for v in views:
        for dx, dy in ((0, 0), (GRID_STEP, 0), (-GRID_STEP, 0), (0, GRID_STEP), (0, -GRID_STEP)):
            for horizon in sorted(set(v.horizons) | {30}):
                pose = AgentPose(v.x + dx, v.y + dy, float(v.yaw_deg), float(horizon))
                if navigator.is_valid_pose(pose):
                    near.append(pose)
    n_near = min(len(set(near)), int(round(count * RECEPTACLE_VIEW_FRACTION)))
    chosen: list[AgentPose] = []
    for index in rng.permutation(len(near)):
        if len(chosen) == n_near:
            break
        if near[index] not in chosen:
            chosen.append(near[index])
    x, y = floor[int(rng.integers(len(floor)))]
    for pose in random_poses(navigator, AgentPose(x, y, 0.0, 0.0), rng, count):
        if len(chosen) == count:
            break
        if pose not in chosen:
            chosen.append(pose)
    return chosen


def capture_room(
    room_seed: int,
    configurations: int = DEFAULT_CONFIGURATIONS,
    poses_per_configuration: int = DEFAULT_POSES,
    min_box_fraction: float = 0.004,
    image_size: int = 224,
) -> Iterator[Capture]:
    """Frames of `configurations` configurations x `poses_per_configuration` random poses of one room.

    Poses are drawn per configuration, seeded by (room, configuration), so the same arguments always give
    the same frames: a fraction RECEPTACLE_VIEW_FRACTION of them near viewpoints that face a receptacle (a
    uniformly random pose mostly sees floor and walls), the rest uniformly over the free floor.
    """
    if configurations < 1 or poses_per_configuration < 1:
        raise ValueError(
            "need at least one configuration and one pose, "
            f"got {configurations} and {poses_per_configuration}"
        )
    base = generate_room(room_seed)
    navigator = GridNavigator(base)
    floor = navigator.largest_component()
    if not floor:
        raise ValueError(f"room {room_seed} has no free floor")
    for configuration in range(configurations):
        world = RoomWorld(configure_room(base, configuration), image_size=image_size)
        try:
            rng = np.random.default_rng([room_seed, configuration, 7])
            for pose in training_poses(navigator, floor, rng, poses_per_configuration):
                rgb, mask = world.render(pose)
                boxes, ids = boxes_from_mask(mask, min_box_fraction)
                pickupable = np.array([world.is_pickupable(int(i)) for i in ids], dtype=bool)
                yield Capture(room_seed, configuration, pose, rgb, boxes, ids, pickupable)
        finally:
            world.close()
