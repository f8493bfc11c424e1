"""The map markers (csr_ros.viz.markers): a cube or sphere and a label per node at its position, the edges as
one line list per phase, moved pairs in red with an arrow; stable keys, so DELETE and DELETEALL keep a viewer
exact; hostile graphs are skipped, capped or refused."""

from __future__ import annotations

import math

import numpy as np
import pytest

from csr_ros.core.change_detection import ChangeReport, MatchedPair
from csr_ros.core.local_graph import LocalGraph
from csr_ros.core.scene_graph import SceneGraph
from csr_ros.viz.markers import (
    ARROW,
    CUBE,
    DELETE,
    DELETEALL,
    LINE_LIST,
    MOVED_COLOUR,
    PHASE_COLOURS,
    SPHERE,
    TEXT_VIEW_FACING,
    GraphNodes,
    MarkerConfig,
    Move,
    apply_markers,
    build_markers,
    marker_updates,
    moves_from_dict,
    moves_from_report,
    node_size,
)

W, U = 0, 1


def nodes(
    positions: list, valid: list | None = None, extents: list | None = None, edges: list = ()
) -> GraphNodes:
    n = len(positions)
    valid = np.ones(n, bool) if valid is None else valid
    extents = np.full(n, 0.2) if extents is None else extents
    edges = np.array(edges, np.int64).reshape(-1, 2)
    return GraphNodes(np.arange(n), np.array(positions, float).reshape(n, 3), valid, extents, edges)


def by_ns(markers: list) -> dict[str, dict[int, object]]:
    out: dict[str, dict[int, object]] = {}
    for m in markers:
        out.setdefault(m.ns, {})[m.id] = m
    return out


def test_a_shape_and_a_label_per_node_at_its_position_edges_once_moved_in_red_with_an_arrow() -> None:
    walk = nodes(
        [[1, 2, 0.5], [3, 1, 0.8], [0, 0, 0]], valid=[True, True, False], edges=[[0, 1], [1, 0], [0, 2]]
    )
    unsh = nodes([[1, 2, 0.5], [4, 4, 0.3]], extents=[0.0, 2.0], edges=[[1, 0]])
    result = build_markers({W: walk, U: unsh}, [Move(1, 1, (3.0, 1.0, 0.8), (4.0, 4.0, 0.3))])
    got = by_ns(result.markers)
    assert set(got["walkthrough/nodes"]) == {0, 1}  # node 2 has no position
    cube = got["walkthrough/nodes"][0]
    assert (cube.type, cube.position, cube.color) == (CUBE, (1.0, 2.0, 0.5), PHASE_COLOURS[W])
    assert cube.scale == pytest.approx((0.2 / math.sqrt(2),) * 3)
    assert (
        got["walkthrough/nodes"][1].color == MOVED_COLOUR and got["unshuffle/nodes"][1].color == MOVED_COLOUR
    )
    spheres = got["unshuffle/nodes"]
    assert {m.type for m in spheres.values()} == {SPHERE}
    assert spheres[0].scale[0] == MarkerConfig.default_size_m  # extent unknown
    assert spheres[1].scale[0] == MarkerConfig.max_size_m  # furniture is clipped
    labels = got["walkthrough/labels"]
    assert {i: m.text for i, m in labels.items()} == {0: "w0", 1: "w1"}
    assert (
        labels[0].type == TEXT_VIEW_FACING
        and labels[0].position[:2] == (1.0, 2.0)
        and labels[0].position[2] > 0.5
    )
    assert got["unshuffle/labels"][0].position[2] > labels[0].position[2]  # the phases' labels do not overlap
    (edges,) = got["walkthrough/edges"].values()  # (0, 1) and (1, 0) once; (0, 2) has an end without position
    assert edges.type == LINE_LIST and edges.points == ((1.0, 2.0, 0.5), (3.0, 1.0, 0.8))
    (arrow,) = got["moved/arrows"].values()
    assert (arrow.type, arrow.id, arrow.points) == (ARROW, 1, ((3.0, 1.0, 0.8), (4.0, 4.0, 0.3)))
    assert (result.skipped, result.dropped_nodes, result.dropped_edges) == (0, 0, 0)


def test_an_arrow_takes_the_graphs_positions_when_the_report_has_none() -> None:
    result = build_markers(
        {W: nodes([[1, 1, 0]]), U: nodes([[2, 2, 0]])}, [Move(0, 0), Move(0, 0), Move(5, 5)]
    )
    (arrow,) = by_ns(result.markers)["moved/arrows"].values()  # once per node; nodes 5 are not in the graphs
    assert arrow.points == ((1.0, 1.0, 0.0), (2.0, 2.0, 0.0))


def test_moves_from_the_demos_json() -> None:
    report = {"matches": [
        {"walkthrough_node_id": 3, "unshuffle_node_id": 4, "moved": True, "positions_valid": True,
         "walkthrough_position": {"x": 1, "y": 2, "z": 3}, "unshuffle_position": {"x": 4, "y": 5, "z": None}},
        {"walkthrough_node_id": 1, "unshuffle_node_id": 1, "moved": False},
    ]}  # fmt: skip
    assert moves_from_dict(report) == [Move(3, 4, (1.0, 2.0, 3.0), None)]  # NaN was written as null


def test_moves_from_a_core_change_report() -> None:
    pairs = [
        MatchedPair(1, 2, 0.9, 0.5, True, walkthrough_position=np.array([1.0, 2.0, 3.0])),
        MatchedPair(0, 0, 0.9, 0.9, False),
    ]
    assert moves_from_report(ChangeReport(matches=pairs)) == [Move(1, 2, (1.0, 2.0, 3.0), None)]


def test_hostile_graphs_are_skipped_capped_or_refused() -> None:
    bad = nodes([[math.nan, 0, 0], [math.inf, 1, 1], [1e30, 0, 0], [1, 1, 1]])
    result = build_markers({W: bad})
    assert set(by_ns(result.markers)["walkthrough/nodes"]) == {3} and result.skipped == 3
    far_id = GraphNodes([2**32 - 1], [[1, 1, 1]], [True], [0.1])
    assert build_markers({W: far_id}).skipped == 1  # Marker.id is an int32
    big = nodes(
        np.random.default_rng(0).uniform(0, 5, (500, 3)).tolist(), edges=[[i, i + 1] for i in range(499)]
    )
    capped = build_markers({W: big, U: big}, [Move(499, 499)], MarkerConfig(max_markers=101, max_edges=10))
    assert len(capped.markers) <= 101 and capped.dropped_nodes == 1000 - 2 * 24 and capped.dropped_edges > 0
    assert 499 in by_ns(capped.markers)["walkthrough/nodes"]  # moved nodes are kept first
    flood = [Move(i, i, (0.0, 0.0, 0.0), (1.0, 1.0, 0.0)) for i in range(1000)]  # a hostile report
    flooded = build_markers({W: big}, flood, MarkerConfig(max_markers=100))
    assert flooded.dropped_arrows == 1000 - 25 and len(by_ns(flooded.markers)["walkthrough/nodes"]) > 30
    assert len(by_ns(capped.markers)["walkthrough/edges"][0].points) <= 20
    for kw, match in (
        ({"positions": np.zeros((2, 2))}, "positions has shape"),
        ({"valid": np.ones(3, bool)}, "valid has shape"),
        ({"edges": np.zeros((2, 3))}, "edges has shape"),
        ({"ids": np.zeros(2)}, "not unique"),
        ({"ids": np.zeros((2, 1))}, "1-d"),
    ):
        args = {
            "ids": np.arange(2),
            "positions": np.zeros((2, 3)),
            "valid": np.ones(2, bool),
            "extents": np.ones(2),
        }
        with pytest.raises(ValueError, match=match):
            GraphNodes(**{**args, **kw})
    assert build_markers({W: GraphNodes([], [], [], [])}).markers == []
    with pytest.raises(ValueError, match="max_markers"):
        MarkerConfig(max_markers=0)
    assert node_size(math.nan, MarkerConfig()) == MarkerConfig.default_size_m


def test_updates_replace_by_key_delete_what_went_and_start_an_episode_with_deleteall() -> None:
    first = build_markers({W: nodes([[0, 0, 0], [1, 1, 0]])}, [Move(1, 0, (1, 1, 0), (2, 2, 0))]).markers
    second = build_markers({W: nodes([[0, 0, 0], [1, 1, 0]]), U: nodes([[2, 2, 0]])}).markers
    viewer: dict = {}
    apply_markers(viewer, marker_updates(first, set(), restart=True))
    assert set(viewer) == {m.key for m in first}
    updates = marker_updates(second, set(viewer), restart=False)
    # The moved colour and arrow of the first report went (no report now): the arrow is deleted, the rest
    # replaced in place.
    assert [(m.ns, m.id) for m in updates if m.action == DELETE] == [("moved/arrows", 1)]
    apply_markers(viewer, updates)
    assert viewer == {m.key: m for m in second}
    restart = marker_updates(first, set(viewer), restart=True)
    assert restart[0].action == DELETEALL and restart[0].ns == ""
    apply_markers(viewer, restart)
    assert viewer == {m.key: m for m in first}


def test_from_a_core_scene_graph() -> None:
    graph = SceneGraph(4, 3, match_threshold=0.5)
    n = 3
    graph.update(LocalGraph(
        boxes=[[0, 0, 10, 10]] * n, node_features=np.eye(4)[:n], edge_features=np.ones((n * (n - 1), 4)),
        object_features=np.ones((n, 3)), step=0, positions=np.array([[1, 2, 0.5], [2, 3, 1], [0, 0, 0]]),
        extents=np.array([0.3, 0.4, 0.0]), position_valid=np.array([True, True, False]),
    ))  # fmt: skip
    got = GraphNodes.from_scene_graph(graph)
    assert got.ids.tolist() == [0, 1, 2] and got.valid.tolist() == [True, True, False]
    assert len(got.edges) == n * (n - 1)
    markers = by_ns(build_markers({W: got}).markers)
    assert {i: m.position for i, m in markers["walkthrough/nodes"].items()} == {0: (1, 2, 0.5), 1: (2, 3, 1)}
