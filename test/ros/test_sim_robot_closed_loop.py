"""One episode closed loop through the real ROS nodes, with the simulator as the robot node (sim_robot): it
publishes the camera frames, agent steps and ground-truth boxes live, the node graph builds the graphs,
detects the changes and plans, and the robot executes the plan in the simulator."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

SEED = 201_000


def launch(args: list[str], env: dict[str, str], timeout: float = 600) -> subprocess.CompletedProcess:
    command = [sys.executable, "-m", "csr_ros.tools.launch", *args]
    return subprocess.run(command, env=env, capture_output=True, text=True, timeout=timeout)


def test_episode_closed_loop_through_the_node_graph(tmp_path: Path, ros_env: dict[str, str]) -> None:
    result_path = tmp_path / "result.json"
    # Ground-truth boxes and the heuristic views keep it short; the scene-feature rule with a moved threshold
    # of 1.0 flags every matched object, so the plan has objects to fetch and the robot really executes
    # Pickup and Place (the geometric rule, which the 3D boxes would otherwise select, may flag none).
    args = ["--sim-room", str(SEED), "--set", "detector.backend=gt", "--set", "encoder.threads=1",
            "--set", "change_detector.moved_threshold=1.0", "--set", "change_detector.use_geometry=false",
            "--set", "sim_robot.trajectory=heuristic",
            "--set", "sim_robot.steps=30", "--set", f"sim_robot.result_path={result_path}",
            "--set", "sim_robot.max_actions=300", "--pace", "2"]  # fmt: skip
    out = launch(args, ros_env)
    logs = out.stdout[-6000:] + out.stderr[-3000:]
    assert out.returncode == 0, logs
    assert "[sim_robot" in out.stdout and "sim_robot finished: stopping everything" in out.stdout, logs
    result = json.loads(result_path.read_text())
    assert result["room_seed"] == SEED and result["start_misplaced"] == len(result["moved"]) > 0
    # Every frame the robot sent came back as a graph update: with --pace the simulator waits for the
    # pipeline, so a slow CPU drops nothing.
    assert result["graph_updates"] == result["frames_sent"] > 0, result
    # sim_robot sends each frame's CameraInfo, so the detector lifts the boxes to 3D as from a bag.
    arrays, grounded = map(int, re.search(r"(\d+) detection arrays \((\d+) with 3D\)", out.stdout).groups())
    assert grounded >= arrays - 2 > 0, logs  # the first frames may come before the CameraInfo subscription
    assert result["plan_objects"] > 0, result
    # Pickup targets are checked against what each planned object looked like in the walkthrough.
    checked = re.search(
        r"walkthrough appearance of (\d+) of (\d+) objects \((\d+) of (\d+) frames", out.stdout
    )
    assert checked is not None, logs
    assert int(checked[1]) == int(checked[2]) == result["plan_objects"], logs
    # Most frames' box features reached it (the first ones can go out before sim_robot has discovered the
    # encoder's publisher, more of them on a loaded machine).
    assert 2 * int(checked[3]) > int(checked[4]) > 0, logs
    # The action budget may run out with one object in hand.
    assert result["actions"] > 0 and result["picked"] >= 1, result
    assert result["picked"] - 1 <= result["placed"] <= result["picked"], result
    assert result["actions"] <= 300  # the action budget
    assert 0.0 <= result["fixed_strict"] <= 1.0 and result["energy"] >= 0.0


def test_sim_robot_rejects_a_bad_trajectory(ros_env: dict[str, str]) -> None:
    command = [sys.executable, "-m", "csr_ros.nodes.sim_robot", "--ros-args", "-p", "trajectory:=random"]
    out = subprocess.run(command, env=ros_env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out.stdout + out.stderr
    assert "trajectory must be 'coverage' or 'heuristic'" in out.stdout + out.stderr


def test_launch_refuses_bags_and_a_sim_room_together(ros_env: dict[str, str], tmp_path: Path) -> None:
    out = launch(["--sim-room", "1", "--bags", str(tmp_path)], ros_env, timeout=60)
    assert out.returncode == 2 and "not both" in out.stderr
