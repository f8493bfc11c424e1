"""A room's appearance drawn from its rng: colours, textures, materials, lights, and the rounded draws the
room specs are made of (pure numpy, no mujoco)."""

from __future__ import annotations

import colorsys

import numpy as np

from csr_ros.sim.room_spec import LightSpec, MaterialSpec, TextureSpec

__all__ = ["colour", "draw", "flat", "lights", "material", "room_appearance", "texture", "wood"]


def colour(
    rng: np.random.Generator, sat: tuple[float, float] = (0.2, 0.9), val: tuple[float, float] = (0.25, 0.95)
) -> tuple[float, float, float]:
    h = rng.uniform(0.0, 1.0)
    r, g, b = colorsys.hsv_to_rgb(h, rng.uniform(*sat), rng.uniform(*val))
    return (round(r, 4), round(g, 4), round(b, 4))


def wood(rng: np.random.Generator) -> tuple[float, float, float]:
    r, g, b = colorsys.hsv_to_rgb(rng.uniform(0.05, 0.12), rng.uniform(0.35, 0.75), rng.uniform(0.3, 0.85))
    return (round(r, 4), round(g, 4), round(b, 4))


def texture(rng: np.random.Generator, base: tuple[float, float, float], repeat: float) -> TextureSpec:
    builtin = ("checker", "gradient", "flat", "noise")[int(rng.integers(4))]
    other = colour(rng)
    # The second colour stays near the first half of the time so that not every surface is loud.
    if rng.uniform() < 0.5:
        other = tuple(round(float(np.clip(c * rng.uniform(0.6, 0.9), 0, 1)), 4) for c in base)
    if builtin == "noise":
        return TextureSpec("flat", base, other, noise=round(float(rng.uniform(0.05, 0.3)), 4), repeat=repeat)
    return TextureSpec(builtin, base, other, repeat=repeat)


def material(
    rng: np.random.Generator,
    base: tuple[float, float, float] | None = None,
    textured: float = 0.5,
    repeat: float = 1.0,
) -> MaterialSpec:
    base = colour(rng) if base is None else base
    tex = texture(rng, base, repeat) if rng.uniform() < textured else None
    rgba = (1.0, 1.0, 1.0, 1.0) if tex is not None else (*base, 1.0)
    return MaterialSpec(
        rgba, tex, round(float(rng.uniform(0.05, 0.6)), 4), round(float(rng.uniform(0.05, 0.7)), 4)
    )


def flat(rgb: tuple[float, float, float]) -> MaterialSpec:
    return MaterialSpec((*rgb, 1.0), None, 0.3, 0.3)


def draw(rng: np.random.Generator, lo: float, hi: float) -> float:
    """A uniform draw in [lo, hi) rounded to 4 decimals, as the room specs hold it."""
    return round(float(rng.uniform(lo, hi)), 4)


def lights(rng: np.random.Generator, width: float, depth: float, height: float) -> tuple[LightSpec, ...]:
    out = []
    for _ in range(int(rng.integers(1, 4))):
        pos = (
            draw(rng, 0.2 * width, 0.8 * width),
            draw(rng, 0.2 * depth, 0.8 * depth),
            round(height - 0.1, 4),
        )
        directional = bool(rng.uniform() < 0.3)
        d = np.array([rng.uniform(-0.4, 0.4), rng.uniform(-0.4, 0.4), -1.0])
        d = d / np.linalg.norm(d)
        warm = rng.uniform(-0.1, 0.1)
        level = rng.uniform(0.35, 0.7)
        diffuse = tuple(round(float(np.clip(level * (1 + k * warm), 0, 1)), 4) for k in (1, 0, -1))
        out.append(LightSpec(pos, tuple(round(float(c), 4) for c in d), diffuse, directional))
    return tuple(out)


def room_appearance(
    rng: np.random.Generator, width: float, depth: float, height: float
) -> tuple[MaterialSpec, MaterialSpec, tuple[float, float, float], tuple[LightSpec, ...]]:
    """(floor material, wall material, ambient light, lights) of a room, drawn in that order."""
    floor = material(rng, textured=0.85, repeat=round(float(rng.uniform(0.5, 2.0)), 3))
    wall = material(rng, textured=0.7, repeat=round(float(rng.uniform(0.3, 1.5)), 3))
    ambient = tuple(round(float(v), 4) for v in np.full(3, rng.uniform(0.15, 0.35)))
    return floor, wall, ambient, lights(rng, width, depth, height)
