"""The shared-trunk encoder (issue 22): one trunk pass per frame, the same outputs as the per-pair encoder."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from csr_ros.core.local_graph import edge_pairs
from csr_ros.eval import bench_encoder
from csr_ros.model.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from csr_ros.model.colour_signature import colour_signatures
from csr_ros.model.encoder import (
    CSREncoder,
    EncoderConfig,
    box_masks,
    build_encoder,
    get_config,
    make_input,
)
from csr_ros.model.inference import FrameEncoder
from csr_ros.model.shared_trunk import (
    COLOUR_ARCHITECTURE,
    SharedTrunkColourEncoder,
    SharedTrunkEncoder,
    central_boxes,
    colour_bin_map,
    frame_inputs,
    mask_boxes,
    quantised_boxes,
    random_checkpoint,
    sat_pool,
)

TINY = get_config("shared_tiny")
# Both shared-trunk architectures, at the same sizes: the plain trunk and the one with fine and colour terms.
TINY_CONFIGS = ("shared_tiny", "shared_tiny_colour")


@pytest.fixture(scope="module", params=TINY_CONFIGS)
def checkpoint(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return random_checkpoint(tmp_path_factory.mktemp("shared") / f"{request.param}.pt", request.param)


@pytest.fixture(scope="module")
def encoder(checkpoint: Path) -> FrameEncoder:
    return FrameEncoder(checkpoint, checkpoint)


def frame(seed: int = 0, n: int = 5, hw: tuple[int, int] = (48, 64)) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    image = rng.integers(0, 256, (*hw, 3), dtype=np.uint8)
    wh = rng.uniform(0.1, 0.7, (n, 2)) * (hw[1], hw[0])
    lo = rng.uniform(0, 1, (n, 2)) * ((hw[1], hw[0]) - wh)
    return image, np.concatenate([lo, lo + wh], axis=1)


def pair_alone(encoder: FrameEncoder, image: np.ndarray, boxes: np.ndarray, i: int, j: int) -> np.ndarray:
    """The embedding of pair (i, j) computed on its own (a batch of one pair)."""
    model = encoder.scene_model
    rgb, unit = frame_inputs(image, boxes, model.config.image_size)
    with torch.inference_mode():
        z = model.encode_pairs(rgb, unit, torch.tensor([i]), torch.tensor([j]))
    return z[0].numpy()


def test_registered_beside_the_per_pair_configs() -> None:
    assert get_config("shared32").architecture == "shared_resnet18"
    assert get_config("paper").architecture == "resnet18"  # the per-pair encoder stays registered
    assert isinstance(build_encoder(TINY), SharedTrunkEncoder)
    assert isinstance(build_encoder(get_config("tiny")), CSREncoder)
    with pytest.raises(ValueError, match="unknown architecture"):
        CSREncoder(TINY)


def test_shapes_and_l2_norms(encoder: FrameEncoder) -> None:
    image, boxes = frame()
    out = encoder.encode_frame(image, boxes)
    d = TINY.embedding_dim
    assert out.node_features.shape == (5, d) and out.edge_features.shape == (20, d)
    assert out.object_features.shape == (5, d) and out.boxes.shape == (5, 4)
    for feats in (out.node_features, out.edge_features, out.object_features):
        assert feats.dtype == np.float32
        np.testing.assert_allclose(np.linalg.norm(feats, axis=1), 1.0, atol=1e-5)
    assert not np.allclose(out.edge_features[0], out.edge_features[1])


def test_nodes_are_the_diagonal_pairs_and_batching_does_not_change_a_pair(encoder: FrameEncoder) -> None:
    image, boxes = frame(1, n=4)
    out = encoder.encode_frame(image, boxes)
    for i in range(4):
        np.testing.assert_allclose(out.node_features[i], pair_alone(encoder, image, boxes, i, i), atol=1e-5)
    for k, (i, j) in enumerate(edge_pairs(4)):
        np.testing.assert_allclose(out.edge_features[k], pair_alone(encoder, image, boxes, i, j), atol=1e-5)


def test_permuting_the_boxes_permutes_the_outputs(encoder: FrameEncoder) -> None:
    image, boxes = frame(2, n=5)
    perm = np.array([3, 0, 4, 1, 2])
    a, b = encoder.encode_frame(image, boxes), encoder.encode_frame(image, boxes[perm])
    np.testing.assert_allclose(b.node_features, a.node_features[perm], atol=1e-5)
    np.testing.assert_allclose(b.object_features, a.object_features[perm], atol=1e-5)
    row = {tuple(p): k for k, p in enumerate(edge_pairs(5).tolist())}
    for k, (i, j) in enumerate(edge_pairs(5)):
        np.testing.assert_allclose(b.edge_features[k], a.edge_features[row[(perm[i], perm[j])]], atol=1e-5)


def test_zero_boxes_and_bad_boxes(encoder: FrameEncoder) -> None:
    image, _ = frame()
    out = encoder.encode_frame(image, np.zeros((0, 4)))
    d = TINY.embedding_dim
    assert out.node_features.shape == (0, d) and out.edge_features.shape == (0, d)
    assert out.object_features.shape == (0, d) and out.num_boxes == 0
    for bad in (np.nan, np.inf, -np.inf):
        with pytest.raises(ValueError, match="NaN or Inf"):
            encoder.encode_frame(image, [[1, 2, 10, 20], [0, 0, bad, 5]])


def test_the_per_pair_input_path_agrees_with_the_frame_path(encoder: FrameEncoder) -> None:
    """forward(x) on make_input's (B, 5, S, S) pairs (drop-in for CSREncoder callers) gives the same
    embeddings as encode_frame's one trunk pass."""
    image, boxes = frame(3, n=3)
    out = encoder.encode_frame(image, boxes)
    pairs = edge_pairs(3)
    x = make_input(image, out.boxes[pairs[:, 0]], out.boxes[pairs[:, 1]], TINY.image_size)
    with torch.inference_mode():
        feats, z = encoder.scene_model.forward_both(x)
    assert feats.shape == (6, TINY.feature_dim)
    np.testing.assert_allclose(z.numpy(), out.edge_features, atol=1e-5)


def test_checkpoint_round_trip_weights_only(checkpoint: Path, tmp_path: Path) -> None:
    raw = torch.load(checkpoint, map_location="cpu", weights_only=True)
    assert raw["config"] == get_config(checkpoint.stem).to_dict()
    model, config, extra = load_checkpoint(checkpoint)
    assert isinstance(model, SharedTrunkEncoder) and config == get_config(checkpoint.stem)
    assert not model.training
    colour = config.architecture == COLOUR_ARCHITECTURE
    assert isinstance(model, SharedTrunkColourEncoder) == colour
    assert "random init" in extra["note"]
    copy = save_checkpoint(tmp_path / "copy.pt", model, config, extra)
    again, _, _ = load_checkpoint(copy)
    for key, value in model.state_dict().items():
        assert torch.equal(value, again.state_dict()[key]), key
    # Weights of one architecture under another's config are refused with a clear error.
    torch.save({**raw, "config": get_config("tiny").to_dict()}, tmp_path / "mismatch.pt")
    with pytest.raises(CheckpointError, match="do not match"):
        load_checkpoint(tmp_path / "mismatch.pt")


def test_the_colour_terms_are_the_colour_signatures_of_the_box_centres() -> None:
    """The colour variant's per-box colour term: the colour-bin map pooled over a box's centre is the
    colour signature `colour_signatures` gives the same image (the image the trunk sees) and box."""
    image = np.zeros((64, 64, 3), np.uint8)
    image[:32] = (200, 30, 30)
    image[32:] = (20, 180, 40)
    image[:, 40:] = (30, 30, 220)
    image[0:8, 0:8] = (250, 250, 250)  # a white patch in the first box's border: not in its centre
    rgb, _ = frame_inputs(image, np.zeros((0, 4)), 64)
    bins = colour_bin_map(rgb)
    assert bins.shape == (1, 192, 16, 16)
    torch.testing.assert_close(bins.sum(dim=1), torch.ones(1, 16, 16))
    # Box centres on whole pixels and cells (4 pixels here), where both pool the same pixels.
    boxes = np.array([[0, 0, 40, 20], [0, 40, 40, 60], [20, 0, 60, 60]], np.float32)
    ours = sat_pool(bins[0], central_boxes(torch.from_numpy(boxes / 64)), bins=1).clamp_min(0).sqrt()
    ours = torch.nn.functional.normalize(ours, dim=1).numpy()
    theirs = colour_signatures(image, boxes)
    np.testing.assert_allclose(ours, theirs, atol=1e-5)
    assert ours[2] @ ours[0] < 0.9  # the third box straddles three colours
    with pytest.raises(ValueError, match="cells"):
        colour_bin_map(torch.zeros(1, 3, 30, 30))
    with pytest.raises(ValueError, match="multiple of 16"):
        build_encoder(EncoderConfig("odd", image_size=40, width=8, architecture=COLOUR_ARCHITECTURE))


def test_sat_pool_gives_exact_bin_averages() -> None:
    torch.manual_seed(0)
    fmap = torch.randn(3, 5, 7)
    fine = fmap.repeat_interleave(8, dim=1).repeat_interleave(8, dim=2)  # 8 samples per cell and axis
    boxes = torch.tensor(
        [[0.0, 0.0, 1.0, 1.0], [2 / 56, 5 / 40, 42 / 56, 31 / 40], [0.5, 0.5, 0.5 + 1 / 56, 0.6]]
    )
    pooled = sat_pool(fmap, boxes, bins=2).reshape(3, 3, 2, 2)
    for k, (x0, y0, x1, y1) in enumerate((boxes * torch.tensor([56, 40, 56, 40])).round().long().tolist()):
        xm, ym = (x0 + x1) / 2, (y0 + y1) / 2
        if xm != int(xm) or ym != int(ym):  # odd-sized: compare the whole box (one bin)
            whole = sat_pool(fmap, boxes[k : k + 1], bins=1)[0]
            torch.testing.assert_close(whole, fine[:, y0:y1, x0:x1].mean(dim=(1, 2)), atol=1e-5, rtol=0)
            continue
        xm, ym = int(xm), int(ym)
        expected = torch.stack(
            [
                torch.stack([fine[:, y0:ym, x0:xm].mean((1, 2)), fine[:, y0:ym, xm:x1].mean((1, 2))], -1),
                torch.stack([fine[:, ym:y1, x0:xm].mean((1, 2)), fine[:, ym:y1, xm:x1].mean((1, 2))], -1),
            ],
            -2,
        )
        torch.testing.assert_close(pooled[k], expected, atol=1e-5, rtol=0)


def test_boxes_are_quantised_like_the_per_pair_masks() -> None:
    rng = np.random.default_rng(4)
    for hw, size in [((48, 64), 32), ((480, 640), 224), ((224, 224), 224)]:
        lo = rng.uniform(0, 1, (30, 2)) * (hw[1], hw[0])
        boxes = np.concatenate([lo, lo + rng.exponential(0.1, (30, 2)) * (hw[1], hw[0]) + 0.05], axis=1)
        np.testing.assert_array_equal(
            quantised_boxes(boxes, hw, size).numpy(), mask_boxes(box_masks(boxes, hw, size)).numpy()
        )


def test_bench_encoder_times_a_shared_trunk_config(capsys: pytest.CaptureFixture[str]) -> None:
    args = ["--configs", "shared_tiny", "--reference", "tiny", "--precision", "fp32", "--sizes", "2,3"]
    assert bench_encoder.main([*args, "--reference-sizes", "2", "--repeats", "1", "--json", "-"]) == 0
    text = capsys.readouterr().out
    data = json.loads(text[text.index("\n{") + 1 :])
    assert set(data["summary"]) == {"tiny fp32", "shared_tiny fp32"}
    assert set(data["summary"]["shared_tiny fp32"]) == {"2", "3"} and set(data["summary"]["tiny fp32"]) == {
        "2"
    }
    row = next(r for r in data["rows"] if r["config"] == "shared_tiny" and r["boxes"] == 3)
    assert row["ratio_to_reference"] is None and row["pairs_per_s"] > 0
