"""Record one phase (walkthrough or unshuffle) of a simulator episode as a rosbag2 bag, through rosbags.

A bag holds up to six topics, one message of each per step, all sharing one header stamp:

- the image, in one of two forms (``image_format``), named the way image_transport names its transports:
  - ``"raw"``: ``/camera/image_raw`` as sensor_msgs/msg/Image, encoding ``rgb8``, exact pixels;
  - ``"jpeg"`` (default, ~10x smaller): ``/camera/image_raw/compressed`` as sensor_msgs/msg/CompressedImage,
    JPEG at ``jpeg_quality`` (default 90), format ``"rgb8; jpeg compressed bgr8"``: the string
    compressed_image_transport writes, so its subscribers (and rqt) decode it back to rgb8. The JPEG holds BGR
    pixels, as every JPEG written by OpenCV-based ROS code does;
- the depth (REP 118: planar depth, z along the optical axis, aligned pixel for pixel with the image), in one
  of three forms (``depth_format``):
  - ``"png"`` (default): ``/camera/depth/image_raw/compressedDepth`` as sensor_msgs/msg/CompressedImage in
    compressed_depth_image_transport's layout: format ``"16UC1; compressedDepth png"``, data = its 12-byte
    ConfigHeader (int32 compression format 0 = INV_DEPTH, then two float32 depth quantisation parameters,
    unused for 16UC1 and written as 0) followed by the PNG of the 16-bit image;
  - ``"raw"``: ``/camera/depth/image_raw`` as sensor_msgs/msg/Image, encoding ``16UC1``;
  - ``"none"``: no depth topic.
  Both forms hold millimetres (uint16), 0 = no reading; csr_ros.bag.reader.decode_depth reads them (and
  32FC1 metres) back;
- ``/camera/pose`` (``camera_pose=True``, default): geometry_msgs/msg/PoseStamped, frame_id ``"room"``, the
  pose of the camera optical frame (frame_id ``"camera"``: x right, y down, z forward, REP 103) in the room
  frame (csr_ros.sim.world.optical_pose), quaternion x, y, z, w;
- ``/camera/camera_info``: sensor_msgs/msg/CameraInfo, pinhole from the field of view, plumb_bob with zero
  distortion, R identity, P = [K | 0];
- ``/agent/step``: csr_msgs/msg/AgentStep (episode, phase, step index, action, success, pose, end_of_phase on
  the last step);
- ``/csr/gt/detections``: csr_msgs/msg/DetectionArray of the ground-truth boxes (instance id, pickupable,
  score 1.0, image size).

Camera topics (image, depth, camera_info, detections) use frame_id ``"camera"``. Header stamps are
``start_time_ns + step_index * period`` (defaults: a fixed epoch and 0.2 s, so bags are byte-for-byte
reproducible). The bag's own receive time of each message is its header stamp plus 0-5 us in the fixed topic
order camera_info, depth, camera pose, image, detections, agent step (absent topics leave no gap): tools
that order by receive time (ros2 bag play, our reader) then replay one step in a defined order, with the
AgentStep that may carry end_of_phase last.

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
import struct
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
from csr_ros.core.geometry import ROOM_FRAME_ID, quaternion_from_pose
from csr_ros.core.types import Phase
from csr_ros.sim.types import Observation

IMAGE_TOPIC = "/camera/image_raw"
COMPRESSED_IMAGE_TOPIC = "/camera/image_raw/compressed"
CAMERA_INFO_TOPIC = "/camera/camera_info"
AGENT_STEP_TOPIC = "/agent/step"
GT_DETECTIONS_TOPIC = "/csr/gt/detections"
DEPTH_TOPIC = "/camera/depth/image_raw"
COMPRESSED_DEPTH_TOPIC = "/camera/depth/image_raw/compressedDepth"
CAMERA_POSE_TOPIC = "/camera/pose"

IMAGE_TYPE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE_TYPE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"
AGENT_STEP_TYPE = "csr_msgs/msg/AgentStep"
DETECTION_ARRAY_TYPE = "csr_msgs/msg/DetectionArray"
POSE_STAMPED_TYPE = "geometry_msgs/msg/PoseStamped"

CAMERA_FRAME_ID = "camera"
JPEG_FORMAT = "rgb8; jpeg compressed bgr8"
COMPRESSED_DEPTH_FORMAT = "16UC1; compressedDepth png"
DEPTH_ENCODING = "16UC1"  # millimetres, 0 = no reading
# compressed_depth_image_transport's ConfigHeader: enum compressionFormat (int32; INV_DEPTH = 0) and float
# depthParam[2] (the inverse-depth quantisation, used only for 32FC1), little-endian, no padding: 12 bytes.
DEPTH_CONFIG_HEADER = struct.Struct("<iff")
# zlib level of recorded depth PNGs. 9 is the smallest (bags/ has a size limit) but slow: a 224 x 224 noisy
# frame takes ~40 ms at 9, ~3 ms at 6 (+5% bytes), ~1.5 ms at 3 (+24%); live publishers pass a lower level.
DEPTH_PNG_COMPRESSION = 9
EPISODE_FILE = "csr_episode.json"
CUSTOM_DATA_KEY = "csr_episode"
EPISODE_FORMAT = "csr_episode"
EPISODE_FORMAT_VERSION = 2  # 2: depth, camera pose and depth_noise fields

# 2024-01-01T00:00:00Z: a fixed default start so that the same episode always gives the same bag.
DEFAULT_START_TIME_NS = 1_704_067_200 * 1_000_000_000
DEFAULT_PERIOD_S = 0.2
DEFAULT_FOV_DEG = 90.0
DEFAULT_JPEG_QUALITY = 90
# Receive-time offset between the topics of one step (see the module docstring).
TOPIC_ORDER_OFFSET_NS = 1_000
MAX_TOPICS_PER_STEP = 6

StorageName = Literal["mcap", "sqlite3"]
ImageFormat = Literal["jpeg", "raw"]
DepthFormat = Literal["png", "raw", "none"]
STORAGES: dict[str, StoragePlugin] = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
IMAGE_FORMATS = ("jpeg", "raw")
DEPTH_FORMATS = ("png", "raw", "none")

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


def depth_to_mm(depth: np.ndarray) -> np.ndarray:
    """(H, W) uint16 millimetres of float metres (0 for no reading, NaN, negative; clipped at 65.535 m)."""
    d = np.asarray(depth, np.float64)
    mm = np.where(np.isfinite(d) & (d > 0.0), np.rint(d * 1000.0), 0.0)
    return np.clip(mm, 0, 65535).astype(np.uint16)


def encode_compressed_depth(depth: np.ndarray, level: int = DEPTH_PNG_COMPRESSION) -> np.ndarray:
    """compressedDepth payload (uint8) of float metres: the 12-byte ConfigHeader, then a 16-bit PNG of mm
    (zlib `level` 0-9)."""
    ok, png = cv2.imencode(".png", depth_to_mm(depth), [cv2.IMWRITE_PNG_COMPRESSION, int(level)])
    if not ok:
        raise RuntimeError("OpenCV failed to PNG-encode the depth image")
    header = np.frombuffer(DEPTH_CONFIG_HEADER.pack(0, 0.0, 0.0), np.uint8)
    return np.concatenate([header, png.reshape(-1)])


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
        depth_format: DepthFormat = "png",
        camera_pose: bool = True,
        depth_noise: Mapping[str, Any] | None = None,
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
        writer = Writer(self.path, version=9, storage_plugin=STORAGES[self.storage])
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

    def _depth(self, stamp_ns: int, depth: np.ndarray) -> Any:
        header = self._header(stamp_ns, CAMERA_FRAME_ID)
        if self.depth_format == "raw":
            mm = depth_to_mm(depth)
            height, width = mm.shape
            return self._types[IMAGE_TYPE](
                header=header,
                height=height,
                width=width,
                encoding=DEPTH_ENCODING,
                is_bigendian=0,
                step=width * 2,
                data=np.frombuffer(mm.astype("<u2").tobytes(), np.uint8),
            )
        return self._types[COMPRESSED_IMAGE_TYPE](
            header=header, format=COMPRESSED_DEPTH_FORMAT, data=encode_compressed_depth(depth)
        )

    def _camera_pose(self, stamp_ns: int, t_room_camera: np.ndarray) -> Any:
        t = self._types
        p, q = quaternion_from_pose(t_room_camera)
        pose = t["geometry_msgs/msg/Pose"](
            position=t["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2])),
            orientation=t["geometry_msgs/msg/Quaternion"](
                x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])
            ),
        )
        return t[POSE_STAMPED_TYPE](header=self._header(stamp_ns, ROOM_FRAME_ID), pose=pose)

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
                # Ground-truth boxes are 2D; the detector node lifts them with the bag's depth and pose.
                position=t["geometry_msgs/msg/Point"](x=0.0, y=0.0, z=0.0),
                extent=0.0,
                position_valid=False,
            )
            for b, i, p in zip(boxes, obs.instance_ids, obs.pickupable, strict=True)
        ]
        return t[DETECTION_ARRAY_TYPE](
            header=self._header(stamp_ns, CAMERA_FRAME_ID),
            image_width=width,
            image_height=height,
            detections=detections,
            view=_no_view(t),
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
        # Built and serialised before writing anything, so that a bad observation leaves the bag unchanged.
        messages = [(CAMERA_INFO_TOPIC, self._camera_info(stamp, width, height))]
        if self.depth_topic is not None:
            messages.append((self.depth_topic, self._depth(stamp, obs.depth)))
        if self.camera_pose:
            messages.append((CAMERA_POSE_TOPIC, self._camera_pose(stamp, np.asarray(obs.camera_pose, float))))
        messages += [
            (self.image_topic, self._image(stamp, obs.rgb)),
            (GT_DETECTIONS_TOPIC, self._detections(stamp, obs, boxes, width, height)),
            (AGENT_STEP_TOPIC, self._agent_step(stamp, obs, end_of_phase)),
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


def _no_view(t: Any) -> Any:
    """An empty csr_msgs/CameraView (valid false): the recorded boxes carry no view of their own."""
    point = t["geometry_msgs/msg/Point"](x=0.0, y=0.0, z=0.0)
    quat = t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)
    return t["csr_msgs/msg/CameraView"](
        valid=False, frame_id="", pose=t["geometry_msgs/msg/Pose"](position=point, orientation=quat),
        fx=0.0, fy=0.0, cx=0.0, cy=0.0, width=0, height=0, depth_grid_width=0, depth_grid_height=0,
        depth_mm=np.zeros(0, np.uint16),
    )  # fmt: skip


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
