"""Conversions between the plain CSR core types (csr_ros.core) and csr_msgs messages: the per-frame messages
(DetectionArray, LocalGraph) and the pieces every message is made of (headers, stamps, float32[] fields,
points, poses, agent poses, camera views).

The graph snapshots and updates (SceneGraph, GraphUpdate, StateGraph) are in graph_conversions.py, the
change reports and rearrangement plans in report_conversions.py; each message type has its one place in
these three modules, the only ones that know both sides: the nodes only translate messages. Float arrays
are copied through ``array.array('f', bytes)`` because assigning numpy arrays to generated ``float32[]``
fields is ~70x slower.
"""

from __future__ import annotations

import array
import math
from collections.abc import Sequence

import numpy as np
from builtin_interfaces.msg import Time
from csr_msgs.msg import AgentPose as AgentPoseMsg
from csr_msgs.msg import CameraView as CameraViewMsg
from csr_msgs.msg import Detection, DetectionArray
from csr_msgs.msg import LocalGraph as LocalGraphMsg
from geometry_msgs.msg import Point, Pose, Quaternion
from std_msgs.msg import Header

from csr_ros.core.geometry import (
    ROOM_FRAME_ID,
    CameraView,
    Intrinsics,
    Lifted,
    pose_from_quaternion,
    quaternion_from_pose,
)
from csr_ros.core.local_graph import LocalGraph
from csr_ros.core.scene_graph_arrays import MAX_VIEW_GRID
from csr_ros.core.types import AgentPose, Phase


def float_array(values: np.ndarray | Sequence[float]) -> array.array:
    """A ``float32[]`` field value from any float array (flattened, row-major)."""
    return array.array("f", np.ascontiguousarray(values, dtype=np.float32).tobytes())


def read_float_array(values: Sequence[float], name: str) -> np.ndarray:
    """A float32 numpy view of a ``float32[]`` field (no copy for array.array)."""
    if isinstance(values, array.array) and values.typecode == "f":
        return np.frombuffer(values, dtype=np.float32)
    try:
        return np.asarray(values, dtype=np.float32).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} is not a float array: {exc}") from exc


def make_header(stamp_ns: int = 0, frame_id: str = "") -> Header:
    """A std_msgs/Header from a time in nanoseconds."""
    if stamp_ns < 0:
        raise ValueError(f"stamp must be >= 0 ns, got {stamp_ns}")
    return Header(
        stamp=Time(sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000), frame_id=frame_id
    )


def stamp_to_ns(stamp: Time) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def point_to_msg(p: np.ndarray | None) -> Point:
    if p is None:
        return Point()
    return Point(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def point_from_msg(msg: Point) -> np.ndarray:
    return np.array([msg.x, msg.y, msg.z], dtype=np.float64)


def camera_pose_to_msg(pose: np.ndarray) -> Pose:
    position, q = quaternion_from_pose(pose)
    return Pose(position=point_to_msg(position), orientation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))


def camera_pose_from_msg(msg: Pose) -> np.ndarray:
    """4x4 transform of a geometry_msgs/Pose; ValueError for NaN/Inf or a non-unit quaternion."""
    o = msg.orientation
    return pose_from_quaternion(point_from_msg(msg.position), (o.x, o.y, o.z, o.w))


def pose_to_msg(pose: AgentPose) -> AgentPoseMsg:
    return AgentPoseMsg(
        x=pose.x, y=pose.y, yaw_deg=pose.yaw_deg, horizon_deg=pose.horizon_deg, crouching=pose.crouching
    )


def floor_pose_to_msg(pose: AgentPose | None) -> Pose:
    """An agent pose as a navigation goal in the map frame: on the floor (z 0), heading yaw about z (the
    camera's pitch is not part of it); the identity Pose for None."""
    if pose is None:
        return Pose()
    half = math.radians(pose.yaw_deg) / 2.0
    return Pose(
        position=Point(x=float(pose.x), y=float(pose.y), z=0.0),
        orientation=Quaternion(x=0.0, y=0.0, z=math.sin(half), w=math.cos(half)),
    )


def pose_from_msg(msg: AgentPoseMsg) -> AgentPose:
    values = (msg.x, msg.y, msg.yaw_deg, msg.horizon_deg)
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"agent pose has non-finite values: {values}")
    return AgentPose(*values, crouching=bool(msg.crouching))


def camera_view_to_msg(view: CameraView | None, frame_id: str = ROOM_FRAME_ID) -> CameraViewMsg:
    """A CameraView message (valid false for None); the coarse depth in millimetres."""
    if view is None:
        return CameraViewMsg(valid=False)
    k = view.intrinsics
    gh, gw = view.depth.shape
    mm = np.clip(np.round(view.depth.astype(np.float64) * 1000.0), 0, 65535).astype(np.uint16)
    return CameraViewMsg(
        valid=True, frame_id=frame_id, pose=camera_pose_to_msg(view.pose), fx=k.fx, fy=k.fy, cx=k.cx,
        cy=k.cy, width=k.width, height=k.height, depth_grid_width=gw, depth_grid_height=gh,
        depth_mm=array.array("H", mm.tobytes()),
    )  # fmt: skip


def camera_view_from_msg(msg: CameraViewMsg) -> CameraView | None:
    """The core CameraView of a message (None when not valid); ValueError with the reason if inconsistent."""
    if not msg.valid:
        return None
    gh, gw = int(msg.depth_grid_height), int(msg.depth_grid_width)
    if not (1 <= gh <= MAX_VIEW_GRID and 1 <= gw <= MAX_VIEW_GRID):
        raise ValueError(f"view depth grid must be 1..{MAX_VIEW_GRID} cells a side, got {gw}x{gh}")
    values = msg.depth_mm
    depth = (
        np.frombuffer(values, np.uint16) if isinstance(values, array.array) and values.typecode == "H"
        else np.asarray(values, np.uint16)
    ).reshape(-1)  # fmt: skip
    if depth.size != gh * gw:
        raise ValueError(f"view depth_mm has {depth.size} values, expected {gw}x{gh}")
    intrinsics = Intrinsics(float(msg.fx), float(msg.fy), float(msg.cx), float(msg.cy),
                            int(msg.width), int(msg.height))  # fmt: skip
    grid = depth.reshape(gh, gw).astype(np.float32) / 1000.0
    return CameraView(camera_pose_from_msg(msg.pose), intrinsics, grid)


def lifted_from_msg(msg: DetectionArray) -> Lifted:
    """The 3D grounding of a DetectionArray's detections (invalid rows where position_valid is false)."""
    dets = msg.detections
    n = len(dets)
    if n == 0:
        return Lifted.invalid(0)
    valid = np.array([bool(d.position_valid) for d in dets], bool)
    positions = np.array([(d.position.x, d.position.y, d.position.z) for d in dets], np.float64)
    extents = np.array([d.extent for d in dets], np.float64)
    bad = valid & ~(np.isfinite(positions).all(axis=1) & np.isfinite(extents) & (extents >= 0))
    if bad.any():
        raise ValueError(f"detection {int(np.flatnonzero(bad)[0])} has a NaN, infinite or negative 3D field")
    return Lifted(np.where(valid[:, None], positions, 0.0), np.where(valid, extents, 0.0).astype(np.float32),
                  valid)  # fmt: skip


def detections_to_msg(
    boxes: np.ndarray,
    header: Header,
    image_width: int,
    image_height: int,
    scores: np.ndarray | None = None,
    instance_ids: np.ndarray | None = None,
    pickupable: np.ndarray | None = None,
    lifted: Lifted | None = None,
    view: CameraView | None = None,
) -> DetectionArray:
    """A DetectionArray from (n, 4) [x_min, y_min, x_max, y_max] pixel boxes and optional per-box fields,
    the boxes' 3D grounding and the frame's camera view."""
    boxes = np.asarray(boxes, dtype=np.float32).reshape(-1, 4)
    n = len(boxes)
    scores = np.ones(n, np.float32) if scores is None else np.asarray(scores, np.float32)
    ids = (
        np.full(n, Detection.INSTANCE_UNKNOWN, np.int64) if instance_ids is None else np.asarray(instance_ids)
    )
    picks = np.zeros(n, bool) if pickupable is None else np.asarray(pickupable, bool)
    lifted = Lifted.invalid(n) if lifted is None else lifted
    if not (len(scores) == len(ids) == len(picks) == len(lifted.valid) == n):
        raise ValueError(
            f"per-box fields must have {n} entries (scores {len(scores)}, ids {len(ids)}, "
            f"pickupable {len(picks)}, 3D {len(lifted.valid)})"
        )
    detections = [
        Detection(
            x_min=float(b[0]),
            y_min=float(b[1]),
            x_max=float(b[2]),
            y_max=float(b[3]),
            score=float(s),
            instance_id=int(i),
            pickupable=bool(p),
            position=point_to_msg(pos if ok else None),
            extent=float(e) if ok else 0.0,
            position_valid=bool(ok),
        )
        for b, s, i, p, pos, e, ok in zip(
            boxes, scores, ids, picks, lifted.positions, lifted.extents, lifted.valid, strict=True
        )
    ]
    return DetectionArray(
        header=header,
        image_width=int(image_width),
        image_height=int(image_height),
        detections=detections,
        view=camera_view_to_msg(view),
    )


def boxes_from_msg(msg: DetectionArray) -> np.ndarray:
    """(n, 4) float32 boxes of a DetectionArray."""
    if not msg.detections:
        return np.zeros((0, 4), np.float32)
    return np.array([[d.x_min, d.y_min, d.x_max, d.y_max] for d in msg.detections], dtype=np.float32)


def local_graph_to_msg(
    local: LocalGraph,
    detections: DetectionArray,
    episode_id: str = "",
    phase: int = Phase.WALKTHROUGH,
) -> LocalGraphMsg:
    """A LocalGraph message; ``detections`` must be the n detections the features were computed for."""
    if len(detections.detections) != local.num_nodes:
        raise ValueError(
            f"{len(detections.detections)} detections for a local graph of {local.num_nodes} nodes"
        )
    return LocalGraphMsg(
        header=detections.header,
        episode_id=episode_id,
        phase=int(phase),
        step_index=int(local.step),
        detections=detections,
        feature_dim=local.feature_dim,
        object_feature_dim=local.object_feature_dim,
        node_features=float_array(local.node_features),
        edge_features=float_array(local.edge_features),
        object_features=float_array(local.object_features),
    )


def local_graph_from_msg(msg: LocalGraphMsg) -> LocalGraph:
    """The core LocalGraph of a message; ValueError (with the reason) for inconsistent sizes or bad values."""
    n = len(msg.detections.detections)
    dim, obj_dim = int(msg.feature_dim), int(msg.object_feature_dim)
    if dim < 1 or obj_dim < 1:
        raise ValueError(f"feature_dim and object_feature_dim must be >= 1, got {dim} and {obj_dim}")
    expected = {
        "node_features": n * dim,
        "edge_features": n * (n - 1) * dim,
        "object_features": n * obj_dim,
    }
    arrays = {}
    for name, size in expected.items():
        values = read_float_array(getattr(msg, name), name)
        if values.size != size:
            raise ValueError(f"{name} has {values.size} values, expected {size} for {n} detections")
        arrays[name] = values
    ids = np.array([d.instance_id for d in msg.detections.detections], dtype=np.int64)
    lifted = lifted_from_msg(msg.detections)
    return LocalGraph(
        boxes=boxes_from_msg(msg.detections),
        node_features=arrays["node_features"].reshape(n, dim),
        edge_features=arrays["edge_features"].reshape(n * (n - 1), dim),
        object_features=arrays["object_features"].reshape(n, obj_dim),
        step=int(msg.step_index),
        instance_ids=ids,
        positions=lifted.positions,
        extents=lifted.extents,
        position_valid=lifted.valid,
        view=camera_view_from_msg(msg.detections.view),
    )
