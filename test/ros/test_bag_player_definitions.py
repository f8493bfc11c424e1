"""bag_player and a bag recorded with another definition of a type: that topic is skipped (its bytes would
not decode as the installed type), said once, and the other topics play."""

from __future__ import annotations

from pathlib import Path

import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from csr_ros.nodes.bag_player import installed_type_hash
from test.ros_helpers import RELIABLE, node_command, processes, ros_peer

pytestmark = pytest.mark.ros
STRING = "std_msgs/msg/String"


def write_bag(path: Path, stale_topic: str, good_topic: str, count: int = 3) -> None:
    store = get_typestore(Stores.ROS2_JAZZY)
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        good = writer.add_connection(good_topic, STRING, typestore=store)
        # The same type name with an older definition (another field): another RIHS01 hash.
        stale = writer.add_connection(stale_topic, STRING, msgdef="int32 data", rihs01="RIHS01_" + "ab" * 32)
        for k in range(count):
            t = (k + 1) * 100_000_000
            writer.write(good, t, store.serialize_cdr(store.types[STRING](data=f"m{k}"), STRING))
            writer.write(stale, t + 1, bytes([0, 1, 0, 0, k, 0, 0, 0]))


def test_the_installed_hash_is_rosidls() -> None:
    assert installed_type_hash(STRING).startswith("RIHS01_")
    assert installed_type_hash("csr_msgs/msg/AgentStep").startswith("RIHS01_")
    assert installed_type_hash("no_such_pkg/msg/X") is None and installed_type_hash("not a type") is None


def test_a_topic_recorded_with_another_definition_is_skipped(ros_env: dict[str, str], tmp_path: Path) -> None:
    from std_msgs.msg import String

    bag = tmp_path / "stale"
    write_bag(bag, "/stale", "/good")
    with processes(ros_env, tmp_path) as start, ros_peer(ros_env) as peer:
        got: dict[str, list[str]] = {"good": [], "stale": []}
        peer.create_subscription(String, "good", lambda m: got["good"].append(m.data), RELIABLE)
        peer.create_subscription(String, "stale", lambda m: got["stale"].append(m.data), RELIABLE)
        player = start("bag_player", node_command("bag_player", f"bags:=[{bag}]", "wait_for:=[/good=1]"))
        assert peer.spin_until(lambda: len(got["good"]) == 3, timeout=60), player.log()
        player.wait_for_log(r"finished", timeout=60)
        peer.spin_until(lambda: bool(got["stale"]), timeout=1.0)  # nothing more comes
        assert got == {"good": ["m0", "m1", "m2"], "stale": []}
        skipped = [line for line in player.log().splitlines() if "skipping" in line]
        assert len(skipped) == 1, skipped
        assert "skipping /stale: it was recorded with another definition of std_msgs/msg/String" in skipped[0]


def test_choosing_steps_from_an_agent_step_of_another_definition_is_a_clear_error(
    ros_env: dict[str, str], tmp_path: Path
) -> None:
    # Choosing steps reads /agent/step; bytes of an older AgentStep would decode into the wrong fields.
    bag = tmp_path / "old_steps"
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        step = writer.add_connection(
            "/agent/step", "csr_msgs/msg/AgentStep", msgdef="uint32 step_index", rihs01="RIHS01_" + "cd" * 32
        )
        writer.write(step, 100_000_000, bytes([0, 1, 0, 0, 7, 0, 0, 0]))
    with processes(ros_env, tmp_path) as start:
        player = start("bag_player", node_command("bag_player", f"bags:=[{bag}]", "steps:=[0]"))
        assert player.wait(timeout=60) == 2, player.log()
        assert "cannot choose steps, /agent/step was recorded with another definition" in player.log()
