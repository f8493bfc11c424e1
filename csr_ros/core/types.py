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
    horizon_deg: camera pitch in degrees, positive looking down (AI2-THOR convention); crouching: the camera
    is CROUCH_DROP_M lower than standing (AI2-THOR's Crouch / Stand), to see under shelf boards.
    """

    x: float
    y: float
    yaw_deg: float
    horizon_deg: float
    crouching: bool = False

    def __post_init__(self) -> None:
        for name in ("x", "y", "yaw_deg", "horizon_deg"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"AgentPose.{name} must be finite, got {getattr(self, name)!r}")
        object.__setattr__(self, "crouching", bool(self.crouching))  # numpy bools compare and hash alike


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
    "Crouch",
    "Stand",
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
    "Crouch": "Stand",
    "Stand": "Crouch",
}

# The grid world's action effects (RoomR's): moves step GRID_STEP_M along the heading (MoveLeft: the agent's
# left, counter-clockwise), rotations turn YAW_STEP_DEG, looks tilt HORIZON_STEP_DEG within HORIZONS_DEG.
GRID_STEP_M = 0.25
YAW_STEP_DEG = 90
HORIZON_STEP_DEG = 30
YAWS_DEG: tuple[int, ...] = (0, 90, 180, 270)
HORIZONS_DEG: tuple[int, ...] = (-30, 0, 30, 60)
MOVE_HEADING_DEG: dict[str, int] = {"MoveAhead": 0, "MoveBack": 180, "MoveLeft": 90, "MoveRight": -90}
STANCES: tuple[bool, ...] = (False, True)  # AgentPose.crouching: standing, crouching
# How much lower a crouching camera is than a standing one. From a 1.5 m eye that is 0.9 m: level with the
# board (0.65-0.9 m) over a shelf's bottom level (0.3-0.45 m), which a standing camera cannot see into.
CROUCH_DROP_M = 0.6


def eye_height_m(crouching: bool, standing_eye_height_m: float) -> float:
    """The camera's height above the floor in a stance, for a robot whose standing eye is that high."""
    return standing_eye_height_m - (CROUCH_DROP_M if crouching else 0.0)


def grid_action_pose(pose: AgentPose, action: str) -> AgentPose | None:
    """The pose a navigation action leads to on the grid world, free floor assumed; None for an action that
    is not a navigation action or a look beyond HORIZONS_DEG. Moves land on the nearest grid position."""
    if action in MOVE_HEADING_DEG:
        heading = math.radians(pose.yaw_deg + MOVE_HEADING_DEG[action])
        i = round(pose.x / GRID_STEP_M + math.cos(heading))
        j = round(pose.y / GRID_STEP_M + math.sin(heading))
        return AgentPose(i * GRID_STEP_M, j * GRID_STEP_M, pose.yaw_deg, pose.horizon_deg, pose.crouching)
    if action in ("RotateLeft", "RotateRight"):
        delta = YAW_STEP_DEG if action == "RotateLeft" else -YAW_STEP_DEG
        yaw = float((int(round(pose.yaw_deg)) + delta) % 360)
        return AgentPose(pose.x, pose.y, yaw, pose.horizon_deg, pose.crouching)
    if action in ("LookUp", "LookDown"):
        tilt = -HORIZON_STEP_DEG if action == "LookUp" else HORIZON_STEP_DEG
        horizon = int(round(pose.horizon_deg)) + tilt
        if horizon not in HORIZONS_DEG:
            return None
        return AgentPose(pose.x, pose.y, pose.yaw_deg, float(horizon), pose.crouching)
    if action in ("Crouch", "Stand"):
        crouching = action == "Crouch"
        if pose.crouching == crouching:
            return None  # already there: the action fails, as AI2-THOR's does
        return AgentPose(pose.x, pose.y, pose.yaw_deg, pose.horizon_deg, crouching)
    return None
