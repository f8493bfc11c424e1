"""What every csr_ros node shares: parameter declaration, QoS profiles and the `main()` wrapper."""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import rclpy
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

# Camera-like streams. Best effort subscribers match both best-effort (real cameras) and reliable
# (bag_player) publishers; depth 10 rides out a slow callback without loss on loopback.
SENSOR_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.VOLATILE,
)  # fmt: skip
# Streams where every message counts: detections, local graphs, agent steps, updates, reports.
RELIABLE_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=50, reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)  # fmt: skip
# Snapshots (scene/state graphs, change reports, plans): a late subscriber still gets the latest ones. Depth 4
# keeps the walkthrough and unshuffle snapshots (and the fused state graph) of an episode together.
SNAPSHOT_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=4, reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)  # fmt: skip
# Publishers the bag player makes: reliable, so a reliable or a best-effort subscriber gets every frame.
PLAYER_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=50, reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)  # fmt: skip

_ARRAY_TYPES = {
    str: Parameter.Type.STRING_ARRAY,
    int: Parameter.Type.INTEGER_ARRAY,
    float: Parameter.Type.DOUBLE_ARRAY,
}


def declare(node: Node, name: str, default: Any, description: str, array_of: type | None = None) -> Any:
    """Declare one parameter with its description and return its value.

    An empty-list default needs `array_of` (rclpy cannot infer the element type of []); such a parameter
    reads back as [] when unset.
    """
    descriptor = ParameterDescriptor(name=name, description=description)
    if isinstance(default, list) and not default:
        if array_of is None:
            raise ValueError(f"parameter {name}: an empty-list default needs array_of")
        value = node.declare_parameter(name, _ARRAY_TYPES[array_of], descriptor).value
        return [] if value is None else list(value)
    value = node.declare_parameter(name, default, descriptor).value
    return list(value) if isinstance(value, list | tuple) else value


def stamp_ns(stamp: Any) -> int:
    """Nanoseconds of a builtin_interfaces/Time."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def final_log(node: Node) -> Callable[[str], None]:
    """A logger for the last words of a node: after Ctrl-C the context is gone and /rosout with it."""
    name = node.get_name()
    return lambda text: print(f"[INFO] [{name}]: {text}", file=sys.stderr, flush=True)


class NodeExit(Exception):  # noqa: N818 - a control-flow signal, not an error
    """Raised inside a node to end `main()` with an exit code (0: done, e.g. the bag ended)."""

    def __init__(self, code: int, message: str = "") -> None:
        super().__init__(message)
        self.code = code


def wants_help(args: Sequence[str]) -> bool:
    """-h/--help before any --ros-args."""
    head = list(args)[1:]
    head = head[: head.index("--ros-args")] if "--ros-args" in head else head
    return "-h" in head or "--help" in head


def print_help(name: str, doc: str | None) -> None:
    print(f"usage: {name} [--ros-args [-p NAME:=VALUE ...] [--params-file FILE] [-r FROM:=TO ...]]\n")
    print((doc or "").strip())
    print("\nParameters, topics and services: README.md (The node graph); shipped values: config/csr.yaml.")


def run_node(factory: Callable[[], Node], args: Sequence[str] | None = None) -> int:
    """rclpy.init, build, spin; Ctrl-C and SIGTERM end it cleanly. Returns the process exit code.

    A node can end itself by raising NodeExit from a callback (bag_player at the end of the bag), or fail
    at start-up with ValueError/FileNotFoundError (a clear message, exit code 2).
    """
    argv = list(args) if args is not None else sys.argv
    if wants_help(argv):
        module = sys.modules.get(getattr(factory, "__module__", ""), None)
        print_help(Path(argv[0]).stem if argv else "node", getattr(module, "__doc__", ""))
        return 0
    rclpy.init(args=argv)
    node: Node | None = None
    code = 0
    try:
        node = factory()
        rclpy.spin(node)
    except NodeExit as stop:
        code = stop.code
        if str(stop) and node is not None:
            (node.get_logger().info if code == 0 else node.get_logger().error)(str(stop))
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ValueError, FileNotFoundError, OSError) as exc:
        if node is not None:
            node.get_logger().fatal(str(exc))
        else:
            print(f"[FATAL] {exc}", file=sys.stderr, flush=True)
        code = 2
    finally:
        if node is not None:
            close = getattr(node, "close", None)
            if callable(close):
                close()
            node.destroy_node()
        rclpy.try_shutdown()
    return code
