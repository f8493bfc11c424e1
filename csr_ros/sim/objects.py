"""Pickupable objects: the 20 procedural families of `OBJECT_FAMILIES` (primitives, composites and convex
meshes given as vertex lists) and where one fits on a surface (pure numpy, no mujoco).

Every object's geoms are given in its body frame with the lowest point at z = 0, so an object stands
"upright" with an identity (or pure yaw) orientation and its drop height is simply the surface height plus a
small gap.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from csr_ros.sim.appearance import colour, draw, flat, material, wood
from csr_ros.sim.room_spec import GeomSpec, MaterialSpec, SurfaceSpec

__all__ = ["OBJECT_FAMILIES", "OBJECT_GAP", "OBJECT_SCALE", "sample_spot", "scale"]

# -------------------------------------------------------------------------------------------------- objects
# Builders return (geoms with the lowest point at z = 0, xy circumradius, height).

_Obj = tuple[list[GeomSpec], float, float]


def _obj_mat(rng: np.random.Generator) -> MaterialSpec:
    return material(rng, textured=0.5, repeat=1.0)


def _box_family(rng: np.random.Generator, cube: bool = False) -> _Obj:
    if cube:
        a = draw(rng, 0.03, 0.065)
        s = (a, a, a)
    else:
        s = (draw(rng, 0.03, 0.085), draw(rng, 0.025, 0.07), draw(rng, 0.02, 0.08))
    return [GeomSpec("box", s, (0.0, 0.0, s[2]), _obj_mat(rng))], math.hypot(s[0], s[1]), 2 * s[2]


def _cylinder(rng: np.random.Generator) -> _Obj:
    r, hh = draw(rng, 0.025, 0.055), draw(rng, 0.035, 0.1)
    return [GeomSpec("cylinder", (r, hh), (0.0, 0.0, hh), _obj_mat(rng))], r, 2 * hh


def _sphere(rng: np.random.Generator) -> _Obj:
    r = draw(rng, 0.03, 0.065)
    return [GeomSpec("sphere", (r,), (0.0, 0.0, r), _obj_mat(rng))], r, 2 * r


def _capsule(rng: np.random.Generator) -> _Obj:
    r, hl = draw(rng, 0.02, 0.035), draw(rng, 0.04, 0.08)
    return [GeomSpec("capsule", (r, hl), (0.0, 0.0, r), _obj_mat(rng), euler=(0.0, 90.0, 0.0))], hl + r, 2 * r


def _ellipsoid(rng: np.random.Generator) -> _Obj:
    a, b, c = draw(rng, 0.04, 0.075), draw(rng, 0.03, 0.055), draw(rng, 0.022, 0.035)
    return [GeomSpec("ellipsoid", (a, b, c), (0.0, 0.0, c), _obj_mat(rng))], a, 2 * c


def _mug(rng: np.random.Generator) -> _Obj:
    r, hh = draw(rng, 0.035, 0.05), draw(rng, 0.04, 0.06)
    m = _obj_mat(rng)
    inner = flat(colour(rng, (0.0, 0.3), (0.1, 0.3)))
    t, reach = 0.008, draw(rng, 0.025, 0.035)
    geoms = [
        GeomSpec("cylinder", (r, hh), (0.0, 0.0, hh), m),
        GeomSpec("cylinder", (r * 0.85, 0.002), (0.0, 0.0, 2 * hh + 0.001), inner, visual=True),
        GeomSpec("box", (reach / 2, t, t), (r + reach / 2, 0.0, hh * 1.6), m),
        GeomSpec("box", (reach / 2, t, t), (r + reach / 2, 0.0, hh * 0.4), m),
        GeomSpec("box", (t, t, hh * 0.6 + t), (r + reach, 0.0, hh), m),
    ]
    return geoms, r + reach + t, 2 * hh


def _bottle(rng: np.random.Generator) -> _Obj:
    r, hh = draw(rng, 0.028, 0.042), draw(rng, 0.06, 0.09)
    nr, nh = draw(rng, 0.011, 0.017), draw(rng, 0.025, 0.04)
    body = _obj_mat(rng)
    cap = flat(colour(rng))
    geoms = [
        GeomSpec("cylinder", (r, hh), (0.0, 0.0, hh), body),
        GeomSpec("ellipsoid", (r, r, r * 0.6), (0.0, 0.0, 2 * hh), body),
        GeomSpec("cylinder", (nr, nh), (0.0, 0.0, 2 * hh + nh), body),
        GeomSpec("cylinder", (nr * 1.15, 0.008), (0.0, 0.0, 2 * hh + 2 * nh), cap),
    ]
    return geoms, r, 2 * hh + 2 * nh + 0.008


def _book(rng: np.random.Generator) -> _Obj:
    a, b, c = draw(rng, 0.07, 0.11), draw(rng, 0.05, 0.08), draw(rng, 0.01, 0.022)
    cover = _obj_mat(rng)
    pages = flat((0.93, 0.91, 0.85))
    geoms = [
        GeomSpec("box", (a, b, c), (0.0, 0.0, c), cover),
        GeomSpec("box", (a - 0.004, 0.002, c - 0.003), (0.0, b, c), pages, visual=True),
        GeomSpec("box", (0.002, b - 0.004, c - 0.003), (a, 0.0, c), pages, visual=True),
    ]
    return geoms, math.hypot(a, b), 2 * c


def _plate(rng: np.random.Generator) -> _Obj:
    r, hh = draw(rng, 0.07, 0.11), draw(rng, 0.006, 0.01)
    m = _obj_mat(rng)
    geoms = [
        GeomSpec("cylinder", (r, hh), (0.0, 0.0, hh), m),
        GeomSpec("cylinder", (r * 0.7, 0.001), (0.0, 0.0, 2 * hh + 0.0005), flat(colour(rng)), visual=True),
    ]
    return geoms, r, 2 * hh


def _bowl(rng: np.random.Generator) -> _Obj:
    r, h = draw(rng, 0.055, 0.08), draw(rng, 0.035, 0.05)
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
    r, hh = draw(rng, 0.027, 0.036), draw(rng, 0.05, 0.065)
    metal = flat(colour(rng, (0.0, 0.1), (0.6, 0.85)))
    label = _obj_mat(rng)
    geoms = [
        GeomSpec("cylinder", (r, hh), (0.0, 0.0, hh), metal),
        GeomSpec("cylinder", (r + 0.001, hh * 0.7), (0.0, 0.0, hh), label, visual=True),
    ]
    return geoms, r + 0.001, 2 * hh


def _dumbbell(rng: np.random.Generator) -> _Obj:
    wr, ww, bl = draw(rng, 0.03, 0.045), draw(rng, 0.015, 0.025), draw(rng, 0.05, 0.08)
    bar = flat(colour(rng, (0.0, 0.1), (0.3, 0.7)))
    weight = _obj_mat(rng)
    geoms = [GeomSpec("cylinder", (0.012, bl), (0.0, 0.0, wr), bar, euler=(0.0, 90.0, 0.0))]
    for sx in (-1, 1):
        geoms.append(
            GeomSpec("cylinder", (wr, ww), (sx * (bl + ww), 0.0, wr), weight, euler=(0.0, 90.0, 0.0))
        )
    return geoms, math.hypot(bl + 2 * ww, wr), 2 * wr


def _hammer(rng: np.random.Generator) -> _Obj:
    hl, hw = draw(rng, 0.1, 0.15), draw(rng, 0.01, 0.015)
    head_x, head_y, head_z = draw(rng, 0.015, 0.022), draw(rng, 0.04, 0.06), draw(rng, 0.015, 0.02)
    handle = material(rng, wood(rng), textured=0.3)
    head = flat(colour(rng, (0.0, 0.15), (0.3, 0.7)))
    geoms = [
        GeomSpec("box", (hl, hw, hw), (0.0, 0.0, head_z), handle),
        GeomSpec("box", (head_x, head_y, head_z), (hl + head_x, 0.0, head_z), head),
    ]
    return geoms, math.hypot(hl + 2 * head_x, head_y), 2 * head_z


def _lblock(rng: np.random.Generator) -> _Obj:
    a, b, t, c = draw(rng, 0.04, 0.07), draw(rng, 0.02, 0.04), draw(rng, 0.012, 0.02), draw(rng, 0.035, 0.06)
    m = _obj_mat(rng)
    geoms = [
        GeomSpec("box", (a, b, t), (0.0, 0.0, t), m),
        GeomSpec("box", (t, b, c), (-a + t, 0.0, c), m),
    ]
    return geoms, math.hypot(a, b), 2 * c


def _tblock(rng: np.random.Generator) -> _Obj:
    a, b, t = draw(rng, 0.045, 0.075), draw(rng, 0.013, 0.022), draw(rng, 0.015, 0.03)
    stem = draw(rng, 0.035, 0.06)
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
    s, h = draw(rng, 0.035, 0.065), draw(rng, 0.05, 0.1)
    v = [(-s, -s, 0.0), (s, -s, 0.0), (s, s, 0.0), (-s, s, 0.0), (0.0, 0.0, h)]
    return [_mesh(v, rng)], s * math.sqrt(2), h


def _wedge(rng: np.random.Generator) -> _Obj:
    a, b, h = draw(rng, 0.04, 0.08), draw(rng, 0.03, 0.06), draw(rng, 0.03, 0.07)
    v = [(-a, -b, 0.0), (a, -b, 0.0), (a, b, 0.0), (-a, b, 0.0), (-a, -b, h), (-a, b, h)]
    return [_mesh(v, rng)], math.hypot(a, b), h


def _prism(rng: np.random.Generator, sides: int) -> _Obj:
    r, h = draw(rng, 0.03, 0.06), draw(rng, 0.03, 0.1)
    v = []
    for z in (0.0, h):
        for k in range(sides):
            ang = 2 * math.pi * k / sides
            v.append((r * math.cos(ang), r * math.sin(ang), z))
    return [_mesh(v, rng)], r, h


def _cone(rng: np.random.Generator) -> _Obj:
    r, h = draw(rng, 0.03, 0.06), draw(rng, 0.06, 0.12)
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


def scale(obj: _Obj, k: float) -> _Obj:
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
