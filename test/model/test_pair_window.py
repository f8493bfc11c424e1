"""Pair windows: an encoder config with pair_window < 1 sees a zoomed window of the frame around each pair,
the same in training, evaluation and inference."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from csr_ros.eval.eval_representation import embed
from csr_ros.model import encoder as enc
from csr_ros.model.checkpoint import load_checkpoint, save_checkpoint
from csr_ros.model.encoder import (
    PAIR_WINDOW_MARGIN,
    CSREncoder,
    EncoderConfig,
    get_config,
    make_input,
    pair_crops,
    pair_windows,
    resize_rgb,
)
from csr_ros.model.inference import FrameEncoder
from csr_ros.training.moco import MocoTrainer, PairBatch, TrainConfig

TINY = get_config("tiny")
TINY_WINDOW = dataclasses.replace(TINY, name="tiny-window", pair_window=0.5)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def painted(batch: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Grey 120 x 160 images with box i painted red and box j green (drawn last), small integer boxes."""
    images = np.full((batch, 120, 160, 3), 128, np.uint8)
    boxes = []
    for _ in range(2):
        x0, y0 = rng.integers(0, 140, batch), rng.integers(0, 100, batch)
        w, h = rng.integers(6, 20, batch), rng.integers(6, 20, batch)
        boxes.append(np.minimum(np.stack([x0, y0, x0 + w, y0 + h], 1), [160, 120, 160, 120]).astype(float))
    bi, bj = boxes
    for n in range(batch):
        for box, colour in ((bi[n], (255, 0, 0)), (bj[n], (0, 255, 0))):
            x0, y0, x1, y1 = box.astype(int)
            images[n, y0:y1, x0:x1] = colour
    return images, bi, bj


def trained_bn(config: EncoderConfig) -> CSREncoder:
    torch.manual_seed(0)
    model = CSREncoder(config)
    with torch.no_grad():
        model.train()
        model(torch.randn(16, 5, config.image_size, config.image_size))
    return model.eval()


def test_windows_are_the_fraction_centred_on_the_pair_inside_the_frame() -> None:
    images, bi, bj = painted(200, np.random.default_rng(0))
    w = pair_windows(bi, bj, (120, 160), 0.5)
    lo, hi = np.minimum(bi[:, :2], bj[:, :2]), np.maximum(bi[:, 2:], bj[:, 2:])
    side = w[:, 2:] - w[:, :2]
    # Inside the frame, holding the union, and keeping the frame's aspect (4:3).
    assert (w[:, :2] >= 0).all() and (w[:, 2] <= 160).all() and (w[:, 3] <= 120).all()
    assert (w[:, :2] <= lo).all() and (w[:, 2:] >= hi).all()
    np.testing.assert_allclose(side[:, 0] / side[:, 1], 4 / 3, atol=0.02)
    # Half the frame where the union is small enough; never less than the margin around the union.
    small = ((hi - lo) * PAIR_WINDOW_MARGIN <= [80, 60]).all(axis=1)
    assert small.sum() > 20 and (side[small] == [80, 60]).all()
    assert (side >= np.minimum(np.floor(PAIR_WINDOW_MARGIN * (hi - lo)), [160, 120])).all()
    # Centred on the union unless the frame's edge is in the way.
    free = small & (w[:, 0] > 0) & (w[:, 2] < 160) & (w[:, 1] > 0) & (w[:, 3] < 120)
    assert free.sum() > 10
    np.testing.assert_allclose((w[free, :2] + w[free, 2:]) / 2, ((lo + hi) / 2)[free], atol=1.0)
    # The whole frame at fraction 1.
    assert (pair_windows(bi, bj, (120, 160), 1.0) == [0, 0, 160, 120]).all()


def test_a_pair_across_the_frame_widens_the_window_to_the_frame() -> None:
    w = pair_windows(np.array([[2.0, 50, 10, 60]]), np.array([[150.0, 50, 158, 60]]), (120, 160), 0.3)
    assert w.tolist() == [[0, 0, 160, 120]]


def test_crops_zoom_the_pixels_under_the_boxes() -> None:
    images, bi, bj = painted(64, np.random.default_rng(1))
    crops, ci, cj = pair_crops(images, bi, bj, 64, 0.5)
    assert crops.shape == (64, 64, 64, 3) and crops.dtype == np.uint8
    for n in range(64):
        # The zoom is the window's: a box's side in the crop is its side times 64 / the window's side.
        side = pair_windows(bi[n : n + 1], bj[n : n + 1], (120, 160), 0.5)[0]
        factor = 64 / (side[2:] - side[:2])
        np.testing.assert_allclose(cj[n, 2:] - cj[n, :2], (bj[n, 2:] - bj[n, :2]) * factor, rtol=1e-9)
        # The pixels moved with the box: the centre of box j (drawn last) is green in the crop.
        cx, cy = ((cj[n, :2] + cj[n, 2:]) / 2).astype(int)
        assert tuple(crops[n, cy, cx]) == (0, 255, 0)
    # A window of half the frame shows a box twice as large as the whole frame resized to the same size.
    whole = pair_crops(images, bi, bj, 64, 1.0)
    resized = resize_rgb(images, 64).mul(255).round().byte().permute(0, 2, 3, 1)
    np.testing.assert_array_equal(whole[0], resized.numpy())
    small = (cj[:, 2] - cj[:, 0]) > 1.5 * (whole[2][:, 2] - whole[2][:, 0])
    assert small.mean() > 0.5


def test_one_shared_image_equals_a_batch_of_it() -> None:
    images, bi, bj = painted(5, np.random.default_rng(2))
    shared = pair_crops(images[0], bi, bj, 48, 0.4)
    batch = pair_crops(np.repeat(images[:1], 5, axis=0), bi, bj, 48, 0.4)
    for a, b in zip(shared, batch, strict=True):
        np.testing.assert_array_equal(a, b)


def test_make_input_with_a_window_is_the_input_of_the_crops() -> None:
    images, bi, bj = painted(6, np.random.default_rng(3))
    crops, ci, cj = pair_crops(images, bi, bj, 32, 0.5)
    torch.testing.assert_close(make_input(images, bi, bj, 32, 0.5), make_input(crops, ci, cj, 32))
    assert not torch.equal(make_input(images, bi, bj, 32, 0.5), make_input(images, bi, bj, 32))


def test_frame_encoder_uses_each_pairs_window() -> None:
    images, bi, bj = painted(1, np.random.default_rng(4))
    boxes = np.array([[10, 10, 24, 22], [100, 70, 116, 86], [60, 20, 70, 34]], np.float32)
    scene, objects = trained_bn(TINY_WINDOW), trained_bn(TINY)
    frame = FrameEncoder(scene, objects, batch_size=4).encode_frame(images[0], boxes)
    n = len(boxes)
    ii, jj = np.divmod(np.arange(n * n), n)
    with torch.no_grad():
        direct = scene(make_input(images[0], boxes[ii], boxes[jj], TINY.image_size, 0.5)).numpy()
        whole = scene(make_input(images[0], boxes[ii], boxes[jj], TINY.image_size)).numpy()
    nodes = direct[ii == jj]
    np.testing.assert_allclose(frame.node_features, nodes, atol=1e-5)
    edges = direct[ii != jj]  # row-major over i != j, the edge_pairs order
    np.testing.assert_allclose(frame.edge_features, edges, atol=1e-5)
    assert np.abs(frame.edge_features - whole[ii != jj]).max() > 1e-3
    # The object encoder (whole frame) is untouched by the scene encoder's window.
    with torch.no_grad():
        obj = objects(make_input(images[0], boxes, boxes, TINY.image_size)).numpy()
    np.testing.assert_allclose(frame.object_features, obj, atol=1e-5)


def test_evaluation_embeds_through_the_window() -> None:
    images, bi, bj = painted(4, np.random.default_rng(5))
    model = trained_bn(TINY_WINDOW)
    with torch.no_grad():
        direct = model(make_input(images, bi, bj, TINY.image_size, 0.5)).numpy()
    np.testing.assert_allclose(embed(model, TINY_WINDOW, images, bi, bj), direct, atol=1e-6)


def test_training_inputs_are_the_inference_inputs(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(enc.CONFIGS, TINY_WINDOW.name, TINY_WINDOW)
    images, bi, bj = painted(4, np.random.default_rng(6))

    def sampler(rng: np.random.Generator, batch: int) -> PairBatch:  # never drawn here
        raise AssertionError

    trainer = MocoTrainer(TrainConfig(encoder=TINY_WINDOW.name, bf16=False), sampler, log=lambda s: None)
    x = trainer._inputs(images, bi, bj, augment=False)
    torch.testing.assert_close(x.contiguous(), make_input(images, bi, bj, TINY.image_size, 0.5))


def test_config_checks_and_checkpoints_keep_the_window(tmp_path: Path) -> None:
    for bad in (0.0, 1.5, -0.2, True, "half"):
        with pytest.raises(ValueError, match="pair_window"):
            dataclasses.replace(TINY, pair_window=bad)
    # The window is part of the input, not the weights: a whole-frame encoder can start a windowed one.
    assert TINY.same_weights_as(TINY_WINDOW) and TINY_WINDOW.same_weights_as(TINY)
    assert not TINY_WINDOW.same_weights_as(dataclasses.replace(TINY_WINDOW, width=16))
    model = trained_bn(TINY_WINDOW)
    path = save_checkpoint(tmp_path / "w.pt", model, TINY_WINDOW)
    _, config, _ = load_checkpoint(path)
    assert config == TINY_WINDOW and config.pair_window == 0.5
    # Checkpoints from before the field existed load as whole-frame encoders.
    old = TINY.to_dict()
    del old["pair_window"]
    assert EncoderConfig.from_dict(old) == TINY and TINY.pair_window == 1.0
    for name in ("fast192_window50", "fast192_window33"):
        assert get_config(name).same_weights_as(get_config("fast192"))
