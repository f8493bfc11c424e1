"""3D-grounded CSR in the core: M_CSR gated by distance, robust node positions, views and their persistence,
geometric change detection (displacement, gone/appeared with visibility), and 3D plan goals."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from csr_ros.core.change_detection import (
    EVIDENCE_DISPLACED,
    EVIDENCE_GONE_APPEARED,
    EVIDENCE_SCENE_FEATURE,
    ChangeGeometry,
    detect_changes,
)
from csr_ros.core.geometry import CameraView, Intrinsics
from csr_ros.core.local_graph import LocalGraph
from csr_ros.core.matching import GeometricMatching
from csr_ros.core.merging import POSITION_WINDOW
from csr_ros.core.persistence import load_graphs, save_graphs
from csr_ros.core.phase_map import MapConfig, PhaseMap
from csr_ros.core.planner import plan_rearrangement
from csr_ros.core.scene_graph import SceneGraph
from csr_ros.core.scene_graph_arrays import graphs_equal
from csr_ros.core.state_graph import StateGraph
from csr_ros.core.types import AgentPose, Phase

L, LO = 4, 3
K = Intrinsics(112.0, 112.0, 112.0, 112.0, 224, 224)
GEOMETRY = GeometricMatching(match_threshold=0.3, distance_weight=0.5, gate_m=0.25, gate_extent_factor=0.5)


def unit(*v: float) -> np.ndarray:
    x = np.asarray(v, np.float64)
    return x / np.linalg.norm(x)


def frame(step: int, features: list, positions: list | None, obj: list | None = None,
          extents: list | None = None, view: CameraView | None = None) -> LocalGraph:  # fmt: skip
    n = len(features)
    nf = np.array(features, np.float64).reshape(n, L)
    of = np.array(obj if obj is not None else [[1.0, 0.0, 0.0]] * n, np.float64).reshape(n, LO)
    grounding = {}
    if positions is not None:
        valid = np.array([p is not None for p in positions], bool)
        grounding = dict(
            positions=np.array([p if p is not None else (0, 0, 0) for p in positions], np.float64).reshape(
                n, 3
            ),
            extents=np.array(extents if extents is not None else [0.1] * n, np.float64),
            position_valid=valid,
        )
    return LocalGraph(np.tile([0, 0, 10, 10.0], (n, 1)), nf, np.ones((n * (n - 1), L)), of, step,
                      view=view, **grounding)  # fmt: skip


A = unit(1, 0, 0, 0)
A2 = unit(1, 0.05, 0, 0)  # a look-alike of A


# ---------------------------------------------------------------------------------------- M_CSR
def test_a_look_alike_far_away_is_a_new_node_with_geometry_and_merged_without() -> None:
    for geometry, nodes in ((GEOMETRY, 2), (None, 1)):
        g = SceneGraph(L, LO, 0.5, "ema", geometry)
        g.update(frame(0, [A], [(0.0, 0.0, 0.5)]))
        result = g.update(frame(1, [A2], [(3.0, 0.0, 0.5)]))  # 3 m away: refused by the 0.25 m gate
        assert g.num_nodes == nodes, geometry
        assert result.assignment.tolist() == ([1] if geometry else [0])


def test_within_the_gate_a_weaker_appearance_match_is_accepted() -> None:
    g = SceneGraph(L, LO, 0.9, "ema", GEOMETRY)  # appearance alone would need cosine > 0.9
    g.update(frame(0, [A], [(1.0, 1.0, 0.5)]))
    seen_again = unit(1, 0.8, 0, 0)  # cosine 0.78 with A
    assert g.update(frame(1, [seen_again], [(1.05, 1.0, 0.5)])).assignment.tolist() == [0]
    assert g.num_nodes == 1


def test_the_gate_grows_with_the_extent_of_large_objects() -> None:
    g = SceneGraph(L, LO, 0.5, "ema", GEOMETRY)
    g.update(frame(0, [A], [(0.0, 0.0, 0.5)], extents=[2.0]))  # a table: gate max(0.25, 0.5 * 2) = 1 m
    assert g.update(frame(1, [A], [(0.8, 0.0, 0.5)], extents=[2.0])).assignment.tolist() == [0]


def test_a_partial_view_of_a_large_object_matches_in_the_wide_gate_only_when_it_looks_the_same() -> None:
    def second_view(feature: np.ndarray, geometry: GeometricMatching) -> list[int]:
        g = SceneGraph(L, LO, 0.5, "ema", geometry)
        g.update(frame(0, [A], [(0.0, 0.0, 0.5)], extents=[2.0]))  # a counter, seen whole
        # part of it, 0.8 m from the whole's centre: beyond the gate of the smaller extent, max(0.25, 0.25)
        return g.update(frame(1, [feature], [(0.8, 0.0, 0.5)], extents=[0.5])).assignment.tolist()

    assert GEOMETRY.wide_gate_extent_factor == 0.75 and GEOMETRY.wide_match_threshold == 0.7
    assert second_view(A2, GEOMETRY) == [0]  # within 0.75 * 2 m of the larger extent, cosine 0.999
    cup = unit(1, 1.5, 0, 0)  # cosine 0.55 with the counter: something else standing on it
    assert second_view(cup, GEOMETRY) == [1]
    assert second_view(A2, replace(GEOMETRY, wide_gate_extent_factor=0.0)) == [1]  # off
    assert second_view(A2, replace(GEOMETRY, wide_min_extent_m=2.5)) == [1]  # for larger objects only
    with pytest.raises(ValueError, match="wide_match_threshold"):
        GeometricMatching(wide_match_threshold=2.0)
    with pytest.raises(ValueError, match="wide_gate_extent_factor"):
        GeometricMatching(wide_gate_extent_factor=-1.0)


def test_a_small_object_on_a_large_one_stays_out_of_the_wide_gate_even_when_it_looks_the_same() -> None:
    def second_view(extent: float, geometry: GeometricMatching) -> list[int]:
        g = SceneGraph(L, LO, 0.5, "ema", geometry)
        g.update(frame(0, [A], [(0.0, 0.0, 0.5)], extents=[2.0]))  # a counter
        # a box 0.8 m from its centre that looks like it (a learned box on a cup can): cosine 0.999
        return g.update(frame(1, [A2], [(0.8, 0.0, 0.5)], extents=[extent])).assignment.tolist()

    assert GEOMETRY.wide_min_smaller_extent_m == 0.3
    assert second_view(0.15, GEOMETRY) == [1]  # cup-sized: a new node
    assert second_view(0.3, GEOMETRY) == [0]  # a part of the counter
    assert second_view(0.15, replace(GEOMETRY, wide_min_smaller_extent_m=0.0)) == [0]  # the rule before
    with pytest.raises(ValueError, match="wide_min_smaller_extent_m"):
        GeometricMatching(wide_min_smaller_extent_m=float("inf"))


def test_nodes_without_positions_fall_back_to_appearance() -> None:
    g = SceneGraph(L, LO, 0.5, "ema", GEOMETRY)
    g.update(frame(0, [A], [None]))
    assert g.update(frame(1, [A2], [(9.0, 0.0, 0.0)])).assignment.tolist() == [0]
    assert g.position_valid.tolist() == [True]  # the first valid observation gives the position


def test_node_position_is_the_median_of_its_recent_observations() -> None:
    g = SceneGraph(L, LO, 0.5, "ema", None)  # appearance matching: every frame merges into node 0
    xs = [1.0, 1.02, 0.98, 5.0, 1.01]  # one stray depth reading at 5 m
    for k, x in enumerate(xs):
        g.update(frame(k, [A], [(x, 0.0, 0.0)]))
    assert g.positions[0][0] == pytest.approx(1.01)
    for k in range(POSITION_WINDOW + 3):  # the window keeps the latest observations only
        g.update(frame(10 + k, [A], [(2.0, 0.0, 0.0)]))
    assert g.positions[0][0] == pytest.approx(2.0)
    assert g.node(0).position_valid and g.node(0).extent == pytest.approx(0.1)


def test_grounded_graph_with_views_persists_exactly(tmp_path) -> None:
    view = CameraView(np.eye(4), K, np.full((8, 8), 2.5, np.float32))
    pm = PhaseMap.create(Phase.WALKTHROUGH, MapConfig(match_threshold=0.5))
    pm.add_frame(frame(0, [A, unit(0, 1, 0, 0)], [(0, 0, 1), None], view=view), AgentPose(0, 0, 0, 0))
    pm.add_frame(LocalGraph.empty(1, L, LO), AgentPose(0, 0, 90, 0))
    g = pm.scene_graph
    assert len(g.views) == 1 and g.geometry == MapConfig().geometry()
    path = save_graphs(tmp_path / "g.npz", g)
    back = load_graphs(path).scene_graph
    assert graphs_equal(g, back) and back.geometry == g.geometry
    assert np.array_equal(back.views[0].depth, view.depth) and np.array_equal(back.views[0].pose, view.pose)
    with pytest.raises(ValueError, match="differs"):
        g.add_view(CameraView(np.eye(4), K, np.zeros((4, 4), np.float32)))
    with pytest.raises(ValueError, match="exceeds"):
        SceneGraph(L, LO).add_view(CameraView(np.eye(4), K, np.zeros((65, 65), np.float32)))


def test_version_1_graph_files_still_load_without_positions() -> None:
    g = SceneGraph(L, LO)
    g.update(frame(0, [A], None))
    meta, arrays = g.to_arrays()
    meta["format_version"] = 1
    meta.pop("geometry"), meta.pop("num_views")
    old = {k: v for k, v in arrays.items() if not k.startswith(("view_", "node_position", "node_extent"))}
    back = SceneGraph.from_arrays(meta, old)
    assert back.num_nodes == 1 and not back.position_valid.any() and back.views == []


def test_graph_files_before_the_wide_gate_load_with_its_defaults_and_crafted_gates_are_refused() -> None:
    g = SceneGraph(L, LO, 0.5, "ema", GEOMETRY)
    g.update(frame(0, [A], [(1.0, 2.0, 3.0)]))
    meta, arrays = g.to_arrays()
    old = {k: v for k, v in meta["geometry"].items() if not k.startswith("wide_")}
    back = SceneGraph.from_arrays(dict(meta, geometry=old), arrays)
    wide = (
        "wide_gate_extent_factor",
        "wide_match_threshold",
        "wide_min_extent_m",
        "wide_min_smaller_extent_m",
    )
    assert back.geometry == replace(GEOMETRY, **{k: getattr(GeometricMatching(), k) for k in wide})
    for crafted in ({"wide_match_threshold": 5.0}, {"wide_min_extent_m": float("nan")},
                    {"wide_gate_extent_factor": -1.0}):  # fmt: skip
        with pytest.raises(ValueError, match="wide_"):
            SceneGraph.from_arrays(dict(meta, geometry={**meta["geometry"], **crafted}), arrays)


def test_crafted_grounding_arrays_are_refused() -> None:
    g = SceneGraph(L, LO)
    g.update(frame(0, [A], [(1.0, 2.0, 3.0)]))
    meta, arrays = g.to_arrays()
    bad = dict(arrays, node_position_valid=np.array([False]))
    with pytest.raises(ValueError, match="exactly where"):
        SceneGraph.from_arrays(meta, bad)
    with pytest.raises(ValueError, match="1e6"):
        SceneGraph.from_arrays(meta, dict(arrays, node_positions=np.array([[1e9, 0.0, 0.0]])))
    with pytest.raises(ValueError, match="num_views"):
        SceneGraph.from_arrays(dict(meta, num_views=10**9), arrays)


# ---------------------------------------------------------------------------------------- change detection
def graph_of(
    objects: list[tuple[np.ndarray, tuple | None, float]],
    views: list[CameraView] = (),
    scene: list[int] | None = None,
) -> SceneGraph:
    """A graph with one node per (object feature, position, extent); node k has scene feature k (or scene[k]),
    so node k of two graphs share one."""
    g = SceneGraph(L, LO, 0.5, "ema", GEOMETRY)
    keys = scene if scene is not None else range(len(objects))
    feats = [unit(1, k, k * k, 0) for k in keys]  # distinct scene features: no merging
    g.update(frame(0, feats, [o[1] for o in objects], obj=[o[0] for o in objects],
                   extents=[o[2] for o in objects]), assignment=np.full(len(objects), -1))  # fmt: skip
    for v in views:
        g.add_view(v)
    return g


def view_towards(target: np.ndarray, depth_m: float, occluded: bool = False) -> CameraView:
    """A camera 2 m from target along -x, looking at it, seeing a wall at depth_m (or something at 0.5 m)."""
    t = np.eye(4)
    t[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    t[:3, 3] = target - np.array([2.0, 0.0, 0.0])
    return CameraView(t, K, np.full((8, 8), 0.5 if occluded else depth_m, np.float32))


CUP, BOOK, TABLE = unit(1, 0, 0), unit(0, 1, 0), unit(0, 0, 1)
# The rule's mechanics at a wide gate and fixed thresholds (the shipped ones are calibrated on val:
# docs/results.md)
GEO = ChangeGeometry(
    min_place_views=1, gate_m=0.5, in_place_scene_threshold=0.55, min_occupier_observations=2,
    in_place_threshold=0.9, free_margin_m=0.05, min_free_fraction=0.15,
)  # fmt: skip


def test_a_small_move_on_the_same_receptacle_is_displaced() -> None:
    w = graph_of([(CUP, (1.0, 1.0, 0.8), 0.1), (TABLE, (1.0, 1.3, 0.4), 1.5)])
    u = graph_of([(CUP, (1.0, 1.4, 0.8), 0.1), (TABLE, (1.1, 1.3, 0.4), 1.5)])
    report = detect_changes(w, u, 0.4, 0.8, geometry=GEO)
    assert report.method == "geometric"
    moved = report.moved
    assert [(m.walkthrough_node, m.unshuffle_node, m.evidence) for m in moved] == [(0, 0, EVIDENCE_DISPLACED)]
    assert moved[0].displacement == pytest.approx(0.4)
    assert not report.matches[1].moved  # the table's 10 cm spread is under its extent-grown moved distance


def test_an_object_that_went_far_is_gone_and_appeared_when_both_places_were_seen() -> None:
    old, new = np.array([1.0, 1.0, 0.8]), np.array([4.0, 3.0, 0.9])
    w = graph_of([(CUP, tuple(old), 0.1), (BOOK, (2.0, 0.0, 0.8), 0.2)], [view_towards(new, 2.5)])
    u = graph_of([(CUP, tuple(new), 0.1), (BOOK, (2.0, 0.0, 0.8), 0.2)], [view_towards(old, 2.5)])
    report = detect_changes(w, u, 0.4, 0.8, geometry=GEO)
    moved = report.moved
    assert [(m.walkthrough_node, m.unshuffle_node, m.evidence) for m in moved] == [
        (0, 0, EVIDENCE_GONE_APPEARED)
    ]
    assert moved[0].walkthrough_place_views == 1 and moved[0].unshuffle_place_views == 1
    assert moved[0].walkthrough_free_views == 1 and moved[0].unshuffle_free_views == 1  # the wall behind
    np.testing.assert_allclose(moved[0].walkthrough_position, old)
    np.testing.assert_allclose(moved[0].unshuffle_position, new)
    assert report.gone == [] and report.appeared == []


def test_an_occluded_old_place_is_not_evidence_that_the_object_went() -> None:
    old, new = np.array([1.0, 1.0, 0.8]), np.array([4.0, 3.0, 0.9])
    w = graph_of([(CUP, tuple(old), 0.1)], [view_towards(new, 2.5)])
    u = graph_of([(CUP, tuple(new), 0.1)], [view_towards(old, 2.5, occluded=True)])
    report = detect_changes(w, u, 0.4, 0.8, geometry=GEO)
    # The cup's new place was seen empty in the walkthrough, so it appeared; nothing says it left the old one.
    assert report.moved == [] and report.gone == [] and report.appeared == [0]
    assert report.unmatched_walkthrough == [0] and report.unmatched_unshuffle == [0]


def test_an_object_the_other_phase_missed_is_not_gone_while_its_place_reads_at_its_surface() -> None:
    # The unshuffle's detector missed the cup, but its views read depth at the cup's surface (2 m from the
    # camera, where the cup stands), not beyond it: the place is occupied, whatever the detector saw.
    here = np.array([1.0, 1.0, 0.8])
    w = graph_of([(CUP, tuple(here), 0.1)])
    u = graph_of([(BOOK, (4.0, 3.0, 0.9), 0.2)], [view_towards(here, 1.98), view_towards(here, 2.01)])
    assert detect_changes(w, u, 0.4, 0.8, geometry=GEO).gone == []
    seen_is_enough = detect_changes(w, u, 0.4, 0.8, geometry=replace(GEO, min_free_fraction=0.0))
    assert seen_is_enough.gone == [0]
    # one view of three through the place: a third of them free, gone at min_free_fraction 0.3, not 0.4
    u.add_view(view_towards(here, 2.5))
    assert detect_changes(w, u, 0.4, 0.8, geometry=replace(GEO, min_free_fraction=0.3)).gone == [0]
    assert detect_changes(w, u, 0.4, 0.8, geometry=replace(GEO, min_free_fraction=0.4)).gone == []
    with pytest.raises(ValueError, match="min_free_fraction"):
        ChangeGeometry(min_free_fraction=1.5)


def test_a_large_object_whose_far_side_reads_beyond_its_centre_is_not_gone() -> None:
    # A 0.6 m object the unshuffle missed: its views read 0.2 m beyond its centre (its far side, past a thin
    # front), free space at a 5 cm margin, but not once the margin grows by half the extent.
    here = np.array([1.0, 1.0, 0.8])
    w = graph_of([(CUP, tuple(here), 0.6)])
    u = graph_of([(BOOK, (4.0, 3.0, 0.9), 0.2)], [view_towards(here, 2.2), view_towards(here, 2.2)])
    assert detect_changes(w, u, 0.4, 0.8, geometry=GEO).gone == [0]
    assert detect_changes(w, u, 0.4, 0.8, geometry=replace(GEO, free_extent_factor=0.5)).gone == []
    # a small object 0.2 m off a wall behind it still left: 0.05 + 0.5 * 0.1 = 0.1 m < 0.2 m
    w_small = graph_of([(CUP, tuple(here), 0.1)])
    assert detect_changes(w_small, u, 0.4, 0.8, geometry=replace(GEO, free_extent_factor=0.5)).gone == [0]
    with pytest.raises(ValueError, match="free_extent_factor"):
        ChangeGeometry(free_extent_factor=-0.1)


def test_a_one_view_look_alike_at_the_old_place_does_not_hide_that_the_object_left() -> None:
    old, new = np.array([1.0, 1.0, 0.8]), np.array([4.0, 3.0, 0.9])
    ghost = unit(1, 0.75, 0)  # a spurious detection near the old place: object cosine 0.8 with the cup
    w = graph_of([(CUP, tuple(old), 0.1)], [view_towards(new, 2.5)])
    near_old = tuple(old + [0.0, 0.3, 0.0])
    u = graph_of([(CUP, tuple(new), 0.1), (ghost, near_old, 0.1)], [view_towards(old, 2.5)])
    rule = replace(GEO, gone_clear_fraction=math.inf)  # however often the place was seen empty
    held = detect_changes(w, u, 0.4, 0.8, geometry=replace(rule, min_occupier_observations=1))
    assert held.moved == [] and held.gone == []  # any look-alike, even seen once, keeps the place occupied
    report = detect_changes(w, u, 0.4, 0.8, geometry=rule)  # GEO: occupiers must be seen twice or more
    assert [(m.walkthrough_node, m.unshuffle_node, m.evidence) for m in report.moved] == [
        (0, 0, EVIDENCE_GONE_APPEARED)
    ]
    with pytest.raises(ValueError, match="min_occupier_observations"):
        ChangeGeometry(min_occupier_observations=-1)


def test_a_look_alike_beside_a_place_seen_empty_again_and_again_does_not_keep_it_occupied() -> None:
    old, new = np.array([1.0, 1.0, 0.8]), np.array([4.0, 3.0, 0.9])
    neighbour = unit(1, 0.75, 0)  # another object 0.2 m from the old place: object cosine 0.8 with the cup
    free, blocked = view_towards(old, 2.5), view_towards(old, 1.98)  # the wall behind, or the cup's surface
    w = graph_of([(CUP, tuple(old), 0.1)], [view_towards(new, 2.5)])
    u = graph_of(
        [(CUP, tuple(new), 0.1), (neighbour, tuple(old + [0.0, 0.2, 0.0]), 0.1)], [free, free, blocked]
    )
    rule = replace(GEO, min_occupier_observations=1, gone_clear_fraction=math.inf)
    assert detect_changes(w, u, 0.4, 0.8, geometry=rule).moved == []  # inf: a look-alike always holds
    # two of the three views saw the old place free: enough at 0.6, not at 0.7
    report = detect_changes(w, u, 0.4, 0.8, geometry=replace(rule, gone_clear_fraction=0.6))
    assert [(m.walkthrough_node, m.unshuffle_node, m.evidence) for m in report.moved] == [
        (0, 0, EVIDENCE_GONE_APPEARED)
    ]
    assert report.moved[0].walkthrough_place_views == 3 and report.moved[0].walkthrough_free_views == 2
    assert detect_changes(w, u, 0.4, 0.8, geometry=replace(rule, gone_clear_fraction=0.7)).moved == []
    assert detect_changes(w, u, 0.4, 0.8, geometry=replace(rule, appeared_clear_fraction=0.6)).moved == []
    # the same the other way round: a look-alike beside the cup's new place, in the walkthrough
    w = graph_of([(CUP, tuple(old), 0.1), (neighbour, tuple(new + [0.0, 0.2, 0.0]), 0.1)],
                 [view_towards(new, 3.5), view_towards(new, 3.5), view_towards(new, 1.98)])  # fmt: skip
    u = graph_of([(CUP, tuple(new), 0.1)], [view_towards(old, 2.5)])
    assert detect_changes(w, u, 0.4, 0.8, geometry=replace(rule, gone_clear_fraction=0.6)).moved == []
    assert len(detect_changes(w, u, 0.4, 0.8, geometry=replace(rule, appeared_clear_fraction=0.6)).moved) == 1
    for name in ("gone_clear_fraction", "appeared_clear_fraction"):
        for bad in (-0.1, math.nan, True, "1"):
            with pytest.raises(ValueError, match=name):
                ChangeGeometry(**{name: bad})


def test_pickup_references_are_the_moved_objects_walkthrough_object_features() -> None:
    from csr_ros.pipeline import pickup_references

    w = graph_of([(CUP, (1.0, 1.0, 0.8), 0.1), (2.0 * BOOK, (2.0, 0.0, 0.8), 0.2)])
    refs = pickup_references([(0, 7), (1, 3), (9, 4), (-1, 5)], w)  # node 9 and -1: not in the graph
    assert sorted(refs) == [3, 7]
    np.testing.assert_allclose(refs[7], w.object_features[0] / np.linalg.norm(w.object_features[0]))
    np.testing.assert_allclose(np.linalg.norm(refs[3]), 1.0)
    assert pickup_references([(0, 7)], None) == {}


def test_a_one_view_node_pairs_only_with_what_the_well_seen_leave() -> None:
    old, new, other = np.array([1.0, 1.0, 0.8]), np.array([4.0, 3.0, 0.9]), np.array([3.0, -2.0, 0.8])
    w = graph_of([(CUP, tuple(old), 0.1)], [view_towards(new, 2.5), view_towards(other, 2.5)])
    cup_again = unit(1, 0.3, 0)  # the cup in the unshuffle: cosine 0.96
    one_view = unit(1, 0.1, 0)  # a box on no object there, seen once: cosine 0.995, a hair above
    u = graph_of([(cup_again, tuple(new), 0.1), (one_view, tuple(other), 0.1)], [view_towards(old, 2.5)])
    for g, node, position, feature in ((w, 0, old, CUP), (u, 0, new, cup_again)):  # both cups seen twice
        g.update(frame(1, [unit(1, 0, 0, 0)], [tuple(position)], obj=[feature]), assignment=np.array([node]))
    assert (w.observation_counts[0], u.observation_counts.tolist()) == (2, [2, 1])
    at_once = detect_changes(w, u, 0.4, 0.8, geometry=replace(GEO, pair_min_observations=1))
    assert [(m.walkthrough_node, m.unshuffle_node) for m in at_once.moved] == [(0, 1)]
    well_seen_first = detect_changes(w, u, 0.4, 0.8, geometry=replace(GEO, pair_min_observations=2))
    assert [(m.walkthrough_node, m.unshuffle_node) for m in well_seen_first.moved] == [(0, 0)]
    assert well_seen_first.appeared == [1]
    # a walkthrough node seen once takes part in the second round only, with all that the first left
    w_once = graph_of([(CUP, tuple(old), 0.1)], [view_towards(new, 2.5), view_towards(other, 2.5)])
    late = detect_changes(w_once, u, 0.4, 0.8, geometry=replace(GEO, pair_min_observations=2))
    assert [(m.walkthrough_node, m.unshuffle_node) for m in late.moved] == [(0, 1)]
    with pytest.raises(ValueError, match="pair_min_observations"):
        ChangeGeometry(pair_min_observations=-1)


def test_furniture_and_unseen_places_are_never_called_moved() -> None:
    w = graph_of([(TABLE, (1.0, 1.0, 0.4), 2.0)], [view_towards(np.array([5.0, 5.0, 0.4]), 2.5)])
    u = graph_of([(TABLE, (5.0, 5.0, 0.4), 2.0)], [view_towards(np.array([1.0, 1.0, 0.4]), 2.5)])
    assert detect_changes(w, u, 0.4, 0.8, geometry=GEO).moved == []


def test_without_positions_the_scene_feature_rule_decides() -> None:
    w, u = SceneGraph(L, LO), SceneGraph(L, LO)
    w.update(frame(0, [A], None, obj=[CUP]))
    u.update(frame(0, [unit(0, 1, 0, 0)], None, obj=[CUP]))
    report = detect_changes(w, u, 0.4, 0.8, geometry=GEO)
    assert report.method == EVIDENCE_SCENE_FEATURE
    assert [m.evidence for m in report.moved] == [EVIDENCE_SCENE_FEATURE]


def test_an_oracle_matching_is_decided_by_displacement() -> None:
    w = graph_of([(CUP, (1.0, 1.0, 0.8), 0.1), (BOOK, (2.0, 0.0, 0.8), 0.2)])
    u = graph_of([(BOOK, (2.0, 0.02, 0.8), 0.2), (CUP, (3.0, 1.0, 0.8), 0.1)])
    report = detect_changes(w, u, 0.4, 0.8, object_matching=np.array([1, 0]), geometry=GEO)
    assert [(m.walkthrough_node, m.unshuffle_node, m.moved) for m in report.matches] == [
        (0, 1, True), (1, 0, False),
    ]  # fmt: skip


# ---------------------------------------------------------------------------------------- plan goals
def test_plan_goals_are_the_states_within_reach_of_the_3d_position() -> None:
    sg = StateGraph()
    far = sg.add_observation(AgentPose(0.0, 0.0, 0.0, 0.0), [0], Phase.UNSHUFFLE)
    sg.add_observation(AgentPose(0.0, 0.0, 0.0, 0.0), [0], Phase.WALKTHROUGH, previous_state=far)
    a = sg.add_observation(AgentPose(0.25, 0.0, 0.0, 0.0), [], Phase.UNSHUFFLE, "MoveAhead", True, far)
    near = sg.add_observation(AgentPose(0.5, 0.0, 0.0, 0.0), [0], Phase.UNSHUFFLE, "MoveAhead", True, a)
    object_at = {0: np.array([2.0, 0.0, 0.8])}  # 2 m from the start state, 1.5 m from `near`
    without = plan_rearrangement(sg, [(0, 0)])
    with_3d = plan_rearrangement(sg, [(0, 0)], pickup_positions=object_at)
    assert without.objects[0].pickup_state == far
    assert with_3d.objects[0].pickup_state == near
    np.testing.assert_allclose(with_3d.objects[0].pickup_position, object_at[0])
    with pytest.raises(ValueError, match="reach_m"):
        plan_rearrangement(sg, [(0, 0)], reach_m=0.0)


def test_look_alikes_that_swapped_places_are_two_moves_not_two_objects_in_place() -> None:
    # Two mugs the object encoder can hardly tell apart (cosine 0.95) swap places; scene features differ.
    mug_a, mug_b = unit(1, 0.2, 0), unit(1, -0.1, 0.1)
    here, there = np.array([1.0, 1.0, 0.8]), np.array([3.0, 1.0, 0.8])

    def graph(
        objects: list[tuple[np.ndarray, np.ndarray, np.ndarray]], views: list[CameraView]
    ) -> SceneGraph:
        g = SceneGraph(L, LO, 0.5, "ema", GEOMETRY)
        local = frame(0, [o[1] for o in objects], [tuple(o[2]) for o in objects], obj=[o[0] for o in objects],
                      extents=[0.1] * len(objects))  # fmt: skip
        g.update(local, assignment=np.full(len(objects), -1))
        for v in views:
            g.add_view(v)
        return g

    scene_a, scene_b = unit(1, 0, 0, 0), unit(0, 1, 0, 0)
    views = [view_towards(here, 2.5), view_towards(there, 2.5)]
    w = graph([(mug_a, scene_a, here), (mug_b, scene_b, there)], views)
    u = graph([(mug_b, scene_b, here), (mug_a, scene_a, there)], views)
    rule = ChangeGeometry(min_place_views=1, occupied_threshold=0.99, pair_threshold=0.9)
    report = detect_changes(w, u, 0.4, 0.8, geometry=rule)
    assert sorted((m.walkthrough_node, m.unshuffle_node, m.evidence) for m in report.moved) == [
        (0, 1, EVIDENCE_GONE_APPEARED), (1, 0, EVIDENCE_GONE_APPEARED),
    ]  # fmt: skip
    # Without the scene-feature check the look-alikes are taken for the same objects, in place.
    blind = detect_changes(w, u, 0.4, 0.8, geometry=replace(rule, in_place_scene_threshold=-1.0))
    assert blind.moved == []


def test_a_look_alike_that_stood_beside_a_moved_object_neither_matches_it_nor_holds_its_place() -> None:
    # Mug a left for another table; mug b, which looks the same and stood 0.2 m beside it (both in one
    # walkthrough frame: two objects), stayed, and the unshuffle map split b into two nodes. Without claims
    # a's walkthrough node matches b's spare node in place, or b keeps a's place occupied: nothing moved.
    mug_a, mug_b = unit(1, 0.2, 0), unit(1, 0.15, 0.05)  # object cosine 0.99
    here, beside, there = np.array([1.0, 1.0, 0.8]), np.array([1.0, 1.2, 0.8]), np.array([4.0, 3.0, 0.9])
    scene = unit(1, 0, 0, 0)

    def graph(frames: list[list[tuple[np.ndarray, np.ndarray]]], views: list[CameraView]) -> SceneGraph:
        g = SceneGraph(L, LO, 0.5, "ema", GEOMETRY)
        for step, objects in enumerate(frames):
            local = frame(step, [scene] * len(objects), [tuple(o[1]) for o in objects],
                          obj=[o[0] for o in objects], extents=[0.1] * len(objects))  # fmt: skip
            g.update(local, assignment=np.full(len(objects), -1))
        for v in views:
            g.add_view(v)
        return g

    w = graph([[(mug_a, here), (mug_b, beside)]], [view_towards(there, 2.5)])
    u = graph(
        [[(mug_b, beside), (mug_a, there)], [(mug_b, beside + [0.0, 0.01, 0.0])]], [view_towards(here, 2.5)]
    )
    rule = ChangeGeometry(min_place_views=1, gate_m=0.5, in_place_threshold=0.9, pair_threshold=0.9,
                          min_occupier_observations=1, claim_margin_m=0.05)  # fmt: skip
    report = detect_changes(w, u, 0.4, 0.8, geometry=rule)
    assert [(m.walkthrough_node, m.unshuffle_node, m.evidence) for m in report.moved] == [
        (0, 1, EVIDENCE_GONE_APPEARED)
    ]
    in_place = {(m.walkthrough_node, m.unshuffle_node) for m in report.matches if not m.moved}
    assert in_place and all(w_node == 1 for w_node, _ in in_place)  # mug b, in place
    off = detect_changes(w, u, 0.4, 0.8, geometry=replace(rule, claim_margin_m=math.inf))  # the default
    assert off.moved == [] and ChangeGeometry().claim_margin_m == math.inf
    # Seen in different frames, the two walkthrough nodes could be one object: nothing is claimed.
    w_apart = graph([[(mug_a, here)], [(mug_b, beside)]], [view_towards(there, 2.5)])
    assert detect_changes(w_apart, u, 0.4, 0.8, geometry=rule).moved == []
    with pytest.raises(ValueError, match="claim_margin_m"):
        ChangeGeometry(claim_margin_m=-0.1)


def test_a_graph_keeps_the_latest_views_only(monkeypatch: pytest.MonkeyPatch) -> None:
    from csr_ros.core import scene_graph

    monkeypatch.setattr(scene_graph, "MAX_VIEWS", 3)
    g = SceneGraph(L, LO)
    for k in range(5):
        g.add_view(CameraView(np.eye(4), K, np.full((2, 2), 1.0 + k, np.float32)))
    assert [float(v.depth[0, 0]) for v in g.views] == [3.0, 4.0, 5.0]


def test_one_object_mapped_as_two_nodes_in_both_phases_is_one_move() -> None:
    # A detector that cut the cup in two: two walkthrough nodes 0.1 m apart, and two at its new place.
    old, new = np.array([1.0, 1.0, 0.8]), np.array([4.0, 3.0, 0.9])
    part = unit(1, 0.3, 0)  # the second fragment: object cosine 0.96 with the first
    side = np.array([0.0, 0.1, 0.0])
    w = graph_of([(CUP, tuple(old), 0.1), (part, tuple(old + side), 0.1)], [view_towards(new, 2.5)])
    u = graph_of([(CUP, tuple(new), 0.1), (part, tuple(new + side), 0.1)], [view_towards(old, 2.5)])
    rule = replace(GEO, gate_m=0.05, duplicate_move_m=0.0)
    assert len(detect_changes(w, u, 0.4, 0.8, geometry=rule).moved) == 2  # off: two moves
    report = detect_changes(w, u, 0.4, 0.8, geometry=replace(rule, duplicate_move_m=0.25))
    assert [(m.walkthrough_node, m.unshuffle_node) for m in report.moved] == [(0, 0)]  # the better paired
    assert report.unmatched_walkthrough == [1] and report.unmatched_unshuffle == [1]
    assert report.gone == [] and report.appeared == []
    # Two objects that moved from side by side to places far apart stay two moves.
    far = graph_of([(CUP, tuple(new), 0.1), (part, (2.0, -2.0, 0.8), 0.1)],
                   [view_towards(old, 2.5)])  # fmt: skip
    w2 = graph_of([(CUP, tuple(old), 0.1), (part, tuple(old + side), 0.1)],
                  [view_towards(new, 2.5), view_towards(np.array([2.0, -2.0, 0.8]), 2.5)])  # fmt: skip
    assert len(detect_changes(w2, far, 0.4, 0.8, geometry=replace(rule, duplicate_move_m=0.25)).moved) == 2
    # Two objects unlike each other that moved from side by side to side by side stay two moves.
    w3 = graph_of([(CUP, tuple(old), 0.1), (BOOK, tuple(old + side), 0.1)], [view_towards(new, 2.5)])
    u3 = graph_of([(CUP, tuple(new), 0.1), (BOOK, tuple(new + side), 0.1)], [view_towards(old, 2.5)])
    assert len(detect_changes(w3, u3, 0.4, 0.8, geometry=replace(rule, duplicate_move_m=0.25)).moved) == 2
    with pytest.raises(ValueError, match="duplicate_move_m"):
        ChangeGeometry(duplicate_move_m=-1.0)


def test_an_object_is_not_matched_in_place_to_the_furniture_it_stood_on() -> None:
    # The demo room's box: its walkthrough node matched, unmoved, an unshuffle node of the shelf it had stood
    # on (extent 0.30 against 0.91, object cosine 0.74), so the box that went elsewhere was never "gone".
    old, new = np.array([1.0, 1.0, 0.8]), np.array([4.0, 3.0, 0.9])
    shelf = unit(1, 0.2, 0)  # object cosine 0.98 with the box
    w = graph_of([(CUP, tuple(old), 0.3), (BOOK, (2.0, 0.0, 0.8), 0.2)], [view_towards(new, 2.5)])
    u = graph_of([(shelf, tuple(old + [0.0, 0.15, -0.1]), 1.3), (CUP, tuple(new), 0.3)],
                 [view_towards(old, 2.5)])  # fmt: skip
    rule = replace(GEO, in_place_scene_threshold=0.0, max_extent_ratio=math.inf)
    report = detect_changes(w, u, 0.4, 0.8, geometry=rule)  # off
    assert report.moved == [] and (0, 0) in [(m.walkthrough_node, m.unshuffle_node) for m in report.matches]
    report = detect_changes(w, u, 0.4, 0.8, geometry=replace(rule, max_extent_ratio=2.5))
    assert [(m.walkthrough_node, m.unshuffle_node, m.evidence) for m in report.moved] == [
        (0, 1, EVIDENCE_GONE_APPEARED)
    ]
    # The same object seen a little larger in one phase still matches in place.
    u2 = graph_of([(CUP, tuple(old + [0.0, 0.05, 0.0]), 0.5)], [view_towards(old, 2.5)])
    report = detect_changes(w, u2, 0.4, 0.8, geometry=replace(rule, max_extent_ratio=2.5))
    assert [(m.walkthrough_node, m.unshuffle_node, m.moved) for m in report.matches] == [(0, 0, False)]
    for bad in (0.5, math.nan, True):
        with pytest.raises(ValueError, match="max_extent_ratio"):
            ChangeGeometry(max_extent_ratio=bad)


def test_an_object_that_arrived_on_a_place_does_not_hide_that_the_one_there_left() -> None:
    # The demo room's plate: the box was moved onto the plate's old place, so the unshuffle depth there reads
    # the box and never free. The box itself appeared (the walkthrough saw its place free), so what stands in
    # the way is a newcomer, and the plate is gone.
    old, new = np.array([1.0, 1.0, 0.8]), np.array([4.0, 3.0, 0.9])
    box_at = old + np.array([0.0, 0.0, 0.1])
    w = graph_of([(CUP, tuple(old), 0.1)], [view_towards(new, 2.5), view_towards(box_at, 2.5)])
    u = graph_of([(CUP, tuple(new), 0.1), (BOOK, tuple(box_at), 0.1)], [view_towards(old, 2.0)])
    off = replace(GEO, arrival_explains_occupied=False)
    report = detect_changes(w, u, 0.4, 0.8, geometry=off)
    assert report.moved == [] and report.appeared == [0, 1]  # the plate's place reads occupied: not gone
    report = detect_changes(w, u, 0.4, 0.8, geometry=replace(GEO, arrival_explains_occupied=True))
    assert [(m.walkthrough_node, m.unshuffle_node) for m in report.moved] == [(0, 0)]
    assert report.moved[0].walkthrough_free_views == 0  # the evidence says so: seen, never free
    assert report.appeared == [1]
    # What stands there did not arrive (the walkthrough saw something at its place too): no evidence.
    w2 = graph_of([(CUP, tuple(old), 0.1)], [view_towards(new, 2.5), view_towards(box_at, 2.0)])
    report = detect_changes(w2, u, 0.4, 0.8, geometry=replace(GEO, arrival_explains_occupied=True))
    assert report.moved == []
    # What arrived looks like the object (cosine 0.8, above occupied_threshold): it may be the object itself,
    # called appeared by mistake, so it is no evidence either.
    like = unit(1, 0.75, 0)
    u3 = graph_of([(CUP, tuple(new), 0.1), (like, tuple(box_at), 0.1)], [view_towards(old, 2.0)])
    rule = replace(GEO, arrival_explains_occupied=True, in_place_threshold=0.99, occupied_threshold=0.95)
    assert [
        (m.walkthrough_node, m.unshuffle_node) for m in detect_changes(w, u3, 0.4, 0.8, geometry=rule).moved
    ] == [(0, 0)]
    rule = replace(rule, occupied_threshold=0.7)  # now it counts as a look-alike: no evidence
    assert detect_changes(w, u3, 0.4, 0.8, geometry=rule).moved == []
    # Nor when its scene features say it is the object: the box gets the cup's walkthrough scene feature
    # (scene cosine 1), the cup at its new place another one.
    on = replace(GEO, arrival_explains_occupied=True)
    u4 = graph_of(
        [(CUP, tuple(new), 0.1), (BOOK, tuple(box_at), 0.1)], [view_towards(old, 2.0)], scene=[2, 0]
    )
    assert detect_changes(w, u4, 0.4, 0.8, geometry=replace(on, arrival_scene_threshold=1.0)).moved != []
    assert detect_changes(w, u4, 0.4, 0.8, geometry=replace(on, arrival_scene_threshold=0.9)).moved == []
    for bad in (2.0, math.nan, True):
        with pytest.raises(ValueError, match="arrival_scene_threshold"):
            ChangeGeometry(arrival_scene_threshold=bad)
