"""calibrate_geometry: choose the 3D parameters of M_CSR and of the geometric change rule on val episodes.

    calibrate_geometry --out results/geometry.json                  # 6 val episodes (rooms 101000-101005)
    calibrate_geometry --episodes 1 --steps 10 --out /tmp/g.json    # a quick look at the harness

Each val episode is simulated and encoded once per (trajectory, boxes): the heuristic trajectory with
ground-truth boxes (the GT-BT row) and the coverage explorer with the learned detector's boxes (the full row),
both with the noisy depth sensor. Then, without executing anything:
1. every M_CSR geometry of MAP_GRID builds both phases' graphs, scored by tracking ARI (mean over both phases,
   both settings and every episode) and by the configured change rule's moved-object F1 on those graphs; the
   chosen geometry is the best F1 among those within --ari-tolerance of the best ARI (what moved is the
   job; tracking is kept near its best);
2. with the configured M_CSR geometry (every grid point's graphs would not fit in memory), every change-rule
   setting of CHANGE_GRID is scored by the moved objects found and flagged (F1 over all episodes and both
   settings).
With --static-graphs (the graph file of each phase of a scene where nothing moved, such as `csr_demo
--episode` writes for an imported real sequence), every change rule is also run on those two graphs: each
object it flags there is a false alarm, and only rules that flag at most --static-max-fraction of the
objects matched across the phases are chosen (the simulator has no detector that splits objects into
fragments the way the depth backend does on real frames; a static real scene shows what that costs).
It prints both rankings and the chosen values (ties: the configured value), for the shipped defaults or a
parameter file, and writes
everything to --out. Only val rooms are used: the test split never chooses anything. Episodes run in
--workers processes (a local dask cluster, csr_ros.eval.cluster) or on a running cluster (--scheduler).
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from collections.abc import Callable, Sequence
from contextlib import ExitStack, closing
from dataclasses import replace
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from csr_ros.eval.report import checkpoint_option

# Around the values earlier, wider grids chose (docs/results.md: threshold 0.2 / 0.4, gate 0.1-0.25 m,
# distance weight 0-0.5, extent factor 0.8-1.3; the wide gate 0-1 x the larger extent above cosine 0.6-0.8),
# now with the match threshold and the gate that decide whether a moved object is absorbed into a
# neighbour's node. wide_min_extent_m is not here: it ties on ARI and was chosen by the change rule's F1;
# nor is wide_min_smaller_extent_m, chosen on 30 val rooms by the moved objects found (stop 39).
MAP_GRID = {
    "geometric_match_threshold": (0.2, 0.3, 0.4),
    "gate_m": (0.1, 0.15),
    "distance_weight": (0.0,),
    "gate_extent_factor": (0.8, 1.0),
    "wide_gate_extent_factor": (0.75,),
    "wide_match_threshold": (0.7,),
}
CHANGE_GRID = {
    "in_place_threshold": (0.7, 0.9),
    "in_place_scene_threshold": (0.0, 0.55),
    "min_place_views": (1, 3),
    "occupied_threshold": (0.65, 0.75, 0.95),
    "min_occupier_observations": (1, 2),
    "pair_threshold": (0.55, 0.9),
    "moved_distance_m": (0.2, 0.3),
    "gate_m": (0.15, 0.25, 0.5),
    "free_margin_m": (0.03, 0.05),
    "min_observations": (1, 2, 3),
    "min_free_fraction": (0.0, 0.15, 0.25),
}
SETTINGS = (("heuristic", "gt"), ("coverage", "learned"))


def grid_points(grid: dict[str, tuple]) -> list[dict[str, Any]]:
    return [dict(zip(grid, values, strict=True)) for values in itertools.product(*grid.values())]


def f1(found: int, flagged: int, truth: int) -> float:
    """F1 of moved-object detection from counts (found true moves, flagged pairs, true moves)."""
    return 2.0 * found / (flagged + truth) if flagged + truth else 0.0


def rule_report(walkthrough: Any, unshuffle: Any, change: Any, rule: dict[str, Any] | None = None) -> Any:
    """detect_changes of two scene graphs under the geometric change rule: `change` with the CHANGE_GRID
    values in `rule` (None: `change` as configured)."""
    from csr_ros.core.change_detection import detect_changes

    config = replace(change, use_geometry=True, **({k: rule[k] for k in CHANGE_GRID} if rule else {}))
    return detect_changes(walkthrough, unshuffle, config.object_match_threshold, config.moved_threshold,
                          geometry=config.geometry())  # fmt: skip


def tally_totals(episodes: list[dict[str, Any]], key: str, k: int) -> tuple[int, int, int]:
    """(found, flagged, moved) of grid point k of the episodes' `key` tallies ("change" or "map_change")."""
    found, flagged, moved = (sum(e[key][k][i] for e in episodes) for i in range(3))
    return found, flagged, moved


def score_episode(
    runner_of: Callable[[], Any],
    seed: int,
    change_only: bool = False,
    colour_weight: float = 0.0,
    node_colour_weight: float = 0.0,
) -> dict[str, Any]:
    """ARIs per MAP_GRID point, (found, flagged, moved) per CHANGE_GRID point: one episode, both settings,
    on the worker's EpisodeRunner (`runner_of()`, csr_ros.eval.cluster), the object features fused with the
    colour signature at `colour_weight`, the node features at `node_colour_weight`."""
    from csr_ros.core.types import Phase
    from csr_ros.eval.metrics import moved_f1
    from csr_ros.eval.rearrangement import Setting, build_phase, phase_ari
    from csr_ros.sim.episode import make_episode

    runner = runner_of()
    mapping, change = runner.mapping, runner.change
    truth = {int(i) for i in make_episode(seed).moved}
    phases = (Phase.WALKTHROUGH, Phase.UNSHUFFLE)
    aris: list[list[float]] = [[] for _ in grid_points(MAP_GRID)]
    counts = [[0, 0, 0] for _ in grid_points(CHANGE_GRID)]
    map_counts = [[0, 0, 0] for _ in grid_points(MAP_GRID)]  # the configured change rule on each geometry
    for trajectory, boxes in SETTINGS:
        runner.run(seed, [Setting("calibration", trajectory, boxes, "learned", depth="noisy")], execute=False)
        observations, frames = runner.last_frames(trajectory, boxes)

        def build(m: Any) -> list[Any]:
            weights = (colour_weight, node_colour_weight)
            return [build_phase(p, observations[p], frames[p], m, False, "noisy", *weights) for p in phases]  # noqa: B023

        def count_changes(w: Any, u: Any, tally: list[int], rule: dict[str, Any] | None) -> None:
            tally[2] += len(truth)
            if w.phase_map.scene_graph is None or u.phase_map.scene_graph is None:
                return
            report = rule_report(w.phase_map.scene_graph, u.phase_map.scene_graph, change, rule)
            pairs = [(m.walkthrough_node, m.unshuffle_node) for m in report.moved]
            _, recall, _ = moved_f1(pairs, w.node_instance, u.node_instance, truth)
            tally[0] += round(recall * len(truth))
            tally[1] += len(pairs)

        for k, params in enumerate(grid_points(MAP_GRID)):
            if change_only and any(getattr(mapping, n) != v for n, v in params.items()):
                continue
            built = build(replace(mapping, **params))
            aris[k].extend(phase_ari(b) for b in built)
            count_changes(*built, map_counts[k], None)
        w, u = build(mapping)
        for k, params in enumerate(grid_points(CHANGE_GRID)):
            count_changes(w, u, counts[k], params)
    return {"seed": seed, "moved": sorted(truth), "ari": aris, "change": counts, "map_change": map_counts}


def choose_geometry(
    ranking: list[int], ari: list[float], f1s: list[float], tolerance: float
) -> tuple[int, list[int]]:
    """(the chosen M_CSR geometry, the candidates): the best F1 among the geometries within `tolerance` of
    the best ARI; `ranking` lists the scored geometries by ARI (ties: the configured first), so among equal
    F1 the better ARI wins."""
    near_best = [k for k in ranking if ari[k] >= ari[ranking[0]] - tolerance]
    return max(near_best, key=lambda k: f1s[k]), near_best


def load_static_graphs(walkthrough: Path, unshuffle: Path) -> tuple[Any, Any]:
    """The scene graphs of the two phases of a static scene, from graph files (csr_ros.core.persistence)."""
    from csr_ros.core.persistence import load_graphs

    graphs = []
    for path in (walkthrough, unshuffle):
        graph = load_graphs(path).scene_graph
        if graph is None or not graph.position_valid.any():
            raise ValueError(f"{path} holds no scene graph with node positions")
        graphs.append(graph)
    return graphs[0], graphs[1]


def static_false_alarms(
    walkthrough: Any, unshuffle: Any, change: Any, rule: dict[str, Any]
) -> tuple[int, int]:
    """(objects flagged as moved, objects matched across the phases) of a change rule (CHANGE_GRID values in
    `rule`, the rest from `change`) on the two graphs of a scene where nothing moved."""
    report = rule_report(walkthrough, unshuffle, change, rule)
    return len(report.moved), len(report.matches)


def score_episodes(seeds: list[int], args: argparse.Namespace, t0: float) -> list[dict[str, Any]]:
    """score_episode of every seed, on a cluster (--scheduler, or --workers > 1 local processes) or here."""
    from csr_ros.eval import cluster
    from csr_ros.eval.rearrangement import make_episode_runner
    from csr_ros.pipeline import load_pipeline_configs

    checkpoints = (args.scene_checkpoint, args.object_checkpoint)
    make_runner = partial(make_episode_runner, args.steps, load_pipeline_configs(args.params), checkpoints)
    calls = [(s, args.change_only, args.colour_weight, args.node_colour_weight) for s in seeds]
    scored: dict[int, dict[str, Any]] = {}
    with ExitStack() as stack:
        if args.scheduler or args.workers > 1:
            client = stack.enter_context(cluster.connect(args.scheduler, args.workers))
            results = cluster.on_cluster(client, make_runner, score_episode, calls, "csr-calibrate-geometry")
        else:
            results = cluster.serial(make_runner, score_episode, calls)
        for k, value in stack.enter_context(closing(results)):
            if isinstance(value, BaseException):  # a lost worker, too often: no score without every episode
                raise RuntimeError(f"val episode {seeds[k]} could not be scored: {value}") from value
            scored[k] = value
            print(f"[calibrate_geometry] episode {len(scored)}/{len(seeds)} (room {seeds[k]}) scored, "
                  f"{time.perf_counter() - t0:.0f} s", flush=True)  # fmt: skip
    return [scored[k] for k in range(len(seeds))]


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="calibrate_geometry", description=__doc__.splitlines()[0],
        formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__,
    )  # fmt: skip
    parser.add_argument("--episodes", type=int, default=6, help="val episodes (rooms 101000, 101001, ...)")
    parser.add_argument("--steps", type=int, default=150, help="step budget per phase")
    parser.add_argument("--workers", type=int, default=2, help="episode processes (1: in this process)")
    parser.add_argument("--scheduler", default=None, help="a running dask cluster (tcp://host:port) to use")
    parser.add_argument("--params", default=None, help="node parameter file (default: config/csr.yaml)")
    parser.add_argument("--scene-checkpoint", type=checkpoint_option, default="", metavar="FILE",
                        help="scene encoder (default: shipped)")  # fmt: skip
    parser.add_argument("--object-checkpoint", type=checkpoint_option, default="", metavar="FILE",
                        help="object encoder (default: shipped)")  # fmt: skip
    parser.add_argument("--change-only", action="store_true", help="score the configured M_CSR geometry only")
    parser.add_argument("--colour-weight", type=float, default=None,
                        help="colour signature weight in the object features (default: the encoder "
                        "node's, from --params or config/csr.yaml; 0: none)")  # fmt: skip
    parser.add_argument("--node-colour-weight", type=float, default=None,
                        help="colour signature weight in the node features (default: the encoder "
                        "node's node_colour_weight, from --params or config/csr.yaml; 0: none)")  # fmt: skip
    parser.add_argument("--static-graphs", type=Path, nargs=2, default=None,
                        metavar=("WALKTHROUGH", "UNSHUFFLE"),
                        help="graph files of a scene where nothing moved: each rule's flags there are false "
                        "alarms (module docstring)")  # fmt: skip
    parser.add_argument("--static-max-fraction", type=float, default=0.05,
                        help="with --static-graphs: the most false alarms a chosen rule may flag there, as "
                        "a fraction of the objects matched across the phases (default 1 in 20)")  # fmt: skip
    parser.add_argument("--ari-tolerance", type=float, default=0.01,
                        help="the M_CSR geometry is chosen by moved-object F1 among those within this of the "
                        "best tracking ARI (default 0.01; 0: by ARI alone)")  # fmt: skip
    parser.add_argument("--out", type=Path, required=True, help="JSON file for every score")
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.steps < 1 or args.workers < 1:
        parser.error("--episodes, --steps and --workers must be >= 1")
    if args.scheduler is not None and "://" not in args.scheduler:
        parser.error(f"--scheduler wants an address like tcp://host:8786, not {args.scheduler!r}")
    if not 0 <= args.ari_tolerance <= 1:
        parser.error(f"--ari-tolerance must be in [0, 1], got {args.ari_tolerance}")
    if not 0 <= args.static_max_fraction <= 1:
        parser.error(f"--static-max-fraction must be in [0, 1], got {args.static_max_fraction}")
    static = None
    if args.static_graphs is not None:
        try:
            static = load_static_graphs(*args.static_graphs)
        except (OSError, ValueError) as exc:
            parser.error(f"--static-graphs: {exc}")

    from csr_ros.pipeline import load_colour_weight, load_pipeline_configs

    if args.colour_weight is None:
        args.colour_weight = load_colour_weight(args.params)
    if args.node_colour_weight is None:
        args.node_colour_weight = load_colour_weight(args.params, "node_colour_weight")
    for name in ("colour_weight", "node_colour_weight"):
        if not 0 <= getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be in [0, 1), got {getattr(args, name)}")
    from csr_ros.sim.rooms import SEED_SPLITS

    _, mapping, change = load_pipeline_configs(args.params)
    seeds = [SEED_SPLITS["val"][0] + 1000 + k for k in range(args.episodes)]
    map_grid, change_grid = grid_points(MAP_GRID), grid_points(CHANGE_GRID)
    t0 = time.perf_counter()
    print(
        f"[calibrate_geometry] {len(seeds)} val episodes (rooms {seeds[0]}-{seeds[-1]}), {len(map_grid)} "
        f"M_CSR geometries, {len(change_grid)} change rules, {args.workers} workers, colour weight "
        f"{args.colour_weight:g} (nodes {args.node_colour_weight:g}), encoders "
        f"{args.scene_checkpoint or 'shipped'} / {args.object_checkpoint or 'shipped'}",
        flush=True,
    )
    episodes = score_episodes(seeds, args, t0)

    configured = {k: getattr(mapping, k) for k in MAP_GRID}
    per_point = [[a for e in episodes for a in e["ari"][k]] for k in range(len(map_grid))]
    mean_ari = [float(np.nanmean(v)) if v else float("nan") for v in per_point]  # --change-only: most empty
    ranking = sorted((k for k in range(len(map_grid)) if not np.isnan(mean_ari[k])),
                     key=lambda k: (-mean_ari[k], map_grid[k] != configured))  # fmt: skip
    scores = []
    for k, params in enumerate(change_grid):
        found, flagged, moved = tally_totals(episodes, "change", k)
        scores.append(
            {**params, "found": found, "flagged": flagged, "moved": moved, "f1": f1(found, flagged, moved)}
        )
    if static is not None:
        for r in scores:
            r["static_flagged"], r["static_matched"] = static_false_alarms(*static, change, r)
            r["static_ok"] = r["static_flagged"] <= args.static_max_fraction * r["static_matched"]
    # the rules within the static scene's budget first; ties: fewer flags, then the fewest values away from
    # the configured rule
    scores.sort(key=lambda r: (not r.get("static_ok", True), -r["f1"], r["flagged"],
                               sum(r[k] != getattr(change, k) for k in CHANGE_GRID)))  # fmt: skip
    map_f1 = []
    for k in range(len(map_grid)):
        found, flagged, moved = tally_totals(episodes, "map_change", k)
        map_f1.append({"found": found, "flagged": flagged, "moved": moved, "f1": f1(found, flagged, moved)})
    print("[calibrate_geometry] M_CSR geometry by tracking ARI (both phases, GT-BT and full settings), with "
          "the configured change rule's moved-object F1 on its graphs:")  # fmt: skip
    for k in ranking[:10]:
        m = map_f1[k]
        print(
            f"  ARI {mean_ari[k]:.3f}  F1 {m['f1']:.3f} (found {m['found']}/{m['moved']}, flagged "
            f"{m['flagged']})  {map_grid[k]}" + ("  (configured)" if map_grid[k] == configured else "")
        )
    within = "" if static is None else (
        f", among those flagging at most {args.static_max_fraction:g} of the static scene's matched objects "
        f"({sum(r['static_ok'] for r in scores)} of {len(scores)} rules)"
    )  # fmt: skip
    print(f"[calibrate_geometry] change rule with the configured geometry, by moved-object F1{within}:")
    for r in scores[:10]:
        alarms = "" if static is None else f", static scene {r['static_flagged']} of {r['static_matched']}"
        print(f"  F1 {r['f1']:.3f}  found {r['found']}/{r['moved']}, flagged {r['flagged']}{alarms}  "
              f"{ {k: r[k] for k in CHANGE_GRID} }")  # fmt: skip
    if static is not None and not scores[0]["static_ok"]:
        print("[calibrate_geometry] no rule of the grid keeps the static scene within its budget: the best "
              "F1 is chosen")  # fmt: skip
    map_choice, near_best = choose_geometry(ranking, mean_ari, [m["f1"] for m in map_f1], args.ari_tolerance)
    print(f"[calibrate_geometry] M_CSR geometry chosen by F1 among the {len(near_best)} within "
          f"{args.ari_tolerance:g} of the best ARI: F1 {map_f1[map_choice]['f1']:.3f}, ARI "
          f"{mean_ari[map_choice]:.3f}")  # fmt: skip
    chosen = {
        "graph_builder": map_grid[map_choice],
        "change_detector": {k: scores[0][k] for k in CHANGE_GRID},
    }
    print("[calibrate_geometry] chosen (graph_builder / change_detector parameters):")
    for section, values in chosen.items():
        print(f"  {section}: " + ", ".join(f"{k}: {v}" for k, v in values.items()))
    if chosen["graph_builder"] != configured:
        print("[calibrate_geometry] the configured M_CSR geometry is not the best: the change scores are for "
              "the configured one; set the chosen geometry and run again")  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    result = {"seeds": seeds, "steps": args.steps, "colour_weight": args.colour_weight,
              "node_colour_weight": args.node_colour_weight, "map_grid": map_grid, "ari": mean_ari,
              "static_graphs": None if static is None else [str(p) for p in args.static_graphs],
              "static_max_fraction": args.static_max_fraction, "ari_tolerance": args.ari_tolerance,
              "map_change_scores": map_f1,
              "change_scores": scores, "chosen": chosen, "episodes": episodes}  # fmt: skip
    args.out.write_text(json.dumps(result, indent=1))
    print(f"[calibrate_geometry] wrote {args.out} ({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
