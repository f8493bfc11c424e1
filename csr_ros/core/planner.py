"""Rearrangement planning over the fused state graph (CSR, Sec. 3.4).

For each object that moved between the walkthrough and the unshuffle trajectory: BFS to a state where the
unshuffle trajectory saw it, Pickup, BFS to a state where the walkthrough saw it, Place. Objects are served
greedily, nearest pickup state first. The BFS runs over the floor graph (`floor_state_graph`): every pose on
the floor the agent stood on, so paths need not retrace the trajectories. Pure Python: no ROS and no torch
import here.

With 3D positions (the object where it is now, and its place in the walkthrough), the goal states are the
states that saw it from within reach_m (horizontally) of that position: a Pickup or a Place from farther away
fails on a real robot and in the simulator. When no state that saw it is within reach, every state that saw
it stays a goal.

Target poses for a navigation stack: every object also gets the floor pose to stand at for the Pickup and
for the Place (pickup_pose, place_pose, in the map frame): the pose of its pickup and place state when it is
reachable, else of the goal state nearest the object (the first one when its position is unknown). A
trajectory that is not on a grid (a real camera: steps without actions, so the state graph has states but
no transitions) has no grid path: its objects are unreachable by actions, and those poses are the plan.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np

from csr_ros.core.state_graph import StateGraph, floor_state_graph
from csr_ros.core.types import PICKUP, PLACE, AgentPose, Phase

__all__ = ["ObjectPlan", "RearrangementPlan", "nearest_state", "plan_rearrangement", "plan_to_node"]


@dataclass
class ObjectPlan:
    """Plan for one moved object: walk to it, pick it up, walk to where it was in the walkthrough, place it.

    pickup_state / place_state are the state ids where Pickup / Place happen; reason says what is missing
    when reachable is False ("" otherwise).
    """

    walkthrough_node: int
    unshuffle_node: int
    reachable: bool
    actions_to_object: list[str] = field(default_factory=list)
    actions_to_goal: list[str] = field(default_factory=list)
    pickup_state: int | None = None
    place_state: int | None = None
    reason: str = ""
    pickup_position: np.ndarray | None = None  # (3,) room frame, where the object is now; None: unknown
    place_position: np.ndarray | None = None  # (3,) room frame, where it belongs; None: unknown
    pickup_pose: AgentPose | None = None  # where to stand for the Pickup (map floor); None: never seen
    place_pose: AgentPose | None = None  # where to stand for the Place; None: never seen

    @property
    def actions(self) -> list[str]:
        """actions_to_object + [Pickup] + actions_to_goal + [Place]; [] when unreachable."""
        if not self.reachable:
            return []
        return [*self.actions_to_object, PICKUP, *self.actions_to_goal, PLACE]


@dataclass
class RearrangementPlan:
    """The whole plan: objects in execution order (reachable ones in greedy order, then unreachable ones)."""

    start_state: int
    objects: list[ObjectPlan] = field(default_factory=list)

    @property
    def actions(self) -> list[str]:
        """All actions of the reachable objects, in execution order."""
        return [a for obj in self.objects if obj.reachable for a in obj.actions]

    @property
    def unreachable(self) -> list[ObjectPlan]:
        """The objects that could not be planned."""
        return [obj for obj in self.objects if not obj.reachable]

    @property
    def end_state(self) -> int:
        """The state the agent is in after executing the plan."""
        for obj in reversed(self.objects):
            if obj.reachable and obj.place_state is not None:
                return obj.place_state
        return self.start_state


def plan_to_node(
    state_graph: StateGraph, start_state: int, node_id: int, phase: Phase | int
) -> list[str] | None:
    """Shortest actions from start_state to any state where the given phase saw node_id (None if none)."""
    goals = state_graph.states_seeing(node_id, phase)
    if not goals:
        state_graph.state(start_state)  # still reject an invalid start
        return None
    return state_graph.shortest_path(start_state, goals)


@dataclass
class _Pending:
    walkthrough_node: int
    unshuffle_node: int
    pickup_goals: list[int]
    place_goals: list[int]


def _parse_moved(moved: Iterable[tuple[int, int]]) -> list[tuple[int, int]]:
    pairs: list[tuple[int, int]] = []
    seen_w: set[int] = set()
    seen_u: set[int] = set()
    for pair in moved:
        try:
            w, u = pair
            w, u = int(w), int(u)
        except (TypeError, ValueError):
            raise ValueError(
                f"moved entries must be (walkthrough_node, unshuffle_node) pairs, got {pair!r}"
            ) from None
        # The change detector matches one-to-one; a repeated id means two plans would fight over one object.
        if w in seen_w:
            raise ValueError(f"walkthrough node {w} appears in more than one moved pair")
        if u in seen_u:
            raise ValueError(f"unshuffle node {u} appears in more than one moved pair")
        seen_w.add(w)
        seen_u.add(u)
        pairs.append((w, u))
    return pairs


def _unseen_reason(w: int, u: int, pickup: list[int], place: list[int]) -> str:
    missing = []
    if not pickup:
        missing.append(f"unshuffle node {u} was never seen during the unshuffle trajectory")
    if not place:
        missing.append(f"walkthrough node {w} was never seen during the walkthrough")
    return "; ".join(missing)


def states_within_reach(
    state_graph: StateGraph, states: list[int], position: np.ndarray | None, reach_m: float
) -> list[int]:
    """The states whose pose is within reach_m (horizontally) of position; all of them when none is, or when
    the position is unknown. Order is kept."""
    if position is None or not states:
        return states
    x, y = float(position[0]), float(position[1])
    near = [s for s in states if math.hypot(state_graph.state(s).pose.x - x, state_graph.state(s).pose.y - y)
            <= reach_m]  # fmt: skip
    return near or states


def nearest_state(state_graph: StateGraph, states: list[int], position: np.ndarray | None) -> int | None:
    """The state of `states` horizontally nearest `position` (ties: the earlier one); the first state when
    the position is unknown; None for no states."""
    if not states:
        return None
    if position is None:
        return states[0]
    x, y = float(position[0]), float(position[1])

    def distance(s: int) -> float:
        pose = state_graph.state(s).pose
        return math.hypot(pose.x - x, pose.y - y)

    return min(states, key=distance)


def plan_rearrangement(
    state_graph: StateGraph,
    moved: Iterable[tuple[int, int]],
    start_state: int | None = None,
    pickup_positions: Mapping[int, np.ndarray] | None = None,
    place_positions: Mapping[int, np.ndarray] | None = None,
    reach_m: float = 1.5,
    clear_m: float = 0.25,
    floor_paths: bool = True,
) -> RearrangementPlan:
    """Greedy pick-and-place plan for the moved (walkthrough_node, unshuffle_node) pairs.

    At each step the remaining object whose pickup state is fewest actions away from the current state is
    served next (ties: lower walkthrough id, then unshuffle id); its pickup state is the nearest state where
    the unshuffle trajectory saw it from which a walkthrough-seen state is reachable, and afterwards the agent
    stands at its place state. Objects never seen in a phase or with no path are returned as unreachable,
    with a reason, after the reachable ones. ValueError for an empty graph or an invalid start state.
    pickup_positions / place_positions: unshuffle node -> where it is, walkthrough node -> where it belongs
    (room frame); the goals are then the states within reach_m of them (module docstring). An object whose
    place is within clear_m of where another object still to be served now stands waits until that one has
    been taken away (a shuffle often puts one object where another belonged: placed first, the two would
    overlap, and the next Pickup aimed at the occupier's box would lift the one just put back); in a cycle of
    such objects (a swap) nobody waits. floor_paths: the paths go over the floor the agent stood on
    (`floor_state_graph`; its new states are only passed through), not only along the trajectories.
    """
    for name, value in (("reach_m", reach_m), ("clear_m", clear_m)):
        if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    pickup_positions = pickup_positions or {}
    place_positions = place_positions or {}
    if floor_paths:
        state_graph = floor_state_graph(state_graph)  # the graph's own state ids stay
    start = state_graph.start_state if start_state is None else start_state
    if start is None:
        raise ValueError("state graph is empty: no start state to plan from")
    start = state_graph.state(start).id  # validates the id

    plan = RearrangementPlan(start_state=start)
    unreachable: list[ObjectPlan] = []
    pending: list[_Pending] = []
    for w, u in _parse_moved(moved):
        pickup = states_within_reach(
            state_graph, state_graph.states_seeing(u, Phase.UNSHUFFLE), pickup_positions.get(u), reach_m
        )
        place = states_within_reach(
            state_graph, state_graph.states_seeing(w, Phase.WALKTHROUGH), place_positions.get(w), reach_m
        )
        if pickup and place:
            pending.append(_Pending(w, u, pickup, place))
        else:
            unreachable.append(ObjectPlan(w, u, False, reason=_unseen_reason(w, u, pickup, place)))

    # Path from a pickup state to the nearest place state does not depend on where the agent came from.
    place_paths: dict[tuple[int, int], tuple[list[str], list[int]] | None] = {}

    def goal_path(obj: _Pending, pickup_state: int) -> tuple[list[str], list[int]] | None:
        key = (obj.walkthrough_node, pickup_state)
        if key not in place_paths:
            place_paths[key] = state_graph.shortest_path_states(pickup_state, obj.place_goals)
        return place_paths[key]

    def blocked(obj: _Pending) -> bool:
        place = place_positions.get(obj.walkthrough_node)
        if place is None:
            return False
        for other in pending:
            here = pickup_positions.get(other.unshuffle_node)
            if (
                other is not obj
                and here is not None
                and float(np.linalg.norm(np.subtract(here, place))) < clear_m
            ):
                return True
        return False

    current = start
    while pending:
        dist = state_graph.distances_from(current)
        order = {s: i for i, s in enumerate(dist)}  # BFS discovery order, the tie-break shortest_path uses
        best: tuple[tuple[int, int, int], _Pending, int] | None = None
        # Objects nobody stands on the place of first; when none of them can be served, any of them.
        for group in ([obj for obj in pending if not blocked(obj)], pending):
            for obj in group:
                reachable = sorted(
                    (s for s in obj.pickup_goals if s in dist), key=lambda s: (dist[s], order[s])
                )
                for p in reachable:
                    if goal_path(obj, p) is not None:
                        key = (dist[p], obj.walkthrough_node, obj.unshuffle_node)
                        if best is None or key < best[0]:
                            best = (key, obj, p)
                        break
            if best is not None:
                break
        if best is None:
            break
        _, obj, pickup_state = best
        to_object = state_graph.shortest_path(current, [pickup_state])
        to_goal = goal_path(obj, pickup_state)
        assert to_object is not None and to_goal is not None  # both were checked reachable above
        place_state = to_goal[1][-1]
        plan.objects.append(
            ObjectPlan(
                obj.walkthrough_node,
                obj.unshuffle_node,
                True,
                actions_to_object=list(to_object),
                actions_to_goal=list(to_goal[0]),
                pickup_state=pickup_state,
                place_state=place_state,
                pickup_position=_copy(pickup_positions.get(obj.unshuffle_node)),
                place_position=_copy(place_positions.get(obj.walkthrough_node)),
                pickup_pose=state_graph.state(pickup_state).pose,
                place_pose=state_graph.state(place_state).pose,
            )
        )
        pending.remove(obj)
        current = place_state

    # Whatever is left cannot be planned from where the agent ended up; say which half of the plan failed.
    dist = state_graph.distances_from(current)
    for obj in pending:
        if not any(s in dist for s in obj.pickup_goals):
            reason = (
                f"no path from state {current} to a state where the unshuffle trajectory saw node "
                f"{obj.unshuffle_node} (states {obj.pickup_goals})"
            )
        else:
            reason = (
                f"no path from any reachable pickup state of unshuffle node {obj.unshuffle_node} to a state "
                f"where the walkthrough saw node {obj.walkthrough_node} (states {obj.place_goals})"
            )
        unreachable.append(ObjectPlan(obj.walkthrough_node, obj.unshuffle_node, False, reason=reason))

    for obj in unreachable:
        obj.pickup_position = _copy(pickup_positions.get(obj.unshuffle_node))
        obj.place_position = _copy(place_positions.get(obj.walkthrough_node))
        seen_u = state_graph.states_seeing(obj.unshuffle_node, Phase.UNSHUFFLE)
        seen_w = state_graph.states_seeing(obj.walkthrough_node, Phase.WALKTHROUGH)
        pickup_goals = states_within_reach(state_graph, seen_u, obj.pickup_position, reach_m)
        place_goals = states_within_reach(state_graph, seen_w, obj.place_position, reach_m)
        pickup = nearest_state(state_graph, pickup_goals, obj.pickup_position)
        place = nearest_state(state_graph, place_goals, obj.place_position)
        obj.pickup_pose = state_graph.state(pickup).pose if pickup is not None else None
        obj.place_pose = state_graph.state(place).pose if place is not None else None
    unreachable.sort(key=lambda o: (o.walkthrough_node, o.unshuffle_node))
    plan.objects.extend(unreachable)
    return plan


def _copy(position: np.ndarray | None) -> np.ndarray | None:
    return None if position is None else np.array(position, dtype=np.float64).reshape(3)
