"""Tests of the rearrangement planner on synthetic fused state graphs."""

from __future__ import annotations

import numpy as np
import pytest

from csr_ros.core.planner import ObjectPlan, RearrangementPlan, plan_rearrangement, plan_to_node
from csr_ros.core.state_graph import StateGraph, fuse_state_graphs
from csr_ros.core.types import NAVIGATION_ACTIONS, PICKUP, PLACE, AgentPose, Phase

W = Phase.WALKTHROUGH
U = Phase.UNSHUFFLE
STEP_M = 0.25
SIZE = 4
Cell = tuple[int, int, int]  # (i, j, yaw index 0..3); horizon fixed at 0
START: Cell = (0, 0, 0)


def cell_pose(c: Cell) -> AgentPose:
    return AgentPose(c[0] * STEP_M, c[1] * STEP_M, c[2] * 90.0, 0.0)


def cell_step(c: Cell, action: str) -> Cell | None:
    """Grid move (yaw counter-clockwise from +x); None when blocked or a camera-pitch action."""
    i, j, yaw = c
    heading = {"MoveAhead": 0, "MoveLeft": 1, "MoveBack": 2, "MoveRight": 3}
    if action in heading:
        di, dj = ((1, 0), (0, 1), (-1, 0), (0, -1))[(yaw + heading[action]) % 4]
        ni, nj = i + di, j + dj
        return (ni, nj, yaw) if 0 <= ni < SIZE and 0 <= nj < SIZE else None
    if action == "RotateLeft":
        return (i, j, (yaw + 1) % 4)
    if action == "RotateRight":
        return (i, j, (yaw - 1) % 4)
    return None


def cell_distance(a: Cell, b: Cell) -> int:
    dyaw = abs(a[2] - b[2]) % 4
    return abs(a[0] - b[0]) + abs(a[1] - b[1]) + min(dyaw, 4 - dyaw)


CELLS = [(i, j, y) for i in range(SIZE) for j in range(SIZE) for y in range(4)]


def grid_graph(phase: Phase, seen: dict[Cell, list[int]]) -> StateGraph:
    """A fully explored grid whose cells see the given node ids in that phase."""
    g = StateGraph()
    g.add_observation(cell_pose(START), seen.get(START, []), phase)
    for c in CELLS:
        for a in NAVIGATION_ACTIONS:
            src = g.add_observation(cell_pose(c), seen.get(c, []), phase)
            t = cell_step(c, a)
            if t is not None:
                g.add_observation(cell_pose(t), seen.get(t, []), phase, action=a, previous_state=src)
    return g


def fused(w_seen: dict[Cell, list[int]], u_seen: dict[Cell, list[int]]) -> StateGraph:
    return fuse_state_graphs(grid_graph(W, w_seen), grid_graph(U, u_seen))


def sid(g: StateGraph, c: Cell) -> int:
    s = g.find_state(cell_pose(c))
    assert s is not None
    return s


def execute(g: StateGraph, plan: RearrangementPlan) -> list[tuple[str, int]]:
    """Replay plan.actions over the transitions; returns (Pickup|Place, state) events."""
    s = plan.start_state
    events = []
    for a in plan.actions:
        if a in (PICKUP, PLACE):
            events.append((a, s))
        else:
            s = g.successors(s)[a]
    return events


# ---------------------------------------------------------------------------------------------- one object
def test_single_object_plan() -> None:
    obj_now, obj_before = (0, 3, 1), (3, 3, 0)
    g = fused({obj_before: [10]}, {obj_now: [20]})
    plan = plan_rearrangement(g, [(10, 20)])
    assert plan.start_state == g.start_state == sid(g, START)
    (op,) = plan.objects
    assert op.reachable and op.reason == ""
    assert (op.walkthrough_node, op.unshuffle_node) == (10, 20)
    assert len(op.actions_to_object) == cell_distance(START, obj_now)
    assert len(op.actions_to_goal) == cell_distance(obj_now, obj_before)
    assert op.actions == op.actions_to_object + [PICKUP] + op.actions_to_goal + [PLACE]
    assert plan.actions == op.actions
    assert plan.unreachable == []
    assert op.pickup_state == sid(g, obj_now) and op.place_state == sid(g, obj_before)
    events = execute(g, plan)
    assert events == [(PICKUP, op.pickup_state), (PLACE, op.place_state)]
    assert 20 in g.state(events[0][1]).visible[U]
    assert 10 in g.state(events[1][1]).visible[W]
    assert plan.end_state == op.place_state
    # The navigation targets: the floor poses of the pickup and place states.
    assert op.pickup_pose == cell_pose(obj_now) and op.place_pose == cell_pose(obj_before)


def test_object_seen_at_start_needs_no_moves() -> None:
    g = fused({START: [1]}, {START: [2]})
    (op,) = plan_rearrangement(g, [(1, 2)]).objects
    assert op.actions == [PICKUP, PLACE]


def test_nearest_of_several_sightings() -> None:
    g = fused({(3, 0, 0): [1], (1, 1, 0): [1]}, {(3, 3, 0): [2], (0, 1, 0): [2]})
    (op,) = plan_rearrangement(g, [(1, 2)]).objects
    assert op.pickup_state == sid(g, (0, 1, 0))
    assert op.place_state == sid(g, (1, 1, 0))
    assert len(op.actions_to_object) == 1 and len(op.actions_to_goal) == 1


# ---------------------------------------------------------------------------------------------- greedy
def test_greedy_order_nearest_pickup_first() -> None:
    w_seen = {(0, 1, 0): [1], (3, 2, 0): [2]}
    u_seen = {(3, 3, 0): [101], (1, 0, 0): [102]}
    g = fused(w_seen, u_seen)
    plan = plan_rearrangement(g, [(1, 101), (2, 102)])
    assert [o.walkthrough_node for o in plan.objects] == [2, 1]
    first, second = plan.objects
    assert len(first.actions_to_object) == cell_distance(START, (1, 0, 0))
    # After placing object 2 at (3, 2) the agent starts from there: object 1 is one step away.
    assert len(second.actions_to_object) == cell_distance((3, 2, 0), (3, 3, 0)) == 1
    events = execute(g, plan)
    assert [e[0] for e in events] == [PICKUP, PLACE, PICKUP, PLACE]
    assert 102 in g.state(events[0][1]).visible[U] and 2 in g.state(events[1][1]).visible[W]
    assert 101 in g.state(events[2][1]).visible[U] and 1 in g.state(events[3][1]).visible[W]
    assert plan.end_state == second.place_state


def test_an_object_standing_on_another_ones_place_is_served_first() -> None:
    # Object 1 (nearest) belongs where object 2 now stands: 2 is taken away first, whatever the distances.
    w_seen = {(0, 1, 0): [1], (3, 2, 0): [2]}
    u_seen = {(1, 0, 0): [101], (3, 3, 0): [102]}
    g = fused(w_seen, u_seen)
    place = {1: np.array([1.0, 1.0, 0.5]), 2: np.array([3.0, 2.0, 0.5])}
    pickup = {101: np.array([0.5, 0.5, 0.5]), 102: np.array([1.1, 1.05, 0.5])}  # 102 stands on 1's place
    plan = plan_rearrangement(g, [(1, 101), (2, 102)], None, pickup, place)
    assert [o.walkthrough_node for o in plan.objects] == [2, 1]
    # Farther than clear_m from the place: nobody waits, the nearest goes first as before.
    far = {101: pickup[101], 102: np.array([1.5, 1.0, 0.5])}
    plan = plan_rearrangement(g, [(1, 101), (2, 102)], None, far, place)
    assert [o.walkthrough_node for o in plan.objects] == [1, 2]
    # A swap (each on the other's place): nobody waits, both are planned, nearest first.
    swap = {101: place[2], 102: place[1]}
    plan = plan_rearrangement(g, [(1, 101), (2, 102)], None, swap, place)
    assert [o.walkthrough_node for o in plan.objects] == [1, 2] and not plan.unreachable
    with pytest.raises(ValueError, match="clear_m"):
        plan_rearrangement(g, [(1, 101)], clear_m=0.0)


def test_greedy_ties_by_walkthrough_id() -> None:
    g = fused({(2, 2, 0): [3, 7]}, {(1, 0, 0): [30], (0, 1, 0): [70]})
    plan = plan_rearrangement(g, [(7, 70), (3, 30)])
    assert [o.walkthrough_node for o in plan.objects] == [3, 7]


def test_explicit_start_state() -> None:
    g = fused({(0, 0, 0): [1]}, {(3, 3, 0): [2]})
    s = sid(g, (3, 2, 0))
    plan = plan_rearrangement(g, [(1, 2)], start_state=s)
    assert plan.start_state == s
    assert len(plan.objects[0].actions_to_object) == 1


# ---------------------------------------------------------------------------------------------- unreachable
def test_unreachable_object_reported_and_other_planned() -> None:
    w = grid_graph(W, {(1, 1, 0): [1], (2, 2, 0): [3]})
    u = grid_graph(U, {(3, 0, 0): [101]})
    u.add_observation(AgentPose(10.0, 10.0, 0.0, 0.0), [300], U)  # never linked by an action
    g = fuse_state_graphs(w, u)
    plan = plan_rearrangement(g, [(3, 300), (1, 101)])
    assert [(o.walkthrough_node, o.reachable) for o in plan.objects] == [(1, True), (3, False)]
    (bad,) = plan.unreachable
    assert "no path" in bad.reason and "unshuffle" in bad.reason and "300" in bad.reason
    assert bad.actions == [] and bad.pickup_state is None and bad.place_state is None
    assert plan.actions == plan.objects[0].actions


@pytest.mark.parametrize(
    ("pair", "missing"),
    [
        ((1, 999), ["unshuffle node 999 was never seen"]),
        ((999, 101), ["walkthrough node 999 was never seen"]),
        ((998, 999), ["unshuffle node 999 was never seen", "walkthrough node 998 was never seen"]),
    ],
)
def test_object_not_seen_is_unreachable(pair: tuple[int, int], missing: list[str]) -> None:
    g = fused({(1, 1, 0): [1]}, {(2, 0, 0): [101]})
    plan = plan_rearrangement(g, [pair])
    (op,) = plan.objects
    assert not op.reachable and op.actions == []
    for m in missing:
        assert m in op.reason
    assert plan.actions == [] and plan.unreachable == [op]
    assert plan.end_state == plan.start_state


def test_phase_id_spaces_are_not_mixed() -> None:
    # Node 5 is seen only by the walkthrough: as an unshuffle id it was never seen.
    g = fused({(1, 1, 0): [5]}, {})
    (op,) = plan_rearrangement(g, [(5, 5)]).objects
    assert not op.reachable and "unshuffle node 5 was never seen" in op.reason


def dead_end_graph() -> tuple[StateGraph, dict[str, int]]:
    """A --MoveAhead--> B <-> C, with no way back from B or C to A (the only walkthrough sighting). Only
    without floor paths: over the floor B is a step from A."""
    g = StateGraph()
    a = g.add_observation(AgentPose(0.0, 0.0, 0.0, 0.0), [1], W)
    b = g.add_observation(AgentPose(0.25, 0.0, 0.0, 0.0), [50], U, action="MoveAhead", previous_state=a)
    # An observed MoveBack to elsewhere replaces the inferred B --MoveBack--> A.
    c = g.add_observation(AgentPose(0.0, 0.5, 0.0, 0.0), [], U, action="MoveBack", previous_state=b)
    assert g.shortest_path(b, [a]) is None
    return g, {"A": a, "B": b, "C": c}


def test_place_unreachable_from_pickup() -> None:
    g, _ = dead_end_graph()
    (op,) = plan_rearrangement(g, [(1, 50)], floor_paths=False).objects
    assert not op.reachable
    assert "no path from any reachable pickup state" in op.reason and "walkthrough" in op.reason


def test_falls_back_to_a_pickup_state_with_a_way_to_the_goal() -> None:
    g, s = dead_end_graph()
    d = g.add_observation(AgentPose(0.0, 0.0, 90.0, 0.0), [50], U, action="RotateLeft", previous_state=s["A"])
    (op,) = plan_rearrangement(g, [(1, 50)], floor_paths=False).objects
    assert op.reachable
    assert op.pickup_state == d  # B is as near and found first by BFS, but a dead end
    assert op.actions == ["RotateLeft", PICKUP, "RotateRight", PLACE]


# ---------------------------------------------------------------------------------------------- validation
def test_validation() -> None:
    g = fused({(1, 1, 0): [1]}, {(2, 0, 0): [101]})
    with pytest.raises(ValueError, match="out of range"):
        plan_rearrangement(g, [(1, 101)], start_state=10_000)
    with pytest.raises(ValueError, match="empty"):
        plan_rearrangement(StateGraph(), [(1, 101)])
    with pytest.raises(ValueError, match="walkthrough node 1 appears"):
        plan_rearrangement(g, [(1, 101), (1, 102)])
    with pytest.raises(ValueError, match="unshuffle node 101 appears"):
        plan_rearrangement(g, [(1, 101), (2, 101)])
    with pytest.raises(ValueError, match="pairs"):
        plan_rearrangement(g, [(1, 2, 3)])
    empty = plan_rearrangement(g, [])
    assert empty.objects == [] and empty.actions == [] and empty.end_state == g.start_state


def test_object_plan_actions_property() -> None:
    op = ObjectPlan(1, 2, True, ["MoveAhead"], ["RotateLeft"], 3, 4)
    assert op.actions == ["MoveAhead", PICKUP, "RotateLeft", PLACE]
    assert ObjectPlan(1, 2, False, reason="x").actions == []


# ---------------------------------------------------------------------------------------------- plan_to_node
def test_plan_to_node() -> None:
    g = fused({(2, 0, 0): [4]}, {(0, 2, 0): [4]})
    start = g.start_state
    to_w = plan_to_node(g, start, 4, W)
    to_u = plan_to_node(g, start, 4, U)
    assert to_w is not None and len(to_w) == 2
    assert to_u is not None and len(to_u) == 2
    assert 4 in g.state(sid_after(g, start, to_w)).visible[W]
    assert plan_to_node(g, start, 99, W) is None
    assert plan_to_node(g, sid(g, (2, 0, 0)), 4, Phase.WALKTHROUGH) == []
    with pytest.raises(ValueError, match="out of range"):
        plan_to_node(g, -5, 99, W)


def sid_after(g: StateGraph, start: int, actions: list[str]) -> int:
    s = start
    for a in actions:
        s = g.successors(s)[a]
    return s


# ---------------------------------------------------------------------------------------------- no grid
def camera_path_graph(phase: Phase, poses: list[AgentPose], seen: dict[int, list[int]]) -> StateGraph:
    """A real camera's trajectory: one state per pose, steps without grid actions (no transitions)."""
    g = StateGraph()
    for k, pose in enumerate(poses):
        g.add_observation(pose, seen.get(k, []), phase)
    return g


def test_a_trajectory_off_the_grid_gets_target_poses_but_no_actions() -> None:
    walk = [AgentPose(0.0, 0.0, 0.0, 10.0), AgentPose(1.3, 0.2, 45.0, 10.0), AgentPose(3.0, 0.0, 90.0, 10.0)]
    unshuffle = [AgentPose(0.1, 2.0, 180.0, 0.0), AgentPose(2.2, 2.4, 270.0, 0.0)]
    g = fuse_state_graphs(
        camera_path_graph(W, walk, {0: [1], 1: [1], 2: [1]}),
        camera_path_graph(U, unshuffle, {0: [7], 1: [7]}),
        require_shared_start=False,
    )
    assert all(g.successors(s.id) == {} for s in g.states)
    place = np.array([2.9, 0.3, 0.8])  # where object 1 belongs: nearest the third walkthrough pose
    plan = plan_rearrangement(g, [(1, 7)], None, {7: np.array([2.0, 2.5, 0.4])}, {1: place})
    (op,) = plan.objects
    assert not op.reachable and op.actions == [] and "no path" in op.reason
    assert op.pickup_pose == unshuffle[1] and op.place_pose == walk[2]
    # Position unknown: the first state that saw it.
    (op,) = plan_rearrangement(g, [(1, 7)]).objects
    assert op.pickup_pose == unshuffle[0] and op.place_pose == walk[0]


def test_an_object_never_seen_has_no_target_pose() -> None:
    g = fused({(1, 1, 0): [1]}, {(2, 0, 0): [101]})
    (op,) = plan_rearrangement(g, [(1, 999)]).objects
    assert op.pickup_pose is None and op.place_pose == cell_pose((1, 1, 0))


def test_floor_paths_reach_what_the_trajectory_cannot() -> None:
    g, s = dead_end_graph()
    (op,) = plan_rearrangement(g, [(1, 50)]).objects
    assert op.reachable and op.pickup_state == s["B"] and op.place_state == s["A"]
    assert op.actions_to_object == ["MoveAhead"]
    assert len(op.actions_to_goal) == 3  # turn left, a step to the left (-x), turn back: over the floor
