"""The evaluation's measures against the simulator's ground truth, in one place: tracking (the adjusted Rand
index of global node ids against instance ids) and change detection (moved objects found, F1, and where the
missed ones were lost)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = [
    "MISS_CAUSES",
    "MOVED_OUTCOMES",
    "adjusted_rand_index",
    "moved_breakdown",
    "moved_f1",
    "moved_found",
    "moved_miss_causes",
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


# Why a truly moved object was not found, in the order they are tested: the first that applies is its cause.
MISS_CAUSES = (
    "unseen",  # never in view in one of the phases (no detector could have found it)
    "undetected",  # in view, but no kept box covers it (IoU >= 0.5) in one phase
    "absorbed",  # detected, but no node is it by majority in one phase (its boxes joined another object's)
    "in_place",  # its two nodes were matched and judged unmoved
    "wrong_partner",  # a node of it is in a pair flagged moved with another object's node
    "matched_to_another",  # a node of it was matched, unmoved, with another object's node
    "not_gone",  # its walkthrough place was not evidence of a move (unseen in the unshuffle, or occupied)
    "not_appeared",  # its unshuffle place was not evidence of a move (unseen in the walkthrough, or occupied)
    "unpaired",  # gone and appeared, but not paired with each other (cosine, or another pairing won)
)


def moved_miss_causes(
    matches: Sequence[tuple[int, int, bool]],
    gone: Sequence[int],
    appeared: Sequence[int],
    w_inst: dict[int, int],
    u_inst: dict[int, int],
    truth: set[int],
    seen: tuple[set[int], set[int]],
    detected: tuple[set[int], set[int]],
) -> dict[int, str]:
    """The cause (`MISS_CAUSES`) of every truly moved instance the change detector did not find, from its
    (walkthrough node, unshuffle node, flagged) matches, its gone and appeared nodes, the majority instance of
    each node, and per phase (walkthrough, unshuffle) the instances in view and those a kept box covered."""
    found = moved_found([(w, u) for w, u, flag in matches if flag], w_inst, u_inst, truth)
    gone_set, appeared_set = set(gone), set(appeared)
    causes: dict[int, str] = {}
    for inst in sorted(truth - found):
        ws = {n for n, i in w_inst.items() if i == inst}
        us = {n for n, i in u_inst.items() if i == inst}
        mine = [(w in ws, u in us, flag) for w, u, flag in matches if w in ws or u in us]
        if inst not in seen[0] or inst not in seen[1]:
            cause = "unseen"
        elif inst not in detected[0] or inst not in detected[1]:
            cause = "undetected"
        elif not ws or not us:
            cause = "absorbed"
        elif any(a and b for a, b, _ in mine):
            cause = "in_place"
        elif any(flag for _, _, flag in mine):
            cause = "wrong_partner"
        elif mine:
            cause = "matched_to_another"
        elif not ws & gone_set:
            cause = "not_gone"
        elif not us & appeared_set:
            cause = "not_appeared"
        else:
            cause = "unpaired"
        causes[inst] = cause
    return causes


def moved_f1(
    flagged: list[tuple[int, int]], w_inst: dict[int, int], u_inst: dict[int, int], truth: set[int]
) -> tuple[float, float, float]:
    """Precision, recall and F1 of flagged (walkthrough, unshuffle) node pairs against the moved instances."""
    correct = moved_found(flagged, w_inst, u_inst, truth)
    precision = len(correct) / len(flagged) if flagged else 0.0
    recall = len(correct) / len(truth) if truth else 1.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    return precision, recall, f1
