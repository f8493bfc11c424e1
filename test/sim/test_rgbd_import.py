"""csr_import: real RGB-D sequences (7-Scenes, TUM RGB-D) as episode bags that read back like the sim's."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from csr_ros.bag.reader import read_episode
from csr_ros.bag.rgbd_import import (
    SequenceError,
    agent_pose,
    frame_range,
    import_sequence,
    map_pose,
    parse_size,
    read_sequence,
)
from csr_ros.core.geometry import quaternion_from_pose
from csr_ros.tools.csr_import import main
from test.conftest import REPO_ROOT

SAMPLE = REPO_ROOT.parent / "shared" / "data" / "7scenes-sample"  # real frames, never copied into the repo


def reprojection_error_m(a: object, b: object, k: np.ndarray) -> float:
    """Median |depth of b - depth predicted from a's depth and both poses| over the pixels both see."""
    h, w = a.depth.shape
    v, u = np.mgrid[0:h, 0:w] + 0.5
    valid = a.depth > 0
    z = a.depth[valid]
    cam = np.stack(
        [(u[valid] - k[0, 2]) / k[0, 0] * z, (v[valid] - k[1, 2]) / k[1, 1] * z, z, np.ones_like(z)]
    )
    in_b = np.linalg.inv(b.camera_pose) @ a.camera_pose @ cam
    zb = in_b[2]
    ub, vb = k[0, 0] * in_b[0] / zb + k[0, 2], k[1, 1] * in_b[1] / zb + k[1, 2]
    seen = (zb > 0) & (ub >= 0) & (ub < w) & (vb >= 0) & (vb < h)
    measured = b.depth[vb[seen].astype(int), ub[seen].astype(int)]
    both = measured > 0
    assert both.sum() > 0.3 * h * w, "consecutive frames should overlap"
    return float(np.median(np.abs(measured[both] - zb[seen][both])))


@pytest.mark.skipif(not SAMPLE.is_dir(), reason=f"the real 7-Scenes sample is not at {SAMPLE}")
def test_a_real_7scenes_sequence_imports_with_consistent_depth_poses_and_intrinsics(tmp_path: Path) -> None:
    out = tmp_path / "episode"
    summary = import_sequence(SAMPLE, out, first=0, last=19, size=(160, 120), progress=None)
    assert summary["frames"] == 20 and summary["format"] == "7scenes"
    sequence = read_sequence(SAMPLE)
    walk, unshuffle = read_episode(out / "walkthrough"), read_episode(out / "unshuffle")
    assert (len(walk.steps), len(unshuffle.steps)) == (10, 10)
    # K scaled with the 640x480 -> 160x120 resize: fx 585 / 4, c = (320, 240) / 4.
    np.testing.assert_allclose(walk.camera_matrix, [[146.25, 0, 80], [0, 146.25, 60], [0, 0, 1]])
    assert walk.metadata["episode"]["real"] is True and walk.metadata["episode"]["moved"] == []
    stamps = [s.stamp_ns for s in walk.steps + unshuffle.steps]  # one clock: the unshuffle comes later
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
    for k, step in enumerate(walk.steps + unshuffle.steps):
        frame = sequence.frames[k]
        # In the z-up map: the same camera, turned so that the world's up (-y) is z.
        np.testing.assert_allclose(step.camera_pose, map_pose(frame.pose, "-y"), atol=1e-6)
        assert step.pose == pytest.approx(agent_pose(frame.pose, "-y"), abs=1e-5)
        on_floor = agent_pose(step.camera_pose, "+z")
        np.testing.assert_allclose(dataclasses.astuple(step.pose), dataclasses.astuple(on_floor), atol=1e-6)
        assert step.camera_pose[2, 1] < -0.5  # an upright hand-held camera: image down is the map down
        assert step.action in ("", None) and len(step.boxes) == 0
        valid = step.depth[step.depth > 0]
        assert valid.size > 0.5 * step.depth.size and 0.3 < float(np.median(valid)) < 5.0  # metres, not mm
    # Depth, poses and K agree: frame k's depth, moved by both poses, predicts frame k+1's to a few cm.
    for a, b in zip(walk.steps[:3], walk.steps[1:4], strict=True):
        assert reprojection_error_m(a, b, walk.camera_matrix) < 0.03


def _write_tum(root: Path, stamps: list[float], depth_offset_s: float = 0.01) -> None:
    root.mkdir()
    (root / "rgb").mkdir()
    (root / "depth").mkdir()
    rgb_lines, depth_lines, truth_lines = ["# rgb"], ["# depth"], ["# ground truth"]
    for k, t in enumerate(stamps):
        cv2.imwrite(str(root / "rgb" / f"{t:.6f}.png"), np.full((48, 64, 3), 40 * k, np.uint8))
        cv2.imwrite(str(root / "depth" / f"{t:.6f}.png"), np.full((48, 64), 5000 * (k + 1), np.uint16))
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth_lines.append(f"{t + depth_offset_s:.6f} depth/{t:.6f}.png")
        truth_lines.append(f"{t + 0.005:.6f} {k:.1f} 2.0 1.5 0 0 0 1")
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    (root / "groundtruth.txt").write_text("\n".join(truth_lines) + "\n")


def test_a_tum_folder_associates_depth_and_poses_within_20_ms(tmp_path: Path) -> None:
    root = tmp_path / "tum"
    _write_tum(root, [10.0, 10.2, 10.4, 10.6])
    with (root / "rgb.txt").open("a") as f:  # a colour frame with no depth or pose near it is left out
        f.write("20.000000 rgb/10.000000.png\n")
    sequence = read_sequence(root)
    assert sequence.format == "tum" and len(sequence.frames) == 4
    assert [f.pose[0, 3] for f in sequence.frames] == [0.0, 1.0, 2.0, 3.0]
    out = tmp_path / "episode"
    import_sequence(root, out, rate_hz=10.0, progress=None)
    walk = read_episode(out / "walkthrough")
    assert len(walk.steps) == 2
    np.testing.assert_allclose(walk.steps[1].depth, 2.0)  # 10000 at 5000 per metre
    np.testing.assert_allclose(walk.camera_matrix, [[525, 0, 319.5], [0, 525, 239.5], [0, 0, 1]])
    assert walk.steps[1].stamp_ns - walk.steps[0].stamp_ns == 100_000_000
    # Depth 25 ms away is too far to pair: then no frame has depth.
    _write_tum(tmp_path / "far", [1.0, 1.2], depth_offset_s=0.025)
    with pytest.raises(SequenceError, match="within 0.02 s"):
        read_sequence(tmp_path / "far")


def _seven_scenes(root: Path, frames: int = 3, depth_dtype: type = np.uint16) -> Path:
    root.mkdir()
    np.savetxt(root / "camera-intrinsics.txt", [[50, 0, 32], [0, 50, 24], [0, 0, 1]])
    for k in range(frames):
        stem = root / f"frame-{k:06d}"
        cv2.imwrite(f"{stem}.color.png", np.zeros((48, 64, 3), np.uint8))
        cv2.imwrite(f"{stem}.depth.png", np.full((48, 64), 1000, depth_dtype))
        pose = np.eye(4)
        pose[0, 3] = k
        np.savetxt(f"{stem}.pose.txt", pose)
    return root


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (lambda r: (r / "frame-000001.pose.txt").unlink(), "pose missing: .*frame-000001.pose.txt"),
        (lambda r: (r / "camera-intrinsics.txt").unlink(), "intrinsics missing: .*camera-intrinsics.txt"),
        (lambda r: (r / "frame-000002.pose.txt").write_text("1 2 3\n"), "4x4 matrix: .*000002.pose.txt"),
        (lambda r: np.savetxt(r / "frame-000001.pose.txt", 2 * np.eye(4)), "not a rigid transform .*000001"),
        (lambda r: cv2.imwrite(str(r / "frame-000001.depth.png"), np.zeros((24, 32), np.uint16)),
         "sizes differ: frame-000001.color.png 64x48, frame-000001.depth.png 32x24"),
        (lambda r: cv2.imwrite(str(r / "frame-000000.depth.png"), np.zeros((48, 64), np.uint8)),
         "16-bit single-channel PNG: .*frame-000000.depth.png is uint8"),
        (lambda r: (r / "frame-000002.depth.png").unlink(), "depth missing for frame-000002.color.png"),
    ],
)  # fmt: skip
def test_bad_7scenes_input_names_the_file(tmp_path: Path, damage: object, message: str) -> None:
    root = _seven_scenes(tmp_path / "seq")
    damage(root)  # type: ignore[operator]
    with pytest.raises(SequenceError, match=message):
        import_sequence(root, tmp_path / "out", progress=None)
    assert not (tmp_path / "out" / "walkthrough").exists() or not list((tmp_path / "out").rglob("*.mcap"))


def test_the_command_line_imports_and_reports_errors(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root = _seven_scenes(tmp_path / "seq", frames=4)
    assert main([str(root), "--out", str(tmp_path / "ep"), "--resize", "32x24", "--split", "0.75"]) == 0
    assert (len(read_episode(tmp_path / "ep" / "walkthrough").steps), 3) == (3, 3)
    assert read_episode(tmp_path / "ep" / "unshuffle").camera_matrix[0, 0] == pytest.approx(25.0)
    assert main([str(root), "--out", str(tmp_path / "ep")]) == 1  # exists: not replaced without --overwrite
    assert "already exists; --overwrite replaces it" in capsys.readouterr().err
    assert main([str(root), "--out", str(tmp_path / "ep"), "--overwrite", "--split", "0.5"]) == 0
    assert len(read_episode(tmp_path / "ep" / "walkthrough").steps) == 2
    assert main([str(tmp_path / "nowhere"), "--out", str(tmp_path / "x")]) == 1
    assert "sequence folder not found" in capsys.readouterr().err
    assert main([str(root), "--out", str(tmp_path / "y"), "--frames", "2:2"]) == 1
    assert "need 2 or more" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([str(root), "--out", str(tmp_path / "z"), "--resize", "big"])
    assert parse_size("320x240") == (320, 240) and frame_range("5:") == (5, None)


@pytest.mark.parametrize("up", ["-y", "+z"])
def test_agent_pose_is_the_camera_on_the_floor_plane(up: str) -> None:
    def camera(forward: np.ndarray, down: np.ndarray) -> np.ndarray:
        t = np.eye(4)
        right = np.cross(down, forward)
        t[:3, :3] = np.stack([right, down, forward], axis=1)
        t[:3, 3] = (1.0, 2.0, 3.0)
        return t

    down = np.array([0.0, 1.0, 0.0]) if up == "-y" else np.array([0.0, 0.0, -1.0])
    second = np.array([0.0, 0.0, 1.0]) if up == "-y" else np.array([0.0, 1.0, 0.0])  # the second floor axis
    level = agent_pose(camera(np.array([1.0, 0.0, 0.0]), down), up)
    assert (level.yaw_deg, level.horizon_deg) == pytest.approx((0.0, 0.0), abs=1e-9)
    assert (level.x, level.y) == ((1.0, 3.0) if up == "-y" else (1.0, 2.0))
    assert agent_pose(camera(second, down), up).yaw_deg == pytest.approx(90.0)
    pitch = math.radians(30)
    forward = math.cos(pitch) * np.array([1.0, 0.0, 0.0]) + math.sin(pitch) * down
    tilted_down = math.cos(pitch) * down - math.sin(pitch) * np.array([1.0, 0.0, 0.0])
    assert agent_pose(camera(forward, tilted_down), up).horizon_deg == pytest.approx(30.0)
    assert quaternion_from_pose(camera(forward, tilted_down))[1].shape == (4,)
