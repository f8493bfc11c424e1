"""Benchmark of the simulator: rendering speed, episode generation time and peak memory. Reports only.

- frames/s of RGB + instance segmentation at 224 x 224 from random reachable poses;
- seconds to build + settle a room and to make an episode (walkthrough settle, shuffle, settle again);
- seconds to simulate one episode with two 150-step phases of the coverage explorer (planning included),
  and to write it as two bags;
- peak resident memory of the process (ru_maxrss).

    bench_sim [--rooms 3] [--frames 200] [--steps 150] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from csr_ros.core.types import Phase
from csr_ros.sim.env import RearrangementEnv
from csr_ros.sim.episode import make_episode
from csr_ros.sim.gl import mujoco
from csr_ros.sim.record import record_episode
from csr_ros.sim.rooms import generate_room
from csr_ros.sim.trajectories import random_poses
from csr_ros.sim.world import RoomWorld


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bench_sim", description=__doc__.splitlines()[0])
    parser.add_argument("--rooms", type=int, default=3, help="test-split rooms to measure (seeds 200000...)")
    parser.add_argument("--frames", type=int, default=200, help="frames rendered per room")
    parser.add_argument("--steps", type=int, default=150, help="steps per phase for the episode timing")
    parser.add_argument("--json", type=Path, default=None, help="also write the results as JSON")
    args = parser.parse_args(argv)
    if args.rooms < 1 or args.frames < 1 or args.steps < 0:
        parser.error("--rooms and --frames must be >= 1 and --steps >= 0")

    print(
        f"machine: {platform.machine()}, cpu_count={os.cpu_count()}, python {platform.python_version()}, "
        f"mujoco {mujoco.__version__}, MUJOCO_GL={os.environ.get('MUJOCO_GL')}"
    )
    rows = []
    for k in range(args.rooms):
        seed = 200_000 + k
        t = time.perf_counter()
        world = RoomWorld(generate_room(seed))
        build_s = time.perf_counter() - t
        t = time.perf_counter()
        episode = make_episode(seed)
        episode_s = time.perf_counter() - t
        env = RearrangementEnv()
        env.reset(episode, Phase.WALKTHROUGH)
        poses = random_poses(env.navigator, episode.start_pose, np.random.default_rng(seed), args.frames)
        world.render(poses[0])  # the first frame pays for GL set-up
        t = time.perf_counter()
        for pose in poses:
            world.render(pose)
        seg_fps = len(poses) / (time.perf_counter() - t)
        world.close()
        env.close()
        rows.append(
            {
                "room_seed": seed,
                "build_settle_s": build_s,
                "make_episode_s": episode_s,
                "rgb_seg_fps": seg_fps,
                "instances": len(episode.objects),
            }
        )
        print(
            f"room {seed}: build+settle {build_s:.2f} s, make_episode {episode_s:.2f} s, "
            f"RGB+seg {seg_fps:.1f} frames/s over {len(poses)} random poses",
            flush=True,
        )

    env = RearrangementEnv()
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        record_episode(env, 200_000, Path(tmp), steps=args.steps, log=lambda s: print(s, flush=True))
        episode_total_s = time.perf_counter() - t
    env.close()
    summary = {
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        "rooms": rows,
        "median_rgb_seg_fps": float(np.median([r["rgb_seg_fps"] for r in rows])),
        "median_build_settle_s": float(np.median([r["build_settle_s"] for r in rows])),
        "episode_two_phases_s": episode_total_s,
        "steps_per_phase": args.steps,
        "peak_rss_mb": _peak_rss_mb(),
    }
    print(f"median RGB+seg at 224x224: {summary['median_rgb_seg_fps']:.1f} frames/s (aim: >= 30)")
    print(f"one episode, 2 x {args.steps} steps, simulated and written as bags: {episode_total_s:.1f} s")
    print(f"peak resident memory: {summary['peak_rss_mb']:.0f} MB")
    if args.json:
        args.json.write_text(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
