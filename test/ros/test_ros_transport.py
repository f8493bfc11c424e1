"""Interfaces end to end: csr_msgs import in a fresh process, and graphs cross between two rclpy processes."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
from pathlib import Path

from test.conftest import REPO_ROOT

MSG_DIR = REPO_ROOT / "msg_defs"


def interface_names() -> list[tuple[str, str]]:
    return [
        (p.parent.name, p.stem) for p in sorted(MSG_DIR.glob("msg/*.msg")) + sorted(MSG_DIR.glob("srv/*.srv"))
    ]


def test_every_interface_imports_in_a_fresh_process(ros_env: dict[str, str]) -> None:
    names = interface_names()
    assert len(names) >= 20
    code = "\n".join(
        ["import importlib"]
        + [
            f"m = getattr(importlib.import_module('csr_msgs.{kind}'), '{name}'); "
            + (
                f"m(); print('{name}', len(m.get_fields_and_field_types()))"
                if kind == "msg"
                else f"m.Request(); r = m.Response(); print('{name}', len(r.get_fields_and_field_types()))"
            )
            for kind, name in names
        ]
    )
    # env -i style: nothing sourced, only the venv's python; the wheels' bootstrapper must be enough.
    env = {
        "PATH": "/usr/bin:/bin",
        "HOME": ros_env.get("HOME", "/tmp"),
        "ROS_LOG_DIR": ros_env["ROS_LOG_DIR"],
    }
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120, cwd="/"
    )
    assert out.returncode == 0, out.stderr
    printed = [line.split()[0] for line in out.stdout.splitlines()]
    assert printed == [name for _, name in names]


def test_every_interface_field_is_commented() -> None:
    field_line = re.compile(r"^[A-Za-z_][\w/]*(\[\d*\])?\s+[A-Za-z_]\w*(\s*=\s*\S+)?$")
    missing = []
    for path in sorted(MSG_DIR.glob("msg/*.msg")) + sorted(MSG_DIR.glob("srv/*.srv")):
        for number, line in enumerate(path.read_text().splitlines(), 1):
            stripped = line.strip()
            if not stripped or stripped.startswith("#") or stripped == "---":
                continue
            code = stripped.split("#", 1)[0].strip()
            assert field_line.match(code), f"{path.name}:{number}: unexpected line {line!r}"
            if "#" not in stripped:
                missing.append(f"{path.name}:{number}: {stripped}")
    assert not missing, "fields without a comment:\n" + "\n".join(missing)


def test_local_graph_and_scene_graph_cross_two_processes(ros_env: dict[str, str], tmp_path: Path) -> None:
    result_file = tmp_path / "result.json"
    peer = [sys.executable, "-m", "test.ros_peers.transport_peer"]
    publisher = subprocess.Popen(
        peer + ["publish", "--seed", "11", "--timeout", "90"],
        cwd=REPO_ROOT,
        env=ros_env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        receiver = subprocess.run(
            peer + ["receive", "--seed", "11", "--result", str(result_file), "--timeout", "60"],
            cwd=REPO_ROOT,
            env=ros_env,
            capture_output=True,
            text=True,
            timeout=120,
        )
    finally:
        publisher.send_signal(signal.SIGINT)
        pub_out, _ = publisher.communicate(timeout=30)
    assert receiver.returncode == 0, receiver.stdout + receiver.stderr + pub_out
    assert publisher.returncode == 0, pub_out
    result = json.loads(result_file.read_text())
    assert result["received"] == ["local", "scene"]
    assert result["local_diffs"] == []
    assert result["local_core_equal"] is True
    assert result["scene_diffs"] == []
    assert result["scene_nodes"] > 5 and result["scene_edges"] > 20


def test_message_diff_finds_a_changed_field() -> None:
    from test.ros_peers.transport_peer import diff_messages, expected

    _, local_msg, scene_msg = expected(3)
    _, other_local, other_scene = expected(3)
    assert diff_messages(local_msg, other_local) == [] and diff_messages(scene_msg, other_scene) == []
    other_local.node_features[7] += 1e-3
    other_local.detections.detections[2].instance_id = 99
    count = other_scene.nodes[1].observation_count
    other_scene.nodes[1].observation_count = count + 1
    assert diff_messages(local_msg, other_local) == [
        "msg.detections.detections[2].instance_id: 9 != 99",
        "msg.node_features: 1 values differ",
    ]
    assert diff_messages(scene_msg, other_scene) == [
        f"msg.nodes[1].observation_count: {count} != {count + 1}"
    ]
