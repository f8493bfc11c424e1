"""The geometric training augmentation: random crops that keep the pair in view, masks moving with pixels."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from csr_ros.model.encoder import resize_rgb
from csr_ros.training.augment import crop_around_pair
from csr_ros.training.moco import MocoTrainer, TrainConfig


def painted(batch: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Grey images with box i painted red and box j painted green (j drawn last), integer boxes."""
    images = np.full((batch, 120, 160, 3), 128, np.uint8)
    boxes = []
    for _ in range(2):
        x0 = rng.integers(0, 130, batch)
        y0 = rng.integers(0, 90, batch)
        w, h = rng.integers(12, 30, batch), rng.integers(12, 30, batch)
        boxes.append(np.stack([x0, y0, x0 + w, y0 + h], 1))
    bi, bj = (np.minimum(b, [160, 120, 160, 120]).astype(np.float64) for b in boxes)
    for n in range(batch):
        for box, colour in ((bi[n], (255, 0, 0)), (bj[n], (0, 255, 0))):
            x0, y0, x1, y1 = box.astype(int)
            images[n, y0:y1, x0:x1] = colour
    return images, bi, bj


def test_crops_keep_both_boxes_whole_and_the_pixels_under_them() -> None:
    images, bi, bj = painted(64, np.random.default_rng(0))
    out, ci, cj = crop_around_pair(images, bi, bj, 64, 0.5, torch.Generator().manual_seed(1))
    assert out.shape == (64, 64, 64, 3) and out.dtype == np.uint8
    sides = []
    for n in range(64):
        # Whole: a box's side shrinks or grows by the window's factor, never by clipping (the union fits).
        factor_i = (ci[n, 2:] - ci[n, :2]) / (bi[n, 2:] - bi[n, :2])
        factor_j = (cj[n, 2:] - cj[n, :2]) / (bj[n, 2:] - bj[n, :2])
        np.testing.assert_allclose(factor_i, factor_j, rtol=1e-9)
        sides.append(64 / factor_i[0])
        # The pixels moved with the box: the centre of box j is green in the crop.
        cx, cy = ((cj[n, :2] + cj[n, 2:]) / 2).astype(int)
        assert tuple(out[n, cy, cx]) == (0, 255, 0)
    sides = np.array(sides)
    assert sides.min() >= 0.5 * 160 - 1 and sides.max() <= 160
    assert sides.std() > 5  # the window's size varies


def test_full_scale_is_the_plain_resize_and_seeds_repeat() -> None:
    images, bi, bj = painted(8, np.random.default_rng(2))
    out, ci, cj = crop_around_pair(images, bi, bj, 32, 1.0, torch.Generator().manual_seed(0))
    expected = resize_rgb(images, 32).permute(0, 2, 3, 1).mul(255).round().to(torch.uint8).numpy()
    np.testing.assert_array_equal(out, expected)
    np.testing.assert_allclose(ci, bi * [32 / 160, 32 / 120, 32 / 160, 32 / 120])
    again = crop_around_pair(images, bi, bj, 32, 0.6, torch.Generator().manual_seed(5))
    same = crop_around_pair(images, bi, bj, 32, 0.6, torch.Generator().manual_seed(5))
    other = crop_around_pair(images, bi, bj, 32, 0.6, torch.Generator().manual_seed(6))
    assert all(np.array_equal(a, b) for a, b in zip(again, same, strict=True))
    assert not np.array_equal(again[1], other[1])


def test_a_pair_wider_than_the_window_widens_it() -> None:
    images = np.zeros((1, 100, 100, 3), np.uint8)
    bi, bj = np.array([[2.0, 40, 10, 50]]), np.array([[90.0, 40, 98, 50]])
    out, ci, cj = crop_around_pair(images, bi, bj, 50, 0.3, torch.Generator().manual_seed(0))
    # The union spans x 2-98, so the window is at least 96 px wide; both boxes keep their 8 px (4 px at 50).
    assert ci[0, 2] - ci[0, 0] == pytest.approx(8 * 50 / (100 if ci[0, 0] < 1.5 else 96), rel=0.05)
    assert cj[0, 2] - cj[0, 0] == pytest.approx(ci[0, 2] - ci[0, 0])
    assert 0 <= ci[0, 0] and cj[0, 2] <= 50


def test_bad_arguments_are_refused() -> None:
    images, bi, bj = painted(2, np.random.default_rng(3))
    with pytest.raises(ValueError, match="min_scale"):
        crop_around_pair(images, bi, bj, 32, 0.0)
    with pytest.raises(ValueError, match="images"):
        crop_around_pair(images[..., 0], bi, bj, 32, 0.5)
    with pytest.raises(ValueError, match="crop_min_scale"):
        TrainConfig(crop_min_scale=1.5)


def test_the_trainer_crops_in_training_and_not_in_evaluation() -> None:
    torch.set_num_threads(1)
    images, bi, bj = painted(4, np.random.default_rng(4))
    config = TrainConfig(encoder="tiny", steps=1, batch_size=4, bf16=False, crop_min_scale=0.5)
    trainer = MocoTrainer(config, sampler=None, log=lambda s: None)  # type: ignore[arg-type]
    cropped = trainer._inputs(images, bi, bj)
    plain = trainer._inputs(images, bi, bj, augment=False)  # as `evaluate` makes them
    assert cropped.shape == plain.shape
    # The mask channels differ: the boxes sit elsewhere and at another scale in the crops.
    assert not torch.equal(cropped[:, 3:], plain[:, 3:])
