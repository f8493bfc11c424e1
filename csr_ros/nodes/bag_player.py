"""bag_player: replay rosbag2 bags (mcap or sqlite3, read with rosbags) on their recorded topics.

The recorded CDR bytes are published unchanged, at the recorded rate times `rate`, bag after bag. Topics
whose type this process cannot import are skipped with one warning each. The process exits 0 at the end of
the last bag (never, with `loop`), and 2 with a clear message for a missing or corrupt bag.
"""

from __future__ import annotations

import importlib
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import rclpy
from rclpy.node import Node
from rosgraph_msgs.msg import Clock

from csr_ros.bag.reader import Bag, open_bag
from csr_ros.nodes.common import RELIABLE_QOS, declare, run_node, spin_for, wait_for_subscriptions


def message_class(msgtype: str) -> type | None:
    """The generated Python class of 'pkg/msg/Name', or None when this process cannot import it."""
    parts = msgtype.split("/")
    if len(parts) != 3:
        return None
    try:
        return getattr(importlib.import_module(f"{parts[0]}.{parts[1]}"), parts[2])
    except (ImportError, AttributeError):
        return None


class BagPlayer(Node):
    """Publishes the recorded messages of `bags`; `play()` runs until the end (or Ctrl-C)."""

    def __init__(self) -> None:
        super().__init__("bag_player")
        self.bags = [
            Path(p)
            for p in declare(self, "bags", [], "bag directories (or .mcap/.db3 files) played in order", str)
        ]
        self.rate = float(declare(self, "rate", 1.0, "playback speed multiplier (2.0 = twice as fast)"))
        self.loop = bool(declare(self, "loop", False, "start again from the first bag after the last one"))
        self.start_offset_s = float(
            declare(self, "start_offset_s", 0.0, "skip this many seconds of each bag")
        )
        self.topics = declare(self, "topics", [], "only these topics (empty: all recorded topics)", str)
        self.wait_for_subscribers = int(
            declare(self, "wait_for_subscribers", 0, "before playing, wait until this many subscribers "
                    "are matched on the busiest topic (the image topic for csr bags)")
        )  # fmt: skip
        wait_for = declare(self, "wait_for", [], "before playing, wait for subscribers: TOPIC=COUNT items "
                           "(e.g. /agent/step=3)", str)  # fmt: skip
        self.wait_for: dict[str, int] = {}
        for item in wait_for:
            topic, sep, count = item.rpartition("=")
            if not sep or not topic or not count.isdigit():
                raise ValueError(f"wait_for items are TOPIC=COUNT, got {item!r}")
            self.wait_for[topic] = int(count)
        settle = "once the subscribers are there, wait this long before the first message (discovery settles)"
        self.settle_s = float(declare(self, "settle_s", 2.0, settle))
        self.wait_timeout_s = float(declare(self, "wait_timeout_s", 60.0, "give up waiting after this long"))
        self.publish_clock = bool(declare(self, "publish_clock", False, "publish bag time on /clock"))
        self.progress_period_s = float(declare(self, "progress_period_s", 5.0, "log progress this often"))
        if not self.bags:
            raise ValueError(
                "bag_player: set the 'bags' parameter (e.g. -p bags:=[bags/room200000/walkthrough])"
            )
        if not self.rate > 0:
            raise ValueError(f"rate must be > 0, got {self.rate}")
        if self.start_offset_s < 0:
            raise ValueError(f"start_offset_s must be >= 0, got {self.start_offset_s}")
        # Open every bag now, so a missing or corrupt one fails before anything is published.
        for path in self.bags:
            with open_bag(path) as bag:
                self.get_logger().info(
                    f"bag {path}: {bag.message_count} messages on {len(bag.topics)} topics, "
                    f"{bag.duration_ns / 1e9:.1f} s"
                )
        self._topic_publishers: dict[str, Any] = {}
        self._skipped: set[str] = set()
        self._clock = self.create_publisher(Clock, "/clock", 10) if self.publish_clock else None
        self.published = 0

    def _publisher_for(self, topic: str, msgtype: str) -> Any:
        if topic in self._topic_publishers:
            return self._topic_publishers[topic]
        cls = message_class(msgtype)
        if cls is None:
            if topic not in self._skipped:
                self._skipped.add(topic)
                self.get_logger().warning(f"skipping {topic}: message type {msgtype} is not available here")
            return None
        # Topic names are recorded absolute; publishing them relative keeps them namespaceable.
        self._topic_publishers[topic] = self.create_publisher(cls, topic.lstrip("/"), RELIABLE_QOS)
        return self._topic_publishers[topic]

    def _wait_for_subscribers(self, bag: Bag) -> None:
        targets = {t: n for t, n in self.wait_for.items() if t in bag.topics and n > 0}
        if self.wait_for_subscribers > 0:
            images = [t for t, m in bag.topics.items() if m.startswith("sensor_msgs/msg/") and "Image" in m]
            busiest = images[0] if images else max(bag.topic_counts, key=lambda t: (bag.topic_counts[t], t))
            targets[busiest] = max(targets.get(busiest, 0), self.wait_for_subscribers)
        pubs = {t: self._publisher_for(t, bag.topics[t]) for t in targets}
        targets = {t: n for t, n in targets.items() if pubs[t] is not None}
        if not targets:
            return
        self.get_logger().info(
            "waiting for subscribers: " + ", ".join(f"{t} {n}" for t, n in targets.items())
        )
        wait_for_subscriptions(
            self, [(t, pubs[t], n) for t, n in targets.items()], self.wait_timeout_s, self.settle_s
        )

    def play_bag(self, path: Path) -> None:
        with open_bag(path) as bag:
            wanted = [t for t in bag.topics if not self.topics or t in self.topics]
            for topic in wanted:
                self._publisher_for(topic, bag.topics[topic])
            if self.wait_for_subscribers > 0 or self.wait_for:
                self._wait_for_subscribers(bag)
            first = bag.start_time_ns + int(self.start_offset_s * 1e9)
            total = sum(bag.topic_counts[t] for t in wanted)
            wall0 = time.monotonic()
            last_log = wall0
            done = 0
            self.get_logger().info(f"playing {path} at {self.rate:g}x ({total} messages)")
            for message in bag.messages(wanted):
                if message.timestamp_ns < first:
                    continue
                due = wall0 + (message.timestamp_ns - first) / 1e9 / self.rate
                while (delay := due - time.monotonic()) > 0:
                    rclpy.spin_once(self, timeout_sec=min(delay, 0.05))
                pub = self._topic_publishers.get(message.topic)
                if pub is not None:
                    pub.publish(message.rawdata)
                    self.published += 1
                if self._clock is not None:
                    t = message.timestamp_ns
                    self._clock.publish(
                        Clock(clock={"sec": t // 1_000_000_000, "nanosec": t % 1_000_000_000})
                    )
                done += 1
                now = time.monotonic()
                if now - last_log >= self.progress_period_s:
                    last_log = now
                    bag_t = (message.timestamp_ns - bag.start_time_ns) / 1e9
                    self.get_logger().info(
                        f"{path.name}: {done}/{total} messages, "
                        f"{bag_t:.1f}/{bag.duration_ns / 1e9:.1f} s of bag"
                    )
            self.get_logger().info(f"finished {path}: {done} messages in {time.monotonic() - wall0:.1f} s")

    def play(self) -> None:
        while True:
            for path in self.bags:
                self.play_bag(path)
            if not self.loop:
                return


def play_to_the_end(node: BagPlayer) -> None:
    node.play()
    spin_for(node, 1.0)  # let reliable subscribers drain the last messages before the publishers go away


def main(args: Sequence[str] | None = None) -> int:
    return run_node(BagPlayer, args, run=play_to_the_end)


if __name__ == "__main__":
    sys.exit(main())
