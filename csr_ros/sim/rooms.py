"""Rooms from a seed: walls, appearance, receptacles and pickupable objects (pure numpy, no mujoco).

`generate_room(seed)` is a pure function of the seed (one `np.random.default_rng(seed)` drives every draw).
The room occupies [0, width] x [0, depth] in the room (MuJoCo world) frame, z up, floor at z = 0; the walls'
inner faces lie on those bounds. Widths and depths are multiples of the agent's 0.25 m grid step. The room is
a `RoomSpec` (room_spec.py); its appearance (appearance.py), furniture (receptacles.py) and objects
(objects.py) are drawn by their own modules, in a fixed order.

Seed splits (`SEED_SPLITS`): train [0, 100000), val [100000, 110000), test [200000, 210000), disjoint;
seeds outside them are rejected by `split_of` (generate_room accepts any seed in [0, 2**32), so ad hoc
rooms are possible).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from csr_ros.sim.agent import GRID_STEP, free_cell_grid, grid_components
from csr_ros.sim.appearance import draw, room_appearance
from csr_ros.sim.objects import OBJECT_FAMILIES, OBJECT_SCALE, sample_spot, scale
from csr_ros.sim.receptacles import RECEPTACLE_KINDS, place_receptacle
from csr_ros.sim.room_spec import ObjectSpec, ReceptacleSpec, RoomSpec

__all__ = [
    "DROP_GAP",
    "MAX_SEED",
    "SEED_SPLITS",
    "configure_room",
    "generate_room",
    "split_of",
    "split_seeds",
]

DROP_GAP = 0.01  # metres between a surface and an object's lowest point when it is dropped
MAX_SEED = 2**32

SEED_SPLITS: dict[str, tuple[int, int]] = {
    "train": (0, 100_000),
    "val": (100_000, 110_000),
    "test": (200_000, 210_000),
}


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


# ----------------------------------------------------------------------------------------------------- room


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
    wall_height = draw(rng, 2.5, 3.0)
    floor, wall, ambient, lights = room_appearance(rng, width, depth, wall_height)

    n_rec = int(rng.integers(4, 9))
    receptacles: list[ReceptacleSpec] = []
    for _layout in range(20):
        # Kinds: a shuffled pass over all kinds first, so a room always has several different ones.
        kinds = list(rng.permutation(RECEPTACLE_KINDS))
        while len(kinds) < n_rec:
            kinds.append(RECEPTACLE_KINDS[int(rng.integers(len(RECEPTACLE_KINDS)))])
        receptacles = []
        for kind in kinds[:n_rec]:
            rec = place_receptacle(rng, str(kind), width, depth, receptacles)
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
        geoms, radius, height = scale(OBJECT_FAMILIES[family](rng), OBJECT_SCALE)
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
    floor, wall, ambient, lights = room_appearance(rng, spec.width, spec.depth, spec.wall_height)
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
