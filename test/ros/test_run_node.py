"""nodes.common.run_node: how a node's main() ends (in this process, on the test's isolated domain)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rclpy
from rclpy.node import Node

import csr_ros.nodes.common
from csr_ros.nodes.common import RCLError, lands_in_ros_internals, run_node, sigint_recorder, spin_for


@pytest.fixture(autouse=True)
def isolated_domain(monkeypatch: pytest.MonkeyPatch, worker_domain_id: int) -> None:
    monkeypatch.setenv("ROS_DOMAIN_ID", str(worker_domain_id))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")


def _node() -> Node:
    return Node("run_node_test")


def test_ctrl_c_while_the_executor_builds_its_wait_set_is_a_clean_stop() -> None:
    # rclpy's SIGINT handler shuts the context down; an executor between two waits then fails with
    # RCLError ("the given context is not valid") instead of ExternalShutdownException.
    def interrupted(node: Node) -> None:
        rclpy.shutdown()
        raise RCLError("failed to initialize wait set: the given context is not valid")

    assert run_node(_node, ["test"], run=interrupted) == 0


def test_an_rcl_error_with_a_valid_context_is_not_swallowed() -> None:
    def broken(node: Node) -> None:
        raise RCLError("something else went wrong")

    with pytest.raises(RCLError, match="something else"):
        run_node(_node, ["test"], run=broken)
    assert not rclpy.ok()  # run_node still shut rclpy down


class _InterruptedWhileClosing(Node):
    def __init__(self) -> None:
        super().__init__("run_node_test")

    def close(self) -> None:
        os.kill(os.getpid(), signal.SIGINT)  # lands while the node cleans up, as a launcher's stop can
        time.sleep(0.2)  # Python runs the handler here


def test_ctrl_c_during_the_clean_up_does_not_cut_it_short() -> None:
    before = signal.getsignal(signal.SIGINT)
    assert run_node(_InterruptedWhileClosing, ["test"], run=lambda node: None) == 0
    assert not rclpy.ok()  # the clean-up went on to shut rclpy down
    assert signal.getsignal(signal.SIGINT) is before  # and Ctrl-C works again afterwards


def test_ctrl_c_inside_a_message_conversion_is_a_clean_stop() -> None:
    # pybind11 turns a KeyboardInterrupt raised while rclpy builds a taken message in Python into this.
    def interrupted(node: Node) -> None:
        try:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.2)  # Python runs the handler here
        except KeyboardInterrupt:
            raise RuntimeError("Unable to convert call argument '0' to Python object") from None

    before = signal.getsignal(signal.SIGINT)
    assert run_node(_node, ["test"], run=interrupted) == 0
    assert signal.getsignal(signal.SIGINT) is before


def test_a_runtime_error_without_ctrl_c_is_not_swallowed() -> None:
    def broken(node: Node) -> None:
        raise RuntimeError("Unable to convert call argument '0' to Python object")

    with pytest.raises(RuntimeError, match="Unable to convert"):
        run_node(_node, ["test"], run=broken)


def _frame_in(filename: str) -> Any:
    """A real frame whose code claims to come from `filename` (the handler looks only at the path)."""
    namespace: dict[str, Any] = {"sys": sys}
    exec(compile("frame = sys._getframe()", filename, "exec"), namespace)
    return namespace["frame"]


def test_a_signal_in_rclpy_or_a_message_class_counts_as_ros_internals() -> None:
    rclpy_dir = Path(rclpy.__file__).parent
    assert lands_in_ros_internals(_frame_in(str(rclpy_dir / "task.py")))
    assert lands_in_ros_internals(_frame_in("/opt/ros/lib/python3/site-packages/csr_msgs/msg/_agent_step.py"))
    assert lands_in_ros_internals(_frame_in("/opt/ros/lib/python3/site-packages/std_srvs/srv/_trigger.py"))
    assert not lands_in_ros_internals(_frame_in("<string>"))
    assert not lands_in_ros_internals(_frame_in(csr_ros.nodes.common.__file__))
    assert not lands_in_ros_internals(sys._getframe())  # this test: neither ours nor ROS's, the default
    # Library code belongs to its caller: numpy called from a callback of ours is ours.
    numpy_frame = _frame_in(np.__file__)
    numpy_frame_in_rclpy = _frame_in(str(rclpy_dir / "executors.py"))
    assert not lands_in_ros_internals(numpy_frame)
    assert lands_in_ros_internals(numpy_frame_in_rclpy)


_DEFERRED_CTRL_C = """
import os, signal, sys
from pathlib import Path
import rclpy
from rclpy.node import Node
from csr_ros.nodes.common import run_node, sigint_recorder

inside_rclpy = str(Path(rclpy.__file__).parent / "x.py")
rclpy_code = compile("os.kill(os.getpid(), signal.SIGINT)\\nx = 1", inside_rclpy, "exec")

def interrupted(node):
    rclpy.spin_once(node, timeout_sec=0.01)  # the global executor exists, as in a node's spin loop
    exec(rclpy_code, {"os": os, "signal": signal})
    print("after the signal", sigint_recorder.received, flush=True)  # no KeyboardInterrupt came out of rclpy
    for _ in range(100):
        rclpy.spin_once(node, timeout_sec=0.1)
    print("spun on", flush=True)  # the context was not shut down

sys.exit(run_node(lambda: Node("run_node_test"), ["test"], run=interrupted))
"""


def test_ctrl_c_landing_inside_rclpy_is_deferred_to_the_next_wait(worker_domain_id: int) -> None:
    # A Ctrl-C raised as KeyboardInterrupt inside rclpy's Task.__init__ left a half-built Task whose __del__
    # printed a traceback (fresh-clone CI). Landing in rclpy's code, it raises nothing there; rclpy's handler
    # has shut the context down, and the next spin ends the run cleanly. In a process of its own: rclpy
    # installs its handler at the first rclpy.init of a process only, as a node's main() does.
    env = dict(os.environ, ROS_DOMAIN_ID=str(worker_domain_id), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    done = subprocess.run(
        [sys.executable, "-c", _DEFERRED_CTRL_C], env=env, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert done.stdout.splitlines() == ["after the signal True"], done.stdout + done.stderr
    assert "Traceback" not in done.stderr, done.stderr


def test_a_second_ctrl_c_inside_rclpy_is_not_deferred() -> None:
    # In this process rclpy's handler may be gone (an earlier rclpy.init kept ours in front of it), so this
    # checks only that the second one raises; the subprocess test above checks the deferral.
    rclpy_code = compile(
        "os.kill(os.getpid(), signal.SIGINT)\nos.kill(os.getpid(), signal.SIGINT)\nx = 1",
        str(Path(rclpy.__file__).parent / "x.py"),
        "exec",
    )
    reached: list[str] = []

    def interrupted(node: Node) -> None:
        exec(rclpy_code, {"os": os, "signal": signal})
        reached.append("after the signals")

    assert run_node(_node, ["test"], run=interrupted) == 0
    assert reached == []


def test_a_deferred_ctrl_c_stops_a_nodes_own_loop_even_with_the_context_alive() -> None:
    # Deferred where rclpy's handler had not shut the context down (inside rclpy.init, say): a node's own loop
    # (bag_player's playback, spin_for) stops at its next spin, instead of playing the bag to its end.
    spun: list[float] = []

    def own_loop(node: Node) -> None:
        sigint_recorder.received = True  # what the handler records when it defers
        start = time.monotonic()
        try:
            spin_for(node, 30.0)
        finally:
            spun.append(time.monotonic() - start)

    assert run_node(_node, ["test"], run=own_loop) == 0
    assert spun and spun[0] < 30.0
