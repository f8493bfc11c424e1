"""`train_encoder`: MoCo v2 training of the scene or object encoder on a simulator training set.

    train_encoder --config config/train_scene.yaml --data data/train.npz --out runs/scene [--steps N]

The run keeps its resumable state in ``<out>/state.pt`` (rerunning the same command resumes from it) and at
the end exports the query encoder as an inference checkpoint ``<out>/encoder.pt`` (csr_ros.model.checkpoint,
loadable with weights_only) with the training facts in its ``extra``.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

from csr_ros.model.checkpoint import save_checkpoint
from csr_ros.model.dataset import PairIndices, TrainingSet
from csr_ros.model.moco import EDGE, NODE, MocoTrainer, PairBatch, TrainConfig


def _batch(data: TrainingSet, query: PairIndices, key: PairIndices) -> PairBatch:
    return PairBatch(
        data.decode(query.frames),
        query.rect_i,
        query.rect_j,
        data.decode(key.frames),
        key.rect_i,
        key.rect_j,
        np.where(query.is_node, NODE, EDGE),
        query.group,
    )


def make_sampler(  # noqa: ANN201 - a PairSampler
    data: TrainingSet, kind: str, rooms_per_batch: int = 0, frame_pairs_per_batch: int = 0
):
    """The positive-pair sampler of a training set for the scene or the object encoder."""
    if frame_pairs_per_batch > 0:
        across = kind == "object"
        return lambda rng, batch: _batch(
            data, *data.sample_frame_pairs(rng, batch, frame_pairs_per_batch, across)
        )
    if kind == "scene":
        return lambda rng, batch: _batch(data, *data.sample_scene_pairs(rng, batch, rooms_per_batch))
    return lambda rng, batch: _batch(data, *data.sample_object_pairs(rng, batch))


def load_train_config(path: Path, overrides: dict[str, Any]) -> TrainConfig:
    try:
        values = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except FileNotFoundError:
        raise FileNotFoundError(f"training config not found: {path}") from None
    if not isinstance(values, dict):
        raise ValueError(f"{path}: expected a mapping of training options")
    values.update({k: v for k, v in overrides.items() if v is not None})
    return TrainConfig.from_dict(values)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="train_encoder", description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, required=True, help="training options (YAML), see config/")
    parser.add_argument("--data", type=Path, required=True, help="training set from build_dataset")
    parser.add_argument("--out", type=Path, required=True, help="run directory (state.pt, encoder.pt)")
    parser.add_argument("--steps", type=int, default=None, help="override the number of steps")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        config = load_train_config(args.config, {"steps": args.steps})
        data = TrainingSet.load(args.data)
    except (FileNotFoundError, ValueError) as exc:
        print(f"[train_encoder] error: {exc}", file=sys.stderr)
        return 1
    sampler = make_sampler(data, config.kind, config.rooms_per_batch, config.frame_pairs_per_batch)
    state = args.out / "state.pt"
    if state.is_file():
        trainer = MocoTrainer.resume(state, sampler, steps=config.steps)
        print(f"[train_encoder] resuming {state} at step {trainer.step}/{trainer.config.steps}", flush=True)
    else:
        trainer = MocoTrainer(config, sampler)
    print(
        f"[train_encoder] {config.kind} encoder '{config.encoder}' on {args.data} "
        f"({data.num_frames} frames), device {trainer.device}, bf16 {config.bf16}, "
        f"{torch.get_num_threads()} threads",
        flush=True,
    )
    t0 = time.perf_counter()
    trainer.train(state)
    elapsed = time.perf_counter() - t0
    extra = {
        "kind": config.kind,
        "train_config": {k: v for k, v in trainer.state()["train_config"].items()},
        "steps": trainer.step,
        "final_loss_mean_100": float(np.mean(trainer.losses[-100:])) if trainer.losses else None,
        "data": str(args.data),
        "data_meta": {k: v for k, v in data.meta.items() if isinstance(v, int | float | str | list)},
        "train_seconds_this_run": elapsed,
        "hardware": f"{platform.machine()} {platform.processor() or ''}".strip()
        + (f", {torch.cuda.get_device_name()}" if trainer.device.type == "cuda" else ", CPU"),
        "torch": torch.__version__,
    }
    out = save_checkpoint(
        args.out / "encoder.pt", trainer.query.float().eval(), trainer.encoder_config, extra
    )
    print(f"[train_encoder] wrote {out} after {trainer.step} steps ({elapsed / 60:.1f} min this run)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
