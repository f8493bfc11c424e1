"""The calibration scores: the adjusted Rand index against known values, and the moved-object F1."""

from __future__ import annotations

import numpy as np
import pytest

from csr_ros.eval.metrics import adjusted_rand_index, moved_breakdown, moved_f1


def test_ari_known_values_and_invariances() -> None:
    assert adjusted_rand_index([0, 0, 1, 1], [0, 0, 1, 1]) == pytest.approx(1.0)
    assert adjusted_rand_index([0, 0, 1, 1], [5, 5, 3, 3]) == pytest.approx(1.0)  # label names do not matter
    assert adjusted_rand_index([0, 0, 1, 1], [0, 0, 1, 2]) == pytest.approx(0.5714285714285714)
    assert adjusted_rand_index([0, 0, 1, 2], [0, 0, 1, 1]) == pytest.approx(0.5714285714285714)
    assert adjusted_rand_index([0, 0, 1, 1], [0, 1, 0, 1]) == pytest.approx(-0.5)
    rng = np.random.default_rng(0)
    truth = rng.integers(0, 5, 400)
    assert abs(adjusted_rand_index(truth, rng.integers(0, 5, 400))) < 0.05  # chance level is 0


def test_moved_f1_counts_each_true_instance_once() -> None:
    w_inst, u_inst = {0: 10, 1: 11, 2: 12}, {5: 10, 6: 11, 7: 99}
    assert moved_f1([(0, 5), (1, 6)], w_inst, u_inst, {10, 11}) == (1.0, 1.0, 1.0)
    p, r, f = moved_f1([(0, 5), (2, 7)], w_inst, u_inst, {10, 11})  # one right, one wrong pair
    assert (p, r) == (0.5, 0.5) and f == pytest.approx(0.5)
    assert moved_f1([], w_inst, u_inst, {10}) == (0.0, 0.0, 0.0)


def test_moved_breakdown_says_where_each_moved_object_was_lost() -> None:
    # Walkthrough nodes 0-3 and unshuffle nodes 5-8 by majority instance; 13 has no unshuffle node.
    w_inst, u_inst = {0: 10, 1: 11, 2: 12, 3: 13}, {5: 10, 6: 11, 7: 12, 8: 14}
    matches = [(0, 5, True), (1, 6, False), (2, 8, True)]  # 12 is paired with 14's node
    counts = moved_breakdown(matches, w_inst, u_inst, {10, 11, 12, 13, 15})
    assert counts == {"found": 1, "paired_not_flagged": 1, "not_paired": 1, "no_node": 2}
    # An object split into two nodes is found when any pair of its nodes is flagged, and counted once.
    split = moved_breakdown([(0, 5, False), (4, 5, True)], {0: 10, 4: 10}, {5: 10}, {10})
    assert split == {"found": 1, "paired_not_flagged": 0, "not_paired": 0, "no_node": 0}
