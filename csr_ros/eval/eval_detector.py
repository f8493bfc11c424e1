"""eval_detector: the class-agnostic detector against classical proposals and the depth segmentation on
held-out (test-split) episodes.

    eval_detector --episodes data/test_episodes [--checkpoint runs/detector/detector.pt] [--json out.json]

Ground truth: the recorded boxes of every frame (the simulator's instance masks, boxes >= 0.4 % of the
image, the paper's inference cut). Metrics at IoU 0.5: AP50 (all-point interpolated precision-recall area,
over all frames pooled), recall at 10, 20 and 50 boxes per frame, and ms per frame (one thread, this CPU).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from csr_ros.bag.reader import read_episode
from csr_ros.eval.report import format_table
from csr_ros.model.checkpoint import resolve_checkpoint
from csr_ros.model.depth_segmentation import depth_proposals
from csr_ros.model.detect import LearnedDetector
from csr_ros.model.detector import box_iou, greedy_assignment
from csr_ros.model.proposals import propose
from csr_ros.sim.rooms import SEED_SPLITS

RECALL_AT = (10, 20, 50)


def average_precision(scores: np.ndarray, matched: np.ndarray, num_truth: int) -> float:
    """All-point interpolated AP of detections (score, is-a-true-positive) against num_truth boxes."""
    if num_truth == 0:
        return float("nan")
    order = np.argsort(-scores, kind="stable")
    tp = matched[order].astype(np.float64)
    cum_tp, cum_fp = np.cumsum(tp), np.cumsum(1 - tp)
    recall = cum_tp / num_truth
    precision = cum_tp / np.maximum(cum_tp + cum_fp, 1e-12)
    recall = np.concatenate([[0.0], recall, [recall[-1] if recall.size else 0.0]])
    precision = np.concatenate([[1.0], precision, [0.0]])
    precision = np.maximum.accumulate(precision[::-1])[::-1]
    return float(np.sum((recall[1:] - recall[:-1]) * precision[1:]))


def greedy_matches(boxes: np.ndarray, truth: np.ndarray, iou: float = 0.5) -> np.ndarray:
    """Per detection (in score order): True when it is the first to cover a not yet matched true box."""
    return greedy_assignment(boxes, truth, np.arange(len(truth)), iou) >= 0


class DetectorFrame(NamedTuple):
    """One recorded frame: the image, its true boxes, the depth (metres; None without) and K."""

    rgb: np.ndarray
    boxes: np.ndarray
    depth: np.ndarray | None
    k: np.ndarray | None


def evaluate(frames: Sequence[DetectorFrame], detect: Callable) -> dict[str, float]:
    """AP50, recall at RECALL_AT boxes and ms per frame of `detect(frame) -> (boxes, scores)`."""
    scores, hits, recalls = [], [], {k: [] for k in RECALL_AT}
    num_truth, elapsed = 0, 0.0
    for frame in frames:
        truth = frame.boxes
        t0 = time.perf_counter()
        boxes, sc = detect(frame)
        elapsed += time.perf_counter() - t0
        order = np.argsort(-sc, kind="stable")
        boxes, sc = boxes[order], sc[order]
        num_truth += len(truth)
        scores.append(sc)
        hits.append(greedy_matches(boxes, truth))
        for k in RECALL_AT:
            if len(truth):
                covered = (
                    box_iou(truth, boxes[:k]).max(axis=1) >= 0.5 if len(boxes) else np.zeros(len(truth), bool)
                )
                recalls[k].extend(covered.tolist())
    ap = average_precision(np.concatenate(scores), np.concatenate(hits), num_truth)
    out = {"ap50": ap, "ms_per_frame": elapsed / len(frames) * 1e3, "frames": len(frames), "boxes": num_truth}
    out.update({f"recall@{k}": float(np.mean(v)) for k, v in recalls.items()})
    return out


def operating_points(
    frames: Sequence[DetectorFrame],
    detector: LearnedDetector,
    thresholds: Sequence[float],
    max_detections: int,
) -> list[dict[str, float]]:
    """Per score threshold: boxes per frame, the encoder's pairs per frame (n^2), recall and precision."""
    raw = []
    for frame in frames:
        boxes, scores = detector.detect(frame.rgb)
        raw.append((boxes, scores, frame.boxes))
    out = []
    for t in thresholds:
        n_boxes, pairs, hits, truths = 0, 0, 0, 0
        for boxes, scores, truth in raw:
            keep = (
                np.flatnonzero(scores >= t)[:max_detections]
                if max_detections > 0
                else np.flatnonzero(scores >= t)
            )
            n = keep.size
            n_boxes, pairs, truths = n_boxes + n, pairs + n * n, truths + len(truth)
            hits += int((greedy_assignment(boxes[keep], truth, np.arange(len(truth))) >= 0).sum())
        frames_n = len(raw)
        out.append({
            "score_threshold": t, "boxes_per_frame": n_boxes / frames_n, "pairs_per_frame": pairs / frames_n,
            "recall": hits / max(1, truths), "precision": hits / max(1, n_boxes),
        })  # fmt: skip
    return out


def load_frames(folder: Path, every: int, split: str = "test") -> list[DetectorFrame]:
    lo, hi = SEED_SPLITS[split]
    frames = []
    for episode in sorted(p for p in folder.iterdir() if (p / "walkthrough").is_dir()):
        for name in ("walkthrough", "unshuffle"):
            phase = read_episode(episode / name)
            seed = int(phase.metadata["episode"]["room_seed"])
            if not lo <= seed < hi:
                raise ValueError(f"{episode} is room {seed}, not a {split}-split room")
            frames += [
                DetectorFrame(s.rgb, s.boxes, s.depth, phase.camera_matrix) for s in phase.steps[::every]
            ]
    return frames


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="eval_detector", description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=Path, required=True, help="folder of recorded test-split episodes")
    parser.add_argument(
        "--checkpoint", type=Path, default=None, help="detector checkpoint (default: shipped)"
    )
    parser.add_argument("--every", type=int, default=2, help="use every n-th frame")
    parser.add_argument(
        "--split", default="test", choices=("test", "val"), help="split the episodes must be from"
    )
    parser.add_argument(
        "--operating-points",
        type=float,
        nargs="*",
        default=None,
        metavar="SCORE",
        help="instead: boxes, pairs, recall and precision per score threshold (choose on val)",
    )
    parser.add_argument("--max-detections", type=int, default=20, help="cap of --operating-points")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    if args.every < 1:
        parser.error(f"--every must be >= 1, got {args.every}")
    torch.set_num_threads(1)
    try:
        frames = load_frames(args.episodes, args.every, args.split)
        learned = LearnedDetector(
            resolve_checkpoint(args.checkpoint, "detector"), score_threshold=0.01, max_detections=100
        )
    except (ValueError, FileNotFoundError) as exc:
        print(f"[eval_detector] error: {exc}", file=sys.stderr)
        return 2
    print(f"[eval_detector] {len(frames)} frames of {args.episodes}", flush=True)
    if args.operating_points is not None:
        points = operating_points(frames, learned, args.operating_points or [0.1, 0.2, 0.3, 0.4, 0.5],
                                  args.max_detections)  # fmt: skip
        rows = [[f"{p['score_threshold']:.2f}", f"{p['boxes_per_frame']:.2f}", f"{p['pairs_per_frame']:.1f}",
                 f"{p['recall']:.3f}", f"{p['precision']:.3f}"] for p in points]  # fmt: skip
        print(f"max_detections {args.max_detections}")
        print(format_table(["score >=", "boxes/frame", "pairs/frame", "recall", "precision"], rows))
        if args.json:
            args.json.write_text(json.dumps(points, indent=1))
        return 0
    results = {
        "learned (CenterNet)": evaluate(frames, lambda f: learned.detect(f.rgb)),
        "classical proposals (OpenCV)": evaluate(frames, lambda f: propose(f.rgb)),
    }
    if all(f.depth is not None and f.k is not None for f in frames):
        results["depth segmentation (planes + clusters)"] = evaluate(
            frames, lambda f: depth_proposals(f.depth, f.k)
        )
    rows = []
    for name, r in results.items():
        recall = [f"{r[f'recall@{k}']:.3f}" for k in RECALL_AT]
        rows.append([name, f"{r['ap50']:.3f}", *recall, f"{r['ms_per_frame']:.1f}"])
    machine = f"{platform.machine()}, {os.cpu_count()} cores, 1 thread"
    print(f"{len(frames)} frames, {results['learned (CenterNet)']['boxes']} true boxes; {machine}")
    print(format_table(["method", "AP50", *(f"R@{k}" for k in RECALL_AT), "ms/frame"], rows))
    if args.json:
        args.json.write_text(json.dumps({"machine": machine, "results": results}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
