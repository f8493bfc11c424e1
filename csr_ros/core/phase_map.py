"""One trajectory's map: the global CSR (scene graph) and the embodied state graph, fed frame by frame.

This is the graph builder's algorithm without ROS: each frame's local graph goes through M_CSR
(`SceneGraph.update`), and the agent pose plus the global ids seen in the frame go into the state graph.
The graph_builder node and the in-process pipeline both use it, so they cannot disagree.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from csr_ros.core.local_graph import LocalGraph
from csr_ros.core.matching import GeometricMatching
from csr_ros.core.persistence import GraphFileError, load_graphs, save_graphs
from csr_ros.core.scene_graph import SceneGraph, UpdateResult
from csr_ros.core.state_graph import StateGraph
from csr_ros.core.types import AgentPose, Phase

__all__ = ["MapConfig", "PhaseMap", "load_phase_map", "save_phase_map", "select_detections"]


_GEOMETRY = GeometricMatching()  # MapConfig's flat geometry fields default to the core's


@dataclass(frozen=True)
class MapConfig:
    """Graph-building options (the graph_builder section of config/csr.yaml).

    use_geometry: M_CSR's 3D gate and weight for nodes with positions (`GeometricMatching`, built from the
    geometric_* / distance_weight / gate_* fields); frames without depth are matched by appearance alone
    either way.
    """

    match_threshold: float = 0.5
    averaging: str = "ema"
    position_tolerance_m: float = 0.1
    rotation_tolerance_deg: float = 10.0
    use_geometry: bool = True
    geometric_match_threshold: float = _GEOMETRY.match_threshold
    distance_weight: float = _GEOMETRY.distance_weight
    gate_m: float = _GEOMETRY.gate_m
    gate_extent_factor: float = _GEOMETRY.gate_extent_factor

    def geometry(self) -> GeometricMatching | None:
        """The scene graph's geometric matching, or None when use_geometry is off."""
        if not self.use_geometry:
            return None
        return GeometricMatching(
            self.geometric_match_threshold, self.distance_weight, self.gate_m, self.gate_extent_factor
        )


@dataclass
class PhaseMap:
    """Scene graph + state graph of one (episode, phase).

    The scene graph is made by the first local graph (it fixes the feature sizes); a frame whose local graph
    never came (dropped upstream) still moves the agent in the state graph, so the plan stays executable.
    `last_step` is the step index of the latest frame applied (-1: none).
    """

    phase: Phase
    config: MapConfig
    state_graph: StateGraph
    scene_graph: SceneGraph | None = None
    last_state: int | None = None
    last_step: int = -1
    frames: int = 0
    frames_without_features: int = 0

    @classmethod
    def create(cls, phase: Phase | int, config: MapConfig = MapConfig()) -> PhaseMap:
        return cls(
            Phase(int(phase)), config, StateGraph(config.position_tolerance_m, config.rotation_tolerance_deg)
        )

    def add_frame(
        self,
        local: LocalGraph | None,
        pose: AgentPose,
        action: str | None = None,
        action_success: bool = True,
        step: int | None = None,
        assignment: np.ndarray | None = None,
    ) -> UpdateResult | None:
        """Apply one frame: the M_CSR update (when there is a local graph), then the state graph observation
        with the action that led here. Nothing changes when the update raises (bad features). assignment: an
        oracle's matching (see `SceneGraph.update`); the first frame's must be all -1."""
        result = None
        if local is not None:
            if local.view is not None and self.scene_graph is not None:
                self.scene_graph.check_view(local.view)  # before the update, so a bad view changes nothing
            if self.scene_graph is None:
                c = self.config
                graph = SceneGraph(
                    local.feature_dim, local.object_feature_dim, c.match_threshold, c.averaging, c.geometry()
                )
                result = graph.update(local, assignment)
                self.scene_graph = graph
            else:
                result = self.scene_graph.update(local, assignment)
            if local.view is not None:
                self.scene_graph.add_view(local.view)
        previous = self.last_state
        self.last_state = self.state_graph.add_observation(
            pose,
            result.assignment.tolist() if result is not None else [],
            self.phase,
            action=action if previous is not None else None,
            action_success=action_success,
            previous_state=previous,
        )
        self.frames += 1
        self.frames_without_features += local is None
        self.last_step = int(
            step if step is not None else (local.step if local is not None else self.last_step + 1)
        )
        return result


def select_detections(
    boxes: np.ndarray, scores: np.ndarray, min_area: float, max_detections: int
) -> np.ndarray:
    """Indices of the boxes to keep: area >= min_area pixels, then the max_detections best by score (stable,
    so equal scores keep their order); max_detections <= 0 keeps all. Returned in ascending order."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    if scores.shape[0] != boxes.shape[0]:
        raise ValueError(f"{boxes.shape[0]} boxes but {scores.shape[0]} scores")
    area = np.clip(boxes[:, 2] - boxes[:, 0], 0, None) * np.clip(boxes[:, 3] - boxes[:, 1], 0, None)
    keep = np.flatnonzero(area >= float(min_area))
    if max_detections > 0 and keep.size > max_detections:
        order = np.argsort(-scores[keep], kind="stable")[:max_detections]
        keep = np.sort(keep[order])
    return keep


def save_phase_map(path: str | Path, phase_map: PhaseMap, info: dict[str, Any] | None = None) -> Path:
    """Write a phase map (both graphs and where the trajectory stands) atomically; see persistence."""
    header = dict(info or {})
    header.update(
        phase=int(phase_map.phase),
        last_state=phase_map.last_state,
        last_step=phase_map.last_step,
        frames=phase_map.frames,
        frames_without_features=phase_map.frames_without_features,
        map_config=asdict(phase_map.config),
    )
    return save_graphs(path, phase_map.scene_graph, phase_map.state_graph, header)


def load_phase_map(path: str | Path) -> tuple[PhaseMap, dict[str, Any]]:
    """(phase map, info) from `save_phase_map` (or any graph file with a state graph).

    FileNotFoundError / GraphFileError as for load_graphs; GraphFileError when the file has no state graph.
    """
    content = load_graphs(path)
    info = content.info
    if content.state_graph is None:
        raise GraphFileError(f"{path} holds no state graph: not a saved trajectory")
    try:
        config = MapConfig(**info.get("map_config", {}))
        config.geometry()  # validates the geometric fields
        phase = Phase(int(info.get("phase", Phase.WALKTHROUGH)))
    except (TypeError, ValueError) as exc:
        raise GraphFileError(f"{path}: invalid trajectory info: {exc}") from exc
    last_state = info.get("last_state")
    phase_map = PhaseMap(
        phase,
        config,
        content.state_graph,
        content.scene_graph,
        last_state=int(last_state) if last_state is not None else None,
        last_step=int(info.get("last_step", -1)),
        frames=int(info.get("frames", 0)),
        frames_without_features=int(info.get("frames_without_features", 0)),
    )
    return phase_map, info
