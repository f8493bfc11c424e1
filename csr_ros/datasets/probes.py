"""Linear-probe sets for the scene encoder, from VAL/TEST rooms (training seeds are refused).

`build_probe_sets`: ordered pairs (i, j) of a frame labelled from the simulator's contacts
(`RoomWorld.supporting_receptacle`): [support] 0 = i supports j, 1 = j supports i, 2 = unrelated; [sibling]
0 = i and j rest on the same receptacle, 1 = on different ones. Each task is balanced by seeded subsampling
and split 80/20 (stratified by class) into train/test. One .npz of `datasets.npz` (`ProbeSet`).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from csr_ros.datasets import heldout, npz
from csr_ros.sim.boxes import DEFAULT_MIN_FRACTION
from csr_ros.sim.world import RoomWorld

PROBE_FORMAT = "csr_ros.probe_sets"
PROBE_TASKS: dict[str, tuple[str, ...]] = {
    "support": ("i_supports_j", "j_supports_i", "unrelated"),
    "sibling": ("same_receptacle", "unrelated"),
}
TRAIN_FRACTION = 0.8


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
    jpeg_quality: int = npz.DEFAULT_JPEG_QUALITY,
    image_size: int = 224,
    seed: int = 0,
    progress: npz.Progress | None = print,
) -> dict:
    """The [support] and [sibling] linear-probe sets from held-out rooms, written to `out_path`; metadata.

    Every ordered pair i != j of boxes of every frame is a candidate (labels: `probe_labels`). Each task is
    balanced by subsampling every class to the rarest class's count (capped at `max_per_class`) and split
    80/20 per class into train/test, both with a generator seeded by `seed`.
    """
    seeds = npz.check_split(room_seeds, heldout.SPLITS, "build_probe_sets")
    if configurations < 1 or poses < 1:
        raise ValueError(f"need configurations >= 1 and poses >= 1, got {configurations}, {poses}")
    say = progress or (lambda _msg: None)
    start = time.monotonic()
    # Frames are encoded as they come (a few kB each) and only those that samples keep are written.
    blobs: list[tuple[int, int, heldout.Frame, bytes]] = []
    cand: list[tuple[int, int, int, int, int]] = []  # frame, box row i, box row j, task, label
    inst: list[tuple[int, int]] = []
    for r, room in enumerate(seeds):
        for world, conf, frames in heldout.configuration_frames(
            room, range(configurations), poses, min_box_fraction, image_size
        ):
            support, circles = _support_and_footprints(world)
            for fr in frames:
                f = len(blobs)
                blobs.append((room, conf, fr, npz.encode_jpeg(fr.rgb, jpeg_quality)))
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
        say(
            f"build_probe_sets: room {r + 1}/{len(seeds)} (seed {room}): {len(blobs)} frames, "
            f"{len(cand)} candidate pairs, {heldout.room_progress(start, r + 1, len(seeds))}"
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
    store = npz.FrameStore(jpeg_quality)
    for k in frame_ids:
        frame_room, frame_configuration, fr, jpeg = blobs[k]
        store.add_jpeg(frame_room, frame_configuration, fr.pose, jpeg)
    rows = c[sel]
    box_i = np.stack([blobs[f][2].boxes[a] for f, a in zip(rows[:, 0], rows[:, 1], strict=True)])
    box_j = np.stack([blobs[f][2].boxes[b] for f, b in zip(rows[:, 0], rows[:, 2], strict=True)])
    pair = np.asarray(inst, np.int64)[sel]
    arrays = {
        **store.arrays(with_moved=False),
        "frame": remap[rows[:, 0]],
        "box_i": box_i.astype(np.float32),
        "box_j": box_j.astype(np.float32),
        "instance_i": pair[:, 0],
        "instance_j": pair[:, 1],
        "task": rows[:, 3].astype(np.int8),
        "label": rows[:, 4].astype(np.int8),
        "split": split,
    }
    meta = npz.set_metadata(
        PROBE_FORMAT,
        heldout.VERSION,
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
    size = npz.write_set(out_path, arrays, meta)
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


class ProbeSet(npz.NpzSet):
    """Loaded linear-probe sets; `samples("support" | "sibling", "train" | "test")`."""

    FORMAT = PROBE_FORMAT
    VERSION = heldout.VERSION
    SAMPLE_MEMBERS = ("frame", "box_i", "box_j", "instance_i", "instance_j", "task", "label", "split")
    MEMBERS = (*npz.FRAME_MEMBERS, *SAMPLE_MEMBERS)

    def check_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        n = self.frame.shape[0]
        if any(getattr(self, k).shape[0] != n for k in self.SAMPLE_MEMBERS):
            raise npz.DatasetError("probe set: per-sample arrays have inconsistent lengths")

    def check_stored_frames(self) -> None:
        self.check_frames(self.frame, "probe set: a sample references a frame that is not stored")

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


# --------------------------------------------------------------------------------------------------- CLI


def main(argv: Sequence[str] | None = None) -> int:
    """build_probe_set --split val|test --rooms N --out PATH [--configurations 2 --poses 20 --seed 0]."""
    p = heldout.parser("build_probe_set", "Generate held-out linear-probe sets.")
    p.add_argument("--configurations", type=int, default=2)
    p.add_argument("--max-per-class", type=int, default=2000)
    args, seeds = heldout.parse_seeds(p, argv)
    return heldout.run_builder(
        "build_probe_set",
        build_probe_sets,
        args,
        seeds,
        configurations=args.configurations,
        max_per_class=args.max_per_class,
    )


__all__ = [
    "PROBE_FORMAT",
    "PROBE_TASKS",
    "ProbeSamples",
    "ProbeSet",
    "build_probe_sets",
    "main",
    "probe_labels",
]


if __name__ == "__main__":
    sys.exit(main())
