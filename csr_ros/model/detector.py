"""A class-agnostic object detector in plain torch: a compact CenterNet (Zhou et al. 2019, "Objects as
Points") that fits a CPU, with its own NMS.

The network maps a (3, S, S) image to three maps at stride 4: an objectness heatmap (a peak at each object's
box centre), the log of the box size (w, h) in input pixels, and the centre's offset within its cell.
Decoding takes the local maxima of the heatmap (3x3 max pooling), builds boxes, and runs NMS.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 - the usual torch alias
from torch import nn

__all__ = [
    "DetectorConfig",
    "ObjectDetector",
    "decode",
    "nms",
    "box_iou",
    "detection_targets",
    "detection_loss",
]

STRIDE = 4
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class DetectorConfig:
    """Architecture and input size (a checkpoint stores it)."""

    image_size: int = 224
    width: int = 32  # channels of the first stage; later stages double it
    head_channels: int = 64

    def __post_init__(self) -> None:
        if self.image_size % 32 or self.image_size < 64:
            raise ValueError(f"image_size must be a multiple of 32 and >= 64, got {self.image_size}")
        if self.width < 4 or self.head_channels < 4:
            raise ValueError("width and head_channels must be >= 4")

    def to_dict(self) -> dict:
        return asdict(self)


def _conv(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)
    )


class _Block(nn.Module):
    """Two 3x3 convolutions with a residual connection (a projection when the shape changes)."""

    def __init__(self, cin: int, cout: int, stride: int) -> None:
        super().__init__()
        self.a = _conv(cin, cout, stride)
        self.b = nn.Sequential(nn.Conv2d(cout, cout, 3, 1, 1, bias=False), nn.BatchNorm2d(cout))
        self.skip = (
            nn.Identity()
            if cin == cout and stride == 1
            else nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.b(self.a(x)) + self.skip(x))


class ObjectDetector(nn.Module):
    """Backbone at strides 4, 8, 16, 32; a top-down merge back to stride 4; three heads."""

    def __init__(self, config: DetectorConfig = DetectorConfig()) -> None:
        super().__init__()
        self.config = config
        w = config.width
        self.stem = nn.Sequential(_conv(3, w // 2, 2), _conv(w // 2, w, 2))  # stride 4
        self.s8 = _Block(w, 2 * w, 2)
        self.s16 = _Block(2 * w, 4 * w, 2)
        self.s32 = _Block(4 * w, 8 * w, 2)
        self.s4 = _Block(w, w, 1)
        c = config.head_channels
        self.lateral = nn.ModuleList(nn.Conv2d(ch, c, 1) for ch in (w, 2 * w, 4 * w, 8 * w))
        self.merge = _conv(c, c)
        self.heatmap = nn.Sequential(_conv(c, c), nn.Conv2d(c, 1, 1))
        self.size = nn.Sequential(_conv(c, c), nn.Conv2d(c, 2, 1))
        self.offset = nn.Sequential(_conv(c, c), nn.Conv2d(c, 2, 1))
        # Focal-loss prior: start with low objectness everywhere (CenterNet's -2.19 = logit(0.1)).
        nn.init.constant_(self.heatmap[-1].bias, -2.19)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(B, 3, S, S) normalised images -> heatmap logits (B, 1, S/4, S/4), log-size, offset (B, 2, ..)."""
        f4 = self.s4(self.stem(x))
        f8 = self.s8(f4)
        f16 = self.s16(f8)
        f32 = self.s32(f16)
        top = self.lateral[3](f32)
        for feature, lateral in ((f16, self.lateral[2]), (f8, self.lateral[1]), (f4, self.lateral[0])):
            top = lateral(feature) + F.interpolate(top, size=feature.shape[-2:], mode="nearest")
        top = self.merge(top)
        return self.heatmap(top), self.size(top), self.offset(top)


def normalize_images(rgb: np.ndarray, size: int) -> torch.Tensor:
    """(B, H, W, 3) uint8 -> (B, 3, size, size) float, ImageNet-normalised (resized when H, W != size)."""
    x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(0, 3, 1, 2).float().div_(255.0)
    if x.shape[-1] != size or x.shape[-2] != size:
        x = F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False, antialias=True)
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    return (x - mean) / std


# ------------------------------------------------------------------------------------------------ targets
def _gaussian_radius(w: float, h: float, min_overlap: float = 0.7) -> float:
    """CenterNet's radius: the largest centre shift that keeps IoU >= min_overlap with the true box."""
    a1, b1, c1 = 1, h + w, w * h * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 - np.sqrt(b1**2 - 4 * a1 * c1)) / 2
    a2, b2, c2 = 4, 2 * (h + w), (1 - min_overlap) * w * h
    r2 = (b2 - np.sqrt(b2**2 - 4 * a2 * c2)) / 8
    a3, b3, c3 = 4 * min_overlap, -2 * min_overlap * (h + w), (min_overlap - 1) * w * h
    r3 = (b3 + np.sqrt(b3**2 - 4 * a3 * c3)) / 8
    return max(0.0, min(r1, r2, r3))


def detection_targets(boxes: np.ndarray, size: int) -> dict[str, np.ndarray]:
    """Training targets of one image's boxes (pixels of the `size` x `size` input): the Gaussian heatmap, and
    at each centre cell the log-size and the offset, with a mask of the cells that carry a box."""
    g = size // STRIDE
    heat = np.zeros((g, g), np.float32)
    wh = np.zeros((2, g, g), np.float32)
    off = np.zeros((2, g, g), np.float32)
    mask = np.zeros((g, g), np.float32)
    boxes = np.asarray(boxes, np.float32).reshape(-1, 4)
    # Large boxes first, so a small box centred in the same cell keeps its own size target.
    order = np.argsort(-(boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1]))
    ys, xs = np.mgrid[0:g, 0:g]
    for k in order:
        x0, y0, x1, y1 = boxes[k] / STRIDE
        w, h = x1 - x0, y1 - y0
        if w <= 0 or h <= 0:
            continue
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
        ix, iy = min(g - 1, int(cx)), min(g - 1, int(cy))
        sigma = max(1.0, 2 * _gaussian_radius(w, h) + 1) / 6
        heat = np.maximum(
            heat, np.exp(-((xs - ix) ** 2 + (ys - iy) ** 2) / (2 * sigma**2)).astype(np.float32)
        )
        wh[:, iy, ix] = np.log([w * STRIDE, h * STRIDE])
        off[:, iy, ix] = (cx - ix, cy - iy)
        mask[iy, ix] = 1.0
    return {"heatmap": heat, "size": wh, "offset": off, "mask": mask}


def detection_loss(
    outputs: tuple[torch.Tensor, torch.Tensor, torch.Tensor], targets: dict[str, torch.Tensor]
) -> tuple[torch.Tensor, dict[str, float]]:
    """CenterNet loss: the penalty-reduced focal loss on the heatmap, plus L1 on the log-size and the offset
    at the centre cells, each normalised by the number of objects."""
    logits, size, offset = (o.float() for o in outputs)
    heat = targets["heatmap"].unsqueeze(1)
    mask = targets["mask"].unsqueeze(1)
    p = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    pos = heat.eq(1).float()
    pos_loss = -(torch.log(p) * (1 - p) ** 2 * pos).sum()
    neg_loss = -(torch.log(1 - p) * p**2 * (1 - heat) ** 4 * (1 - pos)).sum()
    n = pos.sum().clamp(min=1.0)
    focal = (pos_loss + neg_loss) / n
    m = mask.sum().clamp(min=1.0)
    size_loss = (F.l1_loss(size, targets["size"], reduction="none") * mask).sum() / m
    offset_loss = (F.l1_loss(offset, targets["offset"], reduction="none") * mask).sum() / m
    total = focal + size_loss + offset_loss
    named = (("focal", focal), ("size", size_loss), ("offset", offset_loss))
    parts = {k: float(v.detach()) for k, v in named}
    return total, parts


# ------------------------------------------------------------------------------------------------ decoding
def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(n, m) IoU of two sets of [x0, y0, x1, y1] boxes."""
    a = np.asarray(a, np.float64).reshape(-1, 4)
    b = np.asarray(b, np.float64).reshape(-1, 4)
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0, None), axis=2)
    area_a = np.prod(np.clip(a[:, 2:] - a[:, :2], 0, None), axis=1)
    area_b = np.prod(np.clip(b[:, 2:] - b[:, :2], 0, None), axis=1)
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1), 0.0)


def greedy_assignment(
    boxes: np.ndarray, truth: np.ndarray, truth_ids: np.ndarray, iou: float = 0.5
) -> np.ndarray:
    """Per box (in the given order): the id of the true box it first covers with IoU >= iou, else -1."""
    out = np.full(len(boxes), -1, np.int64)
    if len(boxes) == 0 or len(truth) == 0:
        return out
    overlaps = box_iou(boxes, truth)
    taken = np.zeros(len(truth), bool)
    for k in range(len(boxes)):
        candidates = np.where(~taken & (overlaps[k] >= iou))[0]
        if candidates.size:
            best = candidates[np.argmax(overlaps[k, candidates])]
            taken[best] = True
            out[k] = int(truth_ids[best])
    return out


def nms(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float = 0.5) -> np.ndarray:
    """Greedy non-maximum suppression: indices kept, best score first (ties: lower index first)."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    scores = np.asarray(scores, np.float64).reshape(-1)
    if boxes.shape[0] != scores.shape[0]:
        raise ValueError(f"{boxes.shape[0]} boxes but {scores.shape[0]} scores")
    order = np.argsort(-scores, kind="stable")
    keep: list[int] = []
    iou = box_iou(boxes, boxes)
    suppressed = np.zeros(len(order), bool)
    for idx in order:
        if suppressed[idx]:
            continue
        keep.append(int(idx))
        suppressed |= iou[idx] > iou_threshold
    return np.asarray(keep, np.int64)


def decode(
    outputs: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
    image_size: int,
    scale: tuple[float, float] = (1.0, 1.0),
    max_candidates: int = 100,
    score_threshold: float = 0.05,
    iou_threshold: float = 0.5,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per image: (boxes (n, 4) float32 in original pixels, scores (n,) float32), best first.

    Peaks are the 3x3 local maxima of the heatmap; `scale` = (sx, sy) maps input pixels to the original
    image. Boxes are clipped to the image, and NMS removes duplicates of one object.
    """
    logits, size, offset = (o.float() for o in outputs)
    heat = torch.sigmoid(logits)
    peaks = heat * (F.max_pool2d(heat, 3, 1, 1) == heat).float()
    b, _, g, _ = heat.shape
    flat = peaks.view(b, -1)
    k = min(max_candidates, flat.shape[1])
    scores, index = flat.topk(k, dim=1)
    results = []
    sx, sy = scale
    for i in range(b):
        sel = scores[i] >= score_threshold
        idx = index[i][sel]
        sc = scores[i][sel].numpy()
        ys, xs = (idx // g).float(), (idx % g).float()
        w = torch.exp(size[i, 0].view(-1)[idx].clamp(max=8.0))
        h = torch.exp(size[i, 1].view(-1)[idx].clamp(max=8.0))
        cx = (xs + offset[i, 0].view(-1)[idx]) * STRIDE
        cy = (ys + offset[i, 1].view(-1)[idx]) * STRIDE
        boxes = torch.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], dim=1).numpy()
        boxes = np.clip(boxes, 0, image_size) * np.array([sx, sy, sx, sy], np.float32)
        good = (boxes[:, 2] - boxes[:, 0] >= 1) & (boxes[:, 3] - boxes[:, 1] >= 1)
        boxes, sc = boxes[good], sc[good]
        keep = nms(boxes, sc, iou_threshold)
        results.append((boxes[keep].astype(np.float32), sc[keep].astype(np.float32)))
    return results
