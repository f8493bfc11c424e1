"""A box's colour signature: a classical appearance cue that the object features carry beside the learned
embedding (issue 18).

The shipped object encoder ranks a look-alike that took an object's place above the object itself (cosine
0.92-0.98 against 0.81-0.94 on val rooms, docs/results.md), so in-place matching across the phases takes one
for the other. An HSV histogram of the box's centre tells them apart where the learned features do not.

`colour_signatures(image, boxes)`: per box, the joint histogram of hue (12 bins), saturation (4) and value (4)
over the central region of the box (a `shrink` of each side left out: less of the surface behind), as the
square roots of its frequencies, so rows are unit vectors whose dot product is the Bhattacharyya
coefficient of two histograms (1: the same colours, 0: none in common).

`fuse_colour(features, signatures, weight)`: the rows [sqrt(1 - w) f, sqrt(w) s], unit-norm when f and s
are, so a cosine between fused rows is (1 - w) cos(f) + w cos(s). weight 0 returns the features unchanged
(the paper's object features).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

__all__ = [
    "COLOUR_BINS",
    "DEFAULT_COLOUR_WEIGHT",
    "DEFAULT_NODE_COLOUR_WEIGHT",
    "SIGNATURE_DIM",
    "colour_signatures",
    "fuse_colour",
]

COLOUR_BINS = (12, 4, 4)  # hue, saturation, value
SIGNATURE_DIM = COLOUR_BINS[0] * COLOUR_BINS[1] * COLOUR_BINS[2]
# Calibrated on val rooms 101000-101005 (docs/results.md, "The colour signature"); 0: the paper's features.
DEFAULT_COLOUR_WEIGHT = 0.5
# The same in the node features: off, the paper's (docs/encoders.md: it helps appearance-only tracking, not
# the 3D path).
DEFAULT_NODE_COLOUR_WEIGHT = 0.0


def _central_region(box: np.ndarray, hw: tuple[int, int], shrink: float) -> tuple[int, int, int, int]:
    """Integer pixel rows and columns [r0, r1) x [c0, c1) of the box's centre, at least one pixel."""
    x0, y0, x1, y1 = (float(v) for v in box)
    dx, dy = (x1 - x0) * shrink, (y1 - y0) * shrink
    c0, c1 = max(0, math.floor(x0 + dx)), min(hw[1], math.ceil(x1 - dx))
    r0, r1 = max(0, math.floor(y0 + dy)), min(hw[0], math.ceil(y1 - dy))
    if c1 <= c0:
        c0 = min(max(0, math.floor(x0)), hw[1] - 1)
        c1 = c0 + 1
    if r1 <= r0:
        r0 = min(max(0, math.floor(y0)), hw[0] - 1)
        r1 = r0 + 1
    return r0, r1, c0, c1


def colour_signatures(image: np.ndarray, boxes: np.ndarray, shrink: float = 0.2) -> np.ndarray:
    """(n, SIGNATURE_DIM) float32 unit rows for an (H, W, 3) uint8 RGB image and (n, 4) pixel boxes
    [x_min, y_min, x_max, y_max) inside it (module docstring). ValueError for a wrong image, box or shrink."""
    ok = isinstance(image, np.ndarray) and image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3
    if not ok:
        raise ValueError("colour_signatures needs an (H, W, 3) uint8 RGB image")
    if image.shape[0] < 1 or image.shape[1] < 1:
        raise ValueError(f"colour_signatures: empty image {image.shape}")
    if not 0.0 <= shrink < 0.5:
        raise ValueError(f"shrink must be in [0, 0.5), got {shrink!r}")
    b = np.asarray(boxes, np.float64).reshape(-1, 4) if np.size(boxes) else np.zeros((0, 4))
    if not np.isfinite(b).all():
        raise ValueError("colour_signatures: a box is NaN or infinite")
    hw = (int(image.shape[0]), int(image.shape[1]))
    hb, sb, vb = COLOUR_BINS
    hsv = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2HSV)  # H in [0, 180), S and V in [0, 256)
    h, s, v = (hsv[..., c].astype(np.int64) for c in range(3))
    code = (np.minimum(h * hb // 180, hb - 1) * sb + s * sb // 256) * vb + v * vb // 256
    out = np.zeros((len(b), SIGNATURE_DIM), np.float32)
    for k, box in enumerate(b):
        r0, r1, c0, c1 = _central_region(box, hw, shrink)
        counts = np.bincount(code[r0:r1, c0:c1].ravel(), minlength=SIGNATURE_DIM).astype(np.float64)
        root = np.sqrt(counts / counts.sum())
        out[k] = root / np.linalg.norm(root)
    return out


def fuse_colour(features: np.ndarray, signatures: np.ndarray, weight: float) -> np.ndarray:
    """(n, D + SIGNATURE_DIM) float32 rows [sqrt(1 - w) f, sqrt(w) s] (module docstring); `features`
    unchanged for weight 0. ValueError for a weight outside [0, 1) or mismatched rows."""
    if isinstance(weight, bool) or not isinstance(weight, int | float) or not 0.0 <= weight < 1.0:
        raise ValueError(f"colour weight must be in [0, 1), got {weight!r}")
    if weight == 0:
        return features
    if features.shape[0] != signatures.shape[0]:
        raise ValueError(f"{features.shape[0]} feature rows but {signatures.shape[0]} colour signatures")
    fused = np.concatenate([math.sqrt(1.0 - weight) * features, math.sqrt(weight) * signatures], axis=1)
    return fused.astype(np.float32, copy=False)
