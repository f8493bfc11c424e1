"""sim_robot: the simulator as the robot, closed loop through the node graph.

It runs one rearrangement episode: each exploration phase's (open-loop) trajectory is rendered, then
published at `rate_hz` like a camera would (camera frames, depth, the camera pose, the CameraInfo of the
simulator's pinhole camera, agent steps and ground-truth boxes, on the topics and with the types of a
recorded bag, all of one frame with one stamp;
depth as compressedDepth PNG, or 16UC1 with `depth_format` raw; with `max_in_flight` > 0 it also waits for
the pipeline's graph updates, which a simulator can and a camera cannot); then it waits for the planner's
plan, executes it in the simulator closed loop (replanning when an action fails: the evaluation suite's
`execute_plan`) and reports the RoomR metrics.

To find what Pickup and Place refer to, it listens to the pipeline like any robot would: the detections,
the local graphs (each box's object feature) and the graph updates of every frame it sent (which box became
which global node), the walkthrough scene graph (what each moved object looks like where it belongs: a box
unlike it is no Pickup target) and the fused state graph.

    sim_robot --ros-args -p room_seed:=201000 -p result_path:=/tmp/result.json
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from csr_msgs.msg import AgentStep, DetectionArray, GraphUpdate
from csr_msgs.msg import LocalGraph as LocalGraphMsg
from csr_msgs.msg import RearrangementPlan as RearrangementPlanMsg
from csr_msgs.msg import SceneGraph as SceneGraphMsg
from csr_msgs.msg import StateGraph as StateGraphMsg
from geometry_msgs.msg import PoseStamped
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from std_msgs.msg import Header

from csr_ros.bag import encoding
from csr_ros.bag.episode_bag import camera_matrix
from csr_ros.core.geometry import ROOM_FRAME_ID, Lifted
from csr_ros.core.local_graph import normalize_rows
from csr_ros.core.types import Phase
from csr_ros.nodes.common import (
    RELIABLE_QOS,
    SNAPSHOT_QOS,
    declare,
    run_node,
    spin_for,
    spin_once,
    spin_until_window,
    wait_for_subscriptions,
)
from csr_ros.nodes.conversions import (
    boxes_from_msg,
    camera_pose_to_msg,
    detections_to_msg,
    lifted_from_msg,
    make_header,
    point_from_msg,
    pose_to_msg,
    read_float_array,
    stamp_to_ns,
)
from csr_ros.nodes.graph_conversions import scene_graph_from_msg, state_graph_from_msg
from csr_ros.nodes.pacing import InFlightWindow
from csr_ros.sim.types import Observation

PHASE_NAMES = {Phase.WALKTHROUGH: "walkthrough", Phase.UNSHUFFLE: "unshuffle"}
# zlib level of the live depth PNG: ~1.5 ms a frame instead of ~40 ms at the recorder's 9, ~25% more bytes.
LIVE_DEPTH_PNG_COMPRESSION = 3


def camera_info(header: Header, width: int, height: int, fov_deg: float) -> CameraInfo:
    """The CameraInfo of the simulator's ideal pinhole camera (no distortion), as a recorded bag has it."""
    k = camera_matrix(width, height, fov_deg)
    return CameraInfo(
        header=header, height=height, width=width, distortion_model="plumb_bob", d=[0.0] * 5,
        k=k.reshape(-1).tolist(), r=np.eye(3).reshape(-1).tolist(),
        p=np.hstack([k, np.zeros((3, 1))]).reshape(-1).tolist(),
    )  # fmt: skip


class SimRobot(Node):
    """One episode in the simulator, published live; then the plan, executed."""

    def __init__(self) -> None:
        super().__init__("sim_robot")
        self.room_seed = int(declare(self, "room_seed", 201000, "room (and episode) seed of the episode"))
        self.trajectory = declare(self, "trajectory", "coverage", "exploration: 'coverage' or 'heuristic'")
        self.steps = int(declare(self, "steps", 150, "actions per exploration phase"))
        self.rate_hz = float(declare(self, "rate_hz", 5.0, "frames per second published while exploring"))
        self.image_subscribers = int(
            declare(
                self,
                "image_subscribers",
                2,
                "before the first frame, wait for this many image subscribers (detector, encoder)",
            )
        )
        self.step_subscribers = int(
            declare(
                self,
                "step_subscribers",
                3,
                "and this many agent-step subscribers (graph_builder, change_detector, planner)",
            )
        )
        self.settle_s = float(declare(self, "settle_s", 2.0, "then wait this long (discovery settles)"))
        self.wait_timeout_s = float(declare(self, "wait_timeout_s", 60.0, "give up waiting for subscribers"))
        self.plan_timeout_s = float(
            declare(self, "plan_timeout_s", 120.0, "give up waiting for the plan after the unshuffle phase")
        )
        self.max_actions = int(declare(self, "max_actions", 500, "action budget of the plan execution"))
        in_flight = "0: publish at rate_hz whatever the pipeline does (a camera); N: also wait until "
        in_flight += "at most N frames have no graph update yet"
        max_in_flight = int(declare(self, "max_in_flight", 0, in_flight))
        give_up = "with max_in_flight: go on without a graph update after this long"
        pace_timeout_s = float(declare(self, "pace_timeout_s", 30.0, give_up))
        self.result_path = declare(self, "result_path", "", "write the episode's result here as JSON")
        depth_form = "depth as 'png' (camera/depth/image_raw/compressedDepth, 16UC1 compressedDepth png) or "
        depth_form += "'raw' (camera/depth/image_raw, 16UC1 mm)"
        self.depth_format = declare(self, "depth_format", "png", depth_form)
        if self.depth_format not in ("png", "raw"):
            raise ValueError(f"depth_format must be 'png' or 'raw', got {self.depth_format!r}")
        if self.trajectory not in ("coverage", "heuristic"):
            raise ValueError(f"trajectory must be 'coverage' or 'heuristic', got {self.trajectory!r}")
        if self.steps < 1 or not self.rate_hz > 0 or self.max_actions < 0 or max_in_flight < 0:
            raise ValueError("steps must be >= 1, rate_hz > 0, max_actions >= 0 and max_in_flight >= 0")
        self.window = InFlightWindow(max_in_flight, pace_timeout_s) if max_in_flight > 0 else None
        from csr_ros.sim.env import RearrangementEnv
        from csr_ros.sim.episode import make_episode
        from csr_ros.sim.record import episode_id_of

        self.episode = make_episode(self.room_seed)
        self.episode_id = episode_id_of(self.room_seed)
        self.env = RearrangementEnv()
        self.image_pub = self.create_publisher(CompressedImage, "camera/image_raw/compressed", RELIABLE_QOS)
        if self.depth_format == "png":
            self.depth_pub = self.create_publisher(
                CompressedImage, "camera/depth/image_raw/compressedDepth", RELIABLE_QOS
            )
        else:
            self.depth_pub = self.create_publisher(Image, "camera/depth/image_raw", RELIABLE_QOS)
        self.camera_pose_pub = self.create_publisher(PoseStamped, "camera/pose", RELIABLE_QOS)
        self.camera_info_pub = self.create_publisher(CameraInfo, "camera/camera_info", RELIABLE_QOS)
        self.step_pub = self.create_publisher(AgentStep, "agent/step", RELIABLE_QOS)
        self.gt_pub = self.create_publisher(DetectionArray, "csr/gt/detections", RELIABLE_QOS)
        self.create_subscription(DetectionArray, "csr/detections", self.on_detections, RELIABLE_QOS)
        self.create_subscription(LocalGraphMsg, "csr/local_graph", self.on_local_graph, RELIABLE_QOS)
        self.create_subscription(GraphUpdate, "csr/graph_updates", self.on_update, RELIABLE_QOS)
        self.create_subscription(SceneGraphMsg, "csr/scene_graph", self.on_scene_graph, SNAPSHOT_QOS)
        self.create_subscription(StateGraphMsg, "csr/state_graph", self.on_state_graph, SNAPSHOT_QOS)
        self.create_subscription(RearrangementPlanMsg, "csr/plan", self.on_plan, SNAPSHOT_QOS)
        self.poses: dict[int, tuple[Phase, Any]] = {}  # stamp -> (phase, pose) of every frame sent
        self.detections: dict[int, np.ndarray] = {}  # stamp -> boxes the pipeline used
        self.lifted: dict[int, Lifted | None] = {}  # stamp -> those boxes' 3D grounding
        self.updates: dict[int, np.ndarray] = {}  # stamp -> global node of each box
        self.object_features: dict[int, np.ndarray] = {}  # stamp -> each box's object feature
        self.walkthrough_graph: Any = None  # the latest valid walkthrough SceneGraph of this run
        self.rejected_scene_graphs = 0
        self.run_start_ns = 2**63  # nothing is accepted before this run has started
        self.fused: StateGraphMsg | None = None
        self.fused_graph: Any = None  # self.fused, validated
        self.rejected = 0  # fused state graphs refused
        self.plan: RearrangementPlanMsg | None = None
        self.result: dict[str, Any] = {}
        self.unshuffle_start_ns = 2**63  # nothing is accepted before the unshuffle has started
        self.get_logger().info(
            f"room {self.room_seed} ({self.episode.split}), {len(self.episode.moved)} moved "
            f"{list(self.episode.moved)}; {self.trajectory} exploration of {self.steps} steps at "
            f"{self.rate_hz:g} Hz"
        )

    # ------------------------------------------------------------------------------------ callbacks

    def on_detections(self, msg: DetectionArray) -> None:
        stamp = stamp_to_ns(msg.header.stamp)
        if stamp not in self.poses:  # not a frame this robot sent: nothing to keep (and no unbounded store)
            return
        self.detections[stamp] = boxes_from_msg(msg)
        try:
            self.lifted[stamp] = lifted_from_msg(msg)
        except ValueError:
            self.lifted[stamp] = None  # a NaN 3D field: the boxes are kept without their positions

    def on_local_graph(self, msg: LocalGraphMsg) -> None:
        stamp = stamp_to_ns(msg.header.stamp)
        if stamp not in self.poses:
            return
        n, dim = len(msg.detections.detections), int(msg.object_feature_dim)
        try:
            values = read_float_array(msg.object_features, "object_features")
            if dim >= 1 and values.size == n * dim:
                # unit rows, as the encoder publishes them: a crafted scale must not sort a box first
                self.object_features[stamp] = normalize_rows(values.reshape(n, dim), "object_features")
        except ValueError:
            pass  # not a float array, NaN or a zero row: no appearance check for this frame's boxes

    def on_scene_graph(self, msg: SceneGraphMsg) -> None:
        if (
            msg.episode_id != self.episode_id
            or msg.phase != AgentStep.PHASE_WALKTHROUGH
            or stamp_to_ns(msg.header.stamp) < self.run_start_ns
        ):
            return
        try:
            self.walkthrough_graph = scene_graph_from_msg(msg)  # the latest valid one of this run
        except ValueError as exc:
            self.rejected_scene_graphs += 1
            self.get_logger().warning(
                f"refusing a walkthrough scene graph ({self.rejected_scene_graphs} so far): {exc}"
            )

    def on_update(self, msg: GraphUpdate) -> None:
        if msg.episode_id == self.episode_id:
            stamp = stamp_to_ns(msg.header.stamp)
            if stamp in self.poses:
                self.updates[stamp] = np.asarray(msg.assignment, np.int64)
            if self.window is not None:
                self.window.acknowledge(stamp, time.monotonic())

    def on_state_graph(self, msg: StateGraphMsg) -> None:
        # Snapshots are latched: one from an earlier run of this episode predates this unshuffle.
        if (
            msg.episode_id == self.episode_id
            and msg.phase == StateGraphMsg.PHASE_FUSED
            and stamp_to_ns(msg.header.stamp) >= self.unshuffle_start_ns
        ):
            try:
                self.fused_graph = state_graph_from_msg(msg)
            except ValueError as exc:  # a hostile or broken peer: keep waiting for a valid one
                self.rejected += 1
                self.get_logger().warning(f"refusing a fused state graph ({self.rejected} so far): {exc}")
                return
            self.fused = msg

    def on_plan(self, msg: RearrangementPlanMsg) -> None:
        if msg.episode_id == self.episode_id and stamp_to_ns(msg.header.stamp) >= self.unshuffle_start_ns:
            self.plan = msg

    # ------------------------------------------------------------------------------------- the run

    def publish(self, phase: Phase, obs: Observation, stamp_ns: int, end_of_phase: bool) -> None:
        header = make_header(stamp_ns, "camera")
        jpeg = encoding.encode_jpeg(obs.rgb)
        h, w = obs.rgb.shape[:2]
        # CameraInfo, depth and pose before the image, as in a recorded bag: a node that waits for all of a
        # stamp has them by the time the image arrives.
        self.camera_info_pub.publish(camera_info(header, w, h, self.env.fov_deg))
        if obs.depth is not None:
            if self.depth_format == "png":
                depth_msg = CompressedImage(
                    header=header,
                    format=encoding.COMPRESSED_DEPTH_FORMAT,
                    data=encoding.encode_compressed_depth(obs.depth, LIVE_DEPTH_PNG_COMPRESSION).tobytes(),
                )
            else:
                mm = encoding.depth_to_mm(obs.depth)
                depth_msg = Image(
                    header=header, height=h, width=w, encoding=encoding.DEPTH_ENCODING, is_bigendian=0,
                    step=2 * w, data=mm.astype("<u2").tobytes(),
                )  # fmt: skip
            self.depth_pub.publish(depth_msg)
        if obs.camera_pose is not None:
            pose_msg = PoseStamped(
                header=make_header(stamp_ns, ROOM_FRAME_ID), pose=camera_pose_to_msg(obs.camera_pose)
            )
            self.camera_pose_pub.publish(pose_msg)
        self.image_pub.publish(
            CompressedImage(header=header, format=encoding.JPEG_FORMAT, data=jpeg.tobytes())
        )
        self.gt_pub.publish(
            detections_to_msg(
                obs.boxes, header, w, h, instance_ids=obs.instance_ids, pickupable=obs.pickupable
            )
        )
        self.step_pub.publish(
            AgentStep(
                header=make_header(stamp_ns),
                episode_id=self.episode_id,
                phase=int(phase),
                step_index=int(obs.step),
                action=obs.action,
                action_success=bool(obs.action_success),
                pose=pose_to_msg(obs.pose),
                end_of_phase=end_of_phase,
            )
        )
        self.poses[stamp_ns] = (phase, obs.pose)

    def explore(self, phase: Phase, t0_ns: int) -> int:
        """Plan the phase's trajectory, then act and publish each frame at rate_hz; returns the next stamp."""
        from csr_ros.sim.record import simulate_phase

        # simulate_phase renders the whole (open-loop) trajectory; publishing paces it like a camera would.
        observations, _ = simulate_phase(self.env, self.episode, phase, self.trajectory, self.steps, False)
        period = 1.0 / self.rate_hz
        start = time.monotonic()
        waited = 0.0
        for k, obs in enumerate(observations):
            if self.window is not None:
                paused = self.wait_for_pipeline(room=True)
                start += paused  # the camera's clock stops meanwhile
                waited += paused
            while (delay := start + k * period - time.monotonic()) > 0:
                spin_once(self, min(delay, 0.05))
            stamp = t0_ns + k * int(period * 1e9)
            self.publish(phase, obs, stamp, k == len(observations) - 1)
            if self.window is not None:
                self.window.sent(stamp, time.monotonic())
        paced = ""
        if self.window is not None:
            waited += self.wait_for_pipeline(room=False)
            given_up = self.window.given_up
            paced = f"; waited {waited:.1f} s for the pipeline ({given_up} frames given up so far)"
        self.get_logger().info(f"{PHASE_NAMES[phase]}: {len(observations)} frames published{paced}")
        self.last_pose = observations[-1].pose
        return t0_ns + len(observations) * int(period * 1e9)

    def wait_for_pipeline(self, room: bool) -> float:
        """Spin until at most max_in_flight - 1 frames (room) or none await their graph update; returns the
        time waited."""
        assert self.window is not None
        return spin_until_window(self, self.window, room, "csr/graph_updates")

    def run(self) -> None:
        from csr_ros.pipeline import pickup_references
        from csr_ros.sim.execute import RefusedViews, ViewIndex, add_fallback_views, add_views, execute_plan
        from csr_ros.sim.metrics import episode_metrics

        targets = [
            (p.topic_name, p, n)
            for p, n in ((self.image_pub, self.image_subscribers), (self.step_pub, self.step_subscribers))
        ]
        wait_for_subscriptions(self, targets, self.wait_timeout_s, self.settle_s)
        t0 = self.run_start_ns = time.time_ns()
        stamp = self.explore(Phase.WALKTHROUGH, t0)
        self.unshuffle_start_ns = stamp + 1_000_000_000
        self.explore(Phase.UNSHUFFLE, self.unshuffle_start_ns)
        deadline = time.monotonic() + self.plan_timeout_s
        while self.plan is None or self.fused is None:
            if time.monotonic() > deadline:
                raise TimeoutError(f"no plan for {self.episode_id} within {self.plan_timeout_s:.0f} s")
            spin_once(self, 0.05)
        spin_for(self, 0.5)  # the last graph updates
        fused = self.fused_graph
        # The plan's 3D goals (from the change report's positions), as the in-process evaluation uses them.
        pickup = {o.unshuffle_node_id: point_from_msg(o.pickup_position)
                  for o in self.plan.objects if o.pickup_position_valid}  # fmt: skip
        place = {o.walkthrough_node_id: point_from_msg(o.place_position)
                 for o in self.plan.objects if o.place_position_valid}  # fmt: skip
        # Every planned object: the executor replans from the agent's pose, so one the plan could not reach
        # from its start may still be reachable from where the agent is.
        pairs = [(o.walkthrough_node_id, o.unshuffle_node_id) for o in self.plan.objects]
        if self.walkthrough_graph is None:
            self.get_logger().warning(
                "no walkthrough scene graph: Pickup targets are not checked by appearance"
            )
        references = pickup_references(pairs, self.walkthrough_graph)
        with_features = sum(stamp in self.object_features for stamp in self.poses)
        self.get_logger().info(
            f"Pickup targets checked against the walkthrough appearance of {len(references)} of "
            f"{len(pairs)} objects ({with_features} of {len(self.poses)} frames with box features)"
        )
        boxes: dict[Phase, ViewIndex] = {Phase.WALKTHROUGH: {}, Phase.UNSHUFFLE: {}}
        similarities: dict[tuple[int, int], float] = {}
        refused: RefusedViews = {}
        for stamp_ns, (phase, pose) in self.poses.items():
            det, assignment = self.detections.get(stamp_ns), self.updates.get(stamp_ns)
            if det is not None and assignment is not None and len(det) == len(assignment):
                nodes = pickup if phase == Phase.UNSHUFFLE else place
                add_views(boxes[phase], fused, pose, assignment, det, self.lifted.get(stamp_ns), nodes,
                          features=self.object_features.get(stamp_ns),
                          references=references if phase == Phase.UNSHUFFLE else None,
                          similarities=similarities, refused=refused)  # fmt: skip
        fallback = add_fallback_views(boxes[Phase.UNSHUFFLE], refused, similarities)
        if fallback:
            self.get_logger().info(
                f"no box of unshuffle node(s) {fallback} passed the appearance check: Pickup tries the most "
                "alike of each"
            )
        reachable = sum(o.reachable for o in self.plan.objects)
        self.get_logger().info(
            f"plan: {len(self.plan.objects)} objects ({reachable} reachable), {len(self.plan.actions)} "
            "actions; executing from the end of the unshuffle"
        )
        self.env.reset(self.episode, Phase.UNSHUFFLE)
        self.env.set_agent_pose(self.last_pose)
        execution = execute_plan(
            self.env, fused, pairs, boxes[Phase.UNSHUFFLE], boxes[Phase.WALKTHROUGH], self.max_actions,
            pickup_positions=pickup, place_positions=place, pickup_similarities=similarities,
        )  # fmt: skip
        m = episode_metrics(
            self.episode.poses(Phase.WALKTHROUGH),
            self.episode.poses(Phase.UNSHUFFLE),
            self.env.current_object_poses(),
        )
        self.result = {
            "room_seed": self.room_seed,
            "episode_id": self.episode_id,
            "moved": list(self.episode.moved),
            "frames_sent": len(self.poses),
            "graph_updates": len(self.updates),
            "plan_objects": len(self.plan.objects),
            "actions": execution.actions,
            "failed_actions": execution.failed_actions,
            "picked": execution.picked,
            "placed": execution.placed,
            "floor_paths": execution.floor_paths,
            "success": bool(m.success),
            "fixed_strict": m.fixed_strict,
            "misplaced": m.misplaced,
            "energy": m.energy_fraction,
            "start_misplaced": m.num_start_misplaced,
            "end_misplaced": m.num_end_misplaced,
        }
        self.get_logger().info(
            f"executed {execution.actions} actions ({execution.failed_actions} failed, {execution.picked} "
            f"picked, {execution.placed} placed): Success {int(m.success)}, "
            f"%FixedStrict {100 * m.fixed_strict:.0f}, %Misplaced {100 * m.misplaced:.0f}, "
            f"%E {100 * m.energy_fraction:.0f}"
            + ("" if execution.floor_paths else "; walked along the trajectories (no floor graph)")
        )
        if self.result_path:
            from csr_ros.bag.episode_bag import write_json_atomic

            write_json_atomic(Path(self.result_path), self.result)

    def destroy_node(self) -> None:
        self.env.close()
        super().destroy_node()


def run_episode(node: SimRobot) -> None:
    node.run()
    spin_for(node, 0.5)


def main(args: Sequence[str] | None = None) -> int:
    return run_node(SimRobot, args, run=run_episode)


if __name__ == "__main__":
    sys.exit(main())
