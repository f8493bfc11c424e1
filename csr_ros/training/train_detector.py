"""`train_detector`: train the class-agnostic detector on simulator frames of training rooms; its checkpoint.

    train_detector --data data/train.npz --out runs/detector [--steps 3000] [--batch-size 16] [--seed 0]

The frames and ground-truth boxes come from a `build_dataset` training set (training rooms only). Each batch
gets the colour augmentation of the encoders (lighting and texture variety) and random horizontal flips.
bf16 autocast on the CPU, CUDA when present. The run keeps a resumable state in `<out>/state.pt` (rerun the
same command to resume) and exports `<out>/detector.pt`, loadable with weights_only.

On several processes (CPU: gloo; GPUs: nccl, one per process):

    torchrun --nproc-per-node 2 -m csr_ros.training.train_detector --data ... --out ... [--batch-size 16]

`--batch-size` is the global batch (a multiple of the number of processes). Every rank draws the same global
batch (frames, augmentation, flips) from the one seed, runs the detector's forward and backward on its
contiguous shard with batch norm over the global batch (GlobalBatchNorm), and the gradients are summed over
the ranks, so a step is the one-process step on that batch up to float summation order. Rank 0 alone logs,
writes state.pt and exports detector.pt; every rank resumes from the same state.pt.
"""

from __future__ import annotations

import argparse
import math
import platform
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from csr_ros.atomic_file import atomic_write
from csr_ros.datasets.npz import DatasetError
from csr_ros.datasets.training_set import TrainingSet
from csr_ros.model.detect import save_detector
from csr_ros.model.detector import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    DetectorConfig,
    ObjectDetector,
    detection_loss,
    detection_targets,
)
from csr_ros.training.augment import ColorAugment
from csr_ros.training.distributed import Ranks, finish_ranks, globalise_batch_norm, init_ranks, shard


def choose_device(name: str) -> torch.device:
    """auto: CUDA when present, else the CPU."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def _objects(targets: dict[str, torch.Tensor]) -> torch.Tensor:
    """detection_loss's focal-loss normaliser of a batch: its box centres (at least 1)."""
    return targets["heatmap"].eq(1).sum().clamp(min=1).float()


def _cells(targets: dict[str, torch.Tensor]) -> torch.Tensor:
    """detection_loss's size and offset normaliser of a batch: its centre cells (at least 1)."""
    return targets["mask"].sum().clamp(min=1).float()


class DetectorTrainer:
    """AdamW with warm-up and a cosine schedule; `train()` runs to `steps`, resumable through `state.pt`.

    `config`: the architecture (DetectorConfig() by default). `ranks` (csr_ros.training.distributed): under
    torchrun this process's place; `batch_size` is then the global batch (module docstring). `bf16`: autocast
    to bfloat16 (the default; off gives float32 throughout)."""

    def __init__(
        self,
        data: TrainingSet,
        steps: int,
        batch_size: int,
        lr: float,
        seed: int,
        device: str,
        config: DetectorConfig | None = None,
        ranks: Ranks | None = None,
        bf16: bool = True,
    ) -> None:
        self.data, self.steps, self.batch_size, self.lr = data, steps, batch_size, lr
        self.ranks = ranks if ranks is not None else Ranks()
        self.bf16 = bf16
        self.device = choose_device(device)
        if self.ranks.distributed:
            shard(batch_size, self.ranks)  # ValueError unless the global batch splits evenly
            if self.device.type == "cuda":  # one GPU per rank (nccl)
                self.device = torch.device("cuda", self.ranks.local_rank)
                torch.cuda.set_device(self.device)
        torch.manual_seed(seed)  # the same initial weights on every rank
        self.rng = np.random.default_rng(seed)
        self.generator = torch.Generator().manual_seed(seed)
        # Batch norm over the global batch (nothing changes with one process).
        model = globalise_batch_norm(ObjectDetector(config or DetectorConfig()), self.ranks)
        self.model = model.to(self.device)
        if self.device.type == "cpu":
            self.model = self.model.to(memory_format=torch.channels_last)
        self.optimizer = torch.optim.AdamW(self.model.parameters(), lr=lr, weight_decay=1e-4)
        self.augment = ColorAugment(0.4, 0.4, 0.4, 0.1, 0.1)
        self.step = 0
        self.losses: list[float] = []
        self.seed = seed
        usable = np.flatnonzero(np.diff(data.frame_box_start) > 0)
        self.frames = usable if usable.size else np.arange(data.num_frames)

    def batch(self) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        size = self.model.config.image_size
        idx = self.rng.choice(self.frames, self.batch_size)
        rgb = torch.from_numpy(self.data.decode(idx)).permute(0, 3, 1, 2).float().div_(255.0)
        h, w = rgb.shape[-2:]
        if (h, w) != (size, size):
            rgb = torch.nn.functional.interpolate(rgb, size=(size, size), mode="bilinear", antialias=True)
        rgb = self.augment(rgb, self.generator)
        flips = self.rng.random(self.batch_size) < 0.5
        targets: dict[str, list[np.ndarray]] = {"heatmap": [], "size": [], "offset": [], "mask": []}
        for b, frame in enumerate(idx):
            boxes, _ = self.data.boxes_of(int(frame))
            boxes = boxes * np.array([size / w, size / h, size / w, size / h], np.float32)
            if flips[b]:
                rgb[b] = rgb[b].flip(-1)
                boxes = np.stack([size - boxes[:, 2], boxes[:, 1], size - boxes[:, 0], boxes[:, 3]], axis=1)
            for k, v in detection_targets(boxes, size).items():
                targets[k].append(v)
        mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
        std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
        x = ((rgb - mean) / std).to(self.device)
        if self.device.type == "cpu":
            x = x.contiguous(memory_format=torch.channels_last)
        return x, {k: torch.from_numpy(np.stack(v)).to(self.device) for k, v in targets.items()}

    def learning_rate(self, step: int) -> float:
        warmup = min(100, self.steps // 10)
        if step < warmup:
            return self.lr * (step + 1) / warmup
        return self.lr * 0.5 * (1 + math.cos(math.pi * (step - warmup) / max(1, self.steps - warmup)))

    def _autocast(self) -> Any:
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.bf16)

    def _shard_loss(self, x: torch.Tensor, targets: dict[str, torch.Tensor]) -> torch.Tensor:
        """This rank's share of the global batch's detection loss: the sum of the shares over the ranks is
        detection_loss of the whole batch. The loss is normalised by the batch's objects, not averaged over
        images, so each part of the shard's loss is rescaled from the shard's normaliser to the global
        batch's (every rank holds the whole batch's targets)."""
        rows = shard(len(x), self.ranks)
        mine = {k: v[rows] for k, v in targets.items()}
        with self._autocast():
            outputs = self.model(x[rows])
        total, _ = detection_loss(outputs, mine)
        # The focal part alone: without centre cells the size and offset terms are exactly 0.
        focal, _ = detection_loss(outputs, {**mine, "mask": torch.zeros_like(mine["mask"])})
        boxes = total - focal
        return focal * (_objects(mine) / _objects(targets)) + boxes * (_cells(mine) / _cells(targets))

    def _sum_gradients(self) -> None:
        """Each rank holds the gradient of its share of the global loss: their sum is the gradient of the
        whole batch's loss (one all-reduce of all gradients; GlobalBatchNorm's backward already carries the
        cross-rank terms)."""
        params = [p for p in self.model.parameters() if p.requires_grad]
        grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
        flat = torch.cat([g.reshape(-1) for g in grads])
        torch.distributed.all_reduce(flat)
        start = 0
        for p, g in zip(params, grads, strict=True):
            p.grad = flat[start : start + g.numel()].view_as(g).clone()
            start += g.numel()

    def train_step(self) -> float:
        x, targets = self.batch()
        for group in self.optimizer.param_groups:
            group["lr"] = self.learning_rate(self.step)
        self.model.train()
        if self.ranks.distributed:
            loss = self._shard_loss(x, targets)
        else:
            with self._autocast():
                outputs = self.model(x)
            loss, _ = detection_loss(outputs, targets)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        loss = loss.detach()
        if self.ranks.distributed:
            self._sum_gradients()
            torch.distributed.all_reduce(loss)  # the shares add up to the global batch's loss
        self.optimizer.step()
        value = float(loss)
        if not math.isfinite(value):
            raise FloatingPointError(f"loss became {value} at step {self.step}")
        self.losses.append(value)
        self.step += 1
        return value

    def state(self) -> dict[str, Any]:
        return {
            "step": self.step, "model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(),
            "numpy_rng": self.rng.bit_generator.state, "torch_rng": self.generator.get_state(),
            "losses": torch.tensor(self.losses),
        }  # fmt: skip

    def save(self, path: Path) -> None:
        with atomic_write(path) as f:
            torch.save(self.state(), f)

    def load(self, path: Path) -> None:
        s = torch.load(path, map_location=self.device, weights_only=True)
        self.model.load_state_dict(s["model"])
        self.optimizer.load_state_dict(s["optimizer"])
        self.step = int(s["step"])
        self.rng.bit_generator.state = s["numpy_rng"]
        self.generator.set_state(s["torch_rng"])
        self.losses = s["losses"].tolist()

    def train(
        self,
        state_path: Path,
        log_every: int = 50,
        checkpoint_every: int = 250,
        stop_after: int | None = None,
    ) -> None:
        """Train to `steps` (or `stop_after` more steps), logging and saving `state_path` on the way; under
        torchrun rank 0 alone logs and saves, and no rank goes on before a save is whole."""
        t0 = time.perf_counter()
        start = self.step
        end = self.steps if stop_after is None else min(self.steps, self.step + stop_after)
        while self.step < end:
            self.train_step()
            if self.ranks.is_main and (self.step % log_every == 0 or self.step == end):
                rate = (self.step - start) / (time.perf_counter() - t0)
                eta = (self.steps - self.step) / max(rate, 1e-9) / 60
                print(f"[train detector] step {self.step}/{self.steps} loss {self.losses[-1]:.3f} "
                      f"(mean {np.mean(self.losses[-log_every:]):.3f}) "
                      f"lr {self.learning_rate(self.step - 1):.5f} "
                      f"{rate * self.batch_size:.0f} images/s eta {eta:.1f} min", flush=True)  # fmt: skip
            if self.step % checkpoint_every == 0 or self.step == end:
                if self.ranks.is_main:  # every rank holds the same state
                    self.save(state_path)
                if self.ranks.distributed:
                    torch.distributed.barrier()


def _silent(*args: Any, **kwargs: Any) -> None:
    """print for ranks other than 0."""


def main(argv: Sequence[str] | None = None) -> int:
    """The command line (module docstring); under torchrun one rank of a distributed run."""
    args = _parse(argv)
    try:
        config = DetectorConfig(args.image_size, args.width, args.head_channels)
        ranks = init_ranks(choose_device(args.device))
    except ValueError as exc:
        print(f"[train_detector] error: {exc}", file=sys.stderr)
        return 1

    def run() -> int:
        if ranks.distributed:
            try:
                shard(args.batch_size, ranks)  # before any rank loads the data
            except ValueError as exc:
                print(f"[train_detector] error: --batch-size: {exc}", file=sys.stderr)
                return 1
        return _run(args, config, ranks)

    return finish_ranks(ranks, run)


def _parse(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="train_detector", description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True, help="training set from build_dataset")
    parser.add_argument("--out", type=Path, required=True, help="run directory (state.pt, detector.pt)")
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--batch-size", type=int, default=16, help="the global batch under torchrun")
    parser.add_argument("--lr", type=float, default=2e-3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="auto", help="auto (CUDA when present), cpu, cuda")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    default = DetectorConfig()
    parser.add_argument("--image-size", type=int, default=default.image_size, help="network input side")
    parser.add_argument("--width", type=int, default=default.width, help="channels of the first stage")
    parser.add_argument("--head-channels", type=int, default=default.head_channels)
    parser.add_argument("--no-bf16", dest="bf16", action="store_false", help="float32 instead of bf16")
    parser.add_argument(
        "--stop-after", type=int, default=None, help="stop (and save state.pt) after this many steps this run"
    )
    return parser.parse_args(argv)


def _run(args: argparse.Namespace, config: DetectorConfig, ranks: Ranks) -> int:
    # Rank 0 alone prints (the others compute the same numbers).
    say = print if ranks.is_main else _silent
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        data = TrainingSet.load(args.data)
    except (FileNotFoundError, DatasetError) as exc:
        say(f"[train_detector] error: {exc}", file=sys.stderr)
        return 1
    args.out.mkdir(parents=True, exist_ok=True)
    trainer = DetectorTrainer(
        data, args.steps, args.batch_size, args.lr, args.seed, args.device, config, ranks, args.bf16
    )
    state = args.out / "state.pt"
    if state.is_file():
        trainer.load(state)
        say(f"[train_detector] resuming {state} at step {trainer.step}/{args.steps}", flush=True)
    if ranks.distributed:
        torch.distributed.barrier()  # every rank has read state.pt (or seen none) before rank 0 writes it
    say(f"[train_detector] {data.num_frames} frames of rooms {data.room_seeds[0]}..{data.room_seeds[-1]}, "
        f"device {trainer.device}, bf16 {trainer.bf16}, {torch.get_num_threads()} threads"
        + (f", {ranks.world_size} ranks ({ranks.backend})" if ranks.distributed else ""),
        flush=True)  # fmt: skip
    t0 = time.perf_counter()
    trainer.train(state, stop_after=args.stop_after)
    if trainer.step < args.steps:
        say(f"[train_detector] stopped at step {trainer.step}/{args.steps}: rerun to resume from {state}")
        return 0
    if not ranks.is_main:
        return 0
    extra = {"steps": trainer.step, "batch_size": args.batch_size, "lr": args.lr, "seed": args.seed,
             "data": str(args.data), "train_seconds_this_run": time.perf_counter() - t0,
             "final_loss_mean_100": float(np.mean(trainer.losses[-100:])),
             "hardware": f"{platform.machine()}, {trainer.device}",
             "torch": str(torch.__version__), "world_size": ranks.world_size,
             "bf16": trainer.bf16}  # fmt: skip
    out = save_detector(args.out / "detector.pt", trainer.model.float().eval(), extra)
    print(f"[train_detector] wrote {out} after {trainer.step} steps")
    return 0


if __name__ == "__main__":
    sys.exit(main())
