"""Tests of change detection between the walkthrough and unshuffle graphs."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pytest

from csr_ros.core.change_detection import ChangeReport, MatchedPair, detect_changes
from csr_ros.core.local_graph import LocalGraph
from csr_ros.core.scene_graph import SceneGraph

L = 4
LO = 4


def unit2(c: float, dim: int = 4, axis: int = 0) -> list[float]:
    """A unit vector at cosine c to e_axis (the rest of its mass on the next axis)."""
    v = [0.0] * dim
    v[axis] = c
    v[(axis + 1) % dim] = math.sqrt(1.0 - c * c)
    return v


def e(k: int, dim: int = 4) -> list[float]:
    v = [0.0] * dim
    v[k] = 1.0
    return v


def build(scene: Sequence[Sequence[float]], objects: Sequence[Sequence[float]]) -> SceneGraph:
    """A graph whose node k has exactly scene[k] / objects[k] (one frame into an empty graph: all new)."""
    n = len(scene)
    g = SceneGraph(L, LO)
    g.update(LocalGraph(np.tile([0, 0, 1, 1.0], (n, 1)), scene, np.ones((n * (n - 1), L)), objects, 0))
    assert g.num_nodes == n
    return g


def test_unmoved_and_moved() -> None:
    # Objects 0, 1, 2 in both graphs (unshuffle in another order). Object 1 has a new scene feature.
    w = build([e(0), e(1), e(2)], [e(0), e(1), e(2)])
    u = build([e(2), unit2(0.3, axis=1), e(0)], [e(2), e(1), e(0)])
    r = detect_changes(w, u)
    assert [(m.walkthrough_node, m.unshuffle_node) for m in r.matches] == [(0, 2), (1, 1), (2, 0)]
    assert [m.moved for m in r.matches] == [False, True, False]
    assert [m.walkthrough_node for m in r.moved] == [1]
    for m in r.matches:
        assert m.object_similarity == pytest.approx(1.0)
    assert r.matches[0].scene_similarity == pytest.approx(1.0)
    assert r.matches[1].scene_similarity == pytest.approx(0.3, abs=1e-6)
    assert r.unmatched_walkthrough == [] and r.unmatched_unshuffle == []
    assert (r.object_match_threshold, r.moved_threshold) == (0.4, 0.8)


def test_unmatched_on_both_sides() -> None:
    # w0 <-> u1 match; w1 has no partner (orthogonal object feature); u0 and u2 neither.
    w = build([e(0), e(1)], [e(0), e(1)])
    u = build([e(2), e(0), e(3)], [e(2), e(0), e(3)])
    r = detect_changes(w, u)
    assert [(m.walkthrough_node, m.unshuffle_node) for m in r.matches] == [(0, 1)]
    assert r.unmatched_walkthrough == [1]
    assert r.unmatched_unshuffle == [0, 2]
    assert r.moved == []


@pytest.mark.parametrize(("cos", "matched"), [(0.4 - 1e-3, False), (0.4 + 1e-3, True)])
def test_object_threshold_default_both_sides(cos: float, matched: bool) -> None:
    r = detect_changes(build([e(0)], [e(0)]), build([e(0)], [unit2(cos)]))
    assert (len(r.matches) == 1) is matched
    if matched:
        assert r.matches[0].object_similarity == pytest.approx(cos, abs=1e-6)
    else:
        assert r.unmatched_walkthrough == [0] and r.unmatched_unshuffle == [0]


@pytest.mark.parametrize(("cos", "moved"), [(0.8 - 1e-3, True), (0.8 + 1e-3, False)])
def test_moved_threshold_default_both_sides(cos: float, moved: bool) -> None:
    r = detect_changes(build([e(0)], [e(0)]), build([unit2(cos)], [e(0)]))
    assert len(r.matches) == 1
    assert r.matches[0].moved is moved
    assert r.matches[0].scene_similarity == pytest.approx(cos, abs=1e-6)


def test_thresholds_are_strict() -> None:
    # [1,0,0,0] . [.5,.5,.5,.5] is exactly 0.5 in float32: not a match at 0.5, not moved at 0.5.
    half = [0.5, 0.5, 0.5, 0.5]
    r = detect_changes(build([e(0)], [e(0)]), build([e(0)], [half]), object_match_threshold=0.5)
    assert r.matches == [] and r.object_match_threshold == 0.5
    r = detect_changes(build([e(0)], [e(0)]), build([half], [e(0)]), moved_threshold=0.5)
    assert r.matches[0].scene_similarity == 0.5 and r.matches[0].moved is False
    r = detect_changes(build([e(0)], [e(0)]), build([half], [e(0)]), moved_threshold=np.nextafter(0.5, 1))
    assert r.matches[0].moved is True


def test_hungarian_on_object_features() -> None:
    # greedy would pair w0 with u0 (0.9) and leave w1 unmatched (w1.u1 = 0); Hungarian pairs w0-u1, w1-u0.
    w = build([e(0), e(1)], [e(0), e(1)])
    u0 = [0.9, math.sqrt(1 - 0.81), 0.0, 0.0]  # w0 .9, w1 .436
    u1 = [0.7, 0.0, math.sqrt(1 - 0.49), 0.0]  # w0 .7, w1 0
    u = build([e(2), e(3)], [u0, u1])
    r = detect_changes(w, u)
    assert [(m.walkthrough_node, m.unshuffle_node) for m in r.matches] == [(0, 1), (1, 0)]


@pytest.mark.parametrize("which", ["walkthrough", "unshuffle", "both"])
def test_empty_graphs(which: str) -> None:
    full = build([e(0), e(1)], [e(0), e(1)])
    empty = SceneGraph(L, LO)
    w = empty if which in ("walkthrough", "both") else full
    u = empty if which in ("unshuffle", "both") else full
    r = detect_changes(w, u)
    assert isinstance(r, ChangeReport) and r.matches == [] and r.moved == []
    assert r.unmatched_walkthrough == list(range(w.num_nodes))
    assert r.unmatched_unshuffle == list(range(u.num_nodes))


def test_dimension_mismatch() -> None:
    with pytest.raises(ValueError, match="dims differ"):
        detect_changes(SceneGraph(4, 4), SceneGraph(4, 5))
    with pytest.raises(ValueError, match="dims differ"):
        detect_changes(SceneGraph(3, 4), SceneGraph(4, 4))


@pytest.mark.parametrize("kw", [{"object_match_threshold": 2.0}, {"moved_threshold": float("nan")}])
def test_bad_thresholds(kw: dict[str, float]) -> None:
    with pytest.raises(ValueError, match="threshold"):
        detect_changes(SceneGraph(4, 4), SceneGraph(4, 4), **kw)


def test_matched_pair_fields() -> None:
    r = detect_changes(build([e(0)], [e(0)]), build([e(1)], [e(0)]))
    (m,) = r.matches
    assert m == MatchedPair(0, 0, pytest.approx(1.0), pytest.approx(0.0), True)  # type: ignore[arg-type]
    assert isinstance(m.object_similarity, float) and isinstance(m.moved, bool)


def test_oracle_object_matching_replaces_the_hungarian_one() -> None:
    # Object features would pair 0-0 and 1-1; the oracle pairs 0-1 and leaves 1 unmatched.
    w = build([e(0), e(1)], [e(0), e(1)])
    u = build([e(0), unit2(0.5, axis=0)], [e(0), e(1)])
    r = detect_changes(w, u, object_matching=np.array([1, -1]))
    assert [(m.walkthrough_node, m.unshuffle_node) for m in r.matches] == [(0, 1)]
    assert r.matches[0].object_similarity == pytest.approx(0.0, abs=1e-6)
    assert r.matches[0].scene_similarity == pytest.approx(0.5, abs=1e-6) and r.matches[0].moved
    assert r.unmatched_walkthrough == [1] and r.unmatched_unshuffle == [0]
    for bad in ([1, 1], [2, -1], [0]):
        with pytest.raises(ValueError, match="object_matching"):
            detect_changes(w, u, object_matching=np.array(bad))
