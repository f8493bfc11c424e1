"""Conversions between the core scene and state graphs and their csr_msgs messages: SceneNode, SceneEdge,
SceneGraph (a full snapshot, both ways), GraphUpdate (the delta of one M_CSR update), AgentState,
StateTransition and StateGraph (both ways). The pieces they are made of are in conversions.py.
"""

from __future__ import annotations

import array
import dataclasses
import struct

import numpy as np
from csr_msgs.msg import AgentState as AgentStateMsg
from csr_msgs.msg import AgentStep, GraphUpdate, StateTransition
from csr_msgs.msg import LocalGraph as LocalGraphMsg
from csr_msgs.msg import SceneEdge as SceneEdgeMsg
from csr_msgs.msg import SceneGraph as SceneGraphMsg
from csr_msgs.msg import SceneNode as SceneNodeMsg
from csr_msgs.msg import StateGraph as StateGraphMsg
from rclpy.serialization import deserialize_message, serialize_message
from std_msgs.msg import Header

from csr_ros.core.matching import GeometricMatching
from csr_ros.core.merging import POSITION_WINDOW
from csr_ros.core.scene_graph import SceneEdge, SceneGraph, SceneNode, UpdateResult
from csr_ros.core.scene_graph_arrays import FORMAT_NAME as SCENE_GRAPH_FORMAT
from csr_ros.core.scene_graph_arrays import FORMAT_VERSION as SCENE_GRAPH_FORMAT_VERSION
from csr_ros.core.scene_graph_arrays import views_to_arrays
from csr_ros.core.state_graph import StateGraph
from csr_ros.core.types import ACTIONS, Phase
from csr_ros.nodes.conversions import (
    camera_view_from_msg,
    camera_view_to_msg,
    float_array,
    point_to_msg,
    pose_to_msg,
    read_float_array,
)

AVERAGING_TO_MSG = {
    "ema": SceneGraphMsg.AVERAGING_EMA,
    "mean": SceneGraphMsg.AVERAGING_MEAN,
    "first": SceneGraphMsg.AVERAGING_FIRST,
}

AVERAGING_FROM_MSG = {v: k for k, v in AVERAGING_TO_MSG.items()}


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
        wide_gate_extent_factor=float(g.wide_gate_extent_factor) if g else 0.0,
        wide_match_threshold=float(g.wide_match_threshold) if g else 0.0,
        wide_min_extent_m=float(g.wide_min_extent_m) if g else 0.0,
        wide_min_smaller_extent_m=float(g.wide_min_smaller_extent_m) if g else 0.0,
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
    try:
        arrays.update(views_to_arrays(views))
    except ValueError:
        raise ValueError("snapshot views have different depth grids") from None
    geometry = None
    if msg.geometric_matching:
        geometry = GeometricMatching(
            float(msg.geometric_match_threshold), float(msg.distance_weight), float(msg.gate_m),
            float(msg.gate_extent_factor), float(msg.wide_gate_extent_factor),
            float(msg.wide_match_threshold), float(msg.wide_min_extent_m),
            float(msg.wide_min_smaller_extent_m),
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


def state_graph_from_msg(msg: StateGraphMsg) -> StateGraph:
    """A state graph rebuilt from its message, validated (ValueError with the reason)."""
    n = len(msg.states)
    poses = np.zeros((n, 5), np.float64)
    mask = np.zeros(n, np.uint8)
    visible = {Phase.WALKTHROUGH: [], Phase.UNSHUFFLE: []}
    for k, s in enumerate(msg.states):
        if int(s.id) != k:
            raise ValueError(f"state {k} has id {s.id}; states must be ordered by id")
        poses[k] = (s.pose.x, s.pose.y, s.pose.yaw_deg, s.pose.horizon_deg, float(s.pose.crouching))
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


_LENGTH = struct.Struct("<I")


def journal_record(step: AgentStep, local: LocalGraphMsg | None) -> bytes:
    """One autosave journal record (csr_ros.core.journal): the step and its local graph, CDR-serialised."""
    step_bytes = serialize_message(step)
    local_bytes = serialize_message(local) if local is not None else b""
    return _LENGTH.pack(len(step_bytes)) + step_bytes + local_bytes


def read_journal_record(record: bytes) -> tuple[AgentStep, LocalGraphMsg | None]:
    """The messages of `journal_record`; any exception for bytes that are not one (check them after)."""
    (size,) = _LENGTH.unpack_from(record)
    step = deserialize_message(record[_LENGTH.size : _LENGTH.size + size], AgentStep)
    rest = record[_LENGTH.size + size :]
    return step, deserialize_message(rest, LocalGraphMsg) if rest else None
