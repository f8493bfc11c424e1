"""Shared plain types of the CSR core: phases, agent poses and the action vocabulary."""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum


class Phase(IntEnum):
    """The two trajectories of a rearrangement episode (values match csr_msgs/AgentStep)."""

    WALKTHROUGH = 0
    UNSHUFFLE = 1


@dataclass(frozen=True)
class AgentPose:
    """Agent pose on the floor plane.

    x, y: metres in the room (world) frame; yaw_deg: heading in degrees, counter-clockwise from +x;
    horizon_deg: camera pitch in degrees, positive looking down (AI2-THOR convention).
    """

    x: float
    y: float
    yaw_deg: float
    horizon_deg: float

    def __post_init__(self) -> None:
        for name in ("x", "y", "yaw_deg", "horizon_deg"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"AgentPose.{name} must be finite, got {getattr(self, name)!r}")


# Navigation actions of the agent (paper, Sec. 4 / RoomR) and the interaction actions.
NAVIGATION_ACTIONS: tuple[str, ...] = (
    "MoveAhead",
    "MoveBack",
    "MoveLeft",
    "MoveRight",
    "RotateLeft",
    "RotateRight",
    "LookUp",
    "LookDown",
)
PICKUP = "Pickup"
PLACE = "Place"
ACTIONS: tuple[str, ...] = NAVIGATION_ACTIONS + (PICKUP, PLACE)

# Actions whose effect another action exactly undoes on a grid world.
INVERSE_ACTIONS: dict[str, str] = {
    "MoveAhead": "MoveBack",
    "MoveBack": "MoveAhead",
    "MoveLeft": "MoveRight",
    "MoveRight": "MoveLeft",
    "RotateLeft": "RotateRight",
    "RotateRight": "RotateLeft",
    "LookUp": "LookDown",
    "LookDown": "LookUp",
}
