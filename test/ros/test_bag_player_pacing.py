"""bag_player's pacing through ROS: a real player process against a consumer in the test process that
answers (or stops answering) on the pace topic."""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

from csr_ros.bag.reader import open_bag
from csr_ros.nodes.conversions import stamp_to_ns
from test.ros_helpers import RELIABLE, REPO_ROOT, node_command, processes, ros_peer

BAG = REPO_ROOT / "bags" / "room200000" / "walkthrough"
IMAGES = "/camera/image_raw/compressed"
OFFSET_S, DURATION_S = 25.0, 3.0  # 3 s of the bag: 15 frames


def _images_played() -> int:
    with open_bag(BAG) as bag:
        first = bag.start_time_ns + int(OFFSET_S * 1e9)
        end = first + int(DURATION_S * 1e9)
        return sum(1 for m in bag.messages([IMAGES]) if first <= m.timestamp_ns < end)


def test_player_waits_for_answers_then_gives_up_on_a_silent_consumer(
    ros_env: dict[str, str], tmp_path: Path
) -> None:
    from csr_msgs.msg import LocalGraph
    from sensor_msgs.msg import CompressedImage

    answered, timeout_s = 4, 1.5
    expected = _images_played()
    arrivals: list[tuple[float, int]] = []  # (monotonic time, stamp) of every image received
    with processes(ros_env, tmp_path) as start, ros_peer(ros_env) as peer:
        answers = peer.create_publisher(LocalGraph, "csr/local_graph", RELIABLE)

        def on_image(msg: CompressedImage) -> None:
            arrivals.append((time.monotonic(), stamp_to_ns(msg.header.stamp)))
            if len(arrivals) <= answered:  # then the consumer goes silent
                answers.publish(LocalGraph(header=msg.header))

        peer.create_subscription(CompressedImage, "camera/image_raw/compressed", on_image, RELIABLE)
        params = [f"bags:=[{BAG}]", "rate:=20.0", f"start_offset_s:={OFFSET_S}", f"duration_s:={DURATION_S}",
                  "topics:=[" + IMAGES + "]",
                  f"wait_for:=[{IMAGES}=1]", "pace_topic:=csr/local_graph", "max_in_flight:=2",
                  f"pace_timeout_s:={timeout_s}"]  # fmt: skip
        player = start("bag_player", node_command("bag_player", *params))
        assert peer.spin_until(lambda: player.proc.poll() is not None, timeout=180), player.log()
        peer.spin_until(lambda: False, timeout=0.5)
    log = player.log()
    assert player.proc.returncode == 0, log
    assert "pacing: at most 2 frames in flight until /csr/local_graph answers" in log
    assert f"no answer on csr/local_graph for {timeout_s:g} s" in log
    # Nothing is lost: every frame of the played stretch (and none after it) arrived, in order.
    assert len(arrivals) == expected == 15
    assert [s for _, s in arrivals] == sorted(s for _, s in arrivals)
    # The first unanswered frames go out at once (window of 2); the next one only after the timeout.
    stalled = arrivals[answered + 2][0] - arrivals[answered][0]
    assert stalled >= timeout_s - 0.1, stalled


def test_player_exits_2_when_the_pace_topic_has_no_publisher(ros_env: dict[str, str]) -> None:
    params = [f"bags:=[{BAG}]", "pace_topic:=csr/nobody_publishes_this", "wait_timeout_s:=2.0"]
    result = subprocess.run(
        node_command("bag_player", *params), env=ros_env, capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 2, result.stdout + result.stderr
    assert "pace_topic /csr/nobody_publishes_this: no publisher after 2 s" in result.stdout + result.stderr
