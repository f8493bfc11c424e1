"""`draw_episode`: a top-down PNG of a recorded episode.

It shows the room (walls, receptacles in their colours, labelled by kind), every pickupable object at its
walkthrough (goal) place, each moved object with an arrow from its goal to its shuffled place, and both
trajectories (walkthrough blue, unshuffle orange; a tick shows the heading, a ring the start). The room layout
is regenerated from the room seed (rooms are a pure function of it); objects and trajectories come from the
episode's bags.

    draw_episode bags/room200000 --out episode.png
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from csr_ros.bag.reader import BagError, read_episode
from csr_ros.core.types import AgentPose
from csr_ros.sim.episode import Episode
from csr_ros.sim.rooms import generate_room
from csr_ros.viz.image_file import write_image

# BGR colours.
WALKTHROUGH_COLOUR = (200, 110, 30)
UNSHUFFLE_COLOUR = (30, 140, 240)
PLAN_COLOUR = (40, 170, 40)  # BGR
MOVED_COLOUR = (40, 40, 220)
TEXT_COLOUR = (30, 30, 30)
MARGIN_PX = 40
LEGEND_PX = 70


def _bgr(rgba: Sequence[float]) -> tuple[int, int, int]:
    return int(rgba[2] * 255), int(rgba[1] * 255), int(rgba[0] * 255)


def draw_episode(
    episode: Episode,
    walkthrough_poses: Sequence[AgentPose],
    unshuffle_poses: Sequence[AgentPose],
    px_per_m: float = 90.0,
    title: str = "",
    plan_poses: Sequence[AgentPose] = (),
) -> np.ndarray:
    """The top-down picture as a BGR uint8 image; plan_poses: an executed plan's path, drawn third."""
    spec = generate_room(episode.room_seed)
    width = int(spec.width * px_per_m) + 2 * MARGIN_PX
    height = int(spec.depth * px_per_m) + 2 * MARGIN_PX + LEGEND_PX
    image = np.full((height, width, 3), 250, np.uint8)

    def px(x: float, y: float) -> tuple[int, int]:
        # Room +y points up in the picture.
        return int(round(MARGIN_PX + x * px_per_m)), int(round(MARGIN_PX + (spec.depth - y) * px_per_m))

    cv2.rectangle(image, px(0, spec.depth), px(spec.width, 0), (225, 225, 225), -1)
    cv2.rectangle(image, px(0, spec.depth), px(spec.width, 0), (60, 60, 60), 3)
    for rec in spec.receptacles:
        x0, y0, x1, y1 = rec.footprint
        colour = _bgr(rec.geoms[0].material.rgba) if rec.geoms else (150, 150, 150)
        cv2.rectangle(image, px(x0, y1), px(x1, y0), colour, -1)
        cv2.rectangle(image, px(x0, y1), px(x1, y0), (70, 70, 70), 1)
        cx, cy = px((x0 + x1) / 2, (y0 + y1) / 2)
        for colour, thickness in (((255, 255, 255), 2), (TEXT_COLOUR, 1)):  # a white halo, then the text
            org = (cx - 4 * len(rec.kind), cy + 4)
            cv2.putText(image, rec.kind, org, cv2.FONT_HERSHEY_SIMPLEX, 0.38, colour, thickness, cv2.LINE_AA)

    moved = set(episode.moved)
    for inst, record in sorted(episode.objects.items()):
        if not record["pickupable"]:
            continue
        goal = record["walkthrough"]["pose"]["position"]
        colour = MOVED_COLOUR if inst in moved else (90, 90, 90)
        cv2.circle(image, px(goal[0], goal[1]), 4, colour, -1, cv2.LINE_AA)
        if inst in moved:
            now = record["unshuffle"]["pose"]["position"]
            cv2.arrowedLine(
                image, px(goal[0], goal[1]), px(now[0], now[1]), MOVED_COLOUR, 2, cv2.LINE_AA, tipLength=0.15
            )
            cv2.circle(image, px(now[0], now[1]), 5, MOVED_COLOUR, 1, cv2.LINE_AA)
            cv2.putText(
                image,
                str(inst),
                (px(goal[0], goal[1])[0] + 5, px(goal[0], goal[1])[1] - 5),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.4,
                MOVED_COLOUR,
                1,
                cv2.LINE_AA,
            )

    for poses, colour, offset in (
        (walkthrough_poses, WALKTHROUGH_COLOUR, -2),
        (unshuffle_poses, UNSHUFFLE_COLOUR, 2),
        (plan_poses, PLAN_COLOUR, 0),
    ):
        points = [(p[0] + offset, p[1] + offset) for p in (px(q.x, q.y) for q in poses)]
        if len(points) > 1:
            cv2.polylines(image, [np.array(points, np.int32)], False, colour, 2, cv2.LINE_AA)
        for pose, point in zip(poses, points, strict=True):
            yaw = math.radians(pose.yaw_deg)
            tip = (int(point[0] + 7 * math.cos(yaw)), int(point[1] - 7 * math.sin(yaw)))
            cv2.line(image, point, tip, colour, 1, cv2.LINE_AA)
        if points:
            cv2.circle(image, points[0], 8, colour, 2, cv2.LINE_AA)

    legend = [
        ("walkthrough", WALKTHROUGH_COLOUR),
        ("unshuffle", UNSHUFFLE_COLOUR),
        ("moved: goal -> shuffled", MOVED_COLOUR),
    ] + ([("executed plan", PLAN_COLOUR)] if len(plan_poses) else [])
    # Lay the legend out first: it wraps when a narrow room leaves no space on one line.
    places, x, row = [], MARGIN_PX, 0
    for text, _ in legend:
        if x > MARGIN_PX and x + 40 + 9 * len(text) > width:
            x, row = MARGIN_PX, row + 1
        places.append((x, row))
        x += 40 + 9 * len(text)
    if row:
        image = np.vstack([image, np.full((22 * row, width, 3), 250, np.uint8)])
    y0 = height - LEGEND_PX + 22
    for (text, colour), (x, r) in zip(legend, places, strict=True):
        y = y0 + 22 * r
        cv2.line(image, (x, y - 4), (x + 24, y - 4), colour, 3, cv2.LINE_AA)
        cv2.putText(image, text, (x + 30, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, TEXT_COLOUR, 1, cv2.LINE_AA)
    y = y0 + 22 * row
    caption = title or (
        f"room {episode.room_seed} ({episode.split}): {len(moved)} moved "
        f"{sorted(moved)}, {len(walkthrough_poses)} + {len(unshuffle_poses)} poses"
    )
    cv2.putText(
        image, caption, (MARGIN_PX, y + 28), cv2.FONT_HERSHEY_SIMPLEX, 0.45, TEXT_COLOUR, 1, cv2.LINE_AA
    )
    return image


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="draw_episode", description="Top-down PNG of a recorded episode.")
    parser.add_argument("episode_dir", type=Path, help="directory holding walkthrough/ and unshuffle/ bags")
    parser.add_argument(
        "--out", type=Path, default=None, help="PNG path (default: <episode_dir>/topdown.png)"
    )
    parser.add_argument("--px-per-m", type=float, default=90.0, help="scale, pixels per metre")
    args = parser.parse_args(argv)
    try:
        walk = read_episode(args.episode_dir / "walkthrough")
        unshuffle = read_episode(args.episode_dir / "unshuffle")
    except (FileNotFoundError, BagError) as exc:
        print(f"[draw_episode] error: {exc}", file=sys.stderr)
        return 1
    metadata = walk.metadata.get("episode") if walk.metadata else None
    if not metadata:
        print(f"[draw_episode] error: {args.episode_dir} has no episode metadata", file=sys.stderr)
        return 1
    episode = Episode.from_metadata(metadata)
    image = draw_episode(
        episode, [s.pose for s in walk.steps], [s.pose for s in unshuffle.steps], px_per_m=args.px_per_m
    )
    out = args.out or args.episode_dir / "topdown.png"
    try:
        write_image(out, image)
    except OSError as exc:
        print(f"[draw_episode] error: {exc}", file=sys.stderr)
        return 1
    print(f"[draw_episode] wrote {out} ({image.shape[1]}x{image.shape[0]})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
