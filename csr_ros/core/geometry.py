"""3D grounding of detections: pinhole intrinsics, camera poses, lifting boxes with depth, and visibility.

Conventions:
- Pixels: the image spans [0, W] x [0, H] (pixel edges, as the boxes do), so pixel (column i, row j) has its
  centre at (i + 0.5, j + 0.5) and the principal point of an ideal camera is (W/2, H/2).
- Camera frame: REP 103's optical frame, x right, y down, z forward; a point (x, y, z) projects to
  u = cx + fx x / z, v = cy + fy y / z.
- Depth: planar (z along the optical axis) in metres, REP 118; 0, NaN, Inf and anything outside the
  configured range are "no reading".
- Camera pose: a 4x4 T_room_camera (the camera frame's pose in the room frame).

A box is lifted from the depth of its CENTRAL region (the middle `central_fraction` of its width and height),
which on a box around an object is mostly the object, not what lies behind it: the median depth there, then
the pixels within a band of that median are back-projected and their coordinate-wise median is the position.
The extent is the diagonal of the box at that depth. Lifting fails (valid = False, position 0) when too few
central pixels have a reading, never with NaN further down.

Visibility ("was this place seen from that view?"): the place projects inside the image in front of the
camera, within range, and the depth there is not nearer than the place (minus a tolerance): a nearer reading
means something stood in front of it, so the view is no evidence about the place. A view that saw a place
saw it FREE when the depth there reads beyond the place by a margin: the ray passed through where an object
stood, as Khronos's free-space check has it. An object still standing there reads at its own surface.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np

__all__ = [
    "ROOM_FRAME_ID",
    "CameraView",
    "ground_frame",
    "Intrinsics",
    "LiftConfig",
    "Lifted",
    "check_pose",
    "coarse_depth",
    "lift_boxes",
    "place_views",
    "pose_from_quaternion",
    "quaternion_from_pose",
]

# The frame_id of camera poses and of every 3D position: the room (the simulator's room frame, z up; an
# imported sequence's world frame), called `map` as REP 105 names the world-fixed frame.
ROOM_FRAME_ID = "map"
# Rotation blocks further than this from orthonormal are rejected (float32 messages carry ~1e-7).
_ROTATION_TOL = 1e-3


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of an image of width x height pixels (no distortion)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        values = (self.fx, self.fy, self.cx, self.cy)
        if not all(isinstance(v, int | float) and math.isfinite(v) for v in values):
            raise ValueError(f"intrinsics must be finite numbers, got {values}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"focal lengths must be > 0, got fx={self.fx}, fy={self.fy}")
        if not (1 <= int(self.width) <= 65535 and 1 <= int(self.height) <= 65535):
            raise ValueError(f"image size must be in [1, 65535], got {self.width}x{self.height}")

    @classmethod
    def from_matrix(cls, k: np.ndarray, width: int, height: int) -> Intrinsics:
        """From a 3x3 (or 9-element row-major) camera matrix K, as sensor_msgs/CameraInfo carries it."""
        k = np.asarray(k, dtype=np.float64).reshape(3, 3)
        return cls(float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]), int(width), int(height))

    def matrix(self) -> np.ndarray:
        """The 3x3 camera matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def as_array(self) -> np.ndarray:
        """(6,) float64 fx, fy, cx, cy, width, height (the persisted form)."""
        return np.array([self.fx, self.fy, self.cx, self.cy, self.width, self.height], np.float64)

    @classmethod
    def from_array(cls, values: np.ndarray) -> Intrinsics:
        v = np.asarray(values, dtype=np.float64).reshape(6)
        return cls(float(v[0]), float(v[1]), float(v[2]), float(v[3]), int(v[4]), int(v[5]))


def check_pose(pose: np.ndarray, name: str = "camera pose") -> np.ndarray:
    """A 4x4 float64 rigid transform; ValueError unless finite, bottom row 0 0 0 1 and a proper rotation."""
    t = np.asarray(pose, dtype=np.float64)
    if t.shape != (4, 4):
        raise ValueError(f"{name} must be 4x4, got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError(f"{name} holds NaN or Inf")
    if not np.allclose(t[3], (0.0, 0.0, 0.0, 1.0), atol=1e-9):
        raise ValueError(f"{name} bottom row must be (0, 0, 0, 1), got {t[3].tolist()}")
    r = t[:3, :3]
    if np.abs(r.T @ r - np.eye(3)).max() > _ROTATION_TOL or np.linalg.det(r) < 0:
        raise ValueError(f"{name} rotation is not a proper rotation")
    return t.copy()


def pose_from_quaternion(position: np.ndarray, quaternion_xyzw: np.ndarray) -> np.ndarray:
    """4x4 transform from a position and a unit quaternion (x, y, z, w), as geometry_msgs/Pose holds them.

    ValueError for non-finite values or a quaternion whose norm is not ~1 (a zero quaternion is no rotation).
    """
    p = np.asarray(position, dtype=np.float64).reshape(3)
    q = np.asarray(quaternion_xyzw, dtype=np.float64).reshape(4)
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
        raise ValueError("pose holds NaN or Inf")
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > 1e-3:
        raise ValueError(f"pose quaternion must be unit length, got norm {norm:.6g}")
    x, y, z, w = q / norm
    r = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    t = np.eye(4)
    t[:3, :3] = r
    t[:3, 3] = p
    return t


def quaternion_from_pose(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(position (3,), unit quaternion (x, y, z, w) with w >= 0) of a 4x4 rigid transform."""
    t = check_pose(pose)
    r = t[:3, :3]
    trace = float(np.trace(r))
    if trace > 0:
        s = 2.0 * math.sqrt(trace + 1.0)
        q = np.array([(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, s / 4])
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(max(1.0 + r[i, i] - r[j, j] - r[k, k], 1e-12))
        q = np.zeros(4)
        q[i] = s / 4
        q[j] = (r[j, i] + r[i, j]) / s
        q[k] = (r[k, i] + r[i, k]) / s
        q[3] = (r[k, j] - r[j, k]) / s
    q /= np.linalg.norm(q)
    if q[3] < 0:
        q = -q
    return t[:3, 3].copy(), q


@dataclass(frozen=True)
class LiftConfig:
    """How boxes are lifted to 3D (the detector's depth parameters)."""

    central_fraction: float = 0.5  # the middle part of the box (per side) whose depth is used
    min_valid_fraction: float = 0.1  # of the central pixels that must have a reading
    min_valid_pixels: int = 4
    band_m: float = 0.05  # pixels within band_m + band_rel * median of the median depth are the object
    band_rel: float = 0.05
    min_depth_m: float = 0.1
    max_depth_m: float = 10.0
    view_grid: int = 32  # cells a side of the coarse depth kept per frame for visibility checks

    def __post_init__(self) -> None:
        if not (isinstance(self.view_grid, int) and 1 <= self.view_grid <= 64):
            raise ValueError(f"view_grid must be an integer in [1, 64], got {self.view_grid!r}")
        if not 0.0 < self.central_fraction <= 1.0:
            raise ValueError(f"central_fraction must be in (0, 1], got {self.central_fraction}")
        if not 0.0 <= self.min_valid_fraction <= 1.0:
            raise ValueError(f"min_valid_fraction must be in [0, 1], got {self.min_valid_fraction}")
        if self.min_valid_pixels < 1:
            raise ValueError(f"min_valid_pixels must be >= 1, got {self.min_valid_pixels}")
        if not (self.band_m >= 0 and self.band_rel >= 0):
            raise ValueError("band_m and band_rel must be >= 0")
        if not 0.0 <= self.min_depth_m < self.max_depth_m or not math.isfinite(self.max_depth_m):
            raise ValueError(
                f"need 0 <= min_depth_m < max_depth_m < inf, got {self.min_depth_m}, {self.max_depth_m}"
            )


@dataclass(frozen=True, eq=False)
class Lifted:
    """Boxes lifted to 3D: positions (n, 3) float64 in the room frame, extents (n,) float32 metres, valid (n,)
    bool. Where valid is False, position and extent are 0."""

    positions: np.ndarray
    extents: np.ndarray
    valid: np.ndarray

    @classmethod
    def invalid(cls, n: int) -> Lifted:
        return cls(np.zeros((n, 3)), np.zeros(n, np.float32), np.zeros(n, bool))


def valid_depth(depth: np.ndarray, min_depth_m: float, max_depth_m: float) -> np.ndarray:
    """Mask of the pixels with a reading in range (NaN/Inf compare false, so they are excluded)."""
    with np.errstate(invalid="ignore"):
        return (depth > min_depth_m) & (depth < max_depth_m)


def _check_depth(depth: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    d = np.asarray(depth)
    if d.ndim != 2 or d.dtype.kind != "f":
        raise ValueError(f"depth must be a 2-D float array (metres), got {d.dtype} {d.shape}")
    if d.shape != (intrinsics.height, intrinsics.width):
        raise ValueError(
            f"depth is {d.shape[1]}x{d.shape[0]} but the intrinsics are for "
            f"{intrinsics.width}x{intrinsics.height}"
        )
    return d


def lift_boxes(
    boxes: np.ndarray,
    depth: np.ndarray,
    intrinsics: Intrinsics,
    camera_pose: np.ndarray,
    config: LiftConfig = LiftConfig(),
) -> Lifted:
    """3D position and extent of each box (see the module docstring); ValueError for inconsistent inputs."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    d = _check_depth(depth, intrinsics)
    t = check_pose(camera_pose)
    n = b.shape[0]
    out = Lifted.invalid(n)
    if n == 0:
        return out
    if not np.all(np.isfinite(b)):
        raise ValueError("boxes hold NaN or Inf")
    h, w = d.shape
    # The visible part of a box that runs off the image is what its pixels show.
    b = np.stack(
        [np.clip(b[:, 0], 0, w), np.clip(b[:, 1], 0, h), np.clip(b[:, 2], 0, w), np.clip(b[:, 3], 0, h)], 1
    )
    half = config.central_fraction / 2.0
    cx_box, cy_box = (b[:, 0] + b[:, 2]) / 2, (b[:, 1] + b[:, 3]) / 2
    bw, bh = b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]
    cam_points = np.zeros((n, 3))
    for k in range(n):
        x0 = int(np.clip(math.floor(cx_box[k] - half * bw[k]), 0, w - 1))
        x1 = int(np.clip(math.ceil(cx_box[k] + half * bw[k]), x0 + 1, w))
        y0 = int(np.clip(math.floor(cy_box[k] - half * bh[k]), 0, h - 1))
        y1 = int(np.clip(math.ceil(cy_box[k] + half * bh[k]), y0 + 1, h))
        patch = d[y0:y1, x0:x1]
        ok = valid_depth(patch, config.min_depth_m, config.max_depth_m)
        count = int(ok.sum())
        if count < max(config.min_valid_pixels, config.min_valid_fraction * patch.size):
            continue
        z_all = patch[ok].astype(np.float64)
        z_med = float(np.quantile(z_all, 0.5, method="lower"))  # a reading, so the band is never empty
        near = ok.copy()
        near[ok] = np.abs(z_all - z_med) <= config.band_m + config.band_rel * z_med
        rows, cols = np.nonzero(near)
        z = patch[rows, cols].astype(np.float64)
        u = x0 + cols + 0.5
        v = y0 + rows + 0.5
        pts = np.stack(
            [(u - intrinsics.cx) * z / intrinsics.fx, (v - intrinsics.cy) * z / intrinsics.fy, z], axis=1
        )
        cam_points[k] = np.median(pts, axis=0)
        out.valid[k] = True
        out.extents[k] = math.hypot(bw[k] * z_med / intrinsics.fx, bh[k] * z_med / intrinsics.fy)
    valid = out.valid
    out.positions[valid] = cam_points[valid] @ t[:3, :3].T + t[:3, 3]
    return out


@dataclass(frozen=True, eq=False)
class CameraView:
    """One frame's view for visibility checks: where the camera was and a coarse depth image.

    pose: 4x4 T_room_camera. intrinsics: of the full image. depth: (gh, gw) float32 metres, 0 = no reading,
    the median of each cell of a gh x gw grid over the full image (see `coarse_depth`).
    """

    pose: np.ndarray
    intrinsics: Intrinsics
    depth: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "pose", check_pose(self.pose, "view pose"))
        d = np.asarray(self.depth)
        if d.ndim != 2 or d.shape[0] < 1 or d.shape[1] < 1 or d.dtype.kind not in "fiu":
            raise ValueError(f"view depth must be a non-empty 2-D numeric grid, got {d.dtype} {d.shape}")
        d = d.astype(np.float32)
        if not np.all(np.isfinite(d)) or (d < 0).any():
            raise ValueError("view depth must be finite and >= 0 (0 = no reading)")
        d.setflags(write=False)
        object.__setattr__(self, "depth", d)


def coarse_depth(depth: np.ndarray, grid: tuple[int, int], min_valid_fraction: float = 0.25,
                 min_depth_m: float = 0.1, max_depth_m: float = 10.0) -> np.ndarray:  # fmt: skip
    """(gh, gw) float32: the median reading of each grid cell, 0 where under min_valid_fraction has one."""
    d = np.asarray(depth, dtype=np.float32)
    if d.ndim != 2:
        raise ValueError(f"depth must be 2-D, got shape {d.shape}")
    gh, gw = int(grid[0]), int(grid[1])
    if gh < 1 or gw < 1:
        raise ValueError(f"grid must be positive, got {grid}")
    h, w = d.shape
    ys = np.linspace(0, h, gh + 1).round().astype(int)
    xs = np.linspace(0, w, gw + 1).round().astype(int)
    masked = np.where(valid_depth(d, min_depth_m, max_depth_m), d, np.nan)
    out = np.zeros((gh, gw), np.float32)
    if h % gh == 0 and w % gw == 0:  # the common case: one vectorised median over equal blocks
        blocks = masked.reshape(gh, h // gh, gw, w // gw).transpose(0, 2, 1, 3).reshape(gh, gw, -1)
        frac = np.isfinite(blocks).mean(axis=2)
        with warnings.catch_warnings():  # an all-hole cell is expected: nanmedian warns about it
            warnings.simplefilter("ignore", RuntimeWarning)
            med = np.nanmedian(blocks, axis=2)
        out = np.where(frac >= min_valid_fraction, med, 0.0).astype(np.float32)
        return np.nan_to_num(out, nan=0.0)
    for i in range(gh):
        for j in range(gw):
            cell = masked[ys[i] : max(ys[i + 1], ys[i] + 1), xs[j] : max(xs[j + 1], xs[j] + 1)]
            good = cell[np.isfinite(cell)]
            if cell.size and good.size >= min_valid_fraction * cell.size and good.size:
                out[i, j] = float(np.median(good))
    return out


def place_views(
    points: np.ndarray,
    views: list[CameraView],
    tolerance_m: np.ndarray | float = 0.1,
    free_margin_m: np.ndarray | float = 0.05,
    min_depth_m: float = 0.1,
    max_depth_m: float = 10.0,
    margin_px: float = 2.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Two (m,) int64 counts for each room-frame point: the views that saw its place, and of those the views
    that saw it free (module docstring).

    tolerance_m: per point (or one value), how much nearer than the point the depth may read and still count
    (an object standing at the place reads nearer than its centre by about its radius). free_margin_m: per
    point (or one value), how much farther than the point the depth must read for free space (an object
    still there can read beyond its centre by up to its radius: its far side, seen past a thin front).
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    m = p.shape[0]
    seen_counts = np.zeros(m, np.int64)
    free_counts = np.zeros(m, np.int64)
    if m == 0 or not views:
        return seen_counts, free_counts
    tol = np.broadcast_to(np.asarray(tolerance_m, dtype=np.float64), (m,))
    margin = np.broadcast_to(np.asarray(free_margin_m, dtype=np.float64), (m,))
    for view in views:
        t = view.pose
        cam = (p - t[:3, 3]) @ t[:3, :3]  # R^T (p - t), row-wise
        z = cam[:, 2]
        k = view.intrinsics
        with np.errstate(divide="ignore", invalid="ignore"):
            u = k.cx + k.fx * cam[:, 0] / z
            v = k.cy + k.fy * cam[:, 1] / z
        inside = (
            (z > min_depth_m)
            & (z < max_depth_m)
            & (u >= margin_px)
            & (u < k.width - margin_px)
            & (v >= margin_px)
            & (v < k.height - margin_px)
        )
        if not inside.any():
            continue
        gh, gw = view.depth.shape
        rows = np.clip((v[inside] * gh / k.height).astype(np.int64), 0, gh - 1)
        cols = np.clip((u[inside] * gw / k.width).astype(np.int64), 0, gw - 1)
        reading = view.depth[rows, cols].astype(np.float64)
        seen = (reading > 0) & (reading >= z[inside] - tol[inside])
        free = seen & (reading > z[inside] + margin[inside])
        idx = np.flatnonzero(inside)
        seen_counts[idx[seen]] += 1
        free_counts[idx[free]] += 1
    return seen_counts, free_counts


def ground_frame(
    boxes: np.ndarray,
    depth: np.ndarray,
    intrinsics: Intrinsics,
    camera_pose: np.ndarray,
    config: LiftConfig = LiftConfig(),
) -> tuple[Lifted, CameraView]:
    """One frame's 3D grounding: its boxes lifted (`lift_boxes`) and its view (pose and coarse depth)."""
    lifted = lift_boxes(boxes, depth, intrinsics, camera_pose, config)
    grid = coarse_depth(
        depth, (config.view_grid, config.view_grid), 0.25, config.min_depth_m, config.max_depth_m
    )
    # Whole millimetres, as csr_msgs/CameraView carries them: a view decides the same in-process and via ROS.
    grid = np.round(grid.astype(np.float64) * 1000.0).astype(np.float32) / np.float32(1000.0)
    return lifted, CameraView(camera_pose, intrinsics, grid)
