"""The training set's positive groups for MoCo, computed from its per-frame and per-box arrays.

- scene groups: the same ORDERED pair of instances (i, j) in the same (room, configuration), seen from at
  least two different frames; i == j are node groups (first), i != j edge groups;
- object groups: the same instance in at least two configurations of the same room.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SceneGroups:
    """Groups of (frame, box row i, box row j) that see the same ordered instance pair in one configuration.

    Groups 0 .. num_nodes-1 are nodes (i == j), the rest edges; entries of group g are
    entries[offsets[g]:offsets[g + 1]], each from a different frame, at least two per group.
    """

    offsets: np.ndarray
    entries: np.ndarray  # (E, 3) int64: frame, box row i, box row j
    num_nodes: int
    keys: np.ndarray  # (G, 4) int64: room, configuration, instance i, instance j of each group

    @property
    def num_edges(self) -> int:
        return self.offsets.size - 1 - self.num_nodes


@dataclass(frozen=True)
class ObjectGroups:
    """Per (room, instance) seen in >= 2 configurations: blocks of box rows, one block per configuration.

    Group g owns blocks block_offsets[g]:block_offsets[g + 1]; block b owns rows[row_offsets[b]:...[b + 1]].
    """

    block_offsets: np.ndarray
    row_offsets: np.ndarray
    rows: np.ndarray

    @property
    def num_groups(self) -> int:
        return self.block_offsets.size - 1


def frame_box_starts(box_frame: np.ndarray, num_frames: int) -> np.ndarray:
    """(num_frames + 1,) int64 starts: frame f's boxes are rows [starts[f], starts[f + 1]) of the sorted
    `box_frame`."""
    return np.searchsorted(box_frame, np.arange(num_frames + 1), side="left").astype(np.int64)


def scene_groups(a: dict[str, np.ndarray]) -> SceneGroups:
    """The scene groups of a training set's arrays (`frame_room`, `frame_configuration`, `box_frame`,
    `box_instance`): every ordered pair of boxes of a frame, grouped by (room, configuration, instance i,
    instance j), groups seen in fewer than two frames dropped, node groups first."""
    num_frames = a["frame_room"].size
    starts = frame_box_starts(a["box_frame"], num_frames)
    counts = np.diff(starts)
    # All ordered pairs of box rows within each frame (n^2 per frame, i == j included).
    pair_frames = np.repeat(np.arange(num_frames), counts**2)
    first = np.repeat(starts[:-1], counts**2)
    pair_start = np.repeat(np.cumsum(counts**2) - counts**2, counts**2)
    within = np.arange(pair_frames.size) - pair_start
    reps = np.repeat(counts, counts**2)
    row_i = first + within // np.maximum(reps, 1)
    row_j = first + within % np.maximum(reps, 1)
    inst = a["box_instance"].astype(np.int64)
    keys = np.stack(
        [
            (inst[row_i] != inst[row_j]).astype(np.int64),  # nodes sort first
            a["frame_room"][pair_frames],
            a["frame_configuration"][pair_frames].astype(np.int64),
            inst[row_i],
            inst[row_j],
        ],
        axis=1,
    )
    if keys.shape[0] == 0:
        return SceneGroups(np.zeros(1, np.int64), np.zeros((0, 3), np.int64), 0, np.zeros((0, 4), np.int64))
    uniq, inverse, sizes = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    # An instance appears once per frame, so a group's size is its number of distinct frames.
    good = sizes >= 2
    remap = np.full(uniq.shape[0], -1, np.int64)
    remap[good] = np.arange(int(good.sum()))
    gid = remap[inverse]
    sel = np.nonzero(gid >= 0)[0]
    order = sel[np.argsort(gid[sel], kind="stable")]
    entries = np.stack([pair_frames[order], row_i[order], row_j[order]], axis=1).astype(np.int64)
    offsets = np.zeros(int(good.sum()) + 1, np.int64)
    offsets[1:] = np.cumsum(sizes[good])
    num_nodes = int((uniq[good, 0] == 0).sum())
    return SceneGroups(offsets, entries, num_nodes, uniq[good, 1:].astype(np.int64))


def object_groups(a: dict[str, np.ndarray]) -> ObjectGroups:
    """The object groups of a training set's arrays: the box rows of each (room, instance) seen in at least
    two configurations, one block per configuration."""
    bf = a["box_frame"].astype(np.int64)
    keys = np.stack(
        [
            a["frame_room"][bf],
            a["box_instance"].astype(np.int64),
            a["frame_configuration"][bf].astype(np.int64),
        ],
        axis=1,
    )
    if keys.shape[0] == 0:
        return ObjectGroups(np.zeros(1, np.int64), np.zeros(1, np.int64), np.zeros(0, np.int64))
    order = np.lexsort((keys[:, 2], keys[:, 1], keys[:, 0]))
    k = keys[order]
    new_block = np.ones(k.shape[0], bool)
    new_block[1:] = np.any(k[1:] != k[:-1], axis=1)
    block_start = np.nonzero(new_block)[0]
    block_key = k[block_start]
    new_group = np.ones(block_key.shape[0], bool)
    new_group[1:] = np.any(block_key[1:, :2] != block_key[:-1, :2], axis=1)
    group_start = np.nonzero(new_group)[0]
    blocks_per_group = np.diff(np.append(group_start, block_key.shape[0]))
    keep_group = blocks_per_group >= 2  # seen in at least two configurations
    block_ranges = np.append(block_start, k.shape[0])
    rows: list[np.ndarray] = []
    row_offsets = [0]
    block_offsets = [0]
    for g in np.nonzero(keep_group)[0]:
        b0 = group_start[g]
        for b in range(b0, b0 + blocks_per_group[g]):
            chunk = order[block_ranges[b] : block_ranges[b + 1]]
            rows.append(chunk)
            row_offsets.append(row_offsets[-1] + chunk.size)
        block_offsets.append(block_offsets[-1] + int(blocks_per_group[g]))
    return ObjectGroups(
        np.asarray(block_offsets, np.int64),
        np.asarray(row_offsets, np.int64),
        np.concatenate(rows).astype(np.int64) if rows else np.zeros(0, np.int64),
    )


__all__ = ["ObjectGroups", "SceneGroups", "frame_box_starts", "object_groups", "scene_groups"]
