"""bench_pipeline: frames/s and per-stage latency of the CSR pipeline through ROS (separate processes) against
the same work in-process, measured side by side in one run, plus CPU time and peak memory of every node.

    bench_pipeline [--episode bags/room200000] [--phase walkthrough] [--rate 4.0] [--pace N] [--seconds S]
                   [--boxes N] [--scene-checkpoint F --object-checkpoint F] [--json out.json]

In-process: detection filter, encode_frame and the M_CSR + state-graph update, frame by frame. Through ROS:
the bag is replayed at `rate` x its 5 Hz into detector -> encoder -> graph_builder; a recorder stamps the
arrival of every image, detection array, local graph and graph update, which gives each stage's latency per
frame. A rate above what the encoder sustains shows the saturated throughput and the drops it causes.
With --pace N the same replay runs once more with the bag_player waiting for the graph updates (at most N
frames in flight): the throughput the node graph sustains without dropping a frame. --boxes N makes the
detector give N boxes a frame (its N best, no score threshold), the load the encoder's cost is quoted at; the
checkpoint options run other encoders (a shared-trunk one, issue 22) in both.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from csr_ros import processes
from csr_ros.bag.reader import decode, open_bag, read_episode
from csr_ros.config import default_config_path, default_episode
from csr_ros.eval.report import checkpoint_option, format_table, machine, write_json
from csr_ros.model.checkpoint import resolve_checkpoint
from csr_ros.model.inference import FrameEncoder
from csr_ros.nodes.conversions import stamp_to_ns
from csr_ros.pipeline import load_colour_weight, load_pipeline_configs, run_phase

TOPICS = ("/camera/image_raw/compressed", "/csr/detections", "/csr/local_graph", "/csr/graph_updates")


@dataclass(frozen=True)
class Load:
    """What the pipeline runs on: boxes a frame (0: the detector's own choice) and the encoder checkpoints
    ('' = the shipped ones)."""

    boxes: int = 0
    scene_checkpoint: str = ""
    object_checkpoint: str = ""

    def detector_params(self) -> list[str]:
        return [f"max_detections:={self.boxes}", "score_threshold:=0.0"] if self.boxes else []

    def encoder_params(self) -> list[str]:
        given = {"scene_checkpoint": self.scene_checkpoint, "object_checkpoint": self.object_checkpoint}
        return [f"{k}:={v}" for k, v in given.items() if v]  # '-p k:=' (empty) does not parse


def in_process(bag: Path, threads: int, seconds: float = 0.0, load: Load = Load()) -> dict[str, float]:
    """The same work as the node graph (the detector backend of config/csr.yaml), frame by frame, through
    `pipeline.run_phase`; with `seconds`, the frames of the bag's first `seconds` only."""
    torch.set_num_threads(threads)
    detection, mapping, _ = load_pipeline_configs()
    if load.boxes:
        detection = replace(detection, max_detections=load.boxes, score_threshold=0.0)
    encoder = FrameEncoder(
        resolve_checkpoint(load.scene_checkpoint, "scene"),
        resolve_checkpoint(load.object_checkpoint, "object"),
        bf16="auto",
        colour_weight=load_colour_weight(),
    )
    phase = read_episode(bag)
    if seconds:
        first = phase.steps[0].stamp_ns
        phase = replace(phase, steps=[s for s in phase.steps if s.stamp_ns < first + int(seconds * 1e9)])
    timings: dict[str, list[float]] = {}
    t_start = time.perf_counter()
    run_phase(phase, encoder, detection, mapping, timings=timings)
    wall = time.perf_counter() - t_start
    total = np.sum([timings[k] for k in ("detect_ms", "encode_ms", "update_ms")], axis=0)
    return {
        "frames": len(phase.steps), "fps": len(phase.steps) / wall,
        **{k: float(np.median(timings[k])) for k in ("detect_ms", "encode_ms", "update_ms")},
        "total_ms": float(np.median(total)), "backend": detection.backend,
    }  # fmt: skip


def through_ros(
    bag: Path, rate: float, threads: int, work: Path, pace: int = 0, seconds: float = 0.0, load: Load = Load()
) -> tuple[dict[str, float], dict]:
    recording = work / "recording"
    echo = processes.module_command("csr_ros.tools.echo")
    recorder = [*echo, *TOPICS, "--record", str(recording), "--quiet"]
    launcher = processes.Launcher()
    params = default_config_path()
    specs = [
        processes.ProcessSpec(
            "detector",
            processes.node_command(
                "detector",
                params,
                [*processes.paced_params("detector", pace, load.detector_params()), *load.detector_params()],
            ),
        ),
        processes.ProcessSpec(
            "encoder",
            processes.node_command("encoder", params, [f"threads:={threads}", *load.encoder_params()]),
        ),
        processes.ProcessSpec(
            "graph_builder",
            processes.node_command("graph_builder", params, processes.paced_params("graph_builder", pace)),
        ),
        processes.ProcessSpec("recorder", recorder),
    ]
    items = processes.player_wait_for(
        ["detector", "encoder", "graph_builder"], {"/camera/image_raw/compressed": 1}
    )
    wait = f"wait_for:=[{', '.join(items)}]"  # the recorder subscribes to the image too
    extra = processes.pace_params(pace) + ([f"duration_s:={seconds}"] if seconds else [])
    player = processes.ProcessSpec(
        "bag_player",
        processes.node_command("bag_player", params, [f"bags:=[{bag}]", f"rate:={rate}", wait, *extra]),
    )
    code = processes.run(launcher, specs, player, until=None, drain_timeout_s=5.0)
    if code != 0:
        raise RuntimeError(f"the node graph exited with code {code}")
    arrivals: dict[str, dict[int, int]] = {t: {} for t in TOPICS}
    boxes: list[int] = []
    with open_bag(recording) as rec:
        for message in rec.messages([t for t in TOPICS if t in rec.topics]):
            msg = decode(message)
            stamp = stamp_to_ns(msg.header.stamp)
            arrivals[message.topic].setdefault(stamp, message.timestamp_ns)
            if message.topic == "/csr/detections":
                boxes.append(len(msg.detections))
    image, det, local, update = (arrivals[t] for t in TOPICS)
    done = [s for s in update if s in image and s in det and s in local]
    if not done:
        raise RuntimeError("no frame made it through the pipeline")

    def median_ms(a: dict[int, int], b: dict[int, int]) -> float:
        return float(np.median([(b[s] - a[s]) / 1e6 for s in done]))

    span = (max(update[s] for s in done) - min(image.values())) / 1e9
    result = {
        "frames_in": len(image), "frames": len(done), "fps": len(done) / span,
        "detector_ms": median_ms(image, det), "encoder_ms": median_ms(det, local),
        "graph_builder_ms": median_ms(local, update), "total_ms": median_ms(image, update),
        "boxes_per_frame": float(np.mean(boxes)) if boxes else 0.0,
    }  # fmt: skip
    return result, launcher.final_usage


def ros_row(label: str, r: dict[str, float]) -> list[str]:
    """One table row of a run through ROS."""
    stages = ("fps", "detector_ms", "encoder_ms", "graph_builder_ms", "total_ms")
    return [label, f"{r['frames']}/{r['frames_in']}", *(f"{r[k]:.1f}" for k in stages)]


def benchmark(
    episode: Path | None = None,
    phase: str = "walkthrough",
    rate: float = 4.0,
    threads: int = 1,
    seconds: float = 0.0,
    pace: int = 0,
    load: Load = Load(),
) -> dict[str, Any]:
    """The phase in-process, then through the node graph (and paced, with pace > 0); prints the tables and
    returns the numbers (machine, in_process, ros, ros_paced, usage)."""
    if pace < 0 or seconds < 0:
        raise ValueError("pace and seconds must be >= 0")
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    bag = (episode or default_episode()) / phase
    boxes = f"{load.boxes} boxes a frame" if load.boxes else "its own boxes"
    encoders = f"encoders {load.scene_checkpoint or 'shipped'} / {load.object_checkpoint or 'shipped'}"
    print(f"[bench_pipeline] {bag}, {machine()}, detector backend from config/csr.yaml ({boxes}), {encoders}",
          flush=True)  # fmt: skip
    local = in_process(bag, threads, seconds, load)
    with tempfile.TemporaryDirectory() as work:
        ros, usage = through_ros(bag, rate, threads, Path(work), seconds=seconds, load=load)
    paced = None
    if pace:
        with tempfile.TemporaryDirectory() as work:
            paced, _ = through_ros(bag, rate, threads, Path(work), pace, seconds, load)
    rows = [
        ["in-process", f"{local['frames']}/{local['frames']}", f"{local['fps']:.1f}",
         f"{local['detect_ms']:.1f}", f"{local['encode_ms']:.1f}", f"{local['update_ms']:.1f}",
         f"{local['total_ms']:.1f}"],
        ros_row(f"ROS at {rate:g}x", ros),
    ]  # fmt: skip
    if paced is not None:
        rows.append(ros_row(f"ROS at {rate:g}x, paced ({pace} in flight)", paced))
    headers = ["run", "frames merged", "frames/s", "detector ms", "encoder ms", "graph ms", "total ms"]
    print(format_table(headers, rows))
    print(f"boxes a frame through ROS: {ros['boxes_per_frame']:.1f} (mean)")
    print(f"ROS / in-process frames/s: {ros['fps'] / local['fps']:.2f} (median per-frame latency, same run)")
    if paced is not None:
        print(f"paced ROS / in-process frames/s: {paced['fps'] / local['fps']:.2f} (every frame merged)")
    usage_rows = [[n, f"{u['cpu_s']:.1f}", f"{u['peak_rss_mb']:.0f}"] for n, u in usage.items()]
    print(format_table(["process", "CPU s", "peak MB"], usage_rows))
    return {"machine": machine(), "in_process": local, "ros": ros, "ros_paced": paced, "usage": usage}


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bench_pipeline", description=__doc__.splitlines()[0])
    parser.add_argument(
        "--episode", type=Path, default=None, help="episode folder (default: the shipped one)"
    )
    parser.add_argument("--phase", default="walkthrough", choices=("walkthrough", "unshuffle"))
    parser.add_argument("--rate", type=float, default=4.0, help="ROS replay rate (x 5 Hz)")
    parser.add_argument(
        "--threads", type=int, default=1, help="torch threads, in-process and in the encoder node"
    )
    parser.add_argument(
        "--seconds", type=float, default=0.0, help="only the bag's first S seconds, both ways (0: all)"
    )
    paced_help = "also replay paced: at most N frames without their graph update (0: no)"
    parser.add_argument("--pace", type=int, default=0, metavar="N", help=paced_help)
    parser.add_argument(
        "--boxes",
        type=int,
        default=0,
        help="the detector's N best boxes a frame, no score threshold (0: its own)",
    )
    parser.add_argument("--scene-checkpoint", type=checkpoint_option, default="",
                        help="scene encoder checkpoint ('' = shipped)")  # fmt: skip
    parser.add_argument("--object-checkpoint", type=checkpoint_option, default="",
                        help="object encoder checkpoint ('' = shipped)")  # fmt: skip
    parser.add_argument("--json", type=Path, default=None, help="also save the numbers here")
    args = parser.parse_args(argv)
    if args.pace < 0 or args.seconds < 0 or args.boxes < 0:
        parser.error("--pace, --seconds and --boxes must be >= 0")
    load = Load(args.boxes, args.scene_checkpoint, args.object_checkpoint)
    payload = benchmark(args.episode, args.phase, args.rate, args.threads, args.seconds, args.pace, load)
    write_json(args.json, payload)
    return 0


if __name__ == "__main__":
    sys.exit(main())
