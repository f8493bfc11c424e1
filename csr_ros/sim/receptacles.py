"""Receptacles: the static furniture of a room, built and placed from the room's rng (pure numpy, no mujoco).

Kinds: table, counter (against a wall), shelf (2-3 levels, against a wall), low_table, dresser (against a
wall) and crate. Each is yawed by a multiple of 90 degrees, so its footprint is an axis-aligned rectangle in
the room frame.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from csr_ros.sim.appearance import colour, draw, flat, material, wood
from csr_ros.sim.room_spec import GeomSpec, MaterialSpec, ReceptacleSpec, SurfaceSpec

__all__ = ["FURNITURE_GAP", "RECEPTACLE_KINDS", "WALL_GAP_FREE", "WALL_KINDS", "place_receptacle"]

RECEPTACLE_KINDS: tuple[str, ...] = ("table", "counter", "shelf", "low_table", "dresser", "crate")
WALL_KINDS = frozenset({"counter", "shelf", "dresser"})

# ---------------------------------------------------------------------------------------------- receptacles
# Builders return (geoms in the body frame, half extents (hx, hy) of the footprint, local surfaces as
# (z, (x0, y0, x1, y1), clearance)). Local frame: width along x, the front faces +y (the back is at -hy).

_Local = tuple[
    list[GeomSpec], tuple[float, float], list[tuple[float, tuple[float, float, float, float], float]]
]


def _legs(hx: float, hy: float, h: float, leg: float, mat: MaterialSpec, round_legs: bool) -> list[GeomSpec]:
    out = []
    for sx in (-1, 1):
        for sy in (-1, 1):
            pos = (sx * (hx - leg - 0.03), sy * (hy - leg - 0.03), h / 2)
            if round_legs:
                out.append(GeomSpec("cylinder", (leg, h / 2), pos, mat))
            else:
                out.append(GeomSpec("box", (leg, leg, h / 2), pos, mat))
    return out


def _table(rng: np.random.Generator, low: bool = False) -> _Local:
    if low:
        hx, hy, h = draw(rng, 0.35, 0.6), draw(rng, 0.22, 0.35), draw(rng, 0.38, 0.5)
    else:
        hx, hy, h = draw(rng, 0.45, 0.8), draw(rng, 0.3, 0.5), draw(rng, 0.72, 0.8)
    t = draw(rng, 0.02, 0.035)
    top = material(rng, wood(rng) if rng.uniform() < 0.6 else None)
    leg_mat = top if rng.uniform() < 0.5 else material(rng, textured=0.2)
    geoms = [GeomSpec("box", (hx, hy, t), (0.0, 0.0, h - t), top)]
    if low and rng.uniform() < 0.4:
        # A pedestal instead of legs.
        geoms.append(
            GeomSpec("box", (hx * 0.6, hy * 0.6, (h - 2 * t) / 2), (0.0, 0.0, (h - 2 * t) / 2), leg_mat)
        )
    else:
        geoms += _legs(hx, hy, h - 2 * t, draw(rng, 0.02, 0.035), leg_mat, bool(rng.uniform() < 0.5))
    return geoms, (hx, hy), [(h, (-hx, -hy, hx, hy), math.inf)]


def _counter(rng: np.random.Generator) -> _Local:
    hx, hy, h = draw(rng, 0.6, 1.2), draw(rng, 0.27, 0.33), draw(rng, 0.88, 0.95)
    t = 0.02
    body = material(rng, textured=0.3)
    top = material(rng, textured=0.7)
    geoms = [
        GeomSpec("box", (hx, hy - 0.02, (h - 2 * t) / 2), (0.0, -0.02, (h - 2 * t) / 2), body),
        GeomSpec("box", (hx, hy, t), (0.0, 0.0, h - t), top),
    ]
    # Cabinet doors and handles: visual only, they make the front readable.
    doors = max(1, int(round(hx / 0.3)))
    door = material(rng, textured=0.2)
    handle = flat(colour(rng, (0.0, 0.2), (0.6, 0.9)))
    w = 2 * hx / doors
    for k in range(doors):
        cx = -hx + w * (k + 0.5)
        geoms.append(
            GeomSpec(
                "box",
                (w / 2 - 0.01, 0.005, (h - 2 * t) / 2 - 0.06),
                (cx, hy - 0.015, (h - 2 * t) / 2),
                door,
                visual=True,
            )
        )
        geoms.append(
            GeomSpec(
                "box", (0.01, 0.01, 0.04), (cx + w / 2 - 0.05, hy - 0.005, h - 0.15), handle, visual=True
            )
        )
    return geoms, (hx, hy), [(h, (-hx, -hy, hx, hy), math.inf)]


def _shelf(rng: np.random.Generator) -> _Local:
    hx, hy = draw(rng, 0.4, 0.7), draw(rng, 0.16, 0.21)
    levels = int(rng.integers(2, 4))
    base, gap, t = draw(rng, 0.3, 0.45), draw(rng, 0.38, 0.45), 0.015
    mat = material(rng, wood(rng) if rng.uniform() < 0.5 else None)
    tops = [round(base + i * gap, 4) for i in range(levels)]
    h = tops[-1]
    side = 0.015
    back = 0.01
    geoms = [
        GeomSpec("box", (side, hy, h / 2), (-hx + side, 0.0, h / 2), mat),
        GeomSpec("box", (side, hy, h / 2), (hx - side, 0.0, h / 2), mat),
        GeomSpec("box", (hx, back, h / 2), (0.0, -hy + back, h / 2), mat),
        GeomSpec("box", (hx - 2 * side, hy - back, 0.04), (0.0, back, 0.04), mat),  # plinth
    ]
    surfaces = []
    for i, z in enumerate(tops):
        geoms.append(GeomSpec("box", (hx - 2 * side, hy - back, t), (0.0, back, z - t), mat))
        clearance = (tops[i + 1] - 2 * t - z) if i + 1 < levels else math.inf
        surfaces.append((z, (-hx + 2 * side, -hy + 2 * back, hx - 2 * side, hy), clearance))
    return geoms, (hx, hy), surfaces


def _dresser(rng: np.random.Generator) -> _Local:
    hx, hy, h = draw(rng, 0.35, 0.6), draw(rng, 0.22, 0.27), draw(rng, 0.75, 1.05)
    body = material(rng, wood(rng) if rng.uniform() < 0.6 else None)
    front = material(rng, textured=0.3)
    knob = flat(colour(rng, (0.0, 0.3), (0.5, 0.95)))
    geoms = [GeomSpec("box", (hx, hy - 0.01, h / 2), (0.0, -0.01, h / 2), body)]
    drawers = int(rng.integers(2, 5))
    dh = (h - 0.1) / drawers
    for k in range(drawers):
        cz = 0.08 + dh * (k + 0.5)
        geoms.append(
            GeomSpec("box", (hx - 0.03, 0.005, dh / 2 - 0.015), (0.0, hy - 0.01, cz), front, visual=True)
        )
        geoms.append(GeomSpec("sphere", (0.015,), (0.0, hy, cz), knob, visual=True))
    return geoms, (hx, hy), [(h, (-hx, -hy, hx, hy), math.inf)]


def _crate(rng: np.random.Generator) -> _Local:
    hx, hy, h = draw(rng, 0.22, 0.35), draw(rng, 0.22, 0.35), draw(rng, 0.35, 0.55)
    body = material(rng, wood(rng), textured=0.6)
    slat = flat(tuple(round(c * 0.7, 4) for c in wood(rng)))
    geoms = [GeomSpec("box", (hx, hy, h / 2), (0.0, 0.0, h / 2), body)]
    for sz in (0.25, 0.75):
        for sy in (-1, 1):
            geoms.append(GeomSpec("box", (hx, 0.004, 0.03), (0.0, sy * hy, h * sz), slat, visual=True))
            geoms.append(GeomSpec("box", (0.004, hy, 0.03), (sy * hx, 0.0, h * sz), slat, visual=True))
    return geoms, (hx, hy), [(h, (-hx, -hy, hx, hy), math.inf)]


_RECEPTACLE_BUILDERS: dict[str, Callable[[np.random.Generator], _Local]] = {
    "table": _table,
    "counter": _counter,
    "shelf": _shelf,
    "low_table": lambda rng: _table(rng, low=True),
    "dresser": _dresser,
    "crate": _crate,
}


def _rotate_rect(
    rect: tuple[float, float, float, float], yaw_deg: float, origin: tuple[float, float]
) -> tuple[float, float, float, float]:
    c, s = round(math.cos(math.radians(yaw_deg))), round(math.sin(math.radians(yaw_deg)))
    xs, ys = [], []
    for x in (rect[0], rect[2]):
        for y in (rect[1], rect[3]):
            xs.append(origin[0] + c * x - s * y)
            ys.append(origin[1] + s * x + c * y)
    return (round(min(xs), 6), round(min(ys), 6), round(max(xs), 6), round(max(ys), 6))


def _rects_gap(a: tuple[float, ...], b: tuple[float, ...]) -> float:
    """Euclidean gap between two axis-aligned rects (0 when they touch or overlap)."""
    dx = max(a[0] - b[2], b[0] - a[2], 0.0)
    dy = max(a[1] - b[3], b[1] - a[3], 0.0)
    return math.hypot(dx, dy)


# Free floor between two pieces of furniture: wide enough for the agent (2 x 0.2 m radius) plus slack.
FURNITURE_GAP = 0.6
WALL_GAP_FREE = 0.55  # free-standing furniture keeps this far from the walls


def place_receptacle(
    rng: np.random.Generator, kind: str, width: float, depth: float, placed: list[ReceptacleSpec]
) -> ReceptacleSpec | None:
    geoms, (hx, hy), local_surfaces = _RECEPTACLE_BUILDERS[kind](rng)
    for _ in range(40):
        if kind in WALL_KINDS:
            wall = int(rng.integers(4))
            yaw = (0.0, 180.0, 270.0, 90.0)[wall]  # front faces into the room
            along = width if wall < 2 else depth
            if along < 2 * hx + 0.1:
                continue
            a = float(rng.uniform(hx + 0.05, along - hx - 0.05))
            gap = 0.01
            if wall == 0:
                pos = (a, hy + gap)
            elif wall == 1:
                pos = (a, depth - hy - gap)
            elif wall == 2:
                pos = (hy + gap, a)
            else:
                pos = (width - hy - gap, a)
        else:
            yaw = float(rng.choice([0.0, 90.0]))
            ex, ey = (hx, hy) if yaw == 0.0 else (hy, hx)
            lo_x, hi_x = ex + WALL_GAP_FREE, width - ex - WALL_GAP_FREE
            lo_y, hi_y = ey + WALL_GAP_FREE, depth - ey - WALL_GAP_FREE
            if lo_x >= hi_x or lo_y >= hi_y:
                continue
            pos = (float(rng.uniform(lo_x, hi_x)), float(rng.uniform(lo_y, hi_y)))
        pos = (round(pos[0], 4), round(pos[1], 4))
        footprint = _rotate_rect((-hx, -hy, hx, hy), yaw, pos)
        if all(_rects_gap(footprint, p.footprint) >= FURNITURE_GAP for p in placed):
            surfaces = tuple(
                SurfaceSpec(round(z, 4), _rotate_rect(r, yaw, pos), c) for z, r, c in local_surfaces
            )
            return ReceptacleSpec(kind, pos, yaw, footprint, tuple(geoms), surfaces)
    return None
