"""Helpers for the multi-process node tests: start real node processes, read their logs, and talk to them from
an rclpy node in the test process (its own context, on the test's isolated domain)."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import time
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from rclpy.qos import QoSProfile, ReliabilityPolicy

from csr_ros.processes import node_command as processes_node_command

REPO_ROOT = Path(__file__).resolve().parent.parent
PARAMS = REPO_ROOT / "config" / "csr.yaml"


# What the test peers use: reliable, volatile, deep enough that nothing is dropped.
RELIABLE = QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE)


class NodeProcess:
    """One node (or tool) process with its output in a log file."""

    def __init__(self, name: str, command: list[str], env: dict[str, str], log_dir: Path) -> None:
        self.name = name
        self.log_path = log_dir / f"{name}.log"
        self._log = open(self.log_path, "w")  # noqa: SIM115 - closed in stop()
        # Only run_node's processes print stacks on SIGUSR1; to any other it is fatal.
        self._dumps_stacks = any(part.startswith("csr_ros.nodes.") for part in command)
        self.proc = subprocess.Popen(
            command, stdout=self._log, stderr=subprocess.STDOUT, env=env, cwd=REPO_ROOT
        )

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def _stacks(self, wait: float = 2.0) -> str:
        """The thread stacks a csr_ros node prints on SIGUSR1 (run_node), from its log."""
        if not self._dumps_stacks:
            return "(not a csr_ros node: no stack dump)"
        before = len(self.log())
        self.proc.send_signal(signal.SIGUSR1)
        time.sleep(wait)
        return self.log()[before:][-6000:] or "(no stack dump)"

    def wait_for_log(self, pattern: str, timeout: float = 60.0) -> re.Match:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            match = re.search(pattern, self.log())
            if match:
                return match
            if self.proc.poll() is not None:
                raise AssertionError(
                    f"{self.name} exited ({self.proc.returncode}) before logging {pattern!r}:\n{self.log()}"
                )
            time.sleep(0.1)
        raise AssertionError(f"{self.name} did not log {pattern!r} in {timeout} s:\n{self.log()}")

    def wait(self, timeout: float = 60.0) -> int:
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"{self.name} still running after {timeout} s:\n{self.log()}") from None

    def stop(self, sig: int = signal.SIGINT, timeout: float = 15.0) -> int:
        """Send `sig`, wait `timeout` s; a node still up then gets it once more (said as a pytest warning
        with the node's thread stacks, from its SIGUSR1 dump: loaded fresh-clone runs twice saw the annotator
        not exit in time) and another `timeout`, then SIGKILL (exit -9)."""
        if self.proc.poll() is None:
            for attempt in range(2):
                self.proc.send_signal(sig)
                try:
                    self.proc.wait(timeout=timeout)
                    break
                except subprocess.TimeoutExpired:
                    if attempt == 0:
                        warnings.warn(
                            f"{self.name}: no exit {timeout:g} s after signal {sig}; sent again. Where it "
                            f"was:\n{self._stacks()}",
                            stacklevel=2,
                        )
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()
        self._log.close()
        return self.proc.returncode


def node_command(node: str, *params: str, params_file: Path | None = PARAMS) -> list[str]:
    """csr_launch's command line of one node, with the shipped parameter file by default."""
    return processes_node_command(node, params_file, params)


@contextmanager
def processes(env: dict[str, str], log_dir: Path) -> Iterator[Callable[..., NodeProcess]]:
    """Start processes with `start(name, command)`; every one still running is stopped at the end."""
    started: list[NodeProcess] = []

    def start(name: str, command: list[str]) -> NodeProcess:
        p = NodeProcess(name, command, env, log_dir)
        started.append(p)
        return p

    try:
        yield start
    finally:
        for p in reversed(started):
            p.stop()


@contextmanager
def ros_peer(env: dict[str, str], name: str = "ros_peer") -> Iterator[Any]:
    """An rclpy node in this process on the test's domain (own context, so nothing leaks between tests)."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor

    saved = {k: os.environ.get(k) for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID")}
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = env["ROS_AUTOMATIC_DISCOVERY_RANGE"]
    os.environ["ROS_DOMAIN_ID"] = env["ROS_DOMAIN_ID"]
    context = Context()
    rclpy.init(context=context, domain_id=int(env["ROS_DOMAIN_ID"]))
    node = rclpy.create_node(name, context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)

    def spin_until(predicate: Callable[[], bool], timeout: float = 30.0) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return True
            executor.spin_once(timeout_sec=0.05)
        return predicate()

    def wait_connected(*endpoints: Any, timeout: float = 30.0, settle: float = 1.0) -> bool:
        """Spin until every publisher has a subscriber and every subscription a publisher, then `settle` s
        more: a match seen on this side may not be complete on the node's side yet, and a volatile reader
        that matches late never gets what was published before (the product waits the same way:
        nodes.common.wait_for_subscriptions)."""

        def peers(e: Any) -> int:  # a publisher counts subscribers, a subscription publishers
            count = getattr(e, "get_subscription_count", None) or e.get_publisher_count
            return count()

        def matched() -> bool:
            return all(peers(e) > 0 for e in endpoints)

        if not spin_until(matched, timeout):
            return False
        spin_until(lambda: False, settle)
        return True

    def publish_until(
        publisher: Any, msg: Any, done: Callable[[], bool], tries: int = 5, timeout: float = 20.0
    ) -> bool:
        """Publish `msg` until `done()`, again after each `timeout` s without it, at most `tries` times. For
        a node's best-effort subscription (camera images): it drops a sample when its process is too busy
        to read the socket, which a loaded CI machine makes likely for a burst of 150 kB images."""
        for _ in range(tries):
            publisher.publish(msg)
            if spin_until(done, timeout):
                return True
        return False

    node.spin_until = spin_until
    node.wait_connected = wait_connected
    node.publish_until = publish_until
    try:
        yield node
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
