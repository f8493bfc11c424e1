"""The sample episodes in bags/: complete, small, readable, and exactly what `make bags` regenerates."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from csr_ros.bag.reader import open_bag, read_episode
from csr_ros.sim import record
from test.conftest import REPO_ROOT

BAGS = REPO_ROOT / "bags"


def episode_dirs() -> list[Path]:
    return sorted(p for p in BAGS.glob("room*") if p.is_dir())


def test_at_least_two_complete_episodes_under_15_mb() -> None:
    episodes = episode_dirs()
    assert len(episodes) >= 2
    total = sum(f.stat().st_size for f in BAGS.rglob("*") if f.is_file())
    assert total <= 15_000_000, f"bags/ holds {total / 1e6:.1f} MB"
    for episode in episodes:
        for phase in ("walkthrough", "unshuffle"):
            bag = open_bag(episode / phase)
            assert set(bag.topic_counts) == {
                "/camera/image_raw/compressed",
                "/camera/camera_info",
                "/agent/step",
                "/csr/gt/detections",
                "/camera/depth/image_raw/compressedDepth",
                "/camera/pose",
            }
            assert len(set(bag.topic_counts.values())) == 1 and not bag.unknown_types
        phase = read_episode(episode / "walkthrough")
        meta = phase.metadata["episode"]
        assert meta["split"] == "test" and meta["moved"]
        assert phase.has_depth and phase.metadata["depth_noise"]["model"] == "kinect_v1"
        step = phase.steps[len(phase.steps) // 2]
        assert step.depth.shape == step.rgb.shape[:2] and step.camera_pose.shape == (4, 4)
        reading = step.depth[step.depth > 0]
        assert 0.5 < (step.depth > 0).mean() and 0.4 <= reading.min() and reading.max() <= 4.5


def assert_close(a: object, b: object, where: str, tol: float = 1e-3) -> None:
    """Equal JSON-like structures, numbers within `tol`."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and sorted(a) == sorted(b), where
        for k in a:
            assert_close(a[k], b[k], f"{where}.{k}", tol)
    elif isinstance(a, list | tuple):
        assert isinstance(b, list | tuple) and len(a) == len(b), where
        for k, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_close(x, y, f"{where}[{k}]", tol)
    elif isinstance(a, float) and not isinstance(b, bool):
        assert isinstance(b, int | float) and abs(a - b) <= tol, (where, a, b)
    else:
        assert a == b, (where, a, b)


def test_shipped_bags_regenerate_from_their_seed(tmp_path: Path) -> None:
    shipped = episode_dirs()[0]
    seed = int(shipped.name.removeprefix("room"))
    assert record.main(["--seed", str(seed), "--out", str(tmp_path)]) == 0
    for phase in ("walkthrough", "unshuffle"):
        old, new = read_episode(shipped / phase), read_episode(tmp_path / shipped.name / phase)
        # MuJoCo's floating point differs between CPUs (an AMD EPYC settles objects ~1e-4 away from the Intel
        # Xeon that recorded bags/): the episode must agree in its structure and to 1e-3 in its numbers.
        assert_close(old.metadata["episode"], new.metadata["episode"], "episode")
        assert len(old.steps) == len(new.steps)
        for a, b in zip(old.steps, new.steps, strict=True):
            assert (a.pose, a.action, a.action_success, a.end_of_phase) == (
                b.pose,
                b.action,
                b.action_success,
                b.end_of_phase,
            )
            assert np.array_equal(a.boxes, b.boxes) and np.array_equal(a.instance_ids, b.instance_ids)
            # Rendering is deterministic here; a different Mesa build could shift a few pixels.
            assert np.abs(a.rgb.astype(int) - b.rgb.astype(int)).mean() < 2.0
            np.testing.assert_allclose(a.camera_pose, b.camera_pose, atol=1e-9)
            # The sensor noise is seeded by the episode; a ~1e-4 m settling difference may move a reading
            # across a quantisation step here and there, nothing more.
            assert np.median(np.abs(a.depth - b.depth)) == 0.0 and np.abs(a.depth - b.depth).mean() < 0.01
