"""Compare scene-encoder checkpoints of any registered architecture on held-out retrieval and tracking.

    compare_encoders --checkpoint runs/shared/scene/encoder.pt \\
        --retrieval data/test_retrieval_20.npz --tracking-seeds 100000 100001 100002 --json out.json

Each checkpoint (the shipped scene.pt by default among them), and a random init of each architecture given, is
scored on (1) `eval_representation`'s triplet retrieval and (2) appearance-only tracking ARI: the coverage
trajectory of each val episode's two phases with ground-truth boxes, M_CSR on node features alone (no depth),
as `csr_eval`'s tracking table, at every match threshold of a grid. A new encoder's threshold is not
calibrated, so the table gives the ARI at the best single threshold over all the sequences (chosen on them:
an upper bound, for every encoder alike) and at the shipped 0.65. `eval_representation` builds its
random-init baseline as a per-pair CSREncoder, so it cannot score a shared-trunk config; this tool builds
every model with `build_encoder`.

The tracking table also scores the issue's bar (issue 22): the boxes' HSV colour signatures
(`csr_ros.model.colour_signature`, the square roots of a 12 x 4 x 4 histogram of each box's centre, whose
cosine is the Bhattacharyya coefficient) as the node features, with no learning at all.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

COLOUR_BASELINE = "colour histogram (no learning)"
TRACKING_GRID = (
    0.1, 0.2, 0.3, 0.4, 0.5, 0.55, 0.6, 0.65, 0.7, 0.75, 0.8, 0.85, 0.9, 0.93, 0.95, 0.97, 0.98, 0.99
)  # fmt: skip


def _models(checkpoints: Sequence[Path], random_configs: Sequence[str], seed: int) -> list[tuple[str, Any]]:
    """(name, FrameEncoder-ready scene model or checkpoint path, its config) for each checkpoint and each
    random init."""
    from csr_ros.model.checkpoint import load_checkpoint
    from csr_ros.model.encoder import build_encoder, get_config

    out = []
    for path in checkpoints:
        model, config, _ = load_checkpoint(path)
        out.append((str(path), model.eval(), config))
    for name in random_configs:
        if name == "none":
            continue
        torch.manual_seed(seed)
        config = get_config(name)
        out.append((f"random init ({name})", build_encoder(config).eval(), config))
    return out


def _summary(sequences: list[list[float]]) -> dict[str, Any]:
    a = np.asarray(sequences, np.float64)
    mean = np.nanmean(a, axis=0)
    best = int(np.nanargmax(mean))
    return {
        "sequences": sequences,
        "grid": list(TRACKING_GRID),
        "mean_by_threshold": [float(v) for v in mean],
        "best_threshold": TRACKING_GRID[best],
        "ari_best_threshold": float(mean[best]),
        "ari_at_0_65": float(mean[TRACKING_GRID.index(0.65)]),
        "ari_per_sequence_oracle": float(np.nanmean(np.nanmax(a, axis=1))),
    }


def _colour_nodes(frame: Any) -> Any:
    """The frame with its boxes' colour signatures as node features (every edge one constant unit vector:
    tracking reads the nodes)."""
    edges = np.zeros((*frame.features.edge_features.shape[:-1], frame.colour.shape[1]), np.float32)
    edges[..., 0] = 1.0
    return replace(frame, features=replace(frame.features, node_features=frame.colour, edge_features=edges))


def tracking_aris(
    models: Sequence[tuple[str, Any, Any]],
    seeds: Sequence[int],
    steps: int,
    log: Any = print,
    on_sequence: Any = None,
    colour_baseline: bool = True,
    fuse_weights: Sequence[float] = (),
) -> dict[str, dict[str, Any]]:
    """Per model: ARI per threshold of TRACKING_GRID, per (episode, phase) sequence, and its summary;
    `on_sequence(results so far)` after each sequence (a long run keeps what it has). With
    `colour_baseline`, the boxes' colour signatures as node features are one more row (COLOUR_BASELINE);
    each of `fuse_weights` adds a row per model, its node features fused with the colour signatures at that
    weight (`build_phase`'s node colour weight, as FrameEncoder(node_colour_weight=...) gives them)."""
    from csr_ros.core.types import Phase
    from csr_ros.eval.rearrangement import EpisodeRunner, build_phase, phase_ari
    from csr_ros.model.checkpoint import shipped_checkpoint
    from csr_ros.model.inference import FrameEncoder
    from csr_ros.pipeline import load_pipeline_configs
    from csr_ros.sim.episode import make_episode
    from csr_ros.sim.record import simulate_phase

    detection, mapping, change = load_pipeline_configs(None)
    runner = EpisodeRunner(mapping, change, detection, steps=steps)
    object_path = shipped_checkpoint("object")  # unused by tracking (node features), needed by FrameEncoder
    for name, model, _ in models:
        runner.encoders[name] = FrameEncoder(model, object_path, bf16=False)
    if colour_baseline and not models:  # the baseline alone: boxes through the cheapest encoder
        from csr_ros.model.encoder import build_encoder, get_config

        runner.encoders["boxes"] = FrameEncoder(build_encoder(get_config("shared_tiny")).eval(), object_path)
    names = [name for name, _, _ in models] + ([COLOUR_BASELINE] if colour_baseline else [])
    names += [f"{name} + colour {w:g}" for name, _, _ in models for w in fuse_weights]
    sequences: dict[str, list[list[float]]] = {name: [] for name in names}

    def score(
        name: str, obs: Any, frames: Any, phase: Any, line: list[str], node_colour: float = 0.0
    ) -> None:
        aris = [
            phase_ari(
                build_phase(
                    phase,
                    obs,
                    frames,
                    replace(mapping, match_threshold=t),
                    False,
                    node_colour_weight=node_colour,
                )
            )
            for t in TRACKING_GRID
        ]
        sequences[name].append(aris)
        line.append(f"{name}: oracle {np.nanmax(aris):.3f}, at 0.65 {aris[TRACKING_GRID.index(0.65)]:.3f}")

    try:
        for seed in seeds:
            episode = make_episode(seed)
            for phase in (Phase.WALKTHROUGH, Phase.UNSHUFFLE):
                t0 = time.perf_counter()
                obs = simulate_phase(runner.env, episode, phase, "coverage", steps, False)[0]
                line = [f"[compare] room {seed} {phase.name.lower()} ({len(obs)} frames)"]
                frames = []
                for name, _, _ in models:
                    frames = runner._encode(obs, "gt", name)
                    score(name, obs, frames, phase, line)
                    for w in fuse_weights:
                        score(f"{name} + colour {w:g}", obs, frames, phase, line, node_colour=w)
                if colour_baseline:
                    if not frames:
                        frames = runner._encode(obs, "gt", "boxes")
                    as_nodes = [_colour_nodes(f) for f in frames]
                    score(COLOUR_BASELINE, obs, as_nodes, phase, line)
                log(", ".join(line) + f" ({time.perf_counter() - t0:.0f} s)")
                if on_sequence is not None:
                    on_sequence({name: _summary(v) for name, v in sequences.items()})
    finally:
        runner.close()
    return {name: _summary(v) for name, v in sequences.items()}


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="compare_encoders", description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", type=Path, action="append", default=[], help="scene checkpoint (repeat)")
    p.add_argument("--no-shipped", action="store_true", help="leave the shipped scene.pt out")
    p.add_argument(
        "--random",
        action="append",
        default=None,
        help="random-init config (default: shared32; none: no random init)",
    )
    p.add_argument("--retrieval", type=Path, default=None, help="held-out triplets (build_retrieval_set)")
    p.add_argument("--tracking-seeds", type=int, nargs="*", default=[], help="val episode seeds")
    p.add_argument("--steps", type=int, default=150, help="trajectory steps per phase (csr_eval: 150)")
    p.add_argument("--seed", type=int, default=0, help="random-init seed")
    p.add_argument(
        "--no-colour-baseline", action="store_true", help="leave the colour-histogram tracking row out"
    )
    p.add_argument(
        "--fuse-colour",
        type=float,
        nargs="*",
        default=[],
        help="also score each model's node features fused with the colour signatures at these weights",
    )
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    from csr_ros.model.checkpoint import shipped_checkpoint

    paths = list(args.checkpoint) + ([] if args.no_shipped else [shipped_checkpoint("scene")])
    models = _models(paths, args.random if args.random is not None else ["shared32"], args.seed)
    report: dict[str, Any] = {name: {"config": config.name} for name, _, config in models}
    if args.retrieval:
        from csr_ros.datasets.retrieval import RetrievalSet
        from csr_ros.eval.eval_representation import retrieval_accuracy

        data = RetrievalSet.load(args.retrieval)
        for name, model, config in models:
            t0 = time.perf_counter()
            r = retrieval_accuracy(model, config, data)
            report[name]["retrieval"] = r
            nodes, edges = 100 * r["node_accuracy"], 100 * r["edge_accuracy"]
            print(
                f"[compare] retrieval {name}: {100 * r['accuracy']:.1f} % (nodes {nodes:.1f}, "
                f"edges {edges:.1f}; {r['triplets']} triplets, {time.perf_counter() - t0:.0f} s)",
                flush=True,
            )

    def write() -> None:
        if args.json:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(report, indent=1))

    def keep(partial: dict[str, dict[str, Any]]) -> None:
        for name, r in partial.items():
            report.setdefault(name, {"config": None})["tracking"] = r
        write()

    if args.tracking_seeds:
        say = lambda s: print(s, flush=True)  # noqa: E731
        tracked = tracking_aris(
            models, args.tracking_seeds, args.steps, say, keep, not args.no_colour_baseline, args.fuse_colour
        )
        for name, r in tracked.items():
            report.setdefault(name, {"config": None})["tracking"] = r
            print(
                f"[compare] tracking ARI {name}: {r['ari_best_threshold']:.3f} at the best single threshold "
                f"{r['best_threshold']:g}, {r['ari_at_0_65']:.3f} at 0.65, per-sequence oracle "
                f"{r['ari_per_sequence_oracle']:.3f} ({len(r['sequences'])} sequences)",
                flush=True,
            )
    write()
    return 0


if __name__ == "__main__":
    sys.exit(main())
