"""The versioned .npz files of the dataset builders: writing, reading and the frames they hold.

Every set is ONE uncompressed .npz (no pickle): its frames as JPEG bytes, concatenated, with offsets
(`jpeg`, `jpeg_offsets`), per-frame arrays (`frame_room`, `frame_configuration`, `frame_pose`, ...), the set's
own per-sample arrays and a JSON `metadata` member that names the format and its version. `write_set` writes
one atomically; `read_npz` is the one reader: it checks the format name, the version and the required members
and returns the metadata and the arrays. `NpzSet` is the base of the loaded sets (`load`, `frames`, `decode`).
Every builder also takes its rooms through `check_split` and runs as a command through `run_build`.
"""

from __future__ import annotations

import json
import sys
import time
import zipfile
from collections import OrderedDict
from collections.abc import Callable, Iterable, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import ClassVar, Protocol, Self

import cv2
import numpy as np

from csr_ros.atomic_file import atomic_write
from csr_ros.core.types import AgentPose
from csr_ros.sim.rooms import split_of

DEFAULT_JPEG_QUALITY = 95
DEFAULT_CACHE_FRAMES = 512  # ~75 MB of decoded 224 px frames
FRAME_MEMBERS = ("jpeg", "jpeg_offsets", "frame_room", "frame_configuration", "frame_pose")

Progress = Callable[[str], None]


class DatasetError(ValueError):
    """A dataset file that is missing, unreadable, of another kind or of an unsupported version."""


def encode_jpeg(rgb: np.ndarray, quality: int = DEFAULT_JPEG_QUALITY) -> bytes:
    """JPEG bytes of an RGB (H, W, 3) uint8 image."""
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"expected an RGB (H, W, 3) uint8 image, got {rgb.dtype} {rgb.shape}")
    # OpenCV encodes BGR; swap so that the file holds the true colours.
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("cv2.imencode failed to encode a frame as JPEG")
    return buf.tobytes()


def pack_jpegs(blobs: Sequence[bytes]) -> tuple[np.ndarray, np.ndarray]:
    """Concatenated bytes (uint8) and offsets (int64, len + 1) of a list of encoded images."""
    offsets = np.zeros(len(blobs) + 1, np.int64)
    offsets[1:] = np.cumsum([len(b) for b in blobs])
    data = np.frombuffer(b"".join(blobs), np.uint8) if blobs else np.zeros(0, np.uint8)
    return data, offsets


class View(Protocol):
    """A frame to store: anything with an RGB (H, W, 3) uint8 image and the pose it was taken from (a
    `sim.captures.Capture`, a `datasets.heldout.Frame`)."""

    @property
    def pose(self) -> AgentPose: ...

    @property
    def rgb(self) -> np.ndarray: ...


class FrameStore:
    """A set's frames as they are added: JPEG bytes with their room, configuration, pose (x, y, yaw, horizon)
    and whether a move made them (`frame_moved`, held-out sets only); `arrays` gives the frame members."""

    def __init__(self, quality: int = DEFAULT_JPEG_QUALITY) -> None:
        self.quality = quality
        self.blobs: list[bytes] = []
        self.room: list[int] = []
        self.configuration: list[int] = []
        self.pose: list[tuple[float, float, float, float]] = []
        self.moved: list[bool] = []

    def __len__(self) -> int:
        return len(self.blobs)

    def add(self, room: int, configuration: int, view: View, moved: bool = False) -> int:
        """Encode and store one view (its RGB image and pose); its index in the set."""
        return self.add_jpeg(room, configuration, view.pose, encode_jpeg(view.rgb, self.quality), moved)

    def add_jpeg(
        self, room: int, configuration: int, pose: AgentPose, jpeg: bytes, moved: bool = False
    ) -> int:
        """Store one frame already encoded (`encode_jpeg`); its index in the set."""
        self.blobs.append(jpeg)
        self.room.append(room)
        self.configuration.append(configuration)
        self.pose.append((pose.x, pose.y, pose.yaw_deg, pose.horizon_deg))
        self.moved.append(moved)
        return len(self.blobs) - 1

    def arrays(self, with_moved: bool = True) -> dict[str, np.ndarray]:
        """The frame members (`FRAME_MEMBERS`, and `frame_moved` unless `with_moved` is False)."""
        data, offsets = pack_jpegs(self.blobs)
        arrays = {
            "jpeg": data,
            "jpeg_offsets": offsets,
            "frame_room": np.asarray(self.room, np.int64),
            "frame_configuration": np.asarray(self.configuration, np.int32),
            "frame_pose": np.asarray(self.pose, np.float32).reshape(-1, 4),
        }
        if with_moved:
            arrays["frame_moved"] = np.asarray(self.moved, bool)
        return arrays


def metadata_array(meta: dict) -> np.ndarray:
    """A JSON dict as a uint8 array, so that the .npz needs no pickle."""
    return np.frombuffer(json.dumps(meta, sort_keys=True).encode("utf-8"), np.uint8)


def write_npz_atomic(path: str | Path, arrays: dict[str, np.ndarray]) -> int:
    """Write `arrays` to `path` (.npz, uncompressed: JPEG does not compress further) atomically; its size.

    The file is written next to the target and renamed over it, so a crash never leaves a half-written
    dataset under the final name.
    """
    path = Path(path)
    with atomic_write(path) as f:
        np.savez(f, **arrays)
    return path.stat().st_size


def set_metadata(fmt: str, version: int, room_seeds: list[int], start: float, **extra: object) -> dict:
    """A set's metadata: its format and version, rooms, generation time since `start` (`time.monotonic`),
    creation time (UTC) and the builder's `extra` entries."""
    return {
        "format": fmt,
        "version": version,
        "room_seeds": room_seeds,
        "generation_s": round(time.monotonic() - start, 3),
        "created_utc": datetime.now(UTC).isoformat(timespec="seconds"),
        **extra,
    }


def write_set(path: str | Path, arrays: dict[str, np.ndarray], meta: dict) -> int:
    """Write `arrays` with `meta` as the metadata member (`write_npz_atomic`); records the file's size in
    `meta["file_bytes"]` (not in the file) and returns it."""
    size = write_npz_atomic(path, {**arrays, "metadata": metadata_array(meta)})
    meta["file_bytes"] = size
    return size


def read_npz(
    path: str | Path, fmt: str, version: int, required: Iterable[str]
) -> tuple[dict, dict[str, np.ndarray]]:
    """The one reader of the sets: the metadata and the arrays (all but `metadata`) of a file of format `fmt`
    and `version` that holds every `required` member; DatasetError for anything wrong with it (missing,
    corrupt, not a csr_ros set, another format or version, a member missing)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"dataset file {str(path)!r} does not exist")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, OSError, ValueError, EOFError, KeyError) as exc:
        raise DatasetError(f"dataset file {str(path)!r} is corrupt or not an .npz: {exc}") from exc
    if "metadata" not in arrays:
        raise DatasetError(f"dataset file {str(path)!r} has no metadata member; not a csr_ros dataset")
    try:
        meta = json.loads(arrays.pop("metadata").tobytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DatasetError(f"dataset file {str(path)!r} has unreadable metadata: {exc}") from exc
    if not isinstance(meta, dict) or meta.get("format") != fmt:
        got = meta.get("format") if isinstance(meta, dict) else None
        raise DatasetError(f"dataset file {str(path)!r} holds {got!r}, expected {fmt!r}")
    if meta.get("version") != version:
        raise DatasetError(
            f"dataset file {str(path)!r} is version {meta.get('version')!r}; this code reads version "
            f"{version}; regenerate it"
        )
    missing = sorted(set(required) - set(arrays))
    if missing:
        raise DatasetError(f"dataset file {str(path)!r} lacks members {missing}")
    return meta, arrays


class JpegFrames:
    """Frames stored as concatenated JPEG bytes + offsets, decoded on demand with an LRU cache."""

    def __init__(self, data: np.ndarray, offsets: np.ndarray, cache_frames: int = DEFAULT_CACHE_FRAMES):
        if offsets.ndim != 1 or offsets.size < 1 or offsets[0] != 0 or offsets[-1] != data.size:
            raise DatasetError("frame offsets do not match the JPEG byte array")
        if np.any(np.diff(offsets) <= 0):
            raise DatasetError("frame offsets are not strictly increasing")
        self._data = data
        self._offsets = offsets
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()
        self.cache_frames = int(cache_frames)

    def __len__(self) -> int:
        return self._offsets.size - 1

    def _one(self, k: int) -> np.ndarray:
        hit = self._cache.get(k)
        if hit is not None:
            self._cache.move_to_end(k)
            return hit
        if not 0 <= k < len(self):
            raise IndexError(f"frame index {k} out of range [0, {len(self)})")
        bgr = cv2.imdecode(self._data[self._offsets[k] : self._offsets[k + 1]], cv2.IMREAD_COLOR)
        if bgr is None:
            raise DatasetError(f"frame {k} is not a decodable JPEG")
        rgb = np.ascontiguousarray(bgr[..., ::-1])
        rgb.setflags(write=False)  # cached and shared: callers get a copy through decode()
        if self.cache_frames > 0:
            self._cache[k] = rgb
            while len(self._cache) > self.cache_frames:
                self._cache.popitem(last=False)
        return rgb

    def decode(self, frame_indices: int | Sequence[int] | np.ndarray) -> np.ndarray:
        """RGB uint8 images (n, H, W, 3) of the given frames ((H, W, 3) for a single int)."""
        if np.ndim(frame_indices) == 0:
            return self._one(int(frame_indices)).copy()
        idx = np.asarray(frame_indices, np.int64).ravel()
        if idx.size == 0:
            raise ValueError("decode needs at least one frame index")
        return np.stack([self._one(int(k)) for k in idx])


def check_split(room_seeds: Sequence[int], allowed: set[str], what: str) -> list[int]:
    """The seeds as ints; ValueError if empty, duplicated or outside the allowed splits."""
    seeds = [int(s) for s in room_seeds]
    if not seeds:
        raise ValueError(f"{what} needs at least one room seed")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"{what}: duplicate room seeds in {seeds}")
    try:
        outside = {s: split_of(s) for s in seeds}
    except ValueError as exc:
        raise ValueError(f"{what}: {exc}") from None
    outside = {s: split for s, split in outside.items() if split not in allowed}
    if outside:
        listed = ", ".join(f"{s} ({split})" for s, split in list(outside.items())[:5])
        more = f" and {len(outside) - 5} more" if len(outside) > 5 else ""
        noun = "seed" if len(outside) == 1 else "seeds"
        raise ValueError(
            f"{what} takes rooms of the {'/'.join(sorted(allowed))} split only, not {noun} {listed}{more}"
        )
    return seeds


def run_build(prog: str, build: Callable[..., object], *args: object, **options: object) -> int:
    """Run a set builder for command `prog`, its progress printed as it comes: exit code 0, or 2 with a
    one-line `prog: error: ...` on stderr for a ValueError (seeds off the split, bad options, no samples)."""
    try:
        build(*args, progress=lambda m: print(m, flush=True), **options)
    except ValueError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    return 0


class NpzSet:
    """Base of the loaded sets: `meta`, `frames` (`JpegFrames`), `load` and `decode`.

    A subclass names its file kind (FORMAT, VERSION and the required MEMBERS, which become attributes) and
    checks its arrays in `check_arrays`, then the frames they reference in `check_stored_frames` (so a file
    with bad arrays and bad frames reports its arrays first).
    """

    FORMAT: ClassVar[str]
    VERSION: ClassVar[int]
    MEMBERS: ClassVar[tuple[str, ...]]

    def __init__(self, meta: dict, arrays: dict[str, np.ndarray], cache_frames: int = DEFAULT_CACHE_FRAMES):
        for name in self.MEMBERS[2:]:  # every member but the JPEG bytes and offsets, as an attribute
            setattr(self, name, arrays[name])
        self.check_arrays(arrays)
        self.meta = meta
        self.frames = JpegFrames(arrays["jpeg"], arrays["jpeg_offsets"].astype(np.int64), cache_frames)
        self.check_stored_frames()

    def check_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        """A subclass's checks of its own arrays (DatasetError), before the frames are read."""

    def check_stored_frames(self) -> None:
        """A subclass's checks that the frames it references are stored (`check_frames`)."""

    @classmethod
    def load(cls, path: str | Path, cache_frames: int = DEFAULT_CACHE_FRAMES) -> Self:
        """Read a file of this kind (`read_npz`); DatasetError if it is missing, corrupt, of another kind or
        version, or lacks a member."""
        meta, arrays = read_npz(path, cls.FORMAT, cls.VERSION, cls.MEMBERS)
        return cls(meta, arrays, cache_frames)

    def check_frames(self, used: np.ndarray, message: str) -> None:
        """DatasetError(message) unless every frame index in `used` is a stored frame."""
        if used.size and (used.min() < 0 or used.max() >= len(self.frames)):
            raise DatasetError(message)

    def decode(self, frame_indices: int | Sequence[int] | np.ndarray) -> np.ndarray:
        """RGB uint8 images (n, H, W, 3) of the given frames ((H, W, 3) for a single int), LRU-cached."""
        return self.frames.decode(frame_indices)


__all__ = [
    "DEFAULT_CACHE_FRAMES",
    "DEFAULT_JPEG_QUALITY",
    "FRAME_MEMBERS",
    "DatasetError",
    "FrameStore",
    "JpegFrames",
    "NpzSet",
    "Progress",
    "View",
    "check_split",
    "encode_jpeg",
    "metadata_array",
    "pack_jpegs",
    "read_npz",
    "run_build",
    "set_metadata",
    "write_npz_atomic",
    "write_set",
]
