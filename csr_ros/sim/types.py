"""Plain data types shared by the simulator, the bag recorder, the metrics and the evaluation.

Frames: the room (world) frame is MuJoCo's, z up, the floor at z = 0, so the agent moves in the x-y plane.
Images are row-major, origin at the top-left pixel; boxes are [x_min, y_min, x_max, y_max] pixels with
exclusive max edges (a full 224 x 224 image is [0, 0, 224, 224]).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from csr_ros.core.types import AgentPose


@dataclass(frozen=True, eq=False)
class ObjectPose:
    """Pose of one rigid object in the room frame.

    position: (3,) metres, the body origin; quaternion: (4,) w, x, y, z; box_corners: (8, 3) metres, the
    corners of the object's oriented 3D bounding box in the room frame.
    """

    position: np.ndarray
    quaternion: np.ndarray
    box_corners: np.ndarray


@dataclass(frozen=True, eq=False)
class Observation:
    """What the agent gets after one step: the image, ground-truth boxes, and the step's bookkeeping.

    rgb: (H, W, 3) uint8. boxes: (n, 4) float32 pixel boxes of the visible objects (receptacles and
    pickupable objects) at least min_box_fraction of the image; instance_ids: (n,) int64 simulator ids;
    pickupable: (n,) bool. action: the action that led here ("" at step 0); action_success: false when it was
    blocked or invalid (the state is then unchanged). held_object: instance id in hand, or -1.

    Depth and camera pose (None where the producer has none, e.g. an observation rebuilt from an old bag):
    depth: (H, W) float32 metres, PLANAR depth (z along the optical axis, REP 118), aligned with rgb, as the
    depth sensor returns it (csr_ros.sim.depth_noise; 0.0 = no reading, never NaN); depth_true: the same
    without sensor noise (0.0 where nothing is hit); camera_pose: (4, 4) float64 T_room_camera of the optical
    frame (REP 103: x right, y down, z forward; csr_ros.sim.world.optical_pose), so a point p_cam maps to
    pixel u = cx + fx * x / z, v = cy + fy * y / z with K = csr_ros.bag.episode_bag.camera_matrix.
    """

    rgb: np.ndarray
    boxes: np.ndarray
    instance_ids: np.ndarray
    pickupable: np.ndarray
    pose: AgentPose
    step: int
    action: str
    action_success: bool
    held_object: int = -1
    depth: np.ndarray | None = None
    depth_true: np.ndarray | None = None
    camera_pose: np.ndarray | None = None
