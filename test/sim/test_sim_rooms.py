"""Room generation from seeds (pure numpy: no mujoco needed) and the seed splits."""

from __future__ import annotations

import math

import numpy as np
import pytest

from csr_ros.sim.objects import OBJECT_FAMILIES
from csr_ros.sim.receptacles import FURNITURE_GAP, RECEPTACLE_KINDS, WALL_KINDS
from csr_ros.sim.rooms import SEED_SPLITS, generate_room, split_of, split_seeds

SEEDS = list(range(12)) + [100_000, 100_001, 200_000, 200_001, 2**32 - 1]


@pytest.fixture(scope="module")
def rooms():
    return {s: generate_room(s) for s in SEEDS}


def test_counts_within_ranges(rooms) -> None:
    for seed, r in rooms.items():
        assert 4.0 <= r.width <= 7.0 and 4.0 <= r.depth <= 7.0, seed
        assert abs(r.width / 0.25 - round(r.width / 0.25)) < 1e-9
        assert 4 <= len(r.receptacles) <= 8, seed
        assert 10 <= len(r.objects) <= 30, seed
        assert 1 <= len(r.lights) <= 3, seed
        assert len({rec.kind for rec in r.receptacles}) >= 3, seed
        assert {rec.kind for rec in r.receptacles} <= set(RECEPTACLE_KINDS)


def test_families_and_kinds_across_rooms(rooms) -> None:
    families = set().union(*(rooms[s].families for s in range(4)))
    assert len(families) >= 15
    assert len(OBJECT_FAMILIES) >= 15
    kinds = {rec.kind for s in range(6) for rec in rooms[s].receptacles}
    assert kinds == set(RECEPTACLE_KINDS)
    shelves = [rec for r in rooms.values() for rec in r.receptacles if rec.kind == "shelf"]
    assert shelves and all(len(s.surfaces) >= 2 for s in shelves)


def test_receptacles_inside_room_and_apart(rooms) -> None:
    for r in rooms.values():
        for k, a in enumerate(r.receptacles):
            x0, y0, x1, y1 = a.footprint
            assert 0 <= x0 < x1 <= r.width and 0 <= y0 < y1 <= r.depth
            if a.kind in WALL_KINDS:  # against a wall
                assert min(x0, y0, r.width - x1, r.depth - y1) < 0.05
            for b in r.receptacles[k + 1 :]:
                dx = max(b.footprint[0] - x1, x0 - b.footprint[2], 0.0)
                dy = max(b.footprint[1] - y1, y0 - b.footprint[3], 0.0)
                assert math.hypot(dx, dy) >= FURNITURE_GAP - 1e-9


def test_objects_on_surfaces_without_overlap(rooms) -> None:
    for r in rooms.values():
        by_surface: dict[tuple[int, int], list] = {}
        for o in r.objects:
            s = r.receptacles[o.receptacle].surfaces[o.surface]
            x, y, z = o.position
            assert s.rect[0] + o.radius <= x <= s.rect[2] - o.radius
            assert s.rect[1] + o.radius <= y <= s.rect[3] - o.radius
            assert 0 < z - s.z < 0.05
            assert o.height < s.clearance
            by_surface.setdefault((o.receptacle, o.surface), []).append(o)
        for objs in by_surface.values():
            for i, a in enumerate(objs):
                for b in objs[i + 1 :]:
                    d = math.hypot(a.position[0] - b.position[0], a.position[1] - b.position[1])
                    assert d >= a.radius + b.radius


def test_same_seed_same_room() -> None:
    assert generate_room(7) == generate_room(7)
    assert generate_room(7) != generate_room(8)


def test_textures_and_lights_vary(rooms) -> None:
    builtins = {r.floor.texture.builtin for r in rooms.values() if r.floor.texture is not None}
    assert len(builtins) >= 2
    assert len({r.lights for r in rooms.values()}) == len(rooms)


def test_split_ranges_disjoint_and_documented() -> None:
    ranges = sorted(SEED_SPLITS.values())
    for (lo1, hi1), (lo2, hi2) in zip(ranges, ranges[1:], strict=False):
        assert lo1 < hi1 <= lo2 < hi2
    assert split_of(0) == "train" and split_of(99_999) == "train"
    assert split_of(100_000) == "val" and split_of(200_000) == "test" and split_of(209_999) == "test"
    assert len(split_seeds("val")) == 10_000
    with pytest.raises(ValueError, match="no split"):
        split_of(150_000)
    with pytest.raises(ValueError, match="unknown split"):
        split_seeds("dev")


@pytest.mark.parametrize("seed", [-1, 2**32, 1.5, "3", True, None])
def test_invalid_seeds(seed) -> None:
    with pytest.raises(ValueError, match="seed"):
        generate_room(seed)
    with pytest.raises(ValueError, match="seed"):
        split_of(seed)


def test_numpy_int_seed_accepted() -> None:
    assert generate_room(np.int64(3)) == generate_room(3)
