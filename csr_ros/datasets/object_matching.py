"""Object-matching views for the object encoder, from VAL/TEST rooms (training seeds are refused).

`build_object_matching_set`: views of every instance seen in two states of a room (the walkthrough and
unshuffle of its episode, or two configurations); the object encoder must match each state-0 view to a view
of the same instance in state 1 among the views of that room's instances seen in both states (change
detection's matching across trajectories). One .npz of `datasets.npz` (`ObjectMatchingSet`).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from csr_ros.datasets import heldout, npz
from csr_ros.sim.boxes import DEFAULT_MIN_FRACTION

OBJECT_MATCHING_FORMAT = "csr_ros.object_matching"
OBJECT_MATCHING_ACROSS = ("unshuffle", "configurations")
# Per view: room, state, instance, pickupable, moved between the states, stored frame, box (4,) px.
_VIEW_DTYPES = {
    "room": np.int64,
    "configuration": np.int32,
    "instance": np.int64,
    "pickupable": bool,
    "moved": bool,
    "frame": np.int64,
    "box": np.float32,
}


def build_object_matching_set(
    room_seeds: Sequence[int],
    out_path: str | Path,
    across: str = "unshuffle",
    poses: int = 20,
    views: int = 2,
    min_box_fraction: float = DEFAULT_MIN_FRACTION,
    jpeg_quality: int = npz.DEFAULT_JPEG_QUALITY,
    image_size: int = 224,
    seed: int = 0,
    progress: npz.Progress | None = print,
) -> dict:
    """Views of every instance seen in both states (0 and 1) of each held-out room; returns the metadata.

    The object encoder's task in change detection: a view of an instance in state 0 must be closer to a view
    of the same instance in state 1 than to a view of any other instance of that room in state 1.
    across: "unshuffle" (state 0 the walkthrough and state 1 the unshuffle of the room's rearrangement
    episode: 1-5 objects moved, as change detection sees it) or "configurations" (configurations 0 and 1:
    every object re-placed, new floor, walls and light, as the object encoder is trained). Up to `views`
    random views per instance and state are kept, drawn with a generator seeded by `seed`.
    """
    seeds = npz.check_split(room_seeds, heldout.SPLITS, "build_object_matching_set")
    if poses < 1 or views < 1:
        raise ValueError(f"need poses >= 1 and views >= 1, got {poses}, {views}")
    if across not in OBJECT_MATCHING_ACROSS:
        raise ValueError(f"across must be one of {OBJECT_MATCHING_ACROSS}, got {across!r}")
    say = progress or (lambda _msg: None)
    start = time.monotonic()
    store = npz.FrameStore(jpeg_quality)
    rows: dict[str, list] = {k: [] for k in _VIEW_DTYPES}
    for r, room in enumerate(seeds):
        rng = np.random.default_rng([seed, room, 59])
        seen: dict[int, dict[int, list[tuple[int, int]]]] = {}  # state -> instance -> (frame, row)
        frames_of: dict[int, list[heldout.Frame]] = {}
        pick: set[int] = set()
        moved: set[int] = set()
        if across == "unshuffle":
            states = heldout.episode_phase_frames(room, poses, min_box_fraction, image_size)
        else:
            states = (
                (world, conf, frames, set(world.object_ids))
                for world, conf, frames in heldout.configuration_frames(
                    room, [0, 1], poses, min_box_fraction, image_size
                )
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
        progress_line = heldout.room_progress(start, r + 1, len(seeds))
        say(
            f"build_object_matching_set: room {r + 1}/{len(seeds)} (seed {room}): {len(shared)} instances in "
            f"both states (total views {len(rows['room'])}), {progress_line}"
        )
    if not rows["room"]:
        raise ValueError(f"no instance was seen in both states of rooms {seeds}; use more poses")
    arrays = {**store.arrays(), **{k: np.asarray(rows[k], dtype) for k, dtype in _VIEW_DTYPES.items()}}
    arrays["box"] = arrays["box"].reshape(-1, 4)
    n = int(arrays["room"].size)
    instances = len(set(zip(rows["room"], rows["instance"], strict=True)))
    meta = npz.set_metadata(
        OBJECT_MATCHING_FORMAT,
        heldout.VERSION,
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
        num_frames=len(store),
    )
    size = npz.write_set(out_path, arrays, meta)
    say(
        f"build_object_matching_set: wrote {out_path}: {n} views of {instances} instances from {len(seeds)} "
        f"rooms, {len(store)} frames, {size / 1e6:.1f} MB, in {meta['generation_s']:.1f} s"
    )
    return meta


class ObjectMatchingSet(npz.NpzSet):
    """Loaded object-matching views: per view its room, state (`configuration`, 0 or 1), instance, whether it
    is pickupable and whether it moved between the states, frame (for `decode`) and box (4,) float32 px."""

    FORMAT = OBJECT_MATCHING_FORMAT
    VERSION = heldout.VERSION
    MEMBERS = (*heldout.MOVED_FRAME_MEMBERS, *_VIEW_DTYPES)

    def check_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        n = self.room.shape[0]
        lengths = {getattr(self, k).shape[0] for k in _VIEW_DTYPES}
        if lengths != {n} or self.box.shape != (n, 4):
            raise npz.DatasetError("object matching set: per-view arrays have inconsistent shapes")
        if (
            self.pickupable.dtype != bool
            or self.moved.dtype != bool
            or not np.isin(self.configuration, (0, 1)).all()
        ):
            raise npz.DatasetError("object matching set: pickupable/moved must be bool and states 0 or 1")

    def check_stored_frames(self) -> None:
        self.check_frames(self.frame, "object matching set: a view references a frame that is not stored")

    def __len__(self) -> int:
        return int(self.room.shape[0])


# --------------------------------------------------------------------------------------------------- CLI


def main(argv: Sequence[str] | None = None) -> int:
    """build_object_set --split val|test --rooms N --out PATH [--across unshuffle --views 2 --seed 0]."""
    p = heldout.parser("build_object_set", "Generate held-out object-matching views (two states per room).")
    p.add_argument(
        "--across",
        choices=OBJECT_MATCHING_ACROSS,
        default="unshuffle",
        help="unshuffle: walkthrough vs unshuffle of the room's episode (1-5 objects moved); "
        "configurations: configurations 0 vs 1 (everything re-placed, new materials and light)",
    )
    p.add_argument("--views", type=int, default=2, help="views per instance and state")
    args, seeds = heldout.parse_seeds(p, argv)
    return heldout.run_builder(
        "build_object_set", build_object_matching_set, args, seeds, across=args.across, views=args.views
    )


__all__ = [
    "OBJECT_MATCHING_ACROSS",
    "OBJECT_MATCHING_FORMAT",
    "ObjectMatchingSet",
    "build_object_matching_set",
    "main",
]


if __name__ == "__main__":
    sys.exit(main())
