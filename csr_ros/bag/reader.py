"""Read csr bags (and any rosbag2 bag) through rosbags, with clear errors, without rclpy.

- ``open_bag(path)``: an open ``Bag`` (context manager) with topics, counts and custom_data;
- ``iter_messages(path, topics)``: ``BagMessage``s in receive-time order, ``rawdata`` being the CDR bytes as
  recorded, so a player can publish them unchanged;
- ``decode(message)``: the message as a rosbags object (csr typestore: Jazzy + csr_msgs);
- ``read_episode(path)``: one recorded phase decoded into per-step records (see episode_bag for the layout);
- ``decode_depth(msg)``: (H, W) float32 metres (0.0 = no reading) from a 16UC1 or 32FC1 sensor_msgs Image or a
  compressed_depth_image_transport CompressedImage ("16UC1; compressedDepth png", or 32FC1's inverse-depth
  PNG).

Errors: a missing path raises FileNotFoundError naming it; anything that is not a readable bag (no
metadata.yaml, bad YAML, truncated or corrupt storage, fewer messages than metadata.yaml promises, a step with
a missing topic) raises ``BagError`` (a ValueError) with the reason.
"""

from __future__ import annotations

import json
import os
import sqlite3
import struct
from collections.abc import Collection, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

import cv2
import numpy as np
import yaml
from rosbags.rosbag2 import Reader, ReaderError
from rosbags.serde import SerdeError

from csr_ros.bag.encoding import DEPTH_CONFIG_HEADER
from csr_ros.bag.topics import (
    AGENT_STEP_TOPIC,
    CAMERA_INFO_TOPIC,
    CAMERA_POSE_TOPIC,
    COMPRESSED_DEPTH_TOPIC,
    COMPRESSED_IMAGE_TOPIC,
    CUSTOM_DATA_KEY,
    DEPTH_TOPIC,
    EPISODE_FILE,
    GT_DETECTIONS_TOPIC,
    IMAGE_TOPIC,
)
from csr_ros.bag.typestore import csr_typestore
from csr_ros.core.geometry import pose_from_quaternion
from csr_ros.core.types import AgentPose, Phase
from csr_ros.sim.types import Observation

# Low-level failures rosbags lets through from damaged files.
_STORAGE_ERRORS = (ReaderError, struct.error, EOFError, sqlite3.DatabaseError, UnicodeDecodeError, KeyError)


class BagError(ValueError):
    """A path that is not a readable rosbag2 bag, or a bag whose content is not what was expected."""


@dataclass(frozen=True)
class BagMessage:
    """One recorded message: topic, type name, receive time (ns) and the serialised CDR bytes."""

    topic: str
    msgtype: str
    timestamp_ns: int
    rawdata: bytes


class Bag:
    """An open rosbag2 bag (a directory with metadata.yaml, or a single .mcap/.db3 file)."""

    def __init__(self, path: Path, reader: Reader) -> None:
        self.path = path
        self._reader = reader
        self.topics: dict[str, str] = {c.topic: c.msgtype for c in reader.connections}
        # The recorded definition's RIHS01 type hash per topic, where the bag has one (rosbag2 v9 bags).
        self.type_hashes: dict[str, str] = {
            c.topic: c.digest for c in reader.connections if str(c.digest or "").startswith("RIHS01_")
        }
        self.topic_counts: dict[str, int] = {}
        for connection in reader.connections:
            self.topic_counts[connection.topic] = (
                self.topic_counts.get(connection.topic, 0) + connection.msgcount
            )
        self.message_count: int = int(reader.message_count)
        self.start_time_ns: int = int(reader.start_time) if self.message_count else 0
        # rosbags reports duration as end - start + 1 ns; rosbag2's metadata.yaml stores end - start.
        self.duration_ns: int = max(0, int(reader.duration) - 1)
        metadata = getattr(reader.storage, "metadata", None)
        self.custom_data: dict[str, str] = dict(getattr(metadata, "custom", None) or {})
        self.ros_distro: str | None = reader.ros_distro
        known = csr_typestore().fielddefs
        self.unknown_types: tuple[str, ...] = tuple(
            sorted({t for t in self.topics.values() if t not in known})
        )

    def messages(self, topics: Collection[str] | None = None) -> Iterator[BagMessage]:
        """Messages of ``topics`` (all when None) in receive-time order; checks that none are missing."""
        wanted = set(self.topics) if topics is None else set(topics)
        if missing := sorted(wanted - set(self.topics)):
            raise BagError(f"bag {self.path} has no topic(s) {missing}; it has {sorted(self.topics)}")
        connections = [c for c in self._reader.connections if c.topic in wanted]
        seen = dict.fromkeys(wanted, 0)
        try:
            for connection, timestamp, data in self._reader.messages(connections=connections):
                seen[connection.topic] += 1
                yield BagMessage(connection.topic, connection.msgtype, int(timestamp), bytes(data))
        except _STORAGE_ERRORS as exc:
            raise BagError(f"bag {self.path} is corrupt or truncated: {exc}") from exc
        short = {t: (seen[t], self.topic_counts[t]) for t in wanted if seen[t] != self.topic_counts[t]}
        if short:
            details = ", ".join(f"{t}: {got} of {expected}" for t, (got, expected) in sorted(short.items()))
            raise BagError(
                f"bag {self.path} is truncated: metadata lists more messages than stored ({details})"
            )

    def close(self) -> None:
        if self._reader.is_open:
            self._reader.close()

    def __enter__(self) -> Bag:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def open_bag(path: str | os.PathLike[str]) -> Bag:
    """Open a bag for reading (close it, or use it as a context manager)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"bag not found: {path}")
    if path.is_dir() and not (path / "metadata.yaml").is_file():
        raise BagError(f"{path} is not a rosbag2 bag: it has no metadata.yaml")
    if path.is_file() and path.suffix not in (".mcap", ".db3"):
        raise BagError(f"{path} is not a rosbag2 bag: expected a bag directory or a .mcap/.db3 file")
    try:
        reader = Reader(path)
        reader.open()
    except FileNotFoundError as exc:  # rosbags' own, e.g. a storage file that metadata.yaml names
        raise BagError(f"{path} is not a readable bag (truncated or corrupt?): {exc}") from exc
    except (*_STORAGE_ERRORS, yaml.YAMLError, TypeError, ValueError) as exc:
        raise BagError(f"{path} is not a readable bag (truncated or corrupt?): {exc}") from exc
    return Bag(path, reader)


def iter_messages(
    path: str | os.PathLike[str], topics: Collection[str] | None = None
) -> Iterator[BagMessage]:
    """All messages of a bag (or of ``topics``) in receive-time order."""
    with open_bag(path) as bag:
        yield from bag.messages(topics)


def decode(message: BagMessage) -> Any:
    """Deserialise a message with the csr typestore (Jazzy types + csr_msgs)."""
    store = csr_typestore()
    if message.msgtype not in store.fielddefs:
        raise BagError(f"unknown message type {message.msgtype!r} on topic {message.topic}: cannot decode it")
    try:
        return store.deserialize_cdr(message.rawdata, message.msgtype)
    except (SerdeError, struct.error, IndexError, ValueError, UnicodeDecodeError) as exc:
        raise BagError(
            f"message on {message.topic} at {message.timestamp_ns} ns does not decode: {exc}"
        ) from exc


def _bytes_of(data: Any) -> np.ndarray:
    if isinstance(data, np.ndarray):
        return data.astype(np.uint8, copy=False).reshape(-1)
    if isinstance(data, bytes | bytearray | memoryview) or hasattr(data, "typecode"):
        return np.frombuffer(data, dtype=np.uint8)
    return np.asarray(data, dtype=np.uint8).reshape(-1)


def decode_image(msg: Any) -> np.ndarray:
    """(H, W, 3) uint8 RGB from a sensor_msgs Image (rgb8/bgr8/rgba8/bgra8/mono8) or CompressedImage.

    Works on rosbags and rclpy message objects alike (same field names).
    """
    if hasattr(msg, "format"):  # CompressedImage
        image = cv2.imdecode(_bytes_of(msg.data), cv2.IMREAD_COLOR)
        if image is None:
            raise BagError(f"compressed image (format {msg.format!r}) does not decode")
        # image_transport's "<enc>; jpeg compressed <enc2>": the JPEG holds enc2 pixels. cv2 hands back what
        # the encoder was given, so only a "compressed rgb8" payload is RGB already.
        compressed = msg.format.split(";", 1)[1] if ";" in msg.format else ""
        return image if "rgb" in compressed else cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}
    if msg.encoding not in channels:
        raise BagError(f"unsupported image encoding {msg.encoding!r}")
    height, width, step, c = int(msg.height), int(msg.width), int(msg.step), channels[msg.encoding]
    data = _bytes_of(msg.data)
    if step < width * c or len(data) < step * height:
        raise BagError(
            f"image data too short: {len(data)} bytes for {width}x{height} {msg.encoding}, step {step}"
        )
    image = data[: step * height].reshape(height, step)[:, : width * c].reshape(height, width, c)
    conversions = {
        "bgr8": cv2.COLOR_BGR2RGB,
        "rgba8": cv2.COLOR_RGBA2RGB,
        "bgra8": cv2.COLOR_BGRA2RGB,
        "mono8": cv2.COLOR_GRAY2RGB,
    }
    if msg.encoding in conversions:
        return cv2.cvtColor(image, conversions[msg.encoding])
    return image.copy()


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _compressed_depth(msg: Any) -> np.ndarray:
    fmt = str(msg.format)
    encoding, _, rest = fmt.partition(";")
    encoding, rest = encoding.strip(), rest.strip()
    if not rest.startswith("compressedDepth"):
        raise BagError(f"compressed depth format {fmt!r} is not compressed_depth_image_transport's")
    codec = rest.removeprefix("compressedDepth").strip() or "png"  # older publishers wrote no codec name
    if codec != "png":
        raise BagError(f"compressed depth codec {codec!r} is not supported (only png)")
    if encoding not in ("16UC1", "32FC1"):
        raise BagError(f"compressed depth encoding {encoding!r} is not supported (16UC1 or 32FC1)")
    data = _bytes_of(msg.data)
    size = DEPTH_CONFIG_HEADER.size
    if len(data) < size + len(_PNG_SIGNATURE):
        raise BagError(f"compressed depth payload truncated: {len(data)} bytes, header alone is {size}")
    _, quant_a, quant_b = DEPTH_CONFIG_HEADER.unpack(data[:size].tobytes())
    png = data[size:]
    if png[: len(_PNG_SIGNATURE)].tobytes() != _PNG_SIGNATURE:
        raise BagError("compressed depth payload holds no PNG after its 12-byte header")
    image = cv2.imdecode(png, cv2.IMREAD_UNCHANGED)
    if image is None or image.ndim != 2 or image.dtype != np.uint16:
        raise BagError("compressed depth PNG does not decode to a single-channel 16-bit image (truncated?)")
    if encoding == "16UC1":
        return image.astype(np.float32) / np.float32(1000.0)
    # 32FC1: the PNG holds inverse depth, q = quant_a / z + quant_b, 0 = no reading.
    q = image.astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = quant_a / (q - quant_b)
    return np.where((image > 0) & np.isfinite(z) & (z > 0), z, 0.0).astype(np.float32)


def decode_depth(msg: Any) -> np.ndarray:
    """(H, W) float32 metres, 0.0 = no reading (never NaN), from a depth Image or compressedDepth message.

    Image encodings: ``16UC1`` (also ``mono16``) millimetres with 0 = no reading, and ``32FC1`` metres with
    NaN / inf / <= 0 = no reading (REP 118). CompressedImage: compressed_depth_image_transport's
    ``"16UC1; compressedDepth png"`` (12-byte ConfigHeader + 16-bit PNG of millimetres) and its 32FC1
    inverse-depth variant. A wrong encoding, truncated data or an inconsistent size raise BagError.
    Works on rosbags and rclpy message objects alike.
    """
    if hasattr(msg, "format"):
        return _compressed_depth(msg)
    sizes = {"16UC1": 2, "mono16": 2, "32FC1": 4}
    if msg.encoding not in sizes:
        raise BagError(f"unsupported depth encoding {msg.encoding!r} (expected 16UC1 or 32FC1)")
    height, width, step, b = int(msg.height), int(msg.width), int(msg.step), sizes[msg.encoding]
    data = _bytes_of(msg.data)
    if height <= 0 or width <= 0 or step < width * b or len(data) < step * height:
        raise BagError(
            f"depth data does not fit: {len(data)} bytes for {width}x{height} {msg.encoding}, step {step}"
        )
    rows = data[: step * height].reshape(height, step)[:, : width * b]
    order = ">" if int(msg.is_bigendian) else "<"
    if b == 2:
        return np.ascontiguousarray(rows).view(f"{order}u2").astype(np.float32) / np.float32(1000.0)
    z = np.ascontiguousarray(rows).view(f"{order}f4").astype(np.float32)
    return np.where(np.isfinite(z) & (z > 0), z, np.float32(0.0)).astype(np.float32)


def decode_camera_pose(msg: Any) -> np.ndarray:
    """(4, 4) float64 transform of a geometry_msgs PoseStamped (or Pose)."""
    pose = msg.pose if hasattr(msg, "pose") else msg
    p, q = pose.position, pose.orientation
    try:
        return pose_from_quaternion((p.x, p.y, p.z), (q.x, q.y, q.z, q.w))
    except ValueError as exc:
        raise BagError(f"camera pose is invalid: {exc}") from None


def read_episode_metadata(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The csr_episode.json dict of a bag directory, else the copy in metadata.yaml's custom_data, else {}."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"bag not found: {path}")
    episode_file = path / EPISODE_FILE
    try:
        if episode_file.is_file():
            return json.loads(episode_file.read_text(encoding="utf-8"))
        with open_bag(path) as bag:
            text = bag.custom_data.get(CUSTOM_DATA_KEY)
        return json.loads(text) if text else {}
    except json.JSONDecodeError as exc:
        raise BagError(f"episode metadata of {path} is not valid JSON: {exc}") from exc


@dataclass(frozen=True, eq=False)
class RecordedStep:
    """One recorded step: image, ground-truth boxes and the AgentStep fields, at header stamp ``stamp_ns``."""

    stamp_ns: int
    step_index: int
    action: str
    action_success: bool
    pose: AgentPose
    end_of_phase: bool
    rgb: np.ndarray  # (H, W, 3) uint8
    boxes: np.ndarray  # (n, 4) float32 [x_min, y_min, x_max, y_max]
    instance_ids: np.ndarray  # (n,) int64
    pickupable: np.ndarray  # (n,) bool
    scores: np.ndarray  # (n,) float32
    # (H, W) float32 planar depth in metres, 0.0 = no reading; None when the bag has no depth topic.
    depth: np.ndarray | None = None
    # (4, 4) float64 T_room_camera of the optical frame (x right, y down, z forward); None: no /camera/pose.
    camera_pose: np.ndarray | None = None

    def to_observation(self) -> Observation:
        """The simulator Observation this step was recorded from (held_object is not recorded: -1)."""
        return Observation(
            rgb=self.rgb,
            boxes=self.boxes,
            instance_ids=self.instance_ids,
            pickupable=self.pickupable,
            pose=self.pose,
            step=self.step_index,
            action=self.action,
            action_success=self.action_success,
            depth=self.depth,
            camera_pose=self.camera_pose,
        )


@dataclass(frozen=True, eq=False)
class RecordedPhase:
    """One phase of an episode read from a bag; ``metadata`` is the csr_episode.json dict."""

    path: Path
    episode_id: str
    phase: Phase
    steps: list[RecordedStep]
    metadata: dict[str, Any]
    image_format: str  # "raw" or "jpeg"
    camera_matrix: np.ndarray | None = None  # 3x3 K from the first CameraInfo
    topics: dict[str, str] = field(default_factory=dict)
    depth_topic: str | None = None  # the depth topic read, None when the bag has none

    @property
    def has_depth(self) -> bool:
        """True when every step carries depth."""
        return self.depth_topic is not None

    @property
    def has_camera_pose(self) -> bool:
        return CAMERA_POSE_TOPIC in self.topics

    def __len__(self) -> int:
        return len(self.steps)


def _stamp_ns(header: Any) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _check_definitions(bag: Bag, topics: Collection[str]) -> None:
    """BagError when a csr_msgs topic was recorded with another definition of its type than this csr_ros
    has (its bytes would decode into the wrong fields): e.g. an AgentStep from before AgentPose.crouching."""
    store = csr_typestore()
    for topic in topics:
        msgtype, recorded = bag.topics[topic], bag.type_hashes.get(topic)
        if recorded and msgtype.startswith("csr_msgs/") and msgtype in store.fielddefs:
            if recorded != store.hash_rihs01(msgtype):
                raise BagError(
                    f"bag {bag.path}: {topic} was recorded with another definition of {msgtype} (an older "
                    f"csr_ros?); re-record the bag with this one"
                )


def check_bag_definitions(path: str | os.PathLike[str]) -> None:
    """BagError unless the bag opens and each of its csr_msgs topics has this csr_ros's definition: what a
    tool checks before it starts a node graph on the bag (bag_player would skip such a topic). Types this
    csr_ros does not know are not checked here; bag_player skips those too, with a warning."""
    with open_bag(path) as bag:
        _check_definitions(bag, list(bag.topics))


def read_episode(path: str | os.PathLike[str]) -> RecordedPhase:
    """Decode a recorded phase into per-step records, grouped by header stamp, in stamp order."""
    path = Path(path)
    with open_bag(path) as bag:
        if IMAGE_TOPIC in bag.topics:
            image_topic, image_format = IMAGE_TOPIC, "raw"
        elif COMPRESSED_IMAGE_TOPIC in bag.topics:
            image_topic, image_format = COMPRESSED_IMAGE_TOPIC, "jpeg"
        else:
            raise BagError(f"bag {path} has no {IMAGE_TOPIC} or {COMPRESSED_IMAGE_TOPIC} topic")
        if AGENT_STEP_TOPIC not in bag.topics:
            raise BagError(f"bag {path} has no {AGENT_STEP_TOPIC} topic")
        # The compressed form first, as for the image: a bag holding both is read from the smaller one.
        depth_topic = next((t for t in (COMPRESSED_DEPTH_TOPIC, DEPTH_TOPIC) if t in bag.topics), None)
        wanted = [AGENT_STEP_TOPIC, image_topic]
        optional = (GT_DETECTIONS_TOPIC, CAMERA_INFO_TOPIC, depth_topic, CAMERA_POSE_TOPIC)
        wanted += [t for t in optional if t is not None and t in bag.topics]
        _check_definitions(bag, wanted)
        by_stamp: dict[int, dict[str, Any]] = {}
        camera_k: np.ndarray | None = None
        for message in bag.messages(wanted):
            msg = decode(message)
            if message.topic == CAMERA_INFO_TOPIC:
                if camera_k is None:
                    camera_k = np.asarray(msg.k, dtype=np.float64).reshape(3, 3)
                continue
            group = by_stamp.setdefault(_stamp_ns(msg.header), {})
            if message.topic in group:
                raise BagError(
                    f"bag {path}: two {message.topic} messages share stamp {_stamp_ns(msg.header)}"
                )
            group[message.topic] = msg
        topics = dict(bag.topics)
    has_detections = GT_DETECTIONS_TOPIC in topics
    has_pose = CAMERA_POSE_TOPIC in topics
    steps: list[RecordedStep] = []
    episode_ids: set[str] = set()
    phases: set[int] = set()
    for stamp in sorted(by_stamp):
        group = by_stamp[stamp]
        needed = [AGENT_STEP_TOPIC, image_topic] + ([GT_DETECTIONS_TOPIC] if has_detections else [])
        needed += ([depth_topic] if depth_topic else []) + ([CAMERA_POSE_TOPIC] if has_pose else [])
        if missing := [t for t in needed if t not in group]:
            raise BagError(f"bag {path}: the step at stamp {stamp} ns lacks {missing}")
        rgb = decode_image(group[image_topic])
        depth = None
        if depth_topic is not None:
            try:
                depth = decode_depth(group[depth_topic])
            except BagError as exc:
                raise BagError(f"bag {path}: {depth_topic} at stamp {stamp} ns: {exc}") from exc
            if depth.shape != rgb.shape[:2]:
                raise BagError(
                    f"bag {path}: {depth_topic} at stamp {stamp} ns is {depth.shape[1]}x{depth.shape[0]}, "
                    f"the image {rgb.shape[1]}x{rgb.shape[0]}"
                )
        step_msg = group[AGENT_STEP_TOPIC]
        episode_ids.add(step_msg.episode_id)
        phases.add(int(step_msg.phase))
        detections = group[GT_DETECTIONS_TOPIC].detections if has_detections else []
        steps.append(
            RecordedStep(
                stamp_ns=stamp,
                step_index=int(step_msg.step_index),
                action=step_msg.action,
                action_success=bool(step_msg.action_success),
                pose=AgentPose(
                    float(step_msg.pose.x),
                    float(step_msg.pose.y),
                    float(step_msg.pose.yaw_deg),
                    float(step_msg.pose.horizon_deg),
                    bool(step_msg.pose.crouching),
                ),
                end_of_phase=bool(step_msg.end_of_phase),
                rgb=rgb,
                boxes=np.array(
                    [[d.x_min, d.y_min, d.x_max, d.y_max] for d in detections], np.float32
                ).reshape(-1, 4),
                instance_ids=np.array([d.instance_id for d in detections], np.int64),
                pickupable=np.array([d.pickupable for d in detections], bool),
                scores=np.array([d.score for d in detections], np.float32),
                depth=depth,
                camera_pose=decode_camera_pose(group[CAMERA_POSE_TOPIC]) if has_pose else None,
            )
        )
    if not steps:
        raise BagError(f"bag {path} holds no steps")
    if len(episode_ids) != 1 or len(phases) != 1:
        raise BagError(f"bag {path} mixes episodes {sorted(episode_ids)} / phases {sorted(phases)}")
    try:
        phase = Phase(phases.pop())
    except ValueError as exc:
        raise BagError(f"bag {path}: unknown phase value: {exc}") from exc
    return RecordedPhase(
        path=path,
        episode_id=episode_ids.pop(),
        phase=phase,
        steps=steps,
        metadata=read_episode_metadata(path) if path.is_dir() else {},
        image_format=image_format,
        camera_matrix=camera_k,
        topics=topics,
        depth_topic=depth_topic,
    )
