"""The main job end to end: the shipped episode through the node graph (every node its own process, 1x rate),
with ground-truth boxes (the detector's gt backend), checked against the ground truth and against the same
work done in-process (parity)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from csr_ros.core.phase_map import load_phase_map
from csr_ros.core.state_graph import StateGraph, floor_state_graph, fuse_state_graphs
from csr_ros.core.types import NAVIGATION_ACTIONS, PICKUP, PLACE, Phase
from csr_ros.sim.agent import GridNavigator
from csr_ros.sim.rooms import generate_room
from csr_ros.tools.demo import read_recording
from test.ros_helpers import REPO_ROOT

EPISODE = REPO_ROOT / "bags" / "room200000"


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory: pytest.TempPathFactory, worker_domain_id: int) -> tuple[Path, str]:
    import os

    out = tmp_path_factory.mktemp("demo") / "run"
    env = dict(os.environ)
    env.update(ROS_DOMAIN_ID=str(worker_domain_id), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               ROS_LOG_DIR=str(out.parent / "ros_log"), PYTHONUNBUFFERED="1")  # fmt: skip
    command = [sys.executable, "-m", "csr_ros.tools.demo", "--episode", str(EPISODE), "--out", str(out),
               "--rate", "1.0", "--set", "encoder.threads=1", "--set", "detector.backend=gt"]  # fmt: skip
    result = subprocess.run(command, env=env, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout[-5000:] + result.stderr[-5000:]
    return out, result.stdout


def execute_plan(graph: StateGraph, plan: dict, navigator: GridNavigator | None = None) -> list[str]:
    """Walk the plan through the state graph, and the simulator's navigator when given (every action must
    succeed there and land on the graph's next state); returns the problems found (none: valid)."""
    problems = []
    state = plan["start_state"]
    for obj in plan["objects"]:
        if not obj["reachable"]:
            continue
        for phase, node, actions in (
            (Phase.UNSHUFFLE, obj["unshuffle_node_id"], obj["actions_to_object"]),
            (Phase.WALKTHROUGH, obj["walkthrough_node_id"], obj["actions_to_goal"]),
        ):
            for action in actions:
                assert action in NAVIGATION_ACTIONS
                nxt = graph.successors(state).get(action)
                if nxt is None:
                    problems.append(f"no {action} from state {state}")
                    break
                if navigator is not None:
                    pose, ok = navigator.step(graph.state(state).pose, action)
                    if not ok or graph.find_state(pose) != nxt:
                        problems.append(f"{action} from state {state} does not reach {nxt} in the simulator")
                state = nxt
            if node not in graph.state(state).visible.get(phase, set()):
                problems.append(f"node {node} ({phase.name}) is not visible from state {state}")
    expected = [a for o in plan["objects"] if o["reachable"]
                for a in (*o["actions_to_object"], PICKUP, *o["actions_to_goal"], PLACE)]  # fmt: skip
    if plan["actions"] != expected:
        problems.append("the flat action list does not match the per-object plans")
    return problems


def test_demo_writes_the_result_folder(demo_run: tuple[Path, str]) -> None:
    out, stdout = demo_run
    for name in ("changes.json", "plan.json", "summary.json", "summary.png"):
        assert (out / name).is_file(), name
    assert {p.name for p in (out / "graphs").iterdir()} == {
        "room200000.walkthrough.npz",
        "room200000.unshuffle.npz",
    }
    assert "moved:" in stdout and "plan:" in stdout and "nodes for" in stdout
    # 3D grounding end to end: the detector lifted every frame's boxes, the graphs hold positions and views.
    for phase in ("walkthrough", "unshuffle"):
        phase_map, _ = load_phase_map(out / "graphs" / f"room200000.{phase}.npz")
        graph = phase_map.scene_graph
        assert phase_map.steps_without_features == [], "frames merged without their local graph"
        assert len(graph.views) == 151 and graph.geometry is not None, "frames in 2D (no depth view)"
        assert graph.position_valid.mean() > 0.9, graph.position_valid


def test_revisions_are_monotonic_and_every_frame_is_merged(demo_run: tuple[Path, str]) -> None:
    out, _ = demo_run
    updates = read_recording(out / "recording")["/csr/graph_updates"]
    for phase in (0, 1):
        mine = [u for u in updates if u.phase == phase]
        assert [u.step_index for u in mine] == list(range(151))
        revisions = [u.revision for u in mine]
        assert revisions == sorted(revisions) and revisions[-1] > 0


def test_graph_sizes_and_moved_objects_against_ground_truth(demo_run: tuple[Path, str]) -> None:
    out, _ = demo_run
    summary = json.loads((out / "summary.json").read_text())
    for phase in ("walkthrough", "unshuffle"):
        s = summary[phase]
        assert s["frames"] == 151
        # Close to the instances seen: neither merging everything nor a node per frame.
        assert 0.5 * s["instances_seen"] <= s["nodes"] <= 2.0 * s["instances_seen"], s
    # Which objects moved: the shipped encoders do not find them yet (docs/results.md), so this checks that
    # the summary reports exactly what the change report flagged, against the bag's ground truth.
    changes = json.loads((out / "changes.json").read_text())
    flagged = [(m["walkthrough_node_id"], m["unshuffle_node_id"]) for m in changes["matches"] if m["moved"]]
    moved = summary["moved"]
    assert [(p["walkthrough_node"], p["unshuffle_node"]) for p in moved["pairs"]] == flagged
    assert moved["ground_truth"] == [6, 13, 14]
    assert moved["true_positives"] + len(moved["missed"]) == 3


def test_plan_is_non_empty_and_valid_on_the_fused_state_graph(demo_run: tuple[Path, str]) -> None:
    out, _ = demo_run
    plan = json.loads((out / "plan.json").read_text())
    walkthrough, _ = load_phase_map(out / "graphs" / "room200000.walkthrough.npz")
    unshuffle, _ = load_phase_map(out / "graphs" / "room200000.unshuffle.npz")
    fused = fuse_state_graphs(walkthrough.state_graph, unshuffle.state_graph)
    changes = json.loads((out / "changes.json").read_text())
    # The planner plans over the floor graph; its steps must be the simulator's.
    navigator = GridNavigator(generate_room(200000))
    flagged = {(m["walkthrough_node_id"], m["unshuffle_node_id"]) for m in changes["matches"] if m["moved"]}
    # One plan per flagged object (none when nothing was flagged), each executable on the fused state graph.
    assert {(o["walkthrough_node_id"], o["unshuffle_node_id"]) for o in plan["objects"]} == flagged
    assert bool(plan["actions"]) == any(o["reachable"] for o in plan["objects"])
    assert execute_plan(floor_state_graph(fused), plan, navigator) == []


def test_ros_pipeline_matches_the_in_process_run(
    demo_run: tuple[Path, str], in_process_reference: dict[str, Any]
) -> None:
    assert_matches_in_process(demo_run[0], in_process_reference)


def assert_matches_in_process(out: Path, reference: dict[str, Any]) -> None:
    """The run in `out` (csr_demo's layout) made the in-process run's assignments, matches and plan."""
    recording = read_recording(out / "recording")
    updates = recording["/csr/graph_updates"]
    for phase, assignments in enumerate(reference["assignments"]):
        ros = [np.asarray(x.assignment).tolist() for x in updates if x.phase == phase]
        assert len(ros) == len(assignments)
        for k, (a, b) in enumerate(zip(ros, assignments, strict=True)):
            assert a == b, f"phase {phase} frame {k}: ROS {a} vs in-process {b}"
    report = recording["/csr/changes"][-1]
    # With depth on (the shipped bags have it), both sides decide by the geometric rule.
    assert report.method == reference["method"] == "geometric"
    ros_matches = [
        [m.walkthrough_node_id, m.unshuffle_node_id, bool(m.moved), m.evidence] for m in report.matches
    ]
    assert ros_matches == reference["matches"]
    np.testing.assert_allclose(
        [m.displacement_m for m in report.matches], reference["displacements"], rtol=1e-6, equal_nan=True
    )
    assert list(report.gone_walkthrough_node_ids) == reference["gone"]
    assert list(report.appeared_unshuffle_node_ids) == reference["appeared"]
    np.testing.assert_allclose(
        [m.scene_similarity for m in report.matches], reference["scene_similarities"], atol=1e-5
    )
    plan = recording["/csr/plan"][-1]
    assert list(plan.actions) == reference["plan_actions"]
