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

# The grid world's action effects (RoomR's): moves step GRID_STEP_M along the heading (MoveLeft: the agent's
# left, counter-clockwise), rotations turn YAW_STEP_DEG, looks tilt HORIZON_STEP_DEG within HORIZONS_DEG.
GRID_STEP_M = 0.25
YAW_STEP_DEG = 90
HORIZON_STEP_DEG = 30
YAWS_DEG: tuple[int, ...] = (0, 90, 180, 270)
HORIZONS_DEG: tuple[int, ...] = (-30, 0, 30, 60)
MOVE_HEADING_DEG: dict[str, int] = {"MoveAhead": 0, "MoveBack": 180, "MoveLeft": 90, "MoveRight": -90}


def grid_action_pose(pose: AgentPose, action: str) -> AgentPose | None:
    """The pose a navigation action leads to on the grid world, free floor assumed; None for an action that
    is not a navigation action or a look beyond HORIZONS_DEG. Moves land on the nearest grid position."""
    if action in MOVE_HEADING_DEG:
        heading = math.radians(pose.yaw_deg + MOVE_HEADING_DEG[action])
        i = round(pose.x / GRID_STEP_M + math.cos(heading))
        j = round(pose.y / GRID_STEP_M + math.sin(heading))
        return AgentPose(i * GRID_STEP_M, j * GRID_STEP_M, pose.yaw_deg, pose.horizon_deg)
    if action in ("RotateLeft", "RotateRight"):
        delta = YAW_STEP_DEG if action == "RotateLeft" else -YAW_STEP_DEG
        return AgentPose(pose.x, pose.y, float((int(round(pose.yaw_deg)) + delta) % 360), pose.horizon_deg)
    if action in ("LookUp", "LookDown"):
        tilt = -HORIZON_STEP_DEG if action == "LookUp" else HORIZON_STEP_DEG
        horizon = int(round(pose.horizon_deg)) + tilt
        return AgentPose(pose.x, pose.y, pose.yaw_deg, float(horizon)) if horizon in HORIZONS_DEG else None
    return None
