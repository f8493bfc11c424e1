"""The `depth` backend's segmentation: planes removed, clusters boxed, on a constructed scene and on bags."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from csr_ros.eval.eval_detector import main as eval_detector_main
from csr_ros.model.depth_segmentation import DepthSegmentation, depth_proposals
from csr_ros.model.detector import box_iou
from test.conftest import REPO_ROOT

K = np.array([[200.0, 0.0, 112.0], [0.0, 200.0, 112.0], [0.0, 0.0, 1.0]])
OBJECTS = np.array([[40, 120, 70, 150], [130, 90, 170, 110]], np.float32)  # x0 y0 x1 y1


def scene() -> np.ndarray:
    """A wall 3 m away, a floor below the horizon (1 m under the camera), two fronto-parallel objects."""
    v = np.arange(224, dtype=np.float32)[:, None] + 0.5
    depth = np.full((224, 224), 3.0, np.float32)
    below = v > K[1, 2] + 1.0
    floor = np.broadcast_to(1.0 * K[1, 1] / np.maximum(v - K[1, 2], 1e-3), depth.shape)
    depth = np.where(below & (floor < 3.0), floor, depth)
    for (x0, y0, x1, y1), z in zip(OBJECTS.astype(int), (1.5, 2.0), strict=True):
        depth[y0:y1, x0:x1] = z
    return depth


def test_objects_in_front_of_a_wall_and_on_a_floor_are_boxed() -> None:
    boxes, scores = depth_proposals(scene(), K)
    assert len(boxes) and np.all(np.diff(scores) <= 0)
    best = box_iou(OBJECTS, boxes[:5]).max(axis=1)
    assert (best > 0.9).all(), best
    # No box is the wall or the floor: planes are background, and nothing over half the frame is kept.
    assert ((boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1]) <= 0.5 * 224 * 224).all()


def test_no_depth_gives_no_boxes_and_bad_values_are_holes() -> None:
    for depth in (np.zeros((224, 224), np.float32), np.full((224, 224), np.nan, np.float32)):
        boxes, scores = depth_proposals(depth, K)
        assert boxes.shape == (0, 4) and scores.shape == (0,)
    noisy = scene()
    noisy[::7, ::5] = np.nan
    noisy[3, :] = np.inf
    boxes, _ = depth_proposals(noisy, K)
    assert (box_iou(OBJECTS, boxes[:5]).max(axis=1) > 0.8).all()


def test_a_size_filter_drops_what_is_too_small_in_metres() -> None:
    boxes, _ = depth_proposals(scene(), K, DepthSegmentation(min_size_m=0.35))  # 30 px at 1.5 m is 0.225 m
    assert box_iou(OBJECTS[:1], boxes).max(initial=0.0) < 0.5
    assert box_iou(OBJECTS[1:], boxes).max(initial=0.0) > 0.9  # 40 px at 2 m is 0.4 m


def test_eval_detector_scores_the_three_backends_on_the_shipped_bags(tmp_path: Path) -> None:
    out = tmp_path / "detector.json"
    assert (
        eval_detector_main(["--episodes", str(REPO_ROOT / "bags"), "--every", "50", "--json", str(out)]) == 0
    )
    results = json.loads(out.read_text())["results"]
    assert len(results) == 3 and any(name.startswith("depth") for name in results)
    for r in results.values():
        assert (
            0.0 <= r["recall@20"] <= 1.0 and r["frames"] == 16
        )  # frames 0, 50, 100, 150 of 2 episodes x 2 phases


@pytest.mark.parametrize("every", [0, -1])
def test_eval_detector_refuses_a_bad_stride(every: int) -> None:
    with pytest.raises(SystemExit) as exit_info:
        eval_detector_main(["--episodes", str(REPO_ROOT / "bags"), "--every", str(every)])
    assert exit_info.value.code == 2


def test_the_depth_backend_finds_boxes_in_recorded_frames_and_none_without_depth() -> None:
    from csr_ros.bag.reader import read_episode
    from csr_ros.core.detections import DetectionConfig
    from csr_ros.pipeline import FrameDetector, phase_intrinsics

    phase = read_episode(REPO_ROOT / "bags" / "room200000" / "walkthrough")
    detector = FrameDetector(DetectionConfig(backend="depth"))
    intrinsics = phase_intrinsics(phase)
    found = [len(detector(step, intrinsics)[0]) for step in phase.steps[:60:6]]
    assert sum(n > 0 for n in found) >= 8 and max(found) <= DetectionConfig().max_detections, found
    assert len(detector(phase.steps[0])[0]) == 0  # no K: the depth backend has nothing to go on


def test_any_depth_image_a_peer_can_send_gives_boxes_inside_the_frame() -> None:
    """Hostile or broken depth (NaN, inf, negative, huge, constant, noise) never raises and never boxes
    outside the image."""
    rng = np.random.default_rng(3)
    cases = [
        rng.uniform(-5, 50, (120, 160)).astype(np.float32),
        np.full((120, 160), 1e30, np.float32),
        np.where(rng.random((120, 160)) < 0.5, np.nan, 1.0).astype(np.float32),
        np.full((120, 160), -1.0, np.float32),
        rng.choice([0.0, np.inf, 2.0], size=(120, 160)).astype(np.float32),
        np.zeros((1, 1), np.float32),
    ]
    for depth in cases:
        boxes, scores = depth_proposals(depth, K)
        h, w = depth.shape
        assert len(boxes) == len(scores) and np.isfinite(scores).all()
        assert ((boxes[:, 0] >= 0) & (boxes[:, 1] >= 0) & (boxes[:, 2] <= w) & (boxes[:, 3] <= h)).all()
