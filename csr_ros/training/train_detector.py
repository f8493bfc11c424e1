"""`train_detector`: train the class-agnostic detector on simulator frames of training rooms; its checkpoint.

    train_detector --data data/train.npz --out runs/detector [--steps 3000] [--batch-size 16] [--seed 0]

The frames and ground-truth boxes come from a `build_dataset` training set (training rooms only). Each batch
gets the colour augmentation of the encoders (lighting and texture variety) and random horizontal flips.
bf16 autocast on the CPU, CUDA when present. The run keeps a resumable state in `<out>/state.pt` (rerun the
same command to resume) and exports `<out>/detector.pt`, loadable with weights_only.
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


class DetectorTrainer:
    """AdamW with warm-up and a cosine schedule; `train()` runs to `steps`, resumable through `state.pt`."""

    def __init__(
        self, data: TrainingSet, steps: int, batch_size: int, lr: float, seed: int, device: str
    ) -> None:
        self.data, self.steps, self.batch_size, self.lr = data, steps, batch_size, lr
        self.device = torch.device("cuda" if device == "auto" and torch.cuda.is_available() else
                                   ("cpu" if device == "auto" else device))  # fmt: skip
        torch.manual_seed(seed)
        self.rng = np.random.default_rng(seed)
        self.generator = torch.Generator().manual_seed(seed)
        self.model = ObjectDetector(DetectorConfig()).to(self.device)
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

    def train_step(self) -> float:
        x, targets = self.batch()
        for group in self.optimizer.param_groups:
            group["lr"] = self.learning_rate(self.step)
        self.model.train()
        with torch.autocast(self.device.type, dtype=torch.bfloat16):
            outputs = self.model(x)
        loss, _ = detection_loss(outputs, targets)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        value = float(loss.detach())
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

    def train(self, state_path: Path, log_every: int = 50, checkpoint_every: int = 250) -> None:
        t0 = time.perf_counter()
        start = self.step
        while self.step < self.steps:
            self.train_step()
            if self.step % log_every == 0 or self.step == self.steps:
                rate = (self.step - start) / (time.perf_counter() - t0)
                eta = (self.steps - self.step) / max(rate, 1e-9) / 60
                print(f"[train detector] step {self.step}/{self.steps} loss {self.losses[-1]:.3f} "
                      f"(mean {np.mean(self.losses[-log_every:]):.3f}) "
                      f"lr {self.learning_rate(self.step - 1):.5f} "
                      f"{rate * self.batch_size:.0f} images/s eta {eta:.1f} min", flush=True)  # fmt: skip
            if self.step % checkpoint_every == 0 or self.step == self.steps:
                self.save(state_path)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="train_detector", description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True, help="training set from build_dataset")
    parser.add_argument("--out", type=Path, required=True, help="run directory (state.pt, detector.pt)")
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--lr", type=float, default=2e-3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="auto", help="auto (CUDA when present), cpu, cuda")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        data = TrainingSet.load(args.data)
    except (FileNotFoundError, DatasetError) as exc:
        print(f"[train_detector] error: {exc}", file=sys.stderr)
        return 1
    args.out.mkdir(parents=True, exist_ok=True)
    trainer = DetectorTrainer(data, args.steps, args.batch_size, args.lr, args.seed, args.device)
    state = args.out / "state.pt"
    if state.is_file():
        trainer.load(state)
        print(f"[train_detector] resuming {state} at step {trainer.step}/{args.steps}", flush=True)
    print(f"[train_detector] {data.num_frames} frames of rooms {data.room_seeds[0]}..{data.room_seeds[-1]}, "
          f"device {trainer.device}, {torch.get_num_threads()} threads", flush=True)  # fmt: skip
    t0 = time.perf_counter()
    trainer.train(state)
    extra = {"steps": trainer.step, "batch_size": args.batch_size, "lr": args.lr, "seed": args.seed,
             "data": str(args.data), "train_seconds_this_run": time.perf_counter() - t0,
             "final_loss_mean_100": float(np.mean(trainer.losses[-100:])),
             "hardware": f"{platform.machine()}, {trainer.device}",
             "torch": str(torch.__version__)}  # fmt: skip
    out = save_detector(args.out / "detector.pt", trainer.model.float().eval(), extra)
    print(f"[train_detector] wrote {out} after {trainer.step} steps")
    return 0


if __name__ == "__main__":
    sys.exit(main())
