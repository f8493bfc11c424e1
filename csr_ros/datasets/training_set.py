"""The scene/object encoders' training set, generated from the simulator's training rooms.

`build_training_set` captures `configurations` x `poses` random-pose frames per training room
(`sim.captures.capture_room`), keeps the boxes of at least 0.8% of the image (the paper's training cut) and
writes everything into ONE .npz (`datasets.npz`): every frame as JPEG bytes, concatenated, with offsets;
per-frame (room, configuration, pose) arrays; per-box arrays (frame, box, instance id, pickupable), sorted by
frame; and a JSON metadata member. `TrainingSet.load` reads it back and precomputes the positive groups for
MoCo (`datasets.groups`):

- scene positives: the same ORDERED pair of instances (i, j) in the same (room, configuration), seen from two
  different frames; i == j are node groups, i != j edge groups; batches alternate nodes and edges 50/50;
- object positives: the same instance in two different configurations of the same room.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np

from csr_ros.datasets.groups import frame_box_starts, object_groups, scene_groups
from csr_ros.datasets.npz import (
    DEFAULT_CACHE_FRAMES,
    DEFAULT_JPEG_QUALITY,
    FRAME_MEMBERS,
    DatasetError,
    FrameStore,
    NpzSet,
    Progress,
    check_split,
    run_build,
    set_metadata,
    write_set,
)
from csr_ros.sim.captures import DEFAULT_CONFIGURATIONS, DEFAULT_POSES, capture_room

TRAINING_FORMAT = "csr_ros.training_set"
TRAINING_VERSION = 1
TRAIN_MIN_BOX_FRACTION = 0.008  # the paper drops boxes under 0.8% of the image for training


def _fmt_duration(seconds: float) -> str:
    seconds = max(0.0, float(seconds))
    if seconds < 90:
        return f"{seconds:.1f} s"
    return f"{int(seconds // 60)} min {int(seconds % 60):02d} s"


def build_training_set(
    room_seeds: Sequence[int],
    out_path: str | Path,
    configurations: int = DEFAULT_CONFIGURATIONS,
    poses: int = DEFAULT_POSES,
    min_box_fraction: float = TRAIN_MIN_BOX_FRACTION,
    jpeg_quality: int = DEFAULT_JPEG_QUALITY,
    image_size: int = 224,
    progress: Progress | None = print,
) -> dict:
    """Capture the training rooms and write the training set to `out_path`; returns its metadata.

    Every room seed must be in the train split (ValueError otherwise). Frames with no box are kept (they cost
    little and keep the pose sampling of the simulator intact) but join no group.
    """
    seeds = check_split(room_seeds, {"train"}, "build_training_set")
    if not 0.0 <= min_box_fraction <= 1.0:
        raise ValueError(f"min_box_fraction must be in [0, 1], got {min_box_fraction!r}")
    if not 1 <= jpeg_quality <= 100:
        raise ValueError(f"jpeg_quality must be in [1, 100], got {jpeg_quality!r}")
    say = progress or (lambda _msg: None)
    start = time.monotonic()
    store = FrameStore(jpeg_quality)
    box_frame: list[np.ndarray] = []
    box_xyxy: list[np.ndarray] = []
    box_inst: list[np.ndarray] = []
    box_pick: list[np.ndarray] = []
    n_boxes = 0
    min_area = min_box_fraction * image_size * image_size - 1e-9
    for r, seed in enumerate(seeds):
        for cap in capture_room(seed, configurations, poses, min_box_fraction, image_size):
            # capture_room applies the cut already; re-applying it makes the file's guarantee explicit.
            area = (cap.boxes[:, 2] - cap.boxes[:, 0]) * (cap.boxes[:, 3] - cap.boxes[:, 1])
            keep = area >= min_area
            k = store.add(seed, cap.configuration, cap)
            box_frame.append(np.full(int(keep.sum()), k, np.int32))
            box_xyxy.append(cap.boxes[keep].astype(np.float32))
            box_inst.append(cap.instance_ids[keep].astype(np.int32))
            box_pick.append(cap.pickupable[keep].astype(bool))
            n_boxes += int(keep.sum())
        elapsed = time.monotonic() - start
        eta = elapsed / (r + 1) * (len(seeds) - r - 1)
        say(
            f"build_training_set: room {r + 1}/{len(seeds)} (seed {seed}): {len(store)} frames, "
            f"{n_boxes} boxes, elapsed {_fmt_duration(elapsed)}, ETA {_fmt_duration(eta)}"
        )
    arrays = {
        **store.arrays(with_moved=False),
        "box_frame": np.concatenate(box_frame) if box_frame else np.zeros(0, np.int32),
        "box_xyxy": np.concatenate(box_xyxy).reshape(-1, 4) if box_xyxy else np.zeros((0, 4), np.float32),
        "box_instance": np.concatenate(box_inst) if box_inst else np.zeros(0, np.int32),
        "box_pickupable": np.concatenate(box_pick) if box_pick else np.zeros(0, bool),
    }
    groups = scene_groups(arrays)
    objects = object_groups(arrays)
    meta = set_metadata(
        TRAINING_FORMAT,
        TRAINING_VERSION,
        seeds,
        start,
        configurations=int(configurations),
        poses_per_configuration=int(poses),
        min_box_fraction=float(min_box_fraction),
        image_size=int(image_size),
        jpeg_quality=int(jpeg_quality),
        num_frames=len(store),
        num_boxes=n_boxes,
        num_node_groups=int(groups.num_nodes),
        num_edge_groups=int(groups.num_edges),
        num_object_groups=int(objects.num_groups),
    )
    size = write_set(out_path, arrays, meta)
    say(
        f"build_training_set: wrote {out_path}: {meta['num_frames']} frames, {n_boxes} boxes "
        f"({n_boxes / max(1, len(store)):.2f} per frame), {groups.num_nodes} node groups, "
        f"{groups.num_edges} edge groups, {objects.num_groups} object groups, {size / 1e6:.1f} MB, "
        f"generated in {_fmt_duration(meta['generation_s'])}"
    )
    return meta


# ---------------------------------------------------------------------------------------------- loading


@dataclass(frozen=True)
class PairIndices:
    """A batch of (frame, box i, box j) samples: `box_i`/`box_j` index the set's box rows, `rect_i`/`rect_j`
    are those boxes (float32 px [x0, y0, x1, y1), exclusive max); `is_node` marks i == j samples; `group`
    identifies the positive group (same value in query and key; samples of one group in a batch are not
    negatives of each other)."""

    frames: np.ndarray
    box_i: np.ndarray
    box_j: np.ndarray
    rect_i: np.ndarray
    rect_j: np.ndarray
    is_node: np.ndarray
    group: np.ndarray

    def __len__(self) -> int:
        return int(self.frames.size)


@dataclass(frozen=True)
class FramePairIndices:
    """A frame-grouped batch: `query_frames[f]` and `key_frames[f]` are two views (training-set frame
    indices) of frame pair f, and pair p is the ordered box pair (box_i, box_j) of query frame
    `query_slot[p]` and its positive, the same instances' boxes in key frame `key_slot[p]`
    (`query_slot == key_slot`: one slot per frame pair). Every pair of a frame can then come from one
    backbone pass of that frame. `group` as in `PairIndices` (equal: the same positive, never negatives)."""

    query_frames: np.ndarray
    key_frames: np.ndarray
    slot: np.ndarray
    query_box_i: np.ndarray
    query_box_j: np.ndarray
    key_box_i: np.ndarray
    key_box_j: np.ndarray
    is_node: np.ndarray
    group: np.ndarray

    def __len__(self) -> int:
        return int(self.slot.size)


def _concat_pairs(a: PairIndices, b: PairIndices) -> PairIndices:
    return PairIndices(
        *(np.concatenate([getattr(a, f.name), getattr(b, f.name)]) for f in fields(PairIndices))
    )


class TrainingSet(NpzSet):
    """A loaded training set: frames, boxes, and the positive groups for scene and object MoCo."""

    FORMAT = TRAINING_FORMAT
    VERSION = TRAINING_VERSION
    MEMBERS = (*FRAME_MEMBERS, "box_frame", "box_xyxy", "box_instance", "box_pickupable")

    def __init__(self, meta: dict, arrays: dict[str, np.ndarray], cache_frames: int = DEFAULT_CACHE_FRAMES):
        self.frame_room = arrays["frame_room"].astype(np.int64)
        self.frame_configuration = arrays["frame_configuration"].astype(np.int64)
        self.frame_pose = arrays["frame_pose"].astype(np.float32)
        self.box_frame = arrays["box_frame"].astype(np.int64)
        self.box_xyxy = arrays["box_xyxy"].astype(np.float32)
        self.box_instance = arrays["box_instance"].astype(np.int64)
        self.box_pickupable = arrays["box_pickupable"].astype(bool)
        f, b = self.frame_room.size, self.box_frame.size
        if self.frame_configuration.shape != (f,) or self.frame_pose.shape != (f, 4):
            raise DatasetError("per-frame arrays have inconsistent lengths")
        if (
            self.box_xyxy.shape != (b, 4)
            or self.box_instance.shape != (b,)
            or self.box_pickupable.shape != (b,)
        ):
            raise DatasetError("per-box arrays have inconsistent lengths")
        if b and (np.any(np.diff(self.box_frame) < 0) or self.box_frame[0] < 0 or self.box_frame[-1] >= f):
            raise DatasetError("box frame indices are out of range or not sorted")
        super().__init__(meta, arrays, cache_frames)
        if len(self.frames) != f:
            raise DatasetError(f"{len(self.frames)} JPEG frames but {f} per-frame records")
        self.frame_box_start = frame_box_starts(self.box_frame, f)
        self._scene = scene_groups(arrays)
        self._objects = object_groups(arrays)
        self._group_index: dict[tuple[int, ...], int] | None = None

    # ------------------------------------------------------------------------------------- statistics

    @property
    def num_frames(self) -> int:
        return int(self.frame_room.size)

    @property
    def num_boxes(self) -> int:
        return int(self.box_frame.size)

    @property
    def num_node_groups(self) -> int:
        return self._scene.num_nodes

    @property
    def num_edge_groups(self) -> int:
        return self._scene.num_edges

    @property
    def num_object_groups(self) -> int:
        return self._objects.num_groups

    @property
    def room_seeds(self) -> list[int]:
        return [int(s) for s in self.meta["room_seeds"]]

    def scene_group(self, group: int) -> np.ndarray:
        """(n, 3) int64 rows (frame, box row i, box row j) of one scene group (node groups come first)."""
        o = self._scene.offsets
        return self._scene.entries[o[group] : o[group + 1]]

    def scene_group_ids(
        self, room: np.ndarray, configuration: np.ndarray, inst_i: np.ndarray, inst_j: np.ndarray
    ) -> np.ndarray:
        """The scene group of each (room, configuration, instance i, instance j), -1 where there is none."""
        if self._group_index is None:
            self._group_index = {tuple(k): g for g, k in enumerate(self._scene.keys.tolist())}
        rows = zip(
            np.asarray(room).tolist(),
            np.asarray(configuration).tolist(),
            np.asarray(inst_i).tolist(),
            np.asarray(inst_j).tolist(),
            strict=True,
        )
        return np.asarray([self._group_index.get(r, -1) for r in rows], np.int64)

    def object_group(self, group: int) -> list[np.ndarray]:
        """Box rows of one object group, one array per configuration it was seen in."""
        og = self._objects
        return [
            og.rows[og.row_offsets[b] : og.row_offsets[b + 1]]
            for b in range(og.block_offsets[group], og.block_offsets[group + 1])
        ]

    def boxes_of(self, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """Boxes (n, 4) and instance ids (n,) of one frame."""
        s, e = self.frame_box_start[frame], self.frame_box_start[frame + 1]
        return self.box_xyxy[s:e], self.box_instance[s:e]

    def statistics(self) -> dict:
        """Sizes for reporting: frames, boxes, pairs per frame, group counts and sizes."""
        per_frame = np.diff(self.frame_box_start)
        sizes = np.diff(self._scene.offsets)
        n = self._scene.num_nodes
        return {
            "frames": self.num_frames,
            "boxes": self.num_boxes,
            "boxes_per_frame": float(per_frame.mean()) if per_frame.size else 0.0,
            "frames_without_boxes": int((per_frame == 0).sum()),
            "ordered_pairs_per_frame": float((per_frame**2).mean()) if per_frame.size else 0.0,
            "node_groups": self.num_node_groups,
            "edge_groups": self.num_edge_groups,
            "object_groups": self.num_object_groups,
            "frames_per_node_group": float(sizes[:n].mean()) if n else 0.0,
            "frames_per_edge_group": float(sizes[n:].mean()) if sizes.size > n else 0.0,
        }

    # --------------------------------------------------------------------------------------- sampling

    def _batch(self, frames: np.ndarray, bi: np.ndarray, bj: np.ndarray, group: np.ndarray) -> PairIndices:
        return PairIndices(
            frames=frames.astype(np.int64),
            box_i=bi.astype(np.int64),
            box_j=bj.astype(np.int64),
            rect_i=self.box_xyxy[bi],
            rect_j=self.box_xyxy[bj],
            is_node=self.box_instance[bi] == self.box_instance[bj],
            group=group.astype(np.int64),
        )

    def _groups_by_room(self) -> tuple[np.ndarray, list[np.ndarray], list[np.ndarray]]:
        """Rooms of the set, and per room the ids of its node groups and of its edge groups."""
        if not hasattr(self, "_room_groups"):
            sc = self._scene
            total = sc.offsets.size - 1
            first_frames = sc.entries[sc.offsets[:total], 0] if total else np.zeros(0, np.int64)
            group_room = self.frame_room[first_frames]
            rooms = np.unique(group_room)
            ids = np.arange(total)
            nodes = [ids[(group_room == r) & (ids < self.num_node_groups)] for r in rooms]
            edges = [ids[(group_room == r) & (ids >= self.num_node_groups)] for r in rooms]
            self._room_groups = (rooms, nodes, edges)
        return self._room_groups

    def _draw_groups(
        self, rng: np.random.Generator, n_nodes: int, n_edges: int, rooms_per_batch: int
    ) -> np.ndarray:
        """Group ids for a batch (nodes at even, edges at odd positions), from `rooms_per_batch` rooms."""
        group = np.empty(n_nodes + n_edges, np.int64)
        if rooms_per_batch <= 0:
            group[0::2] = rng.integers(0, self.num_node_groups, n_nodes)
            group[1::2] = self.num_node_groups + rng.integers(0, max(1, self.num_edge_groups), n_edges)
            return group
        rooms, nodes, edges = self._groups_by_room()
        usable = [k for k in range(len(rooms)) if nodes[k].size and edges[k].size]
        if not usable:
            raise ValueError("no room has both node and edge groups")
        chosen = rng.choice(usable, size=min(rooms_per_batch, len(usable)), replace=False)
        slot_room = chosen[np.arange(group.size) % chosen.size]
        for position, k in enumerate(slot_room):
            pool = nodes[k] if position % 2 == 0 else edges[k]
            group[position] = pool[rng.integers(0, pool.size)]
        return group

    def sample_scene_pairs(
        self, rng: np.random.Generator, batch: int, rooms_per_batch: int = 0
    ) -> tuple[PairIndices, PairIndices]:
        """Query and key batches of scene positives: the same ordered pair (i, j) in one configuration from
        two different frames. Even batch positions are nodes, odd positions edges (the paper's 50/50
        alternation); groups are drawn uniformly, then two distinct frames of the group.

        With rooms_per_batch > 0 the groups of a batch come from that many rooms only, so the negatives
        queued next to a pair include the same rooms' other pairs and other configurations: the hard
        negatives that make the embedding depend on where objects are, not only on what they look like.
        """
        if batch < 1:
            raise ValueError(f"batch must be >= 1, got {batch}")
        n_nodes = (batch + 1) // 2
        n_edges = batch - n_nodes
        if self.num_node_groups == 0 or (n_edges and self.num_edge_groups == 0):
            raise ValueError(
                f"the set has {self.num_node_groups} node and {self.num_edge_groups} edge groups; "
                "scene pairs need both (generate more poses or rooms)"
            )
        group = self._draw_groups(rng, n_nodes, n_edges, rooms_per_batch)
        start = self._scene.offsets[group]
        size = self._scene.offsets[group + 1] - start
        a = rng.integers(0, size)
        b = rng.integers(0, size - 1)
        b = b + (b >= a)  # a different member of the group, i.e. a different frame
        q = self._scene.entries[start + a]
        k = self._scene.entries[start + b]
        return self._batch(q[:, 0], q[:, 1], q[:, 2], group), self._batch(k[:, 0], k[:, 1], k[:, 2], group)

    def sample_object_pairs(
        self, rng: np.random.Generator, batch: int, pickupable_only: bool = False
    ) -> tuple[PairIndices, PairIndices]:
        """Query and key node batches of the same instance in two different configurations of one room
        (the object encoder's positives); groups uniformly, then two distinct configurations, then a random
        frame in each. pickupable_only leaves the receptacles out."""
        if batch < 1:
            raise ValueError(f"batch must be >= 1, got {batch}")
        og = self._objects
        candidates = np.arange(og.num_groups)
        if pickupable_only and candidates.size:
            first_rows = og.rows[og.row_offsets[og.block_offsets[:-1]]]
            candidates = candidates[self.box_pickupable[first_rows]]
        if candidates.size == 0:
            kind = "pickupable instance" if pickupable_only else "instance"
            raise ValueError(f"the set has no {kind} seen in two configurations; object pairs need them")
        group = candidates[rng.integers(0, candidates.size, batch)]
        b0 = og.block_offsets[group]
        nb = og.block_offsets[group + 1] - b0
        a = rng.integers(0, nb)
        b = rng.integers(0, nb - 1)
        b = b + (b >= a)  # a different configuration

        def pick(block: np.ndarray) -> np.ndarray:
            lo = og.row_offsets[block]
            return og.rows[lo + rng.integers(0, og.row_offsets[block + 1] - lo)]

        rq, rk = pick(b0 + a), pick(b0 + b)
        return (
            self._batch(self.box_frame[rq], rq, rq, group),
            self._batch(self.box_frame[rk], rk, rk, group),
        )

    def _common_rows(self, a: int, b: int) -> tuple[np.ndarray, np.ndarray]:
        """Box rows of frames a and b that show the same instances, aligned (row_a[k] ~ row_b[k])."""
        sa, ea = self.frame_box_start[a], self.frame_box_start[a + 1]
        sb, eb = self.frame_box_start[b], self.frame_box_start[b + 1]
        _, ia, ib = np.intersect1d(
            self.box_instance[sa:ea], self.box_instance[sb:eb], assume_unique=True, return_indices=True
        )
        return sa + ia, sb + ib

    def sample_frame_pairs(
        self, rng: np.random.Generator, batch: int, frame_pairs: int, across_configurations: bool
    ) -> tuple[PairIndices, PairIndices]:
        """Positives drawn frame pair by frame pair, so a batch holds every object of two views at once.

        Each of `frame_pairs` draws picks two frames of one room that share objects: in the same
        configuration from two poses (scene encoder: nodes and edges of the shared instances), or in two
        configurations (object encoder, across_configurations=True: nodes only). The batch's other keys are
        then the other objects of the same view, the hardest negatives there are and exactly the choice the
        graph builder (and the change detector) has to make. Slots a draw cannot fill are filled by the
        uniform samplers. `group` is a key of (room, configuration, instance i, instance j) for scene
        samples and (room, instance) for object samples, so equal samples are never each other's negative.
        """
        if batch < 1 or frame_pairs < 1:
            raise ValueError(f"batch and frame_pairs must be >= 1, got {batch} and {frame_pairs}")
        quota = -(-batch // frame_pairs)
        q_rows: list[np.ndarray] = []
        k_rows: list[np.ndarray] = []
        filled = 0
        for _ in range(frame_pairs):
            if filled >= batch:
                break
            if across_configurations:
                og = self._objects
                if og.num_groups == 0:
                    break
                g = int(rng.integers(0, og.num_groups))
                b0, nb = og.block_offsets[g], og.block_offsets[g + 1] - og.block_offsets[g]
                x = int(rng.integers(0, nb))
                y = int(rng.integers(0, nb - 1))
                y += y >= x
                rows = [og.rows[og.row_offsets[b0 + c] : og.row_offsets[b0 + c + 1]] for c in (x, y)]
                fa, fb = (int(self.box_frame[r[rng.integers(0, r.size)]]) for r in rows)
            else:
                if self.num_node_groups == 0:
                    break
                entries = self.scene_group(int(rng.integers(0, self.num_node_groups)))
                x = int(rng.integers(0, len(entries)))
                y = int(rng.integers(0, len(entries) - 1))
                y += y >= x
                fa, fb = int(entries[x, 0]), int(entries[y, 0])
            ra, rb = self._common_rows(fa, fb)
            n = ra.size
            take = min(quota, batch - filled)
            if across_configurations:
                pick = rng.permutation(n)[:take]
                qi = qj = ra[pick]
                ki = kj = rb[pick]
            else:
                # Nodes and edges of the shared instances, half and half where both exist.
                nodes = rng.permutation(n)
                edges = rng.permutation(n * n)
                edges = edges[edges // n != edges % n] if n > 1 else edges[:0]
                n_nodes = min(nodes.size, max((take + 1) // 2, take - edges.size))
                n_edges = min(edges.size, take - n_nodes)
                ii = np.concatenate([nodes[:n_nodes], edges[:n_edges] // n]).astype(np.int64)
                jj = np.concatenate([nodes[:n_nodes], edges[:n_edges] % n]).astype(np.int64)
                qi, qj, ki, kj = ra[ii], ra[jj], rb[ii], rb[jj]
            q_rows.append(np.stack([np.full(qi.size, fa), qi, qj], axis=1))
            k_rows.append(np.stack([np.full(ki.size, fb), ki, kj], axis=1))
            filled += qi.size
        q = np.concatenate(q_rows) if q_rows else np.zeros((0, 3), np.int64)
        k = np.concatenate(k_rows) if k_rows else np.zeros((0, 3), np.int64)
        query, key = (
            self._batch(q[:, 0], q[:, 1], q[:, 2], q[:, 0]),
            self._batch(k[:, 0], k[:, 1], k[:, 2], k[:, 0]),
        )
        if len(query) < batch:
            rest = batch - len(query)
            if across_configurations:
                extra_q, extra_k = self.sample_object_pairs(rng, rest)
            else:
                extra_q, extra_k = self.sample_scene_pairs(rng, rest)
            query, key = _concat_pairs(query, extra_q), _concat_pairs(key, extra_k)
        group = self._sample_keys(query, across_configurations)
        return replace(query, group=group), replace(key, group=group)

    def sample_frame_groups(
        self,
        rng: np.random.Generator,
        frame_pairs: int,
        max_pairs: int,
        across_configurations: bool = False,
        per_scene: int = 1,
    ) -> FramePairIndices:
        """`frame_pairs` frame pairs, each with up to `max_pairs` of the positives the two views share, for
        encoders that embed every pair of a frame from one backbone pass (`FramePairIndices`).

        Scene (across_configurations=False): two poses of one (room, configuration), i.e. the same objects
        seen from two points of one trajectory; every shared instance is a node positive (view invariance,
        what within-trajectory matching needs), then ordered edges of shared instances fill the rest, drawn
        at random. Object (True): one instance's room in two configurations, nodes only. The other pairs of
        the same view are the hardest in-batch negatives. Draws whose views share nothing are redrawn.

        Scene only: `per_scene` > 1 draws that many consecutive frame pairs from one (room, configuration),
        so the in-batch negatives of a node are mostly the other objects of its room seen from other poses,
        the look-alikes within-trajectory matching must tell apart (the queue's keys, from other rooms, are
        told apart by the floor and walls alone); the same object in another frame pair shares its group and
        is masked, never a negative."""
        if frame_pairs < 1 or max_pairs < 1:
            raise ValueError(f"frame_pairs and max_pairs must be >= 1, got {frame_pairs} and {max_pairs}")
        if per_scene < 1 or (per_scene > 1 and across_configurations):
            raise ValueError(f"per_scene must be >= 1, and 1 across configurations; got {per_scene}")
        if (self._objects.num_groups if across_configurations else self.num_node_groups) == 0:
            what = "instance seen in two configurations" if across_configurations else "node group"
            raise ValueError(f"the set has no {what}; frame groups need them")
        qf, kf, slot, rows = [], [], [], []
        attempts = 0
        scene = 0
        while len(qf) < frame_pairs:
            attempts += 1
            if attempts > 100 * frame_pairs:
                raise ValueError("could not draw frame pairs that share an object")
            if across_configurations:
                og = self._objects
                g = int(rng.integers(0, og.num_groups))
                b0 = og.block_offsets[g]
                x = int(rng.integers(0, og.block_offsets[g + 1] - b0))
                y = int(rng.integers(0, og.block_offsets[g + 1] - b0 - 1))
                y += y >= x
                blocks = [og.rows[og.row_offsets[b0 + c] : og.row_offsets[b0 + c + 1]] for c in (x, y)]
                fa, fb = (int(self.box_frame[r[rng.integers(0, r.size)]]) for r in blocks)
            else:
                if len(qf) % per_scene == 0:  # a group's first frame pair draws its room
                    scene = int(rng.integers(0, self.num_node_groups))
                entries = self.scene_group(scene)
                x = int(rng.integers(0, len(entries)))
                y = int(rng.integers(0, len(entries) - 1))
                y += y >= x
                fa, fb = int(entries[x, 0]), int(entries[y, 0])
            ra, rb = self._common_rows(fa, fb)
            n = ra.size
            if n == 0:
                continue
            nodes = rng.permutation(n)[:max_pairs]
            ii, jj = nodes, nodes
            if not across_configurations and n > 1 and nodes.size < max_pairs:
                edges = rng.permutation(n * n)
                edges = edges[edges // n != edges % n][: max_pairs - nodes.size]
                ii = np.concatenate([nodes, edges // n])
                jj = np.concatenate([nodes, edges % n])
            rows.append(np.stack([ra[ii], ra[jj], rb[ii], rb[jj]], axis=1))
            slot.append(np.full(ii.size, len(qf), np.int64))
            qf.append(fa)
            kf.append(fb)
        r = np.concatenate(rows).astype(np.int64)
        s = np.concatenate(slot)
        query_frames = np.asarray(qf, np.int64)
        return FramePairIndices(
            query_frames=query_frames,
            key_frames=np.asarray(kf, np.int64),
            slot=s,
            query_box_i=r[:, 0],
            query_box_j=r[:, 1],
            key_box_i=r[:, 2],
            key_box_j=r[:, 3],
            is_node=self.box_instance[r[:, 0]] == self.box_instance[r[:, 1]],
            group=self._pair_keys(query_frames[s], r[:, 0], r[:, 1], across_configurations),
        )

    def _sample_keys(self, pairs: PairIndices, object_level: bool) -> np.ndarray:
        return self._pair_keys(pairs.frames, pairs.box_i, pairs.box_j, object_level)

    def _pair_keys(
        self, frames: np.ndarray, box_i: np.ndarray, box_j: np.ndarray, object_level: bool
    ) -> np.ndarray:
        room = self.frame_room[frames]
        inst_i, inst_j = self.box_instance[box_i], self.box_instance[box_j]
        if object_level:
            return room.astype(np.int64) * 4096 + inst_i.astype(np.int64)
        return pair_keys(room, self.frame_configuration[frames], inst_i, inst_j)


def pair_keys(
    room: np.ndarray, configuration: np.ndarray, inst_i: np.ndarray, inst_j: np.ndarray
) -> np.ndarray:
    """One int64 key per (room, configuration, instance i, instance j): the `group` of scene samples drawn
    frame by frame, so that a sample from elsewhere (a training triplet) of that pair gets the same key."""
    room, configuration, inst_i, inst_j = (
        np.asarray(a).astype(np.int64) for a in (room, configuration, inst_i, inst_j)
    )
    return ((room * 64 + configuration) * 4096 + inst_i) * 4096 + inst_j


__all__ = [
    "TRAINING_FORMAT",
    "TRAINING_VERSION",
    "FramePairIndices",
    "PairIndices",
    "TrainingSet",
    "pair_keys",
    "build_training_set",
    "main",
]


# --------------------------------------------------------------------------------------------------- CLI


def main(argv: Sequence[str] | None = None) -> int:
    """build_dataset --rooms N [--first-seed 0] --out data/train.npz [--configurations 5 --poses 20]."""
    p = argparse.ArgumentParser(
        prog="build_dataset", description="Generate the encoders' training set from training rooms."
    )
    p.add_argument("--rooms", type=int, required=True, help="number of training rooms")
    p.add_argument("--first-seed", type=int, default=0, help="first room seed (train split: [0, 100000))")
    p.add_argument("--out", type=Path, default=Path("data/train.npz"), help="output .npz")
    p.add_argument("--configurations", type=int, default=DEFAULT_CONFIGURATIONS)
    p.add_argument("--poses", type=int, default=DEFAULT_POSES, help="poses per configuration")
    p.add_argument("--min-box-fraction", type=float, default=TRAIN_MIN_BOX_FRACTION)
    p.add_argument("--jpeg-quality", type=int, default=DEFAULT_JPEG_QUALITY)
    args = p.parse_args(argv)
    if args.rooms < 1:
        p.error("--rooms must be >= 1")
    return run_build(
        "build_dataset",
        build_training_set,
        range(args.first_seed, args.first_seed + args.rooms),
        args.out,
        configurations=args.configurations,
        poses=args.poses,
        min_box_fraction=args.min_box_fraction,
        jpeg_quality=args.jpeg_quality,
    )


if __name__ == "__main__":
    sys.exit(main())
