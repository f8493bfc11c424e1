"""Tests of the global scene graph (CSR) and its update M_CSR, with crafted features of known answers."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from csr_ros.core.local_graph import LocalGraph, edge_pairs
from csr_ros.core.matching import MATCH_THRESHOLD, hungarian_match
from csr_ros.core.merging import DEFAULT_AVERAGING, POSITION_WINDOW
from csr_ros.core.scene_graph import SceneGraph
from csr_ros.core.scene_graph_arrays import graphs_equal
from csr_ros.eval import bench_graph_update

L = 4  # scene/edge feature dim of the crafted cases
LO = 3  # object feature dim


def unit(v: Sequence[float]) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64)
    return a / np.linalg.norm(a)


def e(k: int, dim: int = L) -> np.ndarray:
    v = np.zeros(dim)
    v[k] = 1.0
    return v


def frame(
    nodes: Sequence[Sequence[float]],
    step: int = 0,
    edges: Sequence[Sequence[float]] | None = None,
    objects: Sequence[Sequence[float]] | None = None,
) -> LocalGraph:
    """A LocalGraph with the given node features; edges/objects default to fixed non-zero vectors."""
    nf = np.asarray(nodes, dtype=np.float32).reshape(len(nodes), -1) if len(nodes) else np.zeros((0, L))
    n, dim = nf.shape
    ef = np.ones((n * (n - 1), dim)) if edges is None else np.asarray(edges, dtype=np.float64)
    of = np.ones((n, LO)) if objects is None else np.asarray(objects, dtype=np.float64)
    x = np.arange(n, dtype=np.float32)
    boxes = np.stack([x, x, x + 1, x + 1], axis=1) if n else np.zeros((0, 4))
    return LocalGraph(boxes, nf, ef.reshape(n * (n - 1), dim), of.reshape(n, -1), step)


def graph(**kw: object) -> SceneGraph:
    """A graph at the paper's match threshold (0.5), which the matching tests' vectors are built around."""
    return SceneGraph(L, LO, **{"match_threshold": 0.5, **kw})  # type: ignore[arg-type]


# ---------------------------------------------------------------- construction
@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"averaging": "median"}, "averaging must be one of"),
        ({"match_threshold": 1.5}, r"in \[-1, 1\]"),
        ({"match_threshold": float("nan")}, "finite"),
        ({"match_threshold": "0.5"}, "must be a number"),
    ],
)
def test_constructor_rejects(kw: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        graph(**kw)


@pytest.mark.parametrize("dims", [(0, 3), (4, -1), (2.5, 3)])
def test_constructor_rejects_dims(dims: tuple[object, object]) -> None:
    with pytest.raises(ValueError, match="must be a positive integer"):
        SceneGraph(*dims)  # type: ignore[arg-type]


def test_new_graph_is_empty() -> None:
    g = SceneGraph(L, LO)
    assert (g.num_nodes, g.num_edges, g.revision) == (0, 0, 0)
    assert g.node_features.shape == (0, L) and g.object_features.shape == (0, LO)
    assert g.edge_keys().shape == (0, 2)
    assert g.match_threshold == MATCH_THRESHOLD and g.averaging == DEFAULT_AVERAGING == "ema"
    assert list(g.edges()) == []


# ---------------------------------------------------------------- matching
def test_first_frame_creates_nodes_and_edges() -> None:
    g = graph()
    r = g.update(frame([e(0), e(1), e(2)], step=4))
    assert r.assignment.tolist() == [0, 1, 2] and r.assignment.dtype == np.int64
    assert np.all(np.isnan(r.similarities)) and r.similarities.dtype == np.float32
    assert r.delta.added_nodes == [0, 1, 2] and r.delta.updated_nodes == []
    assert r.delta.added_edges == [tuple(p) for p in edge_pairs(3).tolist()]
    assert r.delta.updated_edges == []
    assert r.revision == 1 == g.revision
    assert g.num_nodes == 3 and g.num_edges == 6
    assert g.observation_counts.tolist() == [1, 1, 1]
    assert g.first_steps.tolist() == [4, 4, 4] and g.last_steps.tolist() == [4, 4, 4]
    node = g.node(1)
    assert node.id == 1 and node.observation_count == 1
    np.testing.assert_array_equal(node.feature, e(1))


def test_identical_features_match_and_orthogonal_do_not() -> None:
    g = graph()
    g.update(frame([e(0), e(1)], step=0))
    r = g.update(frame([e(1), e(3)], step=1))
    assert r.assignment.tolist() == [1, 2]
    assert r.similarities[0] == pytest.approx(1.0) and math.isnan(r.similarities[1])
    assert r.delta.updated_nodes == [1] and r.delta.added_nodes == [2]
    assert g.observation_counts.tolist() == [1, 2, 1]
    assert g.first_steps.tolist() == [0, 0, 1] and g.last_steps.tolist() == [0, 1, 1]


def test_similarity_exactly_at_threshold_does_not_match() -> None:
    # [1,0,0,0] . [.5,.5,.5,.5] is exactly 0.5 in float32 (both already unit-norm, all values exact).
    half = [0.5, 0.5, 0.5, 0.5]
    g = graph()
    g.update(frame([e(0)]))
    assert float(g.match(np.array([half]))[0][0]) == -1
    r = g.update(frame([half], step=1))
    assert r.assignment.tolist() == [1]  # a new node: 0.5 is not > 0.5

    g2 = graph(match_threshold=np.nextafter(0.5, 0.0))  # just below 0.5: now it matches
    g2.update(frame([e(0)]))
    r2 = g2.update(frame([half], step=1))
    assert r2.assignment.tolist() == [0] and r2.similarities[0] == np.float32(0.5)


@pytest.mark.parametrize(("cos", "matches"), [(0.5 - 1e-3, False), (0.5 + 1e-3, True), (0.49999, False)])
def test_threshold_both_sides(cos: float, matches: bool) -> None:
    g = graph()
    g.update(frame([e(0)]))
    r = g.update(frame([[cos, math.sqrt(1 - cos * cos), 0, 0]], step=1))
    assert bool(r.assignment[0] == 0) is matches
    if matches:
        assert r.similarities[0] == pytest.approx(cos, abs=1e-6)


def test_paper_example_vector_at_half_is_not_a_match() -> None:
    g = SceneGraph(2, 1)
    g.update(LocalGraph([[0, 0, 1, 1]], [[1, 0]], np.zeros((0, 2)), [[1]], 0))
    sim = g.match(np.array([[0.5, math.sqrt(0.75)]]))
    assert sim[0].tolist() == [-1]  # cos rounds to 0.5 (or a hair below) in float32: no match


def test_hungarian_beats_greedy() -> None:
    # sims: l0.g0 = .7, l0.g1 = .6, l1.g0 = .65, l1.g1 = 0. Greedy takes l0->g0 and leaves l1 unmatched;
    # the maximum-weight assignment is l0->g1, l1->g0 (1.25 > 0.7), both above 0.5.
    l0 = [0.7, 0.6, math.sqrt(1 - 0.85), 0.0]
    l1 = [0.65, 0.0, 0.0, math.sqrt(1 - 0.65**2)]
    g = graph()
    g.update(frame([e(0), e(1)]))
    r = g.update(frame([l0, l1], step=1))
    assert r.assignment.tolist() == [1, 0]
    np.testing.assert_allclose(r.similarities, [0.6, 0.65], atol=1e-6)
    assert g.num_nodes == 2


def test_hungarian_match_function() -> None:
    s = np.array([[0.9, 0.8], [0.85, 0.1]], dtype=np.float32)
    a, sims = hungarian_match(s, 0.5)
    assert a.tolist() == [1, 0] and sims.tolist() == pytest.approx([0.8, 0.85])
    a, sims = hungarian_match(np.zeros((3, 0), np.float32), 0.5)
    assert a.tolist() == [-1, -1, -1] and np.isnan(sims).all()


def test_more_local_than_global_nodes() -> None:
    g = graph()
    g.update(frame([e(0)]))
    r = g.update(frame([e(1), e(0), e(2)], step=2))
    assert r.assignment.tolist() == [1, 0, 2]
    assert r.delta.added_nodes == [1, 2] and r.delta.updated_nodes == [0]


def test_duplicate_detections_in_one_frame_stay_injective() -> None:
    g = graph()
    g.update(frame([e(0)]))
    r = g.update(frame([e(0), e(0)], step=1))
    assert sorted(r.assignment.tolist()) == [0, 1]
    assert g.num_nodes == 2


def test_match_does_not_mutate() -> None:
    g = graph()
    g.update(frame([e(0), e(1)]))
    before = g.to_arrays()
    a, s = g.match(np.array([[0, 3.0, 0, 0], [0, 0, 1, 0]]))  # unnormalised input is normalised
    assert a.tolist() == [1, -1] and s[0] == pytest.approx(1.0) and math.isnan(s[1])
    after = g.to_arrays()
    assert before[0] == after[0]
    assert all(np.array_equal(before[1][k], after[1][k]) for k in before[1])


def test_match_rejects_bad_input() -> None:
    g = graph()
    with pytest.raises(ValueError, match=r"shape \(n, 4\)"):
        g.match(np.ones((2, 3)))
    with pytest.raises(ValueError, match="zero norm"):
        g.match(np.zeros((1, L)))
    with pytest.raises(ValueError, match="NaN"):
        g.match(np.full((1, L), np.nan))


def test_update_rejects_dim_mismatch() -> None:
    g = SceneGraph(8, LO)
    with pytest.raises(ValueError, match="dims"):
        g.update(frame([e(0)]))
    with pytest.raises(ValueError, match="dims"):
        SceneGraph(L, 7).update(frame([e(0)]))
    with pytest.raises(ValueError, match="dims"):
        g.update(LocalGraph.empty(0, L, LO))


def test_update_rejects_non_local_graph() -> None:
    with pytest.raises(TypeError):
        graph().update(np.ones((1, L)))  # type: ignore[arg-type]


# ---------------------------------------------------------------- edges, counts, revision
def test_edges_added_and_averaged() -> None:
    g = graph()
    g.update(frame([e(0), e(1)], step=0))
    r = g.update(frame([e(1), e(0), e(2)], step=3))
    # local (0,1) is global (1,0): seen; (1,0) is global (0,1): seen; the rest involve the new node 2.
    assert r.delta.updated_edges == [(1, 0), (0, 1)]
    assert r.delta.added_edges == [(1, 2), (0, 2), (2, 1), (2, 0)]
    assert g.num_edges == 6
    assert g.edge_keys().tolist() == [[0, 1], [1, 0], [1, 2], [0, 2], [2, 1], [2, 0]]
    e01 = g.edge(0, 1)
    assert e01 is not None
    assert (e01.observation_count, e01.first_step, e01.last_step) == (2, 0, 3)
    e12 = g.edge(1, 2)
    assert e12 is not None and (e12.observation_count, e12.first_step) == (1, 3)
    assert g.edge(2, 2) is None and g.edge(0, 7) is None
    assert [(x.source, x.target) for x in g.edges()] == [tuple(k) for k in g.edge_keys().tolist()]


def test_counts_and_steps_out_of_order_frames() -> None:
    g = graph()
    g.update(frame([e(0), e(1)], step=5))
    g.update(frame([e(0), e(1)], step=2))  # an older frame arriving late
    assert g.first_steps.tolist() == [2, 2] and g.last_steps.tolist() == [5, 5]
    edge = g.edge(0, 1)
    assert edge is not None and (edge.first_step, edge.last_step, edge.observation_count) == (2, 5, 2)


def test_empty_frame_changes_nothing() -> None:
    g = graph()
    g.update(frame([e(0), e(1)]))
    before = g.to_arrays()
    r = g.update(LocalGraph.empty(9, L, LO))
    assert r.assignment.shape == (0,) and r.similarities.shape == (0,)
    assert r.delta.empty and r.revision == 1 == g.revision
    assert graphs_equal(g, SceneGraph.from_arrays(*before))


def test_revision_counts_non_empty_frames() -> None:
    g = graph()
    for step in range(4):
        g.update(frame([e(step % 2)], step=step))
        g.update(LocalGraph.empty(step, L, LO))
    assert g.revision == 4


def test_single_node_frame_adds_no_edges() -> None:
    g = graph()
    r = g.update(frame([e(0)]))
    assert g.num_edges == 0 and r.delta.added_edges == [] and r.delta.updated_edges == []


# ---------------------------------------------------------------- averaging arithmetic
def _ema(obs: list[np.ndarray]) -> np.ndarray:
    f = unit(obs[0])
    for x in obs[1:]:
        f = unit((f + unit(x)) / 2)
    return f


def _mean(obs: list[np.ndarray]) -> np.ndarray:
    return unit(sum(unit(x) for x in obs))


@pytest.mark.parametrize(("averaging", "expected"), [("ema", _ema), ("mean", _mean)])
def test_averaging_nodes_objects_edges(averaging: str, expected: object) -> None:
    # Three observations of the same two objects; scene features stay close (> 0.5) so they match.
    scene_a = [unit([1, 0.1, 0, 0]), unit([1, 0, 0.3, 0]), unit([1, 0.2, 0, 0.4])]
    scene_b = [unit([0, 1, 0, 0.1]), unit([0.1, 1, 0, 0]), unit([0, 1, 0.5, 0])]
    obj_a = [unit([1, 2, 0]), unit([0, 1, 3]), unit([-1, 0, 2])]
    obj_b = [unit([0, 0, 1]), unit([1, 0, 1]), unit([2, 1, 1])]
    ab = [unit([1, 1, 0, 0]), unit([0, 1, 1, 0]), unit([0, 0, 1, 1])]
    ba = [unit([1, 0, 0, 1]), unit([-1, 1, 0, 0]), unit([1, 2, 3, 4])]
    g = graph(averaging=averaging)
    for k in range(3):
        g.update(frame([scene_a[k], scene_b[k]], step=k, edges=[ab[k], ba[k]], objects=[obj_a[k], obj_b[k]]))
    f = expected  # type: ignore[assignment]
    assert g.num_nodes == 2 and g.observation_counts.tolist() == [3, 3]
    np.testing.assert_allclose(g.node_features, np.stack([f(scene_a), f(scene_b)]), atol=2e-6)
    np.testing.assert_allclose(g.object_features, np.stack([f(obj_a), f(obj_b)]), atol=2e-6)
    e01, e10 = g.edge(0, 1), g.edge(1, 0)
    assert e01 is not None and e10 is not None and e01.observation_count == 3
    np.testing.assert_allclose(e01.feature, f(ab), atol=2e-6)
    np.testing.assert_allclose(e10.feature, f(ba), atol=2e-6)


def test_ema_and_mean_differ_on_three_observations() -> None:
    obs = [unit([1, 0, 0, 0]), unit([1, 1, 0, 0]), unit([1, 0, 1, 0])]
    assert not np.allclose(_ema(obs), _mean(obs), atol=1e-3)  # the two modes are really different


def test_two_observations_ema_equals_mean() -> None:
    a, b = unit([1, 0, 0, 0]), unit([1, 1, 0, 0])
    for averaging in ("ema", "mean"):
        g = graph(averaging=averaging)
        g.update(frame([a]))
        g.update(frame([b], step=1))
        np.testing.assert_allclose(g.node(0).feature, unit(a + b), atol=1e-6)


def test_antipodal_edge_falls_back_to_latest_observation() -> None:
    g = graph()
    g.update(frame([e(0), e(1)], edges=[e(2), e(3)]))
    g.update(frame([e(0), e(1)], step=1, edges=[-e(2), e(3)]))  # exactly opposite edge feature
    edge = g.edge(0, 1)
    assert edge is not None
    np.testing.assert_array_equal(edge.feature, -e(2))
    assert np.isfinite(g.node_features).all()


# ---------------------------------------------------------------- storage
def test_storage_is_sparse_and_grows_by_doubling() -> None:
    g = SceneGraph(16, 8)
    rng = np.random.default_rng(0)
    sizes = []
    for step in range(100):  # 100 frames of 2 random objects: at most 200 nodes and 200 edges
        g.update(LocalGraph(np.tile([0, 0, 1, 1.0], (2, 1)), rng.standard_normal((2, 16)),
                            rng.standard_normal((2, 16)), rng.standard_normal((2, 8)), step))  # fmt: skip
        sizes.append(g.nbytes)
    assert g.num_edges <= 2 * 100
    # features, counts and steps, then the 3D grounding: position, extent, flag, the median window, its count
    per_node = 16 * 4 + 8 * 4 + 3 * 8 + (3 * 8 + 4 + 1 + POSITION_WINDOW * (3 * 8 + 4) + 8)
    per_edge = 16 * 4 + 5 * 8
    # capacity at most doubles past what is used (plus the initial capacities)
    assert g.nbytes <= 2 * (g.num_nodes * per_node + g.num_edges * per_edge) + 16 * per_node + 64 * per_edge
    assert len(set(sizes)) < 12  # reallocations are rare (doubling), not per update


def test_reserve_and_copy_are_independent() -> None:
    g = graph()
    g.update(frame([e(0), e(1)]))
    g.reserve(1000, 5000)
    c = g.copy()
    assert graphs_equal(g, c) and c.nbytes == g.nbytes
    c.update(frame([e(2)], step=1))
    assert g.num_nodes == 2 and c.num_nodes == 3
    with pytest.raises(ValueError, match="non-negative"):
        g.reserve(-1, 0)


def test_read_api_returns_copies() -> None:
    g = graph()
    g.update(frame([e(0)]))
    g.node_features[0, 0] = 5.0
    g.observation_counts[0] = 9
    assert g.node(0).feature[0] == 1.0 and g.node(0).observation_count == 1
    with pytest.raises(IndexError):
        g.node(1)


# ---------------------------------------------------------------- persistence conversion
def _sample_graph(
    averaging: str = "ema", frames: int = 6, seed: int = 0
) -> tuple[SceneGraph, list[LocalGraph]]:
    rng = np.random.default_rng(seed)
    protos = np.eye(8)
    g = SceneGraph(8, 5, averaging=averaging)
    local_graphs = []
    for step in range(frames + 4):
        ids = rng.choice(8, size=int(rng.integers(0, 5)), replace=False)
        n = ids.size
        nf = protos[ids] + 0.1 * rng.standard_normal((n, 8))
        lg = LocalGraph(np.tile([0, 0, 2, 2.0], (n, 1)), nf, rng.standard_normal((n * (n - 1), 8)),
                        rng.standard_normal((n, 5)), step)  # fmt: skip
        local_graphs.append(lg)
    for lg in local_graphs[:frames]:
        g.update(lg)
    return g, local_graphs[frames:]


@pytest.mark.parametrize("averaging", ["ema", "mean"])
def test_round_trip_is_exact_and_behaves_identically(averaging: str) -> None:
    g, later = _sample_graph(averaging)
    meta, arrays = g.to_arrays()
    json.dumps(meta)  # JSON-able
    assert all(a.dtype != object for a in arrays.values())
    assert arrays["node_features"].shape[0] == g.num_nodes  # trimmed, not capacity
    if averaging == "mean":
        assert arrays["node_feature_sums"].dtype == np.float64
    loaded = SceneGraph.from_arrays(json.loads(json.dumps(meta)), arrays)
    assert graphs_equal(g, loaded) and loaded.revision == g.revision
    assert loaded.edge_keys().tolist() == g.edge_keys().tolist()
    for lg in later:
        r1, r2 = g.update(lg), loaded.update(lg)
        assert r1.assignment.tolist() == r2.assignment.tolist()
        np.testing.assert_array_equal(r1.similarities, r2.similarities)
        assert r1.delta == r2.delta and r1.revision == r2.revision
    assert graphs_equal(g, loaded)


def test_round_trip_of_empty_graph() -> None:
    g = SceneGraph(6, 2, match_threshold=0.3, averaging="mean")
    loaded = SceneGraph.from_arrays(*g.to_arrays())
    assert graphs_equal(g, loaded) and loaded.match_threshold == 0.3 and loaded.averaging == "mean"


def _corrupt(change: str) -> tuple[dict, dict]:
    g, _ = _sample_graph("mean")
    meta, arrays = g.to_arrays()
    assert g.num_edges >= 2
    if change == "missing_array":
        del arrays["edge_features"]
    elif change == "extra_array":
        arrays["junk"] = np.zeros(3)
    elif change == "dtype":
        arrays["node_features"] = arrays["node_features"].astype(np.float64)
    elif change == "shape":
        arrays["node_object_features"] = arrays["node_object_features"][:, :2].copy()
    elif change == "rows":
        arrays["node_last_steps"] = arrays["node_last_steps"][:-1].copy()
    elif change == "nan":
        arrays["edge_features"][1, 0] = np.nan
    elif change == "nan_sum":
        arrays["node_feature_sums"][0, 0] = np.inf
    elif change == "not_unit":
        arrays["node_features"][0] *= 2
    elif change == "edge_range":
        arrays["edge_targets"][0] = g.num_nodes
    elif change == "edge_negative":
        arrays["edge_sources"][0] = -1
    elif change == "self_loop":
        arrays["edge_targets"][0] = arrays["edge_sources"][0]
    elif change == "duplicate_edge":
        arrays["edge_sources"][1] = arrays["edge_sources"][0]
        arrays["edge_targets"][1] = arrays["edge_targets"][0]
    elif change == "count":
        arrays["node_observation_counts"][0] = 0
    elif change == "edge_count":
        arrays["edge_observation_counts"][0] = -3
    elif change == "first_after_last":
        arrays["node_first_steps"][0] = arrays["node_last_steps"][0] + 1
    elif change == "negative_step":
        arrays["edge_first_steps"][0] = -1
    elif change == "meta_missing":
        del meta["revision"]
    elif change == "meta_format":
        meta["format"] = "something_else"
    elif change == "meta_version":
        meta["format_version"] = 99
    elif change == "meta_averaging":
        meta["averaging"] = "median"
    elif change == "meta_revision":
        meta["revision"] = -1
    elif change == "meta_threshold":
        meta["match_threshold"] = 2.0
    elif change == "meta_dim":
        meta["feature_dim"] = 0
    elif change == "meta_num_nodes":
        meta["num_nodes"] = meta["num_nodes"] + 1
    elif change == "sums_for_ema":
        meta["averaging"] = "ema"
    return meta, arrays


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ("missing_array", r"missing \['edge_features'\]"),
        ("extra_array", "unexpected scene graph arrays"),
        ("dtype", "node_features must have dtype float32"),
        ("shape", "node_object_features must have shape"),
        ("rows", "node_last_steps must have shape"),
        ("nan", "edge_features contains NaN"),
        ("nan_sum", "node_feature_sums contains NaN"),
        ("not_unit", "not unit-norm"),
        ("edge_range", "out of range"),
        ("edge_negative", "out of range"),
        ("self_loop", "self loop"),
        ("duplicate_edge", "more than once"),
        ("count", "node observation counts must be >= 1"),
        ("edge_count", "edge observation counts must be >= 1"),
        ("first_after_last", "first_step > last_step"),
        ("negative_step", "edge first steps must be >= 0"),
        ("meta_missing", r"missing \['revision'\]"),
        ("meta_format", "format"),
        ("meta_version", "format_version"),
        ("meta_averaging", "averaging must be one of"),
        ("meta_revision", "revision must be a non-negative integer"),
        ("meta_threshold", "match_threshold"),
        ("meta_dim", "feature_dim must be a positive integer"),
        ("meta_num_nodes", "must have shape"),
        ("sums_for_ema", "unexpected scene graph arrays"),
    ],
)
def test_from_arrays_validation(change: str, match: str) -> None:
    meta, arrays = _corrupt(change)
    with pytest.raises(ValueError, match=match):
        SceneGraph.from_arrays(meta, arrays)


# ---------------------------------------------------------------- property tests
_PROTOS = 6
_DIM = 8
frames_strategy = st.lists(
    st.tuples(
        st.lists(st.integers(-1, _PROTOS - 1), max_size=5),  # prototype per detection, -1 = random
        st.integers(0, 30),  # step (in any order)
        st.integers(0, 2**16),  # noise seed
    ),
    min_size=1,
    max_size=8,
)


@settings(max_examples=50, deadline=None)
@given(frames=frames_strategy, averaging=st.sampled_from(["ema", "mean"]))
def test_update_invariants(frames: list[tuple[list[int], int, int]], averaging: str) -> None:
    g = SceneGraph(_DIM, 3, averaging=averaging)
    seen_nodes = seen_edges = non_empty = 0
    protos = np.eye(_DIM)
    for ids, step, seed in frames:
        rng = np.random.default_rng(seed)
        n = len(ids)
        nf = np.array([protos[i] if i >= 0 else rng.standard_normal(_DIM) for i in ids]).reshape(n, _DIM)
        nf = nf + 0.05 * rng.standard_normal((n, _DIM))
        lg = LocalGraph(np.tile([0, 0, 1, 1.0], (n, 1)), nf, rng.standard_normal((n * (n - 1), _DIM)),
                        rng.standard_normal((n, 3)) + 0.1, step)  # fmt: skip
        old_n, old_counts = g.num_nodes, g.observation_counts
        r = g.update(lg)
        seen_nodes += n
        seen_edges += n * (n - 1)
        non_empty += n > 0
        assert g.num_nodes >= old_n
        assert np.all(g.observation_counts[:old_n] >= old_counts)
        assert len(set(r.assignment.tolist())) == n  # injective
        assert np.all((r.assignment >= 0) & (r.assignment < g.num_nodes))
        assert len(r.delta.added_nodes) + len(r.delta.updated_nodes) == n
        assert len(r.delta.added_edges) + len(r.delta.updated_edges) == n * (n - 1)
        assert g.num_nodes == old_n + len(r.delta.added_nodes)
        assert int(g.observation_counts.sum()) == seen_nodes
        assert sum(x.observation_count for x in g.edges()) == seen_edges
        assert np.all(g.first_steps <= g.last_steps)
        assert g.revision == non_empty == r.revision
    np.testing.assert_allclose(np.linalg.norm(g.node_features, axis=1), 1.0, atol=1e-5)
    assert graphs_equal(g, SceneGraph.from_arrays(*g.to_arrays()))


# ---------------------------------------------------------------- benchmark smoke test
def test_benchmark_runs(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    rc = bench_graph_update.main(
        ["--sizes", "20,40", "--detections", "3", "--repeats", "2", "--dim", "16", "--json", str(out)]
    )
    assert rc == 0
    text = capsys.readouterr().out
    assert "median ms" in text and "p90 ms" in text and "cores" in text
    assert "target:" in text
    rows = json.loads(out.read_text())["rows"]
    assert [(r["nodes"], r["detections"]) for r in rows] == [(20, 3), (40, 3)]


# ---------------------------------------------------------------- oracle matching and No-Update
def test_oracle_assignment_overrides_the_features() -> None:
    g = graph()
    g.update(frame([e(0), e(1)]))
    # Features say local 0 is node 0; the oracle says it is node 1, and local 1 is new.
    r = g.update(frame([e(0), e(2)], step=1), assignment=np.array([1, -1]))
    assert r.assignment.tolist() == [1, 2]
    assert r.similarities[0] == pytest.approx(0.0, abs=1e-6) and math.isnan(r.similarities[1])
    assert g.num_nodes == 3
    np.testing.assert_allclose(g.node_features[1], unit([1, 1, 0, 0]), atol=1e-6)  # ema of e1 and e0


@pytest.mark.parametrize("bad", [[0, 0], [5, -1], [-2, 0], [0], [0.0, 1.0]])
def test_oracle_assignment_rejects(bad: list) -> None:
    g = graph()
    g.update(frame([e(0), e(1)]))
    before = g.node_features.copy()
    with pytest.raises(ValueError, match="assignment"):
        g.update(frame([e(0), e(1)], step=1), assignment=np.array(bad))
    np.testing.assert_array_equal(g.node_features, before)
    assert g.revision == 1


def test_first_averaging_freezes_features_at_first_sight() -> None:
    g = graph(averaging="first", match_threshold=0.5)
    g.update(frame([e(0)]))
    r = g.update(frame([unit([1, 0.9, 0, 0])], step=1))
    assert r.assignment.tolist() == [0]
    np.testing.assert_array_equal(g.node_features[0], e(0).astype(np.float32))
    assert g.observation_counts.tolist() == [2]
