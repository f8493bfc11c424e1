"""The class-agnostic detector: NMS against a brute-force reference, targets, shapes, black images, a
training smoke run, checkpoints, and the classical proposals."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from csr_ros.datasets.training_set import TrainingSet, build_training_set
from csr_ros.model.checkpoint import CheckpointError
from csr_ros.model.detect import LearnedDetector, load_detector, save_detector
from csr_ros.model.detector import (
    DetectorConfig,
    ObjectDetector,
    box_iou,
    decode,
    detection_loss,
    detection_targets,
    nms,
)
from csr_ros.model.proposals import propose
from csr_ros.training.train_detector import DetectorTrainer


@pytest.fixture(autouse=True, scope="module")
def _one_thread() -> None:
    torch.set_num_threads(1)


def _random_boxes(rng: np.random.Generator, n: int) -> np.ndarray:
    xy = rng.uniform(0, 150, (n, 2))
    return np.hstack([xy, xy + rng.uniform(5, 60, (n, 2))])


def brute_force_nms(boxes: np.ndarray, scores: np.ndarray, threshold: float) -> list[int]:
    kept: list[int] = []
    for i in sorted(range(len(boxes)), key=lambda k: (-scores[k], k)):
        ok = True
        for j in kept:
            x0, y0 = max(boxes[i][0], boxes[j][0]), max(boxes[i][1], boxes[j][1])
            x1, y1 = min(boxes[i][2], boxes[j][2]), min(boxes[i][3], boxes[j][3])
            inter = max(0.0, x1 - x0) * max(0.0, y1 - y0)
            area = lambda b: (b[2] - b[0]) * (b[3] - b[1])  # noqa: E731
            if inter / (area(boxes[i]) + area(boxes[j]) - inter) > threshold:
                ok = False
                break
        if ok:
            kept.append(i)
    return kept


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("threshold", [0.3, 0.5, 0.7])
def test_nms_matches_brute_force(seed: int, threshold: float) -> None:
    rng = np.random.default_rng(seed)
    boxes = _random_boxes(rng, 60)
    scores = rng.uniform(size=60).round(2)  # rounding makes ties, which must break by index
    assert nms(boxes, scores, threshold).tolist() == brute_force_nms(boxes, scores, threshold)


def test_nms_and_iou_edge_cases() -> None:
    assert nms(np.zeros((0, 4)), np.zeros(0)).tolist() == []
    assert box_iou([[0, 0, 10, 10]], [[5, 0, 15, 10]])[0, 0] == pytest.approx(50 / 150)
    assert box_iou([[0, 0, 10, 10]], [[20, 20, 30, 30]])[0, 0] == 0.0
    with pytest.raises(ValueError, match="scores"):
        nms(np.zeros((2, 4)), np.zeros(3))


def test_targets_put_a_unit_peak_at_each_centre() -> None:
    boxes = np.array([[8, 8, 40, 48], [100, 100, 180, 140]], np.float32)
    t = detection_targets(boxes, 224)
    assert t["heatmap"].shape == (56, 56) and t["mask"].sum() == 2
    assert t["heatmap"][7, 6] == 1.0 and t["heatmap"][30, 35] == 1.0
    np.testing.assert_allclose(np.exp(t["size"][:, 7, 6]), [32, 40], rtol=1e-5)


def test_shapes_decode_and_black_image() -> None:
    torch.manual_seed(0)
    model = ObjectDetector(DetectorConfig(image_size=128, width=8, head_channels=8)).eval()
    with torch.no_grad():
        heat, size, offset = model(torch.zeros(2, 3, 128, 128))
    assert heat.shape == (2, 1, 32, 32) and size.shape == offset.shape == (2, 2, 32, 32)
    results = decode((heat, size, offset), 128, scale=(2.0, 1.0))
    assert len(results) == 2
    for boxes, scores in results:
        assert boxes.dtype == np.float32 and boxes.shape[1] == 4 and np.all(np.diff(scores) <= 0)
        assert np.all(boxes[:, [0, 2]] <= 256) and np.all(boxes[:, [1, 3]] <= 128)
    detector = LearnedDetector(model, score_threshold=0.0, max_detections=5)
    black = np.zeros((100, 160, 3), np.uint8)
    boxes, scores = detector.detect(black)
    assert boxes.shape[0] == scores.shape[0] <= 5
    assert LearnedDetector(model, score_threshold=1.0).detect(black)[0].shape == (0, 4)
    with pytest.raises(ValueError, match="uint8"):
        detector.detect(np.zeros((100, 100), np.float32))
    assert propose(black)[0].shape[0] <= 1  # a uniform image has no object-like regions


@pytest.fixture(scope="module")
def tiny_set(tmp_path_factory: pytest.TempPathFactory) -> TrainingSet:
    path = tmp_path_factory.mktemp("det") / "train.npz"
    build_training_set([0], path, configurations=1, poses=6, progress=lambda s: None)
    return TrainingSet.load(path)


def test_training_smoke_run_lowers_the_loss(tiny_set: TrainingSet, tmp_path: Path) -> None:
    trainer = DetectorTrainer(tiny_set, steps=60, batch_size=4, lr=3e-3, seed=0, device="cpu")
    small = ObjectDetector(DetectorConfig(width=8, head_channels=16))
    trainer.model = small.to(memory_format=torch.channels_last)
    trainer.optimizer = torch.optim.AdamW(trainer.model.parameters(), lr=3e-3)
    trainer.train(tmp_path / "state.pt", log_every=30, checkpoint_every=30)
    losses = trainer.losses
    assert len(losses) == 60 and all(np.isfinite(losses))
    assert np.mean(losses[-10:]) < 0.7 * np.mean(losses[:10])
    x, targets = trainer.batch()
    _, parts = detection_loss(trainer.model(x), targets)
    assert set(parts) == {"focal", "size", "offset"}


def test_checkpoint_round_trip_missing_and_corrupt(tmp_path: Path) -> None:
    model = ObjectDetector(DetectorConfig(width=8, head_channels=8)).eval()
    path = save_detector(tmp_path / "d.pt", model, {"steps": 1})
    loaded, extra = load_detector(path)
    x = torch.randn(1, 3, 224, 224)
    with torch.no_grad():
        assert all(torch.equal(a, b) for a, b in zip(model(x), loaded(x), strict=True))
    assert extra == {"steps": 1}
    with pytest.raises(FileNotFoundError, match="not found"):
        load_detector(tmp_path / "missing.pt")
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(CheckpointError, match="corrupt"):
        load_detector(corrupt)
    other = tmp_path / "other.pt"
    torch.save({"format": "something else"}, other)
    with pytest.raises(CheckpointError, match="not a csr_ros detector"):
        load_detector(other)
