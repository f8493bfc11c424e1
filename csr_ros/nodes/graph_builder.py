"""graph_builder: local graphs + agent steps -> one global CSR and one state graph per (episode, phase).

Each AgentStep waits (at most pair_timeout_s) for the LocalGraph with its stamp; the pair goes through
`PhaseMap.add_frame` (M_CSR update + state graph). A step whose local graph never comes still moves the
agent in the state graph. With autosave on, the frame is journaled before its update is published, so
every update a subscriber has seen survives a crash: a restarted graph_builder loads the snapshots, replays
the journals and skips the steps it already applied (csr_ros.core.journal).

Every message is checked at the boundary (`check_step`, `check_local_graph`) before anything is applied,
journaled or saved, and so is every file loaded (`load_phase_map`); a refusal is one log line naming its
cause, counted by cause. Saved maps are names inside `map_dir` (csr_ros.core.map_store, docs/security.md).

Publishes /csr/graph_updates every frame, /csr/scene_graph and /csr/state_graph snapshots (throttled, and
always at the end of a phase), and the fused state graph (phase 255) when an unshuffle phase ends.
Services: csr/get_scene_graph, csr/save_scene_graph, csr/load_scene_graph.
"""

from __future__ import annotations

import sys
import time
from collections import Counter, deque
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

from builtin_interfaces.msg import Time
from csr_msgs.msg import AgentStep, GraphUpdate
from csr_msgs.msg import LocalGraph as LocalGraphMsg
from csr_msgs.msg import SceneGraph as SceneGraphMsg
from csr_msgs.msg import StateGraph as StateGraphMsg
from csr_msgs.srv import GetSceneGraph, LoadSceneGraph, SaveSceneGraph
from rclpy.node import Node
from std_msgs.msg import Header

from csr_ros.core.journal import JOURNAL_SUFFIX, PREVIOUS_SUFFIX, SlotAutosave, read_journal
from csr_ros.core.map_store import (
    PATH_MAX,
    MapNameError,
    MapStore,
    encoded_length,
    remove_orphan_temporaries,
    slot_path,
)
from csr_ros.core.persistence import GraphFileError, graph_file_arrays, save_arrays
from csr_ros.core.phase_map import MapConfig, PhaseMap, count_steps, load_phase_map, phase_map_graphs
from csr_ros.core.state_graph import fuse_state_graphs
from csr_ros.core.types import Phase
from csr_ros.nodes.common import RELIABLE_QOS, SNAPSHOT_QOS, declare, declare_config, final_log, run_node
from csr_ros.nodes.conversions import local_graph_from_msg, make_header, pose_from_msg, stamp_to_ns
from csr_ros.nodes.graph_conversions import (
    graph_update_to_msg,
    journal_record,
    read_journal_record,
    scene_graph_to_msg,
    state_graph_to_msg,
)

Slot = tuple[str, int]  # (episode_id, phase)
MAX_ACTION_CHARS = 64
LOGGED_PER_CAUSE = 5  # refusals logged one line each per cause; after that only counted (report)


def check_stamp(stamp: Time) -> str | None:
    """Why a header stamp is refused (None: fine): the graphs keep stamps as nanoseconds >= 0."""
    if stamp.sec < 0:
        return f"negative stamp (sec {stamp.sec})"
    if stamp.nanosec >= 1_000_000_000:
        return f"stamp nanosec {stamp.nanosec} is not below 1e9"
    return None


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
        autosave = declare(self, "autosave_dir", "", "directory of per-slot autosaves, a snapshot and a "
                           "journal each ('' = off); loaded again on start")  # fmt: skip
        self.journal_ratio = float(declare(self, "journal_ratio", 1.0, "a slot's snapshot is "
                                           "rewritten when its journal is this many times its size (at least "
                                           "1 MiB)"))  # fmt: skip
        self.autosave_fsync = bool(declare(self, "autosave_fsync", False, "fsync every journal record "
                                           "(survives a power loss, not only a crash; slower)"))  # fmt: skip
        map_dir = declare(self, "map_dir", "", "the only directory csr/save_scene_graph and "
                          "csr/load_scene_graph use, maps by name ('' = both services off)")  # fmt: skip
        self.max_map_bytes = int(declare(self, "max_map_mb", 256, "a graph file that would decompress "
                                         "to more (MiB) is refused before it is read")) * 1024**2  # fmt: skip
        self.max_step_jump = int(declare(self, "max_step_jump", 1000, "a step index more than this after the "
                                         "slot's last step is refused"))  # fmt: skip
        self.max_episode_id = int(declare(self, "max_episode_id_bytes", 1000, "longer episode ids (UTF-8) "
                                          "are refused"))  # fmt: skip
        if self.max_map_bytes <= 0 or self.max_step_jump < 1 or self.max_episode_id < 1:
            raise ValueError("max_map_mb, max_step_jump and max_episode_id_bytes must be >= 1")
        self.autosave_dir = Path(autosave).resolve() if autosave else None
        longest = len(str(self.autosave_dir)) + encoded_length(self.max_episode_id) + 32 if autosave else 0
        if longest > PATH_MAX:
            raise ValueError(
                f"autosave_dir is too long for episode ids of max_episode_id_bytes "
                f"{self.max_episode_id}: their files would have paths over {PATH_MAX} bytes"
            )
        self.store = MapStore(map_dir, self.max_map_bytes) if map_dir else None
        self.autosaves: dict[Slot, SlotAutosave] = {}
        # Snapshots are written off the executor, one at a time, at most one per slot in flight.
        self.writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="autosave")
        self.writing: dict[Slot, Future] = {}
        self.refused: Counter[str] = Counter()
        self.jumped: dict[Slot, int] = {}  # the last step refused for its jump, per slot
        self.slots: dict[Slot, PhaseMap] = {}
        self.slot_stamp: dict[Slot, int] = {}
        self.last_snapshot: dict[Slot, float] = {}
        self.latest_episode = ""
        self.pending_steps: deque[tuple[float, AgentStep]] = deque()
        self.locals: dict[int, tuple[float, LocalGraphMsg]] = {}
        self.counts = {"frames": 0, "without_local_graph": 0, "already_applied": 0, "orphan_local_graphs": 0,
                       "never_seen": 0}  # fmt: skip
        self.update_pub = self.create_publisher(GraphUpdate, "csr/graph_updates", RELIABLE_QOS)
        self.scene_pub = self.create_publisher(SceneGraphMsg, "csr/scene_graph", SNAPSHOT_QOS)
        self.state_pub = self.create_publisher(StateGraphMsg, "csr/state_graph", SNAPSHOT_QOS)
        self.create_subscription(LocalGraphMsg, local_topic, self.on_local_graph, RELIABLE_QOS)
        self.create_subscription(AgentStep, step_topic, self.on_step, RELIABLE_QOS)
        self.create_service(GetSceneGraph, "csr/get_scene_graph", self.get_graph)
        if self.store is not None:
            self.create_service(SaveSceneGraph, "csr/save_scene_graph", self.save_graph)
            self.create_service(LoadSceneGraph, "csr/load_scene_graph", self.load_graph)
            self._remove_temporaries(self.store.root)
        self.create_timer(0.1, self.drain)
        self.create_timer(10.0, self.report)
        if self.autosave_dir is not None:
            self.autosave_dir.mkdir(parents=True, exist_ok=True)
            self._remove_temporaries(self.autosave_dir)
            self.resume()
        self.get_logger().info(
            f"{local_topic} + {step_topic} -> csr/graph_updates, csr/scene_graph, csr/state_graph "
            f"(threshold {self.config.match_threshold}, {self.config.averaging}, "
            f"{'3D-gated' if self.config.use_geometry else 'appearance-only'} matching, autosave "
            f"{self.autosave_dir or 'off'}, maps {self.store.root if self.store else 'off'})"
        )

    # ------------------------------------------------------------------------------------- checks
    def refuse(self, cause: str, text: str) -> None:
        """One log line per refusal (the first few of each cause), each counted by cause."""
        self.refused[cause] += 1
        if self.refused[cause] <= LOGGED_PER_CAUSE:
            more = "; further ones are only counted" if self.refused[cause] == LOGGED_PER_CAUSE else ""
            self.get_logger().error(f"refused ({cause}): {text}{more}")

    def check_step(self, msg: AgentStep, replay: bool = False) -> tuple[str, str] | None:
        """(cause, text) when an AgentStep is refused, None when it may be applied: the one check of every
        step, live or replayed from a journal. A step more than max_step_jump ahead is refused, unless the
        step just before it was the one refused (two in a row: the trajectory really is there; the gap is
        recorded); a replayed step passed that check when it came."""
        what = f"step {msg.step_index} of {msg.episode_id[:60]!r}"
        if reason := check_stamp(msg.header.stamp):
            return "stamp", f"{what}: {reason}"
        if msg.phase not in (int(Phase.WALKTHROUGH), int(Phase.UNSHUFFLE)):
            return "phase", f"{what}: phase {msg.phase} is neither walkthrough (0) nor unshuffle (1)"
        if (size := len(msg.episode_id.encode("utf-8", "surrogatepass"))) > self.max_episode_id:
            return "episode_id", f"{what}: an episode id of {size} bytes, over max_episode_id_bytes " \
                                 f"{self.max_episode_id}"  # fmt: skip
        if len(msg.action) > MAX_ACTION_CHARS:
            return "action", f"{what}: action of {len(msg.action)} characters, over {MAX_ACTION_CHARS}"
        slot = self.slots.get((msg.episode_id, int(msg.phase)))
        last = slot.last_step if slot is not None else -1
        if msg.step_index > last + self.max_step_jump and not replay:
            key = (msg.episode_id, int(msg.phase))
            confirmed = self.jumped.get(key) == msg.step_index - 1
            self.jumped[key] = msg.step_index
            if not confirmed:
                return "step_jump", f"{what}: more than max_step_jump {self.max_step_jump} after the last " \
                                    f"step {last} (the next step right after it would be taken)"  # fmt: skip
            self.get_logger().warning(f"{what}: the second step in a row far after step {last}; taken")
        try:
            pose_from_msg(msg.pose)
        except ValueError as exc:
            return "pose", f"{what}: {exc}"
        return None

    def check_local_graph(self, msg: LocalGraphMsg) -> tuple[str, str] | None:
        """(cause, text) when a LocalGraph is refused on arrival (its features are checked, by
        local_graph_from_msg, when its step is applied)."""
        if reason := check_stamp(msg.header.stamp):
            return "stamp", f"local graph: {reason}"
        stamp = stamp_to_ns(msg.header.stamp)
        if stamp in self.locals:
            return "duplicate_stamp", f"a second local graph with stamp {stamp} ns; keeping the first"
        return None

    # ------------------------------------------------------------------------------------- inputs
    def on_step(self, msg: AgentStep) -> None:
        if refused := self.check_step(msg):
            self.refuse(*refused)
            return
        self.pending_steps.append((time.monotonic(), msg))
        self.drain()

    def on_local_graph(self, msg: LocalGraphMsg) -> None:
        if refused := self.check_local_graph(msg):
            self.refuse(*refused)
            return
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
    def apply(self, step: AgentStep, local_msg: LocalGraphMsg | None, replay: bool = False) -> None:
        """Apply one checked step (with its local graph, if any); `replay`: from a journal, at start-up, so
        nothing is journaled or published again."""
        key: Slot = (step.episode_id, int(step.phase))
        try:
            phase = Phase(int(step.phase))
            pose = pose_from_msg(step.pose)
            if local_msg is not None:
                local_msg.step_index = int(step.step_index)  # the encoder does not know the step
            local = local_graph_from_msg(local_msg) if local_msg is not None else None
        except ValueError as exc:
            self.refuse(
                "features", f"step {step.step_index} of {key}: {exc}; rejected, the graph is unchanged"
            )
            return
        slot = self.slots.get(key)
        if slot is not None and int(step.step_index) <= slot.last_step:
            self.counts["already_applied"] += not replay
            return
        if slot is None:
            slot = self.slots[key] = PhaseMap.create(phase, self.config)
        if step.step_index == 0 and slot.frames and slot.last_step >= 0:
            self.get_logger().warning(f"{key} starts again at step 0: keeping the existing graph")
        previous_never_seen = count_steps(slot.steps_never_seen)
        try:
            result = slot.add_frame(
                local, pose, step.action or None, bool(step.action_success), int(step.step_index)
            )
        except ValueError as exc:
            self.refuse(
                "features", f"step {step.step_index} of {key}: {exc}; rejected, the graph is unchanged"
            )
            return
        self.latest_episode = step.episode_id
        self.slot_stamp[key] = stamp_to_ns(step.header.stamp)
        if replay:
            return
        self.counts["frames"] += 1
        self.counts["without_local_graph"] += local is None
        self.note_gap(key, slot, previous_never_seen)
        end = bool(step.end_of_phase)
        if self.autosave_dir is not None:  # before publishing: a published update is a saved update
            self.journal(key, step, local_msg, snapshot=end)
        if result is not None:
            self.update_pub.publish(
                graph_update_to_msg(
                    slot.scene_graph, result, step.header, step.episode_id, phase, step.step_index
                )
            )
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
                f"{slot.frames_without_features} frames without features, "
                f"{count_steps(slot.steps_never_seen)} steps never seen"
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
            # Both phases are in the one map frame: trajectories that start apart (a real sequence cut in
            # two) are fused by pose, and the fused start is the unshuffle's.
            fused = fuse_state_graphs(
                walkthrough.state_graph, unshuffle.state_graph, require_shared_start=False
            )
        except ValueError as exc:
            self.get_logger().error(f"{episode_id}: cannot fuse the state graphs: {exc}")
            return
        w_start = walkthrough.state_graph.start_state
        if fused.start_state != w_start:
            self.get_logger().info(
                f"{episode_id}: the phases start at different poses; fused by pose in the map frame, "
                "planning from the unshuffle's start"
            )
        self.state_pub.publish(state_graph_to_msg(fused, header, episode_id, StateGraphMsg.PHASE_FUSED))

    def note_gap(self, key: Slot, slot: PhaseMap, never_seen_before: int) -> None:
        """A step that skipped over others: one log line and a count (the ranges are in the slot's state)."""
        if (missed := count_steps(slot.steps_never_seen) - never_seen_before) > 0:
            self.counts["never_seen"] += missed
            first, last = slot.steps_never_seen[-1]
            self.get_logger().warning(
                f"{key}: steps {first}-{last} never seen ({missed} missing: dropped upstream, refused, or "
                "sent while this node was down); the graph goes on without them"
            )

    # ------------------------------------------------------------------------------------- persistence
    def _autosave_of(self, key: Slot) -> SlotAutosave:
        if key not in self.autosaves:
            path = slot_path(self.autosave_dir, *key)
            self.autosaves[key] = SlotAutosave(path, self.journal_ratio, self.autosave_fsync)
        return self.autosaves[key]

    def journal(self, key: Slot, step: AgentStep, local_msg: LocalGraphMsg | None, snapshot: bool) -> None:
        """Append the frame's messages to the slot's journal; rewrite the snapshot when due (or asked)."""
        autosave = self._autosave_of(key)
        try:
            due = autosave.record(journal_record(step, local_msg))
            if due or snapshot:
                self.snapshot(key)
        except OSError as exc:
            self.get_logger().error(f"autosave to {autosave.journal.path} failed: {exc}")

    def snapshot(self, key: Slot, wait: bool = False) -> None:
        """Rewrite the slot's snapshot. The graph is copied here, on the executor (copies of its arrays,
        a few ms at 2,000 nodes); the file is written, renamed into place and the journal segment it covers
        removed in the writer thread, while frames go on to a new journal segment (SlotAutosave.rotate).
        `wait`: written before this returns, with the journal too (nothing is appended meanwhile). A
        snapshot of the slot still being written: this one is left to the next time it is due (not
        waiting), or waited for first."""
        autosave = self._autosave_of(key)
        pending = self.writing.pop(key, None)
        if pending is not None and not pending.done():
            if not wait:
                self.writing[key] = pending
                return
            pending.result()
        try:
            autosave.rotate()
            arrays = graph_file_arrays(*phase_map_graphs(self.slots[key], self._info(key)))
        except (OSError, ValueError) as exc:
            self.get_logger().error(f"autosave to {autosave.snapshot} failed: {exc}")
            return
        if wait:
            self._write_snapshot(autosave, arrays, covers_journal=True)
        else:
            self.writing[key] = self.writer.submit(self._write_snapshot, autosave, arrays, False)

    def _write_snapshot(self, autosave: SlotAutosave, arrays: dict, covers_journal: bool) -> None:
        """Write the copied graph as the slot's snapshot; only once it is in place is the journal segment
        it covers removed. A failure leaves the old snapshot and every journal segment as they were."""
        try:
            save_arrays(autosave.snapshot, arrays)
            autosave.snapshotted(covers_journal)
        except Exception as exc:  # noqa: BLE001 - in the writer thread: said, never lost in a future
            self.get_logger().error(f"autosave to {autosave.snapshot} failed: {exc}")

    def _info(self, key: Slot) -> dict:
        return {"episode_id": key[0], "stamp_ns": self.slot_stamp.get(key, 0)}

    def _remove_temporaries(self, root: Path) -> None:
        if removed := remove_orphan_temporaries(root):
            self.get_logger().warning(
                f"removed {len(removed)} temporary files interrupted writes left in {root}"
            )

    def resume(self) -> None:
        """Load every snapshot, then replay every journal after its snapshot's last step."""
        for path in sorted(self.autosave_dir.rglob("*.npz")):
            try:
                phase_map, info = load_phase_map(path, self.max_map_bytes)
                key = (str(info.get("episode_id", "")), int(phase_map.phase))
                if slot_path(self.autosave_dir, *key) != path:
                    raise GraphFileError(f"it holds {key}, whose autosave is another file")
            except (GraphFileError, OSError) as exc:
                self.get_logger().error(f"cannot resume from {path}: {exc}; it is left as it is")
                continue
            self.slots[key] = phase_map
            self.slot_stamp[key] = int(info.get("stamp_ns", 0))
            self.latest_episode = key[0]
        # A slot's previous segment (a snapshot was being written) before its journal.
        journals = self.autosave_dir.rglob("*" + JOURNAL_SUFFIX)
        for path in sorted(journals, key=lambda p: (not p.name.endswith(PREVIOUS_SUFFIX), str(p))):
            self.replay(path)
        for key, phase_map in sorted(self.slots.items()):
            revision = phase_map.scene_graph.revision if phase_map.scene_graph is not None else 0
            self.get_logger().info(
                f"resumed {key}: revision {revision}, up to step {phase_map.last_step}, "
                f"{count_steps(phase_map.steps_without_features)} steps without features, "
                f"{count_steps(phase_map.steps_never_seen)} never seen"
            )

    def replay(self, path: Path) -> None:
        try:
            records, stopped = read_journal(path, self.max_map_bytes)
        except OSError as exc:
            self.get_logger().error(f"cannot replay {path}: {exc}; it is left as it is")
            return
        if stopped:
            self.get_logger().warning(f"{path}: {stopped} (a write cut short); replayed what was before")
        replayed = 0
        for record in records:
            try:
                step, local = read_journal_record(record)
                refused = self.check_step(step, replay=True)
                refused = refused or (self.check_local_graph(local) if local else None)
            except Exception as exc:  # noqa: BLE001 - whatever bytes a journal holds, the node goes on
                refused = ("journal", f"{path}: an unreadable record: {exc}")
            if refused:
                self.refuse(*refused)
                continue
            key = (step.episode_id, int(step.phase))
            snapshot = slot_path(self.autosave_dir, *key)
            if path not in (snapshot.with_suffix(JOURNAL_SUFFIX), snapshot.with_suffix(PREVIOUS_SUFFIX)):
                self.refuse("journal", f"{path}: a record of {key}, whose journal is another file")
                continue
            self.apply(step, local, replay=True)
            self._autosave_of(key)  # the journal goes on from here; a clean stop snapshots it
            replayed += 1
        self.get_logger().info(f"replayed {replayed} of {len(records)} journal records from {path}")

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
        response.steps_without_features = [v for r in slot.steps_without_features for v in r]
        response.steps_never_seen = [v for r in slot.steps_never_seen for v in r]
        response.success = True
        return response

    def save_graph(
        self, request: SaveSceneGraph.Request, response: SaveSceneGraph.Response
    ) -> SaveSceneGraph.Response:
        key, slot = self._slot_for(request.episode_id, request.phase)
        if slot is None:
            response.success, response.message = False, f"no graph for episode {key[0]!r}, phase {key[1]}"
            return response
        name = request.path or f"{key[0]}.{Phase(key[1]).name.lower()}"
        try:
            path = self.store.save(name, slot, self._info(key))
        except (OSError, ValueError) as exc:
            self.refuse("save", f"csr/save_scene_graph {name[:80]!r}: {exc}")
            response.success, response.message = False, f"cannot save map {name[:80]!r}: {exc}"
            return response
        response.success, response.path = True, str(path)
        response.revision = slot.scene_graph.revision if slot.scene_graph is not None else 0
        self.get_logger().info(f"saved {key} to {path}")
        return response

    def load_graph(
        self, request: LoadSceneGraph.Request, response: LoadSceneGraph.Response
    ) -> LoadSceneGraph.Response:
        name = request.path
        try:
            if len(request.episode_id.encode("utf-8", "surrogatepass")) > self.max_episode_id:
                raise MapNameError("an episode id over max_episode_id_bytes")
            phase_map, info = self.store.load(name)
            if int(phase_map.phase) != int(request.phase):
                raise GraphFileError(
                    f"map {name!r} holds a {phase_map.phase.name} graph, not phase {request.phase}"
                )
        except (GraphFileError, OSError, ValueError) as exc:
            self.refuse("load", f"csr/load_scene_graph {name[:80]!r}: {exc}")
            response.success, response.message = False, str(exc)
            return response
        key = (request.episode_id or str(info.get("episode_id", "")), int(request.phase))
        self.slots[key] = phase_map
        self.slot_stamp[key] = int(info.get("stamp_ns", 0))
        self.latest_episode = key[0]
        if self.autosave_dir is not None:
            self.snapshot(key, wait=True)  # the loaded graph replaces the slot's journal too
        self.publish_snapshots(key, self._header(key), force=True)
        response.success = True
        response.revision = phase_map.scene_graph.revision if phase_map.scene_graph is not None else 0
        self.get_logger().info(f"loaded map {name!r} into {key}: revision {response.revision}")
        return response

    def _header(self, key: Slot) -> Header:
        return make_header(self.slot_stamp.get(key, 0))

    def report(self, final: bool = False) -> None:
        c = self.counts
        log = final_log(self) if final else self.get_logger().info
        log(
            f"{c['frames']} frames ({c['without_local_graph']} without features, {c['never_seen']} steps "
            f"never seen, {c['already_applied']} already applied, {c['orphan_local_graphs']} orphan local "
            "graphs), "
            f"{sum(self.refused.values())} refused{_by_cause(self.refused)}; "
            f"{len(self.slots)} graphs, {len(self.pending_steps)} steps waiting"
        )

    def close(self) -> None:
        for key, autosave in self.autosaves.items():
            if autosave.journal.size or autosave.previous.exists() or key in self.writing:
                self.snapshot(key, wait=True)  # a clean stop leaves snapshots only
            autosave.journal.close()
        self.writer.shutdown(wait=True)
        self.report(final=True)


def _by_cause(counts: Counter[str]) -> str:
    return f" ({', '.join(f'{n} {cause}' for cause, n in sorted(counts.items()))})" if counts else ""


def main(args: Sequence[str] | None = None) -> int:
    return run_node(GraphBuilder, args)


if __name__ == "__main__":
    sys.exit(main())
