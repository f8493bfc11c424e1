"""Held-out evaluation sets for the encoders, from VAL/TEST rooms only (training seeds are refused).

- Retrieval triplets (`build_retrieval_triplets`): a query pair (i, j) in frame A of configuration 0; the
  positive is the same pair from another pose B; the negative is pose B re-rendered after ONE object of the
  pair was moved to another free spot (teleported, settled): positive and negative differ by that move only.
  An encoder passes a triplet when sim(query, positive) > sim(query, negative).
- Linear-probe sets (`build_probe_sets`): ordered pairs (i, j) of a frame labelled from the simulator's
  contacts (`RoomWorld.supporting_receptacle`): [support] 0 = i supports j, 1 = j supports i, 2 = unrelated;
  [sibling] 0 = i and j rest on the same receptacle, 1 = on different ones. Each task is balanced by seeded
  subsampling and split 80/20 (stratified by class) into train/test.

- Object-matching views (`build_object_matching_set`): views of every instance seen in two states of a room
  (the walkthrough and unshuffle of its episode, or two configurations); the object encoder must match each
  state-0 view to a view of the same instance in state 1 among the views of that room's instances seen in
  both states (change detection's matching across trajectories).

All are one .npz (no pickle) in the style of `model.dataset`: JPEG bytes + offsets, per-frame and
per-sample arrays, and a JSON metadata member.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from csr_ros.core.types import AgentPose, Phase
from csr_ros.datasets.training_set import (
    DEFAULT_CACHE_FRAMES,
    DEFAULT_JPEG_QUALITY,
    DatasetError,
    JpegFrames,
    Progress,
    check_split,
    encode_jpeg,
    metadata_array,
    pack_jpegs,
    read_npz,
    write_npz_atomic,
)
from csr_ros.sim.agent import GridNavigator
from csr_ros.sim.boxes import DEFAULT_MIN_FRACTION, boxes_from_mask
from csr_ros.sim.captures import training_poses
from csr_ros.sim.episode import make_episode
from csr_ros.sim.rooms import SEED_SPLITS, configure_room, generate_room
from csr_ros.sim.world import RoomWorld, yaw_quat

RETRIEVAL_FORMAT = "csr_ros.retrieval_triplets"
PROBE_FORMAT = "csr_ros.probe_sets"
OBJECT_MATCHING_FORMAT = "csr_ros.object_matching"
HELDOUT_VERSION = 1
HELDOUT_SPLITS = {"val", "test"}

PROBE_TASKS: dict[str, tuple[str, ...]] = {
    "support": ("i_supports_j", "j_supports_i", "unrelated"),
    "sibling": ("same_receptacle", "unrelated"),
}
TRAIN_FRACTION = 0.8

# Negatives: the moved object's box must change this much, the pair's other object's box barely at all.
MOVED_MAX_IOU = 0.5
KEPT_MIN_IOU = 0.9
OTHERS_MAX_SHIFT_M = 0.02  # a move that knocks another object by more than this is discarded
FAR_MOVE_M = 0.3  # preferred when such a spot is in view
MIN_MOVE_M = 0.1  # metres; the box test (IoU < MOVED_MAX_IOU) decides whether the move shows
MOVE_TRIES = 4  # settled moves tried per negative
ATTEMPTS_PER_TRIPLET = 6  # negatives tried per room, per triplet asked for
SPOT_DRAWS = 6  # free-spot draws per visible surface (cheap: a projection test each)
SETTLE_S = 1.5  # simulated seconds; a dropped object rests well within this


@dataclass
class _Frame:
    pose: AgentPose
    rgb: np.ndarray
    boxes: np.ndarray
    ids: np.ndarray

    def box_of(self, inst: int) -> np.ndarray | None:
        hit = np.nonzero(self.ids == inst)[0]
        return self.boxes[hit[0]] if hit.size else None


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    w = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    h = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = w * h
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / union) if union > 0 else 0.0


def _render(world: RoomWorld, pose: AgentPose, min_box_fraction: float) -> _Frame:
    rgb, mask = world.render(pose)
    boxes, ids = boxes_from_mask(mask, min_box_fraction)
    return _Frame(pose, rgb, boxes, ids)


class _RoomViews:
    """A room's free floor and its random-pose frames. Poses are drawn as `sim.captures.capture_room` draws
    them, so these are the same kind of views the encoders are trained on, from rooms they never saw."""

    def __init__(self, seed: int) -> None:
        self.base = generate_room(seed)
        self.navigator = GridNavigator(self.base)
        self.floor = self.navigator.largest_component()
        if not self.floor:
            raise ValueError(f"room {seed} has no free floor")

    def frames(
        self, world: RoomWorld, rng: np.random.Generator, poses: int, min_box_fraction: float
    ) -> list[_Frame]:
        return [
            _render(world, p, min_box_fraction)
            for p in training_poses(self.navigator, self.floor, rng, poses)
        ]


def _configurations(
    seed: int,
    configurations: Sequence[int],
    poses: int,
    min_box_fraction: float,
    image_size: int,
    pose_seed: int | None = None,
) -> Iterator[tuple[RoomWorld, int, list[_Frame]]]:
    """Per configuration: the settled world (closed after the caller's step) and its random-pose frames,
    drawn from the room seed alone unless `pose_seed` is given (other views of the same room)."""
    room = _RoomViews(seed)
    for c in configurations:
        world = RoomWorld(configure_room(room.base, c), image_size=image_size)
        rng = np.random.default_rng([seed, c, 7] if pose_seed is None else [seed, c, 7, pose_seed])
        try:
            yield world, c, room.frames(world, rng, poses, min_box_fraction)
        finally:
            world.close()


def _episode_phases(
    seed: int, poses: int, min_box_fraction: float, image_size: int
) -> Iterator[tuple[RoomWorld, int, list[_Frame], set[int]]]:
    """The walkthrough (0) and unshuffle (1) states of the room's rearrangement episode (`make_episode(seed)`:
    the same room and light, 1-5 objects moved), each with its random-pose frames and the moved instances."""
    episode = make_episode(seed)
    room = _RoomViews(seed)
    world = RoomWorld(room.base, image_size=image_size)
    try:
        for phase in (Phase.WALKTHROUGH, Phase.UNSHUFFLE):
            world.arrange_objects(episode.poses(phase))
            rng = np.random.default_rng([seed, int(phase), 61])
            yield world, int(phase), room.frames(world, rng, poses, min_box_fraction), set(episode.moved)
    finally:
        world.close()


class _FrameStore:
    """JPEG-encoded frames with their room, configuration and pose, added as samples reference them."""

    def __init__(self, quality: int) -> None:
        self.quality = quality
        self.blobs: list[bytes] = []
        self.room: list[int] = []
        self.configuration: list[int] = []
        self.pose: list[tuple[float, float, float, float]] = []
        self.moved: list[bool] = []

    def add(self, seed: int, configuration: int, frame: _Frame, moved: bool = False) -> int:
        self.blobs.append(encode_jpeg(frame.rgb, self.quality))
        self.room.append(seed)
        self.configuration.append(configuration)
        p = frame.pose
        self.pose.append((p.x, p.y, p.yaw_deg, p.horizon_deg))
        self.moved.append(moved)
        return len(self.blobs) - 1

    def arrays(self) -> dict[str, np.ndarray]:
        data, offsets = pack_jpegs(self.blobs)
        return {
            "jpeg": data,
            "jpeg_offsets": offsets,
            "frame_room": np.asarray(self.room, np.int64),
            "frame_configuration": np.asarray(self.configuration, np.int32),
            "frame_pose": np.asarray(self.pose, np.float32).reshape(-1, 4),
            "frame_moved": np.asarray(self.moved, bool),
        }


def _meta(fmt: str, seeds: list[int], start: float, **extra: object) -> dict:
    return {
        "format": fmt,
        "version": HELDOUT_VERSION,
        "room_seeds": seeds,
        "generation_s": round(time.monotonic() - start, 3),
        "created_utc": datetime.now(UTC).isoformat(timespec="seconds"),
        **extra,
    }


# ------------------------------------------------------------------------------------------- retrieval


def _surfaces_seen(world: RoomWorld, frame: _Frame) -> list[tuple[int, int]]:
    recs = [int(i) for i in frame.ids if int(i) in world.receptacle_ids]
    return [(r, s) for r in recs for s in range(len(world.spec.receptacles[r].surfaces))]


def _in_view(world: RoomWorld, pose: AgentPose, point: np.ndarray, height: float) -> bool:
    """Whether an object standing at `point` (base centre) has its middle well inside the image from
    `pose` (the render decides the rest; this only saves settling spots that cannot be seen)."""
    uv, front = world.project(pose, np.asarray(point, float) + (0.0, 0.0, height / 2))
    margin = 0.06 * world.image_size
    return bool(front.all() and (uv >= margin).all() and (uv <= world.image_size - margin).all())


def _make_negative(
    world: RoomWorld,
    frame_b: _Frame,
    i: int,
    j: int,
    moved: int,
    rng: np.random.Generator,
    min_box_fraction: float,
    query_pose: AgentPose | None = None,
) -> tuple[_Frame, float, _Frame | None] | None:
    """Pose B re-rendered after `moved` (i or j) was moved to a free spot: the frame, the distance moved and,
    with `query_pose`, that pose re-rendered after the move too (None unless both objects show there); or None
    when no move within the budget keeps both visible, moves the box and leaves the rest in place.
    The world is restored to its state before the call in every case."""
    state = world.snapshot()
    before = {k: p.position.copy() for k, p in world.object_poses().items()}
    old = before[moved]
    seen = _surfaces_seen(world, frame_b)
    kept = j if moved == i else i
    height = world.spec.objects[moved - len(world.receptacle_ids)].height
    # Candidate spots are cheap (a projection test each); settling and rendering are not. Draw many, keep
    # those that project into B's image, and try the ones nearest the camera first: a far spot often leaves
    # the object under the box cut or hidden.
    spots: list[np.ndarray] = []
    # One surface at a time: free_spot returns the first surface of a random order that has room, which
    # is mostly the biggest, emptiest one, however far away.
    for surface in seen or [None]:
        for _ in range(SPOT_DRAWS):
            spot = world.free_spot(
                moved,
                rng,
                surfaces=None if surface is None else [surface],
                avoid=(old[0], old[1], MIN_MOVE_M),
            )
            if spot is not None and _in_view(world, frame_b.pose, spot[1], height):
                spots.append(spot[1])
    # Moves of at least FAR_MOVE_M first (a clearer change), then nearest the camera first.
    eye = world.eye(frame_b.pose)
    spots.sort(
        key=lambda p: (bool(np.linalg.norm(p[:2] - old[:2]) < FAR_MOVE_M), float(np.linalg.norm(p - eye)))
    )
    try:
        for spot in spots[:MOVE_TRIES]:
            world.set_object_pose(moved, spot, yaw_quat(float(rng.uniform(0.0, 360.0))))
            ok = world.settle(SETTLE_S) and world.object_ok(moved)
            after = {k: p.position for k, p in world.object_poses().items()}
            others_still = all(
                np.linalg.norm(after[k] - before[k]) <= OTHERS_MAX_SHIFT_M for k in before if k != moved
            )
            if ok and others_still:
                neg = _render(world, frame_b.pose, min_box_fraction)
                nb_moved, nb_kept = neg.box_of(moved), neg.box_of(kept)
                if (
                    nb_moved is not None
                    and nb_kept is not None
                    and _iou(nb_moved, frame_b.box_of(moved)) < MOVED_MAX_IOU
                    and (moved == kept or _iou(nb_kept, frame_b.box_of(kept)) >= KEPT_MIN_IOU)
                ):
                    query = None if query_pose is None else _render(world, query_pose, min_box_fraction)
                    if query is not None and (query.box_of(i) is None or query.box_of(j) is None):
                        query = None
                    return neg, float(np.linalg.norm(after[moved][:2] - old[:2])), query
            world.restore(state)
        return None
    finally:
        world.restore(state)


def build_retrieval_triplets(
    room_seeds: Sequence[int],
    out_path: str | Path,
    per_room: int = 20,
    node_fraction: float = 0.2,
    poses: int = 20,
    min_box_fraction: float = DEFAULT_MIN_FRACTION,
    jpeg_quality: int = DEFAULT_JPEG_QUALITY,
    image_size: int = 224,
    max_per_pair: int = 2,
    seed: int = 0,
    progress: Progress | None = print,
    splits: set[str] = HELDOUT_SPLITS,
    moved_query: bool = False,
    pose_seed: int | None = None,
) -> dict:
    """Up to `per_room` triplets per held-out room (a fraction `node_fraction` of them nodes, i == j), written
    to `out_path`; returns the metadata. A room with too few co-visible pairs gives fewer triplets (reported).

    Candidates are (A, B, i, j) with i and j visible in both frames and at least one of them pickupable; an
    ordered pair is used at most `max_per_pair` times so that a room's triplets are not all one view.

    With `moved_query`, pose A is also rendered after the move (`moved_query_frame`, -1 where the pair does
    not show there, and `moved_query_boxes`), so that training can turn a triplet round: query and positive
    after the move, negative before. The triplets themselves are the same as without it.

    A room's poses come from its seed alone, so two sets of one room share their views (`seed` only picks
    the pairs and moves); `pose_seed` draws other poses, e.g. to score an encoder on unseen views of the
    rooms it trained on.
    """
    seeds = check_split(room_seeds, splits, "build_retrieval_triplets")
    if per_room < 1 or not 0.0 <= node_fraction <= 1.0:
        raise ValueError(f"need per_room >= 1 and node_fraction in [0, 1], got {per_room}, {node_fraction}")
    say = progress or (lambda _msg: None)
    start = time.monotonic()
    store = _FrameStore(jpeg_quality)
    rows: dict[str, list] = {
        k: []
        for k in (
            "room",
            "query_frame",
            "positive_frame",
            "negative_frame",
            "query_boxes",
            "positive_boxes",
            "negative_boxes",
            "instance_i",
            "instance_j",
            "moved_instance",
            "moved_distance",
        )
        + (("moved_query_frame", "moved_query_boxes") if moved_query else ())
    }
    for r, room in enumerate(seeds):
        rng = np.random.default_rng([seed, room, 31])
        made = 0
        views = _configurations(room, [0], poses, min_box_fraction, image_size, pose_seed)
        for world, conf, frames in views:
            pick = set(world.object_ids)
            node_c: list[tuple[int, int, int, int]] = []
            edge_c: list[tuple[int, int, int, int]] = []
            for a, fa in enumerate(frames):
                for b, fb in enumerate(frames):
                    if a == b:
                        continue
                    common = sorted(set(fa.ids.tolist()) & set(fb.ids.tolist()))
                    for i in common:
                        for j in common:
                            if i == j and i in pick:
                                node_c.append((a, b, i, j))
                            elif i != j and (i in pick or j in pick):
                                edge_c.append((a, b, i, j))
            n_nodes = int(round(per_room * node_fraction))
            targets = [(node_c, n_nodes), (edge_c, per_room - n_nodes)]
            stored: dict[int, int] = {}
            used: dict[tuple[int, int], int] = {}
            # A move that failed twice from one pose rarely works the third time (no free spot in view);
            # skipping it, and a cap on attempts, bound the time of a crowded room.
            failed: dict[tuple[int, int], int] = {}
            attempts = 0
            for cands, want in targets:
                got = 0
                for k in rng.permutation(len(cands)):
                    if got == want or attempts >= ATTEMPTS_PER_TRIPLET * per_room:
                        break
                    a, b, i, j = cands[k]
                    movable = sorted(x for x in {i, j} if x in pick)
                    moved = int(movable[int(rng.integers(len(movable)))])
                    if used.get((i, j), 0) >= max_per_pair or failed.get((b, moved), 0) >= 2:
                        continue
                    attempts += 1
                    query_pose = frames[a].pose if moved_query else None
                    res = _make_negative(world, frames[b], i, j, moved, rng, min_box_fraction, query_pose)
                    if res is None:
                        failed[(b, moved)] = failed.get((b, moved), 0) + 1
                        continue
                    neg, dist, moved_view = res
                    for x in (a, b):
                        if x not in stored:
                            stored[x] = store.add(room, conf, frames[x])
                    rows["room"].append(room)
                    rows["query_frame"].append(stored[a])
                    rows["positive_frame"].append(stored[b])
                    rows["negative_frame"].append(store.add(room, conf, neg, moved=True))
                    for name, f in (
                        ("query_boxes", frames[a]),
                        ("positive_boxes", frames[b]),
                        ("negative_boxes", neg),
                    ):
                        rows[name].append(np.stack([f.box_of(i), f.box_of(j)]))
                    rows["instance_i"].append(i)
                    rows["instance_j"].append(j)
                    rows["moved_instance"].append(moved)
                    rows["moved_distance"].append(dist)
                    if moved_query:
                        shown = moved_view is not None
                        rows["moved_query_frame"].append(
                            store.add(room, conf, moved_view, moved=True) if shown else -1
                        )
                        rows["moved_query_boxes"].append(
                            np.stack([moved_view.box_of(i), moved_view.box_of(j)])
                            if shown
                            else np.zeros((2, 4))
                        )
                    used[(i, j)] = used.get((i, j), 0) + 1
                    got += 1
                made += got
        elapsed = time.monotonic() - start
        say(
            f"build_retrieval_triplets: room {r + 1}/{len(seeds)} (seed {room}): {made} triplets "
            f"(total {len(rows['room'])}), elapsed {elapsed:.1f} s, "
            f"ETA {elapsed / (r + 1) * (len(seeds) - r - 1):.1f} s"
        )
    if not rows["room"]:
        raise ValueError(f"no retrieval triplet could be made from rooms {seeds}; use more rooms or poses")
    arrays = store.arrays()
    for name, values in rows.items():
        if name.endswith("_boxes"):
            arrays[name] = np.asarray(values, np.float32).reshape(-1, 2, 4)
        elif name == "moved_distance":
            arrays[name] = np.asarray(values, np.float32)
        else:
            arrays[name] = np.asarray(values, np.int64)
    n = len(rows["room"])
    nodes = int(np.sum(arrays["instance_i"] == arrays["instance_j"]))
    meta = _meta(
        RETRIEVAL_FORMAT,
        seeds,
        start,
        per_room=per_room,
        node_fraction=node_fraction,
        poses=poses,
        min_box_fraction=min_box_fraction,
        image_size=image_size,
        jpeg_quality=jpeg_quality,
        seed=seed,
        **({"pose_seed": pose_seed} if pose_seed is not None else {}),
        num_triplets=n,
        num_node_triplets=nodes,
        num_frames=len(store.blobs),
        **({"num_moved_queries": int((arrays["moved_query_frame"] >= 0).sum())} if moved_query else {}),
    )
    arrays["metadata"] = metadata_array(meta)
    size = write_npz_atomic(out_path, arrays)
    meta["file_bytes"] = size
    say(
        f"build_retrieval_triplets: wrote {out_path}: {n} triplets ({nodes} nodes, {n - nodes} edges) from "
        f"{len(seeds)} rooms, {len(store.blobs)} frames, {size / 1e6:.1f} MB, in {meta['generation_s']:.1f} s"
    )
    return meta


_RETRIEVAL_MEMBERS = (
    "jpeg",
    "jpeg_offsets",
    "frame_room",
    "frame_configuration",
    "frame_pose",
    "frame_moved",
    "room",
    "query_frame",
    "positive_frame",
    "negative_frame",
    "query_boxes",
    "positive_boxes",
    "negative_boxes",
    "instance_i",
    "instance_j",
    "moved_instance",
    "moved_distance",
)


class RetrievalSet:
    """Loaded retrieval triplets. `<role>_frame` (T,) index frames for `decode`; `<role>_boxes` (T, 2, 4) are
    the boxes of i and j in that frame (float32 px, exclusive max); role in query, positive, negative, and
    moved_query in a set built with --moved-query (else None; frame -1 where the pair does not show)."""

    def __init__(self, meta: dict, arrays: dict[str, np.ndarray], cache_frames: int = DEFAULT_CACHE_FRAMES):
        self.meta = meta
        for name in _RETRIEVAL_MEMBERS[2:]:
            setattr(self, name, arrays[name])
        t = self.room.shape[0]
        for role in ("query", "positive", "negative"):
            if getattr(self, f"{role}_frame").shape != (t,) or getattr(self, f"{role}_boxes").shape != (
                t,
                2,
                4,
            ):
                raise DatasetError(f"retrieval set: {role} arrays do not match {t} triplets")
        # Optional (`moved_query`): the query's pose after the move, -1 where the pair does not show there.
        self.moved_query_frame: np.ndarray | None = arrays.get("moved_query_frame")
        self.moved_query_boxes: np.ndarray | None = arrays.get("moved_query_boxes")
        if (self.moved_query_frame is None) != (self.moved_query_boxes is None) or (
            self.moved_query_frame is not None
            and (
                self.moved_query_frame.shape != (t,)
                or self.moved_query_boxes.shape != (t, 2, 4)
                or self.moved_query_frame.dtype.kind not in "iu"
                or (self.moved_query_frame < -1).any()
            )
        ):
            raise DatasetError(f"retrieval set: moved-query arrays do not match {t} triplets")
        if not ((self.moved_instance == self.instance_i) | (self.moved_instance == self.instance_j)).all():
            raise DatasetError("retrieval set: a triplet's moved instance is not one of its pair")
        self.frames = JpegFrames(arrays["jpeg"], arrays["jpeg_offsets"].astype(np.int64), cache_frames)
        used = np.concatenate([self.query_frame, self.positive_frame, self.negative_frame])
        if self.moved_query_frame is not None:
            used = np.concatenate([used, self.moved_query_frame[self.has_moved_query]])
        if used.size and (used.min() < 0 or used.max() >= len(self.frames)):
            raise DatasetError("retrieval set: a triplet references a frame that is not stored")

    @classmethod
    def load(cls, path: str | Path, cache_frames: int = DEFAULT_CACHE_FRAMES) -> RetrievalSet:
        """Read a `build_retrieval_triplets` file; DatasetError if missing, corrupt or of another version."""
        meta, arrays = read_npz(path, RETRIEVAL_FORMAT, HELDOUT_VERSION, _RETRIEVAL_MEMBERS)
        return cls(meta, arrays, cache_frames)

    def __len__(self) -> int:
        return int(self.room.shape[0])

    @property
    def is_node(self) -> np.ndarray:
        return self.instance_i == self.instance_j

    @property
    def has_moved_query(self) -> np.ndarray:
        """(T,) bool: the triplet has a view of its query pose after the move (none without --moved-query)."""
        if self.moved_query_frame is None:
            return np.zeros(len(self), bool)
        return self.moved_query_frame >= 0

    @property
    def moved_box_shift(self) -> np.ndarray:
        """(T,) px: how far the moved object's box centre shifted between the positive and the negative
        view, the change the encoder has to see (source image pixels)."""
        k = np.where(self.moved_instance == self.instance_i, 0, 1)
        rows = np.arange(len(self))
        pos, neg = self.positive_boxes[rows, k], self.negative_boxes[rows, k]
        return np.linalg.norm((pos[:, :2] + pos[:, 2:] - neg[:, :2] - neg[:, 2:]) / 2, axis=1)

    def decode(self, frame_indices: int | Sequence[int] | np.ndarray) -> np.ndarray:
        """RGB uint8 images (n, H, W, 3)."""
        return self.frames.decode(frame_indices)


# ----------------------------------------------------------------------------------------------- probes


def _support_and_footprints(world: RoomWorld) -> tuple[dict[int, int | None], dict[int, tuple[float, ...]]]:
    support = {k: world.supporting_receptacle(k) for k in world.object_ids}
    # occupied_circles lists the present objects in object_ids order.
    circles = dict(zip(world.object_ids, world.occupied_circles(), strict=True))
    return support, circles


def _stacked(circles: dict[int, tuple[float, ...]], i: int, j: int) -> bool:
    """Objects whose footprints overlap: one rests on (or leans against) the other. Placement keeps objects
    on one surface apart, so overlap means stacking, where the direct supporter is another object."""
    xi, yi, ri, _ = circles[i]
    xj, yj, rj, _ = circles[j]
    return float(np.hypot(xi - xj, yi - yj)) < ri + rj


def probe_labels(
    i: int, j: int, support: dict[int, int | None], circles: dict[int, tuple[float, ...]]
) -> tuple[int | None, int | None]:
    """([support] label, [sibling] label) of the ordered pair (i, j), None where the pair is not a sample.

    Keys of `support` are the objects; everything else is a receptacle. Pairs of two receptacles are left out
    of [support] (furniture never supports furniture here, so they would be trivially unrelated); pairs with
    an unsupported object and stacked object pairs are left out of both (their label would be ambiguous).
    """
    oi, oj = i in support, j in support
    if (oi and support[i] is None) or (oj and support[j] is None) or (oi and oj and _stacked(circles, i, j)):
        return None, None
    sup: int | None = None
    if oj and support[j] == i:
        sup = 0
    elif oi and support[i] == j:
        sup = 1
    elif oi or oj:
        sup = 2
    sib = (0 if support[i] == support[j] else 1) if oi and oj else None
    return sup, sib


def build_probe_sets(
    room_seeds: Sequence[int],
    out_path: str | Path,
    configurations: int = 2,
    poses: int = 20,
    max_per_class: int | None = 2000,
    min_box_fraction: float = DEFAULT_MIN_FRACTION,
    jpeg_quality: int = DEFAULT_JPEG_QUALITY,
    image_size: int = 224,
    seed: int = 0,
    progress: Progress | None = print,
) -> dict:
    """The [support] and [sibling] linear-probe sets from held-out rooms, written to `out_path`; metadata.

    Every ordered pair i != j of boxes of every frame is a candidate (labels: `probe_labels`). Each task is
    balanced by subsampling every class to the rarest class's count (capped at `max_per_class`) and split
    80/20 per class into train/test, both with a generator seeded by `seed`.
    """
    seeds = check_split(room_seeds, HELDOUT_SPLITS, "build_probe_sets")
    if configurations < 1 or poses < 1:
        raise ValueError(f"need configurations >= 1 and poses >= 1, got {configurations}, {poses}")
    say = progress or (lambda _msg: None)
    start = time.monotonic()
    # Frames are encoded as they come (a few kB each) and only those that samples keep are written.
    blobs: list[tuple[int, int, _Frame, bytes]] = []
    cand: list[tuple[int, int, int, int, int]] = []  # frame, box row i, box row j, task, label
    inst: list[tuple[int, int]] = []
    for r, room in enumerate(seeds):
        for world, conf, frames in _configurations(
            room, range(configurations), poses, min_box_fraction, image_size
        ):
            support, circles = _support_and_footprints(world)
            for fr in frames:
                f = len(blobs)
                blobs.append((room, conf, fr, encode_jpeg(fr.rgb, jpeg_quality)))
                fr.rgb = fr.rgb[:0]  # the JPEG is enough; free the pixels
                ids = [int(x) for x in fr.ids]
                for a, i in enumerate(ids):
                    for b, j in enumerate(ids):
                        if a == b:
                            continue
                        for task, label in enumerate(probe_labels(i, j, support, circles)):
                            if label is not None:
                                cand.append((f, a, b, task, label))
                                inst.append((i, j))
        elapsed = time.monotonic() - start
        say(
            f"build_probe_sets: room {r + 1}/{len(seeds)} (seed {room}): {len(blobs)} frames, "
            f"{len(cand)} candidate pairs, elapsed {elapsed:.1f} s, "
            f"ETA {elapsed / (r + 1) * (len(seeds) - r - 1):.1f} s"
        )
    c = np.asarray(cand, np.int64).reshape(-1, 5)
    rng = np.random.default_rng([seed, 53])
    chosen: list[np.ndarray] = []
    split_of_chosen: list[np.ndarray] = []
    counts: dict[str, dict[str, int]] = {}
    for task, (name, classes) in enumerate(PROBE_TASKS.items()):
        per_class = [np.nonzero((c[:, 3] == task) & (c[:, 4] == k))[0] for k in range(len(classes))]
        available = {cls: int(p.size) for cls, p in zip(classes, per_class, strict=True)}
        m = min(available.values())
        if max_per_class is not None:
            m = min(m, int(max_per_class))
        if m < 2:
            raise ValueError(
                f"probe task {name!r}: class counts {available} leave fewer than 2 samples per class; "
                "use more rooms, configurations or poses"
            )
        n_train = int(round(TRAIN_FRACTION * m))
        for p in per_class:
            pick = rng.permutation(p)[:m]
            chosen.append(pick)
            split_of_chosen.append((np.arange(m) >= n_train).astype(np.int8))  # 0 train, 1 test
        counts[name] = {"available": available, "per_class": m, "train_per_class": n_train}
    sel = np.concatenate(chosen)
    split = np.concatenate(split_of_chosen)
    order = np.argsort(sel, kind="stable")  # file order follows the frames, for cache-friendly reading
    sel, split = sel[order], split[order]
    frame_ids = np.unique(c[sel, 0])
    remap = np.full(len(blobs), -1, np.int64)
    remap[frame_ids] = np.arange(frame_ids.size)
    data, offsets = pack_jpegs([blobs[k][3] for k in frame_ids])
    pose = [blobs[k][2].pose for k in frame_ids]
    rows = c[sel]
    box_i = np.stack([blobs[f][2].boxes[a] for f, a in zip(rows[:, 0], rows[:, 1], strict=True)])
    box_j = np.stack([blobs[f][2].boxes[b] for f, b in zip(rows[:, 0], rows[:, 2], strict=True)])
    pair = np.asarray(inst, np.int64)[sel]
    arrays = {
        "jpeg": data,
        "jpeg_offsets": offsets,
        "frame_room": np.asarray([blobs[k][0] for k in frame_ids], np.int64),
        "frame_configuration": np.asarray([blobs[k][1] for k in frame_ids], np.int32),
        "frame_pose": np.asarray([(p.x, p.y, p.yaw_deg, p.horizon_deg) for p in pose], np.float32),
        "frame": remap[rows[:, 0]],
        "box_i": box_i.astype(np.float32),
        "box_j": box_j.astype(np.float32),
        "instance_i": pair[:, 0],
        "instance_j": pair[:, 1],
        "task": rows[:, 3].astype(np.int8),
        "label": rows[:, 4].astype(np.int8),
        "split": split,
    }
    meta = _meta(
        PROBE_FORMAT,
        seeds,
        start,
        tasks={k: list(v) for k, v in PROBE_TASKS.items()},
        configurations=configurations,
        poses=poses,
        max_per_class=max_per_class,
        min_box_fraction=min_box_fraction,
        image_size=image_size,
        jpeg_quality=jpeg_quality,
        seed=seed,
        train_fraction=TRAIN_FRACTION,
        counts=counts,
        num_samples=int(sel.size),
        num_frames=int(frame_ids.size),
    )
    arrays["metadata"] = metadata_array(meta)
    size = write_npz_atomic(out_path, arrays)
    meta["file_bytes"] = size
    per = ", ".join(f"{k} {v['per_class']}/class" for k, v in counts.items())
    say(
        f"build_probe_sets: wrote {out_path}: {sel.size} samples ({per}), {frame_ids.size} frames, "
        f"{size / 1e6:.1f} MB, in {meta['generation_s']:.1f} s"
    )
    return meta


@dataclass(frozen=True)
class ProbeSamples:
    """One task's samples of one split: frames (n,) for `ProbeSet.decode`, boxes (n, 4) of i and j, labels."""

    frames: np.ndarray
    box_i: np.ndarray
    box_j: np.ndarray
    labels: np.ndarray

    def __len__(self) -> int:
        return int(self.frames.size)


_PROBE_MEMBERS = (
    "jpeg",
    "jpeg_offsets",
    "frame_room",
    "frame_configuration",
    "frame_pose",
    "frame",
    "box_i",
    "box_j",
    "instance_i",
    "instance_j",
    "task",
    "label",
    "split",
)


class ProbeSet:
    """Loaded linear-probe sets; `samples("support" | "sibling", "train" | "test")`."""

    def __init__(self, meta: dict, arrays: dict[str, np.ndarray], cache_frames: int = DEFAULT_CACHE_FRAMES):
        self.meta = meta
        for name in _PROBE_MEMBERS[2:]:
            setattr(self, name, arrays[name])
        n = self.frame.shape[0]
        if any(getattr(self, k).shape[0] != n for k in _PROBE_MEMBERS[5:]):
            raise DatasetError("probe set: per-sample arrays have inconsistent lengths")
        self.frames = JpegFrames(arrays["jpeg"], arrays["jpeg_offsets"].astype(np.int64), cache_frames)
        if n and (self.frame.min() < 0 or self.frame.max() >= len(self.frames)):
            raise DatasetError("probe set: a sample references a frame that is not stored")

    @classmethod
    def load(cls, path: str | Path, cache_frames: int = DEFAULT_CACHE_FRAMES) -> ProbeSet:
        """Read a file written by `build_probe_sets`; DatasetError if missing, corrupt, other version."""
        meta, arrays = read_npz(path, PROBE_FORMAT, HELDOUT_VERSION, _PROBE_MEMBERS)
        return cls(meta, arrays, cache_frames)

    def __len__(self) -> int:
        return int(self.frame.shape[0])

    @staticmethod
    def num_classes(task: str) -> int:
        return len(PROBE_TASKS[task])

    def mask(self, task: str, split: str) -> np.ndarray:
        """Boolean selector of one task's samples in one split."""
        if task not in PROBE_TASKS:
            raise ValueError(f"unknown probe task {task!r}; expected one of {sorted(PROBE_TASKS)}")
        if split not in ("train", "test"):
            raise ValueError(f"unknown split {split!r}; expected 'train' or 'test'")
        return (self.task == list(PROBE_TASKS).index(task)) & (self.split == (0 if split == "train" else 1))

    def samples(self, task: str, split: str) -> ProbeSamples:
        """The samples of `task` in `split`."""
        m = self.mask(task, split)
        return ProbeSamples(self.frame[m], self.box_i[m], self.box_j[m], self.label[m].astype(np.int64))

    def decode(self, frame_indices: int | Sequence[int] | np.ndarray) -> np.ndarray:
        """RGB uint8 images (n, H, W, 3)."""
        return self.frames.decode(frame_indices)


# ------------------------------------------------------------------------------------- object matching


OBJECT_MATCHING_ACROSS = ("unshuffle", "configurations")


def build_object_matching_set(
    room_seeds: Sequence[int],
    out_path: str | Path,
    across: str = "unshuffle",
    poses: int = 20,
    views: int = 2,
    min_box_fraction: float = DEFAULT_MIN_FRACTION,
    jpeg_quality: int = DEFAULT_JPEG_QUALITY,
    image_size: int = 224,
    seed: int = 0,
    progress: Progress | None = print,
) -> dict:
    """Views of every instance seen in both states (0 and 1) of each held-out room; returns the metadata.

    The object encoder's task in change detection: a view of an instance in state 0 must be closer to a view
    of the same instance in state 1 than to a view of any other instance of that room in state 1.
    across: "unshuffle" (state 0 the walkthrough and state 1 the unshuffle of the room's rearrangement
    episode: 1-5 objects moved, as change detection sees it) or "configurations" (configurations 0 and 1:
    every object re-placed, new floor, walls and light, as the object encoder is trained). Up to `views`
    random views per instance and state are kept, drawn with a generator seeded by `seed`.
    """
    seeds = check_split(room_seeds, HELDOUT_SPLITS, "build_object_matching_set")
    if poses < 1 or views < 1:
        raise ValueError(f"need poses >= 1 and views >= 1, got {poses}, {views}")
    if across not in OBJECT_MATCHING_ACROSS:
        raise ValueError(f"across must be one of {OBJECT_MATCHING_ACROSS}, got {across!r}")
    say = progress or (lambda _msg: None)
    start = time.monotonic()
    store = _FrameStore(jpeg_quality)
    columns = ("room", "configuration", "instance", "pickupable", "moved", "frame", "box")
    rows: dict[str, list] = {k: [] for k in columns}
    for r, room in enumerate(seeds):
        rng = np.random.default_rng([seed, room, 59])
        seen: dict[int, dict[int, list[tuple[int, int]]]] = {}  # state -> instance -> (frame, row)
        frames_of: dict[int, list[_Frame]] = {}
        pick: set[int] = set()
        moved: set[int] = set()
        if across == "unshuffle":
            states = _episode_phases(room, poses, min_box_fraction, image_size)
        else:
            states = (
                (world, conf, frames, set(world.object_ids))
                for world, conf, frames in _configurations(room, [0, 1], poses, min_box_fraction, image_size)
            )
        for world, conf, frames, moved_here in states:
            pick, moved = set(world.object_ids), moved_here
            frames_of[conf] = frames
            seen[conf] = {}
            for f, fr in enumerate(frames):
                for k, inst in enumerate(fr.ids.tolist()):
                    seen[conf].setdefault(int(inst), []).append((f, k))
        shared = sorted(set(seen[0]) & set(seen[1]))
        stored: dict[tuple[int, int], int] = {}
        for inst in shared:
            for conf in (0, 1):
                where = seen[conf][inst]
                for w in rng.permutation(len(where))[:views]:
                    f, k = where[int(w)]
                    if (conf, f) not in stored:
                        stored[(conf, f)] = store.add(room, conf, frames_of[conf][f])
                    rows["room"].append(room)
                    rows["configuration"].append(conf)
                    rows["instance"].append(inst)
                    rows["pickupable"].append(inst in pick)
                    rows["moved"].append(inst in moved)
                    rows["frame"].append(stored[(conf, f)])
                    rows["box"].append(frames_of[conf][f].boxes[k])
        elapsed = time.monotonic() - start
        say(
            f"build_object_matching_set: room {r + 1}/{len(seeds)} (seed {room}): {len(shared)} instances in "
            f"both states (total views {len(rows['room'])}), elapsed {elapsed:.1f} s, "
            f"ETA {elapsed / (r + 1) * (len(seeds) - r - 1):.1f} s"
        )
    if not rows["room"]:
        raise ValueError(f"no instance was seen in both states of rooms {seeds}; use more poses")
    arrays = store.arrays()
    arrays["room"] = np.asarray(rows["room"], np.int64)
    arrays["configuration"] = np.asarray(rows["configuration"], np.int32)
    arrays["instance"] = np.asarray(rows["instance"], np.int64)
    arrays["pickupable"] = np.asarray(rows["pickupable"], bool)
    arrays["moved"] = np.asarray(rows["moved"], bool)
    arrays["frame"] = np.asarray(rows["frame"], np.int64)
    arrays["box"] = np.asarray(rows["box"], np.float32).reshape(-1, 4)
    n = int(arrays["room"].size)
    instances = len(set(zip(rows["room"], rows["instance"], strict=True)))
    meta = _meta(
        OBJECT_MATCHING_FORMAT,
        seeds,
        start,
        across=across,
        poses=poses,
        views=views,
        min_box_fraction=min_box_fraction,
        image_size=image_size,
        jpeg_quality=jpeg_quality,
        seed=seed,
        num_views=n,
        num_instances=instances,
        num_frames=len(store.blobs),
    )
    arrays["metadata"] = metadata_array(meta)
    size = write_npz_atomic(out_path, arrays)
    meta["file_bytes"] = size
    say(
        f"build_object_matching_set: wrote {out_path}: {n} views of {instances} instances from {len(seeds)} "
        f"rooms, {len(store.blobs)} frames, {size / 1e6:.1f} MB, in {meta['generation_s']:.1f} s"
    )
    return meta


_OBJECT_MATCHING_MEMBERS = (
    "jpeg",
    "jpeg_offsets",
    "frame_room",
    "frame_configuration",
    "frame_pose",
    "frame_moved",
    "room",
    "configuration",
    "instance",
    "pickupable",
    "moved",
    "frame",
    "box",
)


class ObjectMatchingSet:
    """Loaded object-matching views: per view its room, state (`configuration`, 0 or 1), instance, whether it
    is pickupable and whether it moved between the states, frame (for `decode`) and box (4,) float32 px."""

    def __init__(self, meta: dict, arrays: dict[str, np.ndarray], cache_frames: int = DEFAULT_CACHE_FRAMES):
        self.meta = meta
        for name in _OBJECT_MATCHING_MEMBERS[2:]:
            setattr(self, name, arrays[name])
        n = self.room.shape[0]
        lengths = {getattr(self, k).shape[0] for k in _OBJECT_MATCHING_MEMBERS[6:]}
        if lengths != {n} or self.box.shape != (n, 4):
            raise DatasetError("object matching set: per-view arrays have inconsistent shapes")
        if (
            self.pickupable.dtype != bool
            or self.moved.dtype != bool
            or not np.isin(self.configuration, (0, 1)).all()
        ):
            raise DatasetError("object matching set: pickupable/moved must be bool and states 0 or 1")
        self.frames = JpegFrames(arrays["jpeg"], arrays["jpeg_offsets"].astype(np.int64), cache_frames)
        if n and (self.frame.min() < 0 or self.frame.max() >= len(self.frames)):
            raise DatasetError("object matching set: a view references a frame that is not stored")

    @classmethod
    def load(cls, path: str | Path, cache_frames: int = DEFAULT_CACHE_FRAMES) -> ObjectMatchingSet:
        """Read a `build_object_matching_set` file; DatasetError if missing, corrupt or of another version."""
        meta, arrays = read_npz(path, OBJECT_MATCHING_FORMAT, HELDOUT_VERSION, _OBJECT_MATCHING_MEMBERS)
        return cls(meta, arrays, cache_frames)

    def __len__(self) -> int:
        return int(self.room.shape[0])

    def decode(self, frame_indices: int | Sequence[int] | np.ndarray) -> np.ndarray:
        """RGB uint8 images (n, H, W, 3)."""
        return self.frames.decode(frame_indices)


__all__ = [
    "PROBE_TASKS",
    "ObjectMatchingSet",
    "ProbeSamples",
    "ProbeSet",
    "RetrievalSet",
    "build_object_matching_set",
    "build_probe_sets",
    "build_retrieval_triplets",
    "object_matching_main",
    "probe_labels",
    "probe_main",
    "retrieval_main",
]


# --------------------------------------------------------------------------------------------------- CLI


def _seeds_arg(
    prog: str, description: str, argv: Sequence[str] | None, splits: set[str] = HELDOUT_SPLITS
) -> tuple[argparse.Namespace, list[int]]:
    p = argparse.ArgumentParser(prog=prog, description=description)
    extra = "; train: hard negatives for the scene encoder's training" if "train" in splits else ""
    p.add_argument("--split", choices=sorted(splits), required=True, help="val/test: held-out sets" + extra)
    p.add_argument("--rooms", type=int, required=True, help="number of rooms")
    p.add_argument(
        "--first-seed", type=int, default=None, help="first room seed (default: the split's first)"
    )
    p.add_argument("--out", type=Path, required=True, help="output .npz")
    p.add_argument("--poses", type=int, default=20, help="poses per configuration")
    p.add_argument("--seed", type=int, default=0, help="sampling seed")
    p.add_argument(
        "--min-box-fraction", type=float, default=DEFAULT_MIN_FRACTION, help="box cut (default: inference's)"
    )
    if prog == "build_retrieval_set":
        p.add_argument("--per-room", type=int, default=20, help="triplets per room")
        p.add_argument(
            "--moved-query",
            action="store_true",
            help="also render the query's pose after the move, so that training can turn triplets round",
        )
        p.add_argument(
            "--pose-seed",
            type=int,
            default=None,
            help="draw the room's poses from this seed too (default: the room seed alone, so every set of a "
            "room shares its views)",
        )
    elif prog == "build_object_set":
        p.add_argument(
            "--across",
            choices=OBJECT_MATCHING_ACROSS,
            default="unshuffle",
            help="unshuffle: walkthrough vs unshuffle of the room's episode (1-5 objects moved); "
            "configurations: configurations 0 vs 1 (everything re-placed, new materials and light)",
        )
        p.add_argument("--views", type=int, default=2, help="views per instance and state")
    else:
        p.add_argument("--configurations", type=int, default=2)
        p.add_argument("--max-per-class", type=int, default=2000)
    args = p.parse_args(argv)
    if args.rooms < 1:
        p.error("--rooms must be >= 1")
    lo, hi = SEED_SPLITS[args.split]
    first = lo if args.first_seed is None else args.first_seed
    seeds = list(range(first, first + args.rooms))
    if seeds[0] < lo or seeds[-1] >= hi:
        p.error(f"seeds {seeds[0]}..{seeds[-1]} leave the {args.split} split [{lo}, {hi})")
    return args, seeds


def _run_builder(
    prog: str, build: Callable[..., dict], args: argparse.Namespace, seeds: list[int], **options
) -> int:
    """One builder with the options every command has; a ValueError is a one-line error and exit code 2."""
    try:
        build(
            seeds,
            args.out,
            poses=args.poses,
            seed=args.seed,
            min_box_fraction=args.min_box_fraction,
            progress=lambda m: print(m, flush=True),
            **options,
        )
    except ValueError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    return 0


def retrieval_main(argv: Sequence[str] | None = None) -> int:
    """build_retrieval_set --split val|test|train --rooms N --out PATH [--per-room 20 --poses 20 --seed 0
    --moved-query --pose-seed S].

    On the train split the triplets are hard negatives for the scene encoder's training (TrainConfig
    hard_negatives_per_batch): the same views, with one object of the pair moved.
    """
    splits = HELDOUT_SPLITS | {"train"}
    args, seeds = _seeds_arg("build_retrieval_set", "Generate retrieval triplets.", argv, splits)
    return _run_builder(
        "build_retrieval_set",
        build_retrieval_triplets,
        args,
        seeds,
        splits=splits,
        per_room=args.per_room,
        moved_query=args.moved_query,
        pose_seed=args.pose_seed,
    )


def probe_main(argv: Sequence[str] | None = None) -> int:
    """build_probe_set --split val|test --rooms N --out PATH [--configurations 2 --poses 20 --seed 0]."""
    args, seeds = _seeds_arg("build_probe_set", "Generate held-out linear-probe sets.", argv)
    return _run_builder(
        "build_probe_set",
        build_probe_sets,
        args,
        seeds,
        configurations=args.configurations,
        max_per_class=args.max_per_class,
    )


def object_matching_main(argv: Sequence[str] | None = None) -> int:
    """build_object_set --split val|test --rooms N --out PATH [--across unshuffle --views 2 --seed 0]."""
    args, seeds = _seeds_arg(
        "build_object_set", "Generate held-out object-matching views (two states per room).", argv
    )
    return _run_builder(
        "build_object_set", build_object_matching_set, args, seeds, across=args.across, views=args.views
    )


if __name__ == "__main__":
    # python -m csr_ros.datasets.heldout retrieval|probe|objects ARGS...
    commands = {"retrieval": retrieval_main, "probe": probe_main, "objects": object_matching_main}
    if len(sys.argv) < 2 or sys.argv[1] not in commands:
        print("usage: python -m csr_ros.datasets.heldout retrieval|probe|objects ARGS...", file=sys.stderr)
        sys.exit(2)
    sys.exit(commands[sys.argv[1]](sys.argv[2:]))
