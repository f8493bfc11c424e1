"""csr_import: a real RGB-D sequence (7-Scenes / 3DMatch or TUM RGB-D folder) as an episode: OUT/walkthrough
and OUT/unshuffle bags with the simulator bags' topics, for bag_player, csr_launch and csr_demo --episode.

    csr_import SEQUENCE --out OUT [--format auto|7scenes|tum] [--intrinsics K.txt] [--frames FIRST:LAST]
               [--stride N] [--split 0.5] [--rate 5] [--resize WxH] [--episode-id ID] [--overwrite]

The selected frames (indices into the sequence's frame order, LAST inclusive, every N-th) are cut in two:
the first --split of them are the walkthrough, the rest the unshuffle. --resize scales the intrinsics with
the images. There are no ground-truth boxes; each step's pose is the camera's on the floor plane, its action
"" (csr_ros/bag/rgbd_import.py says what that means). Exit codes: 0 done, 1 a bad sequence (the message
names the file), 2 bad arguments.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from csr_ros.bag.rgbd_import import FORMATS, SequenceError, frame_range, import_sequence, parse_size


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="csr_import", description=__doc__.splitlines()[0], epilog=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    parser.add_argument("sequence", type=Path, help="the sequence folder")
    parser.add_argument(
        "--out", type=Path, required=True, help="episode folder to write (walkthrough/, unshuffle/)"
    )
    parser.add_argument(
        "--format", default="auto", choices=("auto", *FORMATS), help="folder layout (default: auto)"
    )
    k_help = "3x3 K file (default: 7-Scenes' camera-intrinsics.txt; TUM: fx = fy = 525, c = (319.5, 239.5))"
    parser.add_argument("--intrinsics", type=Path, default=None, help=k_help)
    parser.add_argument("--frames", type=frame_range, default=(0, None), metavar="FIRST:LAST",
                        help="frame indices to use, LAST inclusive (default: all)")  # fmt: skip
    parser.add_argument("--stride", type=int, default=1, help="every N-th selected frame (default 1)")
    parser.add_argument(
        "--split", type=float, default=0.5, help="share of the frames in the walkthrough (0.5)"
    )
    parser.add_argument("--rate", type=float, default=5.0, help="frames per second of the bags (default 5)")
    parser.add_argument("--resize", type=parse_size, default=None, metavar="WxH", help="resize, e.g. 320x240")
    parser.add_argument("--episode-id", default=None, help="episode id (default: FORMAT-FOLDERNAME)")
    parser.add_argument("--storage", default="mcap", choices=("mcap", "sqlite3"), help="bag storage (mcap)")
    parser.add_argument("--overwrite", action="store_true", help="replace existing bags in --out")
    args = parser.parse_args(argv)
    first, last = args.frames
    try:
        summary = import_sequence(
            args.sequence, args.out, args.format, args.intrinsics, first, last, args.stride, args.split,
            args.rate, args.resize, args.episode_id, args.storage, args.overwrite,
        )  # fmt: skip
    except (SequenceError, FileExistsError) as exc:
        hint = "; --overwrite replaces it" if isinstance(exc, FileExistsError) and not args.overwrite else ""
        print(f"[csr_import] error: {exc}{hint}", file=sys.stderr)
        return 1
    what = f"{summary['frames']} {summary['format']} frames"
    print(f"[csr_import] {what} as episode {summary['episode_id']!r} in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
