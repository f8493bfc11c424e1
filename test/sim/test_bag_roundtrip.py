"""Episode bags: written through rosbags, read back, every message decoded with rclpy's own deserialiser."""

from __future__ import annotations

import json
import math
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from csr_msgs.msg import AgentStep, DetectionArray
from geometry_msgs.msg import PoseStamped
from rclpy.serialization import deserialize_message
from rosbags.rosbag2 import StoragePlugin, Writer
from sensor_msgs.msg import CameraInfo, CompressedImage, Image

from csr_ros.bag import topics
from csr_ros.bag.episode_bag import (
    DEFAULT_PERIOD_S,
    DEFAULT_START_TIME_NS,
    EpisodeBagWriter,
    write_episode_bags,
)
from csr_ros.bag.reader import (
    BagError,
    check_bag_definitions,
    decode,
    iter_messages,
    open_bag,
    read_episode,
    read_episode_metadata,
)
from csr_ros.bag.typestore import csr_typestore
from csr_ros.core.types import ACTIONS, AgentPose, Phase
from csr_ros.sim.types import Observation
from csr_ros.tools import demo

WIDTH, HEIGHT = 56, 40  # not square, so that a width/height mix-up shows
PERIOD_NS = round(DEFAULT_PERIOD_S * 1e9)
RCLPY_TYPES = {
    topics.IMAGE_TOPIC: Image,
    topics.COMPRESSED_IMAGE_TOPIC: CompressedImage,
    topics.CAMERA_INFO_TOPIC: CameraInfo,
    topics.AGENT_STEP_TOPIC: AgentStep,
    topics.GT_DETECTIONS_TOPIC: DetectionArray,
    topics.DEPTH_TOPIC: Image,
    topics.COMPRESSED_DEPTH_TOPIC: CompressedImage,
    topics.CAMERA_POSE_TOPIC: PoseStamped,
}
# The depth form each (storage, image format) case is written with; "none" also leaves out the camera pose.
DEPTH_OF = {
    ("mcap", "raw"): "raw",
    ("mcap", "jpeg"): "png",
    ("sqlite3", "raw"): "none",
    ("sqlite3", "jpeg"): "png",
}
METADATA = {
    "seed": 17,
    "room": {"num_objects": 3, "name": "room-17"},
    "moved": np.array([4, 9]),  # numpy values must become JSON lists/numbers
    "goal_corners": np.arange(24, dtype=np.float64).reshape(8, 3) / 10,
    "scale": np.float32(0.5),
}
JSON_METADATA = {
    "seed": 17,
    "room": {"num_objects": 3, "name": "room-17"},
    "moved": [4, 9],
    "goal_corners": (np.arange(24, dtype=np.float64).reshape(8, 3) / 10).tolist(),
    "scale": 0.5,
}


def smooth_image(rng: np.random.Generator) -> np.ndarray:
    """Smooth random RGB (JPEG keeps it within a few grey levels; channels differ, so a swap shows)."""
    coarse = rng.integers(0, 256, size=(5, 7, 3), dtype=np.uint8)
    return cv2.resize(coarse, (WIDTH, HEIGHT), interpolation=cv2.INTER_LINEAR)


def random_depth(rng: np.random.Generator) -> np.ndarray:
    """Metres on the millimetre grid (what 16UC1 holds exactly), 0.4-6 m, a few pixels without a reading."""
    coarse = rng.uniform(0.4, 6.0, size=(4, 6)).astype(np.float32)
    depth = np.rint(cv2.resize(coarse, (WIDTH, HEIGHT), interpolation=cv2.INTER_LINEAR) * 1000) / 1000
    depth[rng.random((HEIGHT, WIDTH)) < 0.05] = 0.0
    return depth.astype(np.float32)


def random_pose(rng: np.random.Generator) -> np.ndarray:
    """A random rigid transform (rotation from a QR decomposition, det +1)."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    t = np.eye(4)
    t[:3, :3], t[:3, 3] = q, rng.uniform(-3, 3, 3)
    return t


def step_topics(image_format: str, depth_format: str) -> list[str]:
    """The topics of one step in receive-time order."""
    image_topic = topics.IMAGE_TOPIC if image_format == "raw" else topics.COMPRESSED_IMAGE_TOPIC
    depth = {
        "png": [topics.COMPRESSED_DEPTH_TOPIC, topics.CAMERA_POSE_TOPIC],
        "raw": [topics.DEPTH_TOPIC, topics.CAMERA_POSE_TOPIC],
    }
    return [
        topics.CAMERA_INFO_TOPIC,
        *depth.get(depth_format, []),
        image_topic,
        topics.GT_DETECTIONS_TOPIC,
        topics.AGENT_STEP_TOPIC,
    ]


def make_observations(seed: int, count: int, smooth: bool) -> list[Observation]:
    rng = np.random.default_rng(seed)
    observations = []
    for step in range(count):
        n = 0 if step == 2 else int(rng.integers(1, 6))  # one step without any box
        x0 = rng.uniform(0, WIDTH - 10, n)
        y0 = rng.uniform(0, HEIGHT - 10, n)
        boxes = np.stack([x0, y0, x0 + rng.uniform(2, 10, n), y0 + rng.uniform(2, 10, n)], 1).astype(
            np.float32
        )
        rgb = smooth_image(rng) if smooth else rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)
        observations.append(
            Observation(
                rgb=rgb,
                boxes=boxes.reshape(-1, 4),
                instance_ids=rng.integers(0, 40, n).astype(np.int64),
                pickupable=rng.random(n) < 0.5,
                pose=AgentPose(
                    x=float(rng.uniform(-3, 3)),
                    y=float(rng.uniform(-3, 3)),
                    yaw_deg=float(rng.choice([0.0, 90.0, 180.0, 270.0])),
                    horizon_deg=float(rng.choice([-30.0, 0.0, 30.0, 60.0])),
                    crouching=step % 2 == 1,
                ),
                step=step,
                action="" if step == 0 else str(rng.choice(ACTIONS)),
                action_success=bool(step == 0 or rng.random() < 0.8),
                depth=random_depth(rng),
                camera_pose=random_pose(rng),
            )
        )
    return observations


def rosidl_hash(msgtype: str) -> str | None:
    """The RIHS01 hash rosidl generated for a type (from its installed .json), if installed."""
    package, _, name = msgtype.split("/")
    path = Path(sys.prefix) / "share" / package / "msg" / f"{name}.json"
    if not path.is_file():
        return None
    hashes = json.loads(path.read_text())["type_hashes"]
    return next(h["hash_string"] for h in hashes if h["type_name"] == msgtype)


def stamp_ns(header) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


@pytest.fixture(scope="module")
def episodes(tmp_path_factory) -> dict:
    """Both phases written once per (storage, image format), shared by the read-back tests."""
    root = tmp_path_factory.mktemp("bags")
    walk_raw, unshuffle_raw = make_observations(1, 6, smooth=False), make_observations(2, 4, smooth=False)
    walk_smooth, unshuffle_smooth = make_observations(3, 6, smooth=True), make_observations(4, 4, smooth=True)
    written = {}
    for storage in ("mcap", "sqlite3"):
        for image_format in ("raw", "jpeg"):
            walk, unshuffle = (
                (walk_raw, unshuffle_raw) if image_format == "raw" else (walk_smooth, unshuffle_smooth)
            )
            depth_format = DEPTH_OF[storage, image_format]
            paths = write_episode_bags(
                root / f"{storage}-{image_format}",
                "ep-7",
                walk,
                unshuffle,
                METADATA,
                storage,
                image_format,
                depth_format=depth_format,
                camera_pose=depth_format != "none",
            )
            written[storage, image_format] = (paths, walk, unshuffle)
    return written


CASES = [("mcap", "raw"), ("mcap", "jpeg"), ("sqlite3", "raw"), ("sqlite3", "jpeg")]


def check_image(msg, expected: np.ndarray, image_format: str) -> None:
    if image_format == "raw":
        assert isinstance(msg, Image)
        assert (msg.height, msg.width, msg.encoding, msg.step, msg.is_bigendian) == (
            HEIGHT,
            WIDTH,
            "rgb8",
            WIDTH * 3,
            0,
        )
        got = np.frombuffer(bytes(msg.data), np.uint8).reshape(HEIGHT, WIDTH, 3)
        np.testing.assert_array_equal(got, expected)
    else:
        assert isinstance(msg, CompressedImage)
        assert "jpeg" in msg.format
        bgr = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_COLOR)
        got = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        assert got.shape == expected.shape
        assert np.abs(got.astype(int) - expected.astype(int)).mean() < 4.0


@pytest.mark.parametrize(("storage", "image_format"), CASES)
@pytest.mark.parametrize("phase", [Phase.WALKTHROUGH, Phase.UNSHUFFLE])
def test_every_message_decodes_with_rclpy(episodes, storage, image_format, phase) -> None:
    (walk_path, unshuffle_path), walk, unshuffle = episodes[storage, image_format]
    path, observations = (walk_path, walk) if phase == Phase.WALKTHROUGH else (unshuffle_path, unshuffle)
    image_topic = topics.IMAGE_TOPIC if image_format == "raw" else topics.COMPRESSED_IMAGE_TOPIC
    depth_format = DEPTH_OF[storage, image_format]
    expected_topics = step_topics(image_format, depth_format)
    per_step = len(expected_topics)
    messages = list(iter_messages(path))
    assert len(messages) == per_step * len(observations)
    timestamps = [m.timestamp_ns for m in messages]
    assert timestamps == sorted(timestamps)
    first_stamp = None
    for index, obs in enumerate(observations):
        group = messages[per_step * index : per_step * index + per_step]
        assert [m.topic for m in group] == expected_topics
        decoded = {m.topic: deserialize_message(m.rawdata, RCLPY_TYPES[m.topic]) for m in group}
        stamps = {stamp_ns(msg.header) for msg in decoded.values()}
        assert len(stamps) == 1, "all messages of a step share one header stamp"
        stamp = stamps.pop()
        first_stamp = stamp if first_stamp is None else first_stamp
        assert stamp == first_stamp + obs.step * PERIOD_NS
        if phase == Phase.WALKTHROUGH:
            assert first_stamp == DEFAULT_START_TIME_NS
        for topic in (
            topics.CAMERA_INFO_TOPIC,
            image_topic,
            topics.GT_DETECTIONS_TOPIC,
            topics.DEPTH_TOPIC,
            topics.COMPRESSED_DEPTH_TOPIC,
        ):
            if topic in decoded:
                assert decoded[topic].header.frame_id == "camera"
        if depth_format == "raw":
            depth_msg = decoded[topics.DEPTH_TOPIC]
            assert (depth_msg.encoding, depth_msg.step, depth_msg.is_bigendian) == ("16UC1", 2 * WIDTH, 0)
            mm = np.frombuffer(bytes(depth_msg.data), "<u2").reshape(HEIGHT, WIDTH)
            np.testing.assert_array_equal(mm, np.rint(obs.depth * 1000).astype(np.uint16))
        elif depth_format == "png":
            depth_msg = decoded[topics.COMPRESSED_DEPTH_TOPIC]
            assert depth_msg.format == "16UC1; compressedDepth png"
            data = bytes(depth_msg.data)
            # compressed_depth_image_transport's ConfigHeader (int32 + 2 float32), then the PNG itself.
            assert data[:12] == b"\x00" * 12 and data[12:20] == b"\x89PNG\r\n\x1a\n"
            mm = cv2.imdecode(np.frombuffer(data[12:], np.uint8), cv2.IMREAD_UNCHANGED)
            assert mm.dtype == np.uint16
            np.testing.assert_array_equal(mm, np.rint(obs.depth * 1000).astype(np.uint16))
        if topics.CAMERA_POSE_TOPIC in decoded:
            pose = decoded[topics.CAMERA_POSE_TOPIC]
            assert pose.header.frame_id == "map"
            p, q = pose.pose.position, pose.pose.orientation
            np.testing.assert_allclose([p.x, p.y, p.z], obs.camera_pose[:3, 3])
            x, y, z, w = q.x, q.y, q.z, q.w
            rot = np.array(
                [
                    [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                    [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                    [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
                ]
            )
            np.testing.assert_allclose(rot, obs.camera_pose[:3, :3], atol=1e-12)
        assert all(0 <= m.timestamp_ns - stamp < PERIOD_NS for m in group)

        check_image(decoded[image_topic], obs.rgb, image_format)

        info = decoded[topics.CAMERA_INFO_TOPIC]
        f = (WIDTH / 2) / math.tan(math.radians(90.0) / 2)
        assert (info.width, info.height, info.distortion_model) == (WIDTH, HEIGHT, "plumb_bob")
        np.testing.assert_allclose(info.k, [f, 0, WIDTH / 2, 0, f, HEIGHT / 2, 0, 0, 1])
        np.testing.assert_allclose(info.p, [f, 0, WIDTH / 2, 0, 0, f, HEIGHT / 2, 0, 0, 0, 1, 0])
        np.testing.assert_allclose(info.r, np.eye(3).reshape(-1))
        np.testing.assert_array_equal(info.d, np.zeros(5))

        step = decoded[topics.AGENT_STEP_TOPIC]
        assert step.episode_id == "ep-7"
        assert step.phase == int(phase)
        assert step.step_index == obs.step
        assert step.action == obs.action
        assert step.action_success == obs.action_success
        assert (step.pose.x, step.pose.y, step.pose.yaw_deg, step.pose.horizon_deg, step.pose.crouching) == (
            obs.pose.x,
            obs.pose.y,
            obs.pose.yaw_deg,
            obs.pose.horizon_deg,
            obs.pose.crouching,
        )
        assert step.end_of_phase == (index == len(observations) - 1)

        detections = decoded[topics.GT_DETECTIONS_TOPIC]
        assert (detections.image_width, detections.image_height) == (WIDTH, HEIGHT)
        assert len(detections.detections) == len(obs.boxes)
        for det, box, instance, pick in zip(
            detections.detections, obs.boxes, obs.instance_ids, obs.pickupable, strict=True
        ):
            np.testing.assert_array_equal(np.float32([det.x_min, det.y_min, det.x_max, det.y_max]), box)
            assert det.score == 1.0
            assert det.instance_id == instance
            assert det.pickupable == pick


def test_unshuffle_clock_follows_the_walkthrough(episodes) -> None:
    (walk_path, unshuffle_path), _, _ = episodes["mcap", "raw"]
    walk_last = max(m.timestamp_ns for m in iter_messages(walk_path))
    unshuffle_first = min(m.timestamp_ns for m in iter_messages(unshuffle_path))
    assert unshuffle_first > walk_last


@pytest.mark.parametrize(("storage", "image_format"), CASES)
def test_read_episode_round_trip(episodes, storage, image_format) -> None:
    (walk_path, unshuffle_path), walk, unshuffle = episodes[storage, image_format]
    for path, observations, phase in (
        (walk_path, walk, Phase.WALKTHROUGH),
        (unshuffle_path, unshuffle, Phase.UNSHUFFLE),
    ):
        recorded = read_episode(path)
        assert recorded.episode_id == "ep-7" and recorded.phase == phase
        assert recorded.image_format == image_format
        assert len(recorded) == len(observations)
        assert recorded.metadata["episode"] == JSON_METADATA
        assert recorded.metadata["phase"] == phase.name.lower()
        assert recorded.metadata["num_steps"] == len(observations)
        assert recorded.metadata["storage"] == storage
        assert recorded.camera_matrix is not None and recorded.camera_matrix[0, 2] == WIDTH / 2
        for index, (step, obs) in enumerate(zip(recorded.steps, observations, strict=True)):
            assert step.step_index == obs.step and step.action == obs.action
            assert step.action_success == obs.action_success and step.pose == obs.pose
            assert step.end_of_phase == (index == len(observations) - 1)
            np.testing.assert_array_equal(step.boxes, obs.boxes)
            np.testing.assert_array_equal(step.instance_ids, obs.instance_ids)
            np.testing.assert_array_equal(step.pickupable, obs.pickupable)
            assert step.rgb.shape == (HEIGHT, WIDTH, 3) and step.rgb.dtype == np.uint8
            if image_format == "raw":
                np.testing.assert_array_equal(step.rgb, obs.rgb)
            else:
                assert np.abs(step.rgb.astype(int) - obs.rgb.astype(int)).mean() < 4.0
            if DEPTH_OF[storage, image_format] == "none":
                assert step.depth is None and step.camera_pose is None and not recorded.has_depth
            else:
                assert recorded.has_depth and step.depth.dtype == np.float32
                np.testing.assert_array_equal(step.depth, obs.depth)  # exact: mm in, mm out
                np.testing.assert_allclose(step.camera_pose, obs.camera_pose, atol=1e-12)
            back = step.to_observation()
            assert back.step == obs.step and back.pose == obs.pose


@pytest.mark.parametrize(("storage", "image_format"), CASES)
def test_metadata_yaml_has_the_rosbag2_structure(episodes, storage, image_format) -> None:
    (walk_path, _), walk, _ = episodes[storage, image_format]
    info = yaml.safe_load((walk_path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    n = len(walk)
    assert info["version"] == 9
    assert info["storage_identifier"] == storage
    files = info["relative_file_paths"]
    assert len(files) == 1 and (walk_path / files[0]).is_file()
    assert files[0].endswith(".mcap" if storage == "mcap" else ".db3")
    expected_topics = step_topics(image_format, DEPTH_OF[storage, image_format])
    assert info["message_count"] == len(expected_topics) * n
    times = [m.timestamp_ns for m in iter_messages(walk_path)]
    assert info["starting_time"]["nanoseconds_since_epoch"] == min(times) == DEFAULT_START_TIME_NS
    assert info["duration"]["nanoseconds"] == max(times) - min(times)
    assert info["compression_format"] == "" and info["compression_mode"] == ""
    assert info["files"] == [
        {
            "path": files[0],
            "starting_time": {"nanoseconds_since_epoch": min(times)},
            "duration": {"nanoseconds": max(times) - min(times)},
            "message_count": len(expected_topics) * n,
        }
    ]
    image_topic = topics.IMAGE_TOPIC if image_format == "raw" else topics.COMPRESSED_IMAGE_TOPIC
    expected_types = {
        topics.CAMERA_INFO_TOPIC: "sensor_msgs/msg/CameraInfo",
        image_topic: "sensor_msgs/msg/Image" if image_format == "raw" else "sensor_msgs/msg/CompressedImage",
        topics.GT_DETECTIONS_TOPIC: "csr_msgs/msg/DetectionArray",
        topics.AGENT_STEP_TOPIC: "csr_msgs/msg/AgentStep",
        topics.DEPTH_TOPIC: "sensor_msgs/msg/Image",
        topics.COMPRESSED_DEPTH_TOPIC: "sensor_msgs/msg/CompressedImage",
        topics.CAMERA_POSE_TOPIC: "geometry_msgs/msg/PoseStamped",
    }
    expected_types = {t: expected_types[t] for t in expected_topics}
    recorded = {t["topic_metadata"]["name"]: t for t in info["topics_with_message_count"]}
    assert set(recorded) == set(expected_types)
    for name, entry in recorded.items():
        meta = entry["topic_metadata"]
        assert entry["message_count"] == n
        assert meta["type"] == expected_types[name]
        assert meta["serialization_format"] == "cdr"
        (qos,) = meta["offered_qos_profiles"]  # v9: a list of mappings, not a YAML string
        assert qos["reliability"] == "reliable" and qos["durability"] == "volatile"
        assert qos["history"] == "keep_last" and qos["depth"] == 10
        assert set(qos) >= {"deadline", "lifespan", "liveliness", "liveliness_lease_duration"}
        assert meta["type_description_hash"].startswith("RIHS01_")
        if (expected_hash := rosidl_hash(meta["type"])) is not None:
            assert meta["type_description_hash"] == expected_hash
    episode = json.loads((walk_path / topics.EPISODE_FILE).read_text())
    assert json.loads(info["custom_data"][topics.CUSTOM_DATA_KEY]) == episode
    assert episode["episode_id"] == "ep-7" and episode["complete"] is True
    assert episode["image_width"] == WIDTH and episode["image_height"] == HEIGHT
    depth_format = DEPTH_OF[storage, image_format]
    assert episode["depth_format"] == depth_format
    assert episode["depth_topic"] == {"png": topics.COMPRESSED_DEPTH_TOPIC, "raw": topics.DEPTH_TOPIC}.get(
        depth_format
    )


def test_open_bag_reports_topics_counts_and_custom_data(episodes) -> None:
    (walk_path, _), walk, _ = episodes["sqlite3", "jpeg"]
    with open_bag(walk_path) as bag:
        assert bag.message_count == 6 * len(walk)
        assert bag.topic_counts[topics.COMPRESSED_IMAGE_TOPIC] == len(walk)
        assert bag.topics[topics.AGENT_STEP_TOPIC] == "csr_msgs/msg/AgentStep"
        assert bag.unknown_types == ()
        assert json.loads(bag.custom_data[topics.CUSTOM_DATA_KEY])["episode_id"] == "ep-7"
        step = decode(next(m for m in bag.messages([topics.AGENT_STEP_TOPIC])))
        assert step.step_index == 0


def test_metadata_falls_back_to_custom_data(episodes, tmp_path) -> None:
    import shutil

    (walk_path, _), _, _ = episodes["mcap", "raw"]
    copy = tmp_path / "walk"
    shutil.copytree(walk_path, copy)
    (copy / topics.EPISODE_FILE).unlink()
    assert read_episode_metadata(copy)["episode"] == JSON_METADATA


def test_same_input_gives_the_same_mcap_bytes(tmp_path) -> None:
    observations = make_observations(5, 3, smooth=True)
    paths = [
        write_episode_bags(tmp_path / name, "ep", observations, observations, METADATA)[0] for name in "ab"
    ]
    a, b = (p / "walkthrough.mcap" for p in paths)
    assert a.read_bytes() == b.read_bytes()
    assert (paths[0] / "metadata.yaml").read_text() == (paths[1] / "metadata.yaml").read_text()


# -- bad input --------


def test_missing_bag_path(tmp_path) -> None:
    missing = tmp_path / "nope"
    with pytest.raises(FileNotFoundError, match="nope"):
        open_bag(missing)
    with pytest.raises(FileNotFoundError, match="nope"):
        read_episode(missing)
    with pytest.raises(FileNotFoundError, match="nope"):
        list(iter_messages(missing))


def test_directory_that_is_not_a_bag(tmp_path) -> None:
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(BagError, match="no metadata.yaml"):
        open_bag(tmp_path)
    (tmp_path / "metadata.yaml").write_text("rosbag2_bagfile_information: [unclosed")
    with pytest.raises(BagError, match="not a readable bag"):
        read_episode(tmp_path)
    with pytest.raises(BagError):
        open_bag(tmp_path / "notes.txt")


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_truncated_storage_file(tmp_path, storage) -> None:
    observations = make_observations(6, 5, smooth=False)
    walk, _ = write_episode_bags(tmp_path, "ep", observations, observations, {}, storage, "raw")
    (data_file,) = [p for p in walk.iterdir() if p.suffix in (".mcap", ".db3")]
    content = data_file.read_bytes()
    data_file.write_bytes(content[: len(content) // 2])
    with pytest.raises(BagError, match=str(walk)):
        read_episode(walk)
    with pytest.raises(BagError):
        list(iter_messages(walk))


def test_missing_storage_file(tmp_path) -> None:
    observations = make_observations(6, 2, smooth=False)
    walk, _ = write_episode_bags(tmp_path, "ep", observations, observations, {})
    (walk / "walkthrough.mcap").unlink()
    with pytest.raises(BagError, match="missing"):
        open_bag(walk)


def test_fewer_messages_than_metadata_promises(tmp_path) -> None:
    observations = make_observations(6, 3, smooth=False)
    walk, _ = write_episode_bags(tmp_path, "ep", observations, observations, {}, "sqlite3")
    meta_path = walk / "metadata.yaml"
    meta = yaml.safe_load(meta_path.read_text())
    meta["rosbag2_bagfile_information"]["topics_with_message_count"][0]["message_count"] += 2
    meta_path.write_text(yaml.safe_dump(meta))
    with pytest.raises(BagError, match="truncated"):
        list(iter_messages(walk))


def test_unknown_message_types_are_reported(tmp_path) -> None:
    path = tmp_path / "foreign"
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connection = writer.add_connection(
            "/foo", "foo_msgs/msg/Bar", msgdef="int32 x", rihs01="RIHS01_" + "0" * 64
        )
        writer.write(connection, 1, b"\x00\x01\x00\x00\x07\x00\x00\x00")
    with open_bag(path) as bag:
        assert bag.unknown_types == ("foo_msgs/msg/Bar",)
        (message,) = list(bag.messages())
        with pytest.raises(BagError, match="foo_msgs/msg/Bar"):
            decode(message)
    with pytest.raises(BagError, match="no /camera/image_raw"):
        read_episode(path)


def _write_old_agent_step_bag(path) -> None:
    store = csr_typestore()
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        image = writer.add_connection(topics.IMAGE_TOPIC, "sensor_msgs/msg/Image", typestore=store)
        step = writer.add_connection(
            topics.AGENT_STEP_TOPIC,
            "csr_msgs/msg/AgentStep",
            msgdef="uint32 step_index",
            rihs01="RIHS01_" + "ab" * 32,
        )
        writer.write(image, 1, b"\x00\x01\x00\x00")  # never decoded: the definitions are checked first
        writer.write(step, 1, b"\x00\x01\x00\x00\x07\x00\x00\x00")


def test_a_bag_with_an_older_agent_step_definition_is_refused_by_name(tmp_path) -> None:
    # An AgentStep recorded before AgentPose.crouching: its bytes would decode into the wrong fields.
    path = tmp_path / "old"
    _write_old_agent_step_bag(path)
    with pytest.raises(BagError, match="recorded with another definition of csr_msgs/msg/AgentStep"):
        read_episode(path)
    with pytest.raises(BagError, match="recorded with another definition of csr_msgs/msg/AgentStep"):
        check_bag_definitions(path)


def test_csr_demo_refuses_an_episode_of_older_bags_before_starting_the_nodes(tmp_path, capsys) -> None:
    # Before, bag_player skipped the old /agent/step and the node graph waited for frames that never came.
    _write_old_agent_step_bag(tmp_path / "episode" / "walkthrough")
    shutil.copytree(tmp_path / "episode" / "walkthrough", tmp_path / "episode" / "unshuffle")
    code = demo.main(["--episode", str(tmp_path / "episode"), "--out", str(tmp_path / "out")])
    assert code == 2
    assert "another definition of csr_msgs/msg/AgentStep" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()  # refused before anything was started or written


def test_existing_output_directory(tmp_path) -> None:
    observations = make_observations(8, 2, smooth=True)
    write_episode_bags(tmp_path, "ep", observations, observations, {})
    with pytest.raises(FileExistsError, match="already exists"):
        write_episode_bags(tmp_path, "ep", observations, observations, {})
    with pytest.raises(FileExistsError, match="already exists"):
        EpisodeBagWriter(tmp_path / "ep" / "walkthrough", "ep", "walkthrough").open()
    walk, _ = write_episode_bags(tmp_path, "ep", observations[:1], observations[:1], {"v": 2}, overwrite=True)
    assert read_episode(walk).metadata["episode"] == {"v": 2} and len(read_episode(walk)) == 1
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("precious")
    with pytest.raises(FileExistsError, match="not part of a bag"):
        EpisodeBagWriter(foreign, "ep", 0, overwrite=True).open()
    assert (foreign / "thesis.tex").exists()


def test_writer_rejects_bad_parameters_and_input(tmp_path) -> None:
    obs = make_observations(9, 2, smooth=True)
    with pytest.raises(ValueError, match="storage"):
        EpisodeBagWriter(tmp_path / "a", "ep", 0, storage="rosbag1")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="image_format"):
        EpisodeBagWriter(tmp_path / "a", "ep", 0, image_format="png")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="phase"):
        EpisodeBagWriter(tmp_path / "a", "ep", "shuffle")
    with pytest.raises(ValueError, match="jpeg_quality"):
        EpisodeBagWriter(tmp_path / "a", "ep", 0, jpeg_quality=0)
    with pytest.raises(TypeError, match="JSON"):
        EpisodeBagWriter(tmp_path / "a", "ep", 0, metadata={"x": object()})
    with pytest.raises(ValueError, match="both phases"):
        write_episode_bags(tmp_path, "ep", obs, [], {})
    with pytest.raises(ValueError, match="uint8"):
        with EpisodeBagWriter(tmp_path / "b", "ep", 0) as writer:
            bad = Observation(**{**obs[0].__dict__, "rgb": obs[0].rgb.astype(np.float32)})
            writer.write(bad)
    assert not (tmp_path / "b").exists(), "a failed recording leaves no partial bag"
    with pytest.raises(ValueError, match="increase"):
        with EpisodeBagWriter(tmp_path / "c", "ep", 0) as writer:
            writer.write(obs[1])
            writer.write(obs[0])
    with pytest.raises(RuntimeError, match="end_of_phase"):
        with EpisodeBagWriter(tmp_path / "d", "ep", 0) as writer:
            writer.write(obs[0], end_of_phase=True)
            writer.write(obs[1])
    with pytest.raises(ValueError, match="instance ids"):
        with EpisodeBagWriter(tmp_path / "e", "ep", 0) as writer:
            writer.write(Observation(**{**obs[0].__dict__, "instance_ids": np.zeros(7, np.int64)}))
