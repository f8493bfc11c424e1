"""Benchmark of the graph_builder's autosave: today's whole-graph rewrite per frame vs the journal.

For each graph size N (nodes), a phase map is grown to N nodes with frames of `detections` new nodes each
(random features, which never match), then, side by side on the same graph:

- rewrite: the autosave before the journal, `save_phase_map` of the whole graph every frame (atomic: a
  temporary file, fsync, rename), median over `repeats` frames;
- journal: what the graph_builder does now per frame, serialising the frame's AgentStep and LocalGraph and
  appending them to the slot's journal (`SlotAutosave.record`, flushed; `+fsync`: fsync too), median; plus
  the snapshot it rewrites once the journal is as big as the snapshot (or 1 MiB), timed once, and so the
  amortised cost per frame = append + snapshot / frames per snapshot;
- of that snapshot, what the graph_builder's executor does itself (`copy ms`: the journal rotated and the
  graph's arrays copied, `graph_file_arrays`) and what its writer thread does meanwhile (`write ms`:
  `save_arrays`, the file written, fsynced and renamed): the longest a frame waits is now append + copy,
  not append + snapshot.

Reports, never asserts:

    python -m csr_ros.eval.bench_autosave [--sizes 20,200,2000] [--detections 10] [--json out.json]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from csr_msgs.msg import AgentPose, AgentStep

from csr_ros.core.journal import MIN_JOURNAL_BYTES, SlotAutosave
from csr_ros.core.local_graph import LocalGraph
from csr_ros.core.persistence import graph_file_arrays, save_arrays
from csr_ros.core.phase_map import PhaseMap, phase_map_graphs, save_phase_map
from csr_ros.core.types import AgentPose as CorePose
from csr_ros.eval.report import format_table, machine, positive_int_list, write_json
from csr_ros.nodes.conversions import detections_to_msg, local_graph_to_msg, make_header
from csr_ros.nodes.graph_conversions import journal_record


def _frame(rng: np.random.Generator, step: int, detections: int, dim: int) -> tuple[LocalGraph, Any, Any]:
    """A frame of new random nodes: the core local graph and its two messages."""
    n = detections
    xy = rng.uniform(0, 100, size=(n, 2))
    boxes = np.concatenate([xy, xy + rng.uniform(5, 100, size=(n, 2))], axis=1).astype(np.float32)
    local = LocalGraph(boxes, rng.standard_normal((n, dim)), rng.standard_normal((n * (n - 1), dim)),
                       rng.standard_normal((n, dim)), step)  # fmt: skip
    header = make_header(1_000_000 * (step + 1), "camera")
    msg = local_graph_to_msg(local, detections_to_msg(boxes, header, 224, 224))
    step_msg = AgentStep(header=header, episode_id="bench", phase=0, step_index=step, action="MoveAhead",
                         action_success=True, pose=AgentPose(x=0.25 * step))  # fmt: skip
    return local, step_msg, msg


def _median_ms(timings: list[float]) -> float:
    return 1000 * statistics.median(timings)


def measure(size: int, detections: int, dim: int, repeats: int, seed: int, root: Path) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    phase_map = PhaseMap.create(0)
    step = 0
    while phase_map.scene_graph is None or phase_map.scene_graph.num_nodes < size:
        local, _, _ = _frame(rng, step, min(detections, size - (phase_map.frames * detections)) or 1, dim)
        phase_map.add_frame(local, CorePose(0.25 * step, 0.0, 0.0, 0.0), step=step)
        step += 1
    frames = [_frame(rng, step + k, detections, dim) for k in range(repeats)]
    rewrite, append, append_fsync = [], [], []
    for k in range(len(frames)):
        t0 = time.perf_counter()
        save_phase_map(root / f"rewrite{size}.npz", phase_map, {"episode_id": "bench", "stamp_ns": k})
        rewrite.append(time.perf_counter() - t0)
    snapshot_bytes = (root / f"rewrite{size}.npz").stat().st_size
    for fsync, timings in ((False, append), (True, append_fsync)):
        autosave = SlotAutosave(root / f"journal{size}{'f' if fsync else ''}.npz", fsync=fsync)
        for _, step_msg, local_msg in frames:
            t0 = time.perf_counter()
            autosave.record(journal_record(step_msg, local_msg))
            timings.append(time.perf_counter() - t0)
        autosave.journal.close()
    record_bytes = len(journal_record(frames[0][1], frames[0][2]))
    t0 = time.perf_counter()
    save_phase_map(autosave.snapshot, phase_map, {"episode_id": "bench", "stamp_ns": 0})
    autosave.snapshotted()
    snapshot_ms = 1000 * (time.perf_counter() - t0)
    copy, write = [], []
    for k in range(repeats):  # the same snapshot as the graph_builder writes it now: copy, then write
        autosave.record(journal_record(frames[0][1], frames[0][2]))
        t0 = time.perf_counter()
        autosave.rotate()
        arrays = graph_file_arrays(*phase_map_graphs(phase_map, {"episode_id": "bench", "stamp_ns": k}))
        t1 = time.perf_counter()
        save_arrays(autosave.snapshot, arrays)
        autosave.snapshotted(covers_journal=False)
        copy.append(t1 - t0)
        write.append(time.perf_counter() - t1)
    per_snapshot = max(snapshot_bytes, MIN_JOURNAL_BYTES) / record_bytes  # journal_ratio 1.0, the default
    return {
        "nodes": phase_map.scene_graph.num_nodes, "edges": phase_map.scene_graph.num_edges,
        "graph_mb": snapshot_bytes / 1e6, "record_kb": record_bytes / 1e3,
        "rewrite_ms": _median_ms(rewrite), "append_ms": _median_ms(append),
        "append_fsync_ms": _median_ms(append_fsync), "snapshot_ms": snapshot_ms,
        "frames_per_snapshot": per_snapshot, "amortised_ms": _median_ms(append) + snapshot_ms / per_snapshot,
        "copy_ms": _median_ms(copy), "write_ms": _median_ms(write),
        "worst_frame_before_ms": _median_ms(append) + snapshot_ms,
        "worst_frame_ms": _median_ms(append) + _median_ms(copy),
    }  # fmt: skip


def benchmark(sizes: list[int], detections: int, dim: int, repeats: int, seed: int) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="bench_autosave_") as tmp:
        rows = [measure(size, detections, dim, repeats, seed, Path(tmp)) for size in sizes]
    head = ["nodes", "edges", "graph MB", "record kB", "rewrite ms", "journal ms", "+fsync ms",
            "snapshot ms", "frames/snapshot", "amortised ms", "copy ms", "write ms", "worst frame before ms",
            "worst frame ms"]  # fmt: skip
    keys = ["nodes", "edges", "graph_mb", "record_kb", "rewrite_ms", "append_ms", "append_fsync_ms",
            "snapshot_ms", "frames_per_snapshot", "amortised_ms", "copy_ms", "write_ms",
            "worst_frame_before_ms", "worst_frame_ms"]  # fmt: skip
    lines = [[f"{r[k]:.0f}" if k in ("nodes", "edges") else f"{r[k]:.1f}" for k in keys] for r in rows]
    print(f"autosave per frame, {detections} detections a frame, L = {dim} ({machine()})")
    print(format_table(head, lines))
    return {"machine": machine(), "detections": detections, "dim": dim, "repeats": repeats, "rows": rows}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bench_autosave", description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=positive_int_list, default=[20, 200, 2000], help="graph sizes")
    parser.add_argument("--detections", type=int, default=10, help="detections per frame")
    parser.add_argument("--dim", type=int, default=512, help="node/edge/object feature dim")
    parser.add_argument("--repeats", type=int, default=10, help="timed frames per size and method")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", metavar="PATH", default=None, help="also write the results as JSON")
    args = parser.parse_args(argv)
    if args.detections < 2 or args.dim < 1 or args.repeats < 1:
        parser.error("--detections must be >= 2, --dim and --repeats >= 1")
    write_json(args.json, benchmark(args.sizes, args.detections, args.dim, args.repeats, args.seed))
    return 0


if __name__ == "__main__":
    sys.exit(main())
