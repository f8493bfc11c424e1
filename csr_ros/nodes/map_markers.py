"""map_markers: the scene graphs and the change report as visualization_msgs/MarkerArray on /csr/markers, for
RViz and Foxglove, in frame `map` (the room frame of the graphs' positions and of the camera poses).

Per node with a position a cube (walkthrough, blue) or sphere (unshuffle, orange) with its id as a text label,
the relationship edges as lines, and the objects the change report flags as moved in red with an arrow from
the walkthrough place to the unshuffle place (csr_ros.viz.markers). The latest episode's graphs are shown;
an array goes out at most every `period_s` when something changed, a new episode starts with DELETEALL.
"""

from __future__ import annotations

import math
import sys
from collections import Counter
from collections.abc import Sequence

from csr_msgs.msg import ChangeReport as ChangeReportMsg
from csr_msgs.msg import SceneGraph as SceneGraphMsg
from rclpy.node import Node
from visualization_msgs.msg import MarkerArray

from csr_ros.core.geometry import ROOM_FRAME_ID
from csr_ros.nodes.common import SNAPSHOT_QOS, declare, declare_config, run_node
from csr_ros.nodes.conversions import make_header, stamp_to_ns
from csr_ros.nodes.guard import CallbackGuard
from csr_ros.nodes.marker_conversions import graph_nodes_from_msg, marker_array_to_msg, moves_from_msg
from csr_ros.viz.markers import PHASE_NAMES, GraphNodes, MarkerConfig, Move, build_markers, marker_updates

REPORTS_KEPT = 4  # change reports of this many episodes are kept (one may come before its graphs)


class MapMarkers(Node):
    def __init__(self) -> None:
        super().__init__("map_markers")
        self.config = declare_config(self, MarkerConfig)
        self.frame_id = declare(self, "frame_id", ROOM_FRAME_ID, "frame_id of the markers: the room frame of "
                                "the scene graphs' positions, that of /camera/pose")  # fmt: skip
        period = declare(self, "period_s", 1.0, "publish at most once this often, when something changed "
                         "(s; 0: at every graph or report)")  # fmt: skip
        self.period_s = float(period)
        topic = declare(self, "markers_topic", "csr/markers", "output MarkerArray topic")
        if not (math.isfinite(self.period_s) and self.period_s >= 0):
            raise ValueError(f"period_s must be >= 0, got {self.period_s}")
        if not self.frame_id:
            raise ValueError("frame_id must not be empty")
        self.episode: str | None = None
        self.graphs: dict[int, GraphNodes] = {}
        self.stamp_ns = 0
        self.moves: dict[str, list[Move]] = {}  # episode -> moved pairs of its latest report
        self.shown: set[tuple[str, int]] = set()
        self.restart = True  # the first array clears what a viewer kept of an earlier run
        self.dirty = False
        self.left_out: Counter[str] = Counter()
        self.pub = self.create_publisher(MarkerArray, topic, SNAPSHOT_QOS)
        self.guard = guard = CallbackGuard(self)
        guard.subscribe(SceneGraphMsg, "csr/scene_graph", self.on_graph, SNAPSHOT_QOS)
        guard.subscribe(ChangeReportMsg, "csr/changes", self.on_changes, SNAPSHOT_QOS)
        if self.period_s > 0:
            flush = guard.topic("markers", lambda _: self.flush())
            self.create_timer(self.period_s, lambda: flush(None))
        self.get_logger().info(
            f"csr/scene_graph + csr/changes -> {topic} (frame {self.frame_id}, at most every "
            f"{self.period_s:g} s)"
        )

    def on_graph(self, msg: SceneGraphMsg) -> None:
        phase = int(msg.phase)
        if phase not in PHASE_NAMES:
            self.guard.fail("phase", f"scene graph of {msg.episode_id!r} with phase {phase} ignored")
            return
        try:
            nodes = graph_nodes_from_msg(msg)
        except ValueError as exc:
            self.guard.fail("scene graph rejected", f"scene graph of {msg.episode_id!r} rejected: {exc}")
            return
        if msg.episode_id != self.episode:
            self.episode, self.graphs, self.restart = msg.episode_id, {}, True
        self.graphs[phase] = nodes
        self.stamp_ns = max(self.stamp_ns, stamp_to_ns(msg.header.stamp))
        self.changed()

    def on_changes(self, msg: ChangeReportMsg) -> None:
        self.moves.pop(msg.episode_id, None)
        self.moves[msg.episode_id] = moves_from_msg(msg)
        while len(self.moves) > REPORTS_KEPT:
            del self.moves[next(iter(self.moves))]
        if msg.episode_id == self.episode:
            self.changed()

    def changed(self) -> None:
        self.dirty = True
        if self.period_s == 0:
            self.flush()

    def flush(self) -> None:
        if not self.dirty or self.episode is None:
            return
        result = build_markers(self.graphs, self.moves.get(self.episode, []), self.config)
        for cause, count, what in (
            ("skipped", result.skipped, "nodes with a NaN, infinite or absurd position (or id) not shown"),
            ("dropped nodes", result.dropped_nodes, f"nodes beyond max_markers {self.config.max_markers}"),
            ("dropped edges", result.dropped_edges, f"edges beyond max_edges {self.config.max_edges}"),
            ("dropped arrows", result.dropped_arrows, "moved pairs beyond a quarter of max_markers"),
        ):
            if count and not self.left_out[cause]:
                self.get_logger().warning(
                    f"{what} ({count} in episode {self.episode!r}; only counted from now)"
                )
            self.left_out[cause] += count
        updates = marker_updates(result.markers, self.shown, self.restart)
        self.pub.publish(marker_array_to_msg(updates, make_header(self.stamp_ns, self.frame_id)))
        self.shown = {m.key for m in result.markers}
        self.restart = self.dirty = False


def main(args: Sequence[str] | None = None) -> int:
    return run_node(MapMarkers, args)


if __name__ == "__main__":
    sys.exit(main())
