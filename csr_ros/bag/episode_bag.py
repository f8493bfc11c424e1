"""Record one phase (walkthrough or unshuffle) of a simulator episode as a rosbag2 bag, through rosbags.

What a bag holds (topics, message types, encodings, QoS, the per-step receive-time order) is described in
topics.py; the messages of one step are built by messages.py. Header stamps are
``start_time_ns + step_index * period`` (defaults: a fixed epoch and 0.2 s, so bags are byte-for-byte
reproducible).

Episode metadata (object poses in both configurations, seeds, ...) goes to ``csr_episode.json`` in the bag
directory (written atomically after the bag is closed), and the same JSON, compact, is stored in
metadata.yaml's ``custom_data`` under the key ``csr_episode`` (rosbag2 keeps custom_data as a string map, and
rosbags also embeds it in the storage file: the mcap metadata record / the sqlite3 metadata table). The
rosbags Writer is rosbag2_writer.Rosbag2Writer, which makes the bag what rosbag2 Jazzy writes (ros_distro
jazzy, topic_type_hash on every mcap channel).
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
import os
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

import numpy as np
from rosbags.interfaces import Connection
from rosbags.rosbag2 import StoragePlugin, WriterError

from csr_ros.atomic_file import atomic_write
from csr_ros.bag.encoding import DEFAULT_JPEG_QUALITY, DEPTH_ENCODING
from csr_ros.bag.messages import (
    agent_step_msg,
    camera_info_msg,
    camera_pose_msg,
    depth_msg,
    detections_msg,
    image_msg,
)
from csr_ros.bag.rosbag2_writer import Rosbag2Writer
from csr_ros.bag.topics import (
    AGENT_STEP_TOPIC,
    AGENT_STEP_TYPE,
    CAMERA_INFO_TOPIC,
    CAMERA_INFO_TYPE,
    CAMERA_POSE_TOPIC,
    COMPRESSED_DEPTH_TOPIC,
    COMPRESSED_IMAGE_TOPIC,
    COMPRESSED_IMAGE_TYPE,
    CUSTOM_DATA_KEY,
    DEPTH_TOPIC,
    DETECTION_ARRAY_TYPE,
    EPISODE_FILE,
    GT_DETECTIONS_TOPIC,
    IMAGE_TOPIC,
    IMAGE_TYPE,
    MAX_TOPICS_PER_STEP,
    OFFERED_QOS,
    POSE_STAMPED_TYPE,
    TOPIC_ORDER_OFFSET_NS,
)
from csr_ros.bag.typestore import csr_typestore
from csr_ros.core.geometry import ROOM_FRAME_ID
from csr_ros.core.types import Phase
from csr_ros.sim.types import Observation

EPISODE_FORMAT = "csr_episode"
EPISODE_FORMAT_VERSION = 2  # 2: depth, camera pose and depth_noise fields

# 2024-01-01T00:00:00Z: a fixed default start so that the same episode always gives the same bag.
DEFAULT_START_TIME_NS = 1_704_067_200 * 1_000_000_000
DEFAULT_PERIOD_S = 0.2
DEFAULT_FOV_DEG = 90.0

StorageName = Literal["mcap", "sqlite3"]
ImageFormat = Literal["jpeg", "raw"]
DepthFormat = Literal["png", "raw", "none"]
STORAGES: dict[str, StoragePlugin] = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
IMAGE_FORMATS = ("jpeg", "raw")
DEPTH_FORMATS = ("png", "raw", "none")

# Files a bag directory may hold; overwrite=True removes a directory only if it holds nothing else.
_BAG_FILE_SUFFIXES = (".mcap", ".db3", ".db3-journal", ".db3-wal", ".db3-shm", ".yaml", ".json", ".tmp")


def parse_phase(phase: Phase | int | str) -> Phase:
    """A Phase from a Phase, its value (0/1) or its name ("walkthrough"/"unshuffle", any case)."""
    if isinstance(phase, str):
        try:
            return Phase[phase.upper()]
        except KeyError:
            raise ValueError(f"unknown phase {phase!r}; expected 'walkthrough' or 'unshuffle'") from None
    try:
        return Phase(int(phase))
    except ValueError:
        raise ValueError(f"unknown phase {phase!r}; expected {[int(p) for p in Phase]}") from None


def camera_matrix(width: int, height: int, fov_deg: float = DEFAULT_FOV_DEG) -> np.ndarray:
    """3x3 pinhole K of an ideal camera with square pixels: fx = fy = (W/2) / tan(FOV/2), c = (W/2, H/2).

    fov_deg is the field of view across the width (equal to MuJoCo's vertical fovy for square images).
    The principal point is the image centre in the project's pixel-edge convention (the full image spans
    [0, W] x [0, H], as the boxes do).
    """
    if width <= 0 or height <= 0:
        raise ValueError(f"image size must be positive, got {width}x{height}")
    if not 0.0 < fov_deg < 180.0:
        raise ValueError(f"fov_deg must be in (0, 180), got {fov_deg}")
    f = (width / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def to_jsonable(value: Any) -> Any:
    """Plain JSON data from metadata holding numpy arrays/scalars, dataclasses, enums, paths, tuples."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, Mapping):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, enum.Enum):
        return value.name.lower() if isinstance(value, Phase) else to_jsonable(value.value)
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, list | tuple | set | frozenset):
        return [to_jsonable(v) for v in value]
    if value is None or isinstance(value, bool | int | float | str):
        return value
    raise TypeError(
        f"episode metadata value of type {type(value).__name__} is not JSON-serialisable: {value!r}"
    )


def write_json_atomic(path: Path, data: Any) -> None:
    """Write JSON so that readers see either the old file or the complete new one."""
    text = json.dumps(data, indent=1, sort_keys=True, allow_nan=False)
    with atomic_write(path, "w", encoding="utf-8") as stream:
        stream.write(text + "\n")


def _prepare_output(path: Path, overwrite: bool) -> None:
    if not path.exists():
        return
    if not overwrite:
        raise FileExistsError(f"bag output {path} already exists")
    if not path.is_dir():
        raise FileExistsError(f"bag output {path} exists and is not a directory; not removing it")
    foreign = [p.name for p in path.iterdir() if p.is_dir() or not p.name.endswith(_BAG_FILE_SUFFIXES)]
    if foreign:
        # Refuse to rmtree a directory that does not look like a bag: overwrite must never eat user data.
        raise FileExistsError(
            f"{path} holds files that are not part of a bag ({foreign[:5]}); not removing it"
        )
    shutil.rmtree(path)


class EpisodeBagWriter:
    """Writes one phase of an episode, one ``write(obs)`` per step, as a rosbag2 bag directory at ``path``.

    Use as a context manager (or call open()/close()); an exception inside the ``with`` block removes the
    partial bag. ``metadata`` is the episode metadata stored in csr_episode.json under ``"episode"``.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        episode_id: str,
        phase: Phase | int | str,
        storage: StorageName = "mcap",
        image_format: ImageFormat = "jpeg",
        *,
        depth_format: DepthFormat = "png",
        camera_pose: bool = True,
        depth_noise: Mapping[str, Any] | None = None,
        metadata: Mapping[str, Any] | None = None,
        jpeg_quality: int = DEFAULT_JPEG_QUALITY,
        start_time_ns: int = DEFAULT_START_TIME_NS,
        period_s: float = DEFAULT_PERIOD_S,
        fov_deg: float = DEFAULT_FOV_DEG,
        camera_k: np.ndarray | None = None,
        overwrite: bool = False,
    ) -> None:
        if storage not in STORAGES:
            raise ValueError(f"unknown storage {storage!r}; expected one of {sorted(STORAGES)}")
        if image_format not in IMAGE_FORMATS:
            raise ValueError(f"unknown image_format {image_format!r}; expected one of {list(IMAGE_FORMATS)}")
        if depth_format not in DEPTH_FORMATS:
            raise ValueError(f"unknown depth_format {depth_format!r}; expected one of {list(DEPTH_FORMATS)}")
        if not 1 <= int(jpeg_quality) <= 100:
            raise ValueError(f"jpeg_quality must be in [1, 100], got {jpeg_quality}")
        if int(start_time_ns) < 0:
            raise ValueError(f"start_time_ns must be >= 0, got {start_time_ns}")
        # The per-topic receive-time offsets must stay inside one period.
        least = MAX_TOPICS_PER_STEP * TOPIC_ORDER_OFFSET_NS
        if not (math.isfinite(period_s) and period_s * 1e9 > least):
            raise ValueError(f"period_s must be > {least * 1e-9} s, got {period_s}")
        if not 0.0 < fov_deg < 180.0:
            raise ValueError(f"fov_deg must be in (0, 180), got {fov_deg}")
        if camera_k is not None:
            camera_k = np.asarray(camera_k, np.float64)
            if (
                camera_k.shape != (3, 3)
                or not np.isfinite(camera_k).all()
                or min(camera_k[0, 0], camera_k[1, 1]) <= 0
            ):
                raise ValueError("camera_k must be a finite 3x3 pinhole matrix with fx, fy > 0")
        if not isinstance(episode_id, str) or not episode_id:
            raise ValueError(f"episode_id must be a non-empty string, got {episode_id!r}")
        self.path = Path(path)
        self.episode_id = episode_id
        self.phase = parse_phase(phase)
        self.storage = storage
        self.image_format = image_format
        self.depth_format = depth_format
        self.camera_pose = bool(camera_pose)
        # The sensor model's parameters (csr_episode.json); None: perfect depth, or not known to the writer.
        self.depth_noise = to_jsonable(dict(depth_noise)) if depth_noise is not None else None
        self.jpeg_quality = int(jpeg_quality)
        self.start_time_ns = int(start_time_ns)
        self.period_ns = round(period_s * 1e9)
        self.fov_deg = float(fov_deg)
        self.camera_k = camera_k  # a real camera's K; None: the ideal pinhole of fov_deg (camera_matrix)
        self.overwrite = overwrite
        # Converted now so that unserialisable metadata fails before anything is written.
        self.metadata = to_jsonable(dict(metadata or {}))
        self.num_steps = 0
        self.image_size: tuple[int, int] | None = None  # (width, height)
        self._ended = False
        self._last_step: int | None = None
        self._writer: Rosbag2Writer | None = None
        self._connections: dict[str, Connection] = {}
        self._closed = False
        self._types = csr_typestore().types

    @property
    def image_topic(self) -> str:
        return COMPRESSED_IMAGE_TOPIC if self.image_format == "jpeg" else IMAGE_TOPIC

    @property
    def depth_topic(self) -> str | None:
        return {"png": COMPRESSED_DEPTH_TOPIC, "raw": DEPTH_TOPIC}.get(self.depth_format)

    def _topics(self) -> list[tuple[str, str]]:
        """(topic, type) in the per-step receive-time order."""
        topics = [(CAMERA_INFO_TOPIC, CAMERA_INFO_TYPE)]
        if self.depth_topic is not None:
            depth_type = COMPRESSED_IMAGE_TYPE if self.depth_format == "png" else IMAGE_TYPE
            topics.append((self.depth_topic, depth_type))
        if self.camera_pose:
            topics.append((CAMERA_POSE_TOPIC, POSE_STAMPED_TYPE))
        topics += [
            (self.image_topic, COMPRESSED_IMAGE_TYPE if self.image_format == "jpeg" else IMAGE_TYPE),
            (GT_DETECTIONS_TOPIC, DETECTION_ARRAY_TYPE),
            (AGENT_STEP_TOPIC, AGENT_STEP_TYPE),
        ]
        return topics

    def open(self) -> EpisodeBagWriter:
        """Create the bag directory and its topics."""
        if self._writer is not None or self._closed:
            raise RuntimeError(f"bag writer for {self.path} was already opened")
        _prepare_output(self.path, self.overwrite)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        writer = Rosbag2Writer(self.path, storage_plugin=STORAGES[self.storage])
        try:
            writer.open()
        except WriterError as exc:
            raise FileExistsError(str(exc)) from exc
        self._writer = writer
        store = csr_typestore()
        try:
            for topic, msgtype in self._topics():
                self._connections[topic] = writer.add_connection(
                    topic, msgtype, typestore=store, offered_qos_profiles=[OFFERED_QOS]
                )
        except BaseException:
            self.abort()
            raise
        return self

    def __enter__(self) -> EpisodeBagWriter:
        return self.open()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    # -- writing -------------------------------------------------------------------------------------------

    def _check(self, obs: Observation) -> np.ndarray:
        rgb = obs.rgb
        if not (
            isinstance(rgb, np.ndarray) and rgb.dtype == np.uint8 and rgb.ndim == 3 and rgb.shape[2] == 3
        ):
            raise ValueError(
                f"obs.rgb must be an (H, W, 3) uint8 array, got {getattr(rgb, 'dtype', type(rgb))} "
                f"{getattr(rgb, 'shape', '')}"
            )
        height, width = rgb.shape[:2]
        if self.image_size is not None and self.image_size != (width, height):
            raise ValueError(f"image size changed within the bag: {self.image_size} then {(width, height)}")
        boxes = (
            np.asarray(obs.boxes, dtype=np.float64).reshape(-1, 4) if np.size(obs.boxes) else np.zeros((0, 4))
        )
        n = len(boxes)
        if len(obs.instance_ids) != n or len(obs.pickupable) != n:
            raise ValueError(
                f"step {obs.step}: {n} boxes but {len(obs.instance_ids)} instance ids and "
                f"{len(obs.pickupable)} pickupable flags"
            )
        if not np.all(np.isfinite(boxes)):
            raise ValueError(f"step {obs.step}: boxes must be finite")
        ids = np.asarray(obs.instance_ids, dtype=np.int64)
        if n and (ids.min() < -(2**31) or ids.max() >= 2**31):
            raise ValueError(f"step {obs.step}: instance ids must fit in int32")
        step = int(obs.step)
        if step < 0 or step >= 2**32:
            raise ValueError(f"step index must be in [0, 2^32), got {obs.step}")
        if self._last_step is not None and step <= self._last_step:
            raise ValueError(f"step indices must increase: {step} after {self._last_step}")
        if self.depth_topic is not None:
            depth = obs.depth
            if depth is None:
                raise ValueError(
                    f"step {obs.step}: the observation has no depth; write it with depth_format='none'"
                )
            if np.shape(depth) != (height, width):
                raise ValueError(f"step {obs.step}: depth is {np.shape(depth)}, the image {(height, width)}")
        if self.camera_pose:
            pose = obs.camera_pose
            if pose is None:
                raise ValueError(f"step {obs.step}: the observation has no camera_pose (camera_pose=False?)")
            pose = np.asarray(pose, np.float64)
            rot = pose[:3, :3] if pose.shape == (4, 4) else None
            if (
                rot is None
                or not np.isfinite(pose).all()
                or not np.allclose(rot @ rot.T, np.eye(3), atol=1e-6)
                or np.linalg.det(rot) < 0
            ):
                raise ValueError(f"step {obs.step}: camera_pose must be a finite 4x4 rigid transform")
        return boxes

    def write(self, obs: Observation, end_of_phase: bool = False) -> None:
        """Record one step; ``end_of_phase`` marks the last step (nothing may follow it)."""
        if self._writer is None:
            raise RuntimeError("bag writer is not open (use it as a context manager or call open())")
        if self._ended:
            raise RuntimeError(f"step {obs.step} written after the end_of_phase step")
        boxes = self._check(obs)
        height, width = obs.rgb.shape[:2]
        stamp = self.start_time_ns + int(obs.step) * self.period_ns
        store = csr_typestore()
        t = self._types
        # Built and serialised before writing anything, so that a bad observation leaves the bag unchanged.
        k = self.camera_k if self.camera_k is not None else camera_matrix(width, height, self.fov_deg)
        messages = [(CAMERA_INFO_TOPIC, camera_info_msg(t, stamp, k, width, height))]
        if self.depth_topic is not None:
            messages.append((self.depth_topic, depth_msg(t, stamp, obs.depth, self.depth_format)))
        if self.camera_pose:
            messages.append(
                (CAMERA_POSE_TOPIC, camera_pose_msg(t, stamp, np.asarray(obs.camera_pose, float)))
            )
        messages += [
            (self.image_topic, image_msg(t, stamp, obs.rgb, self.image_format, self.jpeg_quality)),
            (GT_DETECTIONS_TOPIC, detections_msg(t, stamp, obs, boxes, width, height)),
            (AGENT_STEP_TOPIC, agent_step_msg(t, stamp, obs, self.episode_id, self.phase, end_of_phase)),
        ]
        payloads = [
            (self._connections[topic], store.serialize_cdr(msg, self._connections[topic].msgtype))
            for topic, msg in messages
        ]
        for order, (connection, data) in enumerate(payloads):
            self._writer.write(connection, stamp + order * TOPIC_ORDER_OFFSET_NS, data)
        self.image_size = (width, height)
        self._last_step = int(obs.step)
        self.num_steps += 1
        self._ended = bool(end_of_phase)

    # -- finishing -----------------------------------------------------------------------------------------

    def episode_info(self) -> dict[str, Any]:
        """The csr_episode.json content for what has been written so far."""
        width, height = self.image_size or (0, 0)
        return {
            "format": EPISODE_FORMAT,
            "format_version": EPISODE_FORMAT_VERSION,
            "episode_id": self.episode_id,
            "phase": self.phase.name.lower(),
            "num_steps": self.num_steps,
            "complete": self._ended,
            "storage": self.storage,
            "image_format": self.image_format,
            "image_topic": self.image_topic,
            "jpeg_quality": self.jpeg_quality if self.image_format == "jpeg" else None,
            "depth_format": self.depth_format,
            "depth_topic": self.depth_topic,
            "depth_encoding": DEPTH_ENCODING if self.depth_topic is not None else None,
            "depth_unit": "mm" if self.depth_topic is not None else None,
            "depth_convention": "planar (REP 118), 0 = no reading" if self.depth_topic is not None else None,
            "depth_noise": self.depth_noise,
            "camera_pose_topic": CAMERA_POSE_TOPIC if self.camera_pose else None,
            "camera_pose_frame": ROOM_FRAME_ID if self.camera_pose else None,
            "image_width": width,
            "image_height": height,
            "fov_deg": self.fov_deg,
            "start_time_ns": self.start_time_ns,
            "period_ns": self.period_ns,
            "episode": self.metadata,
            **({"camera_matrix": self.camera_k.tolist()} if self.camera_k is not None else {}),
        }

    def close(self) -> Path:
        """Finish the bag (metadata.yaml, storage index) and write csr_episode.json; returns the bag path."""
        if self._writer is None:
            if self._closed:
                return self.path
            raise RuntimeError("bag writer is not open")
        info = self.episode_info()
        writer, self._writer = self._writer, None
        try:
            writer.set_custom_data(CUSTOM_DATA_KEY, json.dumps(info, sort_keys=True, separators=(",", ":")))
            writer.close()
            write_json_atomic(self.path / EPISODE_FILE, info)
        except BaseException:
            self._writer = writer
            self.abort()
            raise
        self._closed = True
        return self.path

    def abort(self) -> None:
        """Drop the bag being written (removes the directory this writer created)."""
        writer, self._writer = self._writer, None
        self._closed = True
        if writer is not None:
            try:
                writer.abort()
            finally:
                shutil.rmtree(self.path, ignore_errors=True)


def write_episode_bags(
    out_dir: str | os.PathLike[str],
    episode_id: str,
    walkthrough_obs: Sequence[Observation],
    unshuffle_obs: Sequence[Observation],
    metadata: Mapping[str, Any] | None = None,
    storage: StorageName = "mcap",
    image_format: ImageFormat = "jpeg",
    **writer_options: Any,
) -> tuple[Path, Path]:
    """Write ``<out_dir>/<episode_id>/walkthrough`` and ``.../unshuffle``; returns both bag paths.

    The last observation of each phase carries end_of_phase. Both bags get the same episode metadata. The
    unshuffle clock continues the walkthrough's (after one second) so that the two phases replayed in sequence
    have increasing stamps. ``writer_options`` go to EpisodeBagWriter (depth_format, camera_pose, depth_noise,
    jpeg_quality, start_time_ns, period_s, fov_deg, overwrite).
    """
    if not walkthrough_obs or not unshuffle_obs:
        raise ValueError(
            "both phases need observations "
            f"(walkthrough {len(walkthrough_obs)}, unshuffle {len(unshuffle_obs)})"
        )
    if "/" in episode_id or episode_id in ("", ".", ".."):
        raise ValueError(f"episode_id {episode_id!r} cannot be used as a directory name")
    episode_dir = Path(out_dir) / episode_id
    start = int(writer_options.pop("start_time_ns", DEFAULT_START_TIME_NS))
    period_ns = round(float(writer_options.get("period_s", DEFAULT_PERIOD_S)) * 1e9)
    walk_path = episode_dir / Phase.WALKTHROUGH.name.lower()
    unshuffle_path = episode_dir / Phase.UNSHUFFLE.name.lower()
    if not writer_options.get("overwrite", False):
        for path in (walk_path, unshuffle_path):
            if path.exists():  # checked up front so that no half-written episode is left behind
                raise FileExistsError(f"bag output {path} already exists")
    phases = ((walk_path, Phase.WALKTHROUGH, walkthrough_obs, start),)
    last_walk_step = int(walkthrough_obs[-1].step)
    unshuffle_start = start + (last_walk_step + 1) * period_ns + 1_000_000_000
    phases += ((unshuffle_path, Phase.UNSHUFFLE, unshuffle_obs, unshuffle_start),)
    written: list[Path] = []
    try:
        for path, phase, observations, phase_start in phases:
            with EpisodeBagWriter(
                path,
                episode_id,
                phase,
                storage,
                image_format,
                metadata=metadata,
                start_time_ns=phase_start,
                **writer_options,
            ) as writer:
                for index, obs in enumerate(observations):
                    writer.write(obs, end_of_phase=index == len(observations) - 1)
            written.append(path)
    except BaseException:
        # An episode is only usable as a pair: do not leave a walkthrough without its unshuffle.
        for path in written:
            shutil.rmtree(path, ignore_errors=True)
        raise
    return walk_path, unshuffle_path
