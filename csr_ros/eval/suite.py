"""csr_eval: the evaluation suite. Every number of the README's Results comes from here.

    csr_eval --out results/            # reduced size: 6 val + 12 test episodes
    csr_eval --out results/ --full     # 100 val + 100 test episodes, the full held-out sets
    csr_eval --out /tmp/r --tiny       # a few minutes: every table, numbers meaningless (the CI test)

Stages, each writing JSON under --out, then report.md with every table and episode.png:
1. calibration (val episodes): per row of the rearrangement table, the moved threshold with the best
   change-detection F1 (the val split only; the test split never chooses anything);
2. rearrangement (test episodes, closed loop): the paper's Table 1 rows and the baselines, RoomR metrics;
3. tracking (the same test episodes, coverage trajectories, ground-truth boxes): ARI of CSR, No-Update, Opt;
4. representation: triplet retrieval and linear probes on held-out test rooms, shipped vs random init;
5. speed and scale: encoder pairs/s (paper and shipped configs), graph update time as the graph grows,
   the pipeline through ROS against in-process.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import platform
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from csr_ros.eval.report import format_table
from csr_ros.sim.episode import SAME_RECEPTACLE_MIN_DISTANCE
from csr_ros.sim.rooms import SEED_SPLITS

TRACKING_GRID = (0.5, 0.55, 0.6, 0.65, 0.7, 0.75, 0.8, 0.85, 0.9, 0.93, 0.95, 0.97)
MOVED_GRID = (0.8, 0.9, 0.95, 0.97, 0.98, 0.99, 0.995)
FIGURE_SETTING = "CSR 3D (full)"  # the row drawn in episode.png: the default system, end to end


@dataclass(frozen=True)
class Size:
    """How much of everything one run does."""

    val_episodes: int
    test_episodes: int
    steps: int
    representation_rooms: int
    retrieval_per_room: int
    probe_max_per_class: int
    encoder_repeats: int
    quick: bool = False


SIZES = {
    "tiny": Size(1, 1, 10, 2, 4, 40, 1, quick=True),
    "reduced": Size(6, 12, 150, 10, 20, 400, 3),
    "full": Size(100, 100, 150, 40, 20, 2000, 5),
}

# ----------------------------------------------------------------------------- worker processes

_RUNNER = None


def _init_worker(steps: int, config_path: str | None) -> None:
    import torch

    from csr_ros.eval.rearrangement import EpisodeRunner
    from csr_ros.pipeline import load_pipeline_configs

    global _RUNNER
    torch.set_num_threads(1)
    detection, mapping, change = load_pipeline_configs(config_path)
    _RUNNER = EpisodeRunner(mapping, change, detection, steps=steps)


def _run_episode(
    seed: int, execute: bool, thresholds: dict[str, float] | None, figure_path: str | None = None
) -> tuple[dict[str, Any], list[str]]:
    from csr_ros.eval.rearrangement import SETTINGS
    from csr_ros.viz.episode_figure import save_png

    lines: list[str] = []
    t0 = time.perf_counter()
    try:
        out = _RUNNER.run(
            seed,
            SETTINGS,
            moved_thresholds=thresholds,
            execute=execute,
            sweep=MOVED_GRID if not execute else (),
            tracking_grid=TRACKING_GRID if execute else (),
            log=lines.append,
            figure_setting=FIGURE_SETTING if figure_path else None,
        )
        if figure_path:
            save_png(figure_path, _RUNNER.figure)
    except Exception:  # one broken episode must not lose the others: recorded, reported, left out of means
        out = {"room_seed": seed, "error": traceback.format_exc(limit=8)}
    out["seconds"] = time.perf_counter() - t0
    return out, lines


def run_episodes(
    seeds: Sequence[int],
    execute: bool,
    thresholds: dict[str, float] | None,
    workers: int,
    steps: int,
    config_path: str | None,
    log: Callable[[str], None],
    what: str,
    record: Path | None = None,
    figure_path: Path | None = None,
) -> list[dict[str, Any]]:
    """Episodes in `workers` spawned processes (each builds its own simulator and encoders), in seed order.

    Each result is appended to `record` (JSON lines) as it arrives; a failed episode is a dict with "error".
    With `figure_path`, the first seed's episode is also drawn there (PNG, its first setting).
    """
    results: dict[int, dict[str, Any]] = {}
    t0 = time.perf_counter()
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(workers, ctx, _init_worker, (steps, config_path)) as pool:
        drawn = str(figure_path) if figure_path else None
        futures = {}
        for k, s in enumerate(seeds):
            futures[pool.submit(_run_episode, s, execute, thresholds, drawn if k == 0 else None)] = s
        for future in as_completed(futures):
            out, lines = future.result()
            results[futures[future]] = out
            if record is not None:
                with record.open("a") as f:
                    f.write(json.dumps(out) + "\n")
            if "error" in out:
                log(f"[{what}] room {out['room_seed']} FAILED:\n{out['error']}")
            done = len(results)
            eta = (time.perf_counter() - t0) / done * (len(seeds) - done)
            log(
                f"[{what}] episode {done}/{len(seeds)}: room {out['room_seed']} in {out['seconds']:.0f} s "
                f"(ETA {eta / 60:.1f} min)"
            )
            for line in lines:
                log(line)
    return [results[s] for s in seeds]


# ------------------------------------------------------------------------------------- stages


def choose_thresholds(
    val: Sequence[dict[str, Any]], default: float, default_distance: float
) -> tuple[dict[str, float], list[list[str]]]:
    """Per row, the moved value with the best mean F1 on val (ties: the one nearest the default): the scene-
    feature threshold (MOVED_GRID), or for a 3D row the moved distance in metres (MOVED_DISTANCE_GRID)."""
    from csr_ros.eval.rearrangement import MOVED_DISTANCE_GRID, SETTINGS

    chosen, table = {}, []
    for s in SETTINGS:
        grid, base = (MOVED_DISTANCE_GRID, default_distance) if s.geometric else (MOVED_GRID, default)
        scores = {}
        for t in grid:
            # An episode with no sweep (a phase without any graph) found nothing: F1 0.
            per = [e["settings"][s.name].get("sweep", {}).get(f"{t:g}", {"f1": 0.0})["f1"] for e in val]
            scores[t] = float(np.mean(per)) if per else 0.0
        best = max(grid, key=lambda t: (scores[t], -abs(t - base)))
        if scores[best] == 0.0:
            best = base  # nothing found at any value: keep the configured one
        chosen[s.name] = best
        unit = " m" if s.geometric else ""
        table.append([s.name] + [f"{t:g}{unit}: {scores[t]:.2f}" for t in grid] + [f"{best:g}{unit}"])
    return chosen, table


def rearrangement_table(rows: Sequence[dict[str, Any]]) -> str:
    head = [
        "row",
        "episodes",
        "Success",
        "%FixedStrict",
        "%Misplaced",
        "%E",
        "moved found",
        "flagged (total)",
        "ARI",
        "actions/episode",
    ]
    lines = []
    for r in rows:
        extra = (
            [
                f"{r['moved_found']}/{r['moved_total']}",
                str(r["flagged"]),
                f"{r['ari']:.3f}",
                f"{r['actions']:.0f}",
            ]
            if "moved_found" in r
            else ["-", "-", "-", "-"]
        )
        lines.append(
            [r["row"], str(r["episodes"])]
            + [f"{r[k]:.1f}" for k in ("success", "fixed_strict", "misplaced", "energy")]
            + extra
        )
    return format_table(head, lines)


def tracking_summary(episodes: Sequence[dict[str, Any]]) -> tuple[dict[str, Any], str]:
    per = [t for e in episodes for t in e.get("tracking", {}).values()]
    out: dict[str, Any] = {"sequences": len(per)}
    names = {
        "csr": "CSR, appearance only (GT boxes)", "no_update": "No-Update (GT boxes)",
        "opt": "Opt (best threshold per sequence, GT boxes)", "csr_3d_gt": "CSR 3D (GT boxes, noisy depth)",
        "csr_learned": "CSR, appearance only (learned boxes)",
        "csr_3d_learned": "CSR 3D (learned boxes, noisy depth)",
    }  # fmt: skip
    for key in names:
        values = [p[key] for p in per if key in p and not math.isnan(p[key])]  # NaN: under 2 boxes to cluster
        out[key] = float(np.mean(values)) if values else math.nan
        out[key + "_std"] = float(np.std(values)) if values else math.nan
    rows = [[names[k], f"{out[k]:.3f}", f"{out[k + '_std']:.3f}"] for k in names]
    return out, format_table(["method", f"mean ARI ({len(per)} sequences)", "std"], rows)


def representation(out: Path, size: Size, log: Callable[[str], None]) -> dict[str, Any]:
    """Held-out sets of test rooms (built once, cached in out/data), then eval_representation."""
    from csr_ros.datasets.object_matching import main as object_matching_main
    from csr_ros.datasets.probes import main as probe_main
    from csr_ros.datasets.retrieval import main as retrieval_main
    from csr_ros.eval import eval_representation

    data = out / "data"
    data.mkdir(parents=True, exist_ok=True)
    retrieval, probes, objects = (
        data / f"test_retrieval_{size.representation_rooms}.npz",
        data / f"test_probes_{size.representation_rooms}.npz",
        data / f"test_objects_{size.representation_rooms}.npz",
    )
    rooms = str(size.representation_rooms)
    per_room, per_class = str(size.retrieval_per_room), str(size.probe_max_per_class)
    sets = (
        (retrieval, "retrieval triplets", retrieval_main, ["--per-room", per_room]),
        (probes, "probe sets", probe_main, ["--max-per-class", per_class]),
        (objects, "object-matching views (walkthrough, unshuffle)", object_matching_main, []),
    )
    for path, what, build, options in sets:
        if not path.exists():
            log(f"[representation] building {what} on {rooms} test rooms")
            if build(["--split", "test", "--rooms", rooms, "--out", str(path), *options]) != 0:
                raise RuntimeError(f"building the {what} failed")
    path = out / "representation.json"
    from csr_ros.model.checkpoint import shipped_checkpoint

    code = eval_representation.main(
        [
            "--checkpoint",
            str(shipped_checkpoint("scene")),
            "--object-checkpoint",
            str(shipped_checkpoint("object")),
            "--retrieval",
            str(retrieval),
            "--probes",
            str(probes),
            "--objects",
            str(objects),
            "--json",
            str(path),
        ]
    )
    if code != 0:
        raise RuntimeError(f"eval_representation exited with {code}")
    return json.loads(path.read_text())


def speed(out: Path, size: Size, log: Callable[[str], None]) -> dict[str, Any]:
    from csr_ros.eval import bench_encoder, bench_graph_update, bench_pipeline

    results = {}
    log("[speed] encoder: paper config (fp32, batch 100) and the shipped one, n = 5, 10, 15")
    args = ["--json", str(out / "speed_encoder.json")]
    args += ["--quick"] if size.quick else ["--repeats", str(size.encoder_repeats)]
    if bench_encoder.main(args) != 0:
        raise RuntimeError("bench_encoder failed")
    results["encoder"] = json.loads((out / "speed_encoder.json").read_text())
    log("[speed] graph update as the graph grows")
    args = ["--json", str(out / "speed_graph.json")]
    if size.quick:
        args += ["--sizes", "50,100", "--detections", "10", "--repeats", "3"]
    if bench_graph_update.main(args) != 0:
        raise RuntimeError("bench_graph_update failed")
    results["graph_update"] = json.loads((out / "speed_graph.json").read_text())
    log("[speed] the pipeline through ROS against in-process")
    args = ["--json", str(out / "speed_pipeline.json")] + (["--seconds", "8"] if size.quick else [])
    if bench_pipeline.main(args) != 0:
        raise RuntimeError("bench_pipeline failed")
    results["pipeline"] = json.loads((out / "speed_pipeline.json").read_text())
    return results


def machine() -> str:
    from csr_ros.eval.bench_encoder import _cpu_name

    return f"{_cpu_name()}, {platform.machine()}, {os.cpu_count()} cores, CPU only (no GPU)"


def _pct(v: float | None) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{100 * v:.1f}"


def representation_table(results: dict[str, Any]) -> str:
    rows = []
    for name, r in results.get("results", results).items():
        if not isinstance(r, dict):
            continue
        probes = r.get("probes", {})
        objects = r.get("object_matching", {})
        rows.append(
            [
                name,
                _pct(r.get("retrieval", {}).get("accuracy")),
                _pct(r.get("retrieval", {}).get("episode_move_accuracy")),
                _pct(probes.get("support")),
                _pct(probes.get("sibling")),
                _pct(probes.get("mean")),
                _pct(objects.get("accuracy")),
                _pct(objects.get("moved_accuracy")),
            ]
        )
    headers = ["encoder", "retrieval %", f"moves >= {SAME_RECEPTACLE_MIN_DISTANCE} m %", "support probe %"]
    headers += ["sibling probe %", "probe mean %", "object matching %", "moved objects %"]
    return format_table(headers, rows)


def speed_tables(results: dict[str, Any]) -> str:
    enc = results["encoder"]
    rows = [
        [
            r["config"],
            f"{r['image_size']} px / width {r['width']}",
            r["precision"],
            str(r["boxes"]),
            str(r["inputs"]),
            f"{r['median_ms']:.1f}",
            f"{r['pairs_per_s']:.0f}",
            f"{r['ratio_to_reference']:.2f}",
        ]
        for r in enc["rows"]
    ]
    parts = [
        "Encoder (n^2 ordered pairs per frame, batch 100):",
        format_table(
            ["config", "input", "precision", "boxes n", "pairs", "ms/frame", "pairs/s", "x paper fp32"], rows
        ),
    ]
    graph = results["graph_update"]
    rows = [
        [
            str(r["nodes"]),
            str(r["detections"]),
            str(r["edges"]),
            f"{r['median_ms']:.2f}",
            f"{r['p90_ms']:.2f}",
            f"{r['graph_mb']:.1f}",
        ]
        for r in graph["rows"]
    ]
    parts += [
        "",
        "Graph update (M_CSR) as the graph grows:",
        format_table(["graph nodes", "detections", "edges", "median ms", "p90 ms", "graph MB"], rows),
    ]
    pipe = results["pipeline"]
    local, ros = pipe["in_process"], pipe["ros"]
    rows = [
        [
            "in-process",
            f"{local['frames']}/{local['frames']}",
            f"{local['fps']:.1f}",
            f"{local['total_ms']:.1f}",
        ],
        ["through ROS", f"{ros['frames']}/{ros['frames_in']}", f"{ros['fps']:.1f}", f"{ros['total_ms']:.1f}"],
    ]
    parts += [
        "",
        f"Pipeline (ROS / in-process frames/s: {ros['fps'] / local['fps']:.2f}, same run):",
        format_table(["run", "frames merged", "frames/s", "median latency ms"], rows),
    ]
    return "\n".join(parts)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="csr_eval",
        description=__doc__.splitlines()[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__,
    )
    parser.add_argument("--out", type=Path, default=Path("results"), help="output folder (default: results/)")
    size = parser.add_mutually_exclusive_group()
    size.add_argument(
        "--full", action="store_true", help="100 val + 100 test episodes, 40 representation rooms"
    )
    size.add_argument(
        "--tiny", action="store_true", help="1 + 1 short episodes, tiny sets: checks the harness"
    )
    parser.add_argument("--val-episodes", type=int, default=None, help="override the size's val episodes")
    parser.add_argument("--test-episodes", type=int, default=None, help="override the size's test episodes")
    parser.add_argument(
        "--workers",
        type=int,
        default=min(2, os.cpu_count() or 1),
        help="episode worker processes (default: min(2, cores))",
    )
    parser.add_argument(
        "--params", default=None, help="node parameter file (default: the shipped config/csr.yaml)"
    )
    parser.add_argument("--skip", default="", help="comma-separated stages to skip: representation,speed")
    args = parser.parse_args(argv)
    chosen = SIZES["full" if args.full else "tiny" if args.tiny else "reduced"]
    val_n = chosen.val_episodes if args.val_episodes is None else args.val_episodes
    test_n = chosen.test_episodes if args.test_episodes is None else args.test_episodes
    if val_n < 0 or test_n < 1 or args.workers < 1:
        parser.error("--test-episodes and --workers must be >= 1 and --val-episodes >= 0")
    skip = {s.strip() for s in args.skip.split(",") if s.strip()}
    if unknown := skip - {"representation", "speed"}:
        parser.error(f"unknown stages in --skip: {sorted(unknown)}")
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    log_file = (out / "suite.log").open("a")

    def log(line: str) -> None:
        print(line, flush=True)
        log_file.write(line + "\n")
        log_file.flush()

    from csr_ros.eval.rearrangement import NO_OP, SETTINGS, summarize
    from csr_ros.pipeline import load_pipeline_configs

    detection, mapping, change = load_pipeline_configs(args.params)
    t_start = time.perf_counter()
    size_name = "full" if args.full else "tiny" if args.tiny else "reduced"
    log(
        f"[csr_eval] {size_name} size: {val_n} val + {test_n} test episodes, {chosen.steps}-step phases, "
        f"{args.workers} workers; {machine()}; results in {out}"
    )
    val_lo, test_lo = SEED_SPLITS["val"][0], SEED_SPLITS["test"][0]
    # Episodes start past the recorded sample bags' seeds (200000-200001), so the shipped demo is not scored.
    val_seeds = list(range(val_lo + 1000, val_lo + 1000 + val_n))
    test_seeds = list(range(test_lo + 1000, test_lo + 1000 + test_n))
    report: dict[str, Any] = {
        "machine": machine(),
        "size": size_name,
        "val_seeds": val_seeds,
        "test_seeds": test_seeds,
        "steps": chosen.steps,
    }
    sections: list[str] = [f"# csr_ros evaluation ({size_name} size)", "", f"Machine: {machine()}.", ""]

    # 1. calibration on val
    thresholds = {
        s.name: change.moved_distance_m if s.geometric else change.moved_threshold for s in SETTINGS
    }
    if val_n:
        record = out / "calibration_episodes.jsonl"
        record.unlink(missing_ok=True)
        val = run_episodes(
            val_seeds, False, None, args.workers, chosen.steps, args.params, log, "calibration", record
        )
        failed_val = [e["room_seed"] for e in val if "error" in e]
        val = [e for e in val if "error" not in e]
        report["failed_val_episodes"] = failed_val
        thresholds, table = choose_thresholds(val, change.moved_threshold, change.moved_distance_m)
        width = max(len(r) for r in table) - 2
        text = format_table(["row"] + [f"F1 at value {k + 1}" for k in range(width)] + ["chosen"],
                            [r[:-1] + [""] * (width + 2 - len(r)) + r[-1:] for r in table])  # fmt: skip
        log("[calibration] moved-object F1 on val per moved threshold:\n" + text)
        (out / "calibration.json").write_text(
            json.dumps({"episodes": val, "thresholds": thresholds}, indent=1)
        )
        sections += [
            f"## Calibration: moved threshold per row ({val_n} val episodes, rooms {val_seeds[0]}-"
            f"{val_seeds[-1]})",
            "",
            "```",
            text,
            "```",
            "",
        ]
    report["moved_thresholds"] = thresholds

    # 2 + 3. rearrangement and tracking on test
    record = out / "rearrangement_episodes.jsonl"
    record.unlink(missing_ok=True)
    figure = out / "episode.png"
    figure.unlink(missing_ok=True)
    test = run_episodes(
        test_seeds, True, thresholds, args.workers, chosen.steps, args.params, log, "rearrangement", record,
        figure_path=figure,
    )  # fmt: skip
    failed = [e["room_seed"] for e in test if "error" in e]
    report["failed_test_episodes"] = failed
    test = [e for e in test if "error" not in e]
    if not test:
        log(f"[csr_eval] every test episode failed ({failed}); see {record}")
        return 1
    if failed:
        log(f"[csr_eval] {len(failed)} test episodes failed and are left out of every mean: {failed}")
    rows = summarize(test, SETTINGS)
    table = rearrangement_table(rows)
    log("[rearrangement] RoomR metrics (mean over test episodes, %):\n" + table)
    report["rearrangement"] = rows
    what = "\n".join(
        f"- {s.name}: {s.what}; " + (f"moved distance {thresholds[s.name]:g} m" if s.geometric
                                    else f"moved threshold {thresholds[s.name]:g}")
        for s in SETTINGS
    )  # fmt: skip
    sections += [
        f"## Rearrangement ({len(test)} test episodes, rooms {test_seeds[0]}-{test_seeds[-1]}, closed loop"
        + (f"; failed and left out: {failed}" if failed else "")
        + ")",
        "",
        "```",
        table,
        "```",
        "",
        f"- {NO_OP}: does nothing (the start state)",
        what,
        "",
    ]
    tracking, table = tracking_summary(test)
    log("[tracking] within-trajectory ARI, ground-truth boxes, coverage trajectories:\n" + table)
    report["tracking"] = tracking
    sections += [
        "## Tracking (ARI, ground-truth boxes, both phases of every test episode)",
        "",
        "```",
        table,
        "```",
        "",
    ]

    # The picture: the first test episode under its first row, drawn by the worker that ran it.
    if figure.is_file():
        sections += ["![episode](episode.png)", ""]

    # 4. representation
    if "representation" not in skip:
        rep = representation(out, chosen, log)
        report["representation"] = rep
        sections += [
            f"## Representation ({chosen.representation_rooms} held-out test rooms)",
            "",
            "```",
            representation_table(rep),
            "```",
            "",
        ]
    # 5. speed
    if "speed" not in skip:
        sp = speed(out, chosen, log)
        report["speed"] = {k: v for k, v in sp.items()}
        sections += ["## Speed and scale", "", "```", speed_tables(sp), "```", ""]
    report["seconds"] = time.perf_counter() - t_start
    sections += [f"Suite time: {report['seconds'] / 60:.1f} min."]
    (out / "report.json").write_text(json.dumps(report, indent=1, default=float))
    (out / "report.md").write_text("\n".join(sections) + "\n")
    log(f"[csr_eval] done in {report['seconds'] / 60:.1f} min: {out / 'report.md'}, {out / 'report.json'}")
    log_file.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
