"""Ground-truth boxes from an instance mask."""

from __future__ import annotations

import numpy as np

DEFAULT_MIN_FRACTION = 0.004  # the paper's inference cut: boxes under 0.4% of the image are dropped


def boxes_from_mask(
    mask: np.ndarray, min_fraction: float = DEFAULT_MIN_FRACTION
) -> tuple[np.ndarray, np.ndarray]:
    """Tight boxes of every instance id >= 0 in `mask` (H, W), sorted by id.

    Returns boxes (n, 4) float32 [x_min, y_min, x_max, y_max] with exclusive max edges, and ids (n,) int64.
    The size cut is on BOX area (as the paper drops small boxes), not on pixel count: a box is kept when
    (x_max - x_min) * (y_max - y_min) >= min_fraction * H * W, so a box exactly at the threshold is kept.
    """
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"mask must be 2-D (H, W), got shape {mask.shape}")
    if not np.issubdtype(mask.dtype, np.integer):
        raise ValueError(f"mask must hold integer instance ids, got dtype {mask.dtype}")
    if not 0.0 <= float(min_fraction) <= 1.0:
        raise ValueError(f"min_fraction must be in [0, 1], got {min_fraction!r}")
    h, w = mask.shape
    rows, cols = np.nonzero(mask >= 0)
    if rows.size == 0:
        return np.zeros((0, 4), np.float32), np.zeros(0, np.int64)
    ids, inv = np.unique(mask[rows, cols], return_inverse=True)
    # Presence tables (instance x row, instance x column): the first and last True give the extent.
    row_hit = np.zeros((ids.size, h), bool)
    col_hit = np.zeros((ids.size, w), bool)
    row_hit[inv, rows] = True
    col_hit[inv, cols] = True
    y0 = row_hit.argmax(axis=1)
    y1 = h - row_hit[:, ::-1].argmax(axis=1)
    x0 = col_hit.argmax(axis=1)
    x1 = w - col_hit[:, ::-1].argmax(axis=1)
    area = (x1 - x0) * (y1 - y0)
    # Integer area against the float threshold, with a tiny slack so that fractions such as 0.004 * 10000
    # (which rounds to 40.000000000000004 in floating point) keep a box of exactly 40 pixels.
    keep = area >= float(min_fraction) * h * w - 1e-9
    boxes = np.stack([x0, y0, x1, y1], axis=1)[keep].astype(np.float32)
    return boxes, ids[keep].astype(np.int64)
