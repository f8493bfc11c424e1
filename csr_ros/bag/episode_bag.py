"""Record one phase (walkthrough or unshuffle) of a simulator episode as a rosbag2 bag, through rosbags.

A bag holds four topics, one message of each per step, all sharing one header stamp:

- the image, in one of two forms (``image_format``), named the way image_transport names its transports:
  - ``"raw"``: ``/camera/image_raw`` as sensor_msgs/msg/Image, encoding ``rgb8``, exact pixels;
  - ``"jpeg"`` (default, ~10x smaller): ``/camera/image_raw/compressed`` as sensor_msgs/msg/CompressedImage,
    JPEG at ``jpeg_quality`` (default 90), format ``"rgb8; jpeg compressed bgr8"``: the string
    compressed_image_transport writes, so its subscribers (and rqt) decode it back to rgb8. The JPEG holds BGR
    pixels, as every JPEG written by OpenCV-based ROS code does;
- ``/camera/camera_info``: sensor_msgs/msg/CameraInfo, pinhole from the field of view, plumb_bob with zero
  distortion, R identity, P = [K | 0];
- ``/agent/step``: csr_msgs/msg/AgentStep (episode, phase, step index, action, success, pose, end_of_phase on
  the last step);
- ``/csr/gt/detections``: csr_msgs/msg/DetectionArray of the ground-truth boxes (instance id, pickupable,
  score 1.0, image size).

Camera topics (image, camera_info, detections) use frame_id ``"camera"``. Header stamps are
``start_time_ns + step_index * period`` (defaults: a fixed epoch and 0.2 s, so bags are byte-for-byte
reproducible). The bag's own receive time of each message is its header stamp plus 0-3 us in the fixed topic
order camera_info, image, detections, agent step: tools that order by receive time (ros2 bag play, our
reader) then replay one step in a defined order, with the AgentStep that may carry end_of_phase last.

Every topic is recorded with one offered QoS profile, reliable / volatile / keep-last 10 with infinite
deadline, lifespan and lease: a reliable publisher on replay serves both reliable and best-effort
(sensor-data) subscribers, which a best-effort profile would not.

Episode metadata (object poses in both configurations, seeds, ...) goes to ``csr_episode.json`` in the bag
directory (written atomically after the bag is closed), and the same JSON, compact, is stored in
metadata.yaml's ``custom_data`` under the key ``csr_episode`` (rosbag2 keeps custom_data as a string map, and
rosbags also embeds it in the storage file: the mcap metadata record / the sqlite3 metadata table).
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

import cv2
import numpy as np
from rosbags.interfaces import (
    Connection,
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import StoragePlugin, Writer, WriterError

from csr_ros.atomic_file import atomic_write
from csr_ros.bag.typestore import csr_typestore
from csr_ros.core.types import Phase
from csr_ros.sim.types import Observation

IMAGE_TOPIC = "/camera/image_raw"
COMPRESSED_IMAGE_TOPIC = "/camera/image_raw/compressed"
CAMERA_INFO_TOPIC = "/camera/camera_info"
AGENT_STEP_TOPIC = "/agent/step"
GT_DETECTIONS_TOPIC = "/csr/gt/detections"

IMAGE_TYPE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE_TYPE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"
AGENT_STEP_TYPE = "csr_msgs/msg/AgentStep"
DETECTION_ARRAY_TYPE = "csr_msgs/msg/DetectionArray"

CAMERA_FRAME_ID = "camera"
JPEG_FORMAT = "rgb8; jpeg compressed bgr8"
EPISODE_FILE = "csr_episode.json"
CUSTOM_DATA_KEY = "csr_episode"
EPISODE_FORMAT = "csr_episode"
EPISODE_FORMAT_VERSION = 1

# 2024-01-01T00:00:00Z: a fixed default start so that the same episode always gives the same bag.
DEFAULT_START_TIME_NS = 1_704_067_200 * 1_000_000_000
DEFAULT_PERIOD_S = 0.2
DEFAULT_FOV_DEG = 90.0
DEFAULT_JPEG_QUALITY = 90
# Receive-time offset between the topics of one step (see the module docstring).
TOPIC_ORDER_OFFSET_NS = 1_000

StorageName = Literal["mcap", "sqlite3"]
ImageFormat = Literal["jpeg", "raw"]
STORAGES: dict[str, StoragePlugin] = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
IMAGE_FORMATS = ("jpeg", "raw")

# rmw's "infinite" duration as Fast DDS reports it, which is what rosbag2 (Jazzy) records.
_INFINITE = QosTime(9_223_372_036, 854_775_807)
OFFERED_QOS = Qos(
    QosHistory.KEEP_LAST,
    10,
    QosReliability.RELIABLE,
    QosDurability.VOLATILE,
    _INFINITE,
    _INFINITE,
    QosLiveliness.AUTOMATIC,
    _INFINITE,
    False,
)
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


def encode_jpeg(rgb: np.ndarray, quality: int = DEFAULT_JPEG_QUALITY) -> np.ndarray:
    """JPEG bytes (uint8) of an RGB image, as the bags store it (OpenCV encodes BGR: "compressed bgr8")."""
    ok, buf = cv2.imencode(
        ".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)]
    )
    if not ok:
        raise RuntimeError("OpenCV failed to JPEG-encode the image")
    return buf.reshape(-1)


def write_json_atomic(path: Path, data: Any) -> None:
    """Write JSON so that readers see either the old file or the complete new one."""
    text = json.dumps(data, indent=1, sort_keys=True, allow_nan=False)
    with atomic_write(path, "w", encoding="utf-8") as stream:
        stream.write(text + "\n")


def _prepare_output(path: Path, overwrite: bool) -> None:
    if not path.exists():
        return
    if not overwrite:
        raise FileExistsError(f"bag output {path} already exists (pass overwrite=True to replace it)")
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
        metadata: Mapping[str, Any] | None = None,
        jpeg_quality: int = DEFAULT_JPEG_QUALITY,
        start_time_ns: int = DEFAULT_START_TIME_NS,
        period_s: float = DEFAULT_PERIOD_S,
        fov_deg: float = DEFAULT_FOV_DEG,
        overwrite: bool = False,
    ) -> None:
        if storage not in STORAGES:
            raise ValueError(f"unknown storage {storage!r}; expected one of {sorted(STORAGES)}")
        if image_format not in IMAGE_FORMATS:
            raise ValueError(f"unknown image_format {image_format!r}; expected one of {list(IMAGE_FORMATS)}")
        if not 1 <= int(jpeg_quality) <= 100:
            raise ValueError(f"jpeg_quality must be in [1, 100], got {jpeg_quality}")
        if int(start_time_ns) < 0:
            raise ValueError(f"start_time_ns must be >= 0, got {start_time_ns}")
        # The per-topic receive-time offsets must stay inside one period.
        if not (math.isfinite(period_s) and period_s * 1e9 > 4 * TOPIC_ORDER_OFFSET_NS):
            raise ValueError(f"period_s must be > {4 * TOPIC_ORDER_OFFSET_NS * 1e-9} s, got {period_s}")
        if not 0.0 < fov_deg < 180.0:
            raise ValueError(f"fov_deg must be in (0, 180), got {fov_deg}")
        if not isinstance(episode_id, str) or not episode_id:
            raise ValueError(f"episode_id must be a non-empty string, got {episode_id!r}")
        self.path = Path(path)
        self.episode_id = episode_id
        self.phase = parse_phase(phase)
        self.storage = storage
        self.image_format = image_format
        self.jpeg_quality = int(jpeg_quality)
        self.start_time_ns = int(start_time_ns)
        self.period_ns = round(period_s * 1e9)
        self.fov_deg = float(fov_deg)
        self.overwrite = overwrite
        # Converted now so that unserialisable metadata fails before anything is written.
        self.metadata = to_jsonable(dict(metadata or {}))
        self.num_steps = 0
        self.image_size: tuple[int, int] | None = None  # (width, height)
        self._ended = False
        self._last_step: int | None = None
        self._writer: Writer | None = None
        self._connections: dict[str, Connection] = {}
        self._closed = False
        self._types = csr_typestore().types

    @property
    def image_topic(self) -> str:
        return COMPRESSED_IMAGE_TOPIC if self.image_format == "jpeg" else IMAGE_TOPIC

    def open(self) -> EpisodeBagWriter:
        """Create the bag directory and its topics."""
        if self._writer is not None or self._closed:
            raise RuntimeError(f"bag writer for {self.path} was already opened")
        _prepare_output(self.path, self.overwrite)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        writer = Writer(self.path, version=9, storage_plugin=STORAGES[self.storage])
        try:
            writer.open()
        except WriterError as exc:
            raise FileExistsError(str(exc)) from exc
        self._writer = writer
        store = csr_typestore()
        try:
            topics = (
                (CAMERA_INFO_TOPIC, CAMERA_INFO_TYPE),
                (self.image_topic, COMPRESSED_IMAGE_TYPE if self.image_format == "jpeg" else IMAGE_TYPE),
                (GT_DETECTIONS_TOPIC, DETECTION_ARRAY_TYPE),
                (AGENT_STEP_TOPIC, AGENT_STEP_TYPE),
            )
            for topic, msgtype in topics:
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

    # -- messages ------------------------------------------------------------------------------------------

    def _header(self, stamp_ns: int, frame_id: str) -> Any:
        t = self._types
        stamp = t["builtin_interfaces/msg/Time"](
            sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000
        )
        return t["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)

    def _camera_info(self, stamp_ns: int, width: int, height: int) -> Any:
        t = self._types
        k = camera_matrix(width, height, self.fov_deg)
        p = np.hstack([k, np.zeros((3, 1))])
        roi = t["sensor_msgs/msg/RegionOfInterest"](
            x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
        )
        return t[CAMERA_INFO_TYPE](
            header=self._header(stamp_ns, CAMERA_FRAME_ID),
            height=height,
            width=width,
            distortion_model="plumb_bob",
            d=np.zeros(5),
            k=k.reshape(-1),
            r=np.eye(3).reshape(-1),
            p=p.reshape(-1),
            binning_x=0,
            binning_y=0,
            roi=roi,
        )

    def _image(self, stamp_ns: int, rgb: np.ndarray) -> Any:
        header = self._header(stamp_ns, CAMERA_FRAME_ID)
        if self.image_format == "raw":
            height, width = rgb.shape[:2]
            return self._types[IMAGE_TYPE](
                header=header,
                height=height,
                width=width,
                encoding="rgb8",
                is_bigendian=0,
                step=width * 3,
                data=np.ascontiguousarray(rgb).reshape(-1),
            )
        data = encode_jpeg(rgb, self.jpeg_quality)
        return self._types[COMPRESSED_IMAGE_TYPE](header=header, format=JPEG_FORMAT, data=data)

    def _detections(self, stamp_ns: int, obs: Observation, boxes: np.ndarray, width: int, height: int) -> Any:
        t = self._types
        detection = t["csr_msgs/msg/Detection"]
        detections = [
            detection(
                x_min=float(b[0]),
                y_min=float(b[1]),
                x_max=float(b[2]),
                y_max=float(b[3]),
                score=1.0,
                instance_id=int(i),
                pickupable=bool(p),
            )
            for b, i, p in zip(boxes, obs.instance_ids, obs.pickupable, strict=True)
        ]
        return t[DETECTION_ARRAY_TYPE](
            header=self._header(stamp_ns, CAMERA_FRAME_ID),
            image_width=width,
            image_height=height,
            detections=detections,
        )

    def _agent_step(self, stamp_ns: int, obs: Observation, end_of_phase: bool) -> Any:
        t = self._types
        pose = t["csr_msgs/msg/AgentPose"](
            x=float(obs.pose.x),
            y=float(obs.pose.y),
            yaw_deg=float(obs.pose.yaw_deg),
            horizon_deg=float(obs.pose.horizon_deg),
        )
        return t[AGENT_STEP_TYPE](
            header=self._header(stamp_ns, ""),
            episode_id=self.episode_id,
            phase=int(self.phase),
            step_index=int(obs.step),
            action=str(obs.action),
            action_success=bool(obs.action_success),
            pose=pose,
            end_of_phase=bool(end_of_phase),
        )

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
        # Built and serialised before writing anything, so that a bad observation leaves the bag unchanged.
        messages = (
            (CAMERA_INFO_TOPIC, self._camera_info(stamp, width, height)),
            (self.image_topic, self._image(stamp, obs.rgb)),
            (GT_DETECTIONS_TOPIC, self._detections(stamp, obs, boxes, width, height)),
            (AGENT_STEP_TOPIC, self._agent_step(stamp, obs, end_of_phase)),
        )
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
            "image_width": width,
            "image_height": height,
            "fov_deg": self.fov_deg,
            "start_time_ns": self.start_time_ns,
            "period_ns": self.period_ns,
            "episode": self.metadata,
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
    have increasing stamps. ``writer_options`` go to EpisodeBagWriter (jpeg_quality, start_time_ns, period_s,
    fov_deg, overwrite).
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
                raise FileExistsError(f"bag output {path} already exists (pass overwrite=True to replace it)")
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
