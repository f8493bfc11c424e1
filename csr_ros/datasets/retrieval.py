"""Retrieval triplets for the scene encoder, from VAL/TEST rooms (training seeds only for hard negatives).

A triplet (`build_retrieval_triplets`): a query pair (i, j) in frame A of configuration 0; the positive is the
same pair from another pose B; the negative is pose B re-rendered after ONE object of the pair was moved to
another free spot (teleported, settled): positive and negative differ by that move only. An encoder passes a
triplet when sim(query, positive) > sim(query, negative). One .npz of `datasets.npz` (`RetrievalSet`).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from csr_ros.core.types import AgentPose
from csr_ros.datasets import heldout, npz
from csr_ros.sim.boxes import DEFAULT_MIN_FRACTION
from csr_ros.sim.mjcf import yaw_quat
from csr_ros.sim.world import RoomWorld

RETRIEVAL_FORMAT = "csr_ros.retrieval_triplets"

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
# Per triplet (and, with --moved-query, moved_query_frame and moved_query_boxes too).
_TRIPLET_MEMBERS = (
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


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    w = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    h = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = w * h
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / union) if union > 0 else 0.0


def _surfaces_seen(world: RoomWorld, frame: heldout.Frame) -> list[tuple[int, int]]:
    recs = [int(i) for i in frame.ids if int(i) in world.receptacle_ids]
    return [(r, s) for r in recs for s in range(len(world.spec.receptacles[r].surfaces))]


def _in_view(world: RoomWorld, pose: AgentPose, point: np.ndarray, height: float) -> bool:
    """Whether an object standing at `point` (base centre) has its middle well inside the image from
    `pose` (the heldout.render decides the rest; this only saves settling spots that cannot be seen)."""
    uv, front = world.project(pose, np.asarray(point, float) + (0.0, 0.0, height / 2))
    margin = 0.06 * world.image_size
    return bool(front.all() and (uv >= margin).all() and (uv <= world.image_size - margin).all())


def _make_negative(
    world: RoomWorld,
    frame_b: heldout.Frame,
    i: int,
    j: int,
    moved: int,
    rng: np.random.Generator,
    min_box_fraction: float,
    query_pose: AgentPose | None = None,
) -> tuple[heldout.Frame, float, heldout.Frame | None] | None:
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
                neg = heldout.render(world, frame_b.pose, min_box_fraction)
                nb_moved, nb_kept = neg.box_of(moved), neg.box_of(kept)
                if (
                    nb_moved is not None
                    and nb_kept is not None
                    and _iou(nb_moved, frame_b.box_of(moved)) < MOVED_MAX_IOU
                    and (moved == kept or _iou(nb_kept, frame_b.box_of(kept)) >= KEPT_MIN_IOU)
                ):
                    query = (
                        None if query_pose is None else heldout.render(world, query_pose, min_box_fraction)
                    )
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
    jpeg_quality: int = npz.DEFAULT_JPEG_QUALITY,
    image_size: int = 224,
    max_per_pair: int = 2,
    seed: int = 0,
    progress: npz.Progress | None = print,
    splits: set[str] = heldout.SPLITS,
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
    seeds = npz.check_split(room_seeds, splits, "build_retrieval_triplets")
    if per_room < 1 or not 0.0 <= node_fraction <= 1.0:
        raise ValueError(f"need per_room >= 1 and node_fraction in [0, 1], got {per_room}, {node_fraction}")
    say = progress or (lambda _msg: None)
    start = time.monotonic()
    store = npz.FrameStore(jpeg_quality)
    optional = ("moved_query_frame", "moved_query_boxes") if moved_query else ()
    rows: dict[str, list] = {k: [] for k in (*_TRIPLET_MEMBERS, *optional)}
    for r, room in enumerate(seeds):
        rng = np.random.default_rng([seed, room, 31])
        made = 0
        views = heldout.configuration_frames(room, [0], poses, min_box_fraction, image_size, pose_seed)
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
        say(
            f"build_retrieval_triplets: room {r + 1}/{len(seeds)} (seed {room}): {made} triplets "
            f"(total {len(rows['room'])}), {heldout.room_progress(start, r + 1, len(seeds))}"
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
    meta = npz.set_metadata(
        RETRIEVAL_FORMAT,
        heldout.VERSION,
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
        num_frames=len(store),
        **({"num_moved_queries": int((arrays["moved_query_frame"] >= 0).sum())} if moved_query else {}),
    )
    size = npz.write_set(out_path, arrays, meta)
    say(
        f"build_retrieval_triplets: wrote {out_path}: {n} triplets ({nodes} nodes, {n - nodes} edges) from "
        f"{len(seeds)} rooms, {len(store)} frames, {size / 1e6:.1f} MB, in {meta['generation_s']:.1f} s"
    )
    return meta


class RetrievalSet(npz.NpzSet):
    """Loaded retrieval triplets. `<role>_frame` (T,) index frames for `decode`; `<role>_boxes` (T, 2, 4) are
    the boxes of i and j in that frame (float32 px, exclusive max); role in query, positive, negative, and
    moved_query in a set built with --moved-query (else None; frame -1 where the pair does not show)."""

    FORMAT = RETRIEVAL_FORMAT
    VERSION = heldout.VERSION
    MEMBERS = (*heldout.MOVED_FRAME_MEMBERS, *_TRIPLET_MEMBERS)

    def check_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        t = self.room.shape[0]
        for role in ("query", "positive", "negative"):
            if getattr(self, f"{role}_frame").shape != (t,) or getattr(self, f"{role}_boxes").shape != (
                t,
                2,
                4,
            ):
                raise npz.DatasetError(f"retrieval set: {role} arrays do not match {t} triplets")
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
            raise npz.DatasetError(f"retrieval set: moved-query arrays do not match {t} triplets")
        if not ((self.moved_instance == self.instance_i) | (self.moved_instance == self.instance_j)).all():
            raise npz.DatasetError("retrieval set: a triplet's moved instance is not one of its pair")

    def check_stored_frames(self) -> None:
        used = np.concatenate([self.query_frame, self.positive_frame, self.negative_frame])
        if self.moved_query_frame is not None:
            used = np.concatenate([used, self.moved_query_frame[self.has_moved_query]])
        self.check_frames(used, "retrieval set: a triplet references a frame that is not stored")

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


# --------------------------------------------------------------------------------------------------- CLI


def main(argv: Sequence[str] | None = None) -> int:
    """build_retrieval_set --split val|test|train --rooms N --out PATH [--per-room 20 --poses 20 --seed 0
    --moved-query --pose-seed S].

    On the train split the triplets are hard negatives for the scene encoder's training (TrainConfig
    hard_negatives_per_batch): the same views, with one object of the pair moved.
    """
    splits = heldout.SPLITS | {"train"}
    p = heldout.parser("build_retrieval_set", "Generate retrieval triplets.", splits)
    p.add_argument("--per-room", type=int, default=20, help="triplets per room")
    p.add_argument(
        "--moved-query",
        action="store_true",
        help="also heldout.render the query's pose after the move, so that training can turn triplets round",
    )
    p.add_argument(
        "--pose-seed",
        type=int,
        default=None,
        help="draw the room's poses from this seed too (default: the room seed alone, so every set of a "
        "room shares its views)",
    )
    args, seeds = heldout.parse_seeds(p, argv)
    return heldout.run_builder(
        "build_retrieval_set",
        build_retrieval_triplets,
        args,
        seeds,
        splits=splits,
        per_room=args.per_room,
        moved_query=args.moved_query,
        pose_seed=args.pose_seed,
    )


__all__ = ["RETRIEVAL_FORMAT", "RetrievalSet", "build_retrieval_triplets", "main"]


if __name__ == "__main__":
    sys.exit(main())
