"""Conversions between the plain CSR core types (csr_ros.core) and csr_msgs messages.

The nodes only translate messages; this is the one place that knows both sides. Float arrays are copied
through ``array.array('f', bytes)`` because assigning numpy arrays to generated ``float32[]`` fields is ~70x
slower (see ../shared/PLATFORM.md).
"""

from __future__ import annotations

import array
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
from std_msgs.msg import Header

from csr_ros.core.change_detection import ChangeReport
from csr_ros.core.local_graph import LocalGraph
from csr_ros.core.planner import RearrangementPlan
from csr_ros.core.scene_graph import FORMAT_NAME as SCENE_GRAPH_FORMAT
from csr_ros.core.scene_graph import FORMAT_VERSION as SCENE_GRAPH_FORMAT_VERSION
from csr_ros.core.scene_graph import SceneEdge, SceneGraph, SceneNode, UpdateResult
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


def detections_to_msg(
    boxes: np.ndarray,
    header: Header,
    image_width: int,
    image_height: int,
    scores: np.ndarray | None = None,
    instance_ids: np.ndarray | None = None,
    pickupable: np.ndarray | None = None,
) -> DetectionArray:
    """A DetectionArray from (n, 4) [x_min, y_min, x_max, y_max] pixel boxes and optional per-box fields."""
    boxes = np.asarray(boxes, dtype=np.float32).reshape(-1, 4)
    n = len(boxes)
    scores = np.ones(n, np.float32) if scores is None else np.asarray(scores, np.float32)
    ids = (
        np.full(n, Detection.INSTANCE_UNKNOWN, np.int64) if instance_ids is None else np.asarray(instance_ids)
    )
    picks = np.zeros(n, bool) if pickupable is None else np.asarray(pickupable, bool)
    if not (len(scores) == len(ids) == len(picks) == n):
        raise ValueError(
            f"per-box fields must have {n} entries (scores {len(scores)}, ids {len(ids)}, "
            f"pickupable {len(picks)})"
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
        )
        for b, s, i, p in zip(boxes, scores, ids, picks, strict=True)
    ]
    return DetectionArray(
        header=header, image_width=int(image_width), image_height=int(image_height), detections=detections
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
    return LocalGraph(
        boxes=boxes_from_msg(msg.detections),
        node_features=arrays["node_features"].reshape(n, dim),
        edge_features=arrays["edge_features"].reshape(n * (n - 1), dim),
        object_features=arrays["object_features"].reshape(n, obj_dim),
        step=int(msg.step_index),
        instance_ids=ids,
    )


def scene_node_to_msg(node: SceneNode) -> SceneNodeMsg:
    return SceneNodeMsg(
        id=int(node.id),
        feature=float_array(node.feature),
        object_feature=float_array(node.object_feature),
        observation_count=int(node.observation_count),
        first_step=int(node.first_step),
        last_step=int(node.last_step),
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
    """A full snapshot of a scene graph."""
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
        matches=[
            MatchedObject(
                walkthrough_node_id=m.walkthrough_node,
                unshuffle_node_id=m.unshuffle_node,
                object_similarity=float(m.object_similarity),
                scene_similarity=float(m.scene_similarity),
                moved=bool(m.moved),
            )
            for m in report.matches
        ],
        unmatched_walkthrough_node_ids=sorted(report.unmatched_walkthrough),
        unmatched_unshuffle_node_ids=sorted(report.unmatched_unshuffle),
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
    feature * count, so a rebuilt "mean" graph reads exactly but continues its averages approximately.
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
