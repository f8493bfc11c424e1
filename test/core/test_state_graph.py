"""Tests of the embodied state graph: pose equality, transitions, BFS, fusion and the array round trip."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from csr_ros.core.state_graph import (
    AgentState,
    StateGraph,
    Transition,
    floor_state_graph,
    fuse_state_graphs,
    poses_equal,
)
from csr_ros.core.types import (
    ACTIONS,
    HORIZONS_DEG,
    INVERSE_ACTIONS,
    NAVIGATION_ACTIONS,
    PICKUP,
    PLACE,
    STANCES,
    YAWS_DEG,
    AgentPose,
    Phase,
    grid_action_pose,
)

W = Phase.WALKTHROUGH
U = Phase.UNSHUFFLE

# ---------------------------------------------------------------------------------------------- grid world
STEP_M = 0.25
HORIZONS = (0.0, 30.0)
Cell = tuple[int, int, int, int]  # (i, j, yaw index 0..3, horizon index)


def grid_pose(c: Cell) -> AgentPose:
    i, j, yaw, hor = c
    return AgentPose(i * STEP_M, j * STEP_M, yaw * 90.0, HORIZONS[hor])


def grid_step(c: Cell, action: str, size: int) -> Cell | None:
    """Where action takes the agent on a size x size grid (yaw counter-clockwise from +x), None if blocked."""
    i, j, yaw, hor = c
    heading = {"MoveAhead": 0, "MoveLeft": 1, "MoveBack": 2, "MoveRight": 3}
    if action in heading:
        d = (yaw + heading[action]) % 4
        di, dj = ((1, 0), (0, 1), (-1, 0), (0, -1))[d]
        ni, nj = i + di, j + dj
        return (ni, nj, yaw, hor) if 0 <= ni < size and 0 <= nj < size else None
    if action == "RotateLeft":
        return (i, j, (yaw + 1) % 4, hor)
    if action == "RotateRight":
        return (i, j, (yaw - 1) % 4, hor)
    if action in ("Crouch", "Stand"):
        return None  # this grid world has one stance
    nh = hor + (1 if action == "LookDown" else -1)
    return (i, j, yaw, nh) if 0 <= nh < len(HORIZONS) else None


def grid_distance(a: Cell, b: Cell) -> int:
    dyaw = abs(a[2] - b[2]) % 4
    return abs(a[0] - b[0]) + abs(a[1] - b[1]) + min(dyaw, 4 - dyaw) + abs(a[3] - b[3])


def all_cells(size: int) -> list[Cell]:
    return [
        (i, j, y, h) for i in range(size) for j in range(size) for y in range(4) for h in range(len(HORIZONS))
    ]


def full_grid_graph(size: int, phase: Phase = W, start: Cell = (0, 0, 0, 0)) -> tuple[StateGraph, dict]:
    """Every action executed from every cell; returns the graph and cell -> state id."""
    g = StateGraph()
    ids = {start: g.add_observation(grid_pose(start), [], phase)}
    for c in all_cells(size):
        for a in NAVIGATION_ACTIONS:
            src = g.add_observation(grid_pose(c), [], phase)
            ids[c] = src
            t = grid_step(c, a, size)
            if t is not None:
                ids[t] = g.add_observation(grid_pose(t), [], phase, action=a, previous_state=src)
    return g, ids


def replay(g: StateGraph, start: int, actions: list[str]) -> int:
    s = start
    for a in actions:
        if a in (PICKUP, PLACE):
            continue
        s = g.successors(s)[a]
    return s


# ---------------------------------------------------------------------------------------------- poses
def p(x: float = 0.0, y: float = 0.0, yaw: float = 0.0, hor: float = 0.0) -> AgentPose:
    return AgentPose(x, y, yaw, hor)


@pytest.mark.parametrize(
    ("a", "b", "equal"),
    [
        (p(), p(0.05), True),
        (p(), p(0.1), True),  # at the bound: inclusive
        (p(0.3), p(0.4), True),  # 0.4 - 0.3 is 0.10000000000000003 in floats: still the bound
        (p(), p(0.06, 0.08), True),  # Euclidean, exactly 0.1
        (p(), p(0.1001), False),
        (p(), p(0.08, 0.08), False),  # 0.113 m: each axis within, the distance is not
        (p(), p(yaw=10.0), True),
        (p(), p(yaw=10.01), False),
        (p(yaw=359.0), p(yaw=1.0), True),  # wrap: 2 deg apart
        (p(yaw=355.0), p(yaw=5.0), True),
        (p(yaw=354.0), p(yaw=5.0), False),
        (p(yaw=-5.0), p(yaw=355.0), True),
        (p(yaw=720.0), p(yaw=0.0), True),
        (p(yaw=180.0), p(yaw=0.0), False),
        (p(hor=0.0), p(hor=10.0), True),
        (p(hor=0.0), p(hor=10.5), False),
        (p(hor=0.0), p(hor=30.0), False),  # same yaw, horizon 30 deg apart: different state
        (p(hor=-30.0), p(hor=330.0), False),  # horizon is pitch, not wrapped
        (p(yaw=8.0, hor=8.0), p(), True),  # each angle against its own bound, not a combined one
    ],
)
def test_poses_equal(a: AgentPose, b: AgentPose, equal: bool) -> None:
    assert poses_equal(a, b) is equal
    assert poses_equal(b, a) is equal


def test_poses_equal_custom_tolerances() -> None:
    assert poses_equal(p(), p(0.2), position_tolerance_m=0.25)
    assert not poses_equal(p(), p(yaw=10.0), rotation_tolerance_deg=5.0)
    assert poses_equal(p(), p(yaw=40.0, hor=45.0), rotation_tolerance_deg=45.0)


@pytest.mark.parametrize("bad", [0.0, -0.1, math.nan, math.inf])
def test_tolerances_validated(bad: float) -> None:
    with pytest.raises(ValueError, match="finite and > 0"):
        StateGraph(position_tolerance_m=bad)
    with pytest.raises(ValueError, match="finite and > 0"):
        StateGraph(rotation_tolerance_deg=bad)


def test_horizon_makes_a_separate_state() -> None:
    g = StateGraph()
    a = g.add_observation(p(), [1], W)
    b = g.add_observation(p(hor=30.0), [2], W)
    assert a != b and g.num_states == 2


# ---------------------------------------------------------------------------------------------- states
def test_same_pose_reuses_state_and_unions_visible() -> None:
    g = StateGraph()
    assert g.start_state is None and g.num_states == 0
    a = g.add_observation(p(), [1, 2], W)
    b = g.add_observation(p(0.05, yaw=3.0), np.array([2, 3]), W)
    c = g.add_observation(p(), [7], U)
    assert a == b == c == 0
    assert g.start_state == 0
    assert g.state(0).visible == {W: {1, 2, 3}, U: {7}}
    assert g.state(0).pose == p()  # the first pose is kept, not averaged
    assert isinstance(g.states[0], AgentState)
    assert g.states_seeing(2, W) == [0]
    assert g.states_seeing(7, W) == []
    assert g.states_seeing(7, U) == [0]


def test_empty_visible_set_still_records_phase() -> None:
    g = StateGraph()
    g.add_observation(p(), [], U)
    assert g.state(0).visible == {U: set()}


def test_find_state_picks_nearest_equal() -> None:
    g = StateGraph()
    g.add_observation(p(0.0), [], W)
    g.add_observation(p(0.15), [], W)  # 0.15 m from the first: its own state
    assert g.num_states == 2
    assert g.find_state(p(0.08)) == 1  # equal to both; 0.07 m from state 1, 0.08 m from state 0
    assert g.find_state(p(0.07)) == 0
    assert g.find_state(p(0.5)) is None
    assert g.add_observation(p(0.08), [4], W) == 1


def test_find_state_across_hash_cells() -> None:
    # The spatial hash uses 0.2 m cells: equal poses on either side of a cell border must still merge.
    g = StateGraph()
    assert g.add_observation(p(0.19), [], W) == 0
    assert g.add_observation(p(0.21), [], W) == 0
    assert g.add_observation(p(0.39), [], W) == 1
    assert g.find_state(p(0.30)) == 1
    assert g.add_observation(p(-0.01, -0.01), [], W) == 2  # 0.2 m from state 0
    assert g.find_state(p(0.05, -0.05)) == 2
    assert g.find_state(p(0.0, -0.2)) is None


def test_input_validation() -> None:
    g = StateGraph()
    g.add_observation(p(), [], W)
    with pytest.raises(ValueError, match="unknown action"):
        g.add_observation(p(1.0), [], W, action="Jump", previous_state=0)
    with pytest.raises(ValueError, match="unknown phase"):
        g.add_observation(p(), [], 5)
    with pytest.raises(ValueError, match=">= 0"):
        g.add_observation(p(), [-1], W)
    with pytest.raises(ValueError, match="integers"):
        g.add_observation(p(), [1.5], W)
    with pytest.raises(ValueError, match="out of range"):
        g.add_observation(p(1.0), [], W, action="MoveAhead", previous_state=3)
    with pytest.raises(ValueError, match="out of range"):
        g.state(1)
    with pytest.raises(ValueError, match="out of range"):
        g.successors(-1)
    assert g.num_states == 1  # rejected observations leave no trace


# ---------------------------------------------------------------------------------------------- transitions
def test_observed_and_inferred_transitions() -> None:
    g = StateGraph()
    a = g.add_observation(p(), [], W)
    b = g.add_observation(p(0.25), [], W, action="MoveAhead", previous_state=a)
    assert g.transitions() == [
        Transition(a, b, "MoveAhead", False),
        Transition(b, a, "MoveBack", True),
    ]
    assert g.successors(a) == {"MoveAhead": b}
    assert g.successors(b) == {"MoveBack": a}
    assert g.transition(b, "MoveBack") == Transition(b, a, "MoveBack", True)
    assert g.transition(b, "MoveAhead") is None
    assert g.num_transitions == 2


@pytest.mark.parametrize("action", sorted(INVERSE_ACTIONS))
def test_every_inverse_is_inferred(action: str) -> None:
    g = StateGraph()
    a = g.add_observation(p(), [], W)
    b = g.add_observation(p(1.0), [], W, action=action, previous_state=a)
    assert g.transition(b, INVERSE_ACTIONS[action]) == Transition(b, a, INVERSE_ACTIONS[action], True)


def test_failed_action_adds_no_transition_but_registers_visible() -> None:
    g = StateGraph()
    a = g.add_observation(p(), [1], W)
    b = g.add_observation(p(0.25), [2], W, action="MoveAhead", action_success=False, previous_state=a)
    assert b != a  # the reported pose is registered even though the action failed
    assert g.transitions() == []
    assert g.state(b).visible[W] == {2}


@pytest.mark.parametrize("action", [PICKUP, PLACE, None])
def test_non_navigation_adds_no_transition(action: str | None) -> None:
    g = StateGraph()
    a = g.add_observation(p(), [], W)
    g.add_observation(p(0.25), [3], W, action=action, previous_state=a)
    assert g.transitions() == []
    assert g.states_seeing(3, W) == [1]


def test_no_self_loop_when_pose_unchanged() -> None:
    g = StateGraph()
    a = g.add_observation(p(), [], W)
    assert g.add_observation(p(0.01), [], W, action="MoveAhead", previous_state=a) == a
    assert g.transitions() == []


def test_observed_replaces_inferred() -> None:
    g = StateGraph()
    a = g.add_observation(p(), [], W)
    b = g.add_observation(p(0.25), [], W, action="MoveAhead", previous_state=a)
    g.add_observation(p(), [], W, action="MoveBack", previous_state=b)
    assert g.transition(b, "MoveBack") == Transition(b, a, "MoveBack", False)
    assert g.transition(a, "MoveAhead") == Transition(a, b, "MoveAhead", False)
    assert g.conflicts == 0


def test_observed_replaces_inferred_with_other_target() -> None:
    g = StateGraph()
    a = g.add_observation(p(), [], W)
    b = g.add_observation(p(0.25), [], W, action="MoveAhead", previous_state=a)
    c = g.add_observation(p(0.0, 0.5), [], W, action="MoveBack", previous_state=b)
    assert g.transition(b, "MoveBack") == Transition(b, c, "MoveBack", False)
    assert g.conflicts == 0


def test_inferred_never_overwrites_observed() -> None:
    g = StateGraph()
    b = g.add_observation(p(0.25), [], W)
    c = g.add_observation(p(0.5), [], W, action="MoveBack", previous_state=b)
    a = g.add_observation(p(), [], W)
    g.add_observation(p(0.25), [], W, action="MoveAhead", previous_state=a)
    assert g.transition(b, "MoveBack") == Transition(b, c, "MoveBack", False)
    assert g.transition(a, "MoveAhead") == Transition(a, b, "MoveAhead", False)
    assert g.conflicts == 0


def test_conflicting_observations_keep_first_and_count() -> None:
    g = StateGraph()
    a = g.add_observation(p(), [], W)
    b = g.add_observation(p(0.25), [], W, action="MoveAhead", previous_state=a)
    g.add_observation(p(0.5), [], W, action="MoveAhead", previous_state=a)
    assert g.transition(a, "MoveAhead").target == b
    assert g.conflicts == 1
    g.add_observation(p(0.25), [], W, action="MoveAhead", previous_state=a)  # agrees: no conflict
    assert g.conflicts == 1


def test_transition_order_is_deterministic() -> None:
    g = StateGraph()
    a = g.add_observation(p(), [], W)
    g.add_observation(p(yaw=90.0), [], W, action="RotateLeft", previous_state=a)
    g.add_observation(p(0.25), [], W, action="MoveAhead", previous_state=a)
    g.add_observation(p(hor=30.0), [], W, action="LookDown", previous_state=a)
    assert [t.action for t in g.transitions() if t.source == a] == ["MoveAhead", "RotateLeft", "LookDown"]
    assert list(g.successors(a)) == ["MoveAhead", "RotateLeft", "LookDown"]


# ---------------------------------------------------------------------------------------------- BFS
def test_bfs_distances_on_full_grid() -> None:
    g, ids = full_grid_graph(3)
    cells = all_cells(3)
    assert g.num_states == len(cells)
    assert g.conflicts == 0
    assert all(not t.inferred for t in g.transitions())  # every inverse was executed too
    for src in [(0, 0, 0, 0), (1, 1, 2, 1), (2, 0, 3, 0)]:
        dist = g.distances_from(ids[src])
        assert len(dist) == len(cells)
        for c in cells:
            assert dist[ids[c]] == grid_distance(src, c)


def test_bfs_paths_replay_to_goal() -> None:
    g, ids = full_grid_graph(4)
    start = ids[(0, 0, 0, 0)]
    for goal in [(3, 3, 2, 1), (0, 3, 1, 0), (2, 1, 0, 1), (0, 0, 2, 0)]:
        path = g.shortest_path(start, [ids[goal]])
        assert path is not None and len(path) == grid_distance((0, 0, 0, 0), goal)
        assert replay(g, start, path) == ids[goal]
        actions, states = g.shortest_path_states(start, [ids[goal]])
        assert actions == path and states[0] == start and states[-1] == ids[goal]
        assert len(states) == len(actions) + 1
        assert all(g.successors(s)[a] == t for s, a, t in zip(states, actions, states[1:], strict=False))


def test_bfs_is_deterministic_and_prefers_action_order() -> None:
    g, ids = full_grid_graph(3)
    start = ids[(0, 0, 0, 0)]
    path = g.shortest_path(start, [ids[(1, 1, 0, 0)]])
    assert path == ["MoveAhead", "MoveLeft"]  # MoveAhead first, by NAVIGATION_ACTIONS order
    assert g.shortest_path(start, [ids[(1, 1, 0, 0)]]) == path


def test_bfs_multiple_goals_nearest() -> None:
    g, ids = full_grid_graph(3)
    start = ids[(0, 0, 0, 0)]
    path = g.shortest_path(start, [ids[(2, 2, 0, 0)], ids[(0, 1, 0, 0)]])
    assert path == ["MoveLeft"]


def test_bfs_start_is_goal_and_unreachable() -> None:
    g = StateGraph()
    a = g.add_observation(p(), [], W)
    b = g.add_observation(p(0.25), [], W, action="MoveAhead", previous_state=a)
    island = g.add_observation(p(5.0), [], W)  # no action linking it
    assert g.shortest_path(a, [a, b]) == []
    assert g.shortest_path_states(a, [a]) == ([], [a])
    assert g.shortest_path(a, [island]) is None
    assert g.shortest_path_states(a, [island]) is None
    assert g.shortest_path(a, []) is None
    assert g.shortest_path(b, [a]) == ["MoveBack"]  # via the inferred inverse
    with pytest.raises(ValueError, match="out of range"):
        g.shortest_path(9, [a])
    with pytest.raises(ValueError, match="out of range"):
        g.shortest_path(a, [9])
    with pytest.raises(ValueError, match="integer"):
        g.shortest_path(a, ["x"])


def test_bfs_back_along_one_way_trajectory_uses_inferred() -> None:
    g = StateGraph()
    s = g.add_observation(p(), [], W)
    first = s
    for k in range(1, 5):
        s = g.add_observation(p(k * 0.25), [], W, action="MoveAhead", previous_state=s)
    assert g.shortest_path(s, [first]) == ["MoveBack"] * 4


# ---------------------------------------------------------------------------------------------- fusion
def test_fusion_merges_shared_start_and_keeps_phases_apart() -> None:
    w = StateGraph()
    w0 = w.add_observation(p(), [1], W)
    w.add_observation(p(0.25), [2], W, action="MoveAhead", previous_state=w0)
    u = StateGraph()
    u0 = u.add_observation(p(0.02, yaw=2.0), [1, 5], U)  # same start within tolerance
    u1 = u.add_observation(p(0.0, 0.25), [6], U, action="MoveLeft", previous_state=u0)
    u.add_observation(p(0.26), [1], U, action="MoveRight", previous_state=u1)  # equal to w1: merged
    f = fuse_state_graphs(w, u)
    assert f.start_state == 0
    assert f.num_states == 3
    assert f.state(0).pose == w.state(0).pose
    assert f.state(0).visible == {W: {1}, U: {1, 5}}
    assert f.state(1).visible == {W: {2}, U: {1}}
    assert f.state(2).visible == {U: {6}}
    assert f.states_seeing(1, W) == [0]
    assert f.states_seeing(1, U) == [0, 1]
    # Transitions of both: start --MoveLeft--> 2 (unshuffle), 2 --MoveRight--> 1, and walkthrough's move.
    assert f.successors(0) == {"MoveAhead": 1, "MoveLeft": 2}
    assert f.successors(2)["MoveRight"] == 1
    assert f.shortest_path(1, [2]) == ["MoveLeft"]  # inferred inverse of the unshuffle MoveRight
    # Inputs untouched.
    assert w.num_states == 2 and w.state(0).visible == {W: {1}}


def test_fusion_observed_wins_and_conflicts_add_up() -> None:
    w = StateGraph()
    w0 = w.add_observation(p(), [], W)
    w.add_observation(p(0.25), [], W, action="MoveAhead", previous_state=w0)  # inferred 1 -MoveBack-> 0
    w.add_observation(p(0.5), [], W, action="MoveAhead", previous_state=w0)  # conflict in walkthrough
    u = StateGraph()
    u0 = u.add_observation(p(), [], U)
    u1 = u.add_observation(p(0.25), [], U, action="MoveAhead", previous_state=u0)
    u.add_observation(p(0.0, 0.25), [], U, action="MoveBack", previous_state=u1)  # observed 1 -MoveBack-> new
    u.add_observation(p(0.75), [], U, action="MoveAhead", previous_state=u0)  # conflict in unshuffle
    f = fuse_state_graphs(w, u)
    assert f.transition(1, "MoveBack").inferred is False
    assert f.transition(1, "MoveBack").target == f.find_state(p(0.0, 0.25))
    assert f.transition(0, "MoveAhead") == Transition(0, 1, "MoveAhead", False)
    assert f.conflicts == w.conflicts + u.conflicts == 2


def test_fusion_start_mismatch_and_empty() -> None:
    w = StateGraph()
    w.add_observation(p(), [], W)
    u = StateGraph()
    u.add_observation(p(1.0), [], U)
    with pytest.raises(ValueError, match="start poses differ"):
        fuse_state_graphs(w, u)
    with pytest.raises(ValueError, match="unshuffle state graph is empty"):
        fuse_state_graphs(w, StateGraph(), require_shared_start=False)
    with pytest.raises(ValueError, match="walkthrough state graph is empty"):
        fuse_state_graphs(StateGraph(), u)


def test_fusion_by_pose_when_the_trajectories_start_apart() -> None:
    # A real sequence cut in two: the unshuffle starts elsewhere in the one map and passes a walkthrough pose.
    w = StateGraph()
    w0 = w.add_observation(p(), [1], W)
    w.add_observation(p(0.25), [2], W, action="MoveAhead", previous_state=w0)
    u = StateGraph()
    u0 = u.add_observation(p(1.0), [5], U)
    u.add_observation(p(0.25), [6], U, action="MoveBack", previous_state=u0)
    f = fuse_state_graphs(w, u, require_shared_start=False)
    assert f.num_states == 3 and f.start_state == f.find_state(p(1.0))  # planning starts where the agent is
    met = f.find_state(p(0.25))
    assert f.state(met).visible == {W: {2}, U: {6}}
    assert f.transition(f.start_state, "MoveBack").target == met
    # Equal starts: the same fused graph either way.
    u2 = StateGraph()
    u2.add_observation(p(), [7], U)
    strict, loose = fuse_state_graphs(w, u2), fuse_state_graphs(w, u2, require_shared_start=False)
    assert (strict.start_state, strict.num_states) == (loose.start_state, loose.num_states) == (w0, 2)


def test_fusion_rejects_mixed_phases_and_tolerances() -> None:
    w = StateGraph()
    w.add_observation(p(), [1], W)
    u = StateGraph()
    u.add_observation(p(), [1], W)
    with pytest.raises(ValueError, match="unshuffle state graph holds WALKTHROUGH"):
        fuse_state_graphs(w, u)
    u2 = StateGraph(position_tolerance_m=0.2)
    u2.add_observation(p(), [1], U)
    with pytest.raises(ValueError, match="tolerances"):
        fuse_state_graphs(w, u2)


def test_fusion_of_full_grids() -> None:
    w, _ = full_grid_graph(3, W)
    u, _ = full_grid_graph(3, U)
    f = fuse_state_graphs(w, u)
    assert f.num_states == w.num_states
    assert f.transitions() == w.transitions()


# ---------------------------------------------------------------------------------------------- arrays
def rich_graph() -> StateGraph:
    g = StateGraph(0.1, 10.0)
    a = g.add_observation(p(0.1 + 0.2, -0.0, 359.9, -30.0), [5, 1, 3], W)
    b = g.add_observation(p(1 / 3), [2], W, action="MoveAhead", previous_state=a)
    g.add_observation(p(0.1 + 0.2), [9], U)
    c = g.add_observation(p(1 / 3, 0.25), [], U, action="MoveLeft", previous_state=b)
    g.add_observation(p(2.0), [], W, action="RotateLeft", previous_state=c)
    g.add_observation(p(1 / 3), [], W, action="MoveRight", previous_state=c)  # observed replaces inferred
    g.add_observation(p(5.0), [4], W, action="MoveAhead", previous_state=a)  # conflict
    return g


def assert_same_graph(a: StateGraph, b: StateGraph) -> None:
    assert a.num_states == b.num_states
    assert a.start_state == b.start_state
    assert a.conflicts == b.conflicts
    assert (a.position_tolerance_m, a.rotation_tolerance_deg) == (
        b.position_tolerance_m,
        b.rotation_tolerance_deg,
    )
    for sa, sb in zip(a.states, b.states, strict=True):
        assert sa.id == sb.id
        pa = np.array([sa.pose.x, sa.pose.y, sa.pose.yaw_deg, sa.pose.horizon_deg])
        pb = np.array([sb.pose.x, sb.pose.y, sb.pose.yaw_deg, sb.pose.horizon_deg])
        assert pa.tobytes() == pb.tobytes()  # bitwise, -0.0 included
        assert sa.visible == sb.visible
    assert a.transitions() == b.transitions()


def test_round_trip_exact() -> None:
    g = rich_graph()
    assert g.conflicts == 1 and any(t.inferred for t in g.transitions())
    meta, arrays = g.to_arrays()
    json.dumps(meta)  # JSON-able
    for name, arr in arrays.items():
        assert isinstance(arr, np.ndarray) and arr.dtype.kind in "iuf", name
    back = StateGraph.from_arrays(json.loads(json.dumps(meta)), {k: v.copy() for k, v in arrays.items()})
    assert_same_graph(g, back)
    # The rebuilt graph behaves the same: lookups and new observations.
    assert back.find_state(p(0.31)) == g.find_state(p(0.31))
    assert back.shortest_path(0, [2]) == g.shortest_path(0, [2])
    meta2, arrays2 = back.to_arrays()
    assert meta2 == meta
    assert all(np.array_equal(arrays[k], arrays2[k]) for k in arrays)


def test_round_trip_empty_and_fused() -> None:
    assert_same_graph(StateGraph(), StateGraph.from_arrays(*StateGraph().to_arrays()))
    w, _ = full_grid_graph(2, W)
    u = StateGraph()
    u0 = u.add_observation(grid_pose((0, 0, 0, 0)), [3], U)
    u.add_observation(p(9.0), [4], U, action="MoveAhead", previous_state=u0)
    f = fuse_state_graphs(w, u)
    assert_same_graph(f, StateGraph.from_arrays(*f.to_arrays()))


def _broken(edit) -> tuple[dict, dict]:
    meta, arrays = rich_graph().to_arrays()
    arrays = {k: v.copy() for k, v in arrays.items()}
    edit(meta, arrays)
    return meta, arrays


def _set(d: dict, key: str, value) -> None:
    d[key] = value


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda m, a: m.pop("num_states"), "missing 'num_states'"),
        (lambda m, a: m.pop("start_state"), "missing 'start_state'"),
        (lambda m, a: a.pop("poses"), "missing 'poses'"),
        (lambda m, a: a.pop("visible_ids_unshuffle"), "missing 'visible_ids_unshuffle'"),
        (lambda m, a: a.pop("transition_inferred"), "missing 'transition_inferred'"),
        (lambda m, a: _set(m, "format", "other"), "not a state graph"),
        (lambda m, a: _set(m, "version", 99), "version"),
        (lambda m, a: _set(m, "actions", ["MoveAhead"]), "vocabulary"),
        (lambda m, a: _set(m, "position_tolerance_m", -1.0), "finite and > 0"),
        (lambda m, a: _set(m, "num_states", 2), r"shape \(2, 5\)"),
        (lambda m, a: _set(m, "num_states", -1), "non-negative integer"),
        (lambda m, a: _set(m, "conflicts", 1.5), "non-negative integer"),
        (lambda m, a: _set(m, "start_state", 99), "start_state 99 out of range"),
        (lambda m, a: _set(m, "num_transitions", 0), "transitions"),
        (lambda m, a: a["poses"].__setitem__((1, 2), np.nan), "NaN"),
        (lambda m, a: _set(a, "poses", a["poses"][:, :3]), "shape"),
        (lambda m, a: _set(a, "poses", a["poses"].astype(object)), "dtype"),
        (lambda m, a: a["state_phase_mask"].__setitem__(0, 4), "unknown phases"),
        (lambda m, a: a["state_phase_mask"].__setitem__(0, 2), "phase mask lacks walkthrough"),
        (lambda m, a: a["visible_ids_walkthrough"].__setitem__(0, 7), "strictly increasing"),
        (lambda m, a: a["visible_ids_walkthrough"].__setitem__(0, -1), "negative"),
        (lambda m, a: a["visible_offsets_walkthrough"].__setitem__(-1, 1), "visible_offsets_walkthrough"),
        (lambda m, a: _set(a, "visible_offsets_unshuffle", a["visible_offsets_unshuffle"][:-1]), "shape"),
        (lambda m, a: a["transitions"].__setitem__((0, 1), 42), "outside"),
        (lambda m, a: a["transitions"].__setitem__((0, 0), -1), "outside"),
        (lambda m, a: a["transitions"].__setitem__((0, 2), ACTIONS.index(PICKUP)), "action index"),
        (lambda m, a: a["transitions"].__setitem__((0, 2), 99), "action index"),
        (lambda m, a: a["transitions"].__setitem__((0, 1), a["transitions"][0, 0]), "self-loop"),
        (lambda m, a: _set(a, "transitions", a["transitions"][:, :2]), r"shape \(k, 3\)"),
        (lambda m, a: a["transition_inferred"].__setitem__(0, 2), "0 or 1"),
        (lambda m, a: _set(a, "transition_inferred", a["transition_inferred"][:-1]), "transition_inferred"),
    ],
)
def test_from_arrays_validation(edit, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        StateGraph.from_arrays(*_broken(edit))


def test_from_arrays_duplicate_transition() -> None:
    def dup(m: dict, a: dict) -> None:
        a["transitions"] = np.concatenate([a["transitions"], a["transitions"][:1]])
        a["transition_inferred"] = np.concatenate([a["transition_inferred"], a["transition_inferred"][:1]])
        m.pop("num_transitions")

    with pytest.raises(ValueError, match="duplicate transition"):
        StateGraph.from_arrays(*_broken(dup))


def test_from_arrays_rejects_non_mapping_meta() -> None:
    _, arrays = rich_graph().to_arrays()
    with pytest.raises(ValueError, match="mapping"):
        StateGraph.from_arrays([1, 2], arrays)


# ---------------------------------------------------------------------------------------------- property
walk_steps = st.lists(
    st.tuples(st.sampled_from(NAVIGATION_ACTIONS), st.booleans(), st.booleans()), max_size=60
)


@settings(max_examples=50, deadline=None)
@given(steps=walk_steps, start=st.sampled_from(all_cells(3)))
def test_random_walk_properties(steps: list[tuple[str, bool, bool]], start: Cell) -> None:
    size = 3
    g = StateGraph()
    cell = start
    sid = g.add_observation(grid_pose(cell), [0], W)
    cell_of = {sid: cell}
    visited = {cell}
    for action, fail, fail_again in steps:
        nxt = grid_step(cell, action, size)
        ok = nxt is not None and not (fail and fail_again)  # ~25% random failures on top of walls
        if ok:
            cell = nxt
        prev = sid
        sid = g.add_observation(grid_pose(cell), [len(visited)], W, action, ok, prev)
        cell_of[sid] = cell
        visited.add(cell)
    assert g.num_states == len(visited) <= len(all_cells(size))
    assert len(set(cell_of.values())) == g.num_states
    assert g.conflicts == 0
    for t in g.transitions():
        assert 0 <= t.source < g.num_states and 0 <= t.target < g.num_states and t.source != t.target
        # Observed and inferred transitions both agree with the deterministic world.
        assert grid_step(cell_of[t.source], t.action, size) == cell_of[t.target]
    dist = g.distances_from(0)
    for goal in range(g.num_states):
        path = g.shortest_path(0, [goal])
        if goal in dist:
            assert path is not None and len(path) == dist[goal] >= grid_distance(cell_of[0], cell_of[goal])
            assert replay(g, 0, path) == goal
        else:
            assert path is None


# ---------------------------------------------------------------------------------------------- floor graph
def _u_turn_trajectory() -> tuple[StateGraph, int, int]:
    """Out along y = 0 (yaw 0), a step to y = 0.25, back along it (yaw 180): (graph, start, end state)."""
    g = StateGraph()
    start = state = g.add_observation(grid_pose((0, 0, 0, 0)), [1], W)
    actions = ["MoveAhead"] * 4 + ["RotateLeft", "MoveAhead", "RotateLeft"] + ["MoveAhead"] * 4
    pose = grid_pose((0, 0, 0, 0))
    for action in actions:
        pose = grid_action_pose(pose, action)
        state = g.add_observation(pose, [], W, action, True, state)
    return g, start, state


def test_floor_graph_takes_the_short_way_over_visited_floor() -> None:
    g, start, end = _u_turn_trajectory()
    assert g.state(end).pose == AgentPose(0.0, 0.25, 180.0, 0.0)
    along = g.shortest_path(end, [start])
    assert along is not None and len(along) == 11  # back along the trajectory, inverses only
    floor = floor_state_graph(g)
    short = floor.shortest_path(end, [start])
    # One step to the agent's left (-y when facing -x), then a half turn.
    assert short is not None and len(short) == 3
    assert replay(floor, end, short) == start


def test_floor_graph_keeps_the_graph_and_adds_only_inferred_grid_steps() -> None:
    g, start, _ = _u_turn_trajectory()
    before = g.to_arrays()
    floor = floor_state_graph(g)
    assert json.dumps(g.to_arrays()[0], sort_keys=True) == json.dumps(before[0], sort_keys=True)  # a copy
    cells = {(s.pose.x, s.pose.y) for s in g.states}
    assert len(cells) == 10
    assert floor.num_states == len(cells) * len(YAWS_DEG) * len(HORIZONS_DEG) * len(STANCES)
    for s in g.states:  # ids, poses and what was seen stay
        assert floor.state(s.id).pose == s.pose and floor.state(s.id).visible == s.visible
    assert floor.start_state == start and floor.conflicts == g.conflicts
    for t in g.transitions():
        assert floor.transition(t.source, t.action) == t
    observed = {(t.source, t.action) for t in g.transitions()}
    for t in floor.transitions():
        assert (t.source, t.action) in observed or t.inferred
        target = floor.state(t.target).pose
        assert grid_action_pose(floor.state(t.source).pose, t.action) == target
        assert (target.x, target.y) in cells  # never onto floor nobody stood on
    new = [s for s in floor.states if s.id >= g.num_states]
    assert all(not s.visible for s in new)


def test_floor_graph_leaves_off_grid_states_alone() -> None:
    g = StateGraph()
    state = g.add_observation(AgentPose(0.13, 0.41, 17.0, 5.0), [1], W)  # a real camera's pose
    g.add_observation(AgentPose(0.6, 0.41, 17.0, 5.0), [2], W, "MoveAhead", True, state)
    floor = floor_state_graph(g)
    assert floor.num_states == 2 and len(floor.transitions()) == len(g.transitions())


def test_floor_graph_refuses_to_grow_past_max_states() -> None:
    g, _, _ = _u_turn_trajectory()  # 10 positions: 320 states in the floor graph
    assert floor_state_graph(g, max_states=320).num_states == 320
    with pytest.raises(ValueError, match="320 states, more than max_states=319"):
        floor_state_graph(g, max_states=319)


# ---------------------------------------------------------------------------------------------- stances
def test_crouch_and_stand_change_only_the_stance_and_fail_when_already_there() -> None:
    standing = AgentPose(0.5, 0.25, 90.0, 30.0)
    crouched = grid_action_pose(standing, "Crouch")
    assert crouched == AgentPose(0.5, 0.25, 90.0, 30.0, crouching=True)
    assert grid_action_pose(crouched, "Crouch") is None and grid_action_pose(standing, "Stand") is None
    assert grid_action_pose(crouched, "Stand") == standing
    assert INVERSE_ACTIONS["Crouch"] == "Stand" and INVERSE_ACTIONS["Stand"] == "Crouch"
    # Moves, turns and looks keep the stance.
    for action in ("MoveAhead", "RotateLeft", "LookDown"):
        moved = grid_action_pose(crouched, action)
        assert moved is not None and moved.crouching


def test_a_crouching_pose_is_another_state_and_survives_the_array_form() -> None:
    g = StateGraph()
    standing = g.add_observation(AgentPose(0.0, 0.0, 0.0, 0.0), [1], W)
    crouched = g.add_observation(
        AgentPose(0.0, 0.0, 0.0, 0.0, True), [2], W, action="Crouch", previous_state=standing
    )
    assert crouched != standing and not poses_equal(g.state(standing).pose, g.state(crouched).pose)
    assert g.successors(standing) == {"Crouch": crouched}
    assert g.successors(crouched) == {"Stand": standing}  # the inverse, inferred
    back = StateGraph.from_arrays(*g.to_arrays())
    assert back.state(crouched).pose.crouching and not back.state(standing).pose.crouching
    assert back.transitions() == g.transitions()


def test_a_version_1_state_graph_still_loads_with_its_action_indices() -> None:
    g = StateGraph()
    a = g.add_observation(AgentPose(0.0, 0.0, 0.0, 0.0), [1], W)
    g.add_observation(AgentPose(0.0, 0.0, 90.0, 0.0), [], W, action="RotateLeft", previous_state=a)
    meta, arrays = g.to_arrays()
    old = [x for x in ACTIONS if x not in ("Crouch", "Stand")]
    rows = arrays["transitions"].copy()
    rows[:, 2] = [old.index(ACTIONS[k]) for k in rows[:, 2]]
    v1 = {**meta, "version": 1, "actions": old}
    back = StateGraph.from_arrays(v1, {**arrays, "poses": arrays["poses"][:, :4], "transitions": rows})
    assert back.transitions() == g.transitions()
    assert not any(s.pose.crouching for s in back.states)
    with pytest.raises(ValueError, match="crouching column"):
        bad = arrays["poses"].copy()
        bad[0, 4] = 0.5
        StateGraph.from_arrays(meta, {**arrays, "poses": bad})
    with pytest.raises(ValueError, match="vocabulary"):
        StateGraph.from_arrays({**meta, "actions": ["Jump"]}, arrays)


def test_the_floor_graph_reaches_a_crouching_pose() -> None:
    g = StateGraph()
    g.add_observation(AgentPose(0.0, 0.0, 0.0, 0.0), [], W)
    floor = floor_state_graph(g)
    assert floor.num_states == len(YAWS_DEG) * len(HORIZONS_DEG) * len(STANCES)
    goal = floor.find_state(AgentPose(0.0, 0.0, 90.0, 30.0, True))
    assert goal is not None
    path = floor.shortest_path(0, [goal])
    assert sorted(path) == ["Crouch", "LookDown", "RotateLeft"]
