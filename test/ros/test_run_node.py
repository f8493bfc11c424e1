"""nodes.common.run_node: how a node's main() ends (in this process, on the test's isolated domain)."""

from __future__ import annotations

import os
import signal
import time

import pytest
import rclpy
from rclpy.node import Node

from csr_ros.nodes.common import RCLError, run_node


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
