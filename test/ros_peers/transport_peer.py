"""A real rclpy process for the transport test: `publish` or `receive` a LocalGraph and a SceneGraph.

Both sides build the same messages from a seed, so the receiver can check every field of what arrived.
Usage: python -m test.ros_peers.transport_peer {publish,receive} --seed S [--result FILE] [--timeout T]
"""

from __future__ import annotations

import argparse
import array
import json
import math
import sys
import time
from collections.abc import Sequence

import numpy as np
import rclpy
from csr_msgs.msg import LocalGraph as LocalGraphMsg
from csr_msgs.msg import SceneGraph as SceneGraphMsg
from rclpy.executors import ExternalShutdownException
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

from csr_ros.core.local_graph import LocalGraph
from csr_ros.core.scene_graph import SceneGraph
from csr_ros.core.types import Phase
from csr_ros.nodes.conversions import detections_to_msg, local_graph_from_msg, local_graph_to_msg, make_header
from csr_ros.nodes.graph_conversions import scene_graph_to_msg

LOCAL_TOPIC = "/csr_test/local_graph"
SCENE_TOPIC = "/csr_test/scene_graph"
QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
FEATURE_DIM, OBJECT_DIM = 512, 128


def random_local_graph(rng: np.random.Generator, n: int, step: int) -> LocalGraph:
    x0 = rng.uniform(0, 150, size=(n, 2))
    boxes = np.hstack([x0, x0 + rng.uniform(10, 70, size=(n, 2))]).astype(np.float32)
    return LocalGraph(
        boxes=boxes,
        node_features=rng.normal(size=(n, FEATURE_DIM)),
        edge_features=rng.normal(size=(n * (n - 1), FEATURE_DIM)),
        object_features=rng.normal(size=(n, OBJECT_DIM)),
        step=step,
        instance_ids=np.arange(n) + 7,
    )


def expected(seed: int) -> tuple[LocalGraph, LocalGraphMsg, SceneGraphMsg]:
    """The local graph (core and message) and a scene-graph snapshot built from three frames."""
    rng = np.random.default_rng(seed)
    local = random_local_graph(rng, n=5, step=3)
    header = make_header(1_700_000_000_123_456_789, "camera")
    detections = detections_to_msg(
        local.boxes,
        header,
        224,
        224,
        scores=rng.uniform(0.5, 1.0, 5),
        instance_ids=local.instance_ids,
        pickupable=[True, False, True, True, False],
    )
    local_msg = local_graph_to_msg(local, detections, episode_id="ep-42", phase=Phase.UNSHUFFLE)
    graph = SceneGraph(FEATURE_DIM, OBJECT_DIM, 0.5, averaging="mean")  # 0.5: exact in the float32 field
    for step, n in enumerate((4, 3, 6)):
        graph.update(random_local_graph(rng, n=n, step=step))
    graph.update(local)
    scene_msg = scene_graph_to_msg(graph, header, episode_id="ep-42", phase=Phase.UNSHUFFLE)
    return local, local_msg, scene_msg


def diff_messages(a: object, b: object, path: str = "msg") -> list[str]:
    """Every field where two messages differ, by path; floats must be bit-equal (NaN equals NaN)."""
    if hasattr(type(a), "get_fields_and_field_types"):
        if type(a) is not type(b):
            return [f"{path}: type {type(a).__name__} != {type(b).__name__}"]
        out: list[str] = []
        for name in type(a).get_fields_and_field_types():
            out += diff_messages(getattr(a, name), getattr(b, name), f"{path}.{name}")
        return out
    if isinstance(a, array.array | np.ndarray) or isinstance(b, array.array | np.ndarray):
        x, y = np.asarray(a), np.asarray(b)
        if x.shape != y.shape:
            return [f"{path}: length {x.shape} != {y.shape}"]
        same = np.array_equal(x, y, equal_nan=x.dtype.kind == "f")
        return [] if same else [f"{path}: {int(np.sum(x != y))} values differ"]
    if isinstance(a, Sequence) and not isinstance(a, str):
        if len(a) != len(b):
            return [f"{path}: length {len(a)} != {len(b)}"]
        out = []
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            out += diff_messages(x, y, f"{path}[{i}]")
        return out
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return []
    return [] if a == b else [f"{path}: {a!r} != {b!r}"]


def publish(seed: int, timeout: float) -> int:
    _, local_msg, scene_msg = expected(seed)
    node = rclpy.create_node("csr_transport_publisher")
    local_pub = node.create_publisher(LocalGraphMsg, LOCAL_TOPIC, QOS)
    scene_pub = node.create_publisher(SceneGraphMsg, SCENE_TOPIC, QOS)
    local_pub.publish(local_msg)
    scene_pub.publish(scene_msg)
    node.get_logger().info("published; serving the transient-local samples until stopped")
    deadline = time.monotonic() + timeout
    try:
        while time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.1)
    finally:
        node.destroy_node()
    return 0


def receive(seed: int, result_path: str, timeout: float) -> int:
    local, local_expected, scene_expected = expected(seed)
    node = rclpy.create_node("csr_transport_receiver")
    got: dict[str, object] = {}
    node.create_subscription(LocalGraphMsg, LOCAL_TOPIC, lambda m: got.setdefault("local", m), QOS)
    node.create_subscription(SceneGraphMsg, SCENE_TOPIC, lambda m: got.setdefault("scene", m), QOS)
    deadline = time.monotonic() + timeout
    while len(got) < 2 and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.1)
    result: dict[str, object] = {"received": sorted(got)}
    if "local" in got:
        result["local_diffs"] = diff_messages(got["local"], local_expected)
        decoded = local_graph_from_msg(got["local"])
        result["local_core_equal"] = bool(
            np.array_equal(decoded.node_features, local.node_features)
            and np.array_equal(decoded.edge_features, local.edge_features)
            and np.array_equal(decoded.object_features, local.object_features)
            and np.array_equal(decoded.boxes, local.boxes)
            and np.array_equal(decoded.instance_ids, local.instance_ids)
            and decoded.step == local.step
        )
    if "scene" in got:
        result["scene_diffs"] = diff_messages(got["scene"], scene_expected)
        result["scene_nodes"] = len(got["scene"].nodes)
        result["scene_edges"] = len(got["scene"].edges)
    node.destroy_node()
    with open(result_path, "w", encoding="utf-8") as handle:
        json.dump(result, handle)
    return 0 if len(got) == 2 else 1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("role", choices=("publish", "receive"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--result", default="result.json")
    parser.add_argument("--timeout", type=float, default=60.0)
    args = parser.parse_args(argv)
    rclpy.init()
    try:
        if args.role == "publish":
            return publish(args.seed, args.timeout)
        return receive(args.seed, args.result, args.timeout)
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    finally:
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
