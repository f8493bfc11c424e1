"""The main job on real frames: a few frames of the 7-Scenes sample (read from ../shared beside the checkout,
never copied here) imported with csr_import and replayed through the whole node graph with the depth
detector; the result folder describes a run without ground truth."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import pytest

from csr_ros.bag.rgbd_import import import_sequence
from csr_ros.tools.demo import read_recording
from test.conftest import REPO_ROOT

SAMPLE = REPO_ROOT.parent / "shared" / "data" / "7scenes-sample"

pytestmark = [
    pytest.mark.ros,
    pytest.mark.slow,
    pytest.mark.skipif(not SAMPLE.is_dir(), reason=f"the real 7-Scenes sample is not at {SAMPLE}"),
]


def test_a_real_sequence_runs_through_the_node_graph(tmp_path: Path, worker_domain_id: int) -> None:
    episode = tmp_path / "real"
    import_sequence(SAMPLE, episode, first=0, last=10, stride=2, size=(160, 120), progress=None)  # 3 + 3
    out = tmp_path / "run"
    env = dict(os.environ)
    env.update(ROS_DOMAIN_ID=str(worker_domain_id), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               ROS_LOG_DIR=str(tmp_path / "ros_log"), PYTHONUNBUFFERED="1")  # fmt: skip
    command = [sys.executable, "-m", "csr_ros.tools.demo", "--episode", str(episode), "--out", str(out),
               "--set", "encoder.threads=1", "--set", "detector.backend=depth"]  # fmt: skip
    result = subprocess.run(command, env=env, capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stdout[-5000:] + result.stderr[-5000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["real"] is True and summary["moved"]["ground_truth"] == []
    for phase in ("walkthrough", "unshuffle"):
        s = summary[phase]
        assert s["frames"] == s["frames_in_bag"] == 3
        assert s["nodes"] > 0 and s["nodes_over_time"] == sorted(s["nodes_over_time"])
        assert s["nodes_over_time"][-1] == s["nodes"]
    assert summary["detection"]["boxes"] > 0  # the depth backend found objects on real frames
    moved = summary["moved"]
    assert moved["flagged"] == len(moved["pairs"]) <= moved["matched"]
    assert moved["false_alarms_per_node"] == moved["flagged"] / summary["walkthrough"]["nodes"]
    plan = json.loads((out / "plan.json").read_text())
    assert summary["plan"]["objects"] == len(plan["objects"]) == moved["flagged"]
    for obj in plan["objects"]:  # off the grid: no actions, but poses to stand at, in the map frame
        assert obj["actions_to_object"] == [] and obj["pickup_pose_valid"] and obj["place_pose_valid"]
    assert plan["header"]["frame_id"] == "map"
    picture = cv2.imread(str(out / "summary.png"))
    assert picture is not None and picture.shape[0] > 2 * 120 and picture.std() > 10
    updates = read_recording(out / "recording")["/csr/graph_updates"]
    assert sorted((u.phase, u.step_index) for u in updates) == [(p, k) for p in (0, 1) for k in range(3)]
    assert "moved:" in result.stdout and "false alarms" in result.stdout
