"""Benchmark of the CSR update M_CSR (`SceneGraph.update`) on synthetic features.

For each global graph size N (nodes) and detections-per-frame d, a graph is grown to N nodes with frames of
the same shape as the timed ones, then single updates are timed on independent copies of it. A timed frame has
d // 2 noisy re-observations of existing nodes (cosine ~0.9 to their node, so they match) and the rest new
random features (which do not match: random unit vectors in high dimension are near-orthogonal). Edge features
are random. Capacity is reserved before copying so no timed update pays for a capacity doubling (that cost is
amortised O(1) per row). Columns: update time median/p90 (the update call only), LocalGraph ms = median
time of the LocalGraph constructor (validation + normalisation, paid by whoever builds frames), matched =
fraction of re-observations matched to their own node, graph MB = SceneGraph.nbytes, peak MB = Python
(tracemalloc) peak during one update. Reports, never asserts:

    python -m csr_ros.eval.bench_graph_update [--sizes 50,100] [--detections 10,30] [--json out.json]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
import tracemalloc
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from csr_ros.config import load_node_params
from csr_ros.core.local_graph import LocalGraph
from csr_ros.core.merging import AVERAGING_MODES
from csr_ros.core.phase_map import MapConfig
from csr_ros.core.scene_graph import SceneGraph
from csr_ros.eval.report import format_table, machine, positive_int_list, write_json

TARGET_NODES = 500
TARGET_DETECTIONS = 20
TARGET_MS = 10.0
# Cosine between a re-observation and the node it re-observes.
REOBSERVATION_COSINE = 0.9


@dataclass
class Row:
    """One benchmark line."""

    nodes: int
    detections: int
    edges: int
    median_ms: float
    p90_ms: float
    frame_build_ms: float
    matched_fraction: float
    graph_mb: float
    peak_update_mb: float


def _unit(rng: np.random.Generator, n: int, dim: int) -> np.ndarray:
    x = rng.standard_normal((n, dim))
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def _noisy(rng: np.random.Generator, base: np.ndarray) -> np.ndarray:
    # ||noise||^2 = 1/c^2 - 1 gives an expected cosine of about c to the (unit) base vector.
    sigma = np.sqrt((1.0 / REOBSERVATION_COSINE**2 - 1.0) / base.shape[1])
    return base + sigma * rng.standard_normal(base.shape)


def _frame(
    rng: np.random.Generator, graph: SceneGraph, detections: int, step: int, new_limit: int | None = None
) -> tuple[LocalGraph, np.ndarray, float]:
    """A frame of `detections` boxes: half re-observations of random existing nodes, the rest new.

    Returns the frame, the re-observed global ids (-1 for new detections) and the seconds the LocalGraph
    constructor (validation and normalisation) took.
    """
    dim, odim = graph.feature_dim, graph.object_feature_dim
    n_re = min(detections // 2, graph.num_nodes)
    n_new = detections - n_re if new_limit is None else min(detections - n_re, new_limit)
    n = n_re + n_new
    source = np.full(n, -1, dtype=np.int64)
    node = np.empty((n, dim))
    obj = np.empty((n, odim))
    if n_re:
        ids = rng.choice(graph.num_nodes, size=n_re, replace=False)
        source[:n_re] = ids
        node[:n_re] = _noisy(rng, graph.node_features[ids])
        obj[:n_re] = _noisy(rng, graph.object_features[ids])
    node[n_re:] = _unit(rng, n_new, dim)
    obj[n_re:] = _unit(rng, n_new, odim)
    xy = rng.uniform(0, 200, size=(n, 2))
    boxes = np.concatenate([xy, xy + rng.uniform(5, 100, size=(n, 2))], axis=1)
    edges = rng.standard_normal((n * (n - 1), dim)).astype(np.float32)
    node32, obj32 = node.astype(np.float32), obj.astype(np.float32)
    t0 = time.perf_counter()
    frame = LocalGraph(boxes, node32, edges, obj32, step)
    return frame, source, time.perf_counter() - t0


def _grow(graph: SceneGraph, rng: np.random.Generator, size: int, detections: int, step: int) -> int:
    """Feed frames until the graph has `size` nodes; returns the next step index."""
    while graph.num_nodes < size:
        frame, _, _ = _frame(rng, graph, detections, step, new_limit=size - graph.num_nodes)
        graph.update(frame)
        step += 1
    return step


def _measure(graph: SceneGraph, rng: np.random.Generator, detections: int, repeats: int, step: int) -> Row:
    n_nodes, n_edges = graph.num_nodes, graph.num_edges
    # Room for the timed update, so the copies never grow inside the timed call.
    graph.reserve(n_nodes + detections, n_edges + detections * (detections - 1))
    times: list[float] = []
    build: list[float] = []
    matched = total = 0
    for _ in range(repeats):
        frame, source, build_s = _frame(rng, graph, detections, step)
        build.append(build_s)
        work = graph.copy()
        t0 = time.perf_counter()
        result = work.update(frame)
        times.append(time.perf_counter() - t0)
        re = source >= 0
        matched += int(np.sum(result.assignment[re] == source[re]))
        total += int(re.sum())
    frame, _, _ = _frame(rng, graph, detections, step)
    work = graph.copy()
    tracemalloc.start()
    work.update(frame)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    ms = np.array(times) * 1e3
    return Row(
        nodes=n_nodes,
        detections=detections,
        edges=n_edges,
        median_ms=float(np.median(ms)),
        p90_ms=float(np.percentile(ms, 90)),
        frame_build_ms=float(np.median(build) * 1e3),
        matched_fraction=matched / total if total else float("nan"),
        graph_mb=graph.nbytes / 2**20,
        peak_update_mb=peak / 2**20,
    )


def _table(rows: list[Row]) -> str:
    head = (
        "nodes",
        "dets",
        "edges",
        "median ms",
        "p90 ms",
        "LocalGraph ms",
        "matched",
        "graph MB",
        "peak MB",
    )
    lines = [
        (
            f"{r.nodes:d}",
            f"{r.detections:d}",
            f"{r.edges:d}",
            f"{r.median_ms:.3f}",
            f"{r.p90_ms:.3f}",
            f"{r.frame_build_ms:.3f}",
            f"{r.matched_fraction:.2f}",
            f"{r.graph_mb:.2f}",
            f"{r.peak_update_mb:.3f}",
        )
        for r in rows
    ]
    return format_table(head, lines)


def benchmark(
    sizes: Sequence[int] = (50, 100, 200, 500, 1000, 2000),
    detections: Sequence[int] = (10, 30),
    dim: int = 512,
    object_dim: int | None = None,
    repeats: int = 20,
    seed: int = 0,
    averaging: str = "ema",
) -> dict[str, Any]:
    """Time M_CSR updates as one graph per detection count grows through `sizes`; prints the machine, a
    table and the target verdict, returns the results (machine, options, rows)."""
    if dim < 1 or repeats < 1 or (object_dim is not None and object_dim < 1):
        raise ValueError("dim, object_dim and repeats must be positive")
    options = {k: v for k, v in locals().items()}
    rng = np.random.default_rng(seed)
    sizes = sorted(set(sizes))
    combos: list[tuple[int, int]] = []
    for size in sizes:
        dets = set(detections)
        if size == TARGET_NODES:
            dets.add(TARGET_DETECTIONS)
        combos += [(size, d) for d in sorted(dets)]

    print(f"machine: {machine()}, python {platform.python_version()}, numpy {np.__version__}")
    blas_threads = {k: os.environ[k] for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS") if k in os.environ}
    print(f"load average {os.getloadavg()[0]:.2f}, BLAS thread env {blas_threads or 'unset'}")
    print(f"dim={dim} object_dim={object_dim or dim} averaging={averaging} repeats={repeats} seed={seed}")
    rows: list[Row] = []
    t_start = time.perf_counter()
    # One growing graph per detection count, so the edge density matches the timed frames.
    for d in sorted({d for _, d in combos}):
        graph = SceneGraph(dim, object_dim or dim, averaging=averaging)
        step = 0
        for size, dd in combos:
            if dd != d:
                continue
            step = _grow(graph, rng, size, d, step)
            rows.append(_measure(graph, rng, d, repeats, step))
    rows.sort(key=lambda r: (r.nodes, r.detections))
    print(_table(rows))
    print(f"total benchmark time {time.perf_counter() - t_start:.1f} s")

    target = next((r for r in rows if (r.nodes, r.detections) == (TARGET_NODES, TARGET_DETECTIONS)), None)
    if target is None:
        print(
            f"target: {TARGET_NODES} nodes / {TARGET_DETECTIONS} detections not measured "
            f"(add {TARGET_NODES} to --sizes)"
        )
    else:
        verdict = "within" if target.median_ms < TARGET_MS else "OVER"
        print(
            f"target: {TARGET_NODES} nodes / {TARGET_DETECTIONS} detections "
            f"({TARGET_DETECTIONS * (TARGET_DETECTIONS - 1)} edges): median {target.median_ms:.2f} ms, "
            f"p90 {target.p90_ms:.2f} ms per update -> {verdict} the {TARGET_MS:.0f} ms target"
        )
    return {
        "machine": {"processor": machine(), "cpu_count": os.cpu_count()},
        "args": {**options, "sizes": sizes, "detections": list(detections)},
        "rows": [asdict(r) for r in rows],
    }


QUICK_OPTIONS = {"sizes": (50, 100), "detections": (10,), "repeats": 3}  # csr_eval --tiny


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; prints a table and returns 0."""
    parser = argparse.ArgumentParser(prog="bench_graph_update", description=__doc__.splitlines()[0])
    parser.add_argument(
        "--sizes", type=positive_int_list, default=[50, 100, 200, 500, 1000, 2000], help="graph sizes"
    )
    parser.add_argument("--detections", type=positive_int_list, default=[10, 30], help="detections per frame")
    parser.add_argument("--dim", type=int, default=512, help="node/edge feature dim L")
    parser.add_argument("--object-dim", type=int, default=None, help="object feature dim (default: --dim)")
    parser.add_argument("--repeats", type=int, default=20, help="timed updates per line")
    parser.add_argument("--seed", type=int, default=0)
    config = load_node_params("graph_builder")
    parser.add_argument(
        "--averaging",
        choices=AVERAGING_MODES,
        default=config.get("averaging", MapConfig().averaging),
        help="feature averaging (default: graph_builder.averaging in config/csr.yaml)",
    )
    parser.add_argument("--json", metavar="PATH", default=None, help="also write the results as JSON")
    args = parser.parse_args(argv)
    options = {k: v for k, v in vars(args).items() if k != "json"}
    try:
        payload = benchmark(**options)
    except ValueError as exc:
        parser.error(str(exc))
    write_json(args.json, payload)
    return 0


if __name__ == "__main__":
    sys.exit(main())
