"""The colour signature (csr_ros.model.colour_signature) and its fusion into the object features."""

from __future__ import annotations

import colorsys

import numpy as np
import pytest

from csr_ros.model.colour_signature import SIGNATURE_DIM, colour_signatures, fuse_colour


def _rgb(h: float, s: float = 0.8, v: float = 0.8) -> tuple[int, int, int]:
    return tuple(int(round(255 * c)) for c in colorsys.hsv_to_rgb(h, s, v))


def _scene() -> tuple[np.ndarray, np.ndarray]:
    """A grey image with a red, a second red (other shade of the same hue bin) and a blue square."""
    image = np.full((60, 90, 3), 128, np.uint8)
    image[10:30, 5:25] = _rgb(0.0)
    image[10:30, 35:55] = _rgb(0.01, 0.85, 0.82)
    image[10:30, 65:85] = _rgb(0.6)
    boxes = np.array([[5, 10, 25, 30], [35, 10, 55, 30], [65, 10, 85, 30]], np.float32)
    return image, boxes


def test_rows_are_unit_and_tell_colours_apart() -> None:
    image, boxes = _scene()
    s = colour_signatures(image, boxes)
    assert s.shape == (3, SIGNATURE_DIM) and s.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(s, axis=1), 1.0, atol=1e-6)
    cos = s @ s.T
    assert cos[0, 1] > 0.99  # two reds in one bin
    assert cos[0, 2] < 0.01  # red against blue: no colour in common


def test_the_border_of_a_box_is_left_out() -> None:
    """A red square on a blue surface, boxed with a 3-pixel margin of blue: the central region is all red."""
    image = np.zeros((40, 40, 3), np.uint8)
    image[:] = _rgb(0.6)
    image[8:32, 8:32] = _rgb(0.0)
    red = colour_signatures(image, np.array([[8, 8, 32, 32]], np.float32))
    margin = colour_signatures(image, np.array([[5, 5, 35, 35]], np.float32))
    assert float(red[0] @ margin[0]) > 0.99
    whole = colour_signatures(image, np.array([[5, 5, 35, 35]], np.float32), shrink=0.0)
    assert float(red[0] @ whole[0]) < 0.95  # with the margin counted, the blue shows


@pytest.mark.parametrize(
    "box", [[0, 0, 1, 1], [89.5, 59.5, 90, 60], [0, 0, 90, 60], [10.2, 3.7, 10.9, 4.1]], ids=str
)
def test_tiny_and_border_boxes_still_give_a_unit_row(box: list[float]) -> None:
    image, _ = _scene()
    s = colour_signatures(image, np.array([box], np.float32))
    assert np.isfinite(s).all()
    assert np.linalg.norm(s[0]) == pytest.approx(1.0, abs=1e-6)


def test_zero_boxes() -> None:
    image, _ = _scene()
    assert colour_signatures(image, np.zeros((0, 4), np.float32)).shape == (0, SIGNATURE_DIM)


@pytest.mark.parametrize(
    ("image", "boxes", "shrink"),
    [
        (np.zeros((10, 10), np.uint8), [[0, 0, 5, 5]], 0.2),
        (np.zeros((10, 10, 3), np.float32), [[0, 0, 5, 5]], 0.2),
        (np.zeros((10, 10, 3), np.uint8), [[0, 0, np.nan, 5]], 0.2),
        (np.zeros((10, 10, 3), np.uint8), [[0, 0, 5, 5]], 0.5),
    ],
    ids=["grey", "float", "nan box", "shrink"],
)
def test_bad_input_is_refused(image: np.ndarray, boxes: list, shrink: float) -> None:
    with pytest.raises(ValueError):
        colour_signatures(image, np.array(boxes, np.float32), shrink=shrink)


def test_fusion_mixes_the_cosines() -> None:
    rng = np.random.default_rng(0)
    f = rng.normal(size=(4, 16)).astype(np.float32)
    f /= np.linalg.norm(f, axis=1, keepdims=True)
    s = np.abs(rng.normal(size=(4, SIGNATURE_DIM))).astype(np.float32)
    s /= np.linalg.norm(s, axis=1, keepdims=True)
    w = 0.3
    fused = fuse_colour(f, s, w)
    assert fused.shape == (4, 16 + SIGNATURE_DIM)
    np.testing.assert_allclose(np.linalg.norm(fused, axis=1), 1.0, atol=1e-6)
    np.testing.assert_allclose(fused @ fused.T, (1 - w) * (f @ f.T) + w * (s @ s.T), atol=1e-6)
    assert fuse_colour(f, s, 0.0) is f
    for bad in (1.0, -0.1, float("nan"), True):
        with pytest.raises(ValueError):
            fuse_colour(f, s, bad)
    with pytest.raises(ValueError):
        fuse_colour(f, s[:3], w)


def _tiny_encoders(**weights: float):  # noqa: ANN202 - (make, plain features, encoder, d, image)
    """(a maker of FrameEncoders of two fixed tiny random encoders, the plain features of _scene(), the
    FrameEncoder with `weights`, the embedding width, the image)."""
    import copy

    import torch

    from csr_ros.model.encoder import CSREncoder, get_config
    from csr_ros.model.inference import FrameEncoder

    torch.manual_seed(0)
    tiny = get_config("tiny")
    scene, objects = CSREncoder(tiny), CSREncoder(tiny)

    def make(**kw: float) -> FrameEncoder:
        return FrameEncoder(copy.deepcopy(scene), copy.deepcopy(objects), **kw)

    image, boxes = _scene()
    return make, make().encode_frame(image, boxes), make(**weights), tiny.embedding_dim, image


def test_frame_encoder_appends_the_signature() -> None:
    """FrameEncoder(colour_weight=w): nodes and edges as before, object rows [sqrt(1-w) f, sqrt(w) s]."""
    make, plain, encoder, d, image = _tiny_encoders(colour_weight=0.5)
    assert encoder.object_feature_dim == d + SIGNATURE_DIM
    fused = encoder.encode_frame(image, _scene()[1])
    np.testing.assert_array_equal(fused.node_features, plain.node_features)
    np.testing.assert_array_equal(fused.edge_features, plain.edge_features)
    expected = fuse_colour(plain.object_features, colour_signatures(image, plain.boxes), 0.5)
    np.testing.assert_allclose(fused.object_features, expected, atol=1e-6)
    assert encoder.encode_frame(image, np.zeros((0, 4))).object_features.shape == (0, d + SIGNATURE_DIM)
    with pytest.raises(ValueError, match="colour weight"):
        make(colour_weight=1.5)


def test_frame_encoder_can_append_the_signature_to_the_node_features() -> None:
    """FrameEncoder(node_colour_weight=w): node rows [sqrt(1-w) f, sqrt(w) s], edges with zero columns (the
    same cosines, the nodes' width), objects as before; 0 (the default) is the paper's node features."""
    from csr_ros.core.local_graph import LocalGraph
    from csr_ros.model.inference import to_local_graph

    make, plain, encoder, d, image = _tiny_encoders(node_colour_weight=0.5)
    assert encoder.feature_dim == d + SIGNATURE_DIM and encoder.object_feature_dim == d
    fused = encoder.encode_frame(image, _scene()[1])
    expected = fuse_colour(plain.node_features, colour_signatures(image, plain.boxes), 0.5)
    np.testing.assert_allclose(fused.node_features, expected, atol=1e-6)
    np.testing.assert_array_equal(fused.edge_features[:, :d], plain.edge_features)
    assert not fused.edge_features[:, d:].any()
    np.testing.assert_array_equal(fused.object_features, plain.object_features)
    assert isinstance(to_local_graph(fused, 0), LocalGraph)
    empty = encoder.encode_frame(image, np.zeros((0, 4)))
    assert empty.node_features.shape == empty.edge_features.shape == (0, d + SIGNATURE_DIM)
    with pytest.raises(ValueError, match="colour weight"):
        make(node_colour_weight=-0.1)
