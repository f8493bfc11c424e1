"""Detector checkpoints and inference: `LearnedDetector(path).detect(rgb)` -> boxes and objectness scores;
`box_source`, the one place where a detector backend's name becomes the function that finds boxes."""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from csr_ros.atomic_file import atomic_write
from csr_ros.core.detections import BACKENDS
from csr_ros.model.checkpoint import CheckpointError, _json_extra, resolve_checkpoint
from csr_ros.model.detector import DetectorConfig, ObjectDetector, decode, normalize_images

__all__ = ["BoxSource", "LearnedDetector", "box_source", "load_detector", "save_detector"]

FORMAT = "csr_ros.detector"
VERSION = 1


def save_detector(path: str | Path, model: ObjectDetector, extra: dict[str, Any] | None = None) -> Path:
    state = {k: v.detach().cpu().contiguous().clone() for k, v in model.state_dict().items()}
    payload = {"format": FORMAT, "version": VERSION, "config": model.config.to_dict(), "state_dict": state,
               "extra": _json_extra(extra)}  # fmt: skip
    path = Path(path)
    with atomic_write(path) as f:
        torch.save(payload, f)
    return path


def load_detector(path: str | Path, device: str = "cpu") -> tuple[ObjectDetector, dict[str, Any]]:
    """(detector in eval mode, extra). FileNotFoundError when missing, CheckpointError when unusable."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"detector checkpoint not found: {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types depending on the damage
        raise CheckpointError(
            f"{path}: cannot read detector checkpoint (corrupt or not a torch file): {exc}"
        ) from exc
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a csr_ros detector checkpoint")
    if payload.get("version") != VERSION:
        raise CheckpointError(
            f"{path}: detector checkpoint version {payload.get('version')!r} is not supported"
        )
    try:
        model = ObjectDetector(DetectorConfig(**payload["config"]))
        model.load_state_dict(payload["state_dict"])
    except (TypeError, ValueError, KeyError, RuntimeError) as exc:
        raise CheckpointError(f"{path}: detector weights do not match their config: {exc}") from exc
    return model.to(device).eval(), dict(payload.get("extra", {}))


# (RGB frame, its planar depth in metres or None, its 3x3 K or None) -> (boxes, scores)
BoxSource = Callable[[np.ndarray, "np.ndarray | None", "np.ndarray | None"], tuple[np.ndarray, np.ndarray]]
NO_BOXES = (np.zeros((0, 4), np.float32), np.zeros(0, np.float32))


def box_source(backend: str, checkpoint: str | Path = "", score_threshold: float = 0.3) -> BoxSource | None:
    """What finds the boxes of a frame for a detector backend (`csr_ros.core.detections.BACKENDS`):
    "learned", the class-agnostic detector (checkpoint '' = the shipped one; boxes with an objectness of at
    least score_threshold, all of them: the caller filters with `select_detections`); "proposals", the
    classical OpenCV proposals; "depth", the depth segmentation (`model.depth_segmentation`: no boxes for a
    frame without depth or K); "gt", None: the boxes come with the frame (a bag's ground truth).
    ValueError for another name."""
    if backend == "learned":
        path = resolve_checkpoint(checkpoint, "detector")
        learned = LearnedDetector(path, score_threshold=score_threshold, max_detections=0)
        return lambda rgb, depth=None, k=None: learned.detect(rgb)
    if backend == "proposals":
        from csr_ros.model.proposals import propose

        return lambda rgb, depth=None, k=None: propose(rgb)
    if backend == "depth":
        from csr_ros.model.depth_segmentation import depth_proposals

        return lambda rgb, depth=None, k=None: (
            NO_BOXES if depth is None or k is None else depth_proposals(depth, k)
        )
    if backend == "gt":
        return None
    raise ValueError(f"detector backend {backend!r} is not available; choose one of {BACKENDS}")


class LearnedDetector:
    """Boxes of one RGB frame from the class-agnostic detector: best first, NMS applied, clipped to the image.

    score_threshold drops weak peaks; max_detections caps the output (<= 0: no cap). bf16 runs the network
    under bf16 autocast. An all-black or empty-looking image gives few or no boxes, never an error.
    """

    def __init__(
        self,
        checkpoint: str | Path | ObjectDetector,
        score_threshold: float = 0.3,
        max_detections: int = 20,
        iou_threshold: float = 0.5,
        device: str = "cpu",
        bf16: bool = False,
    ) -> None:
        if not 0.0 <= score_threshold <= 1.0:
            raise ValueError(f"score_threshold must be in [0, 1], got {score_threshold}")
        if isinstance(checkpoint, ObjectDetector):
            self.model = checkpoint.to(device).eval()
        else:
            self.model, _ = load_detector(checkpoint, device)
        self.device = torch.device(device)
        self.score_threshold = float(score_threshold)
        self.max_detections = int(max_detections)
        self.iou_threshold = float(iou_threshold)
        self.bf16 = bool(bf16)

    def detect(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if not isinstance(rgb, np.ndarray) or rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError("expected an (H, W, 3) uint8 RGB image")
        if rgb.shape[0] < 8 or rgb.shape[1] < 8:
            raise ValueError(f"image too small to detect in: {rgb.shape[1]}x{rgb.shape[0]}")
        size = self.model.config.image_size
        h, w = rgb.shape[:2]
        x = normalize_images(rgb[None], size).to(self.device)
        autocast = (
            torch.autocast(self.device.type, dtype=torch.bfloat16) if self.bf16 else contextlib.nullcontext()
        )
        with torch.inference_mode(), autocast:
            outputs = self.model(x)
        outputs = tuple(o.float().cpu() for o in outputs)
        boxes, scores = decode(
            outputs, size, scale=(w / size, h / size), score_threshold=self.score_threshold,
            iou_threshold=self.iou_threshold,
        )[0]  # fmt: skip
        if self.max_detections > 0:
            boxes, scores = boxes[: self.max_detections], scores[: self.max_detections]
        return boxes, scores
