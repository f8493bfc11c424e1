"""Speed of `FrameEncoder.encode_frame` (scene encoder on n^2 pairs + object encoder on n boxes) on CPU.

Variants: the reference (default the paper config, fp32, batch 100, as the official code runs it) and the
benchmarked config in fp32 and in bf16 (autocast + channels_last): by default "shipped", the configs of the
shipped scene.pt and object.pt (each encoder at its own input size), or one registered config for both;
`--also` adds more configs, each in fp32 and bf16. Weights are random-init (speed does not depend on them).
One frame = one `encode_frame` call on a random uint8 image with n random boxes;
"inputs" = n^2 scene pairs + n object inputs, pairs/s = inputs / median frame time. The variants are measured
side by side: every repetition times each (n, variant) once, in a rotating order, so a stall of the (noisy)
machine hits all variants alike; a warm-up round (untimed) comes first. ratio = reference fp32 median ms /
this median ms (higher = faster). `--configs` names all the benchmarked configs at once (instead of
`--config` and `--also`), `--precision fp32` leaves bf16 out, `--reference-sizes` times the (slow) reference
at fewer sizes (its ratio is then empty elsewhere), `--json -` prints the results as JSON on stdout (a
"summary" of ms/frame and pairs/s per config and n, and every row). A shared-trunk config
(`csr_ros.model.shared_trunk`) is timed like any other: its encode_frame runs one trunk pass per frame.
Reports, never asserts:

    python -m csr_ros.eval.bench_encoder [--config shipped] [--also fast] [--sizes 5,10,15] [--repeats 5]
        [--json out.json]
    python -m csr_ros.eval.bench_encoder --configs shipped,fast192+fast --precision fp32 --sizes 5,10,20,30 \
        --reference-sizes 5,10 --threads 1 --json -
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch

from csr_ros.eval.report import cpu_name, format_table, positive_int_list, write_json
from csr_ros.model.checkpoint import CheckpointError, read_checkpoint, shipped_checkpoint
from csr_ros.model.encoder import CONFIGS, EncoderConfig, build_encoder, get_config
from csr_ros.model.inference import FrameEncoder
from csr_ros.model.precision import cpu_flags

__all__ = ["Row", "main"]


@dataclass(frozen=True)
class Variant:
    """What one benchmark line times: a scene and an object encoder config, in fp32 or bf16."""

    label: str
    scene: EncoderConfig
    object: EncoderConfig
    bf16: bool


def shipped_configs() -> tuple[EncoderConfig, EncoderConfig]:
    """The configs of the shipped scene and object checkpoints (they may differ in input size)."""
    scene, object_ = (read_checkpoint(shipped_checkpoint(kind))["config"] for kind in ("scene", "object"))
    return scene, object_


def _pair(name: str) -> tuple[str, EncoderConfig, EncoderConfig]:
    """(label, scene config, object config) of "shipped", of a registered config for both, or of
    "scene+object" (two registered configs, e.g. fast192+fast: the per-pair encoders shipped before); KeyError
    if unknown."""
    if name == "shipped":
        scene, object_ = shipped_configs()
        label = scene.name if scene == object_ else f"{scene.name}+{object_.name}"
        return f"shipped ({label})", scene, object_
    if "+" in name:
        scene_name, object_name = name.split("+", 1)
        return name, get_config(scene_name), get_config(object_name)
    cfg = get_config(name)
    return cfg.name, cfg, cfg


@dataclass
class Row:
    """One benchmark line."""

    config: str
    image_size: int  # the scene encoder's input side
    object_image_size: int
    pair_window: float  # the scene encoder's (1.0: the whole frame)
    width: int
    precision: str
    boxes: int
    inputs: int
    median_ms: float
    min_ms: float
    pairs_per_s: float
    ratio_to_reference: float


def _boxes(rng: np.random.Generator, n: int, size: int) -> np.ndarray:
    """n random boxes, 10-60% of the frame side, inside the frame."""
    wh = rng.uniform(0.1, 0.6, (n, 2)) * size
    lo = rng.uniform(0.0, 1.0, (n, 2)) * (size - wh)
    return np.concatenate([lo, lo + wh], axis=1).astype(np.float32)


def _table(rows: list[Row]) -> str:
    head = ("config", "scene px", "window", "object px", "width", "precision", "n", "inputs", "median ms")
    head += ("min ms", "pairs/s", "ratio")
    lines = [
        (
            r.config,
            str(r.image_size),
            f"{r.pair_window:.2f}",
            str(r.object_image_size),
            str(r.width),
            r.precision,
            str(r.boxes),
            str(r.inputs),
            f"{r.median_ms:.1f}",
            f"{r.min_ms:.1f}",
            f"{r.pairs_per_s:.0f}",
            "-" if math.isnan(r.ratio_to_reference) else f"{r.ratio_to_reference:.2f}x",
        )
        for r in rows
    ]
    return format_table(head, lines)


def benchmark(
    config: str = "shipped",
    reference: str = "paper",
    also: Sequence[str] = (),
    sizes: Sequence[int] = (5, 10, 15),
    repeats: int = 5,
    batch_size: int = 100,
    frame_size: int = 224,
    seed: int = 0,
    configs: Sequence[str] | None = None,
    precisions: Sequence[str] = ("fp32", "bf16"),
    reference_sizes: Sequence[int] | None = None,
) -> dict[str, Any]:
    """Time `reference` in fp32 and `config` (and `also`; or all of `configs` when given) in each of
    `precisions`, side by side in rounds; prints the machine and a table, returns the results (machine,
    options, configs, summary, rows). The reference runs at `reference_sizes` (default: all `sizes`).
    KeyError for an unknown config, FileNotFoundError/CheckpointError when "shipped" has no checkpoints."""
    if repeats < 1 or batch_size < 1 or frame_size < 16:
        raise ValueError("repeats and batch_size must be positive, frame_size >= 16")
    if not precisions or any(p not in ("fp32", "bf16") for p in precisions):
        raise ValueError(f"precisions must be fp32 and/or bf16, got {list(precisions)}")
    options = {k: v for k, v in locals().items()}
    sizes = sorted(set(sizes))
    reference_sizes = sizes if reference_sizes is None else sorted(set(reference_sizes) & set(sizes))
    reference_config = get_config(reference)
    pairs = [_pair(name) for name in ([config, *also] if configs is None else configs)]
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    variants = [Variant(reference_config.name, reference_config, reference_config, False)]
    for label, scene, object_ in pairs:
        for bf16 in [p == "bf16" for p in dict.fromkeys(precisions)]:
            if not any((v.scene, v.object, v.bf16) == (scene, object_, bf16) for v in variants):
                variants.append(Variant(label, scene, object_, bf16))
    encoders = [
        FrameEncoder(build_encoder(v.scene), build_encoder(v.object), batch_size=batch_size, bf16=v.bf16)
        for v in variants
    ]
    image = rng.integers(0, 256, (frame_size, frame_size, 3), dtype=np.uint8)
    frames = {n: _boxes(rng, n, frame_size) for n in sizes}

    flags = cpu_flags()
    print(
        f"machine: {cpu_name()}, cpu_count={os.cpu_count()}, torch {torch.__version__} "
        f"threads={torch.get_num_threads()}, cpu capability {torch.backends.cpu.get_cpu_capability()}, "
        f"amx_bf16={'amx_bf16' in flags}, avx512_bf16={'avx512_bf16' in flags}"
    )
    print(
        f"load average {os.getloadavg()[0]:.2f}; frame {frame_size}px, batch {batch_size}, "
        f"sizes {sizes} (reference {reference_sizes}), repeats {repeats} (+1 warm-up), seed {seed}"
    )
    t_start = time.perf_counter()
    times: dict[tuple[int, int], list[float]] = {(v, n): [] for v in range(len(variants)) for n in sizes}
    for rnd in range(repeats + 1):
        for n in sizes:
            # Rotate the order each round so no variant always runs right after a particular other one.
            order = [(rnd + k) % len(variants) for k in range(len(variants))]
            for v in order:
                if v == 0 and n not in reference_sizes:
                    continue
                t0 = time.perf_counter()
                encoders[v].encode_frame(image, frames[n])
                dt = time.perf_counter() - t0
                if rnd > 0:  # round 0 warms up oneDNN's per-shape kernels
                    times[(v, n)].append(dt)

    rows: list[Row] = []
    ref_ms = {n: float(np.median(times[(0, n)])) * 1e3 if times[(0, n)] else math.nan for n in sizes}
    for v, variant in enumerate(variants):
        for n in sizes:
            if not times[(v, n)]:
                continue
            ms = np.array(times[(v, n)]) * 1e3
            med = float(np.median(ms))
            rows.append(
                Row(
                    config=variant.label,
                    image_size=variant.scene.image_size,
                    object_image_size=variant.object.image_size,
                    pair_window=variant.scene.pair_window,
                    width=variant.scene.width,
                    precision="bf16" if variant.bf16 else "fp32",
                    boxes=n,
                    inputs=n * n + n,
                    median_ms=med,
                    min_ms=float(ms.min()),
                    pairs_per_s=(n * n + n) / (med / 1e3),
                    ratio_to_reference=ref_ms[n] / med,
                )
            )
    print(_table(rows))
    print(
        f"ratio = {reference_config.name} fp32 median ms / row median ms; "
        "inputs = n^2 scene pairs + n object inputs"
    )
    print(f"total benchmark time {time.perf_counter() - t_start:.1f} s")
    summary: dict[str, dict[str, dict[str, float]]] = {}
    for r in rows:
        summary.setdefault(f"{r.config} {r.precision}", {})[str(r.boxes)] = {
            "ms_per_frame": r.median_ms,
            "pairs_per_s": r.pairs_per_s,
        }
    return {
        "machine": {
            "cpu": cpu_name(),
            "cpu_count": os.cpu_count(),
            "torch": torch.__version__,
            "threads": torch.get_num_threads(),
            "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "amx_bf16": "amx_bf16" in flags,
        },
        "args": {
            **options,
            "also": list(also),
            "sizes": sizes,
            "configs": None if configs is None else list(configs),
            "precisions": list(precisions),
            "reference_sizes": reference_sizes,
        },
        "load_average": os.getloadavg()[0],
        "configs": {v.label: {"scene": v.scene.to_dict(), "object": v.object.to_dict()} for v in variants},
        "summary": summary,
        "rows": [
            {k: (None if isinstance(x, float) and math.isnan(x) else x) for k, x in asdict(r).items()}
            for r in rows
        ],
    }


def quick_options() -> dict[str, Any]:
    """The tiny run the tests and `csr_eval --tiny` use: the tiny config, n = 2, 3, one round."""
    return {"config": "tiny", "reference": "tiny", "sizes": (2, 3), "repeats": 1}


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; prints the machine, a table and returns 0."""
    parser = argparse.ArgumentParser(prog="bench_encoder", description=__doc__.splitlines()[0])
    parser.add_argument(
        "--config",
        default="shipped",
        help=f"config to benchmark: 'shipped' (the shipped checkpoints' configs) or one of {sorted(CONFIGS)}",
    )
    parser.add_argument("--reference", default="paper", help="reference config, timed in fp32 only")
    parser.add_argument(
        "--also", action="append", default=[], metavar="CONFIG", help="more configs, each in fp32 and bf16"
    )
    parser.add_argument(
        "--configs",
        default=None,
        help="comma-separated configs to benchmark, all at once ('shipped' or registered names; "
        "replaces --config and --also)",
    )
    parser.add_argument(
        "--precision", choices=("fp32", "bf16", "both"), default="both", help="precisions of the configs"
    )
    parser.add_argument(
        "--sizes", type=positive_int_list, default=None, help="boxes per frame (default 5,10,15)"
    )
    parser.add_argument(
        "--reference-sizes",
        type=positive_int_list,
        default=None,
        help="the sizes (of --sizes) at which the reference runs (default: all)",
    )
    parser.add_argument("--repeats", type=int, default=None, help="timed rounds (default 5)")
    parser.add_argument("--batch-size", type=int, default=100, help="pairs per forward pass (official: 100)")
    parser.add_argument("--frame-size", type=int, default=224, help="side of the random source frame")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true", help="tiny config, n=2,3, one round (for tests)")
    parser.add_argument(
        "--json", metavar="PATH", default=None, help="also write the results as JSON ('-': print them)"
    )
    args = parser.parse_args(argv)
    options: dict[str, Any] = {"config": args.config, "reference": args.reference, "also": args.also}
    if args.quick:
        options.update(quick_options())
    if args.sizes:
        options["sizes"] = args.sizes
    if args.repeats is not None:
        options["repeats"] = args.repeats
    if args.configs is not None:
        options["configs"] = [name.strip() for name in args.configs.split(",") if name.strip()]
        if not options["configs"]:
            parser.error("--configs needs at least one config")
    if args.precision != "both":
        options["precisions"] = (args.precision,)
    if args.reference_sizes:
        options["reference_sizes"] = args.reference_sizes
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    try:
        payload = benchmark(**options, batch_size=args.batch_size, frame_size=args.frame_size, seed=args.seed)
    except ValueError as exc:
        parser.error(str(exc))
    except KeyError as exc:
        parser.error(str(exc.args[0]))
    except (FileNotFoundError, CheckpointError) as exc:
        parser.error(f"--config shipped needs the shipped checkpoints: {exc}")
    if args.json == "-":
        print(json.dumps(payload, indent=2, default=list))
    else:
        write_json(args.json, payload)
    return 0


if __name__ == "__main__":
    sys.exit(main())
