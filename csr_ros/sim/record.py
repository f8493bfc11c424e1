"""`record`: simulate rearrangement episodes and write each phase as a rosbag2 bag.

For episode k the room seed is S + k (the episode seed is the room seed), so the same command always writes
the same bags. Each phase is the start observation plus one observation per action of the trajectory, so a
150-step phase has 151 frames. Output: ``<out>/<episode_id>/{walkthrough,unshuffle}/`` (see
csr_ros.bag.episode_bag for topics and metadata), with the episode's ground truth and the trajectory's actions
in each bag's ``csr_episode.json``, with the depth sensor model's parameters (csr_ros.sim.depth_noise).

    record --seed 200000 --episodes 2 --out bags/ [--trajectory coverage|heuristic] [--steps 150]
           [--depth-format png|raw|none]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from csr_ros.bag.episode_bag import DEPTH_FORMATS, IMAGE_FORMATS, STORAGES, write_episode_bags
from csr_ros.core.types import Phase
from csr_ros.sim.env import RearrangementEnv
from csr_ros.sim.episode import Episode, make_episode
from csr_ros.sim.rooms import split_of
from csr_ros.sim.trajectories import (
    DEFAULT_STEP_BUDGET,
    coverage_trajectory,
    heuristic_trajectory,
    visibility_oracle,
)
from csr_ros.sim.types import Observation

TRAJECTORIES = ("coverage", "heuristic")


def episode_id_of(room_seed: int) -> str:
    return f"room{room_seed:06d}"


def simulate_phase(
    env: RearrangementEnv,
    episode: Episode,
    phase: Phase,
    trajectory: str,
    steps: int,
    reverse_unshuffle: bool = True,
) -> tuple[list[Observation], list[str]]:
    """Plan the trajectory, reset to the phase's configuration and run it; returns observations, actions."""
    env.reset(episode, phase)
    if trajectory == "coverage":
        actions = coverage_trajectory(env.navigator, episode.start_pose, budget=steps)
    elif trajectory == "heuristic":
        # The GT-T ablation may look at the ground truth; the oracle changes the env, so reset afterwards.
        oracle = visibility_oracle(env, episode)
        actions = heuristic_trajectory(
            env.navigator, episode, phase, budget=steps, can_see=oracle, reverse_unshuffle=reverse_unshuffle
        )
    else:
        raise ValueError(f"trajectory must be one of {TRAJECTORIES}, got {trajectory!r}")
    first = env.reset(episode, phase)
    return [first] + [env.step(action) for action in actions], actions


def record_episode(
    env: RearrangementEnv,
    room_seed: int,
    out: Path,
    trajectory: str = "coverage",
    steps: int = DEFAULT_STEP_BUDGET,
    storage: str = "mcap",
    image_format: str = "jpeg",
    overwrite: bool = False,
    log=print,  # noqa: ANN001 - any print-like callable
    depth_format: str = "png",
) -> tuple[Path, Path]:
    """Simulate one episode in both phases and write its two bags (depth as the env's sensor reports it)."""
    t0 = time.perf_counter()
    episode = make_episode(room_seed)
    phases: dict[Phase, tuple[list[Observation], list[str]]] = {}
    for phase in (Phase.WALKTHROUGH, Phase.UNSHUFFLE):
        t = time.perf_counter()
        observations, actions = simulate_phase(env, episode, phase, trajectory, steps)
        failed = sum(not o.action_success for o in observations[1:])
        boxes = sum(len(o.boxes) for o in observations) / len(observations)
        log(
            f"  {phase.name.lower():11s} {len(actions):4d} actions ({failed} failed), "
            f"{boxes:.1f} boxes/frame, {time.perf_counter() - t:.1f} s"
        )
        phases[phase] = (observations, actions)
    metadata: dict[str, Any] = {
        **episode.metadata(),
        "episode_id": episode_id_of(room_seed),
        "trajectory": trajectory,
        "step_budget": steps,
        "actions": {p.name.lower(): phases[p][1] for p in phases},
    }
    walk, unshuffle = write_episode_bags(
        out,
        episode_id_of(room_seed),
        phases[Phase.WALKTHROUGH][0],
        phases[Phase.UNSHUFFLE][0],
        metadata=metadata,
        storage=storage,
        image_format=image_format,
        depth_format=depth_format,
        depth_noise=env.depth_noise.to_dict() if env.depth_noise is not None else {"model": "none"},
        overwrite=overwrite,
    )
    size_mb = sum(f.stat().st_size for p in (walk, unshuffle) for f in p.iterdir()) / 1e6
    log(
        f"  wrote {walk.parent} ({size_mb:.1f} MB) in {time.perf_counter() - t0:.1f} s; "
        f"shuffled {list(episode.shuffled)}, moved {list(episode.moved)}"
    )
    return walk, unshuffle


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="record", description="Simulate walkthrough/unshuffle episodes and write them as rosbag2 bags."
    )
    parser.add_argument("--seed", type=int, required=True, help="room seed of the first episode")
    parser.add_argument("--episodes", type=int, default=1, help="number of episodes (room seeds S, S+1, ...)")
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    parser.add_argument(
        "--trajectory",
        choices=TRAJECTORIES,
        default="coverage",
        help="coverage explorer (no object ground truth) or the GT-T heuristic",
    )
    parser.add_argument("--steps", type=int, default=DEFAULT_STEP_BUDGET, help="step budget per phase")
    parser.add_argument("--storage", choices=sorted(STORAGES), default="mcap", help="rosbag2 storage plugin")
    parser.add_argument(
        "--image-format",
        choices=IMAGE_FORMATS,
        default="jpeg",
        help="jpeg: sensor_msgs/CompressedImage on /camera/image_raw/compressed; "
        "raw: sensor_msgs/Image on /camera/image_raw",
    )
    parser.add_argument(
        "--depth-format",
        choices=DEPTH_FORMATS,
        default="png",
        help="png: compressedDepth (16UC1 PNG) on /camera/depth/image_raw/compressedDepth; "
        "raw: 16UC1 sensor_msgs/Image on /camera/depth/image_raw; none: no depth topic",
    )
    parser.add_argument("--overwrite", action="store_true", help="replace existing episode bags")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error("--episodes must be >= 1")
    if args.steps < 0:
        parser.error("--steps must be >= 0")
    try:
        split_of(args.seed + args.episodes - 1)
        splits = {split_of(args.seed + k) for k in range(args.episodes)}
    except ValueError as exc:
        parser.error(str(exc))
    env = RearrangementEnv()
    t0 = time.perf_counter()
    try:
        for k in range(args.episodes):
            room_seed = args.seed + k
            print(
                f"[record] episode {k + 1}/{args.episodes}: "
                f"room seed {room_seed} ({split_of(room_seed)} split)",
                flush=True,
            )
            record_episode(
                env,
                room_seed,
                args.out,
                args.trajectory,
                args.steps,
                args.storage,
                args.image_format,
                args.overwrite,
                log=lambda s: print(s, flush=True),
                depth_format=args.depth_format,
            )
    except (FileExistsError, ValueError) as exc:
        hint = "; --overwrite replaces it" if isinstance(exc, FileExistsError) and not args.overwrite else ""
        print(f"[record] error: {exc}{hint}", file=sys.stderr)
        return 1
    finally:
        env.close()
    print(
        f"[record] {args.episodes} episode(s) from split(s) {sorted(splits)} in {args.out} "
        f"({time.perf_counter() - t0:.1f} s)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
