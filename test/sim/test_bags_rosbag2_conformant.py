"""Bags that rosbag2 (Jazzy) takes for its own, as a reader independent of the project sees them: the mcap and
mcap-ros2-support packages, PyYAML and rosidl's type hashes (its installed .json type descriptions); nothing
from csr_ros.bag. Checked: the shipped bags, a new EpisodeBagWriter bag, a new `csr_echo --record` recording.
Every mcap channel has a schema and a topic_type_hash equal to its type's real RIHS01 hash, every message
decodes, the per-topic counts are metadata.yaml's, and metadata.yaml is what `ros2 bag record` writes:
version 9, ros_distro jazzy, custom_data a map, offered_qos_profiles in the version 9 form (non-empty; for a
recording, what the publishers offered)."""

from __future__ import annotations

import sys
from collections import Counter
from pathlib import Path
from typing import Any

import pytest
import yaml

from test.ros_helpers import REPO_ROOT, processes, ros_peer
from test.sim.test_bag_depth import observations
from test.sim.test_bag_roundtrip import rosidl_hash

mcap_reader = pytest.importorskip("mcap.reader")
mcap_ros2_decoder = pytest.importorskip("mcap_ros2.decoder")

SHIPPED = sorted(p.parent for p in (REPO_ROOT / "bags").glob("room*/*/metadata.yaml"))
QOS_KEYS = {
    "history", "depth", "reliability", "durability", "deadline", "lifespan", "liveliness",
    "liveliness_lease_duration", "avoid_ros_namespace_conventions",
}  # fmt: skip


def real_type_hash(msgtype: str) -> str:
    hash_string = rosidl_hash(msgtype)
    assert hash_string is not None, f"no rosidl type description installed for {msgtype}"
    return hash_string


def check_bag(path: Path) -> dict[str, Any]:
    """Assert that the bag directory is a rosbag2 Jazzy mcap bag; returns its bagfile information."""
    info = yaml.safe_load((path / "metadata.yaml").read_text(encoding="utf-8"))["rosbag2_bagfile_information"]
    assert info["version"] == 9 and info["storage_identifier"] == "mcap"
    assert info["ros_distro"] == "jazzy"
    assert isinstance(info["custom_data"], dict)
    topics = {t["topic_metadata"]["name"]: t for t in info["topics_with_message_count"]}
    for name, topic in topics.items():
        meta = topic["topic_metadata"]
        assert meta["serialization_format"] == "cdr"
        assert meta["type_description_hash"] == real_type_hash(meta["type"]), name
        profiles = meta["offered_qos_profiles"]
        assert isinstance(profiles, list) and profiles, f"{path}: {name} has no offered_qos_profiles"
        assert all(set(q) == QOS_KEYS for q in profiles), name

    counts: Counter[str] = Counter()
    (mcap_file,) = (path / name for name in info["relative_file_paths"])
    with open(mcap_file, "rb") as stream:
        reader = mcap_reader.make_reader(stream, decoder_factories=[mcap_ros2_decoder.DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and reader.get_header().profile == "ros2"
        channels = {c.topic: c for c in summary.channels.values()}
        assert set(channels) == set(topics)
        for topic, channel in channels.items():
            schema = summary.schemas.get(channel.schema_id)
            assert schema is not None and schema.encoding == "ros2msg" and schema.data, topic
            meta = topics[topic]["topic_metadata"]
            assert schema.name == meta["type"] and channel.message_encoding == "cdr"
            assert channel.metadata["topic_type_hash"] == real_type_hash(schema.name), topic
            assert yaml.safe_load(channel.metadata["offered_qos_profiles"]) == meta["offered_qos_profiles"]
        # The copy of the bagfile information embedded in the mcap file says the same.
        (embedded,) = [yaml.safe_load(m.metadata["serialized_metadata"]) for m in reader.iter_metadata()]
        assert embedded["ros_distro"] == "jazzy" and embedded["custom_data"] == info["custom_data"]
        for _, channel, _, msg in reader.iter_decoded_messages(log_time_order=False):
            assert msg is not None
            counts[channel.topic] += 1
    assert dict(counts) == {t: v["message_count"] for t, v in topics.items() if v["message_count"]}
    assert sum(counts.values()) == info["message_count"]
    return info


def test_the_shipped_bags_are_found() -> None:
    assert len(SHIPPED) == 4, SHIPPED


@pytest.mark.parametrize("bag", SHIPPED, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_shipped_bag(bag: Path) -> None:
    info = check_bag(bag)
    assert set(info["custom_data"]) == {"csr_episode"}


def test_a_new_episode_bag(tmp_path: Path) -> None:
    from csr_ros.bag.episode_bag import write_episode_bags

    obs = observations(3)
    for form in ("png", "none"):
        walk, unshuffle = write_episode_bags(
            tmp_path / form, "ep", obs, obs, {"seed": 1}, depth_format=form, camera_pose=form != "none"
        )
        for bag in (walk, unshuffle):
            info = check_bag(bag)
            assert info["message_count"] == 3 * (6 if form == "png" else 4)


@pytest.mark.ros
def test_a_csr_echo_recording(ros_env: dict[str, str], tmp_path: Path) -> None:
    from csr_msgs.msg import AgentStep
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CompressedImage

    step_topic, image_topic, silent_topic = "/conformance/step", "/conformance/image", "/conformance/silent"
    rec = tmp_path / "rec"
    latched = QoSProfile(
        depth=5, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
    )
    sensor = QoSProfile(depth=3, reliability=ReliabilityPolicy.BEST_EFFORT)
    command = [
        sys.executable, "-m", "csr_ros.tools.echo", step_topic, image_topic,
        f"{silent_topic}:csr_msgs/msg/AgentStep", "--record", str(rec), "--count", "3",
        "--until-topic", step_topic, "--quiet", "--timeout", "90",
    ]  # fmt: skip
    with processes(ros_env, tmp_path) as start, ros_peer(ros_env) as peer:
        steps = peer.create_publisher(AgentStep, step_topic, latched)
        images = peer.create_publisher(CompressedImage, image_topic, sensor)
        echo = start("echo", command)
        assert peer.wait_connected(steps, images, timeout=60), echo.log()
        for i in range(3):
            images.publish(CompressedImage(format="jpeg", data=bytes(range(i + 1))))
            steps.publish(AgentStep(episode_id="conformance", step_index=i))
            peer.spin_until(lambda: False, 0.1)
        assert echo.wait(90) == 0, echo.log()
    info = check_bag(rec)
    assert info["custom_data"] == {}
    topics = {t["topic_metadata"]["name"]: t for t in info["topics_with_message_count"]}
    assert topics[step_topic]["message_count"] == 3 and topics[silent_topic]["message_count"] == 0
    (step_offer,) = topics[step_topic]["topic_metadata"]["offered_qos_profiles"]
    (image_offer,) = topics[image_topic]["topic_metadata"]["offered_qos_profiles"]
    # What the publishers offered, as the graph reports them (as `ros2 bag record` stores them).
    assert (step_offer["reliability"], step_offer["durability"]) == ("reliable", "transient_local")
    assert (image_offer["reliability"], image_offer["durability"]) == ("best_effort", "volatile")
    # No publisher ever: the subscription's own profile.
    (silent_offer,) = topics[silent_topic]["topic_metadata"]["offered_qos_profiles"]
    assert silent_offer["reliability"] == "reliable"
