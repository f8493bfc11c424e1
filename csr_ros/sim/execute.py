"""The robot's executor: run a rearrangement plan closed loop in the interactive simulator.

`execute_plan` serves the moved objects greedily in the planner's order, replanning from wherever the agent is
when an action fails; `add_views` records, per (fused state, global node), the box that Pickup aims at, and
`add_fallback_views` gives a node none of whose boxes passed the appearance check its most alike one.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from csr_ros.core.geometry import Lifted
from csr_ros.core.planner import plan_rearrangement, states_within_reach
from csr_ros.core.state_graph import StateGraph, floor_state_graph
from csr_ros.core.types import PICKUP, PLACE, AgentPose, Phase
from csr_ros.sim.env import RearrangementEnv

__all__ = [
    "ExecutionResult", "RefusedViews", "ViewIndex", "add_fallback_views", "add_views", "execute_plan",
    "order_views",
]  # fmt: skip


@dataclass
class ExecutionResult:
    """What the agent did with the plan: actions taken, failures, replans, objects picked and placed."""

    actions: int = 0
    failed_actions: int = 0
    replans: int = 0
    picked: int = 0
    placed: int = 0
    gave_up: int = 0
    floor_paths: bool = False  # whether it walked the floor graph (not when asked not to, or too large)
    trace: list[tuple[str, bool]] = field(default_factory=list)
    poses: list[AgentPose] = field(default_factory=list)  # the agent's pose after each action


ViewIndex = dict[tuple[int, int], np.ndarray]  # (fused state, global node) -> the node's box seen from there
# (fused state, global node) -> its most alike box refused for its cosine alone, and that cosine
RefusedViews = dict[tuple[int, int], tuple[np.ndarray, float]]


# A box farther than this from its node's 3D position is another object's, gone into the node in one frame.
VIEW_BOX_TOLERANCE_M = 0.15
# A moved object's Pickup target must look at least this much like the object (object-feature cosine with its
# walkthrough node): box by box the same object scores 0.55-0.95 across the phases (val traces), a touching
# neighbour 0.42 in the case that asked for it (docs/results.md, stop 40).
PICKUP_MIN_SIMILARITY = 0.5


def add_views(
    views: ViewIndex,
    fused: StateGraph,
    pose: AgentPose,
    assignment: np.ndarray,
    boxes: np.ndarray,
    lifted: Lifted | None = None,
    node_positions: dict[int, np.ndarray] | None = None,
    tolerance_m: float = VIEW_BOX_TOLERANCE_M,
    features: np.ndarray | None = None,
    references: dict[int, np.ndarray] | None = None,
    min_similarity: float = PICKUP_MIN_SIMILARITY,
    similarities: dict[tuple[int, int], float] | None = None,
    refused: RefusedViews | None = None,
) -> None:
    """Record one frame's boxes under (the fused state of `pose`, each box's global node); the first sighting
    from a state wins. These are Pickup's targets and what orders the states by view size.

    With the boxes' 3D grounding (`lifted`, room frame) and node_positions (node -> where it is), a box whose
    valid position lies more than tolerance_m from its node's is not recorded: a neighbour's box that went
    into the node in one frame would make Pickup lift the neighbour. A grounding of another length than the
    boxes is not this frame's and is ignored.

    With the boxes' object features (unit rows) and references (node -> the unit object feature of what it
    is, for a moved object its walkthrough node's), a referenced node's box less like its reference than
    min_similarity (cosine) is not recorded either: a node that took in a touching neighbour's boxes must not
    make Pickup lift the neighbour. Features of another length than the boxes, and references of another
    dimension than the features, are ignored. `similarities`, when given, gets the cosine of each recorded
    referenced box (the executor tries the views most like the object first). `refused`, when given, gets the
    most alike box per (state, node) refused for its cosine alone, and only one whose 3D position was checked
    and lies at its node's (`add_fallback_views`)."""
    state = fused.find_state(pose)
    if lifted is not None and len(lifted.valid) != len(boxes):
        lifted = None
    if features is not None and (np.ndim(features) != 2 or len(features) != len(boxes)):
        features = None
    for k, (node, box) in enumerate(zip(np.asarray(assignment).tolist(), boxes, strict=True)):
        where = None if node_positions is None else node_positions.get(node)
        reference = None if references is None or features is None else references.get(node)
        placed = lifted is not None and where is not None and bool(lifted.valid[k])
        if (
            placed
            and float(np.linalg.norm(lifted.positions[k] - np.asarray(where, np.float64))) > tolerance_m
        ):
            continue
        cosine = None
        if reference is not None and np.shape(reference) == features[k].shape:
            cosine = float(np.dot(features[k], reference))
            if not cosine >= min_similarity:  # NaN too
                key = (state, node)
                if refused is not None and placed and math.isfinite(cosine):
                    if cosine > refused.get(key, (None, -math.inf))[1]:
                        refused[key] = (box, cosine)
                continue
        if (state, node) not in views:
            views[(state, node)] = box
            if cosine is not None and similarities is not None:
                similarities[(state, node)] = cosine


def add_fallback_views(
    views: ViewIndex, refused: RefusedViews, similarities: dict[tuple[int, int], float] | None = None
) -> list[int]:
    """For each node none of whose boxes passed the appearance check, its most alike refused box (`add_views`,
    at its node's 3D position) as its one Pickup target: better a try than giving the object up. A view from
    another height can score under the check (a capsule seen crouched in the walkthrough and standing in the
    unshuffle: 0.47, stop 41). Its cosine goes into `similarities`. Returns the nodes that got one."""
    have = {node for _, node in views}
    best: dict[int, tuple[int, int]] = {}
    for key, (_, cosine) in refused.items():
        node = key[1]
        if node not in have and (node not in best or cosine > refused[best[node]][1]):
            best[node] = key
    for key in best.values():
        views[key] = refused[key][0]
        if similarities is not None:
            similarities[key] = refused[key][1]
    return sorted(best)


def order_views(
    states: Sequence[int],
    node: int,
    near: set[int],
    boxes: ViewIndex,
    similarities: dict[tuple[int, int], float] | None = None,
) -> list[int]:
    """The order in which the executor tries the states that saw `node`: the states with a recorded box (a
    Pickup target) first, those in `near` (within reach) first among them; then, with similarities, the
    views whose box looks most like the object; then the larger boxes."""

    def area(s: int) -> float:
        b = boxes.get((s, node))
        return 0.0 if b is None else float((b[2] - b[0]) * (b[3] - b[1]))

    similar = similarities or {}
    return sorted(
        states,
        key=lambda s: ((s, node) not in boxes, s not in near, -similar.get((s, node), -math.inf), -area(s)),
    )


def execute_plan(
    env: RearrangementEnv,
    fused: StateGraph,
    moved: Sequence[tuple[int, int]],
    pickup_boxes: ViewIndex,
    place_boxes: ViewIndex | None = None,
    max_actions: int = 500,
    max_replans: int = 5,
    tries_per_object: int = 3,
    pickup_positions: dict[int, np.ndarray] | None = None,
    place_positions: dict[int, np.ndarray] | None = None,
    place_by_view: bool = True,
    floor_paths: bool = True,
    pickup_similarities: dict[tuple[int, int], float] | None = None,
) -> ExecutionResult:
    """Run the rearrangement plan closed loop in `env`, from the agent's current pose.

    Objects are served greedily as `plan_rearrangement` orders them, replanned from wherever the agent is.
    A failed move is replanned from the state the agent is in. Pickup and Place are tried from the states
    that saw the object largest first (nearest: Pickup reaches 1.5 m, Place snaps within 1.5 m of the goal),
    up to tries_per_object states each. pickup_boxes[(fused state, unshuffle node)] is the node's box in the
    frame seen from that state (Pickup's target); place_boxes the same for walkthrough nodes. With 3D
    positions (unshuffle node -> where it is, walkthrough node -> where it belongs), the states within reach
    of the position come first. With place_by_view, a Place goes to the nearest states (by path) of the
    whole fused graph from which the walkthrough position is in view and within reach (env.place_in_view,
    the agent's camera model), then to the states that saw the node as before: a state that saw the
    walkthrough node may face away from where it stood (a box of another object put in that node), and a
    Place that does not snap drops the object where the agent looks. With floor_paths, the agent walks the
    shortest paths over the floor it has stood on (floor_state_graph: every pose there, not only the ones
    the trajectories took) and those poses are Place viewpoints too; without, it retraces the trajectories.
    pickup_similarities[(fused state, unshuffle node)] (`add_views`): among the states within reach, those
    whose box looks most like the object come first, then the larger (a box that also covers a neighbour is
    the larger, and Pickup lifts whichever covers more of it).
    """
    result = ExecutionResult()
    if floor_paths:
        try:
            fused = floor_state_graph(fused)  # the ids of the fused states, which the view indices use, stay
            result.floor_paths = True
        except ValueError:
            pass  # a graph too large to complete (a hostile one): along the trajectories
    place_boxes = place_boxes or {}
    pickup_positions = pickup_positions or {}
    place_positions = place_positions or {}

    def by_view_size(node: int, phase: Phase, boxes: dict[tuple[int, int], np.ndarray]) -> list[int]:
        positions = pickup_positions if phase == Phase.UNSHUFFLE else place_positions
        seeing = fused.states_seeing(node, phase)
        near = set(states_within_reach(fused, seeing, positions.get(node), 1.5))
        return order_views(
            seeing, node, near, boxes, pickup_similarities if phase == Phase.UNSHUFFLE else None
        )

    def place_goals(node: int) -> list[list[int]]:
        """The goal sets tried in turn for a Place: every state that views the place (go_to takes the
        nearest), then the states that saw the node, one at a time."""
        seeing = [[s] for s in by_view_size(node, Phase.WALKTHROUGH, place_boxes)[:tries_per_object]]
        position = place_positions.get(node)
        if not place_by_view or position is None:
            return seeing
        viewing = [s.id for s in fused.states if env.place_in_view(s.pose, position)]
        return ([viewing] if viewing else []) + seeing

    def act(action: str, target: np.ndarray | None = None) -> bool:
        if result.actions >= max_actions:
            return False
        obs = env.step(action, target)
        result.actions += 1
        result.failed_actions += not obs.action_success
        result.trace.append((action, obs.action_success))
        result.poses.append(obs.pose)
        return obs.action_success

    def here() -> int | None:
        return fused.find_state(env.pose)

    def go_to(goals: list[int]) -> int | None:
        """Walk to the nearest goal state, replanning after a failed move; the state reached or None."""
        for _ in range(max_replans + 1):
            start = here()
            found = None if start is None else fused.shortest_path_states(start, goals)
            if found is None:
                return None
            ok = True
            for action in found[0]:
                if result.actions >= max_actions:
                    return None
                if not act(action):
                    ok = False
                    break
            if ok:
                return here()
            result.replans += 1
        return None

    remaining = list(moved)
    while remaining and result.actions < max_actions:
        start = here()
        if start is None:  # off the state graph (should not happen: recoveries are undone)
            result.gave_up += len(remaining)
            break
        plan = plan_rearrangement(
            fused, remaining, start, pickup_positions, place_positions, floor_paths=False
        )  # fused is a floor graph already when floor_paths
        nxt = next((o for o in plan.objects if o.reachable), None)
        if nxt is None:
            result.gave_up += len(remaining)
            break
        pair = (nxt.walkthrough_node, nxt.unshuffle_node)
        remaining.remove(pair)
        picked = False
        # The planner's pickup state is the one it proved can reach a place state: try it if the others fail.
        goals = by_view_size(nxt.unshuffle_node, Phase.UNSHUFFLE, pickup_boxes)[:tries_per_object]
        if nxt.pickup_state is not None and nxt.pickup_state not in goals:
            goals.append(nxt.pickup_state)
        for goal in goals:
            state = go_to([goal])
            if state is None:
                continue
            box = pickup_boxes.get((state, nxt.unshuffle_node))
            if box is not None and act(PICKUP, box):
                picked = True
                break
        if not picked:
            result.gave_up += 1
            continue
        result.picked += 1
        placed = False
        for goals in place_goals(nxt.walkthrough_node):
            if go_to(goals) is not None and act(PLACE):
                placed = True
                break
        # Put it down near where the agent stands rather than hold it forever: look down, turn, retry; then
        # undo the turns, so the agent is back on a state of the graph for the next object.
        undo: list[str] = []
        for recover, inverse in (("LookDown", "LookUp"), *[("RotateLeft", "RotateRight")] * 3):
            if placed or result.actions >= max_actions:
                break
            if act(PLACE):
                placed = True
            elif act(recover):
                undo.append(inverse)
                placed = act(PLACE)
        for inverse in reversed(undo):
            act(inverse)
        result.placed += placed
    return result
