"""The whole CSR pipeline in one process, on recorded phases: detection -> encoder -> graph builder -> change
detection -> planner. No ROS.

The ROS nodes do exactly this work, split over processes, with the same functions (`select_detections`,
`FrameEncoder.encode_frame`, `PhaseMap.add_frame`, `detect_changes`, `plan_rearrangement`). That makes this
module the reference for the parity test and the fast path for the evaluation suite, and it also scores a
run against the bag's ground truth (`ground_truth_summary`).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from csr_ros.bag.reader import RecordedPhase
from csr_ros.config import load_node_params
from csr_ros.core.change_detection import ChangeReport, detect_changes
from csr_ros.core.phase_map import MapConfig, PhaseMap, select_detections
from csr_ros.core.planner import RearrangementPlan, plan_rearrangement
from csr_ros.core.state_graph import StateGraph, fuse_state_graphs
from csr_ros.core.types import Phase
from csr_ros.model.inference import FrameEncoder, to_local_graph

__all__ = [
    "ChangeConfig",
    "DetectionConfig",
    "EpisodeResult",
    "PhaseResult",
    "ground_truth_summary",
    "load_pipeline_configs",
    "run_episode",
    "run_phase",
]


@dataclass(frozen=True)
class DetectionConfig:
    """The detector node's box filter (min_area in pixels; max_detections <= 0 keeps all)."""

    min_area: float = 200.0
    max_detections: int = 20


@dataclass(frozen=True)
class ChangeConfig:
    """The change detector's thresholds (CSR Sec. 4)."""

    object_match_threshold: float = 0.4
    moved_threshold: float = 0.8


def load_pipeline_configs(path: str | None = None) -> tuple[DetectionConfig, MapConfig, ChangeConfig]:
    """The three configs from a params file (default: the shipped config/csr.yaml), node by node."""

    def pick(cls: type, section: str) -> Any:
        params = load_node_params(section, path)
        names = cls.__dataclass_fields__
        return cls(**{k: v for k, v in params.items() if k in names})

    return (
        pick(DetectionConfig, "detector"),
        pick(MapConfig, "graph_builder"),
        pick(ChangeConfig, "change_detector"),
    )


@dataclass
class PhaseResult:
    """One phase run: its map, and per frame the kept boxes' ground-truth ids and global assignment."""

    phase_map: PhaseMap
    instance_ids: list[np.ndarray] = field(default_factory=list)
    assignments: list[np.ndarray] = field(default_factory=list)
    revisions: list[int] = field(default_factory=list)


@dataclass
class EpisodeResult:
    walkthrough: PhaseResult
    unshuffle: PhaseResult
    fused_state_graph: StateGraph
    changes: ChangeReport
    plan: RearrangementPlan


def run_phase(
    recorded: RecordedPhase,
    encoder: FrameEncoder,
    detection: DetectionConfig = DetectionConfig(),
    mapping: MapConfig | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> PhaseResult:
    """Build one phase's scene and state graphs from its recorded frames with ground-truth boxes."""
    mapping = mapping or MapConfig()
    phase_map = PhaseMap.create(recorded.phase, mapping)
    result = PhaseResult(phase_map)
    for k, step in enumerate(recorded.steps):
        keep = select_detections(step.boxes, step.scores, detection.min_area, detection.max_detections)
        features = encoder.encode_frame(step.rgb, step.boxes[keep])
        local = to_local_graph(features, step.step_index, instance_ids=step.instance_ids[keep])
        update = phase_map.add_frame(local, step.pose, step.action, step.action_success, step.step_index)
        result.instance_ids.append(step.instance_ids[keep])
        result.assignments.append(update.assignment)
        result.revisions.append(update.revision)
        if progress is not None:
            progress(k + 1, len(recorded.steps))
    return result


def run_episode(
    walkthrough: RecordedPhase,
    unshuffle: RecordedPhase,
    encoder: FrameEncoder,
    detection: DetectionConfig = DetectionConfig(),
    mapping: MapConfig | None = None,
    change: ChangeConfig = ChangeConfig(),
    progress: Callable[[str, int, int], None] | None = None,
) -> EpisodeResult:
    """Both phases, then change detection on the two scene graphs and a plan on the fused state graph."""
    if walkthrough.phase != Phase.WALKTHROUGH or unshuffle.phase != Phase.UNSHUFFLE:
        raise ValueError(
            "expected a walkthrough and an unshuffle bag, got "
            f"{walkthrough.phase.name} and {unshuffle.phase.name}"
        )

    def phase_progress(name: str) -> Callable[[int, int], None] | None:
        return None if progress is None else (lambda done, total: progress(name, done, total))

    w = run_phase(walkthrough, encoder, detection, mapping, phase_progress("walkthrough"))
    u = run_phase(unshuffle, encoder, detection, mapping, phase_progress("unshuffle"))
    report = detect_changes(
        w.phase_map.scene_graph,
        u.phase_map.scene_graph,
        change.object_match_threshold,
        change.moved_threshold,
    )
    fused = fuse_state_graphs(w.phase_map.state_graph, u.phase_map.state_graph)
    plan = plan_rearrangement(fused, [(m.walkthrough_node, m.unshuffle_node) for m in report.moved])
    return EpisodeResult(w, u, fused, report, plan)


def node_instances(result: PhaseResult) -> dict[int, int]:
    """Ground-truth instance of each global node: the majority id of the boxes assigned to it."""
    votes: dict[int, Counter[int]] = {}
    for ids, assignment in zip(result.instance_ids, result.assignments, strict=True):
        for inst, node in zip(ids.tolist(), assignment.tolist(), strict=True):
            votes.setdefault(int(node), Counter())[int(inst)] += 1
    return {node: counter.most_common(1)[0][0] for node, counter in votes.items()}


def ground_truth_summary(episode: EpisodeResult, moved_instances: list[int]) -> dict[str, Any]:
    """How the run compares with the bag's ground truth: nodes against instances seen, moved objects found."""
    summary: dict[str, Any] = {}
    instance_of = {}
    for name, result in (("walkthrough", episode.walkthrough), ("unshuffle", episode.unshuffle)):
        seen = set(int(i) for ids in result.instance_ids for i in ids.tolist())
        instance_of[name] = node_instances(result)
        summary[name] = {
            "nodes": result.phase_map.scene_graph.num_nodes,
            "instances_seen": len(seen),
            "instances_with_a_node": len(set(instance_of[name].values())),
            "frames": len(result.assignments),
        }
    moved_truth = set(int(i) for i in moved_instances)
    found = []
    for m in episode.changes.moved:
        w_inst = instance_of["walkthrough"].get(m.walkthrough_node)
        u_inst = instance_of["unshuffle"].get(m.unshuffle_node)
        found.append(
            {
                "walkthrough_node": m.walkthrough_node,
                "unshuffle_node": m.unshuffle_node,
                "walkthrough_instance": w_inst,
                "unshuffle_instance": u_inst,
                "correct": w_inst == u_inst and w_inst in moved_truth,
            }
        )
    found_instances = {f["walkthrough_instance"] for f in found if f["correct"]}
    summary["moved"] = {
        "ground_truth": sorted(moved_truth),
        "flagged": len(found),
        "true_positives": len(found_instances),
        "missed": sorted(moved_truth - found_instances),
        "pairs": found,
    }
    summary["matched_objects"] = len(episode.changes.matches)
    summary["plan"] = {
        "objects": len(episode.plan.objects),
        "reachable": len(episode.plan.objects) - len(episode.plan.unreachable),
        "actions": len(episode.plan.actions),
    }
    return summary
