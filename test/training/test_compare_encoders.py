"""compare_encoders' colour rows (issue 22): the colour histogram as node features, and node features fused
with it (`fuse_node_colour`, which build_phase and FrameEncoder apply), as the tracking table scores them."""

from __future__ import annotations

import numpy as np

from csr_ros.core.local_graph import LocalGraph
from csr_ros.eval.rearrangement import Frame
from csr_ros.model.colour_signature import colour_signatures
from csr_ros.model.inference import FrameFeatures, fuse_node_colour, to_local_graph
from csr_ros.training.compare_encoders import _colour_nodes


def _frame(n: int = 3, d: int = 8) -> Frame:
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (40, 60, 3), dtype=np.uint8)
    boxes = np.array([[0, 0, 20, 20], [20, 10, 50, 40], [30, 0, 60, 15]], np.float32)[:n]

    def unit(rows: int, cols: int) -> np.ndarray:
        x = rng.normal(size=(rows, cols)).astype(np.float32)
        return x / np.linalg.norm(x, axis=1, keepdims=True)

    features = FrameFeatures(unit(n, d), unit(n * (n - 1), d), unit(n, d), boxes)
    return Frame(boxes, np.arange(n), features, colour=colour_signatures(image, boxes))


def test_the_colour_row_tracks_on_the_colour_signatures_alone() -> None:
    frame = _frame()
    colour = _colour_nodes(frame)
    np.testing.assert_array_equal(colour.features.node_features, frame.colour)
    assert colour.features.edge_features.shape == (6, frame.colour.shape[1])
    graph = to_local_graph(colour.features, 0, frame.instance_ids, None, None)
    assert isinstance(graph, LocalGraph) and graph.node_features.shape == (3, frame.colour.shape[1])


def test_fused_rows_weigh_the_node_cosines_against_the_colour_cosines() -> None:
    frame = _frame()
    w = 0.7
    f = frame.features
    fused_nodes, fused_edges = fuse_node_colour(f.node_features, f.edge_features, frame.colour, w)
    fused = FrameFeatures(fused_nodes, fused_edges, f.object_features, f.boxes)
    nodes, colour = f.node_features, frame.colour
    np.testing.assert_allclose(np.linalg.norm(fused.node_features, axis=1), 1.0, atol=1e-5)
    expected = (1 - w) * nodes @ nodes.T + w * colour @ colour.T
    np.testing.assert_allclose(fused.node_features @ fused.node_features.T, expected, atol=1e-5)
    # Edges keep their cosines (zero columns beside them) and the node width, as a LocalGraph needs.
    assert fused.edge_features.shape[1] == fused.node_features.shape[1]
    edges = frame.features.edge_features
    np.testing.assert_allclose(fused.edge_features @ fused.edge_features.T, edges @ edges.T, atol=1e-5)
    to_local_graph(fused, 0, frame.instance_ids, None, None)
