"""calibrate_thresholds: choose the graph builder's match threshold and the change detector's thresholds for
an encoder, on recorded episodes of the validation split (never on test rooms).

    calibrate_thresholds --episodes data/val_episodes [--json out.json]

Every frame is encoded once; the graphs are then rebuilt for each candidate threshold (cheap). Scores:
- tracking: the adjusted Rand index (ARI) between the global node ids and the ground-truth instance ids of all
  boxes of a trajectory (1 = perfect, 0 = chance), the paper's tracking measure;
- change detection: F1 of the moved objects found (a flagged pair is correct when both nodes are the same
  truly moved instance, by majority vote of their boxes), and where the moved objects that were not found
  were lost (`moved_breakdown`: paired but not flagged, nodes in both graphs not paired together, or no node
  of their own).
The paper's values (0.5 / 0.4 / 0.8) are one row of the table, for comparison.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from csr_ros.bag.reader import RecordedPhase, read_episode
from csr_ros.core.change_detection import detect_changes
from csr_ros.core.local_graph import LocalGraph
from csr_ros.core.phase_map import MapConfig
from csr_ros.eval.metrics import MOVED_OUTCOMES, moved_breakdown, moved_f1, tracking_ari
from csr_ros.eval.report import format_table
from csr_ros.model.checkpoint import resolve_checkpoint
from csr_ros.model.inference import FrameEncoder, to_local_graph
from csr_ros.pipeline import DetectionConfig, FrameDetector, MapFrame, PhaseResult, build_phase_map
from csr_ros.sim.rooms import SEED_SPLITS

THRESHOLDS = ("match_threshold", "object_match_threshold", "moved_threshold")


@dataclass
class EncodedPhase:
    phase: RecordedPhase
    locals: list[LocalGraph]


def encode_phase(phase: RecordedPhase, encoder: FrameEncoder, detection: DetectionConfig) -> EncodedPhase:
    """Every frame's local graph, on the ground-truth boxes (the box filter of `detection`)."""
    detect = FrameDetector(replace(detection, backend="gt"))
    out = []
    for step in phase.steps:
        boxes, instance_ids = detect(step)
        features = encoder.encode_frame(step.rgb, boxes)
        out.append(to_local_graph(features, step.step_index, instance_ids=instance_ids))
    return EncodedPhase(phase, out)


def build(encoded: EncodedPhase, config: MapConfig) -> PhaseResult:
    frames = (
        MapFrame(local, step.pose, step.action, step.action_success, step.step_index)
        for step, local in zip(encoded.phase.steps, encoded.locals, strict=True)
    )
    return build_phase_map(encoded.phase.phase, frames, config)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="calibrate_thresholds", description=__doc__.splitlines()[0])
    parser.add_argument(
        "--episodes", type=Path, required=True, help="folder of recorded val episodes (record)"
    )
    parser.add_argument("--scene-checkpoint", type=Path, default=None)
    parser.add_argument("--object-checkpoint", type=Path, default=None)
    parser.add_argument("--match", type=float, nargs="*", default=[0.5, 0.7, 0.8, 0.85, 0.9, 0.93, 0.95])
    parser.add_argument("--object-match", type=float, nargs="*", default=[0.4, 0.6, 0.8, 0.9])
    parser.add_argument("--moved", type=float, nargs="*", default=[0.8, 0.9, 0.95, 0.97, 0.98])
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(max(1, torch.get_num_threads()))
    episodes = sorted(p for p in args.episodes.iterdir() if (p / "walkthrough").is_dir())
    lo, hi = SEED_SPLITS["val"]
    scene, objects = (
        resolve_checkpoint(args.scene_checkpoint, "scene"),
        resolve_checkpoint(args.object_checkpoint, "object"),
    )
    encoder = FrameEncoder(scene, objects, bf16="auto")
    data = []
    for path in episodes:
        w, u = read_episode(path / "walkthrough"), read_episode(path / "unshuffle")
        seed = int(w.metadata["episode"]["room_seed"])
        if not lo <= seed < hi:
            print(f"[calibrate] refusing {path}: room {seed} is not in the val split", file=sys.stderr)
            return 2
        print(f"[calibrate] encoding {path.name}", flush=True)
        moved = {int(i) for i in w.metadata["episode"]["moved"]}
        data.append(
            (encode_phase(w, encoder, DetectionConfig()), encode_phase(u, encoder, DetectionConfig()), moved)
        )
    results: list[dict] = []
    for match in args.match:
        built = []
        aris, ratios = [], []
        for w, u, moved in data:
            wr, ur = (build(x, MapConfig(match_threshold=match)) for x in (w, u))
            for result in (wr, ur):
                aris.append(tracking_ari(result.instance_ids, result.assignments))
                seen = len({int(i) for ids in result.instance_ids for i in ids.tolist()})
                ratios.append(result.phase_map.scene_graph.num_nodes / max(1, seen))
            built.append((wr.phase_map, ur.phase_map, wr.node_instance, ur.node_instance, moved))
        for obj in args.object_match:
            for moved_t in args.moved:
                scores = []
                outcomes = dict.fromkeys(MOVED_OUTCOMES, 0)
                for wm, um, w_inst, u_inst, moved in built:
                    report = detect_changes(wm.scene_graph, um.scene_graph, obj, moved_t)
                    flagged = [(m.walkthrough_node, m.unshuffle_node) for m in report.moved]
                    scores.append(moved_f1(flagged, w_inst, u_inst, moved))
                    pairs = [(m.walkthrough_node, m.unshuffle_node, m.moved) for m in report.matches]
                    for k, v in moved_breakdown(pairs, w_inst, u_inst, moved).items():
                        outcomes[k] += v
                p, r, f = (float(np.mean(x)) for x in zip(*scores, strict=True))
                row = dict(zip(THRESHOLDS, (match, obj, moved_t), strict=True))
                row.update(ari=float(np.mean(aris)), nodes_per_instance=float(np.mean(ratios)),
                           moved_precision=p, moved_recall=r, moved_f1=f)  # fmt: skip
                row["moved_outcomes"] = outcomes
                results.append(row)

    def key(r: dict) -> tuple[float, float]:
        return (r["moved_f1"], r["moved_recall"])

    per_match = {}
    for r in results:  # per match threshold, the best change-detection thresholds
        if r["match_threshold"] not in per_match or key(r) > key(per_match[r["match_threshold"]]):
            per_match[r["match_threshold"]] = r
    best_ari = max(r["ari"] for r in per_match.values())
    # The best tracking, then the best change detection among thresholds that track within 0.01 ARI of it.
    best = max((r for r in per_match.values() if r["ari"] >= best_ari - 0.01), key=key)
    paper_key = (0.5, 0.4, 0.8)
    paper = next((r for r in results if tuple(r[k] for k in THRESHOLDS) == paper_key), None)
    rows = []
    for r in [x for x in (paper, best) if x] + sorted(per_match.values(), key=lambda r: r["match_threshold"]):
        tracking = [f"{r['ari']:.3f}", f"{r['nodes_per_instance']:.2f}"]
        change = [f"{r[k]:.2f}" for k in ("moved_precision", "moved_recall", "moved_f1")]
        rows.append([f"{r[k]:.2f}" for k in THRESHOLDS] + tracking + change)
    print(f"{len(data)} val episodes; rows: the paper's thresholds, the chosen ones, then the best per match")
    print(format_table(["match", "object", "moved", "ARI", "nodes/inst", "P", "R", "F1"], rows))
    print(f"chosen: match_threshold {best['match_threshold']}, object_match_threshold "
          f"{best['object_match_threshold']}, moved_threshold {best['moved_threshold']}")  # fmt: skip
    outcomes = best["moved_outcomes"]
    print(f"the {sum(outcomes.values())} moved objects at the chosen thresholds: "
          + ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in outcomes.items()))  # fmt: skip
    if args.json:
        names = [p.name for p in episodes]
        out = {"episodes": names, "results": results, "chosen": best, "paper": paper}
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
