"""Agent trajectories: the coverage explorer, the paper's heuristic (GT-T) trajectory, random-pose captures.

All of them are open-loop action lists: the grid world is deterministic, so a list planned on the navigator
replays exactly in the simulator.

- `coverage_trajectory` uses no object ground truth. It knows what a robot with a floor plan knows: the free
  floor and the receptacles' footprints and surface heights. It visits viewpoints that face receptacles, one
  per receptacle first (nearest first), then the other sides, and looks at each support surface (shelf levels
  included) by choosing the horizon, until the step budget (default 150) is spent. A random walk on a 0.25 m
  grid sees 0.2-1 objects per frame; this sees several.
- `heuristic_trajectory` is the "GT-T" ablation of the paper's appendix: it uses the ground truth to visit the
  grid cells nearest the shuffled objects (their walkthrough and unshuffle places) in greedy nearest-first
  order, and the unshuffle phase visits them in the reverse of the walkthrough order (or in the same order).
- `random_poses` draws poses for training captures (the paper uses 20 per configuration).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from csr_ros.core.types import NAVIGATION_ACTIONS, AgentPose, Phase
from csr_ros.sim.agent import GRID_STEP, HORIZONS, YAWS, GridNavigator
from csr_ros.sim.episode import Episode
from csr_ros.sim.room_spec import ReceptacleSpec
from csr_ros.sim.types import Observation

if TYPE_CHECKING:
    from csr_ros.sim.env import RearrangementEnv

DEFAULT_STEP_BUDGET = 150
EYE_HEIGHT = 1.5
# Viewing distance band for a viewpoint, metres from the target (footprint edge or object).
VIEW_DISTANCE = (0.5, 1.75)
PREFERRED_DISTANCE = 1.0
OBJECT_VIEW_DISTANCE = 0.75

VISIBILITY_CANDIDATES = 40

PoseKey = tuple[int, int, int, int]  # grid i, grid j, yaw (deg), horizon (deg)


@dataclass(frozen=True)
class Viewpoint:
    """A place to look from: grid pose (x, y, yaw) and the horizons to look at there, in order."""

    x: float
    y: float
    yaw_deg: int
    horizons: tuple[int, ...]
    target: int  # index of the receptacle or object it looks at

    @property
    def key(self) -> PoseKey:
        """The grid pose of arrival: position, yaw and the first horizon."""
        return (round(self.x / GRID_STEP), round(self.y / GRID_STEP), self.yaw_deg, self.horizons[0])


# (viewpoint, target index) -> the viewpoint with a horizon from which the target is seen, or None.
VisibilityOracle = Callable[[Viewpoint, int], "Viewpoint | None"]


def _key(pose: AgentPose) -> PoseKey:
    return (
        round(pose.x / GRID_STEP),
        round(pose.y / GRID_STEP),
        int(round(pose.yaw_deg)) % 360,
        int(round(pose.horizon_deg)),
    )


def _pose(key: PoseKey) -> AgentPose:
    return AgentPose(key[0] * GRID_STEP, key[1] * GRID_STEP, float(key[2]), float(key[3]))


class PoseGraph:
    """Every grid pose of a navigator and its successful action transitions, built once per room."""

    def __init__(self, navigator: GridNavigator) -> None:
        self.navigator = navigator
        self._successors: dict[PoseKey, list[tuple[str, PoseKey]]] = {}

    def successors(self, key: PoseKey) -> list[tuple[str, PoseKey]]:
        found = self._successors.get(key)
        if found is None:
            pose = _pose(key)
            found = []
            for action in NAVIGATION_ACTIONS:
                nxt, ok = self.navigator.step(pose, action)
                if ok:
                    found.append((action, _key(nxt)))
            self._successors[key] = found
        return found

    def bfs_from(self, start: AgentPose) -> dict[PoseKey, tuple[PoseKey | None, str]]:
        """Shortest action paths from `start` to every reachable pose: pose -> (previous pose, action)."""
        if not self.navigator.is_valid_pose(start):
            raise ValueError(f"start pose {start} is not a free grid pose")
        first = _key(start)
        parents: dict[PoseKey, tuple[PoseKey | None, str]] = {first: (None, "")}
        queue = deque([first])
        while queue:
            key = queue.popleft()
            for action, nkey in self.successors(key):
                if nkey not in parents:
                    parents[nkey] = (key, action)
                    queue.append(nkey)
        return parents


def _path_to(parents: dict[PoseKey, tuple[PoseKey | None, str]], goal: PoseKey) -> list[str]:
    actions: list[str] = []
    key: PoseKey | None = goal
    while key is not None:
        prev, action = parents[key]
        if prev is not None:
            actions.append(action)
        key = prev
    return actions[::-1]


def _yaw_towards(dx: float, dy: float) -> int:
    bearing = math.degrees(math.atan2(dy, dx)) % 360
    return min(YAWS, key=lambda y: abs((bearing - y + 180) % 360 - 180))


def _horizon_towards(distance: float, height: float) -> int:
    # Horizon is positive looking down; pick the allowed step nearest to the direction of the target.
    angle = math.degrees(math.atan2(EYE_HEIGHT - height, max(distance, 1e-6)))
    return min(HORIZONS, key=lambda h: abs(h - angle))


def _rect_distance(x: float, y: float, rect: Sequence[float]) -> tuple[float, float, float]:
    """Distance from (x, y) to a rectangle and the vector to its nearest point."""
    nx = min(max(x, rect[0]), rect[2])
    ny = min(max(y, rect[1]), rect[3])
    return math.hypot(nx - x, ny - y), nx - x, ny - y


def receptacle_viewpoints(
    positions: Iterable[tuple[float, float]], receptacles: Sequence[ReceptacleSpec]
) -> list[list[Viewpoint]]:
    """Per receptacle, up to one viewpoint per side (yaw), best first; each looks at every surface level."""
    cells = list(positions)
    result: list[list[Viewpoint]] = []
    for index, rec in enumerate(receptacles):
        best: dict[int, tuple[float, Viewpoint]] = {}
        for x, y in cells:
            dist, dx, dy = _rect_distance(x, y, rec.footprint)
            if not VIEW_DISTANCE[0] <= dist <= VIEW_DISTANCE[1]:
                continue
            cx, cy = (rec.footprint[0] + rec.footprint[2]) / 2, (rec.footprint[1] + rec.footprint[3]) / 2
            yaw = _yaw_towards(cx - x, cy - y)
            off_axis = abs((math.degrees(math.atan2(cy - y, cx - x)) - yaw + 180) % 360 - 180)
            score = abs(dist - PREFERRED_DISTANCE) + off_axis / 90.0
            horizons = sorted(
                {_horizon_towards(max(_rect_distance(x, y, s.rect)[0], 0.3), s.z) for s in rec.surfaces}
                or {30}
            )
            view = Viewpoint(x, y, yaw, tuple(horizons), index)
            if yaw not in best or score < best[yaw][0]:
                best[yaw] = (score, view)
        result.append([v for _, v in sorted(best.values(), key=lambda sv: (sv[0], sv[1].yaw_deg))])
    return result


def _tour(
    graph: PoseGraph,
    start: AgentPose,
    rounds: Sequence[Sequence[Viewpoint]],
    budget: int | None,
) -> list[str]:
    """Visit viewpoints round by round (nearest first within a round), sweeping the horizons at each one."""
    actions: list[str] = []
    pose = start
    for group in rounds:
        pending = list(group)
        while pending:
            if budget is not None and len(actions) >= budget:
                return actions[:budget]
            parents = graph.bfs_from(pose)
            reachable = [v for v in pending if v.key in parents]
            if not reachable:
                break
            costs = [len(_path_to(parents, v.key)) for v in reachable]
            choice = reachable[int(np.argmin(costs))]
            pending.remove(choice)
            actions += _path_to(parents, choice.key)
            horizon = choice.horizons[0]
            for h in choice.horizons[1:]:
                step = "LookDown" if h > horizon else "LookUp"
                actions += [step] * (abs(h - horizon) // 30)
                horizon = h
            pose = AgentPose(choice.x, choice.y, float(choice.yaw_deg), float(horizon))
    return actions if budget is None else actions[:budget]


def coverage_trajectory(
    navigator: GridNavigator, start: AgentPose, budget: int = DEFAULT_STEP_BUDGET
) -> list[str]:
    """Actions of the coverage explorer (no object ground truth), at most `budget` of them."""
    if budget < 0:
        raise ValueError(f"budget must be >= 0, got {budget}")
    positions = navigator.reachable_positions((start.x, start.y))
    per_receptacle = receptacle_viewpoints(positions, navigator.spec.receptacles)
    first_round = [views[0] for views in per_receptacle if views]
    second_round = [v for views in per_receptacle for v in views[1:]]
    return _tour(PoseGraph(navigator), start, [first_round, second_round], budget)


def object_viewpoints(
    positions: Sequence[tuple[float, float]], target: np.ndarray, index: int
) -> list[Viewpoint]:
    """Reachable grid cells facing a 3D point, best first: about OBJECT_VIEW_DISTANCE away and facing it."""
    scored: list[tuple[float, Viewpoint]] = []
    for x, y in positions:
        dx, dy = float(target[0]) - x, float(target[1]) - y
        dist = math.hypot(dx, dy)
        if dist < 0.3:  # the object is under the agent's feet: it cannot be seen from there
            continue
        yaw = _yaw_towards(dx, dy)
        off_axis = abs((math.degrees(math.atan2(dy, dx)) - yaw + 180) % 360 - 180)
        # Much closer than OBJECT_VIEW_DISTANCE the camera looks down on the receptacle and shelf boards
        # hide the object; farther, it gets small.
        score = abs(dist - OBJECT_VIEW_DISTANCE) + off_axis / 90.0
        scored.append((score, Viewpoint(x, y, yaw, (_horizon_towards(dist, float(target[2])),), index)))
    scored.sort(key=lambda sv: (sv[0], sv[1].x, sv[1].y, sv[1].yaw_deg))
    return [v for _, v in scored]


def heuristic_targets(episode: Episode) -> list[np.ndarray]:
    """Where the shuffled objects are in both configurations (3D positions): target 2k is shuffled object k
    at its walkthrough place, target 2k + 1 at its unshuffle place."""
    targets = []
    for inst in episode.shuffled:
        record = episode.objects[inst]
        for phase_key in ("walkthrough", "unshuffle"):
            targets.append(np.asarray(record[phase_key]["pose"]["position"], dtype=float))
    return targets


def heuristic_viewpoints(
    navigator: GridNavigator, episode: Episode, can_see: VisibilityOracle | None = None
) -> tuple[PoseGraph, list[Viewpoint]]:
    """The GT-T viewpoints in walkthrough order: greedy nearest-first from the start over the cells nearest
    the shuffled objects' walkthrough and unshuffle places (targets with no reachable cell are skipped).

    With `can_see` (ground truth, as this ablation allows), each place gets the nearest of the first
    VISIBILITY_CANDIDATES cells from which the object is actually visible there (at the horizon that sees
    it), else the nearest cell.
    """
    start = episode.start_pose
    positions = navigator.reachable_positions((start.x, start.y))
    pending = []
    for index, target in enumerate(heuristic_targets(episode)):
        candidates = object_viewpoints(positions, target, index)
        if not candidates:
            continue
        chosen = candidates[0]
        if can_see is not None:
            seeing = (can_see(v, index) for v in candidates[:VISIBILITY_CANDIDATES])
            chosen = next((v for v in seeing if v is not None), chosen)
        pending.append(chosen)
    graph = PoseGraph(navigator)
    order: list[Viewpoint] = []
    pose = start
    while pending:
        parents = graph.bfs_from(pose)
        keyed = [(len(_path_to(parents, v.key)), i) for i, v in enumerate(pending) if v.key in parents]
        if not keyed:
            break
        choice = pending.pop(min(keyed)[1])
        order.append(choice)
        pose = AgentPose(choice.x, choice.y, float(choice.yaw_deg), float(choice.horizons[0]))
    return graph, order


def heuristic_trajectory(
    navigator: GridNavigator,
    episode: Episode,
    phase: Phase,
    budget: int | None = DEFAULT_STEP_BUDGET,
    can_see: VisibilityOracle | None = None,
    reverse_unshuffle: bool = True,
) -> list[str]:
    """The GT-T trajectory: shuffled objects' places nearest-first; the unshuffle visits them reversed unless
    reverse_unshuffle is False (then both phases take the same views, as the coverage explorer does)."""
    graph, order = heuristic_viewpoints(navigator, episode, can_see)
    if Phase(phase) == Phase.UNSHUFFLE and reverse_unshuffle:
        order.reverse()
    return _tour(graph, episode.start_pose, [[v] for v in order], budget)


def random_poses(
    navigator: GridNavigator, start: AgentPose, rng: np.random.Generator, count: int = 20
) -> list[AgentPose]:
    """`count` distinct random reachable poses (random cell, yaw and a horizon of 0, 30 or 60 degrees)."""
    if count < 0:
        raise ValueError(f"count must be >= 0, got {count}")
    positions = navigator.reachable_positions((start.x, start.y))
    if not positions:
        raise ValueError(f"start pose {start} is not on a free grid cell")
    poses: list[AgentPose] = []
    seen: set[PoseKey] = set()
    limit = len(positions) * len(YAWS) * 3
    while len(poses) < min(count, limit):
        x, y = positions[int(rng.integers(len(positions)))]
        pose = AgentPose(x, y, float(YAWS[int(rng.integers(4))]), float((0, 30, 60)[int(rng.integers(3))]))
        if _key(pose) not in seen:
            seen.add(_key(pose))
            poses.append(pose)
    return poses


def visibility_oracle(env: RearrangementEnv, episode: Episode) -> VisibilityOracle:
    """A `can_see` for the heuristic: renders the viewpoint in the configuration where the target object is
    at that place. It changes the environment's state: reset it before running a trajectory."""

    def can_see(view: Viewpoint, target_index: int) -> Viewpoint | None:
        phase = Phase.WALKTHROUGH if target_index % 2 == 0 else Phase.UNSHUFFLE
        if env.phase != phase or env.episode is not episode:
            env.reset(episode, phase)
        first = view.horizons[0]
        for horizon in sorted(HORIZONS, key=lambda h: (abs(h - first), h)):
            obs = env.set_agent_pose(AgentPose(view.x, view.y, float(view.yaw_deg), float(horizon)))
            if episode.shuffled[target_index // 2] in obs.instance_ids:
                return Viewpoint(view.x, view.y, view.yaw_deg, (horizon,), view.target)
        return None

    return can_see


def run_actions(env: RearrangementEnv, actions: Sequence[str]) -> list[Observation]:
    """Step an already reset environment through `actions`; returns the observations after each step."""
    return [env.step(action) for action in actions]
