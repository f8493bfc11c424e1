"""csr_echo: subscribe to topics, print a one-line summary per message, optionally record them to mcap.

    csr_echo /csr/graph_updates /csr/changes [--record out_dir] [--count N] [--until-topic T] [--timeout S]

A stand-in for `ros2 topic echo` and `ros2 bag record`. The message type of each topic is discovered from the
graph (so the topic must have a publisher) or given as TOPIC:pkg/msg/Type. Recording writes a rosbag2 (mcap)
directory with the received CDR bytes, readable by rosbags and by `ros2 bag` on a native install, with what
`ros2 bag record` stores per topic: the type hash, and as offered_qos_profiles the QoS the topic's publishers
offer as the graph reports them when csr_echo subscribes (a topic given with its type before it had a
publisher: when its first message arrives; one that got no message and has no publisher: the subscription's
own profile).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import rclpy
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import StoragePlugin

from csr_ros.bag.rosbag2_writer import Rosbag2Writer
from csr_ros.bag.typestore import csr_typestore
from csr_ros.nodes.bag_player import message_class
from csr_ros.nodes.common import sigint_recorder, spin_once

DRAIN_S = 0.5  # after --count is reached, seconds to keep taking messages already delivered


def matching_qos(offered: list[QoSProfile]) -> QoSProfile:
    """The strongest subscription QoS every publisher offers: reliable and transient-local (late snapshots)
    where all publishers offer it, else best effort / volatile, so the subscription always matches."""
    reliable = all(q.reliability == ReliabilityPolicy.RELIABLE for q in offered)
    latched = bool(offered) and all(q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in offered)
    return QoSProfile(
        depth=100,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


def _bag_time(duration: Duration) -> QosTime:
    sec, nsec = divmod(duration.nanoseconds, 1_000_000_000)
    return QosTime(sec, nsec)


def bag_qos(profile: QoSProfile) -> Qos:
    """An rclpy QoS profile as rosbag2 stores it: rmw's values, infinite as sec 9223372036 nsec 854775807."""
    return Qos(
        QosHistory(int(profile.history)),
        int(profile.depth),
        QosReliability(int(profile.reliability)),
        QosDurability(int(profile.durability)),
        _bag_time(profile.deadline),
        _bag_time(profile.lifespan),
        QosLiveliness(int(profile.liveliness)),
        _bag_time(profile.liveliness_lease_duration),
        bool(profile.avoid_ros_namespace_conventions),
    )


def _stamp(msg: Any) -> str:
    header = getattr(msg, "header", None)
    if header is None:
        return ""
    return f"t={header.stamp.sec}.{header.stamp.nanosec:09d} "


def summarize(msg: Any) -> str:
    """One line about a message: the counts a user checks first, by message type."""
    name = type(msg).__name__
    s = _stamp(msg)
    if name == "GraphUpdate":
        new = sum(1 for v in msg.match_similarity if math.isnan(v))
        return (
            f"{s}{msg.episode_id} phase {msg.phase} step {msg.step_index} rev {msg.revision}: "
            f"{len(msg.assignment)} local nodes ({new} new), +{len(msg.added_nodes)} nodes "
            f"~{len(msg.updated_nodes)}, +{len(msg.added_edges)} edges ~{len(msg.updated_edges)}"
        )
    if name == "SceneGraph":
        n, e = len(msg.nodes), len(msg.edges)
        return f"{s}{msg.episode_id} phase {msg.phase} rev {msg.revision}: {n} nodes, {e} edges"
    if name == "StateGraph":
        return (
            f"{s}{msg.episode_id} phase {msg.phase}: {len(msg.states)} states, "
            f"{len(msg.transitions)} transitions"
        )
    if name == "ChangeReport":
        moved = [m.walkthrough_node_id for m in msg.matches if m.moved]
        return (
            f"{s}{msg.episode_id}: {len(msg.matches)} matched, moved {moved}, unmatched "
            f"{len(msg.unmatched_walkthrough_node_ids)}/{len(msg.unmatched_unshuffle_node_ids)}"
        )
    if name == "RearrangementPlan":
        reachable = sum(o.reachable for o in msg.objects)
        n, a = len(msg.objects), len(msg.actions)
        return f"{s}{msg.episode_id}: {n} objects ({reachable} reachable), {a} actions"
    if name in ("DetectionArray", "LocalGraph"):
        dets = msg.detections if name == "DetectionArray" else msg.detections.detections
        return f"{s}{len(dets)} detections"
    if name == "AgentStep":
        p = msg.pose
        return (
            f"{s}{msg.episode_id} phase {msg.phase} step {msg.step_index} {msg.action or '-'} "
            f"{'ok' if msg.action_success else 'failed'} at ({p.x:.2f}, {p.y:.2f}, {p.yaw_deg:.0f})"
            f"{' END' if msg.end_of_phase else ''}"
        )
    if name in ("Image", "CompressedImage"):
        size = f"{msg.width}x{msg.height} {msg.encoding}" if name == "Image" else msg.format
        return f"{s}{name} {size}, {len(msg.data)} bytes"
    return f"{s}{name}"


class Echo(Node):
    def __init__(self, topics: list[str], record: Path | None, quiet: bool) -> None:
        super().__init__("csr_echo")
        self.requested = topics
        self.types: dict[str, str] = {}
        for t in topics:
            if ":" in t:
                topic, msgtype = t.split(":", 1)
                self.types[topic] = msgtype
        self.topics = [t.split(":", 1)[0] for t in topics]
        self.counts = dict.fromkeys(self.topics, 0)
        self.quiet = quiet
        self.writer: Rosbag2Writer | None = None
        self.connections: dict[str, Any] = {}
        self.subscription_qos: dict[str, tuple[str, QoSProfile]] = {}  # topic -> (type, QoS subscribed with)
        if record is not None:
            if record.exists():
                raise FileExistsError(f"{record} exists; choose a new directory for the recording")
            self.writer = Rosbag2Writer(record, storage_plugin=StoragePlugin.MCAP)
            self.writer.open()
        self.subscribed: set[str] = set()
        self.create_timer(0.2, self.subscribe_known)

    def subscribe_known(self) -> None:
        found = dict(self.get_topic_names_and_types())
        for topic in self.topics:
            if topic in self.subscribed:
                continue
            msgtype = self.types.get(topic) or (found.get(topic) or [None])[0]
            if msgtype is None:
                continue
            cls = message_class(msgtype)
            if cls is None:
                self.get_logger().error(f"{topic}: type {msgtype} is not available here")
                self.subscribed.add(topic)
                continue
            offered = [i.qos_profile for i in self.get_publishers_info_by_topic(topic)]
            if not offered and topic not in self.types:
                continue  # known from a subscriber only: wait for a publisher, whose QoS (latched?) sets ours
            qos = matching_qos(offered)
            self.subscription_qos[topic] = (msgtype, qos)
            self.create_subscription(
                cls,
                topic,
                lambda raw, t=topic, c=cls, m=msgtype: self.on_message(t, c, m, raw),
                qos,
                raw=True,
            )
            if offered:
                self.add_connection(topic)
            self.subscribed.add(topic)

    def add_connection(self, topic: str) -> Any:
        """The bag connection of a topic, added with the QoS its publishers offer now (see the docstring)."""
        if self.writer is None or topic in self.connections:
            return self.connections.get(topic)
        msgtype, subscribed = self.subscription_qos[topic]
        offered = [i.qos_profile for i in self.get_publishers_info_by_topic(topic)] or [subscribed]
        self.connections[topic] = self.writer.add_connection(
            topic, msgtype, typestore=csr_typestore(), offered_qos_profiles=[bag_qos(q) for q in offered]
        )
        return self.connections[topic]

    def on_message(self, topic: str, cls: type, msgtype: str, raw: bytes) -> None:
        self.counts[topic] += 1
        if self.writer is not None:
            self.writer.write(self.add_connection(topic), time.time_ns(), raw)
        if not self.quiet:
            print(f"{topic}: {summarize(deserialize_message(raw, cls))}", flush=True)

    def close(self) -> None:
        if self.writer is not None:
            for topic in self.subscription_qos:  # subscribed topics that got no message are in the bag too
                self.add_connection(topic)
            self.writer.close()
            self.writer = None


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ros_args = argv[argv.index("--ros-args") :] if "--ros-args" in argv else []
    argv = argv[: len(argv) - len(ros_args)]
    parser = argparse.ArgumentParser(prog="csr_echo", description=__doc__.splitlines()[0])
    parser.add_argument("topics", nargs="+", help="topics, optionally TOPIC:pkg/msg/Type")
    parser.add_argument(
        "--record", type=Path, help="also write everything received to this new mcap bag directory"
    )
    parser.add_argument(
        "--count", type=int, default=0, help="exit after this many messages on --until-topic (or in all)"
    )
    parser.add_argument("--until-topic", help="topic whose messages --count counts (default: all topics)")
    parser.add_argument(
        "--timeout", type=float, default=0.0, help="exit non-zero after this many seconds (0: never)"
    )
    parser.add_argument("--quiet", action="store_true", help="print nothing per message (recording only)")
    args = parser.parse_args(argv)
    sigint_recorder.install()  # before rclpy.init, whose handler chains to it
    rclpy.init(args=["csr_echo", *ros_args])
    node: Echo | None = None
    code = 0
    try:
        node = Echo(args.topics, args.record, args.quiet)
        t0 = time.monotonic()
        while True:  # spin_once ends it on a Ctrl-C deferred out of rclpy's code
            spin_once(node, 0.1)
            if args.count:
                n = node.counts.get(args.until_topic, 0) if args.until_topic else sum(node.counts.values())
                if n >= args.count:
                    # Messages on the other topics that arrived just before (the change report before the
                    # plan) may still wait in the queue, and one spin takes one callback: take them too.
                    end = time.monotonic() + DRAIN_S
                    while time.monotonic() < end:
                        spin_once(node, 0.05)
                    break
            if args.timeout and time.monotonic() - t0 > args.timeout:
                print(
                    f"[csr_echo] timeout after {args.timeout:g} s: counts {node.counts}",
                    file=sys.stderr,
                    flush=True,
                )
                code = 1
                break
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RuntimeError:
        if not sigint_recorder.explains():  # a Ctrl-C inside rclpy's conversion of a taken message is a stop
            raise
    except (FileExistsError, OSError, ValueError) as exc:
        print(f"[csr_echo] error: {exc}", file=sys.stderr, flush=True)
        code = 2
    finally:
        if node is not None:
            node.close()
            print(f"[csr_echo] received {node.counts}", file=sys.stderr, flush=True)
            node.destroy_node()
        rclpy.try_shutdown()
        sigint_recorder.uninstall()
    return code


if __name__ == "__main__":
    sys.exit(main())
