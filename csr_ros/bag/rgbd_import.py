"""Real RGB-D sequences as episode bags: a 7-Scenes / 3DMatch folder or a TUM RGB-D folder becomes a
walkthrough bag and an unshuffle bag with the topics the simulator's bags carry (image, depth, camera_info,
camera pose, agent step), so bag_player, the nodes and `read_episode` take them as they are.

Formats:
- "7scenes" (also 3DMatch): `frame-XXXXXX.color.{jpg,png}`, `frame-XXXXXX.depth.png` (16-bit, millimetres;
  0 and 65535 are no reading), `frame-XXXXXX.pose.txt` (4x4 camera-to-world, metres) and a 3x3 K in
  `camera-intrinsics.txt`. The world frame is the reconstruction's: y points down (the first camera's).
- "tum": `rgb.txt` and `depth.txt` (`timestamp path` lines), `groundtruth.txt` (`timestamp tx ty tz qx qy qz
  qw`); depth 16-bit at 5000 per metre; each colour frame takes the depth and the pose nearest in time,
  within 20 ms, and a frame with neither is left out. The world frame is the motion capture's: z points up.
  TUM folders carry no K: give one, or the ROS default of the TUM site (fx = fy = 525, c = (319.5, 239.5)).

The map frame. Camera poses are written in frame `map`, which is z up as REP 103 asks and as the simulator's
room is: a world whose up axis is -y (7-Scenes) is turned by MAP_FROM_WORLD (map x = world x, map y = world
z, map z = -world y); a z-up world is kept as it is. So the floor plane is the map's x-y for every source,
and the AgentPose, the 3D node positions and the planner's target poses all live in one z-up frame.

What the AgentStep means for real data. There are no ground-truth boxes (the detections topic is empty), no
grid actions and no simulator pose. The step's pose is the camera's, put on the floor plane of the map: x
and y are the camera's position, yaw_deg its heading about z and horizon_deg its pitch, positive looking
down. The action is "" (no grid action) and always
succeeds, so the state graph records each pose as a state but no transitions between them: a plan over it
has no grid path, only the camera poses that saw each object.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from csr_ros.bag.episode_bag import DEFAULT_START_TIME_NS, EpisodeBagWriter
from csr_ros.core.geometry import pose_from_quaternion
from csr_ros.core.types import AgentPose, Phase
from csr_ros.sim.types import Observation

__all__ = [
    "FORMATS",
    "RGBDFrame",
    "RGBDSequence",
    "SequenceError",
    "agent_pose",
    "detect_format",
    "import_sequence",
    "load_frame",
    "map_pose",
    "read_7scenes",
    "read_sequence",
    "read_tum",
]

FORMATS = ("7scenes", "tum")
DEPTH_SCALE = {"7scenes": 1000.0, "tum": 5000.0}  # depth units per metre
UP_AXIS = {"7scenes": "-y", "tum": "+z"}
# The z-up map frame from a world with this up axis (a proper rotation: map z = the world's up).
MAP_FROM_WORLD = {
    "-y": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]),
    "+z": np.eye(3),
}
TUM_DEFAULT_K = np.array([[525.0, 0.0, 319.5], [0.0, 525.0, 239.5], [0.0, 0.0, 1.0]])
TUM_MAX_DT_S = 0.02
INVALID_DEPTH = (0, 65535)  # no reading in 7-Scenes and TUM
RIGID_TOLERANCE = (
    1e-3  # a pose's rotation may be this far from orthonormal (text files round); it is then fixed
)


class SequenceError(ValueError):
    """A sequence that cannot be imported; the message names the file."""


@dataclass(frozen=True)
class RGBDFrame:
    """One frame of a sequence: its colour and depth files, T_world_camera (4x4, the optical frame: x right,
    y down, z forward) and its time in seconds (None when the format has none)."""

    color: Path
    depth: Path
    pose: np.ndarray
    stamp_s: float | None
    name: str


@dataclass(frozen=True)
class RGBDSequence:
    format: str
    root: Path
    frames: list[RGBDFrame]
    camera_k: np.ndarray  # 3x3, at the images' own size
    depth_scale: float
    up: str  # the world's up axis: "-y" or "+z"


def read_matrix(path: Path, shape: tuple[int, int], what: str) -> np.ndarray:
    """A whitespace-separated matrix file; SequenceError naming the file when it is missing or malformed."""
    try:
        values = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except OSError:
        raise SequenceError(f"{what} missing: {path}") from None
    except ValueError as exc:
        raise SequenceError(f"{what} is not a matrix of numbers: {path} ({exc})") from None
    if values.shape != shape or not np.isfinite(values).all():
        raise SequenceError(f"{what} must be a finite {shape[0]}x{shape[1]} matrix: {path} is {values.shape}")
    return values


def rigid(pose: np.ndarray, source: Path | str) -> np.ndarray:
    """The pose with its rotation made exactly orthonormal; SequenceError when it is no rigid transform."""
    rot = pose[:3, :3]
    u, _, vt = np.linalg.svd(rot)
    fixed = u @ vt
    if (
        np.linalg.det(fixed) < 0
        or np.abs(fixed - rot).max() > RIGID_TOLERANCE
        or (pose[3] != (0, 0, 0, 1)).any()
    ):
        raise SequenceError(
            f"pose is not a rigid transform (rotation and translation, last row 0 0 0 1): {source}"
        )
    out = pose.copy()
    out[:3, :3] = fixed
    return out


def read_7scenes(root: Path, intrinsics: Path | None = None) -> RGBDSequence:
    """The frames of a 7-Scenes / 3DMatch folder, in frame order."""
    colors = {}
    for path in root.iterdir():
        m = re.fullmatch(r"frame-(\d+)\.color\.(jpg|png)", path.name)
        if m:
            colors[int(m.group(1))] = path
    if not colors:
        raise SequenceError(f"no frame-XXXXXX.color.jpg/png in {root}")
    frames = []
    for number in sorted(colors):
        stem = f"frame-{number:06d}"
        depth, pose_file = root / f"{stem}.depth.png", root / f"{stem}.pose.txt"
        if not depth.is_file():
            raise SequenceError(f"depth missing for {colors[number].name}: {depth}")
        pose = rigid(read_matrix(pose_file, (4, 4), "pose"), pose_file)
        frames.append(RGBDFrame(colors[number], depth, pose, None, stem))
    k_file = intrinsics or root / "camera-intrinsics.txt"
    k = read_matrix(k_file, (3, 3), "intrinsics")
    return RGBDSequence("7scenes", root, frames, k, DEPTH_SCALE["7scenes"], UP_AXIS["7scenes"])


def _timed_lines(path: Path, columns: int) -> list[tuple[float, list[str]]]:
    """(timestamp, the other fields) of each non-comment line of a TUM list file."""
    if not path.is_file():
        raise SequenceError(f"TUM list missing: {path}")
    out = []
    for number, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        if len(fields) != columns:
            raise SequenceError(f"{path}:{number}: expected {columns} fields, got {len(fields)}")
        try:
            stamp = float(fields[0])
        except ValueError:
            raise SequenceError(f"{path}:{number}: bad timestamp {fields[0]!r}") from None
        out.append((stamp, fields[1:]))
    if not out:
        raise SequenceError(f"no entries in {path}")
    return sorted(out, key=lambda entry: entry[0])


def _nearest(stamps: np.ndarray, t: float) -> int:
    k = int(np.searchsorted(stamps, t))
    candidates = [c for c in (k - 1, k) if 0 <= c < len(stamps)]
    return min(candidates, key=lambda c: abs(stamps[c] - t))


def read_tum(root: Path, intrinsics: Path | None = None, max_dt_s: float = TUM_MAX_DT_S) -> RGBDSequence:
    """The colour frames of a TUM RGB-D folder that have a depth image and a pose within max_dt_s."""
    rgb = _timed_lines(root / "rgb.txt", 2)
    depth = _timed_lines(root / "depth.txt", 2)
    truth = _timed_lines(root / "groundtruth.txt", 8)
    depth_t = np.array([t for t, _ in depth])
    truth_t = np.array([t for t, _ in truth])
    frames = []
    for t, (name,) in rgb:
        d, g = _nearest(depth_t, t), _nearest(truth_t, t)
        if abs(depth_t[d] - t) > max_dt_s or abs(truth_t[g] - t) > max_dt_s:
            continue
        try:
            tx, ty, tz, qx, qy, qz, qw = (float(v) for v in truth[g][1])
        except ValueError:
            raise SequenceError(f"{root / 'groundtruth.txt'}: bad pose at {truth_t[g]}") from None
        norm = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
        if not math.isfinite(norm) or norm < 1e-6:
            raise SequenceError(
                f"{root / 'groundtruth.txt'}: a zero or non-finite quaternion at {truth_t[g]}"
            )
        pose = pose_from_quaternion((tx, ty, tz), (qx / norm, qy / norm, qz / norm, qw / norm))
        frames.append(RGBDFrame(root / name, root / depth[d][1][0], pose, t, Path(name).stem))
    if not frames:
        raise SequenceError(
            f"no colour frame of {root / 'rgb.txt'} has a depth image and a pose within {max_dt_s} s"
        )
    k = read_matrix(intrinsics, (3, 3), "intrinsics") if intrinsics else TUM_DEFAULT_K.copy()
    return RGBDSequence("tum", root, frames, k, DEPTH_SCALE["tum"], UP_AXIS["tum"])


def detect_format(root: Path) -> str:
    """ "tum" for a folder with rgb.txt, "7scenes" for one with frame-*.color.* files."""
    if (root / "rgb.txt").is_file():
        return "tum"
    if any(root.glob("frame-*.color.*")):
        return "7scenes"
    raise SequenceError(
        f"{root} is neither a TUM RGB-D folder (rgb.txt) nor a 7-Scenes one (frame-*.color.*)"
    )


def read_sequence(root: str | Path, fmt: str = "auto", intrinsics: Path | None = None) -> RGBDSequence:
    root = Path(root)
    if not root.is_dir():
        raise SequenceError(f"sequence folder not found: {root}")
    fmt = detect_format(root) if fmt == "auto" else fmt
    if fmt not in FORMATS:
        raise SequenceError(f"unknown format {fmt!r}; expected one of {FORMATS} or 'auto'")
    return read_7scenes(root, intrinsics) if fmt == "7scenes" else read_tum(root, intrinsics)


def load_frame(
    frame: RGBDFrame, depth_scale: float, size: tuple[int, int] | None = None
) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """(RGB uint8 (H, W, 3), planar depth float32 metres (H, W), 0 = no reading, the files' own (width,
    height)) of a frame, at `size` (width, height) when given: colour by area averaging, depth by nearest
    neighbour (never mixing a surface with a hole or another surface)."""
    bgr = cv2.imread(str(frame.color), cv2.IMREAD_COLOR)
    if bgr is None:
        raise SequenceError(f"colour image missing or unreadable: {frame.color}")
    raw = cv2.imread(str(frame.depth), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise SequenceError(f"depth image missing or unreadable: {frame.depth}")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise SequenceError(
            f"depth must be a 16-bit single-channel PNG: {frame.depth} is {raw.dtype} {raw.shape}"
        )
    if raw.shape != bgr.shape[:2]:
        raise SequenceError(
            f"colour and depth sizes differ: {frame.color.name} {bgr.shape[1]}x{bgr.shape[0]}, "
            f"{frame.depth.name} {raw.shape[1]}x{raw.shape[0]}"
        )
    depth = raw.astype(np.float32) / np.float32(depth_scale)
    depth[np.isin(raw, INVALID_DEPTH)] = 0.0
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    source = (rgb.shape[1], rgb.shape[0])
    if size is not None and size != source:
        rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
        depth = cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST)
    return np.ascontiguousarray(rgb), depth, source


def scaled_k(k: np.ndarray, source: tuple[int, int], size: tuple[int, int]) -> np.ndarray:
    """K of an image resized from `source` to `size` (width, height), in the pixel-edge convention."""
    sx, sy = size[0] / source[0], size[1] / source[1]
    return np.diag([sx, sy, 1.0]) @ k


def agent_pose(t_world_camera: np.ndarray, up: str) -> AgentPose:
    """The camera's pose on the floor plane of a world whose up axis is `up` ("-y" or "+z"): position along
    the floor axes, heading of the optical axis about up (degrees, counter-clockwise seen from above) and
    pitch (positive looking down)."""
    p, forward = t_world_camera[:3, 3], t_world_camera[:3, 2]
    if up == "-y":  # floor axes x, z: x cross z = -y, so (x, z) turns counter-clockwise seen from above
        floor, height = (0, 2), -forward[1]
    elif up == "+z":
        floor, height = (0, 1), forward[2]
    else:
        raise ValueError(f"up must be '-y' or '+z', got {up!r}")
    yaw = math.degrees(math.atan2(forward[floor[1]], forward[floor[0]]))
    horizon = -math.degrees(math.asin(max(-1.0, min(1.0, float(height)))))
    return AgentPose(float(p[floor[0]]), float(p[floor[1]]), yaw, horizon)


def map_pose(t_world_camera: np.ndarray, up: str) -> np.ndarray:
    """The camera-to-map pose (z up) of a camera-to-world pose in a world whose up axis is `up`."""
    if up not in MAP_FROM_WORLD:
        raise ValueError(f"up must be one of {sorted(MAP_FROM_WORLD)}, got {up!r}")
    turn = np.eye(4)
    turn[:3, :3] = MAP_FROM_WORLD[up]
    return turn @ t_world_camera


def import_sequence(
    root: str | Path,
    out: str | Path,
    fmt: str = "auto",
    intrinsics: Path | None = None,
    first: int = 0,
    last: int | None = None,
    stride: int = 1,
    split: float = 0.5,
    rate_hz: float = 5.0,
    size: tuple[int, int] | None = None,
    episode_id: str | None = None,
    storage: str = "mcap",
    overwrite: bool = False,
    progress: Callable[[str], None] | None = print,
) -> dict[str, Any]:
    """Write `out`/walkthrough and `out`/unshuffle: frames first..last (indices into the sequence's frame
    order, last inclusive) at `stride`, the first `split` of them the walkthrough and the rest the unshuffle,
    played at `rate_hz`, resized to `size` (the intrinsics scaled with it). Returns a summary."""
    if stride < 1 or not 0.0 < split < 1.0 or not (math.isfinite(rate_hz) and rate_hz > 0):
        raise SequenceError(
            f"need stride >= 1, 0 < split < 1 and a rate > 0; got {stride}, {split}, {rate_hz}"
        )
    if size is not None and min(size) < 8:
        raise SequenceError(f"resize to at least 8x8 pixels, got {size[0]}x{size[1]}")
    sequence = read_sequence(root, fmt, intrinsics)
    chosen = sequence.frames[first : None if last is None else last + 1 : stride]
    if len(chosen) < 2:
        raise SequenceError(f"{len(chosen)} frames selected from {len(sequence.frames)}: need 2 or more")
    cut = max(1, min(len(chosen) - 1, round(split * len(chosen))))
    out = Path(out)
    episode_id = episode_id or f"{sequence.format}-{Path(root).resolve().name}"
    say = progress or (lambda _: None)
    summary: dict[str, Any] = {"format": sequence.format, "frames": len(chosen), "episode_id": episode_id}
    period_ns = round(1e9 / rate_hz)
    # The unshuffle's clock continues the walkthrough's (as `record`'s does): stamps identify frames.
    starts = (DEFAULT_START_TIME_NS, DEFAULT_START_TIME_NS + cut * period_ns + 1_000_000_000)
    for (phase, frames), start_ns in zip(
        ((Phase.WALKTHROUGH, chosen[:cut]), (Phase.UNSHUFFLE, chosen[cut:])), starts, strict=True
    ):
        name = phase.name.lower()
        metadata = {
            "source": sequence.format, "sequence": str(Path(root).resolve()), "real": True, "moved": [],
            "objects": {}, "frames": [f.name for f in frames], "world_up": sequence.up,
            "map_from_world": MAP_FROM_WORLD[sequence.up].tolist(),
        }  # fmt: skip
        rgb, depth, source = load_frame(frames[0], sequence.depth_scale, size)
        k = scaled_k(sequence.camera_k, source, (rgb.shape[1], rgb.shape[0]))
        with EpisodeBagWriter(
            out / name, episode_id, phase, storage, "jpeg", depth_format="png", metadata=metadata,
            period_s=1.0 / rate_hz, start_time_ns=start_ns, camera_k=k, overwrite=overwrite,
        ) as writer:  # fmt: skip
            for step, frame in enumerate(frames):
                if step:
                    rgb, depth, _ = load_frame(frame, sequence.depth_scale, size)
                writer.write(_observation(rgb, depth, frame.pose, sequence.up, step), step == len(frames) - 1)
        say(
            f"[csr_import] {name}: {len(frames)} frames ({frames[0].name} .. {frames[-1].name}) -> "
            f"{out / name}"
        )
        summary[name] = {"path": str(out / name), "frames": len(frames), "camera_k": k.tolist()}
    return summary


def _observation(rgb: np.ndarray, depth: np.ndarray, pose: np.ndarray, up: str, step: int) -> Observation:
    """A real frame as the bag writer takes a step: no ground-truth boxes, no grid action; the pose in the
    z-up map frame."""
    pose = map_pose(pose, up)
    return Observation(
        rgb=rgb, boxes=np.zeros((0, 4), np.float32), instance_ids=np.zeros(0, np.int64),
        pickupable=np.zeros(0, bool), pose=agent_pose(pose, "+z"), step=step, action="", action_success=True,
        depth=depth, camera_pose=pose,
    )  # fmt: skip


def parse_size(text: str) -> tuple[int, int]:
    """ "320x240" -> (320, 240)."""
    m = re.fullmatch(r"(\d+)x(\d+)", text.strip())
    if not m:
        raise ValueError(f"expected WIDTHxHEIGHT, e.g. 320x240; got {text!r}")
    return int(m.group(1)), int(m.group(2))


def frame_range(text: str) -> tuple[int, int | None]:
    """ "10:60" -> (10, 60), "10:" -> (10, None): frame indices, the last inclusive."""
    m = re.fullmatch(r"(\d*):(\d*)", text.strip())
    if not m:
        raise ValueError(f"expected FIRST:LAST frame indices, e.g. 0:99 or 10:; got {text!r}")
    return int(m.group(1) or 0), int(m.group(2)) if m.group(2) else None
