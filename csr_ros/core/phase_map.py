"""One trajectory's map: the global CSR (scene graph) and the embodied state graph, fed frame by frame.

This is the graph builder's algorithm without ROS: each frame's local graph goes through M_CSR
(`SceneGraph.update`), and the agent pose plus the global ids seen in the frame go into the state graph.
The graph_builder node and the in-process pipeline both use it, so they cannot disagree.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from csr_ros.core.local_graph import LocalGraph
from csr_ros.core.matching import MATCH_THRESHOLD, GeometricMatching
from csr_ros.core.merging import DEFAULT_AVERAGING
from csr_ros.core.params import param
from csr_ros.core.persistence import DEFAULT_MAX_BYTES, GraphFileError, load_graphs, save_graphs
from csr_ros.core.scene_graph import SceneGraph, UpdateResult
from csr_ros.core.state_graph import DEFAULT_POSITION_TOLERANCE_M, DEFAULT_ROTATION_TOLERANCE_DEG, StateGraph
from csr_ros.core.types import AgentPose, Phase

__all__ = ["MapConfig", "PhaseMap", "load_phase_map", "save_phase_map"]


_GEOMETRY = GeometricMatching()  # MapConfig's flat geometry fields default to the core's
# MapConfig's name of each GeometricMatching field (the same name but for the threshold, which M_CSR has too).
GEOMETRY_FIELDS = {f.name: "geometric_match_threshold" if f.name == "match_threshold" else f.name
                   for f in fields(GeometricMatching)}  # fmt: skip


@dataclass(frozen=True)
class MapConfig:
    """Graph-building options: the graph_builder's algorithm parameters (docs/nodes.md, graph_builder).

    match_threshold is calibrated for the shipped encoders with calibrate_thresholds (docs/encoders.md,
    thresholds): recalibrate it with every new encoder, on enough episodes. The geometric fields are those of
    `GeometricMatching` (`GEOMETRY_FIELDS`), calibrated on val episodes with calibrate_geometry
    (docs/results.md); frames without depth are matched by appearance alone either way.
    """

    match_threshold: float = param(
        MATCH_THRESHOLD,
        "M_CSR: a local node matches a global node when their cosine is strictly above this (the paper's "
        "0.5; 0.65 is calibrated for the shipped encoder)",
    )
    averaging: str = param(
        DEFAULT_AVERAGING,
        "how matched features merge: 'ema' (normalise((old + new) / 2), the official code), 'mean' (the "
        "count-weighted mean) or 'first' (never updated: the No-Update baseline)",
    )
    position_tolerance_m: float = param(DEFAULT_POSITION_TOLERANCE_M, "poses within this are one state (m)")
    rotation_tolerance_deg: float = param(
        DEFAULT_ROTATION_TOLERANCE_DEG, "... and with yaw and horizon each within this (deg)"
    )
    use_geometry: bool = param(
        True,
        "M_CSR gates and weights by 3D distance where both nodes have positions (false: appearance only)",
    )
    geometric_match_threshold: float = param(
        _GEOMETRY.match_threshold,
        "with positions, a pair matches when cosine - distance_weight * distance is strictly above this",
    )
    distance_weight: float = param(_GEOMETRY.distance_weight, "score lost per metre of distance")
    gate_m: float = param(
        _GEOMETRY.gate_m, "pairs farther apart than max(gate_m, gate_extent_factor * extent) never match (m)"
    )
    gate_extent_factor: float = param(
        _GEOMETRY.gate_extent_factor, "the gate grows with the smaller object's extent"
    )
    wide_gate_extent_factor: float = param(
        _GEOMETRY.wide_gate_extent_factor,
        "beyond the gate, a pair within this times the LARGER extent still matches when its cosine is above "
        "wide_match_threshold (partial views of a large object; 0: off)",
    )
    wide_match_threshold: float = param(
        _GEOMETRY.wide_match_threshold, "the cosine a pair in the wide gate must strictly exceed"
    )
    wide_min_extent_m: float = param(
        _GEOMETRY.wide_min_extent_m,
        "the wide gate applies to pairs whose larger extent is at least this (large objects only) (m)",
    )
    wide_min_smaller_extent_m: float = param(
        _GEOMETRY.wide_min_smaller_extent_m,
        "... and whose smaller extent is at least this: a partial view of a large object, not a small object "
        "on it (m)",
    )

    def __post_init__(self) -> None:
        # What the graphs would refuse at the first frame, refused now.
        SceneGraph(1, 1, self.match_threshold, self.averaging, self.geometry())
        StateGraph(self.position_tolerance_m, self.rotation_tolerance_deg)

    def geometry(self) -> GeometricMatching | None:
        """The scene graph's geometric matching, or None when use_geometry is off."""
        if not self.use_geometry:
            return None
        return GeometricMatching(**{name: getattr(self, flat) for name, flat in GEOMETRY_FIELDS.items()})


@dataclass
class PhaseMap:
    """Scene graph + state graph of one (episode, phase).

    The scene graph is made by the first local graph (it fixes the feature sizes); a frame whose local graph
    never came (dropped upstream) still moves the agent in the state graph, so the plan stays executable.
    `last_step` is the step index of the latest frame applied (-1: none). The gaps: `steps_without_features`
    (applied with no local graph) and `steps_never_seen` (skipped over: a later step came first), each as
    inclusive [first, last] ranges.
    """

    phase: Phase
    config: MapConfig
    state_graph: StateGraph
    scene_graph: SceneGraph | None = None
    last_state: int | None = None
    last_step: int = -1
    frames: int = 0
    frames_without_features: int = 0
    steps_without_features: list[list[int]] = field(default_factory=list)
    steps_never_seen: list[list[int]] = field(default_factory=list)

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
        step = int(step if step is not None else (local.step if local is not None else self.last_step + 1))
        if step > self.last_step + 1:
            _add_range(self.steps_never_seen, self.last_step + 1, step - 1)
        if local is None:
            _add_range(self.steps_without_features, step, step)
        self.frames += 1
        self.frames_without_features += local is None
        self.last_step = step
        return result


def _add_range(ranges: list[list[int]], first: int, last: int) -> None:
    if ranges and ranges[-1][1] + 1 == first:
        ranges[-1][1] = last
    else:
        ranges.append([first, last])


def count_steps(ranges: list[list[int]]) -> int:
    """How many step indices inclusive [first, last] ranges hold."""
    return sum(b - a + 1 for a, b in ranges)


def save_phase_map(path: str | Path, phase_map: PhaseMap, info: dict[str, Any] | None = None) -> Path:
    """Write a phase map (both graphs and where the trajectory stands) atomically; see persistence."""
    return save_graphs(path, *phase_map_graphs(phase_map, info))


def phase_map_graphs(
    phase_map: PhaseMap, info: dict[str, Any] | None = None
) -> tuple[SceneGraph | None, StateGraph, dict[str, Any]]:
    """(scene graph, state graph, info) as a graph file stores a phase map."""
    header = dict(info or {})
    header.update(
        phase=int(phase_map.phase),
        last_state=phase_map.last_state,
        last_step=phase_map.last_step,
        frames=phase_map.frames,
        frames_without_features=phase_map.frames_without_features,
        steps_without_features=phase_map.steps_without_features,
        steps_never_seen=phase_map.steps_never_seen,
        map_config=asdict(phase_map.config),
    )
    return phase_map.scene_graph, phase_map.state_graph, header


def load_phase_map(path: str | Path, max_bytes: int = DEFAULT_MAX_BYTES) -> tuple[PhaseMap, dict[str, Any]]:
    """(phase map, info) from `save_phase_map` (or any graph file with a state graph).

    FileNotFoundError / GraphFileError as for load_graphs; GraphFileError when the file has no state graph or
    its trajectory info is out of range (a file valid when saved may be hostile: it is checked as a message
    is).
    """
    content = load_graphs(path, max_bytes)
    info = content.info
    if content.state_graph is None:
        raise GraphFileError(f"{path} holds no state graph: not a saved trajectory")
    try:
        config = MapConfig(**info.get("map_config", {}))
        phase = Phase(_int(info, "phase", 0, 1, int(Phase.WALKTHROUGH)))
        last_step = _int(info, "last_step", -1, MAX_STEP, -1)
        last_state = info.get("last_state")
        if last_state is not None:
            last_state = _int(info, "last_state", 0, max(content.state_graph.num_states - 1, 0), 0)
        _int(info, "stamp_ns", 0, MAX_STAMP_NS, 0)
        if not isinstance(info.get("episode_id", ""), str):
            raise ValueError("episode_id is not a string")
        phase_map = PhaseMap(
            phase, config, content.state_graph, content.scene_graph, last_state=last_state,
            last_step=last_step,
            frames=_int(info, "frames", 0, MAX_STEP + 1, 0),
            frames_without_features=_int(info, "frames_without_features", 0, MAX_STEP + 1, 0),
            steps_without_features=_ranges(info, "steps_without_features", last_step),
            steps_never_seen=_ranges(info, "steps_never_seen", last_step),
        )  # fmt: skip
    except (TypeError, ValueError) as exc:
        raise GraphFileError(f"{path}: invalid trajectory info: {exc}") from exc
    return phase_map, info


MAX_STEP = 2**32 - 1  # AgentStep.step_index is a uint32
MAX_STAMP_NS = 2**31 * 1_000_000_000 - 1  # builtin_interfaces/Time: int32 seconds, >= 0 here


def _int(info: dict[str, Any], name: str, low: int, high: int, default: int) -> int:
    value = info.get(name, default)
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise ValueError(f"{name} must be an integer in [{low}, {high}], got {value!r}")
    return value


def _ranges(info: dict[str, Any], name: str, last_step: int) -> list[list[int]]:
    ranges = info.get(name, [])
    ok = isinstance(ranges, list) and all(
        isinstance(r, list) and len(r) == 2 and all(isinstance(v, int) and not isinstance(v, bool) for v in r)
        and 0 <= r[0] <= r[1] <= last_step for r in ranges
    )  # fmt: skip
    if not ok:
        raise ValueError(f"{name} must be [first, last] step ranges up to {last_step}")
    return [list(r) for r in ranges]
