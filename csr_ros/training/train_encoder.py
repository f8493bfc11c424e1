"""`train_encoder`: MoCo v2 training of the scene or object encoder on a simulator training set.

    train_encoder --config config/training/scene/01_base.yaml --data data/train.npz --out runs/scene/01_base
        [--steps N]

The run keeps its resumable state in ``<out>/state.pt`` (rerunning the same command resumes from it) and at
the end exports the query encoder as an inference checkpoint ``<out>/encoder.pt`` (csr_ros.model.checkpoint,
loadable with weights_only) with the training facts in its ``extra``.

On several processes (CPU: gloo; GPUs: nccl, one per process):

    torchrun --nproc-per-node 2 -m csr_ros.training.train_encoder --config ... --data ... --out ...

`batch_size` is the global batch (a multiple of 2 x the number of processes); every rank draws it alike
and trains on its shard (csr_ros.training.moco), and rank 0 alone logs, writes state.pt and exports. A
shared-trunk encoder's frame-grouped batches (`pairs_per_frame`) are split by frames instead.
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

from csr_ros.datasets.npz import check_split
from csr_ros.datasets.retrieval import RetrievalSet
from csr_ros.datasets.training_set import FramePairIndices, PairIndices, TrainingSet, pair_keys
from csr_ros.model.checkpoint import save_checkpoint
from csr_ros.training.distributed import Ranks, finish_ranks, init_ranks
from csr_ros.training.moco import (
    EDGE,
    NODE,
    FrameBatch,
    MocoTrainer,
    PairBatch,
    TrainConfig,
    check_global_batch,
    choose_device,
    concat_frame_batches,
)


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


def _frame_batch(data: TrainingSet, fp: FramePairIndices) -> FrameBatch:
    return FrameBatch(
        data.decode(fp.query_frames),
        data.decode(fp.key_frames),
        fp.slot,
        fp.slot,
        data.box_xyxy[fp.query_box_i],
        data.box_xyxy[fp.query_box_j],
        data.box_xyxy[fp.key_box_i],
        data.box_xyxy[fp.key_box_j],
        np.where(fp.is_node, NODE, EDGE),
        fp.group,
    )


def make_sampler(  # noqa: ANN201 - a PairSampler
    data: TrainingSet,
    kind: str,
    rooms_per_batch: int = 0,
    frame_pairs_per_batch: int = 0,
    pairs_per_frame: int = 0,
    frame_pairs_per_scene: int = 1,
):
    """The positive-pair sampler of a training set for the scene or the object encoder; with
    pairs_per_frame > 0 frame-grouped (FrameBatch: frame_pairs_per_batch frame pairs, frame_pairs_per_scene
    of them at a time from one room and configuration; its batch argument unused)."""
    if pairs_per_frame > 0:
        across = kind == "object"
        return lambda rng, batch: _frame_batch(
            data,
            data.sample_frame_groups(
                rng, frame_pairs_per_batch, pairs_per_frame, across, frame_pairs_per_scene
            ),
        )
    if frame_pairs_per_batch > 0:
        across = kind == "object"
        return lambda rng, batch: _batch(
            data, *data.sample_frame_pairs(rng, batch, frame_pairs_per_batch, across)
        )
    if kind == "scene":
        return lambda rng, batch: _batch(data, *data.sample_scene_pairs(rng, batch, rooms_per_batch))
    return lambda rng, batch: _batch(data, *data.sample_object_pairs(rng, batch))


def with_hard_negatives(  # noqa: ANN201 - a PairSampler
    base,  # noqa: ANN001 - a PairSampler
    data: TrainingSet,
    triplets: RetrievalSet,
    per_batch: int,
    small_shift_weight: int = 1,
    small_shift_px: float = 40.0,
):
    """`base` with its batch's first `per_batch` samples replaced by triplets (query, positive key, hard
    negative) drawn from `triplets`: uniformly, or with the triplets whose moved box shifts less than
    `small_shift_px` drawn `small_shift_weight` times as often. A triplet's group is the training set's group
    of the same pair and configuration, so a base sample of that pair is never its in-batch negative."""
    if small_shift_weight < 1:
        raise ValueError(f"small_shift_weight must be >= 1, got {small_shift_weight}")
    # What is drawn: each triplet once, the small-shift ones (small_shift_weight - 1) more times.
    draw = np.arange(len(triplets))
    if small_shift_weight > 1:
        small = draw[triplets.moved_box_shift < small_shift_px]
        draw = np.concatenate([draw, np.repeat(small, small_shift_weight - 1)])
    groups = data.scene_group_ids(
        triplets.room, np.zeros(len(triplets), np.int64), triplets.instance_i, triplets.instance_j
    )
    # Pairs the training set has no group for (a box under its cut) get ids no base sample uses.
    groups = np.where(groups >= 0, groups, -1 - np.arange(len(triplets)))
    # Frame-grouped samples are keyed by (room, configuration, instances) instead (`pair_keys`).
    frame_groups = pair_keys(triplets.room, 0, triplets.instance_i, triplets.instance_j)
    kind = np.where(triplets.is_node, NODE, EDGE)

    def sample(rng: np.random.Generator, batch: int) -> PairBatch | FrameBatch:
        # A frame-grouped base ignores its batch argument and returns its frame pairs.
        rest = base(rng, batch - per_batch) if batch > per_batch else None
        t = draw[rng.integers(len(draw), size=per_batch)]
        q_frame, q_boxes = triplets.query_frame[t], triplets.query_boxes[t]
        k_frame, k_boxes = triplets.positive_frame[t], triplets.positive_boxes[t]
        n_frame, n_boxes = triplets.negative_frame[t], triplets.negative_boxes[t]
        head = PairBatch(
            triplets.decode(q_frame),
            q_boxes[:, 0],
            q_boxes[:, 1],
            triplets.decode(k_frame),
            k_boxes[:, 0],
            k_boxes[:, 1],
            kind[t],
            groups[t],
            triplets.decode(n_frame),
            n_boxes[:, 0],
            n_boxes[:, 1],
        )
        if isinstance(rest, FrameBatch):
            head.group = frame_groups[t]
            return concat_frame_batches(FrameBatch.from_pairs(head), rest)
        if rest is None:
            return head
        if rest.query_images.shape[1:] != head.query_images.shape[1:]:
            raise ValueError(
                f"hard-negative frames are {head.query_images.shape[1:3]}, training frames "
                f"{rest.query_images.shape[1:3]}: build both at one image size"
            )
        group_rest = rest.group if rest.group is not None else -1 - len(groups) - np.arange(len(rest.kind))
        joined = {
            name: np.concatenate([getattr(head, name), getattr(rest, name)])
            for name in (
                "query_images",
                "query_boxes_i",
                "query_boxes_j",
                "key_images",
                "key_boxes_i",
                "key_boxes_j",
                "kind",
            )
        }
        return PairBatch(
            **joined,
            group=np.concatenate([head.group, group_rest]),
            negative_images=head.negative_images,
            negative_boxes_i=head.negative_boxes_i,
            negative_boxes_j=head.negative_boxes_j,
        )

    return sample


def _config_values(path: Path, chain: tuple[Path, ...] = ()) -> dict[str, Any]:
    """The options of a YAML config; `base: other.yaml` (relative to this file) is read first, then these
    override it, so a training stage states only what differs from the stage it extends."""
    if path.resolve() in chain:
        raise ValueError(f"{path}: 'base' chain loops back: {' -> '.join(str(p) for p in (*chain, path))}")
    try:
        values = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except FileNotFoundError:
        raise FileNotFoundError(f"training config not found: {path}") from None
    except (IsADirectoryError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise ValueError(f"{path}: not a readable YAML config ({type(exc).__name__})") from None
    if not isinstance(values, dict):
        raise ValueError(f"{path}: expected a mapping of training options")
    base = values.pop("base", None)
    if base is None:
        return values
    if not isinstance(base, str) or not base:
        raise ValueError(f"{path}: 'base' must name another config file, got {base!r}")
    merged = _config_values(path.parent / base, (*chain, path.resolve()))
    merged.update(values)
    return merged


def load_train_config(path: Path, overrides: dict[str, Any]) -> TrainConfig:
    """The TrainConfig of a YAML file (see `_config_values` for its `base` key), with overrides not None."""
    values = _config_values(path)
    values.update({k: v for k, v in overrides.items() if v is not None})
    return TrainConfig.from_dict(values)


def _silent(*args: Any, **kwargs: Any) -> None:
    """print for ranks other than 0."""


def _log_line(line: str) -> None:
    # Flushed, so that progress shows in a log file while the run goes on.
    print(line, flush=True)


def main(argv: list[str] | None = None) -> int:
    """The command line (module docstring); under torchrun one rank of a distributed run."""
    args = _parse(argv)
    try:
        config = load_train_config(args.config, {"steps": args.steps})
    except (FileNotFoundError, ValueError) as exc:
        print(f"[train_encoder] error: {exc}", file=sys.stderr)
        return 1
    try:
        ranks = init_ranks(choose_device(config.device))
    except ValueError as exc:
        print(f"[train_encoder] error: {exc}", file=sys.stderr)
        return 1

    def run() -> int:
        if ranks.distributed and not config.pairs_per_frame:
            try:
                check_global_batch(config.batch_size, ranks)  # before any rank loads the data
            except ValueError as exc:
                print(f"[train_encoder] error: {exc}", file=sys.stderr)
                return 1
        return _run(args, config, ranks)

    return finish_ranks(ranks, run)


def _parse(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="train_encoder", description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, required=True, help="training options (YAML), see config/")
    parser.add_argument("--data", type=Path, required=True, help="training set from build_dataset")
    parser.add_argument("--out", type=Path, required=True, help="run directory (state.pt, encoder.pt)")
    parser.add_argument("--steps", type=int, default=None, help="override the number of steps")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    return parser.parse_args(argv)


def _run(args: argparse.Namespace, config: TrainConfig, ranks: Ranks) -> int:
    # Rank 0 alone prints (the others compute the same numbers).
    say = print if ranks.is_main else _silent
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        data = TrainingSet.load(args.data)
    except (FileNotFoundError, ValueError) as exc:
        say(f"[train_encoder] error: {exc}", file=sys.stderr)
        return 1
    sampler = make_sampler(
        data,
        config.kind,
        config.rooms_per_batch,
        config.frame_pairs_per_batch,
        config.pairs_per_frame,
        config.frame_pairs_per_scene,
    )
    if config.hard_negatives_per_batch:
        try:
            triplets = RetrievalSet.load(config.hard_negatives)
        except (FileNotFoundError, ValueError) as exc:
            say(f"[train_encoder] error: hard negatives: {exc}", file=sys.stderr)
            return 1
        # Hard negatives may come from more training rooms than the MoCo pairs, never from val or test.
        try:
            check_split(
                sorted(set(triplets.room.tolist())), {"train"}, f"hard negatives {config.hard_negatives}"
            )
        except ValueError as exc:
            say(
                f"[train_encoder] error: {exc}; build them with build_retrieval_set --split train",
                file=sys.stderr,
            )
            return 1
        try:
            sampler = with_hard_negatives(
                sampler,
                data,
                triplets,
                config.hard_negatives_per_batch,
                config.small_shift_weight,
                config.small_shift_px,
            )
        except ValueError as exc:
            say(f"[train_encoder] error: hard negatives {config.hard_negatives}: {exc}", file=sys.stderr)
            return 1
        say(
            f"[train_encoder] {config.hard_negatives_per_batch} hard-negative triplets per batch from "
            f"{config.hard_negatives} ({len(triplets)} triplets)",
            flush=True,
        )
    if config.crop_min_scale < 1.0:
        say(
            f"[train_encoder] random crops of side {config.crop_min_scale:.0%}-100 % of each frame, "
            "each holding its pair",
            flush=True,
        )
    state = args.out / "state.pt"
    resume = state.is_file()
    if ranks.distributed:
        torch.distributed.barrier()  # every rank has seen whether state.pt is there before rank 0 writes it
    if resume:
        trainer = MocoTrainer.resume(state, sampler, log=_log_line, steps=config.steps, ranks=ranks)
        say(f"[train_encoder] resuming {state} at step {trainer.step}/{trainer.config.steps}", flush=True)
    else:
        trainer = MocoTrainer(config, sampler, log=_log_line, ranks=ranks)
    say(
        f"[train_encoder] {config.kind} encoder '{config.encoder}' on {args.data} "
        f"({data.num_frames} frames), device {trainer.device}, bf16 {trainer.bf16} ({config.bf16}), "
        f"{torch.get_num_threads()} threads"
        + (f", {ranks.world_size} ranks ({ranks.backend})" if ranks.distributed else ""),
        flush=True,
    )
    encoder_path = args.out / "encoder.pt"
    if resume and trainer.step >= trainer.config.steps and encoder_path.is_file():
        # Nothing left to train: the weights and the record of the run that trained them stay as they are.
        say(f"[train_encoder] {state} is at its last step: {encoder_path} kept (delete it to write it again)")
        return 0
    t0 = time.perf_counter()
    trainer.train(state)
    elapsed = time.perf_counter() - t0
    if not ranks.is_main:
        return 0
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
        "world_size": ranks.world_size,
    }
    out = save_checkpoint(encoder_path, trainer.query.float().eval(), trainer.encoder_config, extra)
    say(f"[train_encoder] wrote {out} after {trainer.step} steps ({elapsed / 60:.1f} min this run)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
