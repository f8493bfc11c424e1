"""csr_eval: the evaluation suite. Every number of docs/results.md comes from here.

    csr_eval --out results/            # reduced size: 6 val + 12 test episodes
    csr_eval --out results/ --full     # 100 val + 100 test episodes, the full held-out sets
    csr_eval --out /tmp/r --tiny       # a few minutes: every table, numbers meaningless (the CI test)

Stages, each writing JSON under --out, then report.md with every table and episode.png:
1. calibration (val episodes): per row of the rearrangement table, the moved threshold with the best
   change-detection F1 (the val split only; the test split never chooses anything), and why the moved objects
   were missed there at the chosen values;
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
import os
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from contextlib import ExitStack, closing
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from csr_ros.eval.report import checkpoint_option, format_table, machine, write_json
from csr_ros.sim.episode import SAME_RECEPTACLE_MIN_DISTANCE
from csr_ros.sim.rooms import SEED_SPLITS

if TYPE_CHECKING:
    from distributed import Client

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

# ----------------------------------------------------------------------------- episodes

Figure = np.ndarray  # RGB, what csr_ros.viz.episode_figure.save_png writes


def _run_episode(
    runner: Callable[[], Any], seed: int, execute: bool, thresholds: dict[str, float] | None, draw: bool
) -> tuple[dict[str, Any], list[str], Figure | None]:
    """One episode: its result (a failed one: room_seed and error), its log lines and, with `draw`, its
    picture (returned, not written: the worker may be another machine)."""
    from csr_ros.eval.rearrangement import SETTINGS

    lines: list[str] = []
    figure = None
    t0 = time.perf_counter()
    try:
        episode_runner = runner()
        t0 = time.perf_counter()  # a worker builds its runner on its first episode: not that episode's time
        out = episode_runner.run(
            seed,
            SETTINGS,
            moved_thresholds=thresholds,
            execute=execute,
            sweep=MOVED_GRID if not execute else (),
            tracking_grid=TRACKING_GRID if execute else (),
            log=lines.append,
            figure_setting=FIGURE_SETTING if draw else None,
        )
        figure = episode_runner.figure if draw else None
    except Exception:  # one broken episode must not lose the others: recorded, reported, left out of means
        out = {"room_seed": seed, "error": traceback.format_exc(limit=8)}
    out["seconds"] = time.perf_counter() - t0
    return out, lines, figure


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
    client: Client | None = None,
    checkpoints: tuple[str, str] = ("", ""),
) -> list[dict[str, Any]]:
    """Episodes on `client`'s cluster, else on a local cluster of `workers` processes (made and closed here),
    else (workers 0 or 1) one after the other in this process; each worker builds its own simulator and
    encoders. The results come back in seed order, whatever ran where: the same as the serial run's.

    Each result is appended to `record` (JSON lines) as it arrives; a failed episode is a dict with "error"
    (an exception in the episode, or a worker lost more often than dask allows). With `figure_path`, the first
    seed's episode is also drawn there (PNG, FIGURE_SETTING). `checkpoints`: the scene and object encoder
    files of the workers ('' = shipped).
    """
    from csr_ros.eval import cluster
    from csr_ros.eval.rearrangement import make_episode_runner
    from csr_ros.pipeline import load_pipeline_configs
    from csr_ros.viz.episode_figure import save_png

    # Read here and shipped with the tasks, so workers on other machines need no copy of the file.
    make_runner = partial(make_episode_runner, steps, load_pipeline_configs(config_path), checkpoints)
    calls = [(s, execute, thresholds, figure_path is not None and k == 0) for k, s in enumerate(seeds)]
    results: dict[int, dict[str, Any]] = {}
    t0 = time.perf_counter()
    with ExitStack() as stack:
        if client is None and workers > 1:
            client = stack.enter_context(cluster.connect(None, workers))
        if client is None:
            episodes = cluster.serial(make_runner, _run_episode, calls)
        else:
            episodes = cluster.on_cluster(client, make_runner, _run_episode, calls, name=f"csr-eval-{what}")
        done = stack.enter_context(closing(episodes))  # an early exit cancels what is left and frees workers
        for k, value in done:
            seed = seeds[k]
            if isinstance(value, BaseException):  # the engine's failure, not the episode's
                error = f"{type(value).__name__}: {value}"
                value = ({"room_seed": seed, "error": error, "seconds": 0.0}, [], None)
            out, lines, figure = value
            results[seed] = out
            if figure is not None and figure_path is not None:
                save_png(str(figure_path), figure)
            if record is not None:
                with record.open("a") as f:
                    f.write(json.dumps(out) + "\n")
            if "error" in out:
                log(f"[{what}] room {out['room_seed']} FAILED:\n{out['error']}")
            n = len(results)
            eta = (time.perf_counter() - t0) / n * (len(seeds) - n)
            log(
                f"[{what}] episode {n}/{len(seeds)}: room {out['room_seed']} in {out['seconds']:.0f} s "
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


def val_miss_rows(val: Sequence[dict[str, Any]], chosen: dict[str, float]) -> list[dict[str, Any]]:
    """Per row, its val episodes' moved objects found, flagged and missed (by cause) at the row's chosen
    value, in the shape `miss_table` reads: finding on val, with no plan executed."""
    from csr_ros.eval.rearrangement import SETTINGS, change_totals

    rows = []
    for s in SETTINGS:
        scored = [e["settings"][s.name].get("sweep", {}).get(f"{chosen[s.name]:g}") for e in val]
        scored = [c for c in scored if c is not None and "missed" in c]
        if not scored:
            continue
        totals = change_totals(scored)
        totals["moved_total"] = totals["moved_found"] + sum(totals["missed"].values())
        rows.append({"row": s.name, **totals})
    return rows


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


def miss_table(rows: Sequence[dict[str, Any]]) -> str:
    """Per row, why the truly moved objects it did not find were missed (`metrics.MISS_CAUSES`, in the order
    they are tested), and the flagged pairs that were not a moved object; empty without the counts."""
    from csr_ros.eval.metrics import MISS_CAUSES

    counted = [r for r in rows if "missed" in r]
    if not counted:
        return ""
    head = ["row", "missed", *MISS_CAUSES, "false flags"]
    lines = [
        [r["row"], str(r["moved_total"] - r["moved_found"]), *(str(r["missed"][k]) for k in MISS_CAUSES),
         str(r["flagged"] - r["moved_found"])]
        for r in counted
    ]  # fmt: skip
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


def representation(
    out: Path, size: Size, log: Callable[[str], None], checkpoints: tuple[str, str] = ("", "")
) -> dict[str, Any]:
    """Held-out sets of test rooms (built once, cached in out/data), then the encoders (`checkpoints`, '' =
    shipped) scored on them beside a random-init one (eval_representation)."""
    from csr_ros.datasets.object_matching import build_object_matching_set
    from csr_ros.datasets.probes import build_probe_sets
    from csr_ros.datasets.retrieval import build_retrieval_triplets
    from csr_ros.eval.eval_representation import evaluate_checkpoints
    from csr_ros.model.checkpoint import resolve_checkpoint

    rooms = size.representation_rooms
    lo = SEED_SPLITS["test"][0]
    seeds = list(range(lo, lo + rooms))
    data = out / "data"
    data.mkdir(parents=True, exist_ok=True)
    sets = {
        "retrieval": ("retrieval triplets", build_retrieval_triplets, {"per_room": size.retrieval_per_room}),
        "probes": ("probe sets", build_probe_sets, {"max_per_class": size.probe_max_per_class}),
        "objects": ("object-matching views (walkthrough, unshuffle)", build_object_matching_set, {}),
    }
    paths = {}
    for name, (what, build, options) in sets.items():
        paths[name] = data / f"test_{name}_{rooms}.npz"
        if not paths[name].exists():
            log(f"[representation] building {what} on {rooms} test rooms")
            build(seeds, paths[name], progress=log, **options)
    results, _ = evaluate_checkpoints(
        resolve_checkpoint(checkpoints[0], "scene"), resolve_checkpoint(checkpoints[1], "object"),
        paths["retrieval"], paths["probes"], paths["objects"],
    )  # fmt: skip
    text = json.dumps(results, indent=1)
    (out / "representation.json").write_text(text)
    return json.loads(text)  # as the report reads it back: JSON keys and lists


def speed(out: Path, size: Size, log: Callable[[str], None]) -> dict[str, Any]:
    """The three benchmarks, side by side in this run; each one's numbers also go to out/speed_*.json."""
    from csr_ros.core.phase_map import MapConfig
    from csr_ros.eval import bench_encoder, bench_graph_update, bench_pipeline

    results = {}
    log("[speed] encoder: paper config (fp32, batch 100) and the shipped one, n = 5, 10, 15")
    options = bench_encoder.quick_options() if size.quick else {"repeats": size.encoder_repeats}
    results["encoder"] = bench_encoder.benchmark(**options)
    log("[speed] graph update as the graph grows")
    options = dict(bench_graph_update.QUICK_OPTIONS) if size.quick else {}
    results["graph_update"] = bench_graph_update.benchmark(**options, averaging=MapConfig().averaging)
    log("[speed] the pipeline through ROS against in-process")
    results["pipeline"] = bench_pipeline.benchmark(seconds=8.0 if size.quick else 0.0)
    for name, payload in results.items():
        write_json(out / f"speed_{name}.json", payload)
    return results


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


@dataclass
class SuiteRun:
    """One csr_eval run: where it writes, how big it is, and the report it builds stage by stage."""

    out: Path
    size_name: str
    size: Size
    val_seeds: list[int]
    test_seeds: list[int]
    workers: int
    params: str | None
    log: Callable[[str], None]
    client: Client | None = None  # the cluster every stage's episodes run on; None: serial, in this process
    checkpoints: tuple[str, str] = ("", "")  # the scene and object encoders ('' = shipped)
    report: dict[str, Any] = field(default_factory=dict)
    sections: list[str] = field(default_factory=list)

    def section(self, title: str, body: str, *extra: str) -> None:
        """A report.md section: a title, a code block, then extra lines."""
        self.sections += [f"## {title}", "", "```", body, "```", "", *extra]

    def episodes(
        self, seeds: list[int], execute: bool, thresholds: dict[str, float] | None, what: str, **kw: Any
    ) -> tuple[list[dict[str, Any]], list[int], Path]:
        """Run episodes, each result appended to out/<what>_episodes.jsonl; (the good results, the failed
        seeds, the record)."""
        record = self.out / f"{what}_episodes.jsonl"
        record.unlink(missing_ok=True)
        done = run_episodes(
            seeds,
            execute,
            thresholds,
            self.workers,
            self.size.steps,
            self.params,
            self.log,
            what,
            record,
            client=self.client,
            checkpoints=self.checkpoints,
            **kw,
        )
        return [e for e in done if "error" not in e], [e["room_seed"] for e in done if "error" in e], record


def calibration_stage(run: SuiteRun, moved_threshold: float, moved_distance_m: float) -> dict[str, float]:
    """1. On val, per rearrangement row, the moved value with the best change-detection F1."""
    from csr_ros.eval.rearrangement import SETTINGS

    thresholds = {s.name: moved_distance_m if s.geometric else moved_threshold for s in SETTINGS}
    if run.val_seeds:
        val, failed, _ = run.episodes(run.val_seeds, False, None, "calibration")
        run.report["failed_val_episodes"] = failed
        thresholds, table = choose_thresholds(val, moved_threshold, moved_distance_m)
        width = max(len(r) for r in table) - 2
        text = format_table(["row"] + [f"F1 at value {k + 1}" for k in range(width)] + ["chosen"],
                            [r[:-1] + [""] * (width + 2 - len(r)) + r[-1:] for r in table])  # fmt: skip
        run.log("[calibration] moved-object F1 on val per moved threshold:\n" + text)
        (run.out / "calibration.json").write_text(
            json.dumps({"episodes": val, "thresholds": thresholds}, indent=1)
        )
        seeds = run.val_seeds
        title = (
            f"Calibration: moved threshold per row ({len(seeds)} val episodes, rooms {seeds[0]}-{seeds[-1]})"
        )
        run.section(title, text)
        rows = val_miss_rows(val, thresholds)
        run.report["val_missed"] = rows
        misses = miss_table(rows)
        if misses:
            run.log("[calibration] why the moved objects were missed on val (chosen values):\n" + misses)
            title = "Why the moved objects were missed (val episodes at the chosen values; finding only)"
            run.section(title, misses, *MISS_LEGEND, "")
    run.report["moved_thresholds"] = thresholds
    return thresholds


def rearrangement_stage(run: SuiteRun, thresholds: dict[str, float]) -> list[dict[str, Any]]:
    """2. The test episodes closed loop: the RoomR table (and the episode picture). Empty when all failed."""
    from csr_ros.eval.rearrangement import NO_OP, SETTINGS, summarize

    figure = run.out / "episode.png"
    figure.unlink(missing_ok=True)
    test, failed, record = run.episodes(run.test_seeds, True, thresholds, "rearrangement", figure_path=figure)
    run.report["failed_test_episodes"] = failed
    if not test:
        run.log(f"[csr_eval] every test episode failed ({failed}); see {record}")
        return []
    if failed:
        run.log(f"[csr_eval] {len(failed)} test episodes failed and are left out of every mean: {failed}")
    rows = summarize(test, SETTINGS)
    table = rearrangement_table(rows)
    run.log("[rearrangement] RoomR metrics (mean over test episodes, %):\n" + table)
    run.report["rearrangement"] = rows
    what = [
        f"- {s.name}: {s.what}; " + (f"moved distance {thresholds[s.name]:g} m" if s.geometric
                                    else f"moved threshold {thresholds[s.name]:g}")
        for s in SETTINGS
    ]  # fmt: skip
    seeds = run.test_seeds
    title = f"Rearrangement ({len(test)} test episodes, rooms {seeds[0]}-{seeds[-1]}, closed loop"
    title += (f"; failed and left out: {failed}" if failed else "") + ")"
    run.section(title, table, f"- {NO_OP}: does nothing (the start state)", *what, "")
    misses = miss_table(rows)
    if misses:
        run.log("[rearrangement] why the moved objects were missed (first cause that applies):\n" + misses)
        run.section("Why the moved objects were missed (test episodes; the first cause that applies)", misses,
                    *MISS_LEGEND, "")  # fmt: skip
    return test


MISS_LEGEND = (
    "- unseen: never in view in one phase; undetected: in view, no kept box on it (IoU 0.5) in one phase; "
    "absorbed: detected, but no node is it by majority in one phase",
    "- in_place: its nodes matched and judged unmoved; wrong_partner: a node of it flagged moved with "
    "another object's node; matched_to_another: a node of it matched, unmoved, with another object's node",
    "- not_gone / not_appeared: its walkthrough / unshuffle place was not seen free in the other phase (or a "
    "look-alike stood there); unpaired: gone and appeared, not paired with each other",
    "- false flags: flagged pairs that are not one moved object",
)


def tracking_stage(run: SuiteRun, test: list[dict[str, Any]]) -> None:
    """3. Within-trajectory ARI on the same test episodes (ground-truth boxes, coverage trajectories)."""
    tracking, table = tracking_summary(test)
    run.log("[tracking] within-trajectory ARI, ground-truth boxes, coverage trajectories:\n" + table)
    run.report["tracking"] = tracking
    run.section("Tracking (ARI, ground-truth boxes, both phases of every test episode)", table)
    if (run.out / "episode.png").is_file():  # the first test episode, drawn by the worker that ran it
        run.sections += ["![episode](episode.png)", ""]


def parse_args(argv: Sequence[str] | None) -> tuple[argparse.Namespace, str, set[str]]:
    """The options, the size's name and the stages to skip (argparse errors exit 2)."""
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
        help="episode worker processes of a local dask cluster; 0 or 1: one after the other in this process "
        "(default: min(2, cores))",
    )
    parser.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDRESS",
        help="run the episodes on the running dask cluster at ADDRESS (e.g. tcp://host:8786) instead of a "
        "local one; tasks and results travel as pickle: only a cluster you trust",
    )
    parser.add_argument(
        "--params", default=None, help="node parameter file (default: the shipped config/csr.yaml)"
    )
    parser.add_argument(
        "--scene-checkpoint", type=checkpoint_option, default="", metavar="FILE",
        help="scene encoder checkpoint of the CSR rows and the representation stage (default: shipped)",
    )  # fmt: skip
    parser.add_argument(
        "--object-checkpoint", type=checkpoint_option, default="", metavar="FILE",
        help="object encoder checkpoint (default: shipped)",
    )  # fmt: skip
    parser.add_argument("--skip", default="", help="comma-separated stages to skip: representation,speed")
    args = parser.parse_args(argv)
    name = "full" if args.full else "tiny" if args.tiny else "reduced"
    chosen = SIZES[name]
    args.val_episodes = chosen.val_episodes if args.val_episodes is None else args.val_episodes
    args.test_episodes = chosen.test_episodes if args.test_episodes is None else args.test_episodes
    if args.val_episodes < 0 or args.test_episodes < 1 or args.workers < 0:
        parser.error("--test-episodes must be >= 1 and --val-episodes and --workers >= 0")
    if args.scheduler is not None and "://" not in args.scheduler:
        parser.error(f"--scheduler wants an address like tcp://host:8786, not {args.scheduler!r}")
    skip = {s.strip() for s in args.skip.split(",") if s.strip()}
    if unknown := skip - {"representation", "speed"}:
        parser.error(f"unknown stages in --skip: {sorted(unknown)}")
    return args, name, skip


def main(argv: Sequence[str] | None = None) -> int:
    args, size_name, skip = parse_args(argv)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    log_file = (out / "suite.log").open("a")

    def log(line: str) -> None:
        print(line, flush=True)
        log_file.write(line + "\n")
        log_file.flush()

    from csr_ros.pipeline import load_pipeline_configs

    _, _, change = load_pipeline_configs(args.params)
    size = SIZES[size_name]
    val_lo, test_lo = SEED_SPLITS["val"][0], SEED_SPLITS["test"][0]
    # Episodes start past the recorded sample bags' seeds (200000-200001), so the shipped demo is not scored.
    run = SuiteRun(
        out, size_name, size,
        list(range(val_lo + 1000, val_lo + 1000 + args.val_episodes)),
        list(range(test_lo + 1000, test_lo + 1000 + args.test_episodes)),
        args.workers, args.params, log, checkpoints=(args.scene_checkpoint, args.object_checkpoint),
    )  # fmt: skip
    t_start = time.perf_counter()
    if args.scheduler:
        engine = f"episodes on the dask cluster at {args.scheduler}"
    elif args.workers > 1:
        engine = f"episodes on a local dask cluster of {args.workers} workers"
    else:
        engine = "episodes one after the other in this process"
    log(
        f"[csr_eval] {size_name} size: {args.val_episodes} val + {args.test_episodes} test episodes, "
        f"{size.steps}-step phases, {engine}; {machine()}; results in {out}"
    )
    encoders = dict(zip(("scene", "object"), (path or "shipped" for path in run.checkpoints), strict=True))
    log(f"[csr_eval] encoders: scene {encoders['scene']}, object {encoders['object']}")
    run.report.update(machine=machine(), size=size_name, encoders=encoders, val_seeds=run.val_seeds,
                      test_seeds=run.test_seeds, steps=size.steps)  # fmt: skip
    run.sections += [f"# csr_ros evaluation ({size_name} size)", "", f"Machine: {machine()}.", "",
                     f"Encoders: scene {encoders['scene']}, object {encoders['object']}.", ""]  # fmt: skip
    with ExitStack() as stack:
        if args.scheduler or args.workers > 1:  # one cluster for both episode stages, closed before the rest
            from csr_ros.eval.cluster import connect

            run.client = stack.enter_context(connect(args.scheduler, args.workers))
        thresholds = calibration_stage(run, change.moved_threshold, change.moved_distance_m)
        test = rearrangement_stage(run, thresholds)
        run.client = None
    if not test:
        return 1
    tracking_stage(run, test)
    if "representation" not in skip:
        rep = representation(out, size, log, run.checkpoints)
        run.report["representation"] = rep
        run.section(
            f"Representation ({size.representation_rooms} held-out test rooms)", representation_table(rep)
        )
    if "speed" not in skip:
        run.report["speed"] = speed(out, size, log)
        run.section("Speed and scale", speed_tables(run.report["speed"]))
    run.report["seconds"] = time.perf_counter() - t_start
    run.sections += [f"Suite time: {run.report['seconds'] / 60:.1f} min."]
    (out / "report.json").write_text(json.dumps(run.report, indent=1, default=float))
    (out / "report.md").write_text("\n".join(run.sections) + "\n")
    log(
        f"[csr_eval] done in {run.report['seconds'] / 60:.1f} min: {out / 'report.md'}, {out / 'report.json'}"
    )
    log_file.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
