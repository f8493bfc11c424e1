"""Classical class-agnostic box proposals with OpenCV only (the baseline for the learned detector).

Colour quantisation at several cluster counts (k-means in Lab), connected components of each colour, and the
contours of a Canny edge map give candidate boxes; duplicates are merged by NMS. A box's score favours
compact, well-filled regions of moderate size, so the ranking puts object-like regions first.
"""

from __future__ import annotations

import cv2
import numpy as np

from csr_ros.model.detector import nms

__all__ = ["propose"]


def _component_boxes(labels: np.ndarray, min_area: int) -> list[tuple[np.ndarray, float]]:
    out = []
    for value in np.unique(labels):
        mask = (labels == value).astype(np.uint8)
        n, _, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        for k in range(1, n):
            x, y, w, h, area = stats[k]
            if area >= min_area:
                out.append((np.array([x, y, x + w, y + h], np.float32), float(area) / float(w * h)))
    return out


def propose(
    rgb: np.ndarray,
    max_boxes: int = 300,
    min_area: int = 50,
    clusters: tuple[int, ...] = (4, 8, 12),
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Boxes (n, 4) float32 [x0, y0, x1, y1) and scores (n,) of one RGB uint8 image, best first."""
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"expected an (H, W, 3) uint8 RGB image, got {rgb.shape} {rgb.dtype}")
    h, w = rgb.shape[:2]
    smooth = cv2.bilateralFilter(rgb, 5, 40, 5)
    lab = cv2.cvtColor(smooth, cv2.COLOR_RGB2LAB).reshape(-1, 3).astype(np.float32)
    candidates: list[tuple[np.ndarray, float]] = []
    cv2.setRNGSeed(seed)
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 10, 1.0)
    for k in clusters:
        _, labels, _ = cv2.kmeans(lab, k, None, criteria, 1, cv2.KMEANS_PP_CENTERS)
        candidates += _component_boxes(labels.reshape(h, w), min_area)
    gray = cv2.cvtColor(smooth, cv2.COLOR_RGB2GRAY)
    edges = cv2.dilate(cv2.Canny(gray, 40, 120), np.ones((3, 3), np.uint8))
    contours, _ = cv2.findContours(edges, cv2.RETR_LIST, cv2.CHAIN_APPROX_SIMPLE)
    for c in contours:
        x, y, bw, bh = cv2.boundingRect(c)
        if bw * bh >= min_area:
            candidates.append((np.array([x, y, x + bw, y + bh], np.float32), 0.5))
    if not candidates:
        return np.zeros((0, 4), np.float32), np.zeros(0, np.float32)
    boxes = np.stack([b for b, _ in candidates])
    fill = np.array([f for _, f in candidates], np.float32)
    frac = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1]) / float(h * w)
    # Object-like: well filled, neither tiny nor most of the image (walls and floor).
    size_prior = np.exp(-((np.log(np.clip(frac, 1e-6, 1.0)) - np.log(0.03)) ** 2) / (2 * 1.5**2))
    scores = (fill * size_prior).astype(np.float32)
    keep = nms(boxes, scores, 0.7)[:max_boxes]
    return boxes[keep], scores[keep]
