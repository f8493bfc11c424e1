"""Rooms from a seed: walls, textures, lights, receptacles and pickupable objects (pure numpy, no mujoco).

`generate_room(seed)` is a pure function of the seed (one `np.random.default_rng(seed)` drives every draw).
The room occupies [0, width] x [0, depth] in the room (MuJoCo world) frame, z up, floor at z = 0; the walls'
inner faces lie on those bounds. Widths and depths are multiples of the agent's 0.25 m grid step.

Receptacles are static furniture: table, counter (against a wall), shelf (2-3 levels, against a wall),
low_table, dresser (against a wall) and crate. Each is yawed by a multiple of 90 degrees, so its footprint is
an axis-aligned rectangle in the room frame. Pickupable objects come from the 20 procedural families in
`OBJECT_FAMILIES` (primitives, composites and convex meshes given as vertex lists). Every object's geoms are
given in its body frame with the lowest point at z = 0, so an object stands "upright" with an identity
(or pure yaw) orientation and its drop height is simply the surface height plus a small gap.

Seed splits (`SEED_SPLITS`): train [0, 100000), val [100000, 110000), test [200000, 210000), disjoint;
seeds outside them are rejected by `split_of` (generate_room accepts any seed in [0, 2**32), so ad hoc
rooms are possible).
"""

from __future__ import annotations

import colorsys
import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from csr_ros.sim.agent import GRID_STEP, free_cell_grid, grid_components

DROP_GAP = 0.01  # metres between a surface and an object's lowest point when it is dropped
MAX_SEED = 2**32

SEED_SPLITS: dict[str, tuple[int, int]] = {
    "train": (0, 100_000),
    "val": (100_000, 110_000),
    "test": (200_000, 210_000),
}

RECEPTACLE_KINDS: tuple[str, ...] = ("table", "counter", "shelf", "low_table", "dresser", "crate")
WALL_KINDS = frozenset({"counter", "shelf", "dresser"})


def split_of(seed: int) -> str:
    """The split ("train", "val" or "test") that a room seed belongs to; ValueError if it is in none."""
    _check_seed(seed)
    for name, (lo, hi) in SEED_SPLITS.items():
        if lo <= seed < hi:
            return name
    ranges = ", ".join(f"{k} [{lo}, {hi})" for k, (lo, hi) in SEED_SPLITS.items())
    raise ValueError(f"room seed {seed} is in no split; the splits are {ranges}")


def split_seeds(split: str) -> range:
    """All room seeds of a split."""
    if split not in SEED_SPLITS:
        raise ValueError(f"unknown split {split!r}; expected one of {sorted(SEED_SPLITS)}")
    lo, hi = SEED_SPLITS[split]
    return range(lo, hi)


def _check_seed(seed: int) -> None:
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
        raise ValueError(f"room seed must be an int, got {type(seed).__name__} {seed!r}")
    if not 0 <= int(seed) < MAX_SEED:
        raise ValueError(f"room seed must be in [0, 2**32), got {seed}")


# ----------------------------------------------------------------------------------------------- data types


@dataclass(frozen=True)
class TextureSpec:
    """A MuJoCo builtin texture: builtin in {"checker", "gradient", "flat"}; noise > 0 adds random dots
    (MuJoCo's mark="random" with that probability). repeat: tiles per metre on 2d (floor/wall) materials."""

    builtin: str
    rgb1: tuple[float, float, float]
    rgb2: tuple[float, float, float]
    noise: float = 0.0
    repeat: float = 1.0


@dataclass(frozen=True)
class MaterialSpec:
    """Colour (rgba multiplies the texture), optional texture, and lighting coefficients."""

    rgba: tuple[float, float, float, float]
    texture: TextureSpec | None = None
    specular: float = 0.3
    shininess: float = 0.3


@dataclass(frozen=True)
class GeomSpec:
    """One geom in its body's frame. kind: box|cylinder|sphere|capsule|ellipsoid|mesh; size: MuJoCo sizes;
    euler: degrees (MJCF xyz); vertices: flat (3k,) vertex list of a convex mesh; visual: render only."""

    kind: str
    size: tuple[float, ...]
    pos: tuple[float, float, float]
    material: MaterialSpec
    euler: tuple[float, float, float] = (0.0, 0.0, 0.0)
    vertices: tuple[float, ...] | None = None
    visual: bool = False


@dataclass(frozen=True)
class SurfaceSpec:
    """A horizontal support surface: top height z, world-frame rect (x_min, y_min, x_max, y_max), and the free
    height above it (math.inf when open above)."""

    z: float
    rect: tuple[float, float, float, float]
    clearance: float

    @property
    def area(self) -> float:
        """Area of the rect in square metres."""
        return max(0.0, self.rect[2] - self.rect[0]) * max(0.0, self.rect[3] - self.rect[1])


@dataclass(frozen=True)
class ReceptacleSpec:
    """A static piece of furniture: body at (x, y, 0) yawed by yaw_deg (a multiple of 90)."""

    kind: str
    position: tuple[float, float]
    yaw_deg: float
    footprint: tuple[float, float, float, float]
    geoms: tuple[GeomSpec, ...]
    surfaces: tuple[SurfaceSpec, ...]


@dataclass(frozen=True)
class ObjectSpec:
    """A pickupable object and where it starts: dropped with its base at `position` and yaw `yaw_deg`, on
    surface `surface` of receptacle `receptacle` (indices into RoomSpec.receptacles / .surfaces)."""

    family: str
    geoms: tuple[GeomSpec, ...]
    radius: float
    height: float
    receptacle: int
    surface: int
    position: tuple[float, float, float]
    yaw_deg: float


@dataclass(frozen=True)
class LightSpec:
    """A light without shadows (shadows cost ~100 ms a frame on llvmpipe)."""

    pos: tuple[float, float, float]
    dir: tuple[float, float, float]
    diffuse: tuple[float, float, float]
    directional: bool


@dataclass(frozen=True)
class RoomSpec:
    """Everything needed to build a room; a pure function of `seed`."""

    seed: int
    width: float
    depth: float
    wall_height: float
    floor: MaterialSpec
    wall: MaterialSpec
    ambient: tuple[float, float, float]
    lights: tuple[LightSpec, ...]
    receptacles: tuple[ReceptacleSpec, ...]
    objects: tuple[ObjectSpec, ...]

    @property
    def families(self) -> set[str]:
        """The object families present."""
        return {o.family for o in self.objects}


# ---------------------------------------------------------------------------------------------- appearance


def _colour(
    rng: np.random.Generator, sat: tuple[float, float] = (0.2, 0.9), val: tuple[float, float] = (0.25, 0.95)
) -> tuple[float, float, float]:
    h = rng.uniform(0.0, 1.0)
    r, g, b = colorsys.hsv_to_rgb(h, rng.uniform(*sat), rng.uniform(*val))
    return (round(r, 4), round(g, 4), round(b, 4))


def _wood(rng: np.random.Generator) -> tuple[float, float, float]:
    r, g, b = colorsys.hsv_to_rgb(rng.uniform(0.05, 0.12), rng.uniform(0.35, 0.75), rng.uniform(0.3, 0.85))
    return (round(r, 4), round(g, 4), round(b, 4))


def _texture(rng: np.random.Generator, base: tuple[float, float, float], repeat: float) -> TextureSpec:
    builtin = ("checker", "gradient", "flat", "noise")[int(rng.integers(4))]
    other = _colour(rng)
    # The second colour stays near the first half of the time so that not every surface is loud.
    if rng.uniform() < 0.5:
        other = tuple(round(float(np.clip(c * rng.uniform(0.6, 0.9), 0, 1)), 4) for c in base)
    if builtin == "noise":
        return TextureSpec("flat", base, other, noise=round(float(rng.uniform(0.05, 0.3)), 4), repeat=repeat)
    return TextureSpec(builtin, base, other, repeat=repeat)


def _material(
    rng: np.random.Generator,
    base: tuple[float, float, float] | None = None,
    textured: float = 0.5,
    repeat: float = 1.0,
) -> MaterialSpec:
    base = _colour(rng) if base is None else base
    tex = _texture(rng, base, repeat) if rng.uniform() < textured else None
    rgba = (1.0, 1.0, 1.0, 1.0) if tex is not None else (*base, 1.0)
    return MaterialSpec(
        rgba, tex, round(float(rng.uniform(0.05, 0.6)), 4), round(float(rng.uniform(0.05, 0.7)), 4)
    )


def _flat(rgb: tuple[float, float, float]) -> MaterialSpec:
    return MaterialSpec((*rgb, 1.0), None, 0.3, 0.3)


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return round(float(rng.uniform(lo, hi)), 4)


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
        hx, hy, h = _u(rng, 0.35, 0.6), _u(rng, 0.22, 0.35), _u(rng, 0.38, 0.5)
    else:
        hx, hy, h = _u(rng, 0.45, 0.8), _u(rng, 0.3, 0.5), _u(rng, 0.72, 0.8)
    t = _u(rng, 0.02, 0.035)
    top = _material(rng, _wood(rng) if rng.uniform() < 0.6 else None)
    leg_mat = top if rng.uniform() < 0.5 else _material(rng, textured=0.2)
    geoms = [GeomSpec("box", (hx, hy, t), (0.0, 0.0, h - t), top)]
    if low and rng.uniform() < 0.4:
        # A pedestal instead of legs.
        geoms.append(
            GeomSpec("box", (hx * 0.6, hy * 0.6, (h - 2 * t) / 2), (0.0, 0.0, (h - 2 * t) / 2), leg_mat)
        )
    else:
        geoms += _legs(hx, hy, h - 2 * t, _u(rng, 0.02, 0.035), leg_mat, bool(rng.uniform() < 0.5))
    return geoms, (hx, hy), [(h, (-hx, -hy, hx, hy), math.inf)]


def _counter(rng: np.random.Generator) -> _Local:
    hx, hy, h = _u(rng, 0.6, 1.2), _u(rng, 0.27, 0.33), _u(rng, 0.88, 0.95)
    t = 0.02
    body = _material(rng, textured=0.3)
    top = _material(rng, textured=0.7)
    geoms = [
        GeomSpec("box", (hx, hy - 0.02, (h - 2 * t) / 2), (0.0, -0.02, (h - 2 * t) / 2), body),
        GeomSpec("box", (hx, hy, t), (0.0, 0.0, h - t), top),
    ]
    # Cabinet doors and handles: visual only, they make the front readable.
    doors = max(1, int(round(hx / 0.3)))
    door = _material(rng, textured=0.2)
    handle = _flat(_colour(rng, (0.0, 0.2), (0.6, 0.9)))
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
    hx, hy = _u(rng, 0.4, 0.7), _u(rng, 0.16, 0.21)
    levels = int(rng.integers(2, 4))
    base, gap, t = _u(rng, 0.3, 0.45), _u(rng, 0.38, 0.45), 0.015
    mat = _material(rng, _wood(rng) if rng.uniform() < 0.5 else None)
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
    hx, hy, h = _u(rng, 0.35, 0.6), _u(rng, 0.22, 0.27), _u(rng, 0.75, 1.05)
    body = _material(rng, _wood(rng) if rng.uniform() < 0.6 else None)
    front = _material(rng, textured=0.3)
    knob = _flat(_colour(rng, (0.0, 0.3), (0.5, 0.95)))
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
    hx, hy, h = _u(rng, 0.22, 0.35), _u(rng, 0.22, 0.35), _u(rng, 0.35, 0.55)
    body = _material(rng, _wood(rng), textured=0.6)
    slat = _flat(tuple(round(c * 0.7, 4) for c in _wood(rng)))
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


def _place_receptacle(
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


# -------------------------------------------------------------------------------------------------- objects
# Builders return (geoms with the lowest point at z = 0, xy circumradius, height).

_Obj = tuple[list[GeomSpec], float, float]


def _obj_mat(rng: np.random.Generator) -> MaterialSpec:
    return _material(rng, textured=0.5, repeat=1.0)


def _box_family(rng: np.random.Generator, cube: bool = False) -> _Obj:
    if cube:
        a = _u(rng, 0.03, 0.065)
        s = (a, a, a)
    else:
        s = (_u(rng, 0.03, 0.085), _u(rng, 0.025, 0.07), _u(rng, 0.02, 0.08))
    return [GeomSpec("box", s, (0.0, 0.0, s[2]), _obj_mat(rng))], math.hypot(s[0], s[1]), 2 * s[2]


def _cylinder(rng: np.random.Generator) -> _Obj:
    r, hh = _u(rng, 0.025, 0.055), _u(rng, 0.035, 0.1)
    return [GeomSpec("cylinder", (r, hh), (0.0, 0.0, hh), _obj_mat(rng))], r, 2 * hh


def _sphere(rng: np.random.Generator) -> _Obj:
    r = _u(rng, 0.03, 0.065)
    return [GeomSpec("sphere", (r,), (0.0, 0.0, r), _obj_mat(rng))], r, 2 * r


def _capsule(rng: np.random.Generator) -> _Obj:
    r, hl = _u(rng, 0.02, 0.035), _u(rng, 0.04, 0.08)
    return [GeomSpec("capsule", (r, hl), (0.0, 0.0, r), _obj_mat(rng), euler=(0.0, 90.0, 0.0))], hl + r, 2 * r


def _ellipsoid(rng: np.random.Generator) -> _Obj:
    a, b, c = _u(rng, 0.04, 0.075), _u(rng, 0.03, 0.055), _u(rng, 0.022, 0.035)
    return [GeomSpec("ellipsoid", (a, b, c), (0.0, 0.0, c), _obj_mat(rng))], a, 2 * c


def _mug(rng: np.random.Generator) -> _Obj:
    r, hh = _u(rng, 0.035, 0.05), _u(rng, 0.04, 0.06)
    m = _obj_mat(rng)
    inner = _flat(_colour(rng, (0.0, 0.3), (0.1, 0.3)))
    t, reach = 0.008, _u(rng, 0.025, 0.035)
    geoms = [
        GeomSpec("cylinder", (r, hh), (0.0, 0.0, hh), m),
        GeomSpec("cylinder", (r * 0.85, 0.002), (0.0, 0.0, 2 * hh + 0.001), inner, visual=True),
        GeomSpec("box", (reach / 2, t, t), (r + reach / 2, 0.0, hh * 1.6), m),
        GeomSpec("box", (reach / 2, t, t), (r + reach / 2, 0.0, hh * 0.4), m),
        GeomSpec("box", (t, t, hh * 0.6 + t), (r + reach, 0.0, hh), m),
    ]
    return geoms, r + reach + t, 2 * hh


def _bottle(rng: np.random.Generator) -> _Obj:
    r, hh = _u(rng, 0.028, 0.042), _u(rng, 0.06, 0.09)
    nr, nh = _u(rng, 0.011, 0.017), _u(rng, 0.025, 0.04)
    body = _obj_mat(rng)
    cap = _flat(_colour(rng))
    geoms = [
        GeomSpec("cylinder", (r, hh), (0.0, 0.0, hh), body),
        GeomSpec("ellipsoid", (r, r, r * 0.6), (0.0, 0.0, 2 * hh), body),
        GeomSpec("cylinder", (nr, nh), (0.0, 0.0, 2 * hh + nh), body),
        GeomSpec("cylinder", (nr * 1.15, 0.008), (0.0, 0.0, 2 * hh + 2 * nh), cap),
    ]
    return geoms, r, 2 * hh + 2 * nh + 0.008


def _book(rng: np.random.Generator) -> _Obj:
    a, b, c = _u(rng, 0.07, 0.11), _u(rng, 0.05, 0.08), _u(rng, 0.01, 0.022)
    cover = _obj_mat(rng)
    pages = _flat((0.93, 0.91, 0.85))
    geoms = [
        GeomSpec("box", (a, b, c), (0.0, 0.0, c), cover),
        GeomSpec("box", (a - 0.004, 0.002, c - 0.003), (0.0, b, c), pages, visual=True),
        GeomSpec("box", (0.002, b - 0.004, c - 0.003), (a, 0.0, c), pages, visual=True),
    ]
    return geoms, math.hypot(a, b), 2 * c


def _plate(rng: np.random.Generator) -> _Obj:
    r, hh = _u(rng, 0.07, 0.11), _u(rng, 0.006, 0.01)
    m = _obj_mat(rng)
    geoms = [
        GeomSpec("cylinder", (r, hh), (0.0, 0.0, hh), m),
        GeomSpec("cylinder", (r * 0.7, 0.001), (0.0, 0.0, 2 * hh + 0.0005), _flat(_colour(rng)), visual=True),
    ]
    return geoms, r, 2 * hh


def _bowl(rng: np.random.Generator) -> _Obj:
    r, h = _u(rng, 0.055, 0.08), _u(rng, 0.035, 0.05)
    m = _obj_mat(rng)
    n = 10
    wall_t = 0.006
    half_w = r * math.sin(math.pi / n) * 1.15
    geoms = [GeomSpec("cylinder", (r * 0.55, 0.006), (0.0, 0.0, 0.006), m)]
    for k in range(n):
        ang = 2 * math.pi * k / n
        rr = r * 0.8
        # Each wall panel leans outward by 25 degrees: rotate about its tangent axis.
        geoms.append(
            GeomSpec(
                "box",
                (half_w, wall_t, h / 2),
                (round(rr * math.cos(ang), 5), round(rr * math.sin(ang), 5), h / 2 + 0.004),
                m,
                euler=(-25.0, 0.0, round(math.degrees(ang) - 90.0, 4)),
            )
        )
    return geoms, r * 0.8 + half_w + h * 0.45, h + 0.01


def _can(rng: np.random.Generator) -> _Obj:
    r, hh = _u(rng, 0.027, 0.036), _u(rng, 0.05, 0.065)
    metal = _flat(_colour(rng, (0.0, 0.1), (0.6, 0.85)))
    label = _obj_mat(rng)
    geoms = [
        GeomSpec("cylinder", (r, hh), (0.0, 0.0, hh), metal),
        GeomSpec("cylinder", (r + 0.001, hh * 0.7), (0.0, 0.0, hh), label, visual=True),
    ]
    return geoms, r + 0.001, 2 * hh


def _dumbbell(rng: np.random.Generator) -> _Obj:
    wr, ww, bl = _u(rng, 0.03, 0.045), _u(rng, 0.015, 0.025), _u(rng, 0.05, 0.08)
    bar = _flat(_colour(rng, (0.0, 0.1), (0.3, 0.7)))
    weight = _obj_mat(rng)
    geoms = [GeomSpec("cylinder", (0.012, bl), (0.0, 0.0, wr), bar, euler=(0.0, 90.0, 0.0))]
    for sx in (-1, 1):
        geoms.append(
            GeomSpec("cylinder", (wr, ww), (sx * (bl + ww), 0.0, wr), weight, euler=(0.0, 90.0, 0.0))
        )
    return geoms, math.hypot(bl + 2 * ww, wr), 2 * wr


def _hammer(rng: np.random.Generator) -> _Obj:
    hl, hw = _u(rng, 0.1, 0.15), _u(rng, 0.01, 0.015)
    head_x, head_y, head_z = _u(rng, 0.015, 0.022), _u(rng, 0.04, 0.06), _u(rng, 0.015, 0.02)
    handle = _material(rng, _wood(rng), textured=0.3)
    head = _flat(_colour(rng, (0.0, 0.15), (0.3, 0.7)))
    geoms = [
        GeomSpec("box", (hl, hw, hw), (0.0, 0.0, head_z), handle),
        GeomSpec("box", (head_x, head_y, head_z), (hl + head_x, 0.0, head_z), head),
    ]
    return geoms, math.hypot(hl + 2 * head_x, head_y), 2 * head_z


def _lblock(rng: np.random.Generator) -> _Obj:
    a, b, t, c = _u(rng, 0.04, 0.07), _u(rng, 0.02, 0.04), _u(rng, 0.012, 0.02), _u(rng, 0.035, 0.06)
    m = _obj_mat(rng)
    geoms = [
        GeomSpec("box", (a, b, t), (0.0, 0.0, t), m),
        GeomSpec("box", (t, b, c), (-a + t, 0.0, c), m),
    ]
    return geoms, math.hypot(a, b), 2 * c


def _tblock(rng: np.random.Generator) -> _Obj:
    a, b, t = _u(rng, 0.045, 0.075), _u(rng, 0.013, 0.022), _u(rng, 0.015, 0.03)
    stem = _u(rng, 0.035, 0.06)
    m = _obj_mat(rng)
    geoms = [
        GeomSpec("box", (a, b, t), (0.0, stem, t), m),
        GeomSpec("box", (b, stem, t), (0.0, 0.0, t), m),
    ]
    return geoms, math.hypot(a, stem + b), 2 * t


def _mesh(vertices: list[tuple[float, float, float]], rng: np.random.Generator) -> GeomSpec:
    flat = tuple(round(float(v), 5) for p in vertices for v in p)
    return GeomSpec("mesh", (), (0.0, 0.0, 0.0), _obj_mat(rng), vertices=flat)


def _pyramid(rng: np.random.Generator) -> _Obj:
    s, h = _u(rng, 0.035, 0.065), _u(rng, 0.05, 0.1)
    v = [(-s, -s, 0.0), (s, -s, 0.0), (s, s, 0.0), (-s, s, 0.0), (0.0, 0.0, h)]
    return [_mesh(v, rng)], s * math.sqrt(2), h


def _wedge(rng: np.random.Generator) -> _Obj:
    a, b, h = _u(rng, 0.04, 0.08), _u(rng, 0.03, 0.06), _u(rng, 0.03, 0.07)
    v = [(-a, -b, 0.0), (a, -b, 0.0), (a, b, 0.0), (-a, b, 0.0), (-a, -b, h), (-a, b, h)]
    return [_mesh(v, rng)], math.hypot(a, b), h


def _prism(rng: np.random.Generator, sides: int) -> _Obj:
    r, h = _u(rng, 0.03, 0.06), _u(rng, 0.03, 0.1)
    v = []
    for z in (0.0, h):
        for k in range(sides):
            ang = 2 * math.pi * k / sides
            v.append((r * math.cos(ang), r * math.sin(ang), z))
    return [_mesh(v, rng)], r, h


def _cone(rng: np.random.Generator) -> _Obj:
    r, h = _u(rng, 0.03, 0.06), _u(rng, 0.06, 0.12)
    v = [(r * math.cos(2 * math.pi * k / 16), r * math.sin(2 * math.pi * k / 16), 0.0) for k in range(16)]
    v.append((0.0, 0.0, h))
    return [_mesh(v, rng)], r, h


OBJECT_FAMILIES: dict[str, Callable[[np.random.Generator], _Obj]] = {
    "box": _box_family,
    "cube": lambda rng: _box_family(rng, cube=True),
    "cylinder": _cylinder,
    "sphere": _sphere,
    "capsule": _capsule,
    "ellipsoid": _ellipsoid,
    "mug": _mug,
    "bottle": _bottle,
    "book": _book,
    "plate": _plate,
    "bowl": _bowl,
    "can": _can,
    "dumbbell": _dumbbell,
    "hammer": _hammer,
    "l_block": _lblock,
    "t_block": _tblock,
    "pyramid": _pyramid,
    "wedge": _wedge,
    "hex_prism": lambda rng: _prism(rng, 6),
    "cone": _cone,
}


def _scale(obj: _Obj, k: float) -> _Obj:
    """The object uniformly scaled by k about its base centre."""
    geoms, radius, height = obj

    def sc(values: tuple[float, ...]) -> tuple[float, ...]:
        return tuple(round(v * k, 5) for v in values)

    out = [
        replace(g, size=sc(g.size), pos=sc(g.pos), vertices=None if g.vertices is None else sc(g.vertices))
        for g in geoms
    ]
    return out, radius * k, height * k


# -------------------------------------------------------------------------------------------------- spots

OBJECT_SCALE = (
    1.4  # builders give life-size-ish objects; scaled up so most stay above the 0.4% box cut at ~1 m
)
OBJECT_GAP = 0.02  # metres between neighbouring objects' circumcircles on a surface


def sample_spot(
    surface: SurfaceSpec,
    radius: float,
    height: float,
    occupied: list[tuple[float, float, float]],
    rng: np.random.Generator,
    tries: int = 30,
    avoid: tuple[float, float, float] | None = None,
) -> tuple[float, float] | None:
    """A random (x, y) on `surface` where a circle of `radius` fits inside the rect and clear of every
    (x, y, r) in `occupied`; None if none was found in `tries` draws or the object is too tall.

    avoid: optional (x, y, d): the spot must also be at least d metres from (x, y).
    """
    if height > surface.clearance - 0.03:
        return None
    x0, y0, x1, y1 = surface.rect
    m = radius + 0.015  # keep the whole footprint on the surface, with a margin against tipping off
    if x1 - x0 < 2 * m or y1 - y0 < 2 * m:
        return None
    for _ in range(tries):
        x, y = float(rng.uniform(x0 + m, x1 - m)), float(rng.uniform(y0 + m, y1 - m))
        if avoid is not None and math.hypot(x - avoid[0], y - avoid[1]) < avoid[2]:
            continue
        if all(math.hypot(x - ox, y - oy) >= radius + orad + OBJECT_GAP for ox, oy, orad in occupied):
            return round(x, 4), round(y, 4)
    return None


# ----------------------------------------------------------------------------------------------------- room


def _lights(rng: np.random.Generator, width: float, depth: float, height: float) -> tuple[LightSpec, ...]:
    out = []
    for _ in range(int(rng.integers(1, 4))):
        pos = (_u(rng, 0.2 * width, 0.8 * width), _u(rng, 0.2 * depth, 0.8 * depth), round(height - 0.1, 4))
        directional = bool(rng.uniform() < 0.3)
        d = np.array([rng.uniform(-0.4, 0.4), rng.uniform(-0.4, 0.4), -1.0])
        d = d / np.linalg.norm(d)
        warm = rng.uniform(-0.1, 0.1)
        level = rng.uniform(0.35, 0.7)
        diffuse = tuple(round(float(np.clip(level * (1 + k * warm), 0, 1)), 4) for k in (1, 0, -1))
        out.append(LightSpec(pos, tuple(round(float(c), 4) for c in d), diffuse, directional))
    return tuple(out)


def _navigable(width: float, depth: float, receptacles: list[ReceptacleSpec]) -> bool:
    """Every receptacle is approachable from one connected free region that is most of the free floor."""
    free = free_cell_grid(width, depth, [r.footprint for r in receptacles])
    labels, sizes = grid_components(free)
    if not sizes:
        return False
    main = int(np.argmax(sizes)) + 1
    if sizes[main - 1] < 0.8 * int(free.sum()):
        return False
    xs = np.arange(free.shape[0]) * GRID_STEP
    ys = np.arange(free.shape[1]) * GRID_STEP
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    in_main = labels == main
    for r in receptacles:
        x0, y0, x1, y1 = r.footprint
        dx = np.maximum(np.maximum(x0 - gx, gx - x1), 0.0)
        dy = np.maximum(np.maximum(y0 - gy, gy - y1), 0.0)
        if not np.any(in_main & (np.hypot(dx, dy) <= 0.75)):
            return False
    return True


def generate_room(seed: int) -> RoomSpec:
    """The room of `seed` (any int in [0, 2**32)); the same seed always gives the identical RoomSpec."""
    _check_seed(seed)
    rng = np.random.default_rng(int(seed))
    width = GRID_STEP * int(rng.integers(16, 29))  # 4.0 .. 7.0 m
    depth = GRID_STEP * int(rng.integers(16, 29))
    wall_height = _u(rng, 2.5, 3.0)
    floor = _material(rng, textured=0.85, repeat=round(float(rng.uniform(0.5, 2.0)), 3))
    wall = _material(rng, textured=0.7, repeat=round(float(rng.uniform(0.3, 1.5)), 3))
    ambient = tuple(round(float(v), 4) for v in np.full(3, rng.uniform(0.15, 0.35)))
    lights = _lights(rng, width, depth, wall_height)

    n_rec = int(rng.integers(4, 9))
    receptacles: list[ReceptacleSpec] = []
    for _layout in range(20):
        # Kinds: a shuffled pass over all kinds first, so a room always has several different ones.
        kinds = list(rng.permutation(RECEPTACLE_KINDS))
        while len(kinds) < n_rec:
            kinds.append(RECEPTACLE_KINDS[int(rng.integers(len(RECEPTACLE_KINDS)))])
        receptacles = []
        for kind in kinds[:n_rec]:
            rec = _place_receptacle(rng, str(kind), width, depth, receptacles)
            if rec is not None:
                receptacles.append(rec)
        if len(receptacles) >= 4 and _navigable(width, depth, receptacles):
            break
    else:
        raise RuntimeError(f"room seed {seed}: no navigable furniture layout found")  # not seen in practice

    surfaces = [(ri, si, s) for ri, r in enumerate(receptacles) for si, s in enumerate(r.surfaces)]
    weights = np.array([s.area for _, _, s in surfaces])
    weights = weights / weights.sum()
    n_obj = int(rng.integers(10, 31))
    families = list(OBJECT_FAMILIES)
    occupied: dict[tuple[int, int], list[tuple[float, float, float]]] = {}
    objects: list[ObjectSpec] = []
    attempts = 0
    while len(objects) < n_obj and attempts < 40 * n_obj:
        attempts += 1
        family = families[int(rng.integers(len(families)))]
        geoms, radius, height = _scale(OBJECT_FAMILIES[family](rng), OBJECT_SCALE)
        ri, si, surface = surfaces[int(rng.choice(len(surfaces), p=weights))]
        spot = sample_spot(surface, radius, height, occupied.setdefault((ri, si), []), rng)
        if spot is None:
            continue
        occupied[(ri, si)].append((spot[0], spot[1], radius))
        objects.append(
            ObjectSpec(
                family,
                tuple(geoms),
                round(radius, 5),
                round(height, 5),
                ri,
                si,
                (spot[0], spot[1], round(surface.z + DROP_GAP, 4)),
                round(float(rng.uniform(0.0, 360.0)), 3),
            )
        )
    if len(objects) < 10:
        raise RuntimeError(f"room seed {seed}: only {len(objects)} objects fit")  # not seen in practice
    return RoomSpec(
        int(seed), width, depth, wall_height, floor, wall, ambient, lights, tuple(receptacles), tuple(objects)
    )


# ------------------------------------------------------------------------------------------ configurations


def configure_room(spec: RoomSpec, configuration: int) -> RoomSpec:
    """Configuration `configuration` of a room: the same furniture and the same object instances (shape,
    size, colours), with every object re-placed at random on any receptacle surface, and new floor and wall
    materials and lighting. Configuration 0 is the room itself. Training data uses 5 per room (the paper's
    randomised configurations); an object keeps its index, so its instance id is the same in all of them."""
    if isinstance(configuration, bool) or not isinstance(configuration, int) or configuration < 0:
        raise ValueError(f"configuration must be an int >= 0, got {configuration!r}")
    if configuration == 0:
        return spec
    rng = np.random.default_rng([spec.seed, configuration])
    floor = _material(rng, textured=0.85, repeat=round(float(rng.uniform(0.5, 2.0)), 3))
    wall = _material(rng, textured=0.7, repeat=round(float(rng.uniform(0.3, 1.5)), 3))
    ambient = tuple(round(float(v), 4) for v in np.full(3, rng.uniform(0.15, 0.35)))
    lights = _lights(rng, spec.width, spec.depth, spec.wall_height)
    surfaces = [(ri, si, s) for ri, r in enumerate(spec.receptacles) for si, s in enumerate(r.surfaces)]
    weights = np.array([s.area for _, _, s in surfaces])
    weights = weights / weights.sum()
    occupied: dict[tuple[int, int], list[tuple[float, float, float]]] = {}
    objects: list[ObjectSpec] = []
    for obj in spec.objects:
        placed = None
        for _ in range(20):
            ri, si, surface = surfaces[int(rng.choice(len(surfaces), p=weights))]
            spot = sample_spot(surface, obj.radius, obj.height, occupied.setdefault((ri, si), []), rng)
            if spot is not None:
                placed = (ri, si, (spot[0], spot[1], round(surface.z + DROP_GAP, 4)))
                occupied[(ri, si)].append((spot[0], spot[1], obj.radius))
                break
        if placed is None:  # keep its place in the original room; the world settles or parks it
            placed = (obj.receptacle, obj.surface, obj.position)
        objects.append(
            replace(
                obj,
                receptacle=placed[0],
                surface=placed[1],
                position=placed[2],
                yaw_deg=round(float(rng.uniform(0.0, 360.0)), 3),
            )
        )
    return replace(spec, floor=floor, wall=wall, ambient=ambient, lights=lights, objects=tuple(objects))
