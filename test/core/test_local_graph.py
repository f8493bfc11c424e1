"""Tests of the local (per-frame) graph and the fixed edge ordering."""

from __future__ import annotations

import numpy as np
import pytest

from csr_ros.core.local_graph import LocalGraph, edge_index, edge_pairs, normalize_rows


def _boxes(n: int) -> np.ndarray:
    x = np.arange(n, dtype=np.float32) * 10
    return np.stack([x, x, x + 5, x + 8], axis=1)


def _graph(n: int = 3, dim: int = 4, odim: int = 3, step: int = 0, **kw: object) -> LocalGraph:
    rng = np.random.default_rng(n)
    args: dict[str, object] = {
        "boxes": _boxes(n),
        "node_features": rng.standard_normal((n, dim)).astype(np.float32),
        "edge_features": rng.standard_normal((n * (n - 1), dim)).astype(np.float32),
        "object_features": rng.standard_normal((n, odim)).astype(np.float32),
        "step": step,
    }
    args.update(kw)
    return LocalGraph(**args)  # type: ignore[arg-type]


# ---------------------------------------------------------------- edge ordering
def test_edge_pairs_row_major_order() -> None:
    expected = [(i, j) for i in range(4) for j in range(4) if i != j]
    pairs = edge_pairs(4)
    assert pairs.dtype == np.int64
    assert pairs.shape == (12, 2)
    assert [tuple(p) for p in pairs.tolist()] == expected


@pytest.mark.parametrize("n", [0, 1])
def test_edge_pairs_small(n: int) -> None:
    assert edge_pairs(n).shape == (0, 2)


@pytest.mark.parametrize("n", [2, 3, 5, 7])
def test_edge_index_matches_edge_pairs(n: int) -> None:
    for row, (i, j) in enumerate(edge_pairs(n).tolist()):
        assert edge_index(i, j, n) == row


def test_edge_pairs_is_read_only() -> None:
    with pytest.raises(ValueError):
        edge_pairs(3)[0, 0] = 5


@pytest.mark.parametrize(
    ("i", "j", "n", "match"),
    [(1, 1, 3, "i == j"), (3, 0, 3, "out of range"), (0, 3, 3, "out of range"), (-1, 0, 3, ">= 0")],
)
def test_edge_index_rejects(i: int, j: int, n: int, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        edge_index(i, j, n)


def test_edge_pairs_rejects_negative() -> None:
    with pytest.raises(ValueError, match=">= 0"):
        edge_pairs(-1)


# ---------------------------------------------------------------- LocalGraph
def test_features_are_normalised_float32() -> None:
    g = _graph(4, dim=6, odim=5, step=7)
    assert g.num_nodes == 4 and g.num_edges == 12
    assert g.feature_dim == 6 and g.object_feature_dim == 5 and g.step == 7
    for arr in (g.node_features, g.edge_features, g.object_features):
        assert arr.dtype == np.float32
        np.testing.assert_allclose(np.linalg.norm(arr, axis=1), 1.0, atol=1e-6)
    assert g.boxes.dtype == np.float32 and g.boxes.shape == (4, 4)
    assert g.instance_ids is None


def test_normalisation_direction_and_int_input() -> None:
    g = LocalGraph([[0, 0, 1, 1], [1, 1, 2, 2]], [[3, 4], [0, 2]], [[1, 0], [0, -5]], [[2], [-3]], 0)
    np.testing.assert_allclose(g.node_features, [[0.6, 0.8], [0.0, 1.0]], atol=1e-7)
    np.testing.assert_allclose(g.edge_features, [[1, 0], [0, -1]])
    np.testing.assert_array_equal(g.object_features, [[1.0], [-1.0]])


def test_edge_feature_lookup_uses_ordering() -> None:
    g = _graph(3)
    np.testing.assert_array_equal(g.edge_feature(2, 1), g.edge_features[edge_index(2, 1, 3)])


def test_arrays_are_read_only() -> None:
    g = _graph(2)
    with pytest.raises(ValueError):
        g.node_features[0, 0] = 1.0
    with pytest.raises(ValueError):
        g.boxes[0, 0] = 1.0


def test_empty_frame() -> None:
    g = LocalGraph.empty(3, 8, 5)
    assert g.num_nodes == 0 and g.num_edges == 0 and g.step == 3
    assert g.node_features.shape == (0, 8) and g.edge_features.shape == (0, 8)
    assert g.object_features.shape == (0, 5) and g.boxes.shape == (0, 4)


def test_single_node_has_no_edges() -> None:
    g = _graph(1)
    assert g.num_edges == 0 and g.edge_features.shape == (0, 4)


def test_instance_ids() -> None:
    g = _graph(3, instance_ids=[5, -1, 2])
    assert g.instance_ids is not None
    assert g.instance_ids.dtype == np.int64
    assert g.instance_ids.tolist() == [5, -1, 2]


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"boxes": np.zeros((3, 3))}, "boxes must have 4 columns"),
        ({"boxes": np.zeros(4)}, "boxes must be 2-D"),
        ({"boxes": _boxes(2)}, "node_features has 3 rows but there are 2 boxes"),
        ({"node_features": np.ones((3, 4, 1))}, "node_features must be 2-D"),
        ({"object_features": np.ones((2, 3))}, "object_features has 2 rows"),
        ({"edge_features": np.ones((5, 4))}, r"edge_features has 5 rows but 3 nodes need n\*\(n-1\) = 6"),
        ({"edge_features": np.ones((6, 5))}, "edge_features dim 5 differs from node_features dim 4"),
        ({"node_features": np.ones((3, 0)), "edge_features": np.ones((6, 0))}, "feature dims must be >= 1"),
        ({"node_features": np.array([[1, 0, 0, 0], [np.nan, 0, 0, 0], [1, 1, 1, 1]])}, "NaN or Inf"),
        ({"edge_features": np.full((6, 4), np.inf)}, "edge_features contains NaN or Inf"),
        ({"object_features": np.array([[1, 0, 0], [0, 0, 0], [0, 1, 0]])}, "object_features row 1 has zero"),
        ({"node_features": np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 0]])}, "node_features row 2 has"),
        ({"boxes": np.array([[0, 0, 5, 5], [5, 0, 5, 9], [0, 0, 1, 1]])}, "box 1 is empty or inverted"),
        ({"boxes": np.array([[0, 0, 5, 5], [0, 6, 9, 2], [0, 0, 1, 1]])}, "box 1 is empty or inverted"),
        ({"boxes": np.array([[0, 0, 5, np.nan], [0, 0, 9, 2], [0, 0, 1, 1]])}, "boxes contain NaN"),
        ({"step": -1}, "step must be >= 0"),
        ({"step": 1.5}, "step must be an integer"),
        ({"step": True}, "step must be an integer"),
        ({"instance_ids": [1, 2]}, r"instance_ids must have shape \(3,\)"),
        ({"instance_ids": [1.0, 2.0, 3.0]}, "instance_ids must be integers"),
        ({"instance_ids": [1, -2, 3]}, "instance_ids must be >= -1"),
        ({"node_features": np.array([["a"] * 4] * 3)}, "numeric array"),
    ],
)
def test_validation_errors(kw: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        _graph(3, **kw)


def test_normalize_rows_extreme_magnitudes() -> None:
    out = normalize_rows(np.array([[1e200, 1e200], [1e-200, 0.0], [3.0, 4.0]]))
    np.testing.assert_allclose(out, [[2**-0.5, 2**-0.5], [1.0, 0.0], [0.6, 0.8]], rtol=1e-6)
    big32 = normalize_rows(np.array([[3e30, 4e30]], dtype=np.float32))
    np.testing.assert_allclose(big32, [[0.6, 0.8]], rtol=1e-6)
