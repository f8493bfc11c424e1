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
from csr_ros.core.phase_map import MapConfig, PhaseMap
from csr_ros.eval.report import format_table
from csr_ros.model.checkpoint import shipped_checkpoint
from csr_ros.model.inference import FrameEncoder, to_local_graph
from csr_ros.pipeline import DetectionConfig, FrameDetector, node_instances
from csr_ros.sim.rooms import SEED_SPLITS

THRESHOLDS = ("match_threshold", "object_match_threshold", "moved_threshold")


def adjusted_rand_index(labels_true: np.ndarray, labels_pred: np.ndarray) -> float:
    """ARI of two labelings (Hubert and Arabie 1985), from the contingency table; 1.0 for identical ones."""
    labels_true, labels_pred = np.asarray(labels_true), np.asarray(labels_pred)
    n = labels_true.size
    if n < 2:
        return 1.0
    _, t = np.unique(labels_true, return_inverse=True)
    _, p = np.unique(labels_pred, return_inverse=True)
    table = np.zeros((t.max() + 1, p.max() + 1), np.int64)
    np.add.at(table, (t, p), 1)

    def pairs(x: np.ndarray) -> float:
        return float((x * (x - 1) // 2).sum())

    index, a, b = pairs(table), pairs(table.sum(1)), pairs(table.sum(0))
    expected = a * b / (n * (n - 1) / 2)
    top = (a + b) / 2
    if top == expected:  # both labelings are all one cluster, or all singletons
        return 1.0
    return (index - expected) / (top - expected)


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


def build(encoded: EncodedPhase, config: MapConfig) -> tuple[PhaseMap, list[np.ndarray]]:
    phase_map = PhaseMap.create(encoded.phase.phase, config)
    assignments = []
    for step, local in zip(encoded.phase.steps, encoded.locals, strict=True):
        result = phase_map.add_frame(local, step.pose, step.action, step.action_success, step.step_index)
        assignments.append(result.assignment)
    return phase_map, assignments


def tracking_ari(encoded: EncodedPhase, assignments: list[np.ndarray]) -> float:
    truth = np.concatenate([loc.instance_ids for loc in encoded.locals])
    pred = np.concatenate(assignments)
    return adjusted_rand_index(truth, pred)


def moved_found(
    flagged: list[tuple[int, int]], w_inst: dict[int, int], u_inst: dict[int, int], truth: set[int]
) -> set[int]:
    """The truly moved instances among flagged (walkthrough, unshuffle) node pairs: both nodes that instance
    (an object split into two nodes counts once)."""
    found = set()
    for w, u in flagged:
        inst = w_inst.get(w)
        if inst is not None and inst == u_inst.get(u) and inst in truth:
            found.add(inst)
    return found


MOVED_OUTCOMES = ("found", "paired_not_flagged", "not_paired", "no_node")


def moved_breakdown(
    matches: list[tuple[int, int, bool]], w_inst: dict[int, int], u_inst: dict[int, int], truth: set[int]
) -> dict[str, int]:
    """Where each truly moved instance ends, from the change detector's (walkthrough node, unshuffle node,
    flagged) matches: found (a flagged pair of its nodes), paired_not_flagged (its nodes were paired but
    looked unmoved), not_paired (it has a node in both graphs, but they were not paired with each other:
    paired with other nodes or left unmatched), no_node (in one graph or both, no node is it by majority:
    never seen there, or merged into another object's node)."""
    counts = dict.fromkeys(MOVED_OUTCOMES, 0)
    w_nodes, u_nodes = set(w_inst.values()), set(u_inst.values())
    for inst in truth:
        pairs = [flag for w, u, flag in matches if w_inst.get(w) == inst and u_inst.get(u) == inst]
        if any(pairs):
            counts["found"] += 1
        elif pairs:
            counts["paired_not_flagged"] += 1
        elif inst in w_nodes and inst in u_nodes:
            counts["not_paired"] += 1
        else:
            counts["no_node"] += 1
    return counts


def moved_f1(
    flagged: list[tuple[int, int]], w_inst: dict[int, int], u_inst: dict[int, int], truth: set[int]
) -> tuple[float, float, float]:
    """Precision, recall and F1 of flagged (walkthrough, unshuffle) node pairs against the moved instances."""
    correct = moved_found(flagged, w_inst, u_inst, truth)
    precision = len(correct) / len(flagged) if flagged else 0.0
    recall = len(correct) / len(truth) if truth else 1.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    return precision, recall, f1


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
    encoder = FrameEncoder(args.scene_checkpoint or shipped_checkpoint("scene"),
                           args.object_checkpoint or shipped_checkpoint("object"), bf16="auto")  # fmt: skip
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
            wm, wa = build(w, MapConfig(match_threshold=match))
            um, ua = build(u, MapConfig(match_threshold=match))
            for enc, pm, a in ((w, wm, wa), (u, um, ua)):
                aris.append(tracking_ari(enc, a))
                seen = len({int(i) for loc in enc.locals for i in loc.instance_ids})
                ratios.append(pm.scene_graph.num_nodes / max(1, seen))
            w_inst = node_instances([loc.instance_ids for loc in w.locals], wa)
            u_inst = node_instances([loc.instance_ids for loc in u.locals], ua)
            built.append((wm, um, w_inst, u_inst, moved))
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
