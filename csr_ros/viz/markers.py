"""The scene graphs as markers for standard viewers (RViz, Foxglove): plain marker specs, no ROS.

`build_markers` turns the latest scene graph of each phase (`GraphNodes`) and the moved pairs of a change
report (`Move`) into `MarkerSpec`s, the fields of visualization_msgs/Marker that matter here:

- per node with a position, a cube (walkthrough, blue) or a sphere (unshuffle, orange) at it, as big as its
  extent (the box diagonal at its depth, taken as a square's diagonal; `default_size_m` when unknown), and a
  text label above it with the node id (`w3`, `u5`);
- per phase, one LINE_LIST of the scene graph's relationship edges between nodes with positions (an edge and
  its reverse drawn once, at most `max_edges`);
- per moved pair, both nodes red and an ARROW from the walkthrough position to the unshuffle position.

Namespaces and ids are stable (`walkthrough/nodes` id = node id, `moved/arrows` id = walkthrough node id,
...), so a new array replaces what a viewer shows; `marker_updates` adds a DELETE for what is gone and a
DELETEALL first when a new episode starts, and `apply_markers` is the viewer's side of it (the offline
renderer, csr_ros.viz.marker_render, draws what it leaves). Positions are in the room frame (metres, z up).
Hostile input: a position that is not finite (or beyond `MAX_COORD_M`) is skipped and counted; more nodes than
`max_markers` allows are dropped (moved ones last), arrows beyond a quarter of it too, and counted; arrays of
the wrong shape are a ValueError.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from csr_ros.core.params import param
from csr_ros.core.types import Phase

# visualization_msgs/Marker's type and action constants.
ARROW, CUBE, SPHERE, LINE_LIST, TEXT_VIEW_FACING = 0, 1, 2, 5, 9
ADD, DELETE, DELETEALL = 0, 2, 3

MAX_COORD_M = 1e4  # a position farther than this from the origin is no room's: skipped like NaN
MAX_MARKER_ID = 2**31 - 1  # Marker.id is an int32; a node id beyond it is skipped like a NaN position
RGBA = tuple[float, float, float, float]
XYZ = tuple[float, float, float]
PHASE_COLOURS: dict[int, RGBA] = {
    int(Phase.WALKTHROUGH): (0.15, 0.45, 0.85, 0.75),
    int(Phase.UNSHUFFLE): (0.95, 0.55, 0.10, 0.75),
}
MOVED_COLOUR: RGBA = (0.90, 0.08, 0.08, 0.95)
PHASE_NAMES = {int(Phase.WALKTHROUGH): "walkthrough", int(Phase.UNSHUFFLE): "unshuffle"}
PHASE_SHAPES = {int(Phase.WALKTHROUGH): CUBE, int(Phase.UNSHUFFLE): SPHERE}
ARROW_NS = "moved/arrows"


@dataclass(frozen=True)
class MarkerConfig:
    """What the markers show and how many (the map_markers node's parameters)."""

    max_markers: int = param(2000, "at most this many markers in one array; nodes beyond it are dropped")
    max_edges: int = param(300, "at most this many edge lines per phase (0: no edges)")
    default_size_m: float = param(0.1, "size of a node whose extent is unknown (m)")
    max_size_m: float = param(0.6, "the largest node marker (m); furniture extents are clipped to it")
    label_size_m: float = param(0.12, "height of the id labels (m)")

    def __post_init__(self) -> None:
        if self.max_markers < 1 or self.max_edges < 0:
            raise ValueError(f"max_markers must be >= 1 and max_edges >= 0, got {self.max_markers}, "
                             f"{self.max_edges}")  # fmt: skip
        sizes = (self.default_size_m, self.max_size_m, self.label_size_m)
        if not all(math.isfinite(s) and s > 0 for s in sizes) or self.default_size_m > self.max_size_m:
            raise ValueError(
                f"marker sizes must be finite, > 0 and default_size_m <= max_size_m, got {sizes}"
            )


@dataclass(frozen=True)
class MarkerSpec:
    """One visualization_msgs/Marker's content (frame and stamp are the publisher's)."""

    ns: str
    id: int
    type: int
    position: XYZ = (0.0, 0.0, 0.0)
    scale: XYZ = (1.0, 1.0, 1.0)
    color: RGBA = (1.0, 1.0, 1.0, 1.0)
    points: tuple[XYZ, ...] = ()
    text: str = ""
    action: int = ADD

    @property
    def key(self) -> tuple[str, int]:
        return self.ns, self.id


@dataclass(frozen=True, eq=False)
class GraphNodes:
    """The part of one scene graph the markers show: node ids, room-frame positions (N, 3), which are
    valid, extents (N,) in metres, and the edges (E, 2) as (source id, target id)."""

    ids: np.ndarray
    positions: np.ndarray
    valid: np.ndarray
    extents: np.ndarray
    edges: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))

    def __post_init__(self) -> None:
        ids = np.asarray(self.ids)
        if ids.ndim != 1:
            raise ValueError(f"ids must be a 1-d array, got shape {ids.shape}")
        n = len(ids)
        checked = {"ids": ids.astype(np.int64)}
        for name, dtype, shape in (
            ("positions", np.float64, (n, 3)), ("valid", bool, (n,)), ("extents", np.float64, (n,)),
            ("edges", np.int64, (-1, 2)),
        ):  # fmt: skip
            value = np.asarray(getattr(self, name), dtype)
            if value.size == 0 and (n == 0 or shape[0] < 0):
                value = value.reshape(0, *shape[1:])
            if value.ndim != len(shape) or any(
                want not in (-1, got) for want, got in zip(shape, value.shape, strict=True)
            ):
                expected = ", ".join("E" if d < 0 else str(d) for d in shape)
                raise ValueError(f"{name} has shape {value.shape}, expected ({expected})")
            checked[name] = value
        if len(np.unique(checked["ids"])) != n:
            raise ValueError("node ids are not unique")
        for name, value in checked.items():
            object.__setattr__(self, name, value)

    @classmethod
    def from_scene_graph(cls, graph: Any) -> GraphNodes:
        """From a csr_ros.core.scene_graph.SceneGraph."""
        return cls(np.arange(graph.num_nodes), graph.positions, graph.position_valid, graph.extents,
                   graph.edge_keys())  # fmt: skip

    def drawable(self) -> np.ndarray:
        """(N,) bool: valid, finite, within MAX_COORD_M, and an id a Marker can carry (int32)."""
        near = np.all(np.abs(np.nan_to_num(self.positions, nan=np.inf)) <= MAX_COORD_M, axis=1)
        return self.valid & near & (self.ids >= 0) & (self.ids <= MAX_MARKER_ID)


@dataclass(frozen=True)
class Move:
    """A matched pair the change report flags as moved, with its two positions where known."""

    walkthrough_node: int
    unshuffle_node: int
    walkthrough_position: XYZ | None = None
    unshuffle_position: XYZ | None = None


def _point(p: Any) -> XYZ | None:
    if p is None:
        return None
    xyz = np.asarray([p["x"], p["y"], p["z"]] if isinstance(p, Mapping) else p, np.float64).reshape(-1)
    if xyz.shape != (3,) or not np.all(np.isfinite(xyz)) or np.any(np.abs(xyz) > MAX_COORD_M):
        return None
    return float(xyz[0]), float(xyz[1]), float(xyz[2])


def moves_from_report(report: Any) -> list[Move]:
    """The moved pairs of a csr_ros.core.change_detection.ChangeReport."""
    return [
        Move(
            m.walkthrough_node, m.unshuffle_node, _point(m.walkthrough_position), _point(m.unshuffle_position)
        )
        for m in report.matches
        if m.moved
    ]


def moves_from_dict(report: Mapping[str, Any]) -> list[Move]:
    """The moved pairs of a ChangeReport as JSON (csr_demo's changes.json)."""
    out = []
    for m in report.get("matches") or []:
        if m.get("moved"):
            valid = bool(m.get("positions_valid"))
            w, u = (
                _point(m.get(k)) if valid else None for k in ("walkthrough_position", "unshuffle_position")
            )
            out.append(Move(int(m["walkthrough_node_id"]), int(m["unshuffle_node_id"]), w, u))
    return out


@dataclass
class MarkerSet:
    """build_markers' result: the markers and what was left out (counts)."""

    markers: list[MarkerSpec]
    skipped: int = 0  # valid positions that were NaN, inf or absurdly far (or of an id beyond int32)
    dropped_nodes: int = 0  # nodes beyond max_markers
    dropped_edges: int = 0  # edges beyond max_edges
    dropped_arrows: int = 0  # moved pairs beyond a quarter of max_markers


def node_size(extent: float, config: MarkerConfig) -> float:
    """A node marker's edge length or diameter (m): the side of a square whose diagonal is the extent."""
    if not math.isfinite(extent) or extent <= 0:
        return config.default_size_m
    return float(min(max(extent / math.sqrt(2.0), 0.03), config.max_size_m))


def build_markers(
    graphs: Mapping[int, GraphNodes], moves: Sequence[Move] = (), config: MarkerConfig | None = None
) -> MarkerSet:
    """The markers of the latest graph of each phase (`graphs`: phase -> nodes) and the moved pairs."""
    config = config or MarkerConfig()
    # One arrow per walkthrough node, at most a quarter of the budget (a hostile report cannot hide the map).
    first: dict[int, Move] = {}
    for m in moves:
        first.setdefault(m.walkthrough_node, m)
    unique = list(first.values())
    moves = unique[: config.max_markers // 4]
    moved = {int(Phase.WALKTHROUGH): {m.walkthrough_node for m in moves},
             int(Phase.UNSHUFFLE): {m.unshuffle_node for m in moves}}  # fmt: skip
    result = MarkerSet([], dropped_arrows=len(unique) - len(moves))
    shown: dict[int, dict[int, XYZ]] = {}
    phases = sorted(int(p) for p in graphs if int(p) in PHASE_NAMES)
    # The budget: edge lines and arrows first (a few), then two markers (shape, label) per node, shared by
    # the phases.
    budget = config.max_markers - len(phases) - len(moves)
    per_phase = max(budget, 0) // 2 // max(len(phases), 1)
    for phase in phases:
        nodes = graphs[phase]
        ok = nodes.drawable()
        result.skipped += int(np.count_nonzero(nodes.valid & ~ok))
        rows = np.flatnonzero(ok)
        # Moved nodes first, then by id, so a cap drops ordinary nodes of high id.
        rows = sorted(rows, key=lambda r: (int(nodes.ids[r]) not in moved[phase], int(nodes.ids[r])))
        result.dropped_nodes += max(len(rows) - per_phase, 0)
        rows = rows[:per_phase]
        name, colour = PHASE_NAMES[phase], PHASE_COLOURS[phase]
        places: dict[int, XYZ] = {}
        for r in rows:
            node_id = int(nodes.ids[r])
            p = tuple(float(v) for v in nodes.positions[r])
            places[node_id] = p  # type: ignore[assignment]
            size = node_size(float(nodes.extents[r]), config)
            is_moved = node_id in moved[phase]
            c = MOVED_COLOUR if is_moved else colour
            result.markers.append(
                MarkerSpec(f"{name}/nodes", node_id, PHASE_SHAPES[phase], p, (size,) * 3, c)
            )
            # Unshuffle labels one label higher, so the two phases' labels of one object do not overlap.
            lift = size / 2 + config.label_size_m * (0.75 + 1.25 * (phase == int(Phase.UNSHUFFLE)))
            result.markers.append(MarkerSpec(
                f"{name}/labels", node_id, TEXT_VIEW_FACING, (p[0], p[1], p[2] + lift),
                (config.label_size_m,) * 3, (*c[:3], 1.0), text=f"{name[0]}{node_id}",
            ))  # fmt: skip
        shown[phase] = places
        if config.max_edges and budget > 0:
            segments, dropped = _edge_points(nodes, places, config.max_edges)
            result.dropped_edges += dropped
            if segments:
                result.markers.append(MarkerSpec(
                    f"{name}/edges", 0, LINE_LIST, scale=(0.01, 0.0, 0.0), color=(*colour[:3], 0.35),
                    points=tuple(segments),
                ))  # fmt: skip
    for m in moves:
        if len(result.markers) >= config.max_markers or not 0 <= m.walkthrough_node <= MAX_MARKER_ID:
            continue
        start = _point(m.walkthrough_position) or shown.get(int(Phase.WALKTHROUGH), {}).get(
            m.walkthrough_node
        )
        end = _point(m.unshuffle_position) or shown.get(int(Phase.UNSHUFFLE), {}).get(m.unshuffle_node)
        if start is not None and end is not None:
            result.markers.append(MarkerSpec(
                ARROW_NS, int(m.walkthrough_node), ARROW, scale=(0.03, 0.07, 0.12), color=MOVED_COLOUR,
                points=(start, end),
            ))  # fmt: skip
    return result


def _edge_points(nodes: GraphNodes, places: Mapping[int, XYZ], cap: int) -> tuple[list[XYZ], int]:
    """LINE_LIST points of the edges between shown nodes (each unordered pair once, oldest first)."""
    pairs: dict[tuple[int, int], None] = {}
    for s, t in nodes.edges.tolist():
        if s != t and s in places and t in places:
            pairs.setdefault((min(s, t), max(s, t)), None)
    kept = list(pairs)[:cap]
    return [p for s, t in kept for p in (places[s], places[t])], len(pairs) - len(kept)


def marker_updates(
    markers: Sequence[MarkerSpec], shown: Iterable[tuple[str, int]], restart: bool
) -> list[MarkerSpec]:
    """What to send so that a viewer shows exactly `markers`: with `restart` (a new episode) a DELETEALL
    first, else a DELETE for every key in `shown` (what the last array left) that `markers` lacks."""
    if restart:
        return [MarkerSpec("", 0, ARROW, action=DELETEALL), *markers]
    keys = {m.key for m in markers}
    gone = sorted(k for k in set(shown) if k not in keys)
    return [MarkerSpec(ns, i, ARROW, action=DELETE) for ns, i in gone] + list(markers)


def apply_markers(shown: dict[tuple[str, int], MarkerSpec], updates: Iterable[MarkerSpec]) -> None:
    """A viewer's handling of one MarkerArray: ADD replaces by (ns, id), DELETE removes one, DELETEALL all
    (of its namespace, or all with an empty one)."""
    for m in updates:
        if m.action == DELETEALL:
            for key in [k for k in shown if not m.ns or k[0] == m.ns]:
                del shown[key]
        elif m.action == DELETE:
            shown.pop(m.key, None)
        else:
            shown[m.key] = m


def spec_from_marker(msg: Any) -> MarkerSpec:
    """A MarkerSpec from a visualization_msgs/Marker (an rclpy message or a rosbags-decoded one)."""
    p, s, c = msg.pose.position, msg.scale, msg.color
    return MarkerSpec(
        str(msg.ns), int(msg.id), int(msg.type), (float(p.x), float(p.y), float(p.z)),
        (float(s.x), float(s.y), float(s.z)), (float(c.r), float(c.g), float(c.b), float(c.a)),
        tuple((float(q.x), float(q.y), float(q.z)) for q in msg.points), str(msg.text), int(msg.action),
    )  # fmt: skip
