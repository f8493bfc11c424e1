"""What every csr_ros node shares: parameter declaration, QoS profiles and the `main()` wrapper.

A node declares its algorithm parameters from a core config dataclass (`declare_config`: each field with its
default, type and description, csr_ros.config) and its own ones (topics, queues, ...) with `declare`; after
start-up `run_node` warns once about any parameter given to the node (--params-file, -p) that it does not
declare, which ROS would otherwise ignore in silence.
"""

from __future__ import annotations

import faulthandler
import signal
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

import rclpy
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CompressedImage, Image

import csr_ros
from csr_ros.core.params import PARAMETER_TYPES, coerce, config_fields
from csr_ros.nodes.pacing import InFlightWindow

C = TypeVar("C")

# Camera-like streams. Best effort subscribers match both best-effort (real cameras) and reliable
# (bag_player) publishers; depth 10 rides out a slow callback without loss on loopback.
SENSOR_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.VOLATILE,
)  # fmt: skip
# Streams where every message counts: detections, local graphs, agent steps, updates, reports; also the bag
# player's publishers, so a reliable or a best-effort subscriber gets every frame.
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

RCLError = _rclpy.RCLError  # rclpy exposes it only through its C extension (as rclpy.action.server does)

_ARRAY_TYPES = {
    str: Parameter.Type.STRING_ARRAY,
    int: Parameter.Type.INTEGER_ARRAY,
    float: Parameter.Type.DOUBLE_ARRAY,
}


def declare(node: Node, name: str, default: Any, description: str, array_of: type | None = None) -> Any:
    """Declare one parameter with its description and return its value.

    The parameter's type is the default's; a scalar given with another type is refused with a ValueError
    (the node exits 2 naming it), except an int for a float parameter (YAML and `-p x:=1` write 1.0 as 1),
    taken as the float. An empty-list default needs `array_of` (rclpy cannot infer the element type of []);
    such a parameter reads back as [] when unset.
    """
    descriptor = ParameterDescriptor(name=name, description=description)
    if isinstance(default, list) and not default:
        if array_of is None:
            raise ValueError(f"parameter {name}: an empty-list default needs array_of")
        value = node.declare_parameter(name, _ARRAY_TYPES[array_of], descriptor).value
        return [] if value is None else list(value)
    overrides = parameter_overrides(node)
    if name in overrides and type(default) in PARAMETER_TYPES:
        given = coerce(name, overrides[name], type(default))
        return node.declare_parameter(name, given, descriptor, ignore_override=True).value
    value = node.declare_parameter(name, default, descriptor).value
    return list(value) if isinstance(value, list | tuple) else value


def parameter_overrides(node: Node) -> dict[str, Any]:
    """The values given to this node at start-up (its --params-file sections, including /**, and -p), by
    name. rclpy keeps them only in Node._parameter_overrides."""
    return {name: p.value for name, p in getattr(node, "_parameter_overrides", {}).items()}


def declare_config(node: Node, cls: type[C]) -> C:
    """Declare every field of the config dataclass `cls` as a parameter (its default, type and description;
    an int given for a float field is taken as a float) and return `cls` with the node's values. ValueError
    (the node exits 2) for a value of the wrong type or one the dataclass refuses."""
    return cls(**{f.name: declare(node, f.name, f.default, f.description) for f in config_fields(cls)})


def undeclared_parameters(node: Node) -> list[str]:
    """The parameters given to the node that it does not declare (a typo, or a parameter of another node)."""
    return sorted(name for name in parameter_overrides(node) if not node.has_parameter(name))


def warn_undeclared_parameters(node: Node) -> None:
    """One warning line naming every parameter given to the node that it does not declare."""
    if unknown := undeclared_parameters(node):
        node.get_logger().warning(
            f"ignoring parameters {node.get_name()} does not declare: {', '.join(unknown)} (a typo? "
            "docs/nodes.md lists every parameter)"
        )


def declare_image_input(node: Node) -> tuple[type, str]:
    """The camera-image parameters of every node that reads the camera: (its message type, its topic)."""
    what = "a sensor_msgs/CompressedImage (true) or a raw sensor_msgs/Image (false) on image_topic"
    compressed = declare(node, "compressed_image", True, what)
    topic = declare(node, "image_topic", "camera/image_raw/compressed", "camera image topic")
    return (CompressedImage if compressed else Image), topic


def spin_once(node: Node, timeout_sec: float) -> None:
    """rclpy.spin_once for a node's own loops: a Ctrl-C deferred out of rclpy's code (`SigintRecorder`) stops
    the loop here, as KeyboardInterrupt, even where rclpy's handler had not shut the context down yet."""
    if sigint_recorder.received:
        raise KeyboardInterrupt
    rclpy.spin_once(node, timeout_sec=timeout_sec)


def spin_for(node: Node, seconds: float) -> None:
    """Serve the node's callbacks for `seconds` of wall time."""
    end = time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        spin_once(node, min(left, 0.05))


def wait_for_subscriptions(
    node: Node, targets: Sequence[tuple[str, Any, int]], timeout_s: float, settle_s: float
) -> None:
    """Spin until every (name, publisher, count) has `count` matched subscriptions (TimeoutError naming the
    missing ones after timeout_s), then settle_s more: a match seen here may not be complete on the
    subscriber's side yet (a best-effort reader then loses the first message), and the nodes' own topics are
    still matching."""
    deadline = time.monotonic() + timeout_s
    while missing := [(t, p, n) for t, p, n in targets if p.get_subscription_count() < n]:
        if time.monotonic() > deadline:
            counts = ", ".join(f"{t} {p.get_subscription_count()}/{n}" for t, p, n in missing)
            raise TimeoutError(f"subscribers still missing after {timeout_s:.0f} s: {counts}")
        spin_once(node, 0.05)
    spin_for(node, settle_s)


def spin_until_window(node: Node, window: InFlightWindow, room: bool, answers: str) -> float:
    """Spin until the paced source's `window` has room for one more frame (room) or is empty, giving up on
    stalled frames with a warning naming `answers` (the topic that answers); returns the time waited."""
    start = time.monotonic()
    while window.full() if room else len(window) > 0:
        spin_once(node, 0.05)
        if given_up := window.give_up_if_stalled(time.monotonic()):
            node.get_logger().warning(
                f"pacing: no answer on {answers} for {window.timeout_s:g} s; going on without {given_up} "
                f"frames ({window.given_up} so far)"
            )
    return time.monotonic() - start


def final_log(node: Node) -> Callable[[str], None]:
    """A logger for the last words of a node: after Ctrl-C the context is gone and /rosout with it."""
    name = node.get_name()
    return lambda text: print(f"[INFO] [{name}]: {text}", file=sys.stderr, flush=True)


def wants_help(args: Sequence[str]) -> bool:
    """-h/--help before any --ros-args."""
    head = list(args)[1:]
    head = head[: head.index("--ros-args")] if "--ros-args" in head else head
    return "-h" in head or "--help" in head


def print_help(name: str, doc: str | None) -> None:
    print(f"usage: {name} [--ros-args [-p NAME:=VALUE ...] [--params-file FILE] [-r FROM:=TO ...]]\n")
    print((doc or "").strip())
    print("\nParameters and their defaults, topics, services: docs/nodes.md; overrides: config/csr.yaml.")


# The executor returns to Python at least this often even when nothing arrives (rclpy.spin waits forever).
SPIN_WAKEUP_S = 0.5


def spin_until_shutdown(node: Node, executor: SingleThreadedExecutor) -> None:
    """rclpy.spin, but the wait returns every SPIN_WAKEUP_S: a fresh-clone CI run caught a node idle in
    rcl_wait 60 s after SIGINT (its stack dump); the signal's wake-up had been lost, and Python runs a
    pending signal handler (KeyboardInterrupt) only once the main thread is back in Python. A Ctrl-C deferred
    out of rclpy's code (`SigintRecorder`) ends the loop at its next check."""
    executor.add_node(node)
    try:
        while executor.context.ok() and not sigint_recorder.received:
            executor.spin_once(timeout_sec=SPIN_WAKEUP_S)
    finally:
        executor.remove_node(node)


def run_node(
    factory: Callable[[], Node], args: Sequence[str] | None = None, run: Callable[[Node], None] | None = None
) -> int:
    """rclpy.init, build, `run` (default: spin); Ctrl-C and SIGTERM end it cleanly, SIGUSR1 prints the
    stacks of its threads (it goes on). Returns the exit code:
    0, or 2 with a clear message when start-up or `run` fails with ValueError or OSError (FileNotFoundError,
    TimeoutError, ...). A node whose work ends by itself (bag_player) passes its own `run`.
    """
    argv = list(args) if args is not None else sys.argv
    if wants_help(argv):
        module = sys.modules.get(getattr(factory, "__module__", ""), None)
        print_help(Path(argv[0]).stem if argv else "node", getattr(module, "__doc__", ""))
        return 0
    # `kill -USR1 <pid>` prints every thread's stack to stderr: how to see where a node that does not stop is.
    faulthandler.register(signal.SIGUSR1, all_threads=True, chain=False)
    sigint_recorder.install()  # before rclpy.init, whose handler chains to it
    rclpy.init(args=argv)
    node: Node | None = None
    code = 0
    try:
        if sigint_recorder.received:  # deferred inside rclpy.init, perhaps before its handler was there
            raise KeyboardInterrupt
        # The executor exists before the node logs that it is up: a Ctrl-C that lands inside an executor's
        # __init__ leaves it half-built, and its __del__ then prints a traceback.
        executor = SingleThreadedExecutor() if run is None else None
        node = factory()
        warn_undeclared_parameters(node)
        if executor is not None:
            spin_until_shutdown(node, executor)
        else:
            run(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RuntimeError:
        if not sigint_recorder.explains():  # a Ctrl-C in disguise is a clean stop too; any other is an error
            raise
    except (ValueError, OSError) as exc:
        if node is not None:
            node.get_logger().fatal(str(exc))
        else:
            print(f"[FATAL] [{Path(argv[0]).stem if argv else 'node'}]: {exc}", file=sys.stderr, flush=True)
        code = 2
    finally:
        # The node is stopping: a Ctrl-C now (a second one, or a launcher's SIGINT to a node that has just run
        # to its end) must not cut its clean-up short with a traceback.
        with _sigint_ignored():
            if node is not None:
                close = getattr(node, "close", None)
                if callable(close):
                    close()
                guard = getattr(node, "guard", None)  # a CallbackGuard: its counts of dropped messages
                if guard is not None:
                    guard.report()
                node.destroy_node()
            rclpy.try_shutdown()
        sigint_recorder.uninstall()
    return code


def _package_dir(module: Any) -> str:
    return str(Path(module.__file__).resolve().parent) + "/"


# Where a KeyboardInterrupt must not be raised: inside rclpy (a fresh-clone CI run caught one inside
# Task.__init__, whose half-built object's __del__ then printed a traceback) and inside rosidl's message
# classes (pybind11 turned one into 'Unable to convert call argument').
_RCLPY = _package_dir(rclpy)
_OURS = _package_dir(csr_ros)


def lands_in_ros_internals(frame: Any) -> bool:
    """Whether a signal that arrived while `frame` ran came in ROS's own Python code rather than ours: the
    innermost frame from csr_ros, rclpy or a generated interface module (/msg/_, /srv/_, /action/_) decides;
    library code (numpy, the standard library) and code without a file (<string>) belong to whoever called
    it. No such frame: ours."""
    while frame is not None:
        name = frame.f_code.co_filename
        if not name.startswith("<"):
            filename = str(Path(name).resolve())
            if filename.startswith(_OURS):
                return False
            if filename.startswith(_RCLPY) or any(
                f"/{kind}/_" in filename for kind in ("msg", "srv", "action")
            ):
                return True
        frame = frame.f_back
    return False


class SigintRecorder:
    """Ctrl-C as KeyboardInterrupt, remembering that one came, so that a RuntimeError raised meanwhile can be
    told for the interrupt in disguise (`explains`). Installed before rclpy.init, whose SIGINT handler chains
    to it. The first Ctrl-C, when it lands inside rclpy or a message class, raises nothing there: rclpy's
    handler shuts the context down, so rclpy's next call ends the spin (ExternalShutdownException, or an
    RCLError that `explains`), and the spin loops (`spin_until_shutdown`, `spin_once`) stop on `received`.
    A second Ctrl-C always raises."""

    def __init__(self) -> None:
        self.received = False
        self._previous: Any = None

    def install(self) -> None:
        self.received = False
        self._previous = signal.signal(signal.SIGINT, self._handle)

    def uninstall(self) -> None:
        signal.signal(signal.SIGINT, self._previous)

    def explains(self) -> bool:
        """Whether a RuntimeError now is a Ctrl-C: pybind11's 'Unable to convert call argument' when a
        KeyboardInterrupt (now only a second Ctrl-C's) was raised inside a message class's __init__ while
        rclpy built a taken message (a flooded node's Ctrl-C, seen in CI), or RCLError when rclpy's handler
        shut the context down while the executor built its wait set."""
        return self.received or not rclpy.ok()

    def _handle(self, signum: int, frame: Any) -> None:
        first = not self.received
        self.received = True
        if first and lands_in_ros_internals(frame):
            return  # deferred: rclpy's own handler shuts the context down (shutting it here can segfault)
        raise KeyboardInterrupt


sigint_recorder = SigintRecorder()


@contextmanager
def _sigint_ignored() -> Iterator[None]:
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
