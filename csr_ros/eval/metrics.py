"""The evaluation's measures against the simulator's ground truth, in one place: tracking (the adjusted Rand
index of global node ids against instance ids) and change detection (moved objects found, F1, and where the
missed ones were lost)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = [
    "MOVED_OUTCOMES",
    "adjusted_rand_index",
    "moved_breakdown",
    "moved_f1",
    "moved_found",
    "tracking_ari",
]


def adjusted_rand_index(labels_true: np.ndarray, labels_pred: np.ndarray) -> float:
    """ARI of two labelings (Hubert and Arabie 1985), from the contingency table; 1.0 for identical ones."""
    labels_true, labels_pred = np.asarray(labels_true), np.asarray(labels_pred)
    n = labels_true.size
    if n < 2:
        return 1.0
    _, t = np.unique(labels_true, return_inverse=True)
    _, p = np.unique(labels_pred, return_inverse=True)
    table = np.zeros((t.max() + 1, p.max() + 1), np.int64)
    np.add.at(table, (t, p), 1)

    def pairs(x: np.ndarray) -> float:
        return float((x * (x - 1) // 2).sum())

    index, a, b = pairs(table), pairs(table.sum(1)), pairs(table.sum(0))
    expected = a * b / (n * (n - 1) / 2)
    top = (a + b) / 2
    if top == expected:  # both labelings are all one cluster, or all singletons
        return 1.0
    return (index - expected) / (top - expected)


def tracking_ari(instance_ids: Sequence[np.ndarray], assignments: Sequence[np.ndarray]) -> float:
    """Tracking ARI of a phase: the global node of every box against its ground-truth instance, over the
    boxes on an object (instance >= 0); NaN when fewer than two are (nothing to cluster: no score rather
    than a perfect one)."""
    truth = np.concatenate([np.zeros(0, np.int64), *instance_ids])
    pred = np.concatenate([np.zeros(0, np.int64), *assignments])
    on_object = truth >= 0
    if on_object.sum() < 2:
        return math.nan
    return adjusted_rand_index(truth[on_object], pred[on_object])


def moved_found(
    flagged: list[tuple[int, int]], w_inst: dict[int, int], u_inst: dict[int, int], truth: set[int]
) -> set[int]:
    """The truly moved instances among flagged (walkthrough, unshuffle) node pairs: both nodes that instance
    (an object split into two nodes counts once)."""
    found = set()
    for w, u in flagged:
        inst = w_inst.get(w)
        if inst is not None and inst == u_inst.get(u) and inst in truth:
            found.add(inst)
    return found


MOVED_OUTCOMES = ("found", "paired_not_flagged", "not_paired", "no_node")


def moved_breakdown(
    matches: list[tuple[int, int, bool]], w_inst: dict[int, int], u_inst: dict[int, int], truth: set[int]
) -> dict[str, int]:
    """Where each truly moved instance ends, from the change detector's (walkthrough node, unshuffle node,
    flagged) matches: found (a flagged pair of its nodes), paired_not_flagged (its nodes were paired but
    looked unmoved), not_paired (it has a node in both graphs, but they were not paired with each other:
    paired with other nodes or left unmatched), no_node (in one graph or both, no node is it by majority:
    never seen there, or merged into another object's node)."""
    counts = dict.fromkeys(MOVED_OUTCOMES, 0)
    w_nodes, u_nodes = set(w_inst.values()), set(u_inst.values())
    for inst in truth:
        pairs = [flag for w, u, flag in matches if w_inst.get(w) == inst and u_inst.get(u) == inst]
        if any(pairs):
            counts["found"] += 1
        elif pairs:
            counts["paired_not_flagged"] += 1
        elif inst in w_nodes and inst in u_nodes:
            counts["not_paired"] += 1
        else:
            counts["no_node"] += 1
    return counts


def moved_f1(
    flagged: list[tuple[int, int]], w_inst: dict[int, int], u_inst: dict[int, int], truth: set[int]
) -> tuple[float, float, float]:
    """Precision, recall and F1 of flagged (walkthrough, unshuffle) node pairs against the moved instances."""
    correct = moved_found(flagged, w_inst, u_inst, truth)
    precision = len(correct) / len(flagged) if flagged else 0.0
    recall = len(correct) / len(truth) if truth else 1.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    return precision, recall, f1
