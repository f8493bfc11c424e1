"""change_detector: walkthrough vs unshuffle scene graphs -> csr_msgs/ChangeReport on /csr/changes.

It keeps the latest scene graph snapshot of every (episode, phase). When an unshuffle phase ends (its
end_of_phase AgentStep) it waits for the unshuffle snapshot of that stamp, compares it with the episode's
walkthrough graph and publishes the report; the csr/detect_changes service does the same on demand. The
walkthrough graph can also come from a file (walkthrough_graph_path): "come back tomorrow and say what moved".
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from csr_msgs.msg import AgentStep
from csr_msgs.msg import ChangeReport as ChangeReportMsg
from csr_msgs.msg import SceneGraph as SceneGraphMsg
from rclpy.node import Node
from std_srvs.srv import Trigger

from csr_ros.core.change_detection import ChangeConfig, detect_changes
from csr_ros.core.phase_map import load_phase_map
from csr_ros.core.scene_graph import SceneGraph
from csr_ros.core.types import Phase
from csr_ros.nodes.common import RELIABLE_QOS, SNAPSHOT_QOS, declare, declare_config, run_node
from csr_ros.nodes.conversions import make_header, stamp_to_ns
from csr_ros.nodes.graph_conversions import scene_graph_from_msg
from csr_ros.nodes.guard import CallbackGuard
from csr_ros.nodes.report_conversions import change_report_to_msg

WALKTHROUGH, UNSHUFFLE = int(Phase.WALKTHROUGH), int(Phase.UNSHUFFLE)


class ChangeDetector(Node):
    def __init__(self) -> None:
        super().__init__("change_detector")
        self.config = declare_config(self, ChangeConfig)
        self.geometry = self.config.geometry()
        path = declare(self, "walkthrough_graph_path", "", "saved walkthrough graph used for every episode "
                       "instead of the live one ('' = live)")  # fmt: skip
        self.graphs: dict[tuple[str, int], tuple[int, SceneGraph]] = {}  # -> (stamp, graph)
        self.waiting: dict[str, int] = {}  # episode -> end-of-unshuffle stamp not yet reported
        self.latest_episode = ""
        self.file_walkthrough: SceneGraph | None = None
        self.guard = guard = CallbackGuard(self)
        if path:
            phase_map, _ = load_phase_map(path)
            if phase_map.scene_graph is None or phase_map.phase != Phase.WALKTHROUGH:
                raise ValueError(f"{path} holds no walkthrough scene graph")
            self.file_walkthrough = phase_map.scene_graph
            self.get_logger().info(f"walkthrough graph from {path}: {phase_map.scene_graph.num_nodes} nodes")
        self.pub = self.create_publisher(ChangeReportMsg, "csr/changes", SNAPSHOT_QOS)
        guard.subscribe(SceneGraphMsg, "csr/scene_graph", self.on_graph, SNAPSHOT_QOS)
        guard.subscribe(AgentStep, "agent/step", self.on_step, RELIABLE_QOS)
        self.create_service(Trigger, "csr/detect_changes", guard.service("detect_changes", self.on_trigger))
        self.get_logger().info(
            f"csr/scene_graph -> csr/changes (object match > {self.config.object_match_threshold}, "
            f"moved < {self.config.moved_threshold}, geometric rule {'on' if self.geometry else 'off'})"
        )

    def on_graph(self, msg: SceneGraphMsg) -> None:
        try:
            graph = scene_graph_from_msg(msg)
        except ValueError as exc:
            self.guard.fail(
                "scene graph rejected", f"scene graph of {msg.episode_id!r} phase {msg.phase} rejected: {exc}"
            )
            return
        self.graphs[(msg.episode_id, int(msg.phase))] = (stamp_to_ns(msg.header.stamp), graph)
        self.latest_episode = msg.episode_id or self.latest_episode
        self.check(msg.episode_id)

    def on_step(self, msg: AgentStep) -> None:
        if msg.end_of_phase and int(msg.phase) == UNSHUFFLE:
            self.waiting[msg.episode_id] = stamp_to_ns(msg.header.stamp)
            self.check(msg.episode_id)

    def check(self, episode_id: str) -> None:
        end = self.waiting.get(episode_id)
        unshuffle = self.graphs.get((episode_id, UNSHUFFLE))
        if end is None or unshuffle is None or unshuffle[0] < end:
            return  # the graph builder has not merged the last frame yet
        message = self.report(episode_id)
        if message is not None:
            self.get_logger().warning(message)

    def report(self, episode_id: str) -> str | None:
        """Compare and publish; returns why it could not, or None."""
        unshuffle = self.graphs.get((episode_id, UNSHUFFLE))
        walkthrough = self.graphs.get((episode_id, WALKTHROUGH))
        w_graph = (
            self.file_walkthrough if self.file_walkthrough is not None else (walkthrough or (0, None))[1]
        )
        if unshuffle is None or w_graph is None:
            return f"episode {episode_id!r}: need both a walkthrough and an unshuffle graph"
        try:
            report = detect_changes(
                w_graph, unshuffle[1], self.config.object_match_threshold, self.config.moved_threshold,
                geometry=self.geometry,
            )  # fmt: skip
        except ValueError as exc:
            return f"episode {episode_id!r}: {exc}"
        header = make_header(unshuffle[0])
        self.pub.publish(
            change_report_to_msg(report, header, episode_id, w_graph.revision, unshuffle[1].revision)
        )
        self.waiting.pop(episode_id, None)
        self.get_logger().info(
            f"episode {episode_id} ({report.method}): {len(report.matches)} objects matched, "
            f"{len(report.moved)} moved "
            f"({[m.walkthrough_node for m in report.moved]}), {len(report.unmatched_walkthrough)} + "
            f"{len(report.unmatched_unshuffle)} unmatched"
        )
        return None

    def on_trigger(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        problem = self.report(self.latest_episode)
        response.success = problem is None
        response.message = problem or f"published the change report of episode {self.latest_episode!r}"
        return response


def main(args: Sequence[str] | None = None) -> int:
    return run_node(ChangeDetector, args)


if __name__ == "__main__":
    sys.exit(main())
