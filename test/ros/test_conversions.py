"""Core types <-> csr_msgs: what the nodes will publish, field by field."""

from __future__ import annotations

import math

import numpy as np
import pytest
from csr_msgs.msg import StateGraph as StateGraphMsg

from csr_ros.core.change_detection import detect_changes
from csr_ros.core.local_graph import LocalGraph, edge_index
from csr_ros.core.planner import plan_rearrangement
from csr_ros.core.scene_graph import SceneGraph
from csr_ros.core.state_graph import StateGraph
from csr_ros.core.types import AgentPose, Phase
from csr_ros.nodes.conversions import (
    detections_to_msg,
    local_graph_from_msg,
    local_graph_to_msg,
    make_header,
    pose_from_msg,
    pose_to_msg,
    stamp_to_ns,
)
from csr_ros.nodes.graph_conversions import graph_update_to_msg, scene_graph_to_msg, state_graph_to_msg
from csr_ros.nodes.report_conversions import change_report_to_msg, rearrangement_plan_to_msg


def frame(n: int, step: int = 0, seed: int = 0) -> LocalGraph:
    rng = np.random.default_rng(seed)
    boxes = np.array([[10 * i, 5, 10 * i + 8, 30] for i in range(n)], np.float32).reshape(n, 4)
    return LocalGraph(
        boxes=boxes,
        node_features=rng.normal(size=(n, 6)),
        edge_features=rng.normal(size=(n * (n - 1), 6)),
        object_features=rng.normal(size=(n, 3)),
        step=step,
    )


def test_header_stamp_round_trip() -> None:
    header = make_header(12_345_678_901, "cam")
    assert (header.stamp.sec, header.stamp.nanosec, header.frame_id) == (12, 345_678_901, "cam")
    assert stamp_to_ns(header.stamp) == 12_345_678_901
    with pytest.raises(ValueError):
        make_header(-1)


@pytest.mark.parametrize("n", [0, 1, 4])
def test_local_graph_round_trip(n: int) -> None:
    local = frame(n, step=9)
    dets = detections_to_msg(local.boxes, make_header(5), 224, 224)
    msg = local_graph_to_msg(local, dets, episode_id="e", phase=Phase.UNSHUFFLE)
    assert (msg.step_index, msg.phase, msg.feature_dim, msg.object_feature_dim) == (9, 1, 6, 3)
    assert len(msg.edge_features) == n * (n - 1) * 6
    back = local_graph_from_msg(msg)
    assert back.num_nodes == n and back.step == 9
    assert np.array_equal(back.node_features, local.node_features)
    assert np.array_equal(back.edge_features, local.edge_features)
    assert np.array_equal(back.boxes, local.boxes)
    assert np.array_equal(back.instance_ids, np.full(n, -1))
    if n >= 2:
        row = edge_index(1, 0, n)
        flat = np.frombuffer(msg.edge_features, np.float32).reshape(-1, 6)
        assert np.array_equal(flat[row], local.edge_feature(1, 0))


def test_local_graph_from_msg_rejects_bad_messages() -> None:
    local = frame(3)
    msg = local_graph_to_msg(local, detections_to_msg(local.boxes, make_header(), 224, 224))
    short = local_graph_to_msg(local, detections_to_msg(local.boxes, make_header(), 224, 224))
    short.edge_features = short.edge_features[:-1]
    with pytest.raises(ValueError, match="edge_features has 35 values, expected 36"):
        local_graph_from_msg(short)
    msg.node_features[4] = math.nan
    with pytest.raises(ValueError, match="(?i)nan|finite"):
        local_graph_from_msg(msg)
    msg.feature_dim = 0
    with pytest.raises(ValueError, match="feature_dim"):
        local_graph_from_msg(msg)
    with pytest.raises(ValueError, match="2 detections for a local graph of 3"):
        local_graph_to_msg(local, detections_to_msg(local.boxes[:2], make_header(), 224, 224))


def test_scene_graph_and_update_messages() -> None:
    graph = SceneGraph(6, 3, averaging="mean")
    graph.update(frame(3, step=0, seed=1))
    result = graph.update(frame(3, step=1, seed=1))  # the same features again: all three match
    update = graph_update_to_msg(graph, result, make_header(7), "e", Phase.WALKTHROUGH, 1)
    assert list(update.assignment) == [0, 1, 2] and update.revision == 2
    assert [n.id for n in update.updated_nodes] == [0, 1, 2] and not update.added_nodes
    assert len(update.updated_edges) == 6 and all(e.observation_count == 2 for e in update.updated_edges)
    snapshot = scene_graph_to_msg(graph, make_header(7), "e", Phase.WALKTHROUGH)
    assert snapshot.averaging == snapshot.AVERAGING_MEAN and snapshot.revision == 2
    assert [n.observation_count for n in snapshot.nodes] == [2, 2, 2]
    assert np.allclose(np.frombuffer(snapshot.nodes[1].feature, np.float32), graph.node(1).feature)


def test_state_graph_change_report_and_plan_messages() -> None:
    walk, unshuffle = StateGraph(), StateGraph()
    a, b = AgentPose(0, 0, 0, 0), AgentPose(0.25, 0, 0, 0)
    s0 = walk.add_observation(a, [0], Phase.WALKTHROUGH)
    walk.add_observation(b, [1], Phase.WALKTHROUGH, action="MoveAhead", previous_state=s0)
    u0 = unshuffle.add_observation(a, [1], Phase.UNSHUFFLE)
    unshuffle.add_observation(b, [0], Phase.UNSHUFFLE, action="MoveAhead", previous_state=u0)
    from csr_ros.core.state_graph import fuse_state_graphs

    fused = fuse_state_graphs(walk, unshuffle)
    msg = state_graph_to_msg(fused, make_header(), "e")
    assert msg.phase == StateGraphMsg.PHASE_FUSED and len(msg.states) == 2
    assert list(msg.states[1].walkthrough_visible_node_ids) == [1]
    assert list(msg.states[1].unshuffle_visible_node_ids) == [0]
    assert {(t.action, t.inferred) for t in msg.transitions} == {("MoveAhead", False), ("MoveBack", True)}

    w_graph, u_graph = SceneGraph(6, 3), SceneGraph(6, 3)
    w_graph.update(frame(2, seed=3))
    moved = frame(2, seed=3)
    other = frame(2, seed=4)
    # Same objects (object features), node 0 seen in a new place (different scene feature).
    u_graph.update(
        LocalGraph(
            boxes=moved.boxes,
            node_features=np.vstack([other.node_features[0], moved.node_features[1]]),
            edge_features=other.edge_features,
            object_features=moved.object_features,
            step=0,
        )
    )
    report = detect_changes(w_graph, u_graph)
    report_msg = change_report_to_msg(report, make_header(), "e", w_graph.revision, u_graph.revision)
    assert [(m.walkthrough_node_id, m.unshuffle_node_id, m.moved) for m in report_msg.matches] == [
        (0, 0, True),
        (1, 1, False),
    ]
    assert report_msg.matches[1].scene_similarity == pytest.approx(1.0, abs=1e-6)

    plan = plan_rearrangement(fused, [(0, 0)])  # seen at b in unshuffle, at a in walkthrough
    plan_msg = rearrangement_plan_to_msg(plan, make_header(), "e")
    assert list(plan_msg.actions) == ["MoveAhead", "Pickup", "MoveBack", "Place"]
    assert plan_msg.objects[0].reachable and list(plan_msg.objects[0].actions_to_goal) == ["MoveBack"]
    target = plan_msg.objects[0]
    assert target.pickup_pose_valid and target.place_pose_valid
    for msg_pose, pose in ((target.pickup_pose, plan.objects[0].pickup_pose),
                           (target.place_pose, plan.objects[0].place_pose)):  # fmt: skip
        o = msg_pose.orientation
        assert (msg_pose.position.x, msg_pose.position.y, msg_pose.position.z) == (pose.x, pose.y, 0.0)
        yaw = math.degrees(2 * math.atan2(o.z, o.w)) % 360.0
        assert (o.x, o.y) == (0.0, 0.0) and yaw == pytest.approx(pose.yaw_deg % 360.0, abs=1e-9)


def test_pose_round_trip_and_nan() -> None:
    pose = AgentPose(1.25, -0.5, 270.0, 30.0)
    assert pose_from_msg(pose_to_msg(pose)) == pose
    crouched = AgentPose(1.25, -0.5, 270.0, 30.0, crouching=True)
    assert pose_to_msg(crouched).crouching and pose_from_msg(pose_to_msg(crouched)) == crouched
    bad = pose_to_msg(pose)
    bad.yaw_deg = math.nan
    with pytest.raises(ValueError, match="non-finite"):
        pose_from_msg(bad)


# ---------------------------------------------------------------------------------------- 3D grounding
def grounded_frame(n: int, step: int = 0) -> LocalGraph:
    from csr_ros.core.geometry import CameraView, Intrinsics

    base = frame(n, step)
    t = np.eye(4)
    t[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    t[:3, 3] = (1.0, 2.0, 1.5)
    view = CameraView(t, Intrinsics(112.0, 112.0, 112.0, 112.0, 224, 224),
                      np.round(np.linspace(0.5, 4.0, 64).reshape(8, 8), 3).astype(np.float32))  # fmt: skip
    valid = np.arange(n) % 2 == 0
    return LocalGraph(base.boxes, base.node_features, base.edge_features, base.object_features, step,
                      positions=np.arange(3 * n, dtype=float).reshape(n, 3) / 7, extents=np.full(n, 0.25),
                      position_valid=valid, view=view)  # fmt: skip


def test_grounded_local_graph_and_scene_graph_round_trip() -> None:
    from csr_ros.core.phase_map import MapConfig
    from csr_ros.core.scene_graph_arrays import graphs_equal
    from csr_ros.nodes.graph_conversions import scene_graph_from_msg

    local = grounded_frame(3)
    det = detections_to_msg(local.boxes, make_header(5), 224, 224, lifted=_lifted(local), view=local.view)
    back = local_graph_from_msg(local_graph_to_msg(local, det))
    np.testing.assert_array_equal(back.position_valid, local.position_valid)
    np.testing.assert_allclose(back.positions, local.positions, atol=0)
    np.testing.assert_allclose(back.extents, local.extents)
    np.testing.assert_allclose(back.view.pose, local.view.pose, atol=1e-12)
    np.testing.assert_array_equal(back.view.depth, local.view.depth)  # whole millimetres survive exactly
    graph = SceneGraph(6, 3, 0.5, "ema", MapConfig().geometry())
    graph.update(local)
    graph.add_view(local.view)
    rebuilt = scene_graph_from_msg(scene_graph_to_msg(graph, make_header(0), "e", 0))
    np.testing.assert_allclose(rebuilt.positions, graph.positions)
    assert rebuilt.position_valid.tolist() == graph.position_valid.tolist()
    assert len(rebuilt.views) == 1 and np.array_equal(rebuilt.views[0].depth, graph.views[0].depth)
    assert rebuilt.geometry is not None and graphs_equal(rebuilt, scene_graph_from_msg(scene_graph_to_msg(
        rebuilt, make_header(0), "e", 0)))  # fmt: skip
    for name in ("gate_m", "gate_extent_factor", "wide_gate_extent_factor", "wide_match_threshold",
                 "wide_min_extent_m", "wide_min_smaller_extent_m"):  # fmt: skip
        assert getattr(rebuilt.geometry, name) == pytest.approx(getattr(graph.geometry, name)), name
    hostile = scene_graph_to_msg(graph, make_header(0), "e", 0)
    hostile.wide_min_extent_m = float("nan")  # anyone on the domain may publish a snapshot
    with pytest.raises(ValueError, match="wide_min_extent_m"):
        scene_graph_from_msg(hostile)
    hostile = scene_graph_to_msg(graph, make_header(0), "e", 0)
    hostile.wide_min_smaller_extent_m = -1.0
    with pytest.raises(ValueError, match="wide_min_smaller_extent_m"):
        scene_graph_from_msg(hostile)


def _lifted(local: LocalGraph):  # noqa: ANN202
    from csr_ros.core.geometry import Lifted

    return Lifted(local.positions, local.extents, local.position_valid)


def test_hostile_3d_fields_are_refused_with_a_reason() -> None:
    local = grounded_frame(2)

    def fresh():  # noqa: ANN202 - a new message each time: the cases mutate it
        det = detections_to_msg(local.boxes, make_header(5), 224, 224, lifted=_lifted(local), view=local.view)
        return local_graph_to_msg(local, det)

    msg = fresh()
    msg.detections.detections[0].position.x = math.nan  # a valid position that is NaN
    with pytest.raises(ValueError, match="NaN"):
        local_graph_from_msg(msg)
    msg = fresh()
    msg.detections.detections[0].extent = -1.0
    with pytest.raises(ValueError, match="negative"):
        local_graph_from_msg(msg)
    for field, value, match in (
        ("depth_grid_width", 1000, "grid"),
        ("depth_grid_height", 7, "expected"),
        ("fx", 0.0, "focal"),
    ):
        msg = fresh()
        setattr(msg.detections.view, field, value)
        with pytest.raises(ValueError, match=match):
            local_graph_from_msg(msg)
    msg = fresh()
    msg.detections.view.pose.orientation.w = 5.0  # not a unit quaternion
    with pytest.raises(ValueError, match="unit"):
        local_graph_from_msg(msg)
    msg = fresh()
    msg.detections.detections[1].position.x = math.nan  # invalid positions are ignored, NaN or not
    assert not local_graph_from_msg(msg).position_valid[1]


def test_change_report_and_plan_carry_positions() -> None:
    from csr_ros.core.change_detection import ChangeGeometry

    w, u = SceneGraph(6, 3, 0.5), SceneGraph(6, 3, 0.5)
    w.update(grounded_frame(1))
    there = w.positions + [0.0, 0.5, 0.0]
    moved = LocalGraph([[0.0, 0.0, 10.0, 10.0]], w.node_features, np.zeros((0, 6)), w.object_features, 0,
                       positions=there, extents=[0.1], position_valid=[True])  # fmt: skip
    u.update(moved)
    report = detect_changes(w, u, 0.4, 0.8, geometry=ChangeGeometry(gate_m=0.6))  # 0.5 m: still in place
    msg = change_report_to_msg(report, make_header(0), "e", 1, 1)
    assert msg.method == "geometric" and len(msg.matches) == 1
    m = msg.matches[0]
    assert m.moved and m.evidence == "displaced" and m.positions_valid
    assert m.displacement_m == pytest.approx(0.5) and m.unshuffle_position.y == pytest.approx(1 / 7 + 0.5)
    sg = StateGraph()
    sg.add_observation(AgentPose(0.0, 0.0, 0.0, 0.0), [0], Phase.WALKTHROUGH)
    sg.add_observation(AgentPose(0.0, 0.0, 0.0, 0.0), [0], Phase.UNSHUFFLE, previous_state=0)
    plan = plan_rearrangement(sg, [(0, 0)], None, {0: np.array([0.0, 0.3, 0.0])}, {0: np.zeros(3)})
    pm = rearrangement_plan_to_msg(plan, make_header(0), "e").objects[0]
    assert pm.pickup_position_valid and pm.place_position_valid and pm.pickup_position.y == pytest.approx(0.3)
