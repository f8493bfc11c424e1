"""The calibration scores: the adjusted Rand index against known values, and the moved-object F1."""

from __future__ import annotations

import numpy as np
import pytest

from csr_ros.eval.metrics import (
    MISS_CAUSES,
    adjusted_rand_index,
    moved_breakdown,
    moved_f1,
    moved_miss_causes,
)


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


def test_moved_miss_causes_names_the_first_cause_that_applies() -> None:
    # Walkthrough nodes by majority instance, and unshuffle nodes; instance 20 is found (flagged pair 0-10).
    w_inst = {0: 20, 1: 23, 2: 24, 3: 25, 4: 26, 5: 27, 6: 28, 7: 99}
    u_inst = {10: 20, 11: 23, 12: 24, 13: 88, 14: 26, 15: 27, 16: 28, 17: 25}
    matches = [(0, 10, True), (1, 11, False), (2, 13, True), (3, 12, False)]  # 24 flagged with 88's node
    seen = ({20, 21, 22, 23, 24, 25, 26, 27, 28, 30}, {20, 22, 23, 24, 25, 26, 27, 28, 29, 30})
    detected = ({20, 22, 23, 24, 25, 26, 27, 28, 30}, {20, 23, 24, 25, 26, 27, 28, 30})
    truth = {20, 21, 22, 23, 24, 25, 26, 27, 28, 30}
    causes = moved_miss_causes(matches, [5, 6], [14, 16], w_inst, u_inst, truth, seen, detected)
    assert causes == {
        21: "unseen",  # never in the unshuffle's view
        22: "undetected",  # seen in both, no kept box in the unshuffle
        30: "absorbed",  # detected in both, no node of its own
        23: "in_place",
        24: "wrong_partner",
        25: "matched_to_another",  # its walkthrough node matched 24's unshuffle node, unmoved
        26: "not_gone",  # node 4 neither matched nor gone
        27: "not_appeared",  # gone (5) but its unshuffle node 15 did not appear
        28: "unpaired",  # gone (6) and appeared (16), not paired
    }
    assert set(causes.values()) == set(MISS_CAUSES)
    # A found object has no cause, also when a second node of it is paired wrongly.
    assert moved_miss_causes([(0, 10, True), (7, 10, True)], [], [], {0: 20, 7: 20}, {10: 20}, {20},
                             ({20}, {20}), ({20}, {20})) == {}  # fmt: skip
