"""planner: fused state graph + change report -> csr_msgs/RearrangementPlan on /csr/plan.

For each moved object: the actions to reach a state where the unshuffle trajectory saw it, Pickup, the
actions to a state where the walkthrough saw it, Place (core.planner). Where the change report gives the
object's positions, those states are the ones within reach_m of them. Every object also gets the floor
poses to stand at for the Pickup and the Place (map frame, the header's frame_id), also when there is no
grid path (a real camera's trajectory: see core.planner). The csr/plan_to_node service plans
from the start (or the agent's latest state) to any node of either phase. With floor_paths, both plan over
the floor graph (core.state_graph.floor_state_graph): every pose on the floor the agent stood on.
"""

from __future__ import annotations

import inspect
import sys
from collections.abc import Sequence

from csr_msgs.msg import AgentStep
from csr_msgs.msg import ChangeReport as ChangeReportMsg
from csr_msgs.msg import RearrangementPlan as RearrangementPlanMsg
from csr_msgs.msg import StateGraph as StateGraphMsg
from csr_msgs.srv import PlanToNode
from rclpy.node import Node

from csr_ros.core.geometry import ROOM_FRAME_ID
from csr_ros.core.planner import plan_rearrangement
from csr_ros.core.state_graph import StateGraph, floor_state_graph
from csr_ros.core.types import Phase
from csr_ros.nodes.common import RELIABLE_QOS, SNAPSHOT_QOS, declare, run_node
from csr_ros.nodes.conversions import make_header, point_from_msg, pose_from_msg, stamp_to_ns
from csr_ros.nodes.graph_conversions import state_graph_from_msg
from csr_ros.nodes.guard import CallbackGuard
from csr_ros.nodes.report_conversions import rearrangement_plan_to_msg

# The planner's parameters have their defaults in the core: plan_rearrangement's (reach_m: the simulator's
# interaction distance).
REACH_M = inspect.signature(plan_rearrangement).parameters["reach_m"].default
CLEAR_M = inspect.signature(plan_rearrangement).parameters["clear_m"].default
FLOOR_PATHS = inspect.signature(plan_rearrangement).parameters["floor_paths"].default


class Planner(Node):
    def __init__(self) -> None:
        super().__init__("planner")
        self.reach_m = declare(self, "reach_m", REACH_M, "pick up and place from states within this "
                               "horizontal distance of the 3D position, when known (m)")  # fmt: skip
        self.clear_m = declare(self, "clear_m", CLEAR_M, "an object whose place another moved object stands "
                               "within this distance of waits until that one is taken away (m)")  # fmt: skip
        self.floor_paths = declare(self, "floor_paths", FLOOR_PATHS, "plan over every pose of the floor the "
                                   "agent stood on, not only along the trajectories (grid)")  # fmt: skip
        self.fused: dict[str, tuple[int, StateGraph]] = {}
        self.changes: dict[str, ChangeReportMsg] = {}
        self.planned: dict[str, tuple[int, int]] = {}  # episode -> (fused stamp, changes stamp) planned
        self.latest_episode = ""
        self.agent_pose = None
        self.guard = guard = CallbackGuard(self)
        self.pub = self.create_publisher(RearrangementPlanMsg, "csr/plan", SNAPSHOT_QOS)
        guard.subscribe(StateGraphMsg, "csr/state_graph", self.on_state_graph, SNAPSHOT_QOS)
        guard.subscribe(ChangeReportMsg, "csr/changes", self.on_changes, SNAPSHOT_QOS)
        guard.subscribe(AgentStep, "agent/step", self.on_step, RELIABLE_QOS)
        self.create_service(
            PlanToNode, "csr/plan_to_node", guard.service("plan_to_node", self.on_plan_to_node)
        )
        self.get_logger().info("csr/state_graph (fused) + csr/changes -> csr/plan")

    def on_step(self, msg: AgentStep) -> None:
        try:
            self.agent_pose = pose_from_msg(msg.pose)
        except ValueError:
            pass

    def on_state_graph(self, msg: StateGraphMsg) -> None:
        if int(msg.phase) != StateGraphMsg.PHASE_FUSED:
            return
        try:
            graph = state_graph_from_msg(msg)
        except ValueError as exc:
            self.guard.fail(
                "state graph rejected", f"fused state graph of {msg.episode_id!r} rejected: {exc}"
            )
            return
        if self.floor_paths:
            try:
                graph = floor_state_graph(graph)
            except ValueError as exc:
                self.get_logger().warning(
                    f"episode {msg.episode_id!r}: no floor graph ({exc}); planning along the trajectories"
                )
        self.fused[msg.episode_id] = (stamp_to_ns(msg.header.stamp), graph)
        self.latest_episode = msg.episode_id
        self.try_plan(msg.episode_id)

    def on_changes(self, msg: ChangeReportMsg) -> None:
        self.changes[msg.episode_id] = msg
        self.try_plan(msg.episode_id)

    def try_plan(self, episode_id: str) -> None:
        fused, changes = self.fused.get(episode_id), self.changes.get(episode_id)
        if fused is None or changes is None:
            return
        key = (fused[0], stamp_to_ns(changes.header.stamp))
        if self.planned.get(episode_id) == key:
            return
        moved_msgs = [m for m in changes.matches if m.moved]
        moved = [(m.walkthrough_node_id, m.unshuffle_node_id) for m in moved_msgs]
        pickup, place = {}, {}
        for m in moved_msgs:
            if m.positions_valid:
                pickup[m.unshuffle_node_id] = point_from_msg(m.unshuffle_position)
                place[m.walkthrough_node_id] = point_from_msg(m.walkthrough_position)
        try:
            plan = plan_rearrangement(
                fused[1], moved, None, pickup, place, self.reach_m, self.clear_m, floor_paths=False
            )  # the stored graph is the floor graph already when floor_paths
        except ValueError as exc:
            self.guard.fail("cannot plan", f"episode {episode_id!r}: cannot plan: {exc}")
            return
        self.planned[episode_id] = key
        self.pub.publish(rearrangement_plan_to_msg(plan, make_header(key[1], ROOM_FRAME_ID), episode_id))
        self.get_logger().info(
            f"episode {episode_id}: plan for {len(plan.objects)} moved objects, {len(plan.actions)} actions, "
            f"{len(plan.unreachable)} unreachable"
        )

    def on_plan_to_node(
        self, request: PlanToNode.Request, response: PlanToNode.Response
    ) -> PlanToNode.Response:
        episode = request.episode_id or self.latest_episode
        fused = self.fused.get(episode)
        if fused is None:
            response.success, response.message = False, f"no fused state graph for episode {episode!r}"
            return response
        graph = fused[1]
        start = graph.start_state
        if not request.from_start:
            start = graph.find_state(self.agent_pose) if self.agent_pose is not None else None
            if start is None:
                response.success, response.message = False, "the agent's latest pose is not a known state"
                return response
        try:
            goals = graph.states_seeing(int(request.node_id), Phase(int(request.phase)))
            result = graph.shortest_path_states(start, goals) if goals else None
        except ValueError as exc:
            response.success, response.message = False, str(exc)
            return response
        if result is None:
            response.success = False
            response.message = f"node {request.node_id} was never seen in phase {request.phase}, or no path"
            return response
        actions, states = result
        target = states[-1] if states else start
        response.success, response.start_state, response.target_state = True, int(start), int(target)
        response.actions = list(actions)
        return response


def main(args: Sequence[str] | None = None) -> int:
    return run_node(Planner, args)


if __name__ == "__main__":
    sys.exit(main())
