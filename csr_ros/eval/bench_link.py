"""bench_link: what the node graph sends between two machines, per frame and per second, by topic: the bag's
camera topics as recorded, and the detections and local graphs of real frames at 5 and 10 boxes, serialized
exactly as the nodes publish them (rclpy.serialization.serialize_message, CDR). docs/multi_host.md.

    bench_link [--episode bags/room200000] [--boxes 5,10] [--frames 3] [--threads 1] [--recording DIR]
               [--json out.json]

The frames are walkthrough frames in which the proposals backend finds N boxes (filtered as the detector
node filters them; the ground truth has fewer than 10 in every frame); the detections carry the 3D grounding
and the coarse depth view as the detector sends them, and the local graph the shipped encoder's features.
Per second is per frame times the bag's frame rate. With --recording (a csr_echo recording, e.g. csr_demo's
runs/demo/recording) its topics' mean sizes are printed too (graph updates, changes, plan). For each way of
splitting the graph between a robot and a server, the sum of the topics that cross: only the camera on the
robot, the detector on the robot too, detector and encoder on the robot (what test/e2e/test_two_hosts.py
runs).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from csr_ros.bag.reader import decode, open_bag, read_episode
from csr_ros.config import default_episode
from csr_ros.eval.report import format_table, machine, positive_int_list, write_json
from csr_ros.nodes.conversions import detections_to_msg, local_graph_to_msg, make_header, stamp_to_ns

CAMERA_TOPICS = ("/camera/image_raw/compressed", "/camera/depth/image_raw/compressedDepth", "/camera/pose",
                 "/camera/camera_info")  # fmt: skip
STEP_TOPIC = "/agent/step"
# Which topics cross the link for each split (robot | server); the graph updates go back when paced.
SPLITS = {
    "camera | detector..planner": (*CAMERA_TOPICS, STEP_TOPIC),
    "camera, detector | encoder..planner": ("/camera/image_raw/compressed", "/csr/detections", STEP_TOPIC),
    "camera, detector, encoder | graph_builder..planner": ("/csr/local_graph", STEP_TOPIC),
}


def bag_sizes(bag_path: Path) -> tuple[dict[str, float], float]:
    """Mean CDR bytes per message of every recorded topic, and the bag's frame rate (images per second)."""
    totals: dict[str, list[int]] = {}
    stamps = []
    with open_bag(bag_path) as bag:
        for message in bag.messages():
            totals.setdefault(message.topic, []).append(len(message.rawdata))
            if message.topic == CAMERA_TOPICS[0]:
                stamps.append(stamp_to_ns(decode(message).header.stamp))
    span = (max(stamps) - min(stamps)) / 1e9
    return {t: float(np.mean(v)) for t, v in totals.items()}, (len(stamps) - 1) / span


def frame_sizes(bag_path: Path, boxes: Sequence[int], frames: int, threads: int) -> dict[int, dict[str, Any]]:
    """Per box count: mean serialized bytes of the DetectionArray and LocalGraph of `frames` real frames with
    that many boxes, the raw (uncompressed) Image, and the LocalGraph's share of float32 features."""
    import torch
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import Image

    from csr_ros.model.checkpoint import shipped_checkpoint
    from csr_ros.model.inference import FrameEncoder, to_local_graph
    from csr_ros.pipeline import FrameDetector, load_colour_weight, load_pipeline_configs, phase_intrinsics

    torch.set_num_threads(threads)
    detection, _, _ = load_pipeline_configs()
    encoder = FrameEncoder(
        shipped_checkpoint("scene"),
        shipped_checkpoint("object"),
        bf16="auto",
        colour_weight=load_colour_weight(),
    )
    phase = read_episode(bag_path)
    intrinsics = phase_intrinsics(phase)
    out: dict[int, dict[str, Any]] = {}
    for n in boxes:
        # Classical proposals: they find N boxes in most frames (the bag's truth has fewer than 10 in all);
        # a message's size depends only on its box count, not on which boxes.
        detector = FrameDetector(dataclasses.replace(detection, backend="proposals", max_detections=n))
        chosen = []
        for step in phase.steps[:: max(1, len(phase.steps) // (4 * frames))]:
            kept, ids = detector(step, intrinsics)
            if len(kept) == n:
                chosen.append((step, kept, ids))
        if not chosen:
            raise ValueError(f"no frame of {bag_path} has {n} boxes")
        chosen = [chosen[int(i)] for i in np.linspace(0, len(chosen) - 1, min(frames, len(chosen)))]
        det_bytes, local_bytes, feature_bytes = [], [], []
        for step, kept, ids in chosen:
            h, w = step.rgb.shape[:2]
            lifted, view = detector.ground(kept, step.depth, step.camera_pose, intrinsics)
            det = detections_to_msg(kept, make_header(step.stamp_ns, "camera"), w, h, instance_ids=ids,
                                    lifted=lifted, view=view)  # fmt: skip
            local = to_local_graph(encoder.encode_frame(step.rgb, kept), step.step_index, ids, lifted, view)
            msg = local_graph_to_msg(local, det, phase.episode_id, phase.phase)
            det_bytes.append(len(serialize_message(det)))
            local_bytes.append(len(serialize_message(msg)))
            feature_bytes.append(
                4 * (len(msg.node_features) + len(msg.edge_features) + len(msg.object_features))
            )
        step = phase.steps[0]
        h, w = step.rgb.shape[:2]
        header = make_header(step.stamp_ns, "camera")
        raw = Image(header=header, height=h, width=w, encoding="rgb8", step=3 * w, data=step.rgb.tobytes())
        out[n] = {
            "frames": len(chosen),
            "frame_steps": [int(c[0].step_index) for c in chosen],
            "/csr/detections": float(np.mean(det_bytes)),
            "/csr/local_graph": float(np.mean(local_bytes)),
            "local_graph_feature_bytes": float(np.mean(feature_bytes)),
            "raw_image": float(len(serialize_message(raw))),
            "feature_dim": int(local.feature_dim),
            "object_feature_dim": int(local.object_feature_dim),
        }
    return out


def recording_sizes(path: Path) -> dict[str, float]:
    """Mean bytes per message of every topic of a csr_echo recording."""
    sizes: dict[str, list[int]] = {}
    with open_bag(path) as bag:
        for message in bag.messages():
            sizes.setdefault(message.topic, []).append(len(message.rawdata))
    return {t: float(np.mean(v)) for t, v in sizes.items()}


def kb(value: float) -> str:
    return f"{value / 1000:.1f}"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bench_link", description=__doc__.splitlines()[0])
    parser.add_argument(
        "--episode", type=Path, default=None, help="episode folder (default: bags/room200000)"
    )
    parser.add_argument("--boxes", type=positive_int_list, default=[5, 10], help="box counts, e.g. 5,10")
    parser.add_argument("--frames", type=int, default=3, help="frames measured per box count")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads for the encoder")
    parser.add_argument("--recording", type=Path, default=None, help="a csr_echo recording to size too")
    parser.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    args = parser.parse_args(argv)
    bag = (args.episode or default_episode()) / "walkthrough"
    bag_topics, fps = bag_sizes(bag)
    per_n = frame_sizes(bag, args.boxes, args.frames, args.threads)
    print(f"[bench_link] {bag}, {fps:.1f} frames/s; {machine()}")
    rows = [[t, kb(s), kb(s * fps)] for t, s in sorted(bag_topics.items())]
    first = per_n[args.boxes[0]]
    rows.append(["raw sensor_msgs/Image (not sent)", kb(first["raw_image"]), kb(first["raw_image"] * fps)])
    for n, r in per_n.items():
        for topic in ("/csr/detections", "/csr/local_graph"):
            rows.append([f"{topic} ({n} boxes)", kb(r[topic]), kb(r[topic] * fps)])
        features = r["local_graph_feature_bytes"]
        rows.append([f"  of which float32 features ({n} boxes)", kb(features), kb(features * fps)])
        half = r["/csr/local_graph"] - features / 2
        rows.append([f"/csr/local_graph as float16 ({n} boxes)", kb(half), kb(half * fps)])
    recorded = recording_sizes(args.recording) if args.recording else {}
    for topic, size in sorted(recorded.items()):
        rows.append([f"{topic} (recording)", kb(size), kb(size * fps)])
    print(format_table(["topic", "kB/frame", "kB/s"], rows))
    split_rows = []
    for n, r in per_n.items():
        sizes = {**bag_topics, **{t: r[t] for t in ("/csr/detections", "/csr/local_graph")}}
        for split, topics in SPLITS.items():
            total = sum(sizes.get(t, 0.0) for t in topics)
            split_rows.append([split, str(n), kb(total), kb(total * fps), f"{total * fps * 8 / 1e6:.2f}"])
    print()
    print(format_table(["robot | server", "boxes", "kB/frame", "kB/s", "Mbit/s"], split_rows))
    write_json(args.json, {"bag": str(bag), "fps": fps, "machine": machine(), "bag_topics": bag_topics,
                           "per_boxes": per_n, "recording": recorded})  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
