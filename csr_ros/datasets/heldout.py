"""What the held-out sets (`retrieval`, `probes`, `object_matching`) share: rendered frames of VAL/TEST rooms
(random poses per configuration or per episode phase) and the command line of their builders.

Poses are drawn as `sim.captures.capture_room` draws them, so these are the same kind of views the encoders
are trained on, from rooms they never saw. Each set is one .npz of `datasets.npz`, at format version
`VERSION`.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from csr_ros.core.types import AgentPose, Phase
from csr_ros.datasets.npz import FRAME_MEMBERS, run_build
from csr_ros.sim.agent import GridNavigator
from csr_ros.sim.boxes import DEFAULT_MIN_FRACTION, boxes_from_mask
from csr_ros.sim.captures import training_poses
from csr_ros.sim.episode import make_episode
from csr_ros.sim.rooms import SEED_SPLITS, configure_room, generate_room
from csr_ros.sim.world import RoomWorld

VERSION = 1
SPLITS = {"val", "test"}
MOVED_FRAME_MEMBERS = (*FRAME_MEMBERS, "frame_moved")  # a `FrameStore.arrays()` of retrieval, object sets


@dataclass
class Frame:
    """One rendered view: its pose, RGB image (H, W, 3) uint8 and the boxes (n, 4) and instance ids (n,)
    that pass the box cut."""

    pose: AgentPose
    rgb: np.ndarray
    boxes: np.ndarray
    ids: np.ndarray

    def box_of(self, inst: int) -> np.ndarray | None:
        """The box of instance `inst`, None where it is not in view."""
        hit = np.nonzero(self.ids == inst)[0]
        return self.boxes[hit[0]] if hit.size else None


def render(world: RoomWorld, pose: AgentPose, min_box_fraction: float) -> Frame:
    """The view of `world` from `pose`, with the boxes of at least `min_box_fraction` of the image."""
    rgb, mask = world.render(pose)
    boxes, ids = boxes_from_mask(mask, min_box_fraction)
    return Frame(pose, rgb, boxes, ids)


class RoomViews:
    """A room's free floor and its random-pose frames."""

    def __init__(self, seed: int) -> None:
        self.base = generate_room(seed)
        self.navigator = GridNavigator(self.base)
        self.floor = self.navigator.largest_component()
        if not self.floor:
            raise ValueError(f"room {seed} has no free floor")

    def frames(
        self, world: RoomWorld, rng: np.random.Generator, poses: int, min_box_fraction: float
    ) -> list[Frame]:
        """`poses` random-pose views of `world` (this room in some state), drawn with `rng`."""
        return [
            render(world, p, min_box_fraction) for p in training_poses(self.navigator, self.floor, rng, poses)
        ]


def configuration_frames(
    seed: int,
    configurations: Iterable[int],
    poses: int,
    min_box_fraction: float,
    image_size: int,
    pose_seed: int | None = None,
) -> Iterator[tuple[RoomWorld, int, list[Frame]]]:
    """Per configuration: the settled world (closed after the caller's step) and its random-pose frames,
    drawn from the room seed alone unless `pose_seed` is given (other views of the same room)."""
    room = RoomViews(seed)
    for c in configurations:
        world = RoomWorld(configure_room(room.base, c), image_size=image_size)
        rng = np.random.default_rng([seed, c, 7] if pose_seed is None else [seed, c, 7, pose_seed])
        try:
            yield world, c, room.frames(world, rng, poses, min_box_fraction)
        finally:
            world.close()


def episode_phase_frames(
    seed: int, poses: int, min_box_fraction: float, image_size: int
) -> Iterator[tuple[RoomWorld, int, list[Frame], set[int]]]:
    """The walkthrough (0) and unshuffle (1) states of the room's rearrangement episode (`make_episode(seed)`:
    the same room and light, 1-5 objects moved), each with its random-pose frames and the moved instances."""
    episode = make_episode(seed)
    room = RoomViews(seed)
    world = RoomWorld(room.base, image_size=image_size)
    try:
        for phase in (Phase.WALKTHROUGH, Phase.UNSHUFFLE):
            world.arrange_objects(episode.poses(phase))
            rng = np.random.default_rng([seed, int(phase), 61])
            yield world, int(phase), room.frames(world, rng, poses, min_box_fraction), set(episode.moved)
    finally:
        world.close()


def room_progress(start: float, done: int, total: int) -> str:
    """The progress line's time after `done` of `total` rooms: `elapsed X s, ETA Y s`."""
    elapsed = time.monotonic() - start
    return f"elapsed {elapsed:.1f} s, ETA {elapsed / done * (total - done):.1f} s"


# --------------------------------------------------------------------------------------------------- CLI


def parser(prog: str, description: str, splits: set[str] = SPLITS) -> argparse.ArgumentParser:
    """The options every held-out set command has (split, rooms, first seed, output, poses, sampling seed,
    box cut); the command adds its own and hands the parser to `parse_seeds`."""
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
    return p


def parse_seeds(
    p: argparse.ArgumentParser, argv: Sequence[str] | None
) -> tuple[argparse.Namespace, list[int]]:
    """The parsed arguments and the room seeds they name; a usage error (exit 2) for seeds off the split."""
    args = p.parse_args(argv)
    if args.rooms < 1:
        p.error("--rooms must be >= 1")
    lo, hi = SEED_SPLITS[args.split]
    first = lo if args.first_seed is None else args.first_seed
    seeds = list(range(first, first + args.rooms))
    if seeds[0] < lo or seeds[-1] >= hi:
        p.error(f"seeds {seeds[0]}..{seeds[-1]} leave the {args.split} split [{lo}, {hi})")
    return args, seeds


def run_builder(
    prog: str, build: Callable[..., dict], args: argparse.Namespace, seeds: list[int], **options: object
) -> int:
    """One builder with the options every command has (`run_build`: a ValueError is exit code 2)."""
    return run_build(
        prog,
        build,
        seeds,
        args.out,
        poses=args.poses,
        seed=args.seed,
        min_box_fraction=args.min_box_fraction,
        **options,
    )


__all__ = [
    "MOVED_FRAME_MEMBERS",
    "SPLITS",
    "VERSION",
    "Frame",
    "RoomViews",
    "configuration_frames",
    "episode_phase_frames",
    "parser",
    "parse_seeds",
    "render",
    "room_progress",
    "run_builder",
]
