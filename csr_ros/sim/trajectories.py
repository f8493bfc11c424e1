"""Agent trajectories: the coverage explorer, the paper's heuristic (GT-T) trajectory, random-pose captures.

All of them are open-loop action lists: the grid world is deterministic, so a list planned on the navigator
replays exactly in the simulator.

- `coverage_trajectory` uses no object ground truth. It knows what a robot with a floor plan knows: the free
  floor and the receptacles' footprints and surface heights. It samples points 0.1 m apart on every support
  surface (shelf levels included) and plans greedy next-best views over all reachable grid poses (cell x
  stance x yaw x horizon): a pose covers a point inside its camera frustum (90 degree field of view, eye at
  EYE_HEIGHT standing, CROUCH_DROP_M lower crouching; a crouching pose covers only points that no standing
  pose covers, on surfaces at least CROUCH_MIN_EYE_ABOVE_SURFACE below its eye) within MAX_VIEW_RANGE, unless
  another receptacle (a solid box up to its top surface) is in between or, for a point under a shelf board,
  the line of sight does not pass through the shelf's open front below the board. The next view maximises
  newly covered points / (shortest action path + COVERAGE_COST_BIAS); every pose along the path counts. When
  everything reachable has been covered, a second round looks at each point from the sides (+-x, +-y) it was
  not yet seen from (places that objects hid), until the step budget (default 150) is spent. Planning takes
  about 1-2 s a room on the AMD EPYC (0.3 s before the stances). A random walk on a 0.25 m grid sees 0.2-1
  objects per frame; this sees several.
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
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path

from csr_ros.core.types import NAVIGATION_ACTIONS, STANCES, AgentPose, Phase, eye_height_m
from csr_ros.sim.agent import GRID_STEP, HORIZONS, YAWS, GridNavigator
from csr_ros.sim.episode import Episode
from csr_ros.sim.room_spec import ReceptacleSpec
from csr_ros.sim.types import Observation

if TYPE_CHECKING:
    from csr_ros.sim.env import RearrangementEnv

DEFAULT_STEP_BUDGET = 150
EYE_HEIGHT = 1.5  # standing; RearrangementEnv's default
# Viewing distance band for a viewpoint, metres from the target (footprint edge or object).
VIEW_DISTANCE = (0.5, 1.75)
PREFERRED_DISTANCE = 1.0
OBJECT_VIEW_DISTANCE = 0.75

VISIBILITY_CANDIDATES = 40

# The coverage explorer's surface-coverage model.
FOV_DEG = 90.0  # the agent camera's field of view (square image), as RearrangementEnv's default
FRUSTUM_MARGIN = 0.8  # a surface point counts as in view inside this fraction of the half field of view
SURFACE_SPACING = 0.1  # metres between sample points on a support surface
SURFACE_INSET = 0.05  # sample points keep this far from a surface's edges (objects sit inside)
SURFACE_LIFT = 0.05  # sample points are this high above their surface (about half an object's height)
MAX_VIEW_RANGE = 1.25  # metres from the eye; farther, a typical object's box is near the 0.4 % cut
COVERAGE_COST_BIAS = 2.0  # the next view maximises newly covered points / (path length + this)
# A crouching eye covers only surfaces at least this far below it. Crouching is for looking under shelf
# boards; level with a table top the objects on it hide each other and its edge hides most of them.
CROUCH_MIN_EYE_ABOVE_SURFACE = 0.25

PoseKey = tuple[int, int, int, int, bool]  # grid i, grid j, yaw (deg), horizon (deg), crouching


@dataclass(frozen=True)
class Viewpoint:
    """A place to look from: grid pose (x, y, yaw) and the horizons to look at there, in order."""

    x: float
    y: float
    yaw_deg: int
    horizons: tuple[int, ...]
    target: int  # index of the receptacle or object it looks at
    crouching: bool = False

    @property
    def key(self) -> PoseKey:
        """The grid pose of arrival: position, yaw, the first horizon and the stance."""
        i, j = round(self.x / GRID_STEP), round(self.y / GRID_STEP)
        return (i, j, self.yaw_deg, self.horizons[0], self.crouching)


# (viewpoint, target index) -> the viewpoint with a horizon from which the target is seen, or None.
VisibilityOracle = Callable[[Viewpoint, int], "Viewpoint | None"]


def _key(pose: AgentPose) -> PoseKey:
    return (
        round(pose.x / GRID_STEP),
        round(pose.y / GRID_STEP),
        int(round(pose.yaw_deg)) % 360,
        int(round(pose.horizon_deg)),
        pose.crouching,
    )


def _pose(key: PoseKey) -> AgentPose:
    return AgentPose(key[0] * GRID_STEP, key[1] * GRID_STEP, float(key[2]), float(key[3]), key[4])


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
            pose = AgentPose(choice.x, choice.y, float(choice.yaw_deg), float(horizon), choice.crouching)
    return actions if budget is None else actions[:budget]


@dataclass(frozen=True)
class SurfacePoints:
    """Sample points on every support surface of a room and what the occlusion test needs of each."""

    points: np.ndarray  # (n, 3) in the room frame
    receptacle: np.ndarray  # (n,) index of the receptacle the point lies on
    rect: np.ndarray  # (n, 4) the rect of its surface
    ceiling: np.ndarray  # (n,) height of the board above its surface (inf when open above)
    front: np.ndarray  # (n,) the receptacle's open side: 0 +x, 1 +y, 2 -x, 3 -y


def _axis_samples(lo: float, hi: float, spacing: float) -> np.ndarray:
    lo_in, hi_in = lo + SURFACE_INSET, hi - SURFACE_INSET
    if hi_in <= lo_in:
        return np.array([(lo + hi) / 2])
    count = int(math.floor((hi_in - lo_in) / spacing + 1e-9)) + 1
    return np.linspace(lo_in, hi_in, count) if count > 1 else np.array([(lo + hi) / 2])


def surface_points(receptacles: Sequence[ReceptacleSpec], spacing: float = SURFACE_SPACING) -> SurfacePoints:
    """A grid of points about `spacing` apart on each support surface (rect at height z), lifted by
    SURFACE_LIFT; the floor plan's only say on where objects can be."""
    parts: list[tuple[np.ndarray, int, tuple[float, ...], float, int]] = []
    for index, rec in enumerate(receptacles):
        front = (int(round(rec.yaw_deg / 90.0)) + 1) % 4  # a body's open side is its +y (shelf backs: -y)
        for s in rec.surfaces:
            gx, gy = np.meshgrid(
                _axis_samples(s.rect[0], s.rect[2], spacing),
                _axis_samples(s.rect[1], s.rect[3], spacing),
                indexing="ij",
            )
            xyz = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, s.z + SURFACE_LIFT)], axis=1)
            parts.append((xyz, index, tuple(s.rect), s.z + s.clearance, front))
    if not parts:
        return SurfacePoints(
            np.zeros((0, 3)), np.zeros(0, int), np.zeros((0, 4)), np.zeros(0), np.zeros(0, int)
        )
    counts = [len(p[0]) for p in parts]
    return SurfacePoints(
        points=np.concatenate([p[0] for p in parts]),
        receptacle=np.repeat([p[1] for p in parts], counts),
        rect=np.repeat(np.array([p[2] for p in parts], float), counts, axis=0),
        ceiling=np.repeat([p[3] for p in parts], counts).astype(float),
        front=np.repeat([p[4] for p in parts], counts),
    )


def _line_of_sight(
    eyes: np.ndarray, surface: SurfacePoints, receptacles: Sequence[ReceptacleSpec]
) -> np.ndarray:
    """(cells, points) bool: the point is within MAX_VIEW_RANGE of the eye and no receptacle is in between.

    Other receptacles block as solid boxes (footprint up to their highest surface); a point under a board
    (finite clearance) is seen only through its receptacle's open front, below the board."""
    pts = surface.points
    d = eyes[:, None, :] - pts[None, :, :]  # from the point to the eye
    visible = np.linalg.norm(d, axis=2) <= MAX_VIEW_RANGE
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        for k, rec in enumerate(receptacles):
            top = max((s.z for s in rec.surfaces), default=0.0)
            lo = np.array([rec.footprint[0] + 0.02, rec.footprint[1] + 0.02, 0.0])
            hi = np.array([rec.footprint[2] - 0.02, rec.footprint[3] - 0.02, top])
            t1 = (lo[None, None, :] - pts[None, :, :]) * inv
            t2 = (hi[None, None, :] - pts[None, :, :]) * inv
            t1 = np.where(np.isnan(t1), -np.inf, t1)
            t2 = np.where(np.isnan(t2), np.inf, t2)
            t_in = np.minimum(t1, t2).max(axis=2)
            t_out = np.maximum(t1, t2).min(axis=2)
            hit = (t_out > np.maximum(t_in, 0.0)) & (t_in < 1.0)
            visible &= ~hit | (surface.receptacle == k)[None, :]
        shelved = np.isfinite(surface.ceiling)
        if shelved.any():
            p, dd = pts[shelved], d[:, shelved, :]
            rect = surface.rect[shelved]
            tx = np.where(
                dd[..., 0] > 0, (rect[:, 2] - p[:, 0]) / dd[..., 0], (rect[:, 0] - p[:, 0]) / dd[..., 0]
            )
            ty = np.where(
                dd[..., 1] > 0, (rect[:, 3] - p[:, 1]) / dd[..., 1], (rect[:, 1] - p[:, 1]) / dd[..., 1]
            )
            tx = np.where(np.isfinite(tx), tx, np.inf)
            ty = np.where(np.isfinite(ty), ty, np.inf)
            face = np.where(tx < ty, np.where(dd[..., 0] > 0, 0, 2), np.where(dd[..., 1] > 0, 1, 3))
            height = p[:, 2] + np.minimum(np.minimum(tx, ty), 1.0) * dd[..., 2]
            through_front = (face == surface.front[shelved]) & (height < surface.ceiling[shelved] - 0.02)
            visible[:, shelved] &= through_front
    return visible


class CoverageModel:
    """Every reachable grid pose, the surface points its camera frustum covers, and its action transitions.

    Poses are indexed ((cell * 2 + stance) * 4 + yaw index) * 4 + horizon index over the cells reachable
    from `start` (stance: STANCES.index(crouching))."""

    def __init__(self, navigator: GridNavigator, start: tuple[float, float]) -> None:
        self.cells = np.asarray(navigator.reachable_positions(start), float).reshape(-1, 2)
        self.surface = surface_points(navigator.spec.receptacles)
        n_cells = len(self.cells)
        limit = FRUSTUM_MARGIN * math.tan(math.radians(FOV_DEG) / 2)
        shape = (n_cells, len(STANCES), len(YAWS), len(HORIZONS), len(self.surface.points))
        covers = np.zeros(shape, bool)
        for si, crouching in enumerate(STANCES):
            eye = eye_height_m(crouching, EYE_HEIGHT)
            eyes = np.column_stack([self.cells, np.full(n_cells, eye)])
            sight = _line_of_sight(eyes, self.surface, navigator.spec.receptacles)
            if crouching:
                surface_z = self.surface.points[:, 2] - SURFACE_LIFT
                sight &= (eye >= surface_z + CROUCH_MIN_EYE_ABOVE_SURFACE)[None, :]
            rel = self.surface.points[None, :, :] - eyes[:, None, :]
            for yi, yaw in enumerate(YAWS):
                for hi, horizon in enumerate(HORIZONS):
                    y, p = math.radians(yaw), math.radians(horizon)
                    fwd = np.array([math.cos(p) * math.cos(y), math.cos(p) * math.sin(y), -math.sin(p)])
                    right = np.array([math.sin(y), -math.cos(y), 0.0])
                    up = np.cross(right, fwd)
                    zc = rel @ fwd
                    covers[:, si, yi, hi] = (
                        sight
                        & (zc > 0.05)
                        & (np.abs(rel @ right) <= limit * zc)
                        & (np.abs(rel @ up) <= limit * zc)
                    )
        # Crouching is for what no standing pose sees: the detector and the encoder learnt from standing
        # views, and every crouched frame is one the map gets from an unfamiliar height.
        standing, crouching = STANCES.index(False), STANCES.index(True)
        covers[:, crouching] &= ~covers[:, standing].any(axis=(0, 1, 2))
        per_cell = len(STANCES) * len(YAWS) * len(HORIZONS)
        self.covers = covers.reshape(n_cells * per_cell, -1)
        # The side (0 +x, 1 +y, 2 -x, 3 -y) each point is seen from, per pose (the stance does not change it).
        rel = self.surface.points[None, :, :2] - self.cells[:, None, :]
        bearing = np.arctan2(-rel[..., 1], -rel[..., 0])
        side = (np.floor((bearing + math.pi / 4) / (math.pi / 2)) % 4).astype(np.int8)
        self.side = np.repeat(side, per_cell, axis=0)
        self._build_graph(navigator)

    def _build_graph(self, navigator: GridNavigator) -> None:
        """The poses' action transitions, as the navigator takes them (`PoseGraph.successors`)."""
        index = {(round(x / GRID_STEP), round(y / GRID_STEP)): c for c, (x, y) in enumerate(self.cells)}
        transitions = PoseGraph(navigator)
        src, dst, act = [], [], []
        for (i, j), c in index.items():
            for crouching in STANCES:
                for yaw in YAWS:
                    for horizon in HORIZONS:
                        key = (i, j, yaw, horizon, crouching)
                        for action, nkey in transitions.successors(key):
                            src.append(self._index(c, key))
                            dst.append(self._index(index[nkey[:2]], nkey))
                            act.append(action)
        size = len(self.cells) * len(STANCES) * len(YAWS) * len(HORIZONS)
        self.graph = csr_matrix((np.ones(len(src)), (src, dst)), shape=(size, size))
        self.action = dict(zip(zip(src, dst, strict=True), act, strict=True))
        self.cell_index = index

    @staticmethod
    def _index(cell: int, key: PoseKey) -> int:
        stance = cell * len(STANCES) + STANCES.index(key[4])
        return (stance * len(YAWS) + YAWS.index(key[2])) * len(HORIZONS) + HORIZONS.index(key[3])

    def pose_index(self, pose: AgentPose) -> int | None:
        c = self.cell_index.get((round(pose.x / GRID_STEP), round(pose.y / GRID_STEP)))
        key = _key(pose)
        if c is None or key[2] not in YAWS or key[3] not in HORIZONS:
            return None
        return self._index(c, key)

    def path(self, source: int) -> tuple[np.ndarray, np.ndarray]:
        """Shortest action counts from `source` to every pose (inf when unreachable) and BFS predecessors."""
        dist, pred = shortest_path(
            self.graph, directed=True, unweighted=True, indices=source, return_predecessors=True
        )
        return dist, pred

    def trace(self, pred: np.ndarray, goal: int) -> tuple[list[int], list[str]]:
        """Poses after each action and the actions of the shortest path to `goal`."""
        poses = [goal]
        while pred[poses[-1]] >= 0:
            poses.append(int(pred[poses[-1]]))
        poses.reverse()
        actions = [self.action[(a, b)] for a, b in zip(poses[:-1], poses[1:], strict=True)]
        return poses[1:], actions


def coverage_plan(model: CoverageModel, start: AgentPose, budget: int) -> list[str]:
    """Greedy next-best-view over the surface points: see CoverageModel and the module docstring."""
    current = model.pose_index(start)
    if current is None or budget <= 0:
        return []
    n_points = model.covers.shape[1]
    cover = model.covers.astype(np.float32)
    covered = np.zeros(n_points, bool)
    seen_side = np.zeros((n_points, 4), bool)
    by_side: list[csr_matrix] | None = None
    rows = np.arange(n_points)

    def look(pose: int) -> None:
        covered[:] |= model.covers[pose]
        seen_side[rows[model.covers[pose]], model.side[pose][model.covers[pose]]] = True

    look(current)
    actions: list[str] = []
    while len(actions) < budget:
        dist, pred = model.path(current)
        if by_side is None:
            gain = cover @ (~covered).astype(np.float32)
        else:
            gain = sum(by_side[q] @ (~seen_side[:, q]).astype(np.float32) for q in range(4))
        useful = (dist >= 1) & np.isfinite(dist) & (gain > 0)
        if not useful.any():
            if by_side is not None:
                break
            # Everything reachable is covered: now look at each point from the sides not yet seen from.
            by_side = [csr_matrix(model.covers & (model.side == q), dtype=np.float32) for q in range(4)]
            continue
        left = float(budget - len(actions))
        if not (useful & (dist <= left)).any():
            left = np.inf  # nothing new within the budget: head for the best view, cut at the budget
        score = np.where(useful & (dist <= left), gain / (dist + COVERAGE_COST_BIAS), -1.0)
        goal = int(np.argmax(score))
        poses, steps = model.trace(pred, goal)
        for p in poses:
            look(p)
        actions += steps
        current = goal
    return actions[:budget]


def coverage_trajectory(
    navigator: GridNavigator, start: AgentPose, budget: int = DEFAULT_STEP_BUDGET
) -> list[str]:
    """Actions of the coverage explorer (no object ground truth), at most `budget` of them."""
    if budget < 0:
        raise ValueError(f"budget must be >= 0, got {budget}")
    if budget == 0 or not navigator.is_valid_pose(start):
        return []
    return coverage_plan(CoverageModel(navigator, (start.x, start.y)), start, budget)


def surface_coverage(navigator: GridNavigator, start: AgentPose, actions: Sequence[str]) -> tuple[int, int]:
    """(covered, coverable): surface points the poses from `start` along `actions` cover, of those that
    some reachable pose covers, by the coverage explorer's model."""
    model = CoverageModel(navigator, (start.x, start.y))
    index = model.pose_index(start)
    if index is None:
        raise ValueError(f"start pose {start} is not a free grid pose")
    covered = model.covers[index].copy()
    pose = start
    for action in actions:
        pose, _ = navigator.step(pose, action)
        covered |= model.covers[model.pose_index(pose)]
    return int(covered.sum()), int(model.covers.any(axis=0).sum())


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
        pose = _pose(choice.key)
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
        # Standing first; crouching only where no standing horizon sees the place (a bottom shelf).
        for crouching in STANCES:
            for horizon in sorted(HORIZONS, key=lambda h: (abs(h - first), h)):
                pose = AgentPose(view.x, view.y, float(view.yaw_deg), float(horizon), crouching)
                obs = env.set_agent_pose(pose)
                if episode.shuffled[target_index // 2] in obs.instance_ids:
                    return Viewpoint(view.x, view.y, view.yaw_deg, (horizon,), view.target, crouching)
        return None

    return can_see


def run_actions(env: RearrangementEnv, actions: Sequence[str]) -> list[Observation]:
    """Step an already reset environment through `actions`; returns the observations after each step."""
    return [env.step(action) for action in actions]
