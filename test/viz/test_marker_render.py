"""The offline top-down renderer of the map markers (csr_ros.viz.marker_render): each node's fill sits at the
projection of its room position (x right, y up), in its phase's colour (blended with its alpha over the
background) or red when moved, and nowhere else."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np

from csr_ros.core.local_graph import LocalGraph
from csr_ros.core.phase_map import PhaseMap, save_phase_map
from csr_ros.core.scene_graph import SceneGraph
from csr_ros.core.types import Phase
from csr_ros.viz.marker_render import (
    LEGEND_PX,
    TopDown,
    fill_bgr,
    main,
    markers_of_files,
    render_markers,
    view_of,
)
from csr_ros.viz.markers import (
    ARROW,
    CUBE,
    MOVED_COLOUR,
    PHASE_COLOURS,
    SPHERE,
    GraphNodes,
    MarkerSpec,
    Move,
    build_markers,
)

# Off the 1 m grid lines, so the background under each centre is plain.
WALK = [(0.5, 0.5, 0.4), (2.5, 0.5, 0.4), (0.5, 3.5, 0.9), (4.5, 1.5, 0.2)]
UNSHUFFLE = [(2.5, 2.3, 0.4), (4.5, 3.5, 0.6)]


def near(pixel: np.ndarray, colour: tuple[int, int, int]) -> bool:
    return bool(np.all(np.abs(pixel.astype(int) - colour) <= 1))


def graph(points: list) -> GraphNodes:
    n = len(points)
    return GraphNodes(
        np.arange(n), np.array(points), np.ones(n, bool), np.full(n, 0.3)
    )  # no edges under the fills


def test_the_projection_puts_plus_y_up_and_keeps_the_scale() -> None:
    view = TopDown(-1.0, -1.0, 3.0, 2.0, px_per_m=50.0, margin_px=10)
    assert (view.width, view.height) == (220, 170)
    assert view.px(-1.0, 2.0) == (10, 10)  # top left
    assert view.px(3.0, -1.0) == (210, 160)  # bottom right
    assert view.px(0.0, 1.0)[1] < view.px(0.0, 0.0)[1]  # +y goes up
    assert view.px(math.inf, -1e300) == (100_000, 100_000)  # clipped for OpenCV, not an overflow


def test_each_node_is_drawn_at_its_projected_position_in_its_colour_and_nowhere_else() -> None:
    moves = [Move(2, 1)]  # walkthrough node 2 moved to unshuffle node 1
    markers = build_markers({0: graph(WALK), 1: graph(UNSHUFFLE)}, moves).markers
    view = view_of(markers, px_per_m=60.0)
    image = render_markers(markers, view, legend=False)
    assert image.shape == (view.height, view.width, 3)
    expected = {0: PHASE_COLOURS[0], 1: PHASE_COLOURS[0], 3: PHASE_COLOURS[0]}
    for k, colour in expected.items():
        assert near(image[view.px(*WALK[k][:2])[::-1]], fill_bgr(colour)), k
    assert near(image[view.px(*UNSHUFFLE[0][:2])[::-1]], fill_bgr(PHASE_COLOURS[1]))
    # The moved pair is red at both places (the arrow, left to right, ends on the centres: beside them).
    for (x, y, _), away in ((WALK[2], -0.07), (UNSHUFFLE[1], 0.07)):
        assert near(image[view.px(x + away, y)[::-1]], fill_bgr(MOVED_COLOUR))
    # The arrow runs from the old place to the new one: red pixels half-way along it.
    (arrow,) = [m for m in markers if m.type == ARROW]
    assert arrow.points == (WALK[2], UNSHUFFLE[1])
    mid = view.px((WALK[2][0] + UNSHUFFLE[1][0]) / 2, (WALK[2][1] + UNSHUFFLE[1][1]) / 2)
    assert near(image[mid[::-1]], fill_bgr(MOVED_COLOUR[:3] + (1.0,)))

    # Without labels, lines and arrows, each fill colour lies only inside the nodes' squares of that colour.
    shapes = [m for m in markers if m.type in (CUBE, SPHERE)]
    image = render_markers(shapes, view, legend=False)
    for colour in (PHASE_COLOURS[0], PHASE_COLOURS[1], MOVED_COLOUR):
        mask = np.all(np.abs(image.astype(int) - fill_bgr(colour)) <= 1, axis=2)
        inside = np.zeros_like(mask)
        for m in shapes:
            if m.color == colour:
                col, row = view.px(*m.position[:2])
                half = int(round(m.scale[0] * view.px_per_m / 2))
                inside[row - half : row + half + 1, col - half : col + half + 1] = True
        assert mask.any() and not (mask & ~inside).any(), colour


def test_the_higher_object_covers_the_lower_as_seen_from_above() -> None:
    table = MarkerSpec("walkthrough/nodes", 0, CUBE, (1.1, 1.1, 0.4), (1.0, 1.0, 1.0), PHASE_COLOURS[0])
    cup = MarkerSpec("unshuffle/nodes", 1, SPHERE, (1.1, 1.1, 0.95), (0.1, 0.1, 0.1), PHASE_COLOURS[1])
    on_table = fill_bgr(PHASE_COLOURS[1], fill_bgr(PHASE_COLOURS[0]))
    for order in ([table, cup], [cup, table]):
        image = render_markers(order, view_of(order), legend=False)
        assert near(image[view_of(order).px(1.1, 1.1)[::-1]], on_table)


def test_hostile_markers_do_not_break_the_renderer() -> None:
    hostile = [
        MarkerSpec("a", 0, CUBE, (math.nan, 0.0, 0.0)),
        MarkerSpec("a", 1, SPHERE, (1.0, 1.0, 0.0), (math.inf, math.nan, -1.0)),
        MarkerSpec("a", 2, ARROW, points=((0.0, 0.0, 0.0), (math.nan, 1.0, 0.0))),
        MarkerSpec("a", 3, ARROW, points=((0.0, 0.0, 0.0),)),
        MarkerSpec("a", 4, 9, (1e9, 0.0, 0.0), text="far"),
    ]
    image = render_markers(hostile)
    assert image.ndim == 3 and image.shape[0] * image.shape[1] <= 2600 * 2600
    assert render_markers([]).shape[2] == 3


def _saved_graph(path: Path, phase: Phase, points: list) -> Path:
    n = len(points)
    graph = SceneGraph(4, 3, match_threshold=0.5)
    graph.update(LocalGraph(
        boxes=[[0, 0, 10, 10]] * n, node_features=np.eye(4)[:n], edge_features=np.ones((n * (n - 1), 4)),
        object_features=np.ones((n, 3)), step=0, positions=np.array(points), extents=np.full(n, 0.3),
        position_valid=np.ones(n, bool),
    ))  # fmt: skip
    phase_map = PhaseMap.create(phase)
    phase_map.scene_graph = graph
    return save_phase_map(path, phase_map)


def test_csr_markers_png_draws_saved_graphs_and_the_demos_change_report(tmp_path: Path) -> None:
    walk = _saved_graph(tmp_path / "w.npz", Phase.WALKTHROUGH, WALK[:3])
    unshuffle = _saved_graph(tmp_path / "u.npz", Phase.UNSHUFFLE, UNSHUFFLE)
    changes = tmp_path / "changes.json"
    changes.write_text(
        json.dumps({"matches": [{"walkthrough_node_id": 2, "unshuffle_node_id": 1, "moved": True}]})
    )
    out = tmp_path / "markers.png"
    args = ["--graph", str(walk), "--graph", str(unshuffle), "--changes", str(changes), "--out", str(out)]
    assert main(args) == 0
    markers = markers_of_files([walk, unshuffle], changes)
    image = cv2.imread(str(out))
    view = view_of(markers, px_per_m=100.0)
    assert image.shape[:2] == (view.height + LEGEND_PX, view.width)
    # Beside the centres, away from the edge lines and the arrow that start there.
    assert near(image[view.px(WALK[0][0] - 0.06, WALK[0][1] - 0.06)[::-1]], fill_bgr(PHASE_COLOURS[0]))
    assert near(image[view.px(WALK[2][0] - 0.06, WALK[2][1] + 0.06)[::-1]], fill_bgr(MOVED_COLOUR))
    assert main(["--graph", str(tmp_path / "missing.npz"), "--out", str(out)]) == 1
