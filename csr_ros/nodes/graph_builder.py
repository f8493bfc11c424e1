"""graph_builder: local graphs + agent steps -> one global CSR and one state graph per (episode, phase).

Each AgentStep waits (at most pair_timeout_s) for the LocalGraph with its stamp; the pair goes through
`PhaseMap.add_frame` (M_CSR update + state graph). A step whose local graph never comes still moves the
agent in the state graph. With autosave on, the slot is written to disk before its update is published, so
every update a subscriber has seen survives a crash: a restarted graph_builder loads the autosaves and skips
the steps it already applied.

Publishes /csr/graph_updates every frame, /csr/scene_graph and /csr/state_graph snapshots (throttled, and
always at the end of a phase), and the fused state graph (phase 255) when an unshuffle phase ends.
Services: csr/get_scene_graph, csr/save_scene_graph, csr/load_scene_graph.
"""

from __future__ import annotations

import os
import re
import sys
import time
from collections import deque
from collections.abc import Sequence
from pathlib import Path

from csr_msgs.msg import AgentStep, GraphUpdate
from csr_msgs.msg import LocalGraph as LocalGraphMsg
from csr_msgs.msg import SceneGraph as SceneGraphMsg
from csr_msgs.msg import StateGraph as StateGraphMsg
from csr_msgs.srv import GetSceneGraph, LoadSceneGraph, SaveSceneGraph
from rclpy.node import Node
from std_msgs.msg import Header

from csr_ros.core.persistence import GraphFileError
from csr_ros.core.phase_map import MapConfig, PhaseMap, load_phase_map, save_phase_map
from csr_ros.core.state_graph import fuse_state_graphs
from csr_ros.core.types import Phase
from csr_ros.nodes.common import RELIABLE_QOS, SNAPSHOT_QOS, declare, declare_config, final_log, run_node
from csr_ros.nodes.conversions import local_graph_from_msg, make_header, pose_from_msg, stamp_to_ns
from csr_ros.nodes.graph_conversions import graph_update_to_msg, scene_graph_to_msg, state_graph_to_msg

Slot = tuple[str, int]  # (episode_id, phase)


def slot_file_name(episode_id: str, phase: int) -> str:
    """Autosave file of a slot: the episode id made file-safe, then the phase name."""
    safe = re.sub(r"[^A-Za-z0-9_.-]", "_", episode_id) or "_"
    return f"{safe}.{Phase(phase).name.lower()}.npz"


class GraphBuilder(Node):
    def __init__(self) -> None:
        super().__init__("graph_builder")
        self.config = declare_config(self, MapConfig)  # validated: a bad option fails now, not at a frame
        local_topic = declare(self, "local_graph_topic", "csr/local_graph", "input LocalGraph topic")
        step_topic = declare(self, "agent_step_topic", "agent/step", "input AgentStep topic")
        self.snapshot_period_s = float(
            declare(self, "snapshot_period_s", 1.0, "at most one scene/state graph snapshot per slot "
                    "this often (0: every frame)"))  # fmt: skip
        self.pair_timeout_s = float(declare(self, "pair_timeout_s", 10.0, "how long a step waits for its "
                                            "local graph before it is applied without one"))  # fmt: skip
        autosave = declare(self, "autosave_dir", "", "directory of per-slot autosaves ('' = off); loaded "
                           "again on start")  # fmt: skip
        self.save_dir = declare(self, "save_dir", "", "default directory of csr/save_scene_graph ('' = cwd)")
        self.autosave_dir = Path(autosave) if autosave else None
        self.slots: dict[Slot, PhaseMap] = {}
        self.slot_stamp: dict[Slot, int] = {}
        self.last_snapshot: dict[Slot, float] = {}
        self.latest_episode = ""
        self.pending_steps: deque[tuple[float, AgentStep]] = deque()
        self.locals: dict[int, tuple[float, LocalGraphMsg]] = {}
        self.counts = {"frames": 0, "without_local_graph": 0, "already_applied": 0, "orphan_local_graphs": 0,
                       "rejected": 0}  # fmt: skip
        self.update_pub = self.create_publisher(GraphUpdate, "csr/graph_updates", RELIABLE_QOS)
        self.scene_pub = self.create_publisher(SceneGraphMsg, "csr/scene_graph", SNAPSHOT_QOS)
        self.state_pub = self.create_publisher(StateGraphMsg, "csr/state_graph", SNAPSHOT_QOS)
        self.create_subscription(LocalGraphMsg, local_topic, self.on_local_graph, RELIABLE_QOS)
        self.create_subscription(AgentStep, step_topic, self.on_step, RELIABLE_QOS)
        self.create_service(GetSceneGraph, "csr/get_scene_graph", self.get_graph)
        self.create_service(SaveSceneGraph, "csr/save_scene_graph", self.save_graph)
        self.create_service(LoadSceneGraph, "csr/load_scene_graph", self.load_graph)
        self.create_timer(0.1, self.drain)
        self.create_timer(10.0, self.report)
        if self.autosave_dir is not None:
            self.autosave_dir.mkdir(parents=True, exist_ok=True)
            self.resume()
        self.get_logger().info(
            f"{local_topic} + {step_topic} -> csr/graph_updates, csr/scene_graph, csr/state_graph "
            f"(threshold {self.config.match_threshold}, {self.config.averaging}, "
            f"{'3D-gated' if self.config.use_geometry else 'appearance-only'} matching, autosave "
            f"{self.autosave_dir or 'off'})"
        )

    # ------------------------------------------------------------------------------------- inputs
    def on_step(self, msg: AgentStep) -> None:
        self.pending_steps.append((time.monotonic(), msg))
        self.drain()

    def on_local_graph(self, msg: LocalGraphMsg) -> None:
        self.locals[stamp_to_ns(msg.header.stamp)] = (time.monotonic(), msg)
        self.drain()

    def drain(self) -> None:
        """Apply waiting steps in arrival order, each with its local graph or after the timeout without."""
        now = time.monotonic()
        while self.pending_steps:
            arrived, step = self.pending_steps[0]
            stamp = stamp_to_ns(step.header.stamp)
            local = self.locals.pop(stamp, None)
            # The encoder publishes in stamp order: once a later local graph is here, this one was dropped.
            overtaken = local is None and any(s > stamp for s in self.locals)
            if local is None and not overtaken and now - arrived < self.pair_timeout_s:
                break
            self.pending_steps.popleft()
            self.apply(step, local[1] if local else None)
        # A local graph nobody stepped to (no AgentStep with its stamp) cannot be placed in a trajectory.
        for stamp in [s for s, (t, _) in self.locals.items() if now - t > self.pair_timeout_s]:
            del self.locals[stamp]
            self.counts["orphan_local_graphs"] += 1
            self.get_logger().warning(f"local graph at {stamp} ns had no agent step; dropped")

    # ------------------------------------------------------------------------------------- update
    def apply(self, step: AgentStep, local_msg: LocalGraphMsg | None) -> None:
        key: Slot = (step.episode_id, int(step.phase))
        try:
            phase = Phase(int(step.phase))
            pose = pose_from_msg(step.pose)
            if local_msg is not None:
                local_msg.step_index = int(step.step_index)  # the encoder does not know the step
            local = local_graph_from_msg(local_msg) if local_msg is not None else None
        except ValueError as exc:
            self.counts["rejected"] += 1
            self.get_logger().error(
                f"step {step.step_index} of {key}: rejected ({exc}); the graph is unchanged"
            )
            return
        slot = self.slots.get(key)
        if slot is None:
            slot = self.slots[key] = PhaseMap.create(phase, self.config)
        if int(step.step_index) <= slot.last_step:
            self.counts["already_applied"] += 1
            return
        if step.step_index == 0 and slot.frames and slot.last_step >= 0:
            self.get_logger().warning(f"{key} starts again at step 0: keeping the existing graph")
        try:
            result = slot.add_frame(
                local, pose, step.action or None, bool(step.action_success), int(step.step_index)
            )
        except ValueError as exc:
            self.counts["rejected"] += 1
            self.get_logger().error(
                f"step {step.step_index} of {key}: rejected ({exc}); the graph is unchanged"
            )
            return
        self.latest_episode = step.episode_id
        self.slot_stamp[key] = stamp_to_ns(step.header.stamp)
        self.counts["frames"] += 1
        self.counts["without_local_graph"] += local is None
        if self.autosave_dir is not None:
            self.autosave(key)  # before publishing: a published update is a saved update
        if result is not None:
            self.update_pub.publish(
                graph_update_to_msg(
                    slot.scene_graph, result, step.header, step.episode_id, phase, step.step_index
                )
            )
        end = bool(step.end_of_phase)
        self.publish_snapshots(key, step.header, force=end)
        if end:
            graph = slot.scene_graph
            nodes = graph.num_nodes if graph is not None else 0
            placed = int(graph.position_valid.sum()) if graph is not None else 0
            views = len(graph.views) if graph is not None else 0
            self.get_logger().info(
                f"{step.episode_id} {phase.name.lower()} ended at step {step.step_index}: {nodes} nodes "
                f"({placed} with a 3D position, {views} depth views), "
                f"{slot.state_graph.num_states} states, "
                f"{slot.frames_without_features} frames without features"
            )
            if phase == Phase.UNSHUFFLE:
                self.publish_fused(step.episode_id, step.header)

    def publish_snapshots(self, key: Slot, header: Header, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self.last_snapshot.get(key, -1e9) < self.snapshot_period_s:
            return
        self.last_snapshot[key] = now
        slot = self.slots[key]
        if slot.scene_graph is not None:
            self.scene_pub.publish(scene_graph_to_msg(slot.scene_graph, header, key[0], key[1]))
        self.state_pub.publish(state_graph_to_msg(slot.state_graph, header, key[0], key[1]))

    def publish_fused(self, episode_id: str, header: Header) -> None:
        walkthrough = self.slots.get((episode_id, int(Phase.WALKTHROUGH)))
        unshuffle = self.slots.get((episode_id, int(Phase.UNSHUFFLE)))
        if walkthrough is None or unshuffle is None:
            self.get_logger().warning(
                f"{episode_id}: no walkthrough graph to fuse with; no fused state graph"
            )
            return
        try:
            fused = fuse_state_graphs(walkthrough.state_graph, unshuffle.state_graph)
        except ValueError as exc:
            self.get_logger().error(f"{episode_id}: cannot fuse the state graphs: {exc}")
            return
        self.state_pub.publish(state_graph_to_msg(fused, header, episode_id, StateGraphMsg.PHASE_FUSED))

    # ------------------------------------------------------------------------------------- persistence
    def autosave(self, key: Slot) -> None:
        path = self.autosave_dir / slot_file_name(*key)
        try:
            save_phase_map(
                path, self.slots[key], {"episode_id": key[0], "stamp_ns": self.slot_stamp.get(key, 0)}
            )
        except OSError as exc:
            self.get_logger().error(f"autosave to {path} failed: {exc}")

    def resume(self) -> None:
        for path in sorted(self.autosave_dir.glob("*.npz")):
            try:
                phase_map, info = load_phase_map(path)
            except (GraphFileError, FileNotFoundError) as exc:
                self.get_logger().error(f"cannot resume from {path}: {exc}; it is left as it is")
                continue
            key = (str(info.get("episode_id", "")), int(phase_map.phase))
            self.slots[key] = phase_map
            self.slot_stamp[key] = int(info.get("stamp_ns", 0))
            self.latest_episode = key[0]
            revision = phase_map.scene_graph.revision if phase_map.scene_graph is not None else 0
            self.get_logger().info(
                f"resumed {key} from {path}: revision {revision}, up to step {phase_map.last_step}"
            )

    def _slot_for(self, episode_id: str, phase: int) -> tuple[Slot, PhaseMap | None]:
        key = (episode_id or self.latest_episode, int(phase))
        return key, self.slots.get(key)

    def get_graph(
        self, request: GetSceneGraph.Request, response: GetSceneGraph.Response
    ) -> GetSceneGraph.Response:
        key, slot = self._slot_for(request.episode_id, request.phase)
        if slot is None or slot.scene_graph is None:
            response.success, response.message = False, f"no graph for episode {key[0]!r}, phase {key[1]}"
            return response
        header = self._header(key)
        response.scene_graph = scene_graph_to_msg(slot.scene_graph, header, key[0], key[1])
        response.state_graph = state_graph_to_msg(slot.state_graph, header, key[0], key[1])
        response.success = True
        return response

    def save_graph(
        self, request: SaveSceneGraph.Request, response: SaveSceneGraph.Response
    ) -> SaveSceneGraph.Response:
        key, slot = self._slot_for(request.episode_id, request.phase)
        if slot is None:
            response.success, response.message = False, f"no graph for episode {key[0]!r}, phase {key[1]}"
            return response
        path = (
            Path(request.path) if request.path else Path(self.save_dir or os.getcwd()) / slot_file_name(*key)
        )
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            save_phase_map(path, slot, {"episode_id": key[0], "stamp_ns": self.slot_stamp.get(key, 0)})
        except (OSError, ValueError) as exc:
            response.success, response.message = False, f"cannot save to {path}: {exc}"
            return response
        response.success, response.path = True, str(path)
        response.revision = slot.scene_graph.revision if slot.scene_graph is not None else 0
        self.get_logger().info(f"saved {key} to {path}")
        return response

    def load_graph(
        self, request: LoadSceneGraph.Request, response: LoadSceneGraph.Response
    ) -> LoadSceneGraph.Response:
        try:
            phase_map, info = load_phase_map(request.path)
            if int(phase_map.phase) != int(request.phase):
                raise GraphFileError(
                    f"{request.path} holds a {phase_map.phase.name} graph, not phase {request.phase}"
                )
        except (GraphFileError, FileNotFoundError, ValueError) as exc:
            response.success, response.message = False, str(exc)
            return response
        key = (request.episode_id or str(info.get("episode_id", "")), int(request.phase))
        self.slots[key] = phase_map
        self.slot_stamp[key] = int(info.get("stamp_ns", 0))
        self.latest_episode = key[0]
        if self.autosave_dir is not None:
            self.autosave(key)
        self.publish_snapshots(key, self._header(key), force=True)
        response.success = True
        response.revision = phase_map.scene_graph.revision if phase_map.scene_graph is not None else 0
        self.get_logger().info(f"loaded {request.path} into {key}: revision {response.revision}")
        return response

    def _header(self, key: Slot) -> Header:
        return make_header(self.slot_stamp.get(key, 0))

    def report(self, final: bool = False) -> None:
        c = self.counts
        log = final_log(self) if final else self.get_logger().info
        log(
            f"{c['frames']} frames ({c['without_local_graph']} without features, {c['rejected']} rejected, "
            f"{c['already_applied']} already applied, {c['orphan_local_graphs']} orphan local graphs); "
            f"{len(self.slots)} graphs, {len(self.pending_steps)} steps waiting"
        )

    def close(self) -> None:
        self.report(final=True)


def main(args: Sequence[str] | None = None) -> int:
    return run_node(GraphBuilder, args)


if __name__ == "__main__":
    sys.exit(main())
