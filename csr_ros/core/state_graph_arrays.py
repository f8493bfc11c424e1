"""The state graph's array form (`StateGraph.to_arrays` / `StateGraph.from_arrays`) and its validation.

Arrays: poses (n, 5) float64 [x, y, yaw, horizon, crouching 0/1] (version 1, before Crouch / Stand: (n, 4),
all standing); state_phase_mask (n,) uint8, bit p set when the state
holds a visible set for phase p (possibly empty); per phase (name in lower case) visible_offsets_<phase>
(n + 1,) int64 and visible_ids_<phase> int64, sorted within each state (CSR layout); transitions (k, 3)
int64 [source, target, index into the metadata's "actions" list; without one, ACTIONS, or version 1's];
transition_inferred (k,) uint8. Transitions are in StateGraph.transitions() order. The metadata holds the
tolerances, start state, conflicts, counts and the action vocabulary (version 1's lacked Crouch and Stand).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from csr_ros.core.types import ACTIONS, NAVIGATION_ACTIONS, AgentPose, Phase

if TYPE_CHECKING:
    from csr_ros.core.state_graph import StateGraph

__all__ = ["ACTION_INDEX", "LoadedStates", "read_header", "read_states", "state_graph_to_arrays"]

_FORMAT = "csr_ros.state_graph"
_VERSION = 2
_READABLE_VERSIONS = (1, 2)
_POSE_COLUMNS = {1: 4, 2: 5}
# Version 1's vocabulary: the navigation actions before Crouch and Stand, then Pickup and Place.
_VERSION_1_ACTIONS = [a for a in ACTIONS if a not in ("Crouch", "Stand")]
ACTION_INDEX: dict[str, int] = {a: i for i, a in enumerate(ACTIONS)}


def state_graph_to_arrays(graph: StateGraph) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """(JSON-able metadata, numeric arrays) of a state graph, in the layout of the module docstring."""
    states = graph.states
    n = len(states)
    poses = np.empty((n, 5), dtype=np.float64)
    mask = np.zeros(n, dtype=np.uint8)
    for s in states:
        p = s.pose
        poses[s.id] = (p.x, p.y, p.yaw_deg, p.horizon_deg, float(p.crouching))
        for phase in s.visible:
            mask[s.id] |= 1 << int(phase)
    arrays: dict[str, np.ndarray] = {"poses": poses, "state_phase_mask": mask}
    for phase in Phase:
        offsets = np.zeros(n + 1, dtype=np.int64)
        chunks: list[list[int]] = []
        for s in states:
            ids = sorted(s.visible.get(phase, ()))
            chunks.append(ids)
            offsets[s.id + 1] = offsets[s.id] + len(ids)
        flat = [i for c in chunks for i in c]
        arrays[f"visible_offsets_{phase.name.lower()}"] = offsets
        arrays[f"visible_ids_{phase.name.lower()}"] = np.asarray(flat, dtype=np.int64).reshape(-1)
    trs = graph.transitions()
    tr_arr = np.asarray([(t.source, t.target, ACTION_INDEX[t.action]) for t in trs], dtype=np.int64).reshape(
        -1, 3
    )
    arrays["transitions"] = tr_arr
    arrays["transition_inferred"] = np.asarray([t.inferred for t in trs], dtype=np.uint8).reshape(-1)
    meta: dict[str, Any] = {
        "format": _FORMAT,
        "version": _VERSION,
        "position_tolerance_m": graph.position_tolerance_m,
        "rotation_tolerance_deg": graph.rotation_tolerance_deg,
        "start_state": graph.start_state,
        "conflicts": graph.conflicts,
        "num_states": n,
        "num_transitions": len(trs),
        "phases": [p.name for p in Phase],
        "actions": list(ACTIONS),
    }
    return meta, arrays


def read_header(meta: Mapping[str, Any]) -> None:
    """ValueError unless `meta` is state graph metadata of this format, version and action vocabulary."""
    if not isinstance(meta, Mapping):
        raise ValueError(f"state graph metadata must be a mapping, got {type(meta).__name__}")
    for key in (
        "position_tolerance_m",
        "rotation_tolerance_deg",
        "start_state",
        "conflicts",
        "num_states",
    ):
        if key not in meta:
            raise ValueError(f"state graph metadata is missing {key!r}")
    if meta.get("format", _FORMAT) != _FORMAT:
        raise ValueError(f"not a state graph: format is {meta.get('format')!r}, expected {_FORMAT!r}")
    version = meta.get("version", _VERSION)
    if type(version) is not int or version not in _READABLE_VERSIONS:
        raise ValueError(
            f"unsupported state graph version {meta.get('version')!r} (expected one of {_READABLE_VERSIONS})"
        )
    _vocabulary(meta)


def _vocabulary(meta: Mapping[str, Any]) -> list[str]:
    """The action names the transitions' indices refer to; ValueError for one this code does not know."""
    version = meta.get("version", _VERSION)
    default = list(ACTIONS) if version == _VERSION else _VERSION_1_ACTIONS
    names = meta.get("actions", default)
    if not isinstance(names, (list, tuple)) or list(names) not in (list(ACTIONS), _VERSION_1_ACTIONS):
        raise ValueError(f"state graph action vocabulary {names!r} differs from {list(ACTIONS)}")
    return list(names)


@dataclass
class LoadedStates:
    """A validated array form: the states' poses and visible sets in id order, the start state, the
    transitions (source, target, action, inferred) in array order and the conflict count."""

    poses: list[AgentPose]
    visible: list[dict[Phase, set[int]]]
    start_state: int | None
    transitions: list[tuple[int, int, str, bool]]
    conflicts: int


def read_states(meta: Mapping[str, Any], arrays: Mapping[str, np.ndarray]) -> LoadedStates:
    """Validate everything after the header (ValueError on any inconsistency)."""
    n = _meta_int(meta, "num_states")
    conflicts = _meta_int(meta, "conflicts")

    columns = _POSE_COLUMNS.get(meta.get("version", _VERSION), 5)
    poses = _get_array(arrays, "poses", "f")
    if poses.shape != (n, columns):
        raise ValueError(f"poses must have shape ({n}, {columns}), got {poses.shape}")
    if not np.all(np.isfinite(poses)):
        raise ValueError("poses contain NaN or infinite values")
    if columns == 5 and not np.all((poses[:, 4] == 0.0) | (poses[:, 4] == 1.0)):
        raise ValueError("poses' crouching column must hold only 0 or 1")
    mask = _get_array(arrays, "state_phase_mask", "iu")
    if mask.shape != (n,):
        raise ValueError(f"state_phase_mask must have shape ({n},), got {mask.shape}")
    if np.any(mask < 0) or np.any(mask >= (1 << len(Phase))):
        raise ValueError("state_phase_mask has bits for unknown phases")

    visible: list[dict[Phase, set[int]]] = [{} for _ in range(n)]
    for i in range(n):
        for phase in Phase:
            if int(mask[i]) >> int(phase) & 1:
                visible[i][phase] = set()
    for phase in Phase:
        name = phase.name.lower()
        offsets = _get_array(arrays, f"visible_offsets_{name}", "iu")
        ids = _get_array(arrays, f"visible_ids_{name}", "iu")
        if offsets.shape != (n + 1,):
            raise ValueError(f"visible_offsets_{name} must have shape ({n + 1},), got {offsets.shape}")
        if ids.ndim != 1:
            raise ValueError(f"visible_ids_{name} must be 1-D, got shape {ids.shape}")
        if offsets[0] != 0 or offsets[-1] != ids.shape[0] or np.any(np.diff(offsets) < 0):
            raise ValueError(
                f"visible_offsets_{name} must start at 0, not decrease, end at len(visible_ids_{name})"
            )
        if np.any(ids < 0):
            raise ValueError(f"visible_ids_{name} holds negative node ids")
        for i in range(n):
            chunk = ids[offsets[i] : offsets[i + 1]]
            if chunk.size == 0:
                continue
            if np.any(np.diff(chunk) <= 0):
                raise ValueError(f"visible_ids_{name} of state {i} are not strictly increasing")
            if phase not in visible[i]:
                raise ValueError(f"state {i} has {name} visible ids but its phase mask lacks {name}")
            visible[i][phase] = {int(v) for v in chunk}

    agent_poses = []
    for i in range(n):
        x, y, yaw, hor = (float(v) for v in poses[i, :4])
        agent_poses.append(AgentPose(x, y, yaw, hor, columns == 5 and bool(poses[i, 4])))

    start = meta["start_state"]
    if n == 0:
        if start is not None:
            raise ValueError(f"start_state must be None for an empty graph, got {start!r}")
    else:
        start = _meta_int(meta, "start_state")
        if not 0 <= start < n:
            raise ValueError(f"start_state {start} out of range (graph has {n} states)")

    trs = _get_array(arrays, "transitions", "iu")
    inferred = _get_array(arrays, "transition_inferred", "iub")
    if trs.ndim != 2 or trs.shape[1] != 3:
        raise ValueError(f"transitions must have shape (k, 3), got {trs.shape}")
    k = trs.shape[0]
    if inferred.shape != (k,):
        raise ValueError(f"transition_inferred must have shape ({k},), got {inferred.shape}")
    if "num_transitions" in meta and _meta_int(meta, "num_transitions") != k:
        raise ValueError(f"metadata says {meta['num_transitions']} transitions, arrays hold {k}")
    if np.any((inferred != 0) & (inferred != 1)):
        raise ValueError("transition_inferred must hold only 0 or 1")
    vocabulary = _vocabulary(meta)
    transitions: list[tuple[int, int, str, bool]] = []
    taken: set[tuple[int, str]] = set()
    for row, flag in zip(trs.tolist(), inferred.tolist(), strict=True):
        src, dst, a = row
        if not (0 <= src < n and 0 <= dst < n):
            raise ValueError(f"transition {row} references a state outside 0..{n - 1}")
        if src == dst:
            raise ValueError(f"transition {row} is a self-loop")
        if not 0 <= a < len(vocabulary) or vocabulary[a] not in NAVIGATION_ACTIONS:
            raise ValueError(f"transition {row} has action index {a}, not a navigation action of ACTIONS")
        action = vocabulary[a]
        if (src, action) in taken:
            raise ValueError(f"duplicate transition from state {src} with action {action}")
        taken.add((src, action))
        transitions.append((src, dst, action, bool(flag)))
    return LoadedStates(agent_poses, visible, start, transitions, conflicts)


def _meta_int(meta: Mapping[str, Any], key: str) -> int:
    v = meta[key]
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
        raise ValueError(f"metadata {key!r} must be a non-negative integer, got {v!r}")
    return int(v)


def _get_array(arrays: Mapping[str, np.ndarray], key: str, kinds: str) -> np.ndarray:
    if key not in arrays:
        raise ValueError(f"state graph arrays are missing {key!r}")
    arr = np.asarray(arrays[key])
    if arr.dtype.kind not in kinds:
        raise ValueError(f"array {key!r} has dtype {arr.dtype}, expected kind in {kinds!r}")
    return arr
