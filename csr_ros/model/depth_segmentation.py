"""Class-agnostic boxes from depth alone (the `depth` detector backend): no training, any depth camera.

Classical organised-point-cloud segmentation:
1. back-project the depth image with K (planar depth, REP 118; 0 = no reading);
2. remove the dominant planes one by one (RANSAC on the points left; floor, walls, table tops), each plane
   kept while it holds at least `min_plane_fraction` of the valid points;
3. cluster what is left in 3D: neighbouring pixels join when their depths differ by less than
   `join_m + join_fraction * depth` (connected components of the organised cloud, cut at depth steps);
4. box each cluster, and each non-dominant plane's own connected pieces (a table top is a receptacle too);
   keep those of `min_area` pixels and a metric size in [`min_size_m`, `max_size_m`];
5. score by how well each box is filled (compact regions first) and drop duplicates by NMS.
numpy and OpenCV only.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from csr_ros.model.detector import nms

__all__ = ["DepthSegmentation", "depth_proposals"]


@dataclass(frozen=True)
class DepthSegmentation:
    """The backend's knobs (defaults chosen on simulator val frames; metres and pixels)."""

    max_planes: int = 8
    min_plane_fraction: float = 0.03
    plane_tolerance_m: float = 0.015
    plane_tolerance_fraction: float = 0.01  # of the depth: noise grows with range
    ransac_iterations: int = 64
    join_m: float = 0.02
    join_fraction: float = 0.03
    min_area: int = 64
    min_size_m: float = 0.03
    max_size_m: float = 2.0
    max_image_fraction: float = 0.5  # a piece larger than this share of the frame is background
    nms_iou: float = 0.7
    max_depth_m: float = (
        100.0  # farther readings are holes: no depth camera reaches them (keeps the math finite)
    )
    seed: int = 0


def _points(depth: np.ndarray, k: np.ndarray) -> np.ndarray:
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float32) + 0.5
    x = (u - k[0, 2]) / k[0, 0] * depth
    y = (v - k[1, 2]) / k[1, 1] * depth
    return np.stack([x, y, depth], axis=-1)


def _best_plane(
    pts: np.ndarray, tolerance: np.ndarray, rng: np.random.Generator, iterations: int
) -> tuple[np.ndarray, np.ndarray] | None:
    """RANSAC: (unit normal n, offset d) with n.p + d = 0 of the plane with most inliers, and the inliers."""
    n = len(pts)
    if n < 3:
        return None
    sample = pts[rng.integers(0, n, size=min(n, 4096))]
    triples = pts[rng.integers(0, n, size=(iterations, 3))]
    normals = np.cross(triples[:, 1] - triples[:, 0], triples[:, 2] - triples[:, 0])
    norm = np.linalg.norm(normals, axis=1)
    ok = norm > 1e-9
    if not ok.any():
        return None
    normals = normals[ok] / norm[ok, None]
    offsets = -np.einsum("ij,ij->i", normals, triples[ok, 0])
    sample_tol = tolerance[rng.integers(0, n, size=len(sample))] if len(tolerance) == n else tolerance
    counts = (np.abs(sample @ normals.T + offsets) < np.median(sample_tol)).sum(0)
    best = int(np.argmax(counts))
    normal, offset = normals[best], offsets[best]
    inliers = np.abs(pts @ normal + offset) < tolerance
    # Refit on the inliers (least squares through their centroid) for a plane the noise does not tilt.
    if inliers.sum() >= 3:
        centre = pts[inliers].mean(0)
        _, _, vt = np.linalg.svd(pts[inliers][:: max(1, inliers.sum() // 2048)] - centre, full_matrices=False)
        normal = vt[-1]
        offset = -float(normal @ centre)
        inliers = np.abs(pts @ normal + offset) < tolerance
    return np.append(normal, offset), inliers


def _boxes_of(mask: np.ndarray, config: DepthSegmentation) -> list[tuple[np.ndarray, float]]:
    """(box x0 y0 x1 y1, fill ratio) of each 8-connected component of a mask."""
    count, _, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    out = []
    for label in range(1, count):
        x, y, w, h, area = stats[label]
        if area >= config.min_area:
            out.append((np.array([x, y, x + w, y + h], np.float32), area / float(w * h)))
    return out


def depth_proposals(
    depth: np.ndarray,
    k: np.ndarray,
    config: DepthSegmentation = DepthSegmentation(),
) -> tuple[np.ndarray, np.ndarray]:
    """(boxes (n, 4) float32 pixels, scores (n,) float32, best first) of the object-like pieces of a depth
    image (metres, planar, 0 = no reading) seen through the pinhole K."""
    depth = np.nan_to_num(np.asarray(depth, np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    depth[depth > config.max_depth_m] = 0.0
    h, w = depth.shape
    valid = depth > 0
    if valid.sum() < config.min_area:
        return np.zeros((0, 4), np.float32), np.zeros(0, np.float32)
    rng = np.random.default_rng(config.seed)
    pts = _points(depth, np.asarray(k, np.float32))
    tolerance = config.plane_tolerance_m + config.plane_tolerance_fraction * depth
    # Depth steps cut the organised cloud into clusters.
    join = config.join_m + config.join_fraction * depth
    edges = np.zeros((h, w), bool)
    edges[:, 1:] |= np.abs(np.diff(depth, axis=1)) > np.minimum(join[:, 1:], join[:, :-1])
    edges[1:] |= np.abs(np.diff(depth, axis=0)) > np.minimum(join[1:], join[:-1])
    remaining = valid & ~edges
    # The clusters after each plane removal (a hierarchy: an object and the receptacle under it, then the
    # object alone once the receptacle's top is gone), and each removed plane's own pieces.
    candidates = _boxes_of(remaining, config)
    for _ in range(config.max_planes):
        idx = np.flatnonzero(remaining)
        if len(idx) < config.min_area:
            break
        flat_pts, flat_tol = pts.reshape(-1, 3)[idx], tolerance.reshape(-1)[idx]
        found = _best_plane(flat_pts, flat_tol, rng, config.ransac_iterations)
        if found is None or found[1].sum() < config.min_plane_fraction * valid.sum():
            break
        mask = np.zeros(h * w, bool)
        mask[idx[found[1]]] = True
        mask = mask.reshape(h, w)
        remaining &= ~mask
        candidates += _boxes_of(mask, config) + _boxes_of(remaining, config)
    boxes, scores = [], []
    for box, fill in candidates:
        x0, y0, x1, y1 = box.astype(int)
        if (x1 - x0) * (y1 - y0) > config.max_image_fraction * h * w:
            continue
        inside = depth[y0:y1, x0:x1]
        z = float(np.median(inside[inside > 0])) if (inside > 0).any() else 0.0
        size = z * max(x1 - x0, y1 - y0) / float(k[0, 0])
        if not config.min_size_m <= size <= config.max_size_m:
            continue
        boxes.append(box)
        scores.append(fill)
    if not boxes:
        return np.zeros((0, 4), np.float32), np.zeros(0, np.float32)
    boxes_a, scores_a = np.stack(boxes), np.asarray(scores, np.float32)
    keep = nms(boxes_a, scores_a, config.nms_iou)
    return boxes_a[keep], scores_a[keep]
