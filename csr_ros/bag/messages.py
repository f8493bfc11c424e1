"""The messages of one recorded step, built as rosbags typestore objects (see topics.py for what each holds).

Every builder takes `t`, the csr typestore's message classes (``csr_typestore().types``), and the step's
header stamp in nanoseconds.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from csr_ros.bag.encoding import (
    COMPRESSED_DEPTH_FORMAT,
    DEPTH_ENCODING,
    JPEG_FORMAT,
    depth_to_mm,
    encode_compressed_depth,
    encode_jpeg,
)
from csr_ros.bag.topics import (
    AGENT_STEP_TYPE,
    CAMERA_FRAME_ID,
    CAMERA_INFO_TYPE,
    COMPRESSED_IMAGE_TYPE,
    DETECTION_ARRAY_TYPE,
    IMAGE_TYPE,
    POSE_STAMPED_TYPE,
)
from csr_ros.core.geometry import ROOM_FRAME_ID, quaternion_from_pose
from csr_ros.core.types import Phase
from csr_ros.sim.types import Observation

__all__ = [
    "agent_step_msg",
    "camera_info_msg",
    "camera_pose_msg",
    "depth_msg",
    "detections_msg",
    "header_msg",
    "image_msg",
]


def header_msg(t: Any, stamp_ns: int, frame_id: str) -> Any:
    stamp = t["builtin_interfaces/msg/Time"](sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)
    return t["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)


def camera_info_msg(t: Any, stamp_ns: int, k: np.ndarray, width: int, height: int) -> Any:
    """CameraInfo of the pinhole K (3, 3): plumb_bob with zero distortion, R identity, P = [K | 0]."""
    p = np.hstack([k, np.zeros((3, 1))])
    roi = t["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    return t[CAMERA_INFO_TYPE](
        header=header_msg(t, stamp_ns, CAMERA_FRAME_ID),
        height=height,
        width=width,
        distortion_model="plumb_bob",
        d=np.zeros(5),
        k=k.reshape(-1),
        r=np.eye(3).reshape(-1),
        p=p.reshape(-1),
        binning_x=0,
        binning_y=0,
        roi=roi,
    )


def image_msg(t: Any, stamp_ns: int, rgb: np.ndarray, image_format: str, jpeg_quality: int) -> Any:
    """The image as an rgb8 Image ("raw") or a JPEG CompressedImage ("jpeg")."""
    header = header_msg(t, stamp_ns, CAMERA_FRAME_ID)
    if image_format == "raw":
        height, width = rgb.shape[:2]
        return t[IMAGE_TYPE](
            header=header,
            height=height,
            width=width,
            encoding="rgb8",
            is_bigendian=0,
            step=width * 3,
            data=np.ascontiguousarray(rgb).reshape(-1),
        )
    data = encode_jpeg(rgb, jpeg_quality)
    return t[COMPRESSED_IMAGE_TYPE](header=header, format=JPEG_FORMAT, data=data)


def depth_msg(t: Any, stamp_ns: int, depth: np.ndarray, depth_format: str) -> Any:
    """The depth as a 16UC1 Image ("raw") or a compressedDepth CompressedImage ("png")."""
    header = header_msg(t, stamp_ns, CAMERA_FRAME_ID)
    if depth_format == "raw":
        mm = depth_to_mm(depth)
        height, width = mm.shape
        return t[IMAGE_TYPE](
            header=header,
            height=height,
            width=width,
            encoding=DEPTH_ENCODING,
            is_bigendian=0,
            step=width * 2,
            data=np.frombuffer(mm.astype("<u2").tobytes(), np.uint8),
        )
    return t[COMPRESSED_IMAGE_TYPE](
        header=header, format=COMPRESSED_DEPTH_FORMAT, data=encode_compressed_depth(depth)
    )


def camera_pose_msg(t: Any, stamp_ns: int, t_room_camera: np.ndarray) -> Any:
    """PoseStamped of the camera optical frame in the room frame."""
    p, q = quaternion_from_pose(t_room_camera)
    pose = t["geometry_msgs/msg/Pose"](
        position=t["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2])),
        orientation=t["geometry_msgs/msg/Quaternion"](
            x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])
        ),
    )
    return t[POSE_STAMPED_TYPE](header=header_msg(t, stamp_ns, ROOM_FRAME_ID), pose=pose)


def detections_msg(
    t: Any, stamp_ns: int, obs: Observation, boxes: np.ndarray, width: int, height: int
) -> Any:
    """DetectionArray of the ground-truth boxes (score 1.0, no 3D grounding, no camera view)."""
    detection = t["csr_msgs/msg/Detection"]
    detections = [
        detection(
            x_min=float(b[0]),
            y_min=float(b[1]),
            x_max=float(b[2]),
            y_max=float(b[3]),
            score=1.0,
            instance_id=int(i),
            pickupable=bool(p),
            # Ground-truth boxes are 2D; the detector node lifts them with the bag's depth and pose.
            position=t["geometry_msgs/msg/Point"](x=0.0, y=0.0, z=0.0),
            extent=0.0,
            position_valid=False,
        )
        for b, i, p in zip(boxes, obs.instance_ids, obs.pickupable, strict=True)
    ]
    return t[DETECTION_ARRAY_TYPE](
        header=header_msg(t, stamp_ns, CAMERA_FRAME_ID),
        image_width=width,
        image_height=height,
        detections=detections,
        view=_no_view(t),
    )


def agent_step_msg(
    t: Any, stamp_ns: int, obs: Observation, episode_id: str, phase: Phase, end_of_phase: bool
) -> Any:
    """AgentStep of one observation (end_of_phase on the last step of the phase)."""
    pose = t["csr_msgs/msg/AgentPose"](
        x=float(obs.pose.x),
        y=float(obs.pose.y),
        yaw_deg=float(obs.pose.yaw_deg),
        horizon_deg=float(obs.pose.horizon_deg),
        crouching=bool(obs.pose.crouching),
    )
    return t[AGENT_STEP_TYPE](
        header=header_msg(t, stamp_ns, ""),
        episode_id=episode_id,
        phase=int(phase),
        step_index=int(obs.step),
        action=str(obs.action),
        action_success=bool(obs.action_success),
        pose=pose,
        end_of_phase=bool(end_of_phase),
    )


def _no_view(t: Any) -> Any:
    """An empty csr_msgs/CameraView (valid false): the recorded boxes carry no view of their own."""
    point = t["geometry_msgs/msg/Point"](x=0.0, y=0.0, z=0.0)
    quat = t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)
    return t["csr_msgs/msg/CameraView"](
        valid=False, frame_id="", pose=t["geometry_msgs/msg/Pose"](position=point, orientation=quat),
        fx=0.0, fy=0.0, cx=0.0, cy=0.0, width=0, height=0, depth_grid_width=0, depth_grid_height=0,
        depth_mm=np.zeros(0, np.uint16),
    )  # fmt: skip
