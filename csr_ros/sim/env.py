"""Interactive rearrangement environment for closed-loop evaluation: reset(episode, phase), step(action).

Pickup (target: a pixel (x, y) or a box [x_min, y_min, x_max, y_max] in the last observation's image):
the instance under the pixel, or for a box the pickupable instance with the most pixels inside it, in the
last instance mask. It succeeds when that instance is pickupable, nothing is held, and the horizontal
distance from the agent to the centre of the object's 3D box is at most INTERACTION_DISTANCE (1.5 m).
The object is then parked (out of sight, no contacts) while held and the room is settled, so anything that
rested on it falls.

Place (no target): fails when nothing is held. Snap, as in RoomR: if the horizontal distance from the agent
to the centre of the held object's goal (walkthrough) 3D box is at most 1.5 m and that centre projects
inside the image (in front of the camera), the object is put exactly at its goal pose. Otherwise it is
dropped: rays from the eye through the image's centre column at rows 0.5, 0.6, 0.7, 0.8, 0.9 of the height
are cast in that order; the first that hits the top of a receptacle or the floor (surface normal z > 0.9)
within 1.5 m horizontally gives the spot, and the object is put there upright with the agent's yaw,
DROP_GAP above the hit point. If no ray qualifies, Place fails and the object stays in hand. After a
successful Place the room is settled.

Each observation carries planar depth (REP 118, metres) aligned with the RGB: `depth_true` exact, `depth` as
the `depth_noise` sensor model reports it (csr_ros.sim.depth_noise; None = perfect depth, then depth is
depth_true), with an rng seeded by (room seed, episode seed, phase, step) so that the same episode always
gives the same depth; and `camera_pose`, T_room_camera of the optical frame (csr_ros.sim.world.optical_pose).

A failed action (blocked move, look beyond the limits, a Pickup/Place that does not apply, an unknown
action) leaves the state unchanged and reports action_success=False. The step counter counts every action.
"""

from __future__ import annotations

import math

import numpy as np

from csr_ros.core.types import ACTIONS, PICKUP, PLACE, AgentPose, Phase
from csr_ros.sim.agent import GridNavigator
from csr_ros.sim.boxes import DEFAULT_MIN_FRACTION, boxes_from_mask
from csr_ros.sim.depth_noise import DepthNoise
from csr_ros.sim.episode import Episode
from csr_ros.sim.gl import mujoco
from csr_ros.sim.mjcf import yaw_quat
from csr_ros.sim.rooms import DROP_GAP, generate_room
from csr_ros.sim.types import ObjectPose, Observation
from csr_ros.sim.world import RoomWorld

INTERACTION_DISTANCE = 1.5
PLACE_VIEW_MARGIN = 0.15  # place_in_view's margin: of the reach and of the image size
_DROP_ROWS = (0.5, 0.6, 0.7, 0.8, 0.9)


class RearrangementEnv:
    """One agent in one episode's room; the world is rebuilt only when the room seed changes."""

    def __init__(
        self,
        image_size: int = 224,
        min_box_fraction: float = DEFAULT_MIN_FRACTION,
        fov_deg: float = 90.0,
        eye_height: float = 1.5,
        depth_noise: DepthNoise | None = DepthNoise(),  # noqa: B008 - frozen, so one shared default is safe
    ) -> None:
        if not isinstance(image_size, int) or not 16 <= image_size <= 2048:
            raise ValueError(f"image_size must be an int in [16, 2048], got {image_size!r}")
        if not 0.0 <= float(min_box_fraction) <= 1.0:
            raise ValueError(f"min_box_fraction must be in [0, 1], got {min_box_fraction!r}")
        self.image_size = image_size
        self.min_box_fraction = float(min_box_fraction)
        self.fov_deg = fov_deg
        self.eye_height = eye_height
        self.depth_noise = depth_noise
        self.world: RoomWorld | None = None
        self.navigator: GridNavigator | None = None
        self.episode: Episode | None = None
        self.phase: Phase | None = None
        self.pose: AgentPose | None = None
        self.held = -1
        self.step_count = 0
        self._mask: np.ndarray | None = None

    # ------------------------------------------------------------------------------------------- reset

    def reset(self, episode: Episode, phase: Phase) -> Observation:
        """Put the room in `phase`'s configuration, the agent at the start pose, nothing held, step 0."""
        phase = Phase(phase)
        if self.world is None or self.world.spec.seed != episode.room_seed:
            if self.world is not None:
                self.world.close()
            self.world = RoomWorld(
                generate_room(episode.room_seed), self.image_size, self.fov_deg, self.eye_height
            )
            self.navigator = GridNavigator(self.world.spec)
        world = self.world
        world.arrange_objects(episode.poses(phase))
        self.episode, self.phase = episode, phase
        self.pose = episode.start_pose
        self.held = -1
        self.step_count = 0
        return self._observe("", True)

    def set_agent_pose(self, pose: AgentPose) -> Observation:
        """Teleport the agent to a valid grid pose (e.g. for random-pose captures) and observe; the step
        counter is unchanged. ValueError for a pose that is off the grid, blocked or has an invalid angle."""
        if self.world is None:
            raise RuntimeError("call reset(episode, phase) before set_agent_pose()")
        if not self.navigator.is_valid_pose(pose):
            raise ValueError(
                f"{pose} is not a free grid pose with yaw in {{0, 90, 180, 270}} and horizon in "
                "{-30, 0, 30, 60}"
            )
        self.pose = pose
        return self._observe("", True)

    # -------------------------------------------------------------------------------------------- step

    def step(self, action: str, target: tuple[float, float] | np.ndarray | None = None) -> Observation:
        """Apply one of the 12 actions; see the module docstring for Pickup and Place."""
        if self.world is None or self.pose is None:
            raise RuntimeError("call reset(episode, phase) before step()")
        self.step_count += 1
        if action == PICKUP:
            ok = self._pickup(target)
        elif action == PLACE:
            ok = self._place()
        elif action in ACTIONS:
            self.pose, ok = self.navigator.step(self.pose, action)
        else:
            ok = False
        return self._observe(action, ok)

    def _target_instance(self, target: tuple[float, float] | np.ndarray | None) -> int | None:
        if target is None or self._mask is None:
            return None
        t = np.asarray(target, float).ravel()
        h, w = self._mask.shape
        if t.size == 2:
            x, y = int(math.floor(t[0])), int(math.floor(t[1]))
            if not (0 <= x < w and 0 <= y < h):
                return None
            inst = int(self._mask[y, x])
            return inst if inst >= 0 else None
        if t.size == 4:
            x0, y0 = max(0, int(math.floor(t[0]))), max(0, int(math.floor(t[1])))
            x1, y1 = min(w, int(math.ceil(t[2]))), min(h, int(math.ceil(t[3])))
            if x1 <= x0 or y1 <= y0:
                return None
            ids = self._mask[y0:y1, x0:x1].ravel()
            ids = ids[ids >= len(self.world.spec.receptacles)]
            if ids.size == 0:
                return None
            values, counts = np.unique(ids, return_counts=True)
            return int(values[np.argmax(counts)])
        raise ValueError(
            f"target must be a pixel (x, y) or a box (x_min, y_min, x_max, y_max), got {target!r}"
        )

    def _horizontal_distance(self, point: np.ndarray) -> float:
        return math.hypot(float(point[0]) - self.pose.x, float(point[1]) - self.pose.y)

    def _pickup(self, target: tuple[float, float] | np.ndarray | None) -> bool:
        world = self.world
        inst = self._target_instance(target)
        if self.held != -1 or inst is None or not world.is_pickupable(inst) or world.is_parked(inst):
            return False
        centre = world.object_pose(inst).box_corners.mean(axis=0)
        if self._horizontal_distance(centre) > INTERACTION_DISTANCE:
            return False
        world.park(inst)
        self.held = inst
        world.settle()
        return True

    def _place(self) -> bool:
        world = self.world
        if self.held == -1:
            return False
        inst = self.held
        goal = self.episode.poses(Phase.WALKTHROUGH).get(inst)
        if goal is not None and self.place_in_view(self.pose, goal.box_corners.mean(axis=0), margin=0.0):
            world.set_object_pose(inst, goal.position, goal.quaternion)
            self.held = -1
            world.settle()
            return True
        spot = self._drop_spot()
        if spot is None:
            return False
        world.set_object_pose(inst, spot + np.array([0.0, 0.0, DROP_GAP]), yaw_quat(self.pose.yaw_deg))
        self.held = -1
        world.settle()
        return True

    def place_in_view(self, pose: AgentPose, point: np.ndarray, margin: float = PLACE_VIEW_MARGIN) -> bool:
        """Whether a Place from `pose` would snap an object whose goal centre is `point` (room frame): within
        INTERACTION_DISTANCE horizontally and inside the image, both with `margin` to spare (a fraction of the
        distance and of the image size), for a place known only to within a few centimetres. The agent's own
        camera model; no ground truth. With margin 0 it is Place's own snap rule."""
        p = np.asarray(point, float).reshape(3)
        if not np.isfinite(p).all():
            return False
        if math.hypot(p[0] - pose.x, p[1] - pose.y) > (1.0 - margin) * INTERACTION_DISTANCE:
            return False
        uv, front = self.world.project(pose, p[None])
        lo, hi = margin * self.image_size, (1.0 - margin) * self.image_size
        return bool(front[0] and lo <= uv[0, 0] < hi and lo <= uv[0, 1] < hi)

    def _drop_spot(self) -> np.ndarray | None:
        world = self.world
        m, d = world.model, world.data
        eye = world.eye(self.pose)
        group0 = np.array([1, 0, 0, 0, 0, 0], np.uint8)  # visual-only geoms live in group 1
        geom = np.zeros(1, np.int32)
        normal = np.zeros(3)
        n_rec = len(world.spec.receptacles)
        floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "floor")
        for row in _DROP_ROWS:
            ray = world.pixel_ray(self.pose, self.image_size / 2, row * self.image_size)
            dist = mujoco.mj_ray(m, d, eye, ray, group0, 1, -1, geom, normal)
            if dist < 0:
                continue
            g = int(geom[0])
            inst = int(world.geom_to_instance[g])
            if not (g == floor or 0 <= inst < n_rec) or normal[2] <= 0.9:
                continue
            hit = eye + dist * ray
            if self._horizontal_distance(hit) <= INTERACTION_DISTANCE:
                return hit
        return None

    # ------------------------------------------------------------------------------------ observation

    def _observe(self, action: str, ok: bool) -> Observation:
        rgb, mask, depth_true = self.world.render_rgbd(self.pose)
        self._mask = mask
        boxes, ids = boxes_from_mask(mask, self.min_box_fraction)
        depth = depth_true
        if self.depth_noise is not None:
            seed = [self.episode.room_seed, self.episode.episode_seed, int(self.phase), self.step_count]
            depth = self.depth_noise.apply(depth_true, np.random.default_rng(seed))
        return Observation(
            rgb=rgb,
            boxes=boxes,
            instance_ids=ids,
            pickupable=ids >= len(self.world.spec.receptacles),
            pose=self.pose,
            step=self.step_count,
            action=action,
            action_success=bool(ok),
            held_object=self.held,
            depth=depth,
            depth_true=depth_true,
            camera_pose=self.world.camera_pose(self.pose),
        )

    @property
    def last_mask(self) -> np.ndarray | None:
        """Instance mask of the last observation (what Pickup targets refer to)."""
        return self._mask

    def current_object_poses(self) -> dict[int, ObjectPose]:
        """Current poses of the episode's pickupable objects; a held object reports its parked pose (far
        outside the room, so metrics count it as misplaced)."""
        return {i: self.world.object_pose(i) for i in self.episode.poses(Phase.WALKTHROUGH)}

    def goal_object_poses(self) -> dict[int, ObjectPose]:
        """Goal (walkthrough) poses of the episode's pickupable objects."""
        return self.episode.poses(Phase.WALKTHROUGH)

    def close(self) -> None:
        """Free the renderer."""
        if self.world is not None:
            self.world.close()
