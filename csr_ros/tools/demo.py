"""csr_demo: the main job. Replays a shipped episode (walkthrough, then unshuffle) through the CSR node graph,
each node its own process, with the shipped checkpoints, and writes a result folder:

    changes.json   the ChangeReport (matched objects, similarities, moved flags)
    plan.json      the RearrangementPlan (per moved object: actions to it, Pickup, actions back, Place)
    summary.json   the run against the bag's ground truth (nodes vs instances seen, moved found, plan)
    summary.png    walkthrough vs unshuffle frames of every truly moved object, flagged nodes marked
    graphs/        the saved scene + state graphs of both phases (graph_builder's autosave, npz + JSON)
    recording/     everything the pipeline published on its output topics (mcap, readable by rosbags)

    csr_demo [--episode bags/room200000] [--out runs/demo] [--rate 1.0] [--pace 2] [--params config/csr.yaml]

The replay waits for the pipeline (--pace 2: at most two frames without their graph update), so every frame
is merged whatever the CPU; --pace 0 plays at --rate only, like a live camera, and a slow CPU drops frames.
"""

from __future__ import annotations

import argparse
import os
import shlex
import shutil
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from csr_ros import processes
from csr_ros.bag.episode_bag import write_json_atomic
from csr_ros.bag.reader import BagError, check_bag_definitions, decode, open_bag, read_episode
from csr_ros.config import default_config_path, default_episode
from csr_ros.model.checkpoint import shipped_checkpoint
from csr_ros.model.detector import greedy_assignment
from csr_ros.nodes.conversions import boxes_from_msg, stamp_to_ns
from csr_ros.pipeline import score_run
from csr_ros.tools import launch
from csr_ros.viz.episode_figure import FrameView, draw_real_summary, draw_summary, save_png

RECORDED_TOPICS = ("/csr/plan", "/csr/changes", "/csr/graph_updates", "/csr/detections")


def message_dict(msg: Any) -> Any:
    """A decoded (rosbags) message as plain JSON data."""
    if hasattr(msg, "__dataclass_fields__"):
        return {k: message_dict(getattr(msg, k)) for k in msg.__dataclass_fields__ if k != "__msgtype__"}
    if isinstance(msg, np.ndarray):
        return msg.tolist()
    if isinstance(msg, list | tuple):
        return [message_dict(v) for v in msg]
    if isinstance(msg, float) and not np.isfinite(msg):
        return None
    return msg


def read_recording(path: Path) -> dict[str, list[Any]]:
    """Decoded messages of the recording, by topic, in receive order."""
    out: dict[str, list[Any]] = {t: [] for t in RECORDED_TOPICS}
    with open_bag(path) as bag:
        for message in bag.messages([t for t in RECORDED_TOPICS if t in bag.topics]):
            out[message.topic].append(decode(message))
    return out


def recorded_outputs(recording: dict[str, list[Any]]) -> tuple[dict, dict, Any, Any]:
    """The run's detections by stamp, graph updates by (episode, phase, step), and its last change report
    and plan (None when none came)."""
    detections = {stamp_to_ns(d.header.stamp): d for d in recording["/csr/detections"]}
    updates = {(u.episode_id, int(u.phase), int(u.step_index)): u for u in recording["/csr/graph_updates"]}
    changes = recording["/csr/changes"][-1] if recording["/csr/changes"] else None
    plan = recording["/csr/plan"][-1] if recording["/csr/plan"] else None
    return detections, updates, changes, plan


def summarize(episode: Path, recording: dict[str, list[Any]]) -> tuple[dict[str, Any], np.ndarray]:
    """Score the recorded run against the episode's ground truth; returns (summary, picture). A real
    sequence (csr_import: no ground truth, nothing moved) gets summarize_real."""
    phases = {name: read_episode(episode / name) for name in ("walkthrough", "unshuffle")}
    if phases["walkthrough"].metadata.get("episode", {}).get("real"):
        return summarize_real(phases, recording)
    detections, updates, changes, plan = recorded_outputs(recording)
    frames: dict[str, tuple[list[np.ndarray], list[np.ndarray]]] = {}
    views: dict[str, list[FrameView]] = {}
    seen: dict[str, set[int]] = {}
    detected = covered = truth_boxes = 0
    for name, phase in phases.items():
        ids, assignments, frame_views = [], [], []
        seen[name] = {int(i) for step in phase.steps for i in step.instance_ids}
        truth_boxes += sum(len(step.boxes) for step in phase.steps)
        for step in phase.steps:
            update = updates.get((phase.episode_id, int(phase.phase), step.step_index))
            det = detections.get(step.stamp_ns)
            if update is None or det is None:
                continue  # a frame the pipeline did not merge (counted by the frames number)
            inst = np.array([d.instance_id for d in det.detections], np.int64)
            boxes = boxes_from_msg(det)
            if np.any(inst < 0):  # a learned detector's boxes: their true instance by overlap, for scoring
                inst = greedy_assignment(boxes, step.boxes, step.instance_ids)
            detected += len(boxes)
            covered += int((inst >= 0).sum())
            nodes = np.asarray(update.assignment, np.int64)
            ids.append(inst)
            assignments.append(nodes)
            frame_views.append(FrameView(step.rgb, boxes, inst, nodes))
        frames[name] = (ids, assignments)
        views[name] = frame_views
    moved_pairs = (
        [(m.walkthrough_node_id, m.unshuffle_node_id) for m in changes.matches if m.moved] if changes else []
    )
    truth = [int(i) for i in phases["walkthrough"].metadata["episode"]["moved"]]
    summary = score_run(frames, moved_pairs, len(changes.matches) if changes else 0, None, truth, seen)
    summary["detection"] = {
        "boxes": detected, "on_an_object": covered, "true_boxes": truth_boxes,
        "precision": covered / max(1, detected), "recall": covered / max(1, truth_boxes),
    }  # fmt: skip
    for name, phase in phases.items():
        summary[name]["frames_in_bag"] = len(phase.steps)
    if plan is not None:
        summary["plan"] = {
            "objects": len(plan.objects),
            "reachable": sum(bool(o.reachable) for o in plan.objects),
            "actions": len(plan.actions),
            "actions_per_object": [
                len(o.actions_to_object) + len(o.actions_to_goal) + 2 for o in plan.objects
            ],
        }
    objects = phases["walkthrough"].metadata["episode"].get("objects", {})
    names = {int(k): v.get("family", "") for k, v in objects.items()}
    found = {p["walkthrough_instance"] for p in summary["moved"]["pairs"] if p["correct"]}
    picture = draw_summary(
        views["walkthrough"], views["unshuffle"], truth,
        {w for w, _ in moved_pairs}, {u for _, u in moved_pairs}, found, summary_lines(summary), names,
    )  # fmt: skip
    return summary, picture


def summarize_real(
    phases: dict[str, Any], recording: dict[str, list[Any]]
) -> tuple[dict[str, Any], np.ndarray]:
    """A run on a real static sequence: the map's size and its growth over the frames (does it stop growing
    when the camera sees the same things again?), and what was flagged as moved, every flag a false alarm
    (nothing moved); the picture shows frames with node ids and the growth."""
    detections, updates, changes, plan = recorded_outputs(recording)
    moved = [m for m in changes.matches if m.moved] if changes else []
    flagged = {
        "walkthrough": {m.walkthrough_node_id for m in moved},
        "unshuffle": {m.unshuffle_node_id for m in moved},
    }
    summary: dict[str, Any] = {"real": True}
    views: dict[str, list[FrameView]] = {}
    counts: dict[str, list[int]] = {}
    boxes = 0
    for name, phase in phases.items():
        nodes: set[int] = set()
        views[name], counts[name] = [], []
        for step in phase.steps:
            update = updates.get((phase.episode_id, int(phase.phase), step.step_index))
            det = detections.get(step.stamp_ns)
            if update is None or det is None:
                continue  # a frame the pipeline did not merge (counted by the frames number)
            found = boxes_from_msg(det)
            assignment = np.asarray(update.assignment, np.int64)
            if len(assignment) != len(found):  # not this frame's detections (the stamps collide)
                continue
            nodes.update(int(n) for n in assignment.tolist())
            boxes += len(found)
            counts[name].append(len(nodes))
            views[name].append(FrameView(step.rgb, found, np.full(len(found), -1, np.int64), assignment))
        half = counts[name][len(counts[name]) // 2 - 1] if len(counts[name]) >= 2 else 0
        summary[name] = {
            "frames": len(counts[name]), "frames_in_bag": len(phase.steps), "nodes": len(nodes),
            "nodes_after_half": half, "nodes_over_time": counts[name],
        }  # fmt: skip
    matched = len(changes.matches) if changes else 0
    summary["detection"] = {"boxes": boxes}
    summary["moved"] = {
        "ground_truth": [], "matched": matched, "flagged": len(moved),
        "false_alarm_rate": len(moved) / max(1, matched),
        # per object of the walkthrough map: the "1 object in 20" reading
        "false_alarms_per_node": len(moved) / max(1, summary["walkthrough"]["nodes"]),
        "pairs": [{"walkthrough_node": m.walkthrough_node_id, "unshuffle_node": m.unshuffle_node_id,
                   "evidence": m.evidence} for m in moved],
    }  # fmt: skip
    if plan is not None:
        summary["plan"] = {
            "objects": len(plan.objects),
            "reachable": sum(bool(o.reachable) for o in plan.objects),
            "actions": len(plan.actions),
            "with_target_poses": sum(bool(o.pickup_pose_valid and o.place_pose_valid) for o in plan.objects),
        }
    picture = draw_real_summary(views, flagged, counts, summary_lines(summary))
    return summary, picture


def summary_lines(summary: dict[str, Any]) -> list[str]:
    if summary.get("real"):
        return real_summary_lines(summary)
    lines = []
    for name in ("walkthrough", "unshuffle"):
        s = summary[name]
        lines.append(
            f"{name}: {s['nodes']} nodes for {s['instances_seen']} ground-truth instances seen "
            f"({s['frames']}/{s.get('frames_in_bag', s['frames'])} frames merged)"
        )
    if "detection" in summary:
        d = summary["detection"]
        lines.append(
            f"detection: {d['boxes']} boxes, {d['on_an_object']} on a true object (IoU >= 0.5): precision "
            f"{d['precision']:.2f}, recall {d['recall']:.2f} of {d['true_boxes']} true boxes"
        )
    m = summary["moved"]
    lines.append(
        f"moved: {m['true_positives']} of {len(m['ground_truth'])} truly moved objects found "
        f"({m['flagged']} flagged; missed {m['missed']})"
    )
    lines.append(plan_line(summary, "{objects} objects, {reachable} reachable, {actions} actions in all"))
    return lines


def plan_line(summary: dict[str, Any], template: str) -> str:
    """The summary's plan line: `template` filled from the plan's numbers, or that none came."""
    return "plan: " + (template.format(**summary["plan"]) if "plan" in summary else "none received")


def real_summary_lines(summary: dict[str, Any]) -> list[str]:
    lines = []
    for name in ("walkthrough", "unshuffle"):
        s = summary[name]
        lines.append(
            f"{name}: {s['nodes']} nodes ({s['nodes_after_half']} after half of its frames; "
            f"{s['frames']}/{s['frames_in_bag']} frames merged)"
        )
    m = summary["moved"]
    lines.append(
        f"moved: {m['flagged']} objects flagged in a static scene (false alarms): "
        f"{100 * m['false_alarms_per_node']:.1f} % of the walkthrough map's "
        f"{summary['walkthrough']['nodes']} nodes, {100 * m['false_alarm_rate']:.0f} % of the "
        f"{m['matched']} matched across the phases"
    )
    lines.append(
        plan_line(summary, "{objects} objects, {with_target_poses} with target poses, {actions} grid actions")
    )
    return lines


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="csr_demo", description=__doc__.splitlines()[0])
    parser.add_argument(
        "--episode", type=Path, default=None, help="episode folder with walkthrough/ and unshuffle/"
    )
    parser.add_argument("--out", type=Path, default=Path("runs/demo"), help="result folder (replaced)")
    parser.add_argument("--rate", type=float, default=1.0, help="bag playback rate (1.0 = as recorded, 5 Hz)")
    parser.add_argument("--pace", type=int, default=2, metavar="N",
                        help="frames in flight before the replay waits for their graph updates (0: do "
                        "not wait)")  # fmt: skip
    parser.add_argument(
        "--params", type=Path, default=None, help="ROS parameter file (default: config/csr.yaml)"
    )
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="NODE.PARAM=VALUE")
    parser.add_argument(
        "--timeout", type=float, default=120.0, help="seconds to wait for the plan after the bag"
    )
    args = parser.parse_args(argv)
    episode = args.episode or default_episode()
    try:
        for name in ("walkthrough", "unshuffle"):
            if not (episode / name).exists():
                raise FileNotFoundError(f"episode {episode} has no {name} bag")
            check_bag_definitions(episode / name)  # not a node graph left waiting for skipped steps
        shipped = {
            "scene_checkpoint": shipped_checkpoint("scene"),
            "object_checkpoint": shipped_checkpoint("object"),
            "detector.checkpoint": shipped_checkpoint("detector"),
        }
        for key, path in shipped.items():
            if not path.is_file() and not any(key in o for o in args.overrides):
                raise FileNotFoundError(f"shipped checkpoint missing: {path} (set {key} to use another)")
    except (FileNotFoundError, BagError) as exc:
        print(f"[csr_demo] error: {exc}", file=sys.stderr)
        return 2
    out = args.out
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.setdefault(
        "OPENBLAS_NUM_THREADS", "1"
    )  # small matmuls: threads only stall (docs/benchmarks.md)
    recorder = [*processes.module_command("csr_ros.tools.echo"), *RECORDED_TOPICS, "--record",
                str(out / "recording"), "--count", "1", "--until-topic", "/csr/plan", "--quiet"]  # fmt: skip
    launch_args = [
        "--bags", str(episode / "walkthrough"), str(episode / "unshuffle"), "--rate", str(args.rate),
        "--pace", str(args.pace), "--params", str(args.params or default_config_path()),
        "--set", f"graph_builder.autosave_dir={out / 'graphs'}",
        *[a for o in args.overrides for a in ("--set", o)],
        "--until", "recorder", "--extra", f"recorder={shlex.join(recorder)}",
        "--drain-timeout", str(args.timeout),
    ]  # fmt: skip
    print(
        f"[csr_demo] replaying {episode} through the node graph at {args.rate:g}x"
        + (f", at most {args.pace} frames in flight" if args.pace else "")
        + f"; results in {out}",
        flush=True,
    )
    t0 = time.monotonic()
    code = launch.main(launch_args)
    elapsed = time.monotonic() - t0
    if code != 0:
        print(f"[csr_demo] the node graph exited with code {code}", file=sys.stderr)
        return code
    try:
        recording = read_recording(out / "recording")
        summary, picture = summarize(episode, recording)
    except (BagError, FileNotFoundError, KeyError, IndexError) as exc:
        print(f"[csr_demo] cannot read the run's recording: {exc}", file=sys.stderr)
        return 1
    summary["wall_time_s"] = round(elapsed, 1)
    summary["episode"] = str(episode)
    write_json_atomic(
        out / "changes.json",
        message_dict(recording["/csr/changes"][-1]) if recording["/csr/changes"] else None,
    )
    write_json_atomic(
        out / "plan.json", message_dict(recording["/csr/plan"][-1]) if recording["/csr/plan"] else None
    )
    write_json_atomic(out / "summary.json", summary)
    save_png(str(out / "summary.png"), picture)
    print(f"[csr_demo] done in {elapsed:.0f} s", flush=True)
    for line in summary_lines(summary):
        print(f"[csr_demo] {line}", flush=True)
    print(f"[csr_demo] wrote {out}/changes.json, plan.json, summary.json, summary.png, graphs/, recording/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
