"""The whole CSR pipeline in one process, on recorded phases: detection -> encoder -> graph builder -> change
detection -> planner. No ROS.

The ROS nodes do exactly this work, split over processes, with the same functions (`select_detections`,
`FrameEncoder.encode_frame`, `PhaseMap.add_frame`, `detect_changes`, `plan_rearrangement`). That makes this
module the reference for the parity test and the fast path for the evaluation suite, and it also scores a
run against the bag's ground truth (`ground_truth_summary`).
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

from csr_ros.bag.reader import RecordedPhase, RecordedStep
from csr_ros.config import load_node_params
from csr_ros.core.change_detection import ChangeConfig, ChangeReport, detect_changes
from csr_ros.core.detections import DetectionConfig, select_detections
from csr_ros.core.geometry import CameraView, Intrinsics, Lifted, ground_frame
from csr_ros.core.local_graph import LocalGraph, normalize_rows
from csr_ros.core.params import make_config
from csr_ros.core.phase_map import MapConfig, PhaseMap
from csr_ros.core.planner import RearrangementPlan, plan_rearrangement
from csr_ros.core.scene_graph import SceneGraph
from csr_ros.core.state_graph import StateGraph, fuse_state_graphs
from csr_ros.core.types import AgentPose, Phase
from csr_ros.model.colour_signature import DEFAULT_COLOUR_WEIGHT, DEFAULT_NODE_COLOUR_WEIGHT
from csr_ros.model.detector import greedy_assignment
from csr_ros.model.inference import FrameEncoder, to_local_graph

__all__ = [
    "ChangeConfig",
    "DetectionConfig",
    "EpisodeResult",
    "FrameDetector",
    "PhaseResult",
    "ground_truth_summary",
    "MapFrame",
    "build_phase_map",
    "load_pipeline_configs",
    "run_episode",
    "run_phase",
    "score_run",
]


class FrameDetector:
    """Boxes of a recorded step as the detector node would publish them, plus the ground-truth instance of
    each box (for scoring only: a learned box takes the instance of the true box it overlaps with IoU >= 0.5,
    else -1)."""

    def __init__(self, config: DetectionConfig) -> None:
        from csr_ros.model.detect import box_source

        self.config = config
        self.lift = config.lift_config()
        self.source = box_source(config.backend, config.checkpoint, config.score_threshold)

    def __call__(
        self, step: RecordedStep, intrinsics: Intrinsics | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        k = None if intrinsics is None else intrinsics.matrix()
        return self.detect(step.rgb, step.boxes, step.instance_ids, step.scores, step.depth, k)

    def detect(
        self,
        rgb: np.ndarray,
        gt_boxes: np.ndarray,
        gt_ids: np.ndarray,
        gt_scores: np.ndarray | None = None,
        depth: np.ndarray | None = None,
        k: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Boxes of one frame (image + its ground truth: a recorded step or a live simulator observation;
        the depth and K for the depth backend)."""
        c = self.config
        if self.source is None:  # gt
            scores = np.ones(len(gt_boxes), np.float32) if gt_scores is None else gt_scores
            keep = select_detections(gt_boxes, scores, c.min_area, c.max_detections)
            return gt_boxes[keep], gt_ids[keep]
        boxes, scores = self.source(rgb, depth, k)
        boxes = boxes[select_detections(boxes, scores, c.min_area, c.max_detections)]
        return boxes, greedy_assignment(boxes, gt_boxes, gt_ids)

    def ground(
        self,
        boxes: np.ndarray,
        depth: np.ndarray | None,
        camera_pose: np.ndarray | None,
        intrinsics: Intrinsics | None,
    ) -> tuple[Lifted | None, CameraView | None]:
        """The kept boxes' 3D grounding and the frame's view, as the detector node computes them; (None, None)
        without depth, pose or intrinsics, or with use_depth off."""
        if not self.config.use_depth or depth is None or camera_pose is None or intrinsics is None:
            return None, None
        return ground_frame(boxes, depth, intrinsics, camera_pose, self.lift)


def phase_intrinsics(recorded: RecordedPhase) -> Intrinsics | None:
    """The intrinsics of a recorded phase (its first CameraInfo and image size), or None without them."""
    if recorded.camera_matrix is None or not recorded.steps:
        return None
    h, w = recorded.steps[0].rgb.shape[:2]
    return Intrinsics.from_matrix(recorded.camera_matrix, w, h)


def moved_positions(report: ChangeReport) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray]]:
    """(unshuffle node -> where it is, walkthrough node -> where it belongs) of the moved objects with
    positions: the planner's 3D goals."""
    pickup = {
        m.unshuffle_node: m.unshuffle_position for m in report.moved if m.unshuffle_position is not None
    }
    place = {m.walkthrough_node: m.walkthrough_position for m in report.moved
             if m.walkthrough_position is not None}  # fmt: skip
    return pickup, place


def pickup_references(
    moved: Iterable[tuple[int, int]], walkthrough: SceneGraph | None
) -> dict[int, np.ndarray]:
    """unshuffle node -> the unit object feature of its walkthrough node, for each moved (walkthrough node,
    unshuffle node) pair: what the object looks like, which the executor's Pickup target must resemble
    (`add_views`). Pairs naming no walkthrough node are left out."""
    if walkthrough is None:
        return {}
    features = walkthrough.object_features
    out = {}
    for w, u in moved:
        if 0 <= w < len(features):
            try:
                out[int(u)] = normalize_rows(features[w][None], "walkthrough object feature")[0]
            except ValueError:
                pass  # NaN or zero: no reference, no check
    return out


def load_pipeline_configs(path: str | None = None) -> tuple[DetectionConfig, MapConfig, ChangeConfig]:
    """The three configs from a params file (default: the shipped config/csr.yaml), node by node."""

    def pick(cls: type, section: str) -> Any:
        return make_config(cls, load_node_params(section, path))

    return (
        pick(DetectionConfig, "detector"),
        pick(MapConfig, "graph_builder"),
        pick(ChangeConfig, "change_detector"),
    )


def load_colour_weight(path: str | None = None, name: str = "colour_weight") -> float:
    """The encoder node's colour_weight (or node_colour_weight) in a params file (default: config/csr.yaml),
    else its default: what an in-process FrameEncoder takes to give the node's object (node) features."""
    defaults = {"colour_weight": DEFAULT_COLOUR_WEIGHT, "node_colour_weight": DEFAULT_NODE_COLOUR_WEIGHT}
    if name not in defaults:
        raise ValueError(f"no encoder colour weight {name!r}; one of {sorted(defaults)}")
    value = load_node_params("encoder", path).get(name, defaults[name])
    if isinstance(value, bool) or not isinstance(value, int | float) or not 0 <= value < 1:
        raise ValueError(f"encoder {name} must be a number in [0, 1), got {value!r}")
    return float(value)


@dataclass(frozen=True)
class MapFrame:
    """One frame as the graph builder applies it: its local graph and the agent's step that led to it."""

    local: LocalGraph
    pose: AgentPose
    action: str | None
    action_success: bool
    step_index: int


@dataclass
class PhaseResult:
    """One phase run: its map, and per frame the kept boxes' ground-truth ids and global assignment."""

    phase_map: PhaseMap
    instance_ids: list[np.ndarray] = field(default_factory=list)
    assignments: list[np.ndarray] = field(default_factory=list)
    instances_seen: set[int] = field(default_factory=set)
    revisions: list[int] = field(default_factory=list)

    @cached_property
    def node_instance(self) -> dict[int, int]:
        """The majority ground-truth instance of each global node (read once the phase is built)."""
        return node_instances(self.instance_ids, self.assignments)

    @cached_property
    def instances_detected(self) -> set[int]:
        """The ground-truth instances some kept box covered (read once the phase is built)."""
        return {int(i) for ids in self.instance_ids for i in np.asarray(ids).tolist()}


def build_phase_map(
    phase: Phase,
    frames: Iterable[MapFrame],
    mapping: MapConfig,
    gt_matching: bool = False,
    timings: dict[str, list[float]] | None = None,
) -> PhaseResult:
    """The one in-process graph-building loop: every frame through `PhaseMap.add_frame`, as graph_builder
    applies them. gt_matching: the ground-truth matching ablation (a box joins the node its instance first
    got; boxes on no object are matched by M_CSR). timings["update_ms"] collects each update's time."""
    result = PhaseResult(PhaseMap.create(phase, mapping))
    node_of: dict[int, int] = {}
    for frame in frames:
        ids = np.asarray(frame.local.instance_ids, np.int64)
        forced = None
        if gt_matching:
            forced = np.full(len(ids), -1, np.int64)
            for k, inst in enumerate(ids.tolist()):
                if inst >= 0 and inst in node_of and node_of[inst] not in forced:
                    forced[k] = node_of[inst]
        t0 = time.perf_counter()
        update = result.phase_map.add_frame(
            frame.local, frame.pose, frame.action, frame.action_success, frame.step_index, assignment=forced
        )
        if timings is not None:
            timings.setdefault("update_ms", []).append((time.perf_counter() - t0) * 1e3)
        assignment = update.assignment if update is not None else np.zeros(0, np.int64)
        if gt_matching:
            for inst, node in zip(ids.tolist(), assignment.tolist(), strict=True):
                if inst >= 0:
                    node_of.setdefault(inst, node)
        result.instance_ids.append(ids)
        result.assignments.append(assignment)
        result.revisions.append(update.revision if update is not None else -1)
    return result


def run_phase(
    recorded: RecordedPhase,
    encoder: FrameEncoder,
    detection: DetectionConfig = DetectionConfig(),
    mapping: MapConfig | None = None,
    progress: Callable[[int, int], None] | None = None,
    detector: FrameDetector | None = None,
    timings: dict[str, list[float]] | None = None,
) -> PhaseResult:
    """Build one phase's scene and state graphs from its recorded frames: detect, ground, encode, then
    `build_phase_map`. timings: per-frame milliseconds of each stage (detect_ms, encode_ms, update_ms)."""
    detector = detector or FrameDetector(detection)
    intrinsics = phase_intrinsics(recorded)
    clock: dict[str, list[float]] = timings if timings is not None else {}

    def frames() -> Iterator[MapFrame]:
        for k, step in enumerate(recorded.steps):
            t0 = time.perf_counter()
            boxes, instance_ids = detector(step, intrinsics)
            lifted, view = detector.ground(boxes, step.depth, step.camera_pose, intrinsics)
            t1 = time.perf_counter()
            features = encoder.encode_frame(step.rgb, boxes)
            clock.setdefault("detect_ms", []).append((t1 - t0) * 1e3)
            clock.setdefault("encode_ms", []).append((time.perf_counter() - t1) * 1e3)
            local = to_local_graph(features, step.step_index, instance_ids, lifted, view)
            yield MapFrame(local, step.pose, step.action, step.action_success, step.step_index)
            if progress is not None:
                progress(k + 1, len(recorded.steps))

    result = build_phase_map(recorded.phase, frames(), mapping or MapConfig(), timings=clock)
    result.instances_seen = {int(i) for step in recorded.steps for i in step.instance_ids}
    return result


@dataclass
class EpisodeResult:
    walkthrough: PhaseResult
    unshuffle: PhaseResult
    fused_state_graph: StateGraph
    changes: ChangeReport
    plan: RearrangementPlan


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

    detector = FrameDetector(detection)
    w = run_phase(walkthrough, encoder, detection, mapping, phase_progress("walkthrough"), detector)
    u = run_phase(unshuffle, encoder, detection, mapping, phase_progress("unshuffle"), detector)
    report = detect_changes(
        w.phase_map.scene_graph,
        u.phase_map.scene_graph,
        change.object_match_threshold,
        change.moved_threshold,
        geometry=change.geometry(),
    )
    fused = fuse_state_graphs(w.phase_map.state_graph, u.phase_map.state_graph)
    pickup, place = moved_positions(report)
    moved = [(m.walkthrough_node, m.unshuffle_node) for m in report.moved]
    plan = plan_rearrangement(fused, moved, None, pickup, place)
    return EpisodeResult(w, u, fused, report, plan)


def node_instances(instance_ids: list[np.ndarray], assignments: list[np.ndarray]) -> dict[int, int]:
    """Ground-truth instance of each global node: the majority id of its labelled boxes (most votes, then the
    lower id), -1 when none of its boxes is labelled.

    A box labelled -1 covers no true box at IoU 0.5: a loose or partial box of an object as often as a false
    detection, so it votes for nothing, as tracking ARI leaves it out too (a node of 4 tight and 4 loose
    boxes of one cup is that cup's node)."""
    votes: dict[int, Counter[int]] = {}
    for ids, assignment in zip(instance_ids, assignments, strict=True):
        for inst, node in zip(np.asarray(ids).tolist(), np.asarray(assignment).tolist(), strict=True):
            counter = votes.setdefault(int(node), Counter())
            if inst >= 0:
                counter[int(inst)] += 1
    return {
        node: min(counter, key=lambda i: (-counter[i], i)) if counter else -1
        for node, counter in votes.items()
    }


def score_run(
    frames: dict[str, tuple[list[np.ndarray], list[np.ndarray]]],
    moved_pairs: list[tuple[int, int]],
    matched_objects: int,
    plan: RearrangementPlan | None,
    moved_instances: list[int],
    instances_seen: dict[str, set[int]] | None = None,
) -> dict[str, Any]:
    """A run against the bag's ground truth: nodes against instances seen, moved objects found, the plan.

    frames maps "walkthrough"/"unshuffle" to (per frame: the kept boxes' instance ids, -1 for a box on no
    object, and their global ids). instances_seen: the true instances in view per phase (default: those of
    the boxes).
    """
    summary: dict[str, Any] = {}
    instance_of: dict[str, dict[int, int]] = {}
    for name, (ids, assignments) in frames.items():
        seen = {int(i) for a in ids for i in np.asarray(a).tolist() if i >= 0}
        if instances_seen is not None:
            seen = set(instances_seen[name])
        instance_of[name] = {n: i for n, i in node_instances(ids, assignments).items() if i >= 0}
        nodes = {int(n) for a in assignments for n in np.asarray(a).tolist()}
        summary[name] = {
            "frames": len(assignments),
            "nodes": len(nodes),
            "instances_seen": len(seen),
            "instances_with_a_node": len(set(instance_of[name].values())),
        }
    truth = {int(i) for i in moved_instances}
    pairs = []
    for w, u in moved_pairs:
        wi = instance_of.get("walkthrough", {}).get(int(w))
        ui = instance_of.get("unshuffle", {}).get(int(u))
        pairs.append({
            "walkthrough_node": int(w), "unshuffle_node": int(u), "walkthrough_instance": wi,
            "unshuffle_instance": ui, "correct": wi is not None and wi == ui and wi in truth,
        })  # fmt: skip
    found = {p["walkthrough_instance"] for p in pairs if p["correct"]}
    summary["moved"] = {
        "ground_truth": sorted(truth),
        "flagged": len(pairs),
        "true_positives": len(found),
        "missed": sorted(truth - found),
        "pairs": pairs,
    }
    summary["matched_objects"] = int(matched_objects)
    if plan is not None:
        summary["plan"] = {
            "objects": len(plan.objects),
            "reachable": len(plan.objects) - len(plan.unreachable),
            "actions": len(plan.actions),
        }
    return summary


def ground_truth_summary(episode: EpisodeResult, moved_instances: list[int]) -> dict[str, Any]:
    """`score_run` of an in-process episode."""
    frames = {
        "walkthrough": (episode.walkthrough.instance_ids, episode.walkthrough.assignments),
        "unshuffle": (episode.unshuffle.instance_ids, episode.unshuffle.assignments),
    }
    moved = [(m.walkthrough_node, m.unshuffle_node) for m in episode.changes.moved]
    seen = {"walkthrough": episode.walkthrough.instances_seen, "unshuffle": episode.unshuffle.instances_seen}
    return score_run(frames, moved, len(episode.changes.matches), episode.plan, moved_instances, seen)
