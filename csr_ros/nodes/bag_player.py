"""bag_player: replay rosbag2 bags (mcap or sqlite3, read with rosbags) on their recorded topics.

The recorded CDR bytes are published unchanged, at the recorded rate times `rate`, bag after bag: every
recorded topic (a csr bag's image, depth, camera pose, camera info, agent steps, ground-truth boxes). Topics
whose type this process cannot import are skipped with one warning each. The process exits 0 at the end of
the last bag (never, with `loop`), and 2 with a clear message for a missing or corrupt bag.

With `pace_topic` set (e.g. csr/graph_updates), the replay also waits for the pipeline: at most
`max_in_flight` image frames are out before the pipeline's output for them (same header stamp) comes back, so
a slow CPU processes every frame instead of dropping some. The bag's clock pauses while it waits.

With `from_step` or `steps` it resends only some steps of each bag (the gaps a graph_builder reports in
GetSceneGraph's steps_never_seen / steps_without_features): every message whose header stamp is that of a
chosen /agent/step; the time of the steps left out is cut from the bag's clock.
"""

from __future__ import annotations

import importlib
import json
import os
import sys
import time
from collections.abc import Container, Sequence
from pathlib import Path
from typing import Any

from rclpy.node import Node
from rclpy.serialization import deserialize_message
from rosgraph_msgs.msg import Clock

from csr_ros.bag.reader import Bag, BagError, open_bag
from csr_ros.bag.topics import AGENT_STEP_TOPIC
from csr_ros.nodes.common import (
    RELIABLE_QOS,
    declare,
    run_node,
    spin_for,
    spin_once,
    spin_until_window,
    wait_for_subscriptions,
)
from csr_ros.nodes.conversions import stamp_to_ns
from csr_ros.nodes.pacing import InFlightWindow


def message_class(msgtype: str) -> type | None:
    """The generated Python class of 'pkg/msg/Name', or None when this process cannot import it."""
    parts = msgtype.split("/")
    if len(parts) != 3:
        return None
    try:
        return getattr(importlib.import_module(f"{parts[0]}.{parts[1]}"), parts[2])
    except (ImportError, AttributeError):
        return None


def installed_type_hash(msgtype: str) -> str | None:
    """The RIHS01 hash rosidl generated for 'pkg/msg/Name' in this install (its share/pkg/msg/Name.json,
    found above the package's Python module or on AMENT_PREFIX_PATH); None when it cannot be found."""
    parts = msgtype.split("/")
    if len(parts) != 3:
        return None
    try:
        module = importlib.import_module(f"{parts[0]}.{parts[1]}")
    except ImportError:
        return None
    relative = Path("share", parts[0], parts[1], f"{parts[2]}.json")
    prefixes = [Path(p) for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    prefixes += list(Path(module.__file__).resolve().parents)
    for prefix in prefixes:
        if (path := prefix / relative).is_file():
            try:
                hashes = json.loads(path.read_text(encoding="utf-8"))["type_hashes"]
                return next(h["hash_string"] for h in hashes if h["type_name"] == msgtype)
            except (OSError, ValueError, KeyError, TypeError, StopIteration):
                return None
    return None


def _is_depth_topic(topic: str) -> bool:
    """True for REP 118 depth topics (.../depth/..., image_transport's .../compressedDepth)."""
    parts = topic.strip("/").split("/")
    return "depth" in parts or parts[-1] == "compressedDepth"


def image_topics(topics: dict[str, str]) -> list[str]:
    """The colour camera image topics (Image or CompressedImage) among topic -> type, depth images excluded:
    pacing and the subscriber wait count colour frames, and a csr bag records its depth before its image."""
    return [
        t
        for t, m in topics.items()
        if m.startswith("sensor_msgs/msg/") and "Image" in m and not _is_depth_topic(t)
    ]


def depth_topics(topics: dict[str, str]) -> list[str]:
    """The depth image topics (Image or CompressedImage) among topic -> type."""
    return [
        t
        for t, m in topics.items()
        if m.startswith("sensor_msgs/msg/") and "Image" in m and _is_depth_topic(t)
    ]


def skipped_slots(step_stamps: list[int], chosen: Container[int], first: int) -> list[tuple[int, int]]:
    """(stamp, length to the next step) of each step at or after `first` that is left out: the bag's clock
    jumps over these slots when only the chosen steps are resent."""
    return [(s, nxt - s) for s, nxt in zip(step_stamps, step_stamps[1:], strict=False)
            if s not in chosen and s >= first]  # fmt: skip


def clock_cut(slots: list[tuple[int, int]], stamp_ns: int) -> int:
    """The bag-clock time (ns) cut before `stamp_ns`: the skipped slots that start before it."""
    return sum(length for s, length in slots if s < stamp_ns)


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
        play_for = "play at most this many seconds of each bag, from start_offset_s (0: to the end)"
        self.duration_s = float(declare(self, "duration_s", 0.0, play_for))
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
        pace = "wait for this topic's messages (matched to frames by header stamp) before sending more frames"
        self.pace_topic = declare(self, "pace_topic", "", pace + "; '' = do not wait")
        source = "the frame topic that is paced ('' = the bag's image topic)"
        self.pace_source = declare(self, "pace_source", "", source)
        in_flight = "with pace_topic: frames sent and not yet answered on it"
        max_in_flight = int(declare(self, "max_in_flight", 2, in_flight))
        give_up = "with pace_topic: go on without an answer after this long"
        pace_timeout_s = float(declare(self, "pace_timeout_s", 30.0, give_up))
        from_step = "resend only the steps with step_index >= this of each bag, with all their messages"
        self.from_step = int(declare(self, "from_step", 0, from_step + " (0: all)"))
        only = "resend exactly these step indices of each bag, with all their messages (empty: all)"
        self.steps = [int(k) for k in declare(self, "steps", [], only, int)]
        if self.from_step < 0 or any(k < 0 for k in self.steps):
            raise ValueError(f"from_step and steps must be >= 0, got {self.from_step}, {self.steps}")
        if not self.bags:
            raise ValueError(
                "bag_player: set the 'bags' parameter (e.g. -p bags:=[bags/room200000/walkthrough])"
            )
        if not self.rate > 0:
            raise ValueError(f"rate must be > 0, got {self.rate}")
        if self.start_offset_s < 0 or self.duration_s < 0:
            raise ValueError(
                f"start_offset_s and duration_s must be >= 0, got {self.start_offset_s}, {self.duration_s}"
            )
        # Open every bag now, so a missing or corrupt one fails before anything is published.
        for path in self.bags:
            with open_bag(path) as bag:
                self.get_logger().info(
                    f"bag {path}: {bag.message_count} messages on {len(bag.topics)} topics, "
                    f"{bag.duration_ns / 1e9:.1f} s"
                )
                if self.selects_steps and AGENT_STEP_TOPIC not in bag.topics:
                    raise ValueError(f"from_step/steps: bag {path} has no {AGENT_STEP_TOPIC} topic")
        self._topic_publishers: dict[str, Any] = {}
        self._skipped: set[str] = set()
        self._clock = self.create_publisher(Clock, "/clock", 10) if self.publish_clock else None
        self.published = 0
        self.window = InFlightWindow(max_in_flight, pace_timeout_s) if self.pace_topic else None
        self._pace_subscription: Any = None
        self.paused_s = 0.0  # time spent waiting for pace_topic

    @property
    def selects_steps(self) -> bool:
        return self.from_step > 0 or bool(self.steps)

    def _chosen_steps(self, bag: Bag) -> tuple[dict[int, int], list[int]]:
        """stamp -> step_index of the chosen steps of `bag`, and the stamps of all its steps in order; logs
        the steps it skips in one line."""
        if AGENT_STEP_TOPIC in self._skipped:
            raise BagError(
                f"bag {bag.path}: cannot choose steps, {AGENT_STEP_TOPIC} was recorded with another "
                "definition of its type; re-record the bag to play it"
            )
        cls = message_class(bag.topics[AGENT_STEP_TOPIC])
        assert cls is not None, "csr_msgs is importable wherever bag_player runs"
        listed = set(self.steps)
        chosen: dict[int, int] = {}
        stamps: list[int] = []
        left_out: list[int] = []
        for message in bag.messages([AGENT_STEP_TOPIC]):
            step = deserialize_message(bytes(message.rawdata), cls)
            stamp = stamp_to_ns(step.header.stamp)
            stamps.append(stamp)
            if step.step_index >= self.from_step and (not listed or step.step_index in listed):
                chosen[stamp] = int(step.step_index)
            else:
                left_out.append(int(step.step_index))
        missing = sorted(listed - set(chosen.values()) - set(left_out))
        absent = f"; not in this bag: {_ranges(missing)}" if missing else ""
        self.get_logger().info(
            f"{bag.path.name}: resending {len(chosen)} of {len(stamps)} steps "
            f"({_ranges(sorted(chosen.values()))}), skipping {_ranges(sorted(left_out))} with all "
            f"their messages{absent}"
        )
        return chosen, sorted(stamps)

    def _publisher_for(self, topic: str, msgtype: str, recorded_hash: str | None = None) -> Any:
        """The topic's publisher; None (the topic is skipped, said once) when its type is not available
        here, or was recorded with another definition of it (its bytes would not decode as this one)."""
        if topic in self._topic_publishers:
            return self._topic_publishers[topic]
        if topic in self._skipped:
            return None
        cls = message_class(msgtype)
        if cls is None:
            self._skipped.add(topic)
            self.get_logger().warning(f"skipping {topic}: message type {msgtype} is not available here")
            return None
        installed = installed_type_hash(msgtype) if recorded_hash else None
        if installed is not None and installed != recorded_hash:
            self._skipped.add(topic)
            self.get_logger().warning(
                f"skipping {topic}: it was recorded with another definition of {msgtype} (type hash "
                f"{recorded_hash[:19]}..., installed {installed[:19]}...); re-record the bag to play it"
            )
            return None
        # Topic names are recorded absolute; publishing them relative keeps them namespaceable.
        self._topic_publishers[topic] = self.create_publisher(cls, topic.lstrip("/"), RELIABLE_QOS)
        return self._topic_publishers[topic]

    def _wait_for_subscribers(self, bag: Bag) -> None:
        targets = {t: n for t, n in self.wait_for.items() if t in bag.topics and n > 0}
        if self.wait_for_subscribers > 0:
            images = image_topics(bag.topics)
            busiest = images[0] if images else max(bag.topic_counts, key=lambda t: (bag.topic_counts[t], t))
            targets[busiest] = max(targets.get(busiest, 0), self.wait_for_subscribers)
        pubs = {t: self._publisher_for(t, bag.topics[t], bag.type_hashes.get(t)) for t in targets}
        targets = {t: n for t, n in targets.items() if pubs[t] is not None}
        if not targets:
            return
        self.get_logger().info(
            "waiting for subscribers: "
            + ", ".join(f"{t} {n}" for t, n in targets.items())
            + f"; then {self.settle_s:g} s to settle"
        )
        wait_for_subscriptions(
            self, [(t, pubs[t], n) for t, n in targets.items()], self.wait_timeout_s, self.settle_s
        )

    def _subscribe_pace_topic(self) -> None:
        """Subscribe to pace_topic with the type its publishers advertise (it is known once one is up)."""
        name = self.resolve_topic_name(self.pace_topic)
        deadline = time.monotonic() + self.wait_timeout_s
        self.get_logger().info(f"pacing: waiting for a publisher on {name}")
        while not (types := dict(self.get_topic_names_and_types()).get(name)):
            if time.monotonic() > deadline:
                raise TimeoutError(f"pace_topic {name}: no publisher after {self.wait_timeout_s:.0f} s")
            spin_once(self, 0.05)
        cls = message_class(types[0])
        if cls is None or not hasattr(cls(), "header"):
            raise ValueError(f"pace_topic {name} has type {types[0]}: not importable here, or no header")
        self._pace_subscription = self.create_subscription(cls, name, self._on_pace, RELIABLE_QOS)
        assert self.window is not None
        self.get_logger().info(
            f"pacing: at most {self.window.max_in_flight} frames in flight until {name} answers "
            f"(give up after {self.window.timeout_s:g} s)"
        )

    def _on_pace(self, msg: Any) -> None:
        assert self.window is not None
        self.window.acknowledge(stamp_to_ns(msg.header.stamp), time.monotonic())

    def _wait_for_window(self, room: bool) -> float:
        """Spin until the window has room for one more frame (room) or is empty; returns the time waited."""
        assert self.window is not None
        waited = spin_until_window(self, self.window, room, self.pace_topic)
        self.paused_s += waited
        return waited

    def _pace_source_of(self, bag: Bag, wanted: list[str]) -> str | None:
        if self.pace_source:
            source = "/" + self.pace_source.lstrip("/")
        else:
            images = image_topics({t: bag.topics[t] for t in wanted})
            source = images[0] if images else ""
        if source not in wanted or self._topic_publishers.get(source) is None:
            self.get_logger().warning(f"pacing: {source or 'no image topic'} is not played from this bag")
            return None
        return source

    def play_bag(self, path: Path) -> None:
        with open_bag(path) as bag:
            wanted = [t for t in bag.topics if not self.topics or t in self.topics]
            for topic in wanted:
                self._publisher_for(topic, bag.topics[topic], bag.type_hashes.get(topic))
            if self.window is not None and self._pace_subscription is None:
                self._subscribe_pace_topic()  # before the settle time, so the subscription matches too
            if self.wait_for_subscribers > 0 or self.wait_for:
                self._wait_for_subscribers(bag)
            paced = self._pace_source_of(bag, wanted) if self.window is not None else None
            paced_cls = message_class(bag.topics[paced]) if paced else None
            first = bag.start_time_ns + int(self.start_offset_s * 1e9)
            end = first + int(self.duration_s * 1e9) if self.duration_s else None
            total = sum(bag.topic_counts[t] for t in wanted)
            chosen: dict[int, int] | None = None
            if self.selects_steps:
                chosen, step_stamps = self._chosen_steps(bag)
                slots = skipped_slots(step_stamps, chosen, first)
                # A skipped topic's bytes may not decode as the installed type: never deserialise them.
                classes = {t: None if t in self._skipped else message_class(bag.topics[t]) for t in wanted}
                skipped = 0
            wall0 = started = time.monotonic()
            last_log = wall0
            done = 0
            self.get_logger().info(f"playing {path} at {self.rate:g}x ({total} messages)")
            paused0 = self.paused_s
            for message in bag.messages(wanted):
                if message.timestamp_ns < first:
                    continue
                if end is not None and message.timestamp_ns >= end:
                    break
                cut = 0
                if chosen is not None:
                    cls = classes[message.topic]
                    msg = deserialize_message(bytes(message.rawdata), cls) if cls is not None else None
                    header = getattr(msg, "header", None)
                    if header is None or stamp_to_ns(header.stamp) not in chosen:
                        skipped += 1
                        continue
                    cut = clock_cut(slots, message.timestamp_ns)
                if paced_cls is not None and message.topic == paced:
                    wall0 += self._wait_for_window(room=True)  # the bag's clock stops meanwhile
                due = wall0 + (message.timestamp_ns - cut - first) / 1e9 / self.rate
                while (delay := due - time.monotonic()) > 0:
                    spin_once(self, min(delay, 0.05))
                pub = self._topic_publishers.get(message.topic)
                if pub is not None:
                    pub.publish(message.rawdata)
                    self.published += 1
                    if paced_cls is not None and message.topic == paced:
                        frame = deserialize_message(bytes(message.rawdata), paced_cls)
                        self.window.sent(stamp_to_ns(frame.header.stamp), time.monotonic())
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
                    in_flight = f", {len(self.window)} frames in flight" if paced_cls is not None else ""
                    self.get_logger().info(
                        f"{path.name}: {done}/{total} messages, "
                        f"{bag_t:.1f}/{bag.duration_ns / 1e9:.1f} s of bag{in_flight}"
                    )
            pacing = ""
            if paced_cls is not None:
                self._wait_for_window(room=False)  # the pipeline has answered for the whole bag
                window = self.window
                pacing = (
                    f"; waited {self.paused_s - paused0:.1f} s for {self.pace_topic} "
                    f"({window.acknowledged} frames answered, {window.given_up} given up so far)"
                )
            elapsed = time.monotonic() - started
            left = f" ({skipped} messages of other steps skipped)" if chosen is not None else ""
            self.get_logger().info(f"finished {path}: {done} messages{left} in {elapsed:.1f} s{pacing}")

    def play(self) -> None:
        while True:
            for path in self.bags:
                self.play_bag(path)
            if not self.loop:
                return


def _ranges(values: list[int]) -> str:
    """Sorted step indices as '0-3, 7, 9-10' ('none' when empty)."""
    runs: list[list[int]] = []
    for v in values:
        if runs and v == runs[-1][1] + 1:
            runs[-1][1] = v
        else:
            runs.append([v, v])
    return ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in runs) or "none"


def play_to_the_end(node: BagPlayer) -> None:
    node.play()
    spin_for(node, 1.0)  # let reliable subscribers drain the last messages before the publishers go away


def main(args: Sequence[str] | None = None) -> int:
    return run_node(BagPlayer, args, run=play_to_the_end)


if __name__ == "__main__":
    sys.exit(main())
