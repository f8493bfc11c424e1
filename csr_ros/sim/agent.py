"""The grid agent: navigability of the floor and the semantics of the ten navigation actions.

Positions are multiples of GRID_STEP = 0.25 m in the room frame, yaw is in {0, 90, 180, 270} degrees
(counter-clockwise from +x), horizon in {-30, 0, 30, 60} degrees (positive looks down).

Occupancy: a grid position is free when a disc of AGENT_RADIUS around it lies inside the walls ([0, width] x
[0, depth]) and does not touch any receptacle footprint (axis-aligned rectangles). Pickupable objects never
block the agent (they normally sit on receptacles; one dropped on the floor can be walked through).

Actions: MoveAhead / MoveBack / MoveLeft / MoveRight step 0.25 m along yaw, yaw + 180, yaw + 90 (the agent's
left, counter-clockwise) and yaw - 90; RotateLeft: yaw + 90; RotateRight: yaw - 90; LookUp: horizon - 30;
LookDown: horizon + 30; Crouch / Stand: lower the camera by CROUCH_DROP_M (csr_ros.core.types) or raise it
back, without moving (moves, turns and looks keep the stance). A move into an occupied cell, a look beyond
[-30, 60], a Crouch when crouching, a Stand when standing or an unknown action fails: success False and the
pose is returned unchanged.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from csr_ros.core.types import (
    GRID_STEP_M,
    HORIZONS_DEG,
    MOVE_HEADING_DEG,
    NAVIGATION_ACTIONS,
    YAWS_DEG,
    AgentPose,
    grid_action_pose,
)

if TYPE_CHECKING:
    from csr_ros.sim.room_spec import RoomSpec

# The action effects live in the core (grid_action_pose), where the executor's floor graph uses them too.
GRID_STEP = GRID_STEP_M
AGENT_RADIUS = 0.2
YAWS: tuple[int, ...] = YAWS_DEG
HORIZONS: tuple[int, ...] = HORIZONS_DEG


def free_cell_grid(
    width: float,
    depth: float,
    footprints: Sequence[tuple[float, float, float, float]],
    radius: float = AGENT_RADIUS,
    step: float = GRID_STEP,
) -> np.ndarray:
    """Bool array (nx, ny): cell (i, j) at (i * step, j * step) is free for a disc of `radius`."""
    nx, ny = int(round(width / step)) + 1, int(round(depth / step)) + 1
    gx, gy = np.meshgrid(np.arange(nx) * step, np.arange(ny) * step, indexing="ij")
    eps = 1e-9
    free = (
        (gx - radius >= -eps)
        & (gx + radius <= width + eps)
        & (gy - radius >= -eps)
        & (gy + radius <= depth + eps)
    )
    for x0, y0, x1, y1 in footprints:
        dx = np.maximum(np.maximum(x0 - gx, gx - x1), 0.0)
        dy = np.maximum(np.maximum(y0 - gy, gy - y1), 0.0)
        free &= np.hypot(dx, dy) >= radius
    return free


def grid_components(free: np.ndarray) -> tuple[np.ndarray, list[int]]:
    """4-connected components of free cells: labels (0 = blocked, 1.. = component) and component sizes."""
    labels = np.zeros(free.shape, np.int32)
    sizes: list[int] = []
    for start in zip(*np.nonzero(free), strict=True):
        if labels[start]:
            continue
        label = len(sizes) + 1
        labels[start] = label
        queue, count = deque([start]), 0
        while queue:
            i, j = queue.popleft()
            count += 1
            for ni, nj in ((i + 1, j), (i - 1, j), (i, j + 1), (i, j - 1)):
                if (
                    0 <= ni < free.shape[0]
                    and 0 <= nj < free.shape[1]
                    and free[ni, nj]
                    and not labels[ni, nj]
                ):
                    labels[ni, nj] = label
                    queue.append((ni, nj))
        sizes.append(count)
    return labels, sizes


class GridNavigator:
    """Occupancy and action semantics for one room (receptacles are the only obstacles besides walls)."""

    def __init__(self, spec: RoomSpec, radius: float = AGENT_RADIUS) -> None:
        self.spec = spec
        self.radius = radius
        self.free = free_cell_grid(spec.width, spec.depth, [r.footprint for r in spec.receptacles], radius)

    def cell(self, x: float, y: float) -> tuple[int, int] | None:
        """Grid index of (x, y), or None when it is not on the grid (within 1 mm) or outside the room."""
        i, j = round(x / GRID_STEP), round(y / GRID_STEP)
        if abs(i * GRID_STEP - x) > 1e-3 or abs(j * GRID_STEP - y) > 1e-3:
            return None
        if not (0 <= i < self.free.shape[0] and 0 <= j < self.free.shape[1]):
            return None
        return i, j

    def is_free(self, x: float, y: float) -> bool:
        """True when (x, y) is a grid position the agent may stand on."""
        c = self.cell(x, y)
        return c is not None and bool(self.free[c])

    def is_valid_pose(self, pose: AgentPose) -> bool:
        """On a free grid cell, with a yaw of YAWS and a horizon of HORIZONS."""
        return (
            self.is_free(pose.x, pose.y)
            and int(round(pose.yaw_deg)) % 360 in YAWS
            and abs(pose.yaw_deg - round(pose.yaw_deg)) < 1e-6
            and int(round(pose.horizon_deg)) in HORIZONS
        )

    def step(self, pose: AgentPose, action: str) -> tuple[AgentPose, bool]:
        """The pose after `action` and whether it succeeded; on failure the input pose comes back."""
        if action not in NAVIGATION_ACTIONS:
            return pose, False
        nxt = grid_action_pose(pose, action)
        if nxt is None or (action in MOVE_HEADING_DEG and not self.is_free(nxt.x, nxt.y)):
            return pose, False
        return nxt, True

    def reachable_positions(self, start: tuple[float, float]) -> list[tuple[float, float]]:
        """Free grid positions reachable from `start` by moves (BFS order, start first); [] if not free."""
        c = self.cell(*start)
        if c is None or not self.free[c]:
            return []
        seen = {c}
        order = [c]
        queue = deque([c])
        while queue:
            i, j = queue.popleft()
            for n in ((i + 1, j), (i - 1, j), (i, j + 1), (i, j - 1)):
                if (
                    n not in seen
                    and 0 <= n[0] < self.free.shape[0]
                    and 0 <= n[1] < self.free.shape[1]
                    and self.free[n]
                ):
                    seen.add(n)
                    order.append(n)
                    queue.append(n)
        return [(i * GRID_STEP, j * GRID_STEP) for i, j in order]

    def largest_component(self) -> list[tuple[float, float]]:
        """Free grid positions of the largest connected free region, sorted by (x, y)."""
        labels, sizes = grid_components(self.free)
        if not sizes:
            return []
        main = int(np.argmax(sizes)) + 1
        return [(i * GRID_STEP, j * GRID_STEP) for i, j in zip(*np.nonzero(labels == main), strict=True)]
