"""Room configurations and random-pose training captures."""

from __future__ import annotations

import numpy as np
import pytest

from csr_ros.sim.captures import capture_room
from csr_ros.sim.rooms import configure_room, generate_room


def test_configurations_keep_the_room_and_move_the_objects() -> None:
    base = generate_room(5)
    assert configure_room(base, 0) is base
    other = configure_room(base, 3)
    assert other.receptacles == base.receptacles
    assert [(o.family, o.geoms, o.radius, o.height) for o in other.objects] == [
        (o.family, o.geoms, o.radius, o.height) for o in base.objects
    ]
    moved = [
        np.hypot(a.position[0] - b.position[0], a.position[1] - b.position[1]) > 0.05
        for a, b in zip(base.objects, other.objects, strict=True)
    ]
    assert np.mean(moved) > 0.7
    assert (other.floor, other.wall, other.lights) != (base.floor, base.wall, base.lights)
    assert configure_room(base, 3) == other
    with pytest.raises(ValueError, match="configuration"):
        configure_room(base, -1)


def test_captures_are_deterministic_and_cover_configurations() -> None:
    first = list(capture_room(8, configurations=2, poses_per_configuration=4))
    again = list(capture_room(8, configurations=2, poses_per_configuration=4))
    assert [c.configuration for c in first] == [0, 0, 0, 0, 1, 1, 1, 1]
    assert len({c.pose for c in first[:4]}) == 4
    for a, b in zip(first, again, strict=True):
        assert a.pose == b.pose and np.array_equal(a.rgb, b.rgb) and np.array_equal(a.boxes, b.boxes)
    assert all(c.rgb.shape == (224, 224, 3) and len(c.boxes) == len(c.instance_ids) for c in first)
    assert sum(len(c.boxes) for c in first) > 0
    spec = generate_room(8)
    receptacles = len(spec.receptacles)
    for c in first:
        assert np.array_equal(c.pickupable, c.instance_ids >= receptacles)
    with pytest.raises(ValueError, match="at least one"):
        next(capture_room(8, configurations=0))
