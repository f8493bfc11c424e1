"""A Ctrl-C that lands while rclpy converts a taken message to Python (the message classes' __init__ run then)
surfaces as pybind11's RuntimeError 'Unable to convert call argument' instead of KeyboardInterrupt: a
fresh-clone CI run saw bag_player die with it on its SIGINT. A node (and csr_echo) flooded with large
messages must still stop cleanly (exit 0, no traceback), every time. Before run_node knew this, bag_player's
first round failed here (csr_echo, which deserializes raw messages itself, passed before its fix too)."""

from __future__ import annotations

import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

from test.ros_helpers import RELIABLE, REPO_ROOT, node_command, processes, ros_peer

ROUNDS = 6
BAG = REPO_ROOT / "bags" / "room200000" / "walkthrough"
IMAGES = "/camera/image_raw/compressed"


def _large_update() -> Any:
    """A GraphUpdate whose conversion to Python runs 800 nested message constructors."""
    from csr_msgs.msg import GraphUpdate, SceneNode

    nodes = [SceneNode(id=i, feature=[0.1] * 8) for i in range(400)]
    return GraphUpdate(added_nodes=nodes, updated_nodes=nodes)


def _flooding(publisher: Any, msg: Any, stop: threading.Event) -> None:
    while not stop.is_set():
        publisher.publish(msg)


def _stops_cleanly_while_flooded(
    ros_env: dict[str, str], tmp_path: Path, command: list[str], up: str | None
) -> None:
    """ROUNDS times: start `command`, wait for its log line `up` (None: for its subscription), flood
    csr/graph_updates, SIGINT."""
    from csr_msgs.msg import GraphUpdate

    with ros_peer(ros_env) as peer:
        pace = peer.create_publisher(GraphUpdate, "csr/graph_updates", RELIABLE)
        for round_ in range(ROUNDS):
            log_dir = tmp_path / str(round_)
            log_dir.mkdir()
            with processes(ros_env, log_dir) as start:
                proc = start("flooded", command)
                if up is None:
                    assert peer.spin_until(lambda: pace.get_subscription_count() > 0, timeout=60), proc.log()
                else:
                    proc.wait_for_log(up, timeout=60)
                stop = threading.Event()
                flood = threading.Thread(target=_flooding, args=(pace, _large_update(), stop))
                flood.start()
                time.sleep(0.5 + 0.1 * round_)
                try:
                    code = proc.stop(signal.SIGINT)  # while the updates still pour in
                finally:
                    stop.set()
                    flood.join()
                assert code == 0 and "Traceback" not in proc.log(), proc.log()


def test_a_flooded_bag_player_stops_cleanly_on_sigint(ros_env: dict[str, str], tmp_path: Path) -> None:
    params = [f"bags:=[{BAG}]", f"topics:=[{IMAGES}]", "settle_s:=0.0", "pace_topic:=csr/graph_updates",
              "max_in_flight:=2", "pace_timeout_s:=120.0"]  # fmt: skip
    _stops_cleanly_while_flooded(ros_env, tmp_path, node_command("bag_player", *params), "pacing: at most")


def test_a_flooded_csr_echo_stops_cleanly_on_sigint(ros_env: dict[str, str], tmp_path: Path) -> None:
    command = [sys.executable, "-m", "csr_ros.tools.echo", "/csr/graph_updates", "--quiet"]
    _stops_cleanly_while_flooded(ros_env, tmp_path, command, None)
