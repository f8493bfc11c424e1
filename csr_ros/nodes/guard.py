"""Callbacks that no message can crash: a node wraps its subscription and service callbacks in a
`CallbackGuard`, which turns an exception escaping one (a hostile message the node's own checks did not
foresee) into one log line per cause and a count, instead of the node's exit. A service answers success
false with the cause.

Without it an exception leaves rclpy's spin and ends the process: a ValueError with exit 2 (run_node's
"clear message" path), anything else with a traceback.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from typing import Any

from rclpy.node import Node

from csr_ros.nodes.common import final_log


class CallbackGuard:
    def __init__(self, node: Node) -> None:
        self.node = node
        self.failures: Counter[str] = Counter()

    def fail(self, cause: str, detail: str) -> None:
        """Count a problem; log it the first time only."""
        if self.failures[cause] == 0:
            self.node.get_logger().error(f"{detail} (further '{cause}' problems are only counted)")
        self.failures[cause] += 1

    def _failed(self, what: str, exc: Exception) -> str:
        detail = f"{type(exc).__name__}: {exc}"
        self.fail(f"{what}:{type(exc).__name__}", f"{what} dropped: {detail}")
        return detail

    def topic(self, what: str, callback: Callable[[Any], None]) -> Callable[[Any], None]:
        """`callback` for a subscription: an exception is logged (once per cause) and counted."""

        def guarded(msg: Any) -> None:
            try:
                callback(msg)
            except Exception as exc:  # noqa: BLE001 - the point: one message never stops the node
                self._failed(what, exc)

        return guarded

    def subscribe(self, kind: type, topic: str, callback: Callable[[Any], None], qos: Any) -> Any:
        """node.create_subscription with the callback guarded (its problems named after the topic)."""
        return self.node.create_subscription(kind, topic, self.topic(topic, callback), qos)

    def service(self, what: str, callback: Callable[[Any, Any], Any]) -> Callable[[Any, Any], Any]:
        """`callback` for a service whose response has success and message fields."""

        def guarded(request: Any, response: Any) -> Any:
            try:
                return callback(request, response)
            except Exception as exc:  # noqa: BLE001
                response.success, response.message = False, self._failed(what, exc)
                return response

        return guarded

    def report(self) -> None:
        """The counts, at exit."""
        problems = ", ".join(f"{k} {v}" for k, v in sorted(self.failures.items())) or "none"
        final_log(self.node)(f"messages dropped by an error: {problems}")
