"""Closed-loop 2-phase rearrangement on our simulator, in-process, with the paper's ablations (CSR Table 1).

Each episode: walkthrough exploration, shuffle, unshuffle exploration, change detection, plan execution in the
interactive simulator (replanning when an action fails), then the RoomR metrics. A setting fixes what is
ground truth and what is inferred:

- trajectory: "heuristic" (the GT-T views of the shuffled objects' places) or "coverage" (the explorer);
- boxes: "gt" (the simulator's) or "learned" (the shipped detector);
- matching: "gt" (the global node of a box is its instance's, and objects are paired across the phases by
  instance) or "learned" (M_CSR within a phase, object-feature Hungarian across them). With either, which
  matched object moved is decided by the scene features (similarity < moved_threshold);
- encoder: "shipped" or "random" (a random-init encoder of the same architecture); averaging: ema or mean;
- colour_weight: the weight of each box's colour signature in its object feature (0: the object encoder's
  alone, as in the paper; csr_ros.model.colour_signature), and `change`: the row's own change-rule values;
- depth: "none" (the paper's appearance-only CSR: no positions), "noisy" (the simulator's Kinect-like depth
  sensor) or "perfect" (noise-free depth): with depth, boxes are lifted to 3D, M_CSR is gated by distance,
  and change detection and the plan use positions and visibility (csr_ros.core.change_detection).

Every frame of an episode is rendered once per trajectory and encoded once per (trajectory, boxes, encoder),
so the settings that share them cost only their graph building and execution.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from csr_ros.bag.episode_bag import camera_matrix
from csr_ros.core.change_detection import ChangeGeometry, ChangeReport, detect_changes
from csr_ros.core.geometry import CameraView, Intrinsics, Lifted
from csr_ros.core.local_graph import LocalGraph
from csr_ros.core.phase_map import MapConfig
from csr_ros.core.state_graph import fuse_state_graphs
from csr_ros.core.types import Phase
from csr_ros.eval.metrics import MISS_CAUSES, moved_f1, moved_found, moved_miss_causes, tracking_ari
from csr_ros.model.colour_signature import DEFAULT_COLOUR_WEIGHT, colour_signatures, fuse_colour
from csr_ros.model.inference import FrameEncoder, FrameFeatures, fuse_node_colour, to_local_graph
from csr_ros.pipeline import (
    ChangeConfig,
    DetectionConfig,
    FrameDetector,
    MapFrame,
    PhaseResult,
    build_phase_map,
    moved_positions,
    pickup_references,
)
from csr_ros.sim.depth_noise import DepthNoise
from csr_ros.sim.env import RearrangementEnv
from csr_ros.sim.episode import Episode, make_episode
from csr_ros.sim.execute import RefusedViews, ViewIndex, add_fallback_views, add_views, execute_plan
from csr_ros.sim.metrics import RoomRMetrics, episode_metrics
from csr_ros.sim.record import simulate_phase
from csr_ros.sim.trajectories import DEFAULT_STEP_BUDGET
from csr_ros.sim.types import Observation

__all__ = [
    "NO_OP",
    "SETTINGS",
    "EpisodeRunner",
    "Setting",
    "setting_by_name",
    "summarize",
]


# The moved distances (m) the val calibration tries for the 3D rows (the scene-feature rows sweep thresholds).
MOVED_DISTANCE_GRID = (0.05, 0.1, 0.15, 0.2, 0.3, 0.4)


@dataclass(frozen=True)
class Setting:
    """One row of the rearrangement table."""

    name: str
    trajectory: str = "coverage"
    boxes: str = "learned"
    matching: str = "learned"
    encoder: str = "shipped"
    averaging: str = "ema"
    depth: str = "none"
    what: str = ""
    colour_weight: float = 0.0
    node_colour_weight: float = 0.0  # the same for the node features (FrameEncoder(node_colour_weight=...))
    change: tuple[tuple[str, float], ...] = ()  # change-rule values of this row (ChangeGeometry fields)

    @property
    def geometric(self) -> bool:
        return self.depth != "none"


NO_OP = "no-op agent"
# The change rule's in-place and pairing thresholds for the object encoder's features alone, as calibrated
# before the colour signature (object cosines of different objects 0.7 +- 0.2 there).
NO_COLOUR_CHANGE = (("in_place_threshold", 0.9), ("pair_threshold", 0.9), ("occupied_threshold", 0.95))
SETTINGS: tuple[Setting, ...] = (
    Setting("CSR (GT-MBT)", "heuristic", "gt", "gt", what="ground-truth matching, boxes and trajectories"),
    Setting("CSR (GT-BT)", "heuristic", "gt", "learned", what="inferred matching"),
    Setting("CSR (GT-T)", "heuristic", "learned", "learned", what="inferred boxes as well"),
    Setting("CSR (full)", "coverage", "learned", "learned", what="the coverage explorer as well"),
    # 3D grounding: the same rows with the depth sensor, the camera pose and the colour signature.
    Setting(
        "CSR 3D (GT-MBT)",
        "heuristic",
        "gt",
        "gt",
        depth="noisy",
        colour_weight=DEFAULT_COLOUR_WEIGHT,
        what="ground-truth matching; moved by 3D displacement",
    ),
    Setting(
        "CSR 3D (GT-BT)",
        "heuristic",
        "gt",
        "learned",
        depth="noisy",
        colour_weight=DEFAULT_COLOUR_WEIGHT,
        what="3D-gated inferred matching",
    ),
    Setting(
        "CSR 3D (GT-T)",
        "heuristic",
        "learned",
        "learned",
        depth="noisy",
        colour_weight=DEFAULT_COLOUR_WEIGHT,
        what="inferred boxes as well",
    ),
    Setting(
        "CSR 3D (full)",
        "coverage",
        "learned",
        "learned",
        depth="noisy",
        colour_weight=DEFAULT_COLOUR_WEIGHT,
        what="the coverage explorer as well",
    ),
    Setting(
        "CSR 3D (full, perfect depth)",
        "coverage",
        "learned",
        "learned",
        depth="perfect",
        colour_weight=DEFAULT_COLOUR_WEIGHT,
        what="the full 3D row without depth noise",
    ),
    # Without the colour signature, with the values calibrate_geometry chose for the learned object features
    # alone (docs/results.md): what the signature adds.
    Setting(
        "CSR 3D, no colour (GT-BT)",
        "heuristic",
        "gt",
        "learned",
        depth="noisy",
        change=NO_COLOUR_CHANGE,
        what="GT-BT 3D with the object encoder's features alone",
    ),
    Setting(
        "CSR 3D, no colour (full)",
        "coverage",
        "learned",
        "learned",
        depth="noisy",
        change=NO_COLOUR_CHANGE,
        what="full 3D with the object encoder's features alone",
    ),
    # The baselines change one thing against GT-BT, where the encoder's matching is what is measured.
    Setting(
        "random features (GT-BT)",
        "heuristic",
        "gt",
        "learned",
        encoder="random",
        what="GT-BT with a random-init encoder",
    ),
    Setting(
        "mean averaging (GT-BT)",
        "heuristic",
        "gt",
        "learned",
        averaging="mean",
        what="GT-BT with count-weighted mean instead of ema",
    ),
)


def setting_by_name(name: str) -> Setting:
    for s in SETTINGS:
        if s.name == name:
            return s
    raise ValueError(f"unknown setting {name!r}; known: {[s.name for s in SETTINGS]}")


@dataclass
class Frame:
    """One encoded observation: kept boxes, their ground-truth instance (-1: on no object), features, and
    per depth mode ("noisy", "perfect") the boxes' 3D grounding and the frame's view."""

    boxes: np.ndarray
    instance_ids: np.ndarray
    features: FrameFeatures
    grounding: dict[str, tuple[Lifted | None, CameraView | None]] = field(default_factory=dict)
    colour: np.ndarray | None = None  # the boxes' colour signatures (n, SIGNATURE_DIM)


def frame_object_features(frame: Frame, colour_weight: float = 0.0) -> np.ndarray:
    """The frame's boxes' object features as the graph takes them: with a colour weight, fused with the
    boxes' colour signatures (as FrameEncoder(colour_weight=...) gives them)."""
    if colour_weight <= 0:
        return frame.features.object_features
    if frame.colour is None:
        raise ValueError("a colour weight needs the frames' colour signatures")
    return fuse_colour(frame.features.object_features, frame.colour, colour_weight)


def build_phase(
    phase: Phase,
    observations: Sequence[Observation],
    frames: Sequence[Frame],
    mapping: MapConfig,
    gt_matching: bool,
    depth: str = "none",
    colour_weight: float = 0.0,
    node_colour_weight: float = 0.0,
) -> PhaseResult:
    """The phase's CSR and state graph, with M_CSR or with the ground-truth matching; with a depth mode, the
    frames' 3D grounding of that mode; with a colour weight, the object features fused with the boxes' colour
    signatures (as FrameEncoder(colour_weight=...) gives them), with a node colour weight the node features
    (as FrameEncoder(node_colour_weight=...))."""

    def local(obs: Observation, frame: Frame) -> LocalGraph:
        lifted, view = frame.grounding.get(depth, (None, None))
        features = frame.features
        if (colour_weight > 0 or node_colour_weight > 0) and frame.colour is None:
            raise ValueError("a colour weight needs the frames' colour signatures")
        if colour_weight > 0:
            features = replace(features, object_features=frame_object_features(frame, colour_weight))
        if node_colour_weight > 0:
            nodes, edges = fuse_node_colour(
                features.node_features, features.edge_features, frame.colour, node_colour_weight
            )
            features = replace(features, node_features=nodes, edge_features=edges)
        return to_local_graph(features, obs.step, frame.instance_ids, lifted, view)

    steps = (
        MapFrame(local(obs, frame), obs.pose, obs.action or None, obs.action_success, obs.step)
        for obs, frame in zip(observations, frames, strict=True)
    )
    return build_phase_map(phase, steps, mapping, gt_matching)


def phase_ari(built: PhaseResult) -> float:
    """Tracking ARI of a phase's node assignment against the boxes' instances (boxes on objects only)."""
    return tracking_ari(built.instance_ids, built.assignments)


def gt_object_matching(walk: PhaseResult, unshuffle: PhaseResult) -> np.ndarray:
    """Per walkthrough node, the unshuffle node of the same instance (-1 when the instance has none)."""
    node_of = {inst: node for node, inst in unshuffle.node_instance.items() if inst >= 0}
    n = walk.phase_map.scene_graph.num_nodes
    out = np.full(n, -1, np.int64)
    used: set[int] = set()
    for node, inst in walk.node_instance.items():
        u = node_of.get(inst, -1)
        if inst >= 0 and u >= 0 and u not in used:
            out[node] = u
            used.add(u)
    return out


# ---------------------------------------------------------------------------------------- episodes


def make_episode_runner(
    steps: int,
    configs: tuple[DetectionConfig, MapConfig, ChangeConfig],
    checkpoints: tuple[str, str] = ("", ""),
) -> EpisodeRunner:
    """The episode runner of one worker (or of a serial run; csr_ros.eval.cluster), built in the thread that
    will use it: one torch thread, so N workers use N cores. `checkpoints`: the scene and object encoder
    files ('' = the shipped one)."""
    import torch

    torch.set_num_threads(1)
    detection, mapping, change = configs
    scene, object_ = checkpoints
    return EpisodeRunner(mapping, change, detection, steps=steps, scene_checkpoint=scene,
                         object_checkpoint=object_)  # fmt: skip


@dataclass
class EpisodeRunner:
    """Everything one worker needs: the simulator, the detector, the encoders and the thresholds."""

    mapping: MapConfig
    change: ChangeConfig
    detection: DetectionConfig = DetectionConfig()
    steps: int = DEFAULT_STEP_BUDGET
    max_actions: int = 500  # the unshuffle phase's whole step budget, exploration included (RoomR's 500)
    random_seed: int = 0
    bf16: bool | str = "auto"  # bf16 where the hardware has it (csr_ros.model.precision)
    depth_noise: DepthNoise | None = DepthNoise()  # noqa: RUF009 - frozen: one shared default is safe
    scene_checkpoint: str = ""  # the scene encoder ('' = shipped); "shipped" rows use it
    object_checkpoint: str = ""  # the object encoder ('' = shipped)

    def __post_init__(self) -> None:
        # The last episode's rendered and encoded frames: running it again (other thresholds, the figure)
        # redoes only the graphs, the change detection and the plan. The simulator is deterministic.
        self._last_episode: tuple[tuple[int, int], dict, dict] | None = None
        from csr_ros.model.checkpoint import load_checkpoint, resolve_checkpoint
        from csr_ros.model.encoder import build_encoder

        self.env = RearrangementEnv(depth_noise=self.depth_noise)
        size = self.env.image_size
        self.intrinsics = Intrinsics.from_matrix(camera_matrix(size, size, self.env.fov_deg), size, size)
        self.detectors = {
            "gt": FrameDetector(replace(self.detection, backend="gt")),
            "learned": FrameDetector(replace(self.detection, backend="learned")),
        }
        scene = resolve_checkpoint(self.scene_checkpoint, "scene")
        object_ = resolve_checkpoint(self.object_checkpoint, "object")
        _, config, _ = load_checkpoint(scene)
        import torch

        torch.manual_seed(self.random_seed)
        random_scene, random_object = build_encoder(config), build_encoder(config)  # the scene architecture
        self.encoders = {
            "shipped": FrameEncoder(scene, object_, bf16=self.bf16),
            "random": FrameEncoder(random_scene, random_object, bf16=self.bf16),
        }

    def close(self) -> None:
        self.env.close()

    def run(
        self,
        room_seed: int,
        settings: Sequence[Setting],
        moved_thresholds: dict[str, float] | None = None,
        execute: bool = True,
        sweep: Sequence[float] = (),
        tracking_grid: Sequence[float] = (),
        log: Callable[[str], None] = lambda _: None,
        figure_setting: str | None = None,
    ) -> dict[str, Any]:
        """One episode under every setting. With execute=False only the change detection is scored (for the
        val calibration), for each moved threshold in `sweep` as well. With a tracking_grid, also the tracking
        evaluation on the coverage trajectories with ground-truth boxes (see `tracking`)."""
        episode = make_episode(room_seed)
        walk_goal = episode.poses(Phase.WALKTHROUGH)
        start = episode.poses(Phase.UNSHUFFLE)
        noop = episode_metrics(walk_goal, start, start)
        out: dict[str, Any] = {
            "room_seed": room_seed,
            "shuffled": [int(i) for i in episode.shuffled],
            "moved": [int(i) for i in episode.moved],
            NO_OP: _metrics_dict(noop),
            "settings": {},
        }
        key = (room_seed, self.steps)
        if self._last_episode is None or self._last_episode[0] != key:
            self._last_episode = (key, {}, {})
        rendered: dict[str, dict[Phase, list[Observation]]] = self._last_episode[1]
        encoded: dict[tuple[str, str, str], dict[Phase, list[Frame]]] = self._last_episode[2]

        def frames_of(trajectory: str, boxes: str, encoder: str) -> dict[Phase, list[Frame]]:
            """Both phases' frames, rendered once per trajectory and encoded once per (boxes, encoder)."""
            if trajectory not in rendered:
                rendered[trajectory] = {
                    p: simulate_phase(self.env, episode, p, trajectory, self.steps, False)[0]
                    for p in (Phase.WALKTHROUGH, Phase.UNSHUFFLE)
                }
            key = (trajectory, boxes, encoder)
            if key not in encoded:
                encoded[key] = {
                    p: self._encode(obs, boxes, encoder) for p, obs in rendered[trajectory].items()
                }
            return encoded[key]

        for setting in settings:
            frames = frames_of(setting.trajectory, setting.boxes, setting.encoder)
            threshold = (moved_thresholds or {}).get(setting.name, self.change.moved_threshold)
            result = self._setting(
                episode,
                setting,
                rendered[setting.trajectory],
                frames,
                threshold,
                execute,
                sweep,
                figure=setting.name == figure_setting,
            )
            out["settings"][setting.name] = result
            log(f"    {setting.name:26s} {_short(result)}")
        if tracking_grid:
            frames = frames_of("coverage", "gt", "shipped")
            learned = frames_of("coverage", "learned", "shipped")
            out["tracking"] = {
                p.name.lower(): self.tracking(
                    p, rendered["coverage"][p], frames[p], tracking_grid, learned[p]
                )
                for p in (Phase.WALKTHROUGH, Phase.UNSHUFFLE)
            }
            t = out["tracking"]["walkthrough"]
            log(
                f"    tracking ARI (walkthrough) CSR {t['csr']:.3f}, No-Update {t['no_update']:.3f}, "
                f"Opt {t['opt']:.3f} at {t['opt_threshold']:g}, 3D {t['csr_3d_gt']:.3f}; learned boxes "
                f"{t['csr_learned']:.3f}, 3D {t['csr_3d_learned']:.3f}"
            )
        return out

    def last_frames(
        self, trajectory: str, boxes: str, encoder: str = "shipped"
    ) -> tuple[dict[Phase, list[Observation]], dict[Phase, list[Frame]]]:
        """The observations and encoded frames of the last episode run, for one (trajectory, boxes, encoder)
        it used (KeyError otherwise): calibration re-builds graphs from them without simulating again."""
        if self._last_episode is None:
            raise KeyError("no episode has run yet")
        _, rendered, encoded = self._last_episode
        return rendered[trajectory], encoded[(trajectory, boxes, encoder)]

    def tracking(
        self,
        phase: Phase,
        observations: Sequence[Observation],
        frames: Sequence[Frame],
        grid: Sequence[float],
        learned_frames: Sequence[Frame] | None = None,
    ) -> dict[str, float]:
        """Within-trajectory clustering ARI (ground-truth boxes): CSR at the configured threshold, No-Update
        (features frozen at first sight) and Opt (the best threshold of `grid` and the configured one for this
        sequence: an oracle, never below CSR); then CSR with 3D grounding (noisy depth) on the same boxes
        (csr_3d_gt) and, with learned_frames, CSR on the learned detector's boxes without and with 3D
        (csr_learned, csr_3d_learned; scored on the boxes that overlap an object)."""

        def ari(mapping: MapConfig) -> float:
            return phase_ari(build_phase(phase, observations, frames, mapping, False))

        thresholds = sorted({*grid, self.mapping.match_threshold})
        by_threshold = {t: ari(replace(self.mapping, match_threshold=t)) for t in thresholds}
        best = max(by_threshold, key=lambda t: by_threshold[t])
        out = {
            "csr": by_threshold[self.mapping.match_threshold],
            "no_update": ari(replace(self.mapping, averaging="first")),
            "opt": by_threshold[best],
            "opt_threshold": best,
            "boxes": int(sum(len(f.instance_ids) for f in frames)),
            "instances": len({int(i) for f in frames for i in f.instance_ids.tolist()}),
        }
        for name, frames_ in (("gt", frames), ("learned", learned_frames)):
            if frames_ is None:
                continue
            if name == "learned":
                out["csr_learned"] = phase_ari(build_phase(phase, observations, frames_, self.mapping, False))
            out[f"csr_3d_{name}"] = phase_ari(
                build_phase(phase, observations, frames_, self.mapping, False, "noisy")
            )
        return out

    def _encode(self, observations: Sequence[Observation], boxes: str, encoder: str) -> list[Frame]:
        detect, enc = self.detectors[boxes], self.encoders[encoder]
        frames = []
        for obs in observations:
            b, ids = detect.detect(obs.rgb, obs.boxes, obs.instance_ids)
            grounding = {
                mode: detect.ground(b, depth, obs.camera_pose, self.intrinsics)
                for mode, depth in (("noisy", obs.depth), ("perfect", obs.depth_true))
            }
            features = enc.encode_frame(obs.rgb, b)
            colour = colour_signatures(obs.rgb, features.boxes)
            frames.append(Frame(b, np.asarray(ids, np.int64), features, grounding, colour))
        return frames

    def _setting(
        self,
        episode: Episode,
        setting: Setting,
        observations: dict[Phase, list[Observation]],
        frames: dict[Phase, list[Frame]],
        moved_threshold: float,
        execute: bool,
        sweep: Sequence[float],
        figure: bool = False,
    ) -> dict[str, Any]:
        mapping = replace(self.mapping, averaging=setting.averaging)
        gt = setting.matching == "gt"
        built = {
            p: build_phase(
                p,
                observations[p],
                frames[p],
                mapping,
                gt,
                setting.depth,
                setting.colour_weight,
                setting.node_colour_weight,
            )
            for p in (Phase.WALKTHROUGH, Phase.UNSHUFFLE)
        }
        w, u = built[Phase.WALKTHROUGH], built[Phase.UNSHUFFLE]
        moved_truth = {int(i) for i in episode.moved}
        seen = {
            p.name.lower(): {int(i) for o in observations[p] for i in o.instance_ids.tolist()} for p in built
        }
        out: dict[str, Any] = {
            "frames": {p.name.lower(): len(observations[p]) for p in built},
            "nodes": {p.name.lower(): _num_nodes(b) for p, b in built.items()},
            "instances_seen": {k: len(v) for k, v in seen.items()},
            "ari": {p.name.lower(): phase_ari(b) for p, b in built.items()},
            "moved_seen_both": len(moved_truth & seen["walkthrough"] & seen["unshuffle"]),
            "moved_threshold": moved_threshold,
        }
        in_view = (seen["walkthrough"], seen["unshuffle"])
        if w.phase_map.scene_graph is None or u.phase_map.scene_graph is None:
            report = ChangeReport()
        else:
            geo = setting.geometric
            report = self._changes(w, u, gt, moved_threshold, geo, setting.change)
            if sweep:
                grid = MOVED_DISTANCE_GRID if geo else sweep
                out["sweep"] = {
                    f"{t:g}": _moved_scores(
                        self._changes(w, u, gt, t, geo, setting.change), w, u, moved_truth, in_view
                    )
                    for t in grid
                }
        out["changes"] = _moved_scores(report, w, u, moved_truth, in_view)
        if not execute:
            return out
        fused = fuse_state_graphs(w.phase_map.state_graph, u.phase_map.state_graph)
        pickup, place = moved_positions(report)
        # What each moved object looks like where it belongs: a box of a node unlike it is no Pickup target.
        pairs = [(m.walkthrough_node, m.unshuffle_node) for m in report.moved]
        references = {p: {} for p in built}
        references[Phase.UNSHUFFLE] = pickup_references(pairs, w.phase_map.scene_graph)
        boxes: dict[Phase, ViewIndex] = {p: {} for p in built}
        similarities: dict[tuple[int, int], float] = {}
        refused: RefusedViews = {}
        for p, b in built.items():
            nodes = pickup if p == Phase.UNSHUFFLE else place
            for obs, frame, assignment in zip(observations[p], frames[p], b.assignments, strict=True):
                lifted = frame.grounding.get(setting.depth, (None, None))[0]
                features = frame_object_features(frame, setting.colour_weight) if references[p] else None
                add_views(boxes[p], fused, obs.pose, assignment, frame.boxes, lifted, nodes,
                          features=features, references=references[p], similarities=similarities,
                          refused=refused)  # fmt: skip
        add_fallback_views(boxes[Phase.UNSHUFFLE], refused, similarities)
        # The agent starts where the unshuffle exploration left it, in the shuffled room.
        self.env.reset(episode, Phase.UNSHUFFLE)
        self.env.set_agent_pose(observations[Phase.UNSHUFFLE][-1].pose)
        # RoomR's unshuffle phase has 500 steps in all: what the exploration took is not left for the plan.
        explored = max(len(observations[Phase.UNSHUFFLE]) - 1, 0)
        execution = execute_plan(
            self.env, fused, pairs, boxes[Phase.UNSHUFFLE], boxes[Phase.WALKTHROUGH],
            max(self.max_actions - explored, 0), pickup_positions=pickup, place_positions=place,
            pickup_similarities=similarities,
        )  # fmt: skip
        end_poses = self.env.current_object_poses()
        metrics = episode_metrics(episode.poses(Phase.WALKTHROUGH), episode.poses(Phase.UNSHUFFLE), end_poses)
        # Where every object ended (position, quaternion w x y z): the episode can be scored again later.
        out["end_poses"] = {
            str(i): [round(float(v), 6) for v in (*pose.position, *pose.quaternion)]
            for i, pose in sorted(end_poses.items())
        }
        out["execution"] = {k: v for k, v in asdict(execution).items() if k not in ("trace", "poses")}
        out["metrics"] = _metrics_dict(metrics)
        if figure:
            from csr_ros.viz.episode_figure import FrameView, rearrangement_figure

            views = {
                p: [
                    FrameView(o.rgb, f.boxes, f.instance_ids, a)
                    for o, f, a in zip(observations[p], frames[p], b.assignments, strict=True)
                ]
                for p, b in built.items()
            }
            self.figure = rearrangement_figure(
                episode, setting.name, observations, views, built, report, execution, out
            )
        return out

    def _changes(
        self,
        w: PhaseResult,
        u: PhaseResult,
        gt: bool,
        moved: float,
        geometric: bool = False,
        overrides: Sequence[tuple[str, float]] = (),
    ) -> ChangeReport:
        """The change report; `moved` is the row's calibrated value: the scene-feature threshold, or with
        geometry the moved distance (metres); `overrides`: the row's own change-rule values."""
        matching = gt_object_matching(w, u) if gt else None
        geometry = self.change_geometry(moved, overrides) if geometric else None
        return detect_changes(
            w.phase_map.scene_graph,
            u.phase_map.scene_graph,
            self.change.object_match_threshold,
            self.change.moved_threshold if geometric else moved,
            object_matching=matching,
            geometry=geometry,
        )

    def change_geometry(
        self, moved_distance: float, overrides: Sequence[tuple[str, float]] = ()
    ) -> ChangeGeometry:
        """The geometric rule even when the configuration turns it off (the 3D rows always use it)."""
        return replace(
            self.change, use_geometry=True, moved_distance_m=moved_distance, **dict(overrides)
        ).geometry()


def _num_nodes(built: PhaseResult) -> int:
    graph = built.phase_map.scene_graph
    return 0 if graph is None else graph.num_nodes


def _moved_scores(
    report: ChangeReport, w: PhaseResult, u: PhaseResult, truth: set[int], seen: tuple[set[int], set[int]]
) -> dict[str, Any]:
    """Moved objects found and flagged, and why each missed one was missed (`metrics.MISS_CAUSES`); `seen`:
    the instances in view in the walkthrough and in the unshuffle."""
    flagged = [(m.walkthrough_node, m.unshuffle_node) for m in report.moved]
    precision, recall, f1 = moved_f1(flagged, w.node_instance, u.node_instance, truth)
    correct = len(moved_found(flagged, w.node_instance, u.node_instance, truth))
    matches = [(m.walkthrough_node, m.unshuffle_node, m.moved) for m in report.matches]
    detected = (w.instances_detected, u.instances_detected)
    causes = moved_miss_causes(matches, report.gone, report.appeared, w.node_instance, u.node_instance,
                               truth, seen, detected)  # fmt: skip
    return {
        "matched": len(report.matches),
        "flagged": len(flagged),
        "correct": correct,
        "precision": precision,
        "recall": recall,
        "f1": f1,
        "missed": {cause: sum(c == cause for c in causes.values()) for cause in MISS_CAUSES},
    }


def _metrics_dict(m: RoomRMetrics) -> dict[str, Any]:
    return {
        "success": bool(m.success),
        "fixed_strict": float(m.fixed_strict),
        "misplaced": float(m.misplaced),
        "energy": float(m.energy_fraction),
        "start_misplaced": int(m.num_start_misplaced),
        "end_misplaced": int(m.num_end_misplaced),
        "fixed": int(sum(o.fixed for o in m.per_object.values())),
        "newly_misplaced": len(m.newly_misplaced),
    }


def _short(r: dict[str, Any]) -> str:
    c = r["changes"]
    text = f"moved found {c['correct']}/{c['flagged']} flagged"
    if "metrics" in r:
        m = r["metrics"]
        text += (
            f", {r['execution']['actions']} actions, success {int(m['success'])}, "
            f"fixed {m['fixed_strict']:.2f}, misplaced {m['misplaced']:.2f}, E {m['energy']:.2f}"
        )
    return text


# ----------------------------------------------------------------------------------------- summary

METRIC_COLUMNS = (
    ("success", "Success"),
    ("fixed_strict", "%FixedStrict"),
    ("misplaced", "%Misplaced"),
    ("energy", "%E"),
)


def change_totals(changes: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Change-detection scores (`_moved_scores`) summed over episodes: moved objects found, pairs flagged
    and, when every episode counted them, the misses per cause (episodes recorded before the causes were
    counted have none: then no "missed")."""
    out: dict[str, Any] = {
        "moved_found": sum(c["correct"] for c in changes),
        "flagged": sum(c["flagged"] for c in changes),
    }
    if all("missed" in c for c in changes):
        out["missed"] = {k: sum(c["missed"][k] for c in changes) for k in MISS_CAUSES}
    return out


def summarize(episodes: Sequence[dict[str, Any]], settings: Sequence[Setting]) -> list[dict[str, Any]]:
    """Mean RoomR metrics (in %) per row, as in the paper's Table 1, plus change-detection recall."""
    rows = []
    names = [NO_OP] + [s.name for s in settings]
    for name in names:
        per = [e[NO_OP] if name == NO_OP else e["settings"][name]["metrics"] for e in episodes]
        row: dict[str, Any] = {"row": name, "episodes": len(per)}
        for key, _ in METRIC_COLUMNS:
            values = [float(m[key]) for m in per]
            row[key] = 100.0 * float(np.mean(values)) if values else math.nan
        if name != NO_OP:
            row.update(change_totals([e["settings"][name]["changes"] for e in episodes]))
            row["moved_total"] = sum(len(e["moved"]) for e in episodes)
            aris = [v for e in episodes for v in e["settings"][name]["ari"].values() if not math.isnan(v)]
            row["ari"] = float(np.mean(aris)) if aris else math.nan  # tiny phases: no ARI at all
            row["actions"] = float(np.mean([e["settings"][name]["execution"]["actions"] for e in episodes]))
        rows.append(row)
    return rows
