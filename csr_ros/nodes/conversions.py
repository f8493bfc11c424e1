"""Conversions between the plain CSR core types (csr_ros.core) and csr_msgs messages.

The nodes only translate messages; this is the one place that knows both sides. Float arrays are copied
through ``array.array('f', bytes)`` because assigning numpy arrays to generated ``float32[]`` fields is ~70x
slower (see ../shared/PLATFORM.md).
"""

from __future__ import annotations

import array
import dataclasses
import math
from collections.abc import Sequence

import numpy as np
from builtin_interfaces.msg import Time
from csr_msgs.msg import (
    AgentPose as AgentPoseMsg,
)
from csr_msgs.msg import (
    AgentState as AgentStateMsg,
)
from csr_msgs.msg import CameraView as CameraViewMsg
from csr_msgs.msg import (
    ChangeReport as ChangeReportMsg,
)
from csr_msgs.msg import (
    Detection,
    DetectionArray,
    GraphUpdate,
    MatchedObject,
    StateTransition,
)
from csr_msgs.msg import (
    LocalGraph as LocalGraphMsg,
)
from csr_msgs.msg import ObjectPlan as ObjectPlanMsg
from csr_msgs.msg import (
    RearrangementPlan as RearrangementPlanMsg,
)
from csr_msgs.msg import (
    SceneEdge as SceneEdgeMsg,
)
from csr_msgs.msg import (
    SceneGraph as SceneGraphMsg,
)
from csr_msgs.msg import (
    SceneNode as SceneNodeMsg,
)
from csr_msgs.msg import (
    StateGraph as StateGraphMsg,
)
from geometry_msgs.msg import Point, Pose, Quaternion
from std_msgs.msg import Header

from csr_ros.core.change_detection import ChangeReport
from csr_ros.core.geometry import (
    ROOM_FRAME_ID,
    CameraView,
    Intrinsics,
    Lifted,
    pose_from_quaternion,
    quaternion_from_pose,
)
from csr_ros.core.local_graph import LocalGraph
from csr_ros.core.planner import RearrangementPlan
from csr_ros.core.scene_graph import FORMAT_NAME as SCENE_GRAPH_FORMAT
from csr_ros.core.scene_graph import FORMAT_VERSION as SCENE_GRAPH_FORMAT_VERSION
from csr_ros.core.scene_graph import (
    MAX_VIEW_GRID,
    POSITION_WINDOW,
    GeometricMatching,
    SceneEdge,
    SceneGraph,
    SceneNode,
    UpdateResult,
)
from csr_ros.core.state_graph import StateGraph
from csr_ros.core.types import ACTIONS, AgentPose, Phase

AVERAGING_TO_MSG = {
    "ema": SceneGraphMsg.AVERAGING_EMA,
    "mean": SceneGraphMsg.AVERAGING_MEAN,
    "first": SceneGraphMsg.AVERAGING_FIRST,
}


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


def scene_node_to_msg(node: SceneNode) -> SceneNodeMsg:
    return SceneNodeMsg(
        id=int(node.id),
        feature=float_array(node.feature),
        object_feature=float_array(node.object_feature),
        observation_count=int(node.observation_count),
        first_step=int(node.first_step),
        last_step=int(node.last_step),
        position=point_to_msg(node.position if node.position_valid else None),
        extent=float(node.extent),
        position_valid=bool(node.position_valid),
    )


def scene_edge_to_msg(edge: SceneEdge) -> SceneEdgeMsg:
    return SceneEdgeMsg(
        source_id=int(edge.source),
        target_id=int(edge.target),
        feature=float_array(edge.feature),
        observation_count=int(edge.observation_count),
        first_step=int(edge.first_step),
        last_step=int(edge.last_step),
    )


def scene_graph_to_msg(graph: SceneGraph, header: Header, episode_id: str, phase: int) -> SceneGraphMsg:
    """A full snapshot of a scene graph, with its camera views."""
    g = graph.geometry
    return SceneGraphMsg(
        header=header,
        episode_id=episode_id,
        phase=int(phase),
        revision=int(graph.revision),
        feature_dim=graph.feature_dim,
        object_feature_dim=graph.object_feature_dim,
        match_threshold=float(graph.match_threshold),
        averaging=AVERAGING_TO_MSG[graph.averaging],
        nodes=[scene_node_to_msg(graph.node(i)) for i in range(graph.num_nodes)],
        edges=[scene_edge_to_msg(e) for e in graph.edges()],
        geometric_matching=g is not None,
        geometric_match_threshold=float(g.match_threshold) if g else 0.0,
        distance_weight=float(g.distance_weight) if g else 0.0,
        gate_m=float(g.gate_m) if g else 0.0,
        gate_extent_factor=float(g.gate_extent_factor) if g else 0.0,
        views=[camera_view_to_msg(v) for v in graph.views],
    )


def graph_update_to_msg(
    graph: SceneGraph, result: UpdateResult, header: Header, episode_id: str, phase: int, step_index: int
) -> GraphUpdate:
    """The delta of one M_CSR update, with the contents of every node and edge it touched."""
    delta = result.delta
    return GraphUpdate(
        header=header,
        episode_id=episode_id,
        phase=int(phase),
        step_index=int(step_index),
        revision=int(result.revision),
        assignment=array.array("i", np.asarray(result.assignment, np.int32).tobytes()),
        match_similarity=float_array(result.similarities),
        added_nodes=[scene_node_to_msg(graph.node(i)) for i in delta.added_nodes],
        updated_nodes=[scene_node_to_msg(graph.node(i)) for i in delta.updated_nodes],
        added_edges=[scene_edge_to_msg(graph.edge(u, v)) for u, v in delta.added_edges],
        updated_edges=[scene_edge_to_msg(graph.edge(u, v)) for u, v in delta.updated_edges],
    )


def pose_to_msg(pose: AgentPose) -> AgentPoseMsg:
    return AgentPoseMsg(x=pose.x, y=pose.y, yaw_deg=pose.yaw_deg, horizon_deg=pose.horizon_deg)


def pose_from_msg(msg: AgentPoseMsg) -> AgentPose:
    values = (msg.x, msg.y, msg.yaw_deg, msg.horizon_deg)
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"agent pose has non-finite values: {values}")
    return AgentPose(*values)


def state_graph_to_msg(
    graph: StateGraph, header: Header, episode_id: str, phase: int = StateGraphMsg.PHASE_FUSED
) -> StateGraphMsg:
    """A state graph message (one phase, or PHASE_FUSED for a fused graph)."""
    states = [
        AgentStateMsg(
            id=s.id,
            pose=pose_to_msg(s.pose),
            walkthrough_visible_node_ids=sorted(s.visible.get(Phase.WALKTHROUGH, ())),
            unshuffle_visible_node_ids=sorted(s.visible.get(Phase.UNSHUFFLE, ())),
        )
        for s in graph.states
    ]
    transitions = [
        StateTransition(source_state=t.source, target_state=t.target, action=t.action, inferred=t.inferred)
        for t in graph.transitions()
    ]
    return StateGraphMsg(
        header=header,
        episode_id=episode_id,
        phase=int(phase),
        start_state=graph.start_state if graph.start_state is not None else 0,
        position_tolerance_m=float(graph.position_tolerance_m),
        rotation_tolerance_deg=float(graph.rotation_tolerance_deg),
        states=states,
        transitions=transitions,
    )


def change_report_to_msg(
    report: ChangeReport, header: Header, episode_id: str, walkthrough_revision: int, unshuffle_revision: int
) -> ChangeReportMsg:
    return ChangeReportMsg(
        header=header,
        episode_id=episode_id,
        walkthrough_revision=int(walkthrough_revision),
        unshuffle_revision=int(unshuffle_revision),
        object_match_threshold=float(report.object_match_threshold),
        moved_threshold=float(report.moved_threshold),
        method=report.method,
        matches=[
            MatchedObject(
                walkthrough_node_id=m.walkthrough_node,
                unshuffle_node_id=m.unshuffle_node,
                object_similarity=float(m.object_similarity),
                scene_similarity=float(m.scene_similarity),
                moved=bool(m.moved),
                evidence=m.evidence,
                positions_valid=m.walkthrough_position is not None and m.unshuffle_position is not None,
                walkthrough_position=point_to_msg(m.walkthrough_position),
                unshuffle_position=point_to_msg(m.unshuffle_position),
                displacement_m=float(m.displacement),
                walkthrough_place_views=int(m.walkthrough_place_views),
                unshuffle_place_views=int(m.unshuffle_place_views),
            )
            for m in report.matches
        ],
        unmatched_walkthrough_node_ids=sorted(report.unmatched_walkthrough),
        unmatched_unshuffle_node_ids=sorted(report.unmatched_unshuffle),
        gone_walkthrough_node_ids=sorted(report.gone),
        appeared_unshuffle_node_ids=sorted(report.appeared),
    )


def rearrangement_plan_to_msg(
    plan: RearrangementPlan, header: Header, episode_id: str
) -> RearrangementPlanMsg:
    objects = [
        ObjectPlanMsg(
            walkthrough_node_id=o.walkthrough_node,
            unshuffle_node_id=o.unshuffle_node,
            reachable=o.reachable,
            reason=o.reason,
            pickup_state=o.pickup_state if o.pickup_state is not None else 0,
            place_state=o.place_state if o.place_state is not None else 0,
            actions_to_object=list(o.actions_to_object),
            actions_to_goal=list(o.actions_to_goal),
            pickup_position_valid=o.pickup_position is not None,
            pickup_position=point_to_msg(o.pickup_position),
            place_position_valid=o.place_position is not None,
            place_position=point_to_msg(o.place_position),
        )
        for o in plan.objects
    ]
    return RearrangementPlanMsg(
        header=header,
        episode_id=episode_id,
        start_state=plan.start_state,
        objects=objects,
        actions=list(plan.actions),
    )


AVERAGING_FROM_MSG = {v: k for k, v in AVERAGING_TO_MSG.items()}


def scene_graph_from_msg(msg: SceneGraphMsg) -> SceneGraph:
    """A scene graph rebuilt from a snapshot, validated (ValueError with the reason).

    A snapshot carries features, not the float64 sums of "mean" averaging; those are rebuilt as
    feature * count, so a rebuilt "mean" graph reads exactly but continues its averages approximately. The
    same holds for positions: a snapshot carries each node's median, not its window of observations, so the
    window is rebuilt as that one position.
    """
    averaging = AVERAGING_FROM_MSG.get(int(msg.averaging))
    if averaging is None:
        raise ValueError(f"unknown averaging constant {msg.averaging}")
    dim, odim = int(msg.feature_dim), int(msg.object_feature_dim)
    n, e = len(msg.nodes), len(msg.edges)
    for k, node in enumerate(msg.nodes):
        if int(node.id) != k:
            raise ValueError(f"snapshot node {k} has id {node.id}; nodes must be ordered by id")

    def rows(values: list, width: int, name: str) -> np.ndarray:
        out = np.zeros((len(values), width), np.float32)
        for k, v in enumerate(values):
            if len(v) != width:
                raise ValueError(f"{name} {k} has {len(v)} values, expected {width}")
            out[k] = read_float_array(v, f"{name} {k}")
        return out

    arrays: dict[str, np.ndarray] = {
        "node_features": rows([m.feature for m in msg.nodes], dim, "node feature"),
        "node_object_features": rows([m.object_feature for m in msg.nodes], odim, "object feature"),
        "node_observation_counts": np.array([m.observation_count for m in msg.nodes], np.int64),
        "node_first_steps": np.array([m.first_step for m in msg.nodes], np.int64),
        "node_last_steps": np.array([m.last_step for m in msg.nodes], np.int64),
        "edge_sources": np.array([m.source_id for m in msg.edges], np.int64),
        "edge_targets": np.array([m.target_id for m in msg.edges], np.int64),
        "edge_features": rows([m.feature for m in msg.edges], dim, "edge feature"),
        "edge_observation_counts": np.array([m.observation_count for m in msg.edges], np.int64),
        "edge_first_steps": np.array([m.first_step for m in msg.edges], np.int64),
        "edge_last_steps": np.array([m.last_step for m in msg.edges], np.int64),
    }
    valid = np.array([bool(m.position_valid) for m in msg.nodes], bool)
    positions = np.array([(m.position.x, m.position.y, m.position.z) for m in msg.nodes], np.float64)
    extents = np.array([m.extent for m in msg.nodes], np.float32)
    positions = np.where(valid[:, None], positions.reshape(n, 3), 0.0)
    extents = np.where(valid, extents, 0.0).astype(np.float32)
    window = np.zeros((n, POSITION_WINDOW, 3))
    window[:, 0] = positions
    extent_window = np.zeros((n, POSITION_WINDOW), np.float32)
    extent_window[:, 0] = extents
    arrays.update(
        node_positions=positions, node_extents=extents, node_position_valid=valid,
        node_position_observations=window, node_extent_observations=extent_window,
        node_position_counts=valid.astype(np.int64),
    )  # fmt: skip
    views = [camera_view_from_msg(v) for v in msg.views]
    views = [v for v in views if v is not None]
    grid = views[0].depth.shape if views else (1, 1)
    arrays["view_poses"] = np.array([v.pose for v in views], np.float64).reshape(-1, 4, 4)
    arrays["view_intrinsics"] = np.array([v.intrinsics.as_array() for v in views], np.float64).reshape(-1, 6)
    try:
        arrays["view_depths"] = np.array([v.depth for v in views], np.float32).reshape(-1, *grid)
    except ValueError:
        raise ValueError("snapshot views have different depth grids") from None
    geometry = None
    if msg.geometric_matching:
        geometry = GeometricMatching(
            float(msg.geometric_match_threshold), float(msg.distance_weight), float(msg.gate_m),
            float(msg.gate_extent_factor),
        )  # fmt: skip
    if averaging == "mean":
        for name, counts, out in (
            ("node_features", "node_observation_counts", "node_feature_sums"),
            ("node_object_features", "node_observation_counts", "node_object_feature_sums"),
            ("edge_features", "edge_observation_counts", "edge_feature_sums"),
        ):
            arrays[out] = arrays[name].astype(np.float64) * arrays[counts][:, None]
    meta = {
        "format": SCENE_GRAPH_FORMAT,
        "format_version": SCENE_GRAPH_FORMAT_VERSION,
        "feature_dim": dim,
        "object_feature_dim": odim,
        "match_threshold": float(msg.match_threshold),
        "averaging": averaging,
        "revision": int(msg.revision),
        "num_nodes": n,
        "num_edges": e,
        "geometry": None if geometry is None else dataclasses.asdict(geometry),
        "num_views": len(views),
    }
    return SceneGraph.from_arrays(meta, arrays)


def state_graph_from_msg(msg: StateGraphMsg) -> StateGraph:
    """A state graph rebuilt from its message, validated (ValueError with the reason)."""
    n = len(msg.states)
    poses = np.zeros((n, 4), np.float64)
    mask = np.zeros(n, np.uint8)
    visible = {Phase.WALKTHROUGH: [], Phase.UNSHUFFLE: []}
    for k, s in enumerate(msg.states):
        if int(s.id) != k:
            raise ValueError(f"state {k} has id {s.id}; states must be ordered by id")
        poses[k] = (s.pose.x, s.pose.y, s.pose.yaw_deg, s.pose.horizon_deg)
        for phase, ids in (
            (Phase.WALKTHROUGH, s.walkthrough_visible_node_ids),
            (Phase.UNSHUFFLE, s.unshuffle_visible_node_ids),
        ):
            visible[phase].append(sorted(int(i) for i in ids))
            # A phase's set is kept when it has ids; the message cannot tell an empty set from none.
            if len(ids):
                mask[k] |= 1 << int(phase)
    arrays: dict[str, np.ndarray] = {"poses": poses, "state_phase_mask": mask}
    for phase, per_state in visible.items():
        offsets = np.zeros(n + 1, np.int64)
        offsets[1:] = np.cumsum([len(v) for v in per_state]) if n else []
        arrays[f"visible_offsets_{phase.name.lower()}"] = offsets
        arrays[f"visible_ids_{phase.name.lower()}"] = np.array([i for v in per_state for i in v], np.int64)
    try:
        index = {a: k for k, a in enumerate(ACTIONS)}
        arrays["transitions"] = np.array(
            [(t.source_state, t.target_state, index[t.action]) for t in msg.transitions], np.int64
        ).reshape(-1, 3)
    except KeyError as exc:
        raise ValueError(f"state graph transition with unknown action {exc}") from None
    arrays["transition_inferred"] = np.array([t.inferred for t in msg.transitions], np.uint8)
    meta = {
        "position_tolerance_m": float(msg.position_tolerance_m),
        "rotation_tolerance_deg": float(msg.rotation_tolerance_deg),
        "start_state": int(msg.start_state) if n else None,
        "conflicts": 0,
        "num_states": n,
        "num_transitions": len(msg.transitions),
    }
    return StateGraph.from_arrays(meta, arrays)
