"""Which boxes of a frame the CSR sees: the detector's options (`DetectionConfig`, the detector node's
algorithm parameters) and the box filter (`select_detections`) that the detector node and the in-process
pipeline share. No torch, no ROS: the backends themselves are in `csr_ros.model.detect.box_source`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from csr_ros.core.geometry import LiftConfig
from csr_ros.core.params import param

__all__ = ["BACKENDS", "DetectionConfig", "select_detections"]

BACKENDS = ("learned", "gt", "proposals", "depth")
_LIFT = LiftConfig()  # the depth fields default to the core's lifting


@dataclass(frozen=True)
class DetectionConfig:
    """The detector's options: the backend, the box filter and the 3D grounding (`LiftConfig`).

    backend, score_threshold and max_detections were chosen on val episodes (docs/encoders.md, defaults of
    the detector node); min_area is the paper's 0.4 % of a 224 x 224 image.
    """

    backend: str = param(
        "learned",
        f"where boxes come from: {', '.join(BACKENDS)} (gt: the bag's ground-truth boxes, the paper's GT-box "
        "ablation; depth: segmentation of the depth image, no training)",
    )
    min_area: float = param(200.0, "drop boxes smaller than this (pixels)")
    max_detections: int = param(
        20, "keep at most this many boxes, best score first (0: all); the encoder sees n^2 pairs"
    )
    score_threshold: float = param(0.4, "learned backend: minimum objectness score")
    checkpoint: str = param("", "learned backend: detector checkpoint ('' = the shipped one)")
    use_depth: bool = param(
        True,
        "lift boxes to 3D with depth, the camera pose and the CameraInfo (false: 2D only, the paper's "
        "appearance-only CSR)",
    )
    depth_central_fraction: float = param(
        _LIFT.central_fraction, "the middle part of a box (per side) whose depth gives its position"
    )
    min_depth_m: float = param(_LIFT.min_depth_m, "nearer depth readings are no reading (m)")
    max_depth_m: float = param(_LIFT.max_depth_m, "farther depth readings are no reading (m)")
    view_grid: int = param(
        _LIFT.view_grid, "cells a side of the coarse depth kept per frame for visibility checks (at most 64)"
    )

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ValueError(f"detector backend {self.backend!r} is not available; choose one of {BACKENDS}")
        if not self.min_area >= 0:
            raise ValueError(f"min_area must be >= 0, got {self.min_area}")
        if self.backend == "depth" and not self.use_depth:
            raise ValueError("the depth backend finds boxes in the depth image: it needs use_depth true")
        self.lift_config()  # validates the lifting parameters

    def lift_config(self) -> LiftConfig:
        return LiftConfig(central_fraction=self.depth_central_fraction, min_depth_m=self.min_depth_m,
                          max_depth_m=self.max_depth_m, view_grid=self.view_grid)  # fmt: skip


def select_detections(
    boxes: np.ndarray, scores: np.ndarray, min_area: float, max_detections: int
) -> np.ndarray:
    """Indices of the boxes to keep: area >= min_area pixels, then the max_detections best by score (stable,
    so equal scores keep their order); max_detections <= 0 keeps all. Returned in ascending order."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    if scores.shape[0] != boxes.shape[0]:
        raise ValueError(f"{boxes.shape[0]} boxes but {scores.shape[0]} scores")
    area = np.clip(boxes[:, 2] - boxes[:, 0], 0, None) * np.clip(boxes[:, 3] - boxes[:, 1], 0, None)
    keep = np.flatnonzero(area >= float(min_area))
    if max_detections > 0 and keep.size > max_detections:
        order = np.argsort(-scores[keep], kind="stable")[:max_detections]
        keep = np.sort(keep[order])
    return keep
