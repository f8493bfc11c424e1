"""Embodied state graph of CSR: one state per agent pose, the scene-graph nodes seen there, the actions.

The paper (Sec. 3.3) keeps, next to the scene graph, a graph whose vertices are the poses the agent observed
from (poses equal within 0.1 m and 10 deg are one state) and whose edges are the navigation actions that took
the agent from one pose to another. The walkthrough and unshuffle graphs are fused at their shared start
state, and breadth-first search over the fused graph plans rearrangement (see planner.py).

The array form used for persistence (`to_arrays` / `from_arrays`) is described and validated in
state_graph_arrays.py. Pure Python / numpy: no ROS and no torch import here.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from csr_ros.core.state_graph_arrays import ACTION_INDEX, read_header, read_states, state_graph_to_arrays
from csr_ros.core.types import (
    ACTIONS,
    GRID_STEP_M,
    HORIZONS_DEG,
    INVERSE_ACTIONS,
    NAVIGATION_ACTIONS,
    STANCES,
    YAWS_DEG,
    AgentPose,
    Phase,
    grid_action_pose,
)

__all__ = [
    "AgentState",
    "StateGraph",
    "Transition",
    "floor_state_graph",
    "fuse_state_graphs",
    "poses_equal",
]

DEFAULT_POSITION_TOLERANCE_M = 0.1
DEFAULT_ROTATION_TOLERANCE_DEG = 10.0

# Tolerances are inclusive; this slack keeps them inclusive under float representation error
# (0.4 - 0.3 evaluates to 0.10000000000000003, which must still count as "0.1 m apart").
_SLACK = 1e-9

_NAV_INDEX: dict[str, int] = {a: i for i, a in enumerate(NAVIGATION_ACTIONS)}


def _yaw_difference_deg(a: float, b: float) -> float:
    """Absolute heading difference wrapped to [0, 180] (359 vs 1 -> 2)."""
    d = (a - b) % 360.0
    return min(d, 360.0 - d)


def _check_tolerance(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value) or value <= 0.0:
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")
    return value


def poses_equal(
    a: AgentPose,
    b: AgentPose,
    position_tolerance_m: float = DEFAULT_POSITION_TOLERANCE_M,
    rotation_tolerance_deg: float = DEFAULT_ROTATION_TOLERANCE_DEG,
) -> bool:
    """True when a and b are the same state: the same stance, (x, y) within the position tolerance and yaw
    and horizon each within the rotation tolerance (inclusive).

    Yaw is compared modulo 360; horizon (pitch) is not wrapped. Each angle is checked against its own bound:
    the official CSR code folded horizon into the rotation check incorrectly, which merged poses that only
    differ in camera pitch.
    """
    if a.crouching != b.crouching:
        return False
    if math.hypot(a.x - b.x, a.y - b.y) > position_tolerance_m + _SLACK:
        return False
    if _yaw_difference_deg(a.yaw_deg, b.yaw_deg) > rotation_tolerance_deg + _SLACK:
        return False
    return abs(a.horizon_deg - b.horizon_deg) <= rotation_tolerance_deg + _SLACK


@dataclass(frozen=True)
class Transition:
    """A directed edge source --action--> target; inferred=True when it was derived from the inverse action
    rather than executed."""

    source: int
    target: int
    action: str
    inferred: bool


@dataclass
class AgentState:
    """One vertex of the state graph.

    pose is the first pose observed for this state (never averaged, so the graph is reproducible);
    visible maps a phase to the ids of scene-graph nodes seen from here in that phase. Node ids of different
    phases live in different id spaces (one scene graph per trajectory) and are never mixed.
    """

    id: int
    pose: AgentPose
    visible: dict[Phase, set[int]] = field(default_factory=dict)


def _as_phase(phase: Phase | int) -> Phase:
    try:
        return Phase(phase)
    except ValueError:
        raise ValueError(f"unknown phase {phase!r}; expected one of {[p.name for p in Phase]}") from None


def _as_node_ids(ids: Iterable[int]) -> set[int]:
    out: set[int] = set()
    for v in ids:
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            raise ValueError(f"node ids must be integers, got {v!r}")
        if v < 0:
            raise ValueError(f"node ids must be >= 0, got {v}")
        out.add(int(v))
    return out


class StateGraph:
    """Embodied state graph: states keyed by pose, visible node ids per phase, labelled transitions.

    Transitions come in two kinds. Observed ones were executed successfully. Inferred ones are the inverse of
    an observed move (MoveAhead undone by MoveBack, ...), which holds exactly on a grid world and lets BFS
    plan back along a one-way trajectory. An observed transition always replaces an inferred one for the same
    (source, action); an inferred one never overwrites anything.

    If the same action from the same state was observed to lead to two different states, the first one is
    kept and ``conflicts`` is incremented: the grid world is deterministic, so a conflict can only come from
    pose noise putting the agent near a tolerance boundary, and keeping the first keeps plans stable.
    """

    def __init__(
        self,
        position_tolerance_m: float = DEFAULT_POSITION_TOLERANCE_M,
        rotation_tolerance_deg: float = DEFAULT_ROTATION_TOLERANCE_DEG,
    ) -> None:
        self._pos_tol = _check_tolerance("position_tolerance_m", position_tolerance_m)
        self._rot_tol = _check_tolerance("rotation_tolerance_deg", rotation_tolerance_deg)
        self._states: list[AgentState] = []
        # _out[s][action] is the transition leaving s with that action.
        self._out: list[dict[str, Transition]] = []
        self._start_state: int | None = None
        self._conflicts = 0
        # Spatial hash over (x, y). A cell twice the tolerance wide means any pose within tolerance lies in
        # the same or a neighbouring cell, even after float rounding in the division.
        self._cell = 2.0 * self._pos_tol
        self._cells: dict[tuple[int, int], list[int]] = {}

    # ----------------------------------------------------------------- properties
    @property
    def position_tolerance_m(self) -> float:
        """Position tolerance of pose equality (m)."""
        return self._pos_tol

    @property
    def rotation_tolerance_deg(self) -> float:
        """Yaw and horizon tolerance of pose equality (deg), each applied separately."""
        return self._rot_tol

    @property
    def num_states(self) -> int:
        """Number of states."""
        return len(self._states)

    @property
    def num_transitions(self) -> int:
        """Number of transitions (observed and inferred)."""
        return sum(len(o) for o in self._out)

    @property
    def states(self) -> tuple[AgentState, ...]:
        """All states, indexed by id. These are the live objects: read them, do not mutate them."""
        return tuple(self._states)

    @property
    def start_state(self) -> int | None:
        """The first state ever added (None for an empty graph)."""
        return self._start_state

    @property
    def conflicts(self) -> int:
        """How many observed transitions disagreed with an earlier observed one (the earlier one was kept)."""
        return self._conflicts

    def __repr__(self) -> str:
        return (
            f"StateGraph(states={self.num_states}, transitions={self.num_transitions}, "
            f"conflicts={self._conflicts})"
        )

    # ----------------------------------------------------------------- lookup
    def _check_state(self, state_id: int, what: str = "state") -> int:
        if isinstance(state_id, bool) or not isinstance(state_id, (int, np.integer)):
            raise ValueError(f"{what} id must be an integer, got {state_id!r}")
        if not 0 <= state_id < len(self._states):
            raise ValueError(f"{what} id {state_id} out of range (graph has {len(self._states)} states)")
        return int(state_id)

    def state(self, state_id: int) -> AgentState:
        """The state with this id (ValueError when out of range)."""
        return self._states[self._check_state(state_id)]

    def _cell_of(self, pose: AgentPose) -> tuple[int, int]:
        return (math.floor(pose.x / self._cell), math.floor(pose.y / self._cell))

    def find_state(self, pose: AgentPose) -> int | None:
        """The state equal to pose, or None. Among several equal states the nearest wins: smallest sum of
        position, yaw and horizon differences each divided by its tolerance, then the lowest id."""
        cx, cy = self._cell_of(pose)
        best: tuple[float, int] | None = None
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                for sid in self._cells.get((cx + dx, cy + dy), ()):
                    other = self._states[sid].pose
                    if not poses_equal(pose, other, self._pos_tol, self._rot_tol):
                        continue
                    score = (
                        math.hypot(pose.x - other.x, pose.y - other.y) / self._pos_tol
                        + _yaw_difference_deg(pose.yaw_deg, other.yaw_deg) / self._rot_tol
                        + abs(pose.horizon_deg - other.horizon_deg) / self._rot_tol
                    )
                    if best is None or (score, sid) < best:
                        best = (score, sid)
        return None if best is None else best[1]

    def _new_state(self, pose: AgentPose) -> int:
        sid = len(self._states)
        self._states.append(AgentState(id=sid, pose=pose, visible={}))
        self._out.append({})
        self._cells.setdefault(self._cell_of(pose), []).append(sid)
        if self._start_state is None:
            self._start_state = sid
        return sid

    def _find_or_add(self, pose: AgentPose) -> int:
        sid = self.find_state(pose)
        return self._new_state(pose) if sid is None else sid

    def states_seeing(self, node_id: int, phase: Phase | int) -> list[int]:
        """Ids (ascending) of the states from which the given phase saw node_id."""
        phase = _as_phase(phase)
        (node_id,) = _as_node_ids([node_id])
        return [s.id for s in self._states if node_id in s.visible.get(phase, ())]

    # ----------------------------------------------------------------- transitions
    def _put_transition(self, source: int, action: str, target: int, inferred: bool) -> None:
        """Insert one transition under the precedence rules (observed > inferred, first observed kept)."""
        if source == target:
            return  # a self-loop carries no plan information
        out = self._out[source]
        existing = out.get(action)
        if existing is None:
            out[action] = Transition(source, target, action, inferred)
        elif inferred:
            return  # inferred never overwrites, not even another inferred one
        elif existing.inferred:
            out[action] = Transition(source, target, action, False)
        elif existing.target != target:
            self._conflicts += 1

    def transitions(self) -> list[Transition]:
        """All transitions, ordered by source id, then by the action's place in NAVIGATION_ACTIONS."""
        out: list[Transition] = []
        for by_action in self._out:
            out.extend(by_action[a] for a in NAVIGATION_ACTIONS if a in by_action)
        return out

    def successors(self, state_id: int) -> dict[str, int]:
        """action -> target state for the transitions leaving state_id, in NAVIGATION_ACTIONS order."""
        by_action = self._out[self._check_state(state_id)]
        return {a: by_action[a].target for a in NAVIGATION_ACTIONS if a in by_action}

    def transition(self, state_id: int, action: str) -> Transition | None:
        """The transition leaving state_id with action, or None."""
        return self._out[self._check_state(state_id)].get(action)

    # ----------------------------------------------------------------- building
    def add_observation(
        self,
        pose: AgentPose,
        visible_node_ids: Iterable[int],
        phase: Phase | int,
        action: str | None = None,
        action_success: bool = True,
        previous_state: int | None = None,
    ) -> int:
        """Register one observation and return its state id.

        The state equal to pose is reused (or created) and the visible ids are added to its set for phase.
        action is the one that led here from previous_state. A successful navigation action that changed the
        state adds the observed transition and, if none is there yet, the inferred inverse. Failed actions,
        Pickup and Place add no transition (the agent did not move). An action outside ACTIONS: ValueError.
        """
        phase = _as_phase(phase)
        if action is not None and action not in ACTION_INDEX:
            raise ValueError(f"unknown action {action!r}; expected one of {list(ACTIONS)}")
        ids = _as_node_ids(visible_node_ids)
        if previous_state is not None:
            previous_state = self._check_state(previous_state, "previous_state")
        if not isinstance(pose, AgentPose):
            raise ValueError(f"pose must be an AgentPose, got {type(pose).__name__}")

        sid = self._find_or_add(pose)
        self._states[sid].visible.setdefault(phase, set()).update(ids)

        if previous_state is not None and action in _NAV_INDEX and action_success and sid != previous_state:
            self._put_transition(previous_state, action, sid, inferred=False)
            inverse = INVERSE_ACTIONS.get(action)
            if inverse is not None:
                self._put_transition(sid, inverse, previous_state, inferred=True)
        return sid

    # ----------------------------------------------------------------- search
    def _bfs(
        self, start: int, goals: set[int] | None
    ) -> tuple[dict[int, tuple[int, str] | None], int | None]:
        """BFS from start; returns (parent links of the discovered states, first goal discovered).

        Actions are expanded in NAVIGATION_ACTIONS order so ties always break the same way. With goals given
        the search stops at the first goal; otherwise it explores everything reachable.
        """
        parent: dict[int, tuple[int, str] | None] = {start: None}
        if goals is not None and start in goals:
            return parent, start
        queue = deque([start])
        while queue:
            s = queue.popleft()
            by_action = self._out[s]
            for a in NAVIGATION_ACTIONS:
                tr = by_action.get(a)
                if tr is None or tr.target in parent:
                    continue
                parent[tr.target] = (s, a)
                if goals is not None and tr.target in goals:
                    return parent, tr.target
                queue.append(tr.target)
        return parent, None

    def _check_goals(self, goals: Iterable[int]) -> set[int]:
        return {self._check_state(g, "goal") for g in goals}

    def shortest_path_states(self, start: int, goals: Iterable[int]) -> tuple[list[str], list[int]] | None:
        """Shortest (actions, states) from start to the nearest goal, or None when no goal is reachable.

        states starts with start and ends with the goal reached (len(states) == len(actions) + 1); start being
        a goal gives ([], [start]). Observed and inferred transitions are both used.
        """
        start = self._check_state(start, "start")
        goal_set = self._check_goals(goals)
        if not goal_set:
            return None
        parent, found = self._bfs(start, goal_set)
        if found is None:
            return None
        actions: list[str] = []
        states = [found]
        link = parent[found]
        while link is not None:
            prev, a = link
            actions.append(a)
            states.append(prev)
            link = parent[prev]
        actions.reverse()
        states.reverse()
        return actions, states

    def shortest_path(self, start: int, goals: Iterable[int]) -> list[str] | None:
        """Shortest actions from start to any goal ([] when start is a goal, None when unreachable)."""
        result = self.shortest_path_states(start, goals)
        return None if result is None else result[0]

    def distances_from(self, start: int) -> dict[int, int]:
        """Number of actions from start to every reachable state, in BFS discovery order."""
        start = self._check_state(start, "start")
        parent, _ = self._bfs(start, None)
        dist: dict[int, int] = {}
        for s, link in parent.items():  # discovery order: a parent is always listed before its children
            dist[s] = 0 if link is None else dist[link[0]] + 1
        return dist

    # ----------------------------------------------------------------- persistence hooks
    def to_arrays(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """Plain (JSON-able metadata, numeric arrays) form of the graph; from_arrays inverts it exactly.

        The layout is described in state_graph_arrays.py.
        """
        return state_graph_to_arrays(self)

    @classmethod
    def from_arrays(cls, meta: Mapping[str, Any], arrays: Mapping[str, np.ndarray]) -> StateGraph:
        """Rebuild a graph from to_arrays output, validating everything (ValueError on any inconsistency)."""
        read_header(meta)
        graph = cls(meta["position_tolerance_m"], meta["rotation_tolerance_deg"])
        loaded = read_states(meta, arrays)
        for pose, visible in zip(loaded.poses, loaded.visible, strict=True):
            sid = graph._new_state(pose)
            graph._states[sid].visible = visible
        graph._start_state = loaded.start_state
        for src, dst, action, inferred in loaded.transitions:
            graph._out[src][action] = Transition(src, dst, action, inferred)
        graph._conflicts = loaded.conflicts
        return graph


def _check_single_phase(graph: StateGraph, phase: Phase, role: str) -> None:
    for s in graph.states:
        for p in s.visible:
            if p != phase:
                raise ValueError(
                    f"{role} state graph holds {p.name} observations (state {s.id}); fusion expects a "
                    f"single-phase {phase.name} graph (node ids of the two phases are different id spaces)"
                )


def fuse_state_graphs(
    walkthrough: StateGraph, unshuffle: StateGraph, require_shared_start: bool = True
) -> StateGraph:
    """Fuse the walkthrough and unshuffle state graphs at their shared start state.

    require_shared_start False: trajectories that begin at different poses of the one map frame (a real
    camera's sequence cut in two) are fused by pose all the same, and the fused start is the state of the
    unshuffle start (where the agent is when it plans); with equal start poses nothing changes.

    The result keeps every walkthrough state with its id, then merges each unshuffle state into the nearest
    equal-pose state or appends it. Visible sets stay per phase (walkthrough ids under WALKTHROUGH, unshuffle
    ids under UNSHUFFLE). Transitions of both graphs are kept, observed winning over inferred; conflicts add
    up. ValueError when a graph is empty, the tolerances differ, a graph holds the other phase, or the start
    poses are not equal (the trajectories must begin at the same pose in the room frame).
    """
    if walkthrough.start_state is None:
        raise ValueError("walkthrough state graph is empty: no start state to fuse at")
    if unshuffle.start_state is None:
        raise ValueError("unshuffle state graph is empty: no start state to fuse at")
    if (walkthrough.position_tolerance_m, walkthrough.rotation_tolerance_deg) != (
        unshuffle.position_tolerance_m,
        unshuffle.rotation_tolerance_deg,
    ):
        raise ValueError("walkthrough and unshuffle state graphs use different pose tolerances")
    _check_single_phase(walkthrough, Phase.WALKTHROUGH, "walkthrough")
    _check_single_phase(unshuffle, Phase.UNSHUFFLE, "unshuffle")
    w_start = walkthrough.state(walkthrough.start_state).pose
    u_start = unshuffle.state(unshuffle.start_state).pose
    tolerances = (walkthrough.position_tolerance_m, walkthrough.rotation_tolerance_deg)
    shared = poses_equal(w_start, u_start, *tolerances)
    if not shared and require_shared_start:
        raise ValueError(
            f"walkthrough and unshuffle start poses differ ({w_start} vs {u_start}); the state graphs can "
            "only be fused at a shared start state"
        )

    fused = StateGraph(walkthrough.position_tolerance_m, walkthrough.rotation_tolerance_deg)
    for s in walkthrough.states:
        sid = fused._new_state(s.pose)
        fused._states[sid].visible = {p: set(v) for p, v in s.visible.items()}
    fused._start_state = walkthrough.start_state
    for t in walkthrough.transitions():
        fused._put_transition(t.source, t.action, t.target, t.inferred)
    fused._conflicts = walkthrough.conflicts

    mapping: dict[int, int] = {}
    for s in unshuffle.states:
        # A shared start is pinned to the walkthrough start even if another walkthrough state is nearer.
        pinned = shared and s.id == unshuffle.start_state
        fid = walkthrough.start_state if pinned else fused._find_or_add(s.pose)
        mapping[s.id] = fid
        for p, ids in s.visible.items():
            fused._states[fid].visible.setdefault(p, set()).update(ids)
    # Merging can map two unshuffle states onto one fused state: the precedence rules of _put_transition
    # drop the resulting self-loops and count disagreeing observed transitions as conflicts.
    for t in unshuffle.transitions():
        fused._put_transition(mapping[t.source], t.action, mapping[t.target], t.inferred)
    fused._conflicts += unshuffle.conflicts
    if not shared:
        fused._start_state = mapping[unshuffle.start_state]
    return fused


GridKey = tuple[int, int, int, int, bool]  # grid i, grid j, yaw (deg), horizon (deg), crouching


def _grid_key(pose: AgentPose, position_tolerance_m: float) -> GridKey | None:
    """(i, j, yaw, horizon, crouching) of a pose on the grid world, or None when it is off the grid."""
    i, j = round(pose.x / GRID_STEP_M), round(pose.y / GRID_STEP_M)
    yaw, horizon = int(round(pose.yaw_deg)) % 360, int(round(pose.horizon_deg))
    on_grid = (
        math.hypot(pose.x - i * GRID_STEP_M, pose.y - j * GRID_STEP_M) <= position_tolerance_m
        and yaw in YAWS_DEG
        and horizon in HORIZONS_DEG
    )
    return (i, j, yaw, horizon, pose.crouching) if on_grid else None


FLOOR_MAX_STATES = 50_000  # 1,562 grid positions (32 poses each): about 98 m2 of floor at 0.25 m


def floor_state_graph(graph: StateGraph, max_states: int = FLOOR_MAX_STATES) -> StateGraph:
    """A copy of the graph completed over the floor the agent has stood on, for shortest paths.

    A trajectory's state graph only knows the actions it took, so BFS follows the trajectory: 104 actions to
    an object 20 steps away on a val room. Every grid position the agent stood on is free floor, and on the
    grid world a move fails only into occupied floor, so the copy gets every pose there (each yaw and
    horizon and stance; new states, with nothing seen, after the existing ones, whose ids stay) and the
    inferred transitions between them that grid_action_pose gives. Observed transitions stay as they were.
    States off the grid (a real camera's) get nothing. ValueError when the copy would hold more than
    max_states states (a hostile graph: each position becomes 32 states).
    """
    existing: dict[GridKey, int] = {}
    for s in graph.states:
        key = _grid_key(s.pose, graph.position_tolerance_m)
        if key is not None:
            existing.setdefault(key, s.id)
    cells = sorted({key[:2] for key in existing})
    total = graph.num_states - len(existing) + len(cells) * len(YAWS_DEG) * len(HORIZONS_DEG) * len(STANCES)
    if total > max_states:
        raise ValueError(f"the floor graph would have {total} states, more than max_states={max_states}")
    floor = StateGraph.from_arrays(*graph.to_arrays())
    ids: dict[GridKey, int] = {}
    for i, j in cells:
        for crouching in STANCES:
            for yaw in YAWS_DEG:
                for horizon in HORIZONS_DEG:
                    key = (i, j, yaw, horizon, crouching)
                    pose = AgentPose(i * GRID_STEP_M, j * GRID_STEP_M, float(yaw), float(horizon), crouching)
                    ids[key] = existing[key] if key in existing else floor._new_state(pose)
    # An action's effect does not depend on where on the grid it is taken: take it once per orientation.
    effects: dict[tuple[int, int, bool], list[tuple[str, GridKey]]] = {}
    for crouching in STANCES:
        for yaw in YAWS_DEG:
            for horizon in HORIZONS_DEG:
                here = AgentPose(0.0, 0.0, float(yaw), float(horizon), crouching)
                effects[(yaw, horizon, crouching)] = [
                    (action, key)
                    for action in NAVIGATION_ACTIONS
                    if (nxt := grid_action_pose(here, action)) is not None
                    and (key := _grid_key(nxt, graph.position_tolerance_m)) is not None
                ]
    for (i, j, yaw, horizon, crouching), sid in ids.items():
        for action, (di, dj, yaw_to, horizon_to, crouch_to) in effects[(yaw, horizon, crouching)]:
            target = ids.get((i + di, j + dj, yaw_to, horizon_to, crouch_to))
            if target is not None:
                floor._put_transition(sid, action, target, inferred=True)
    return floor
