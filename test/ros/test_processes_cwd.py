"""The launcher runs the installed csr_ros from any directory: `python -m` searches the current directory
first, so a csr_ros/ there would run in place of the nodes (`ros2 run` never looks there)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from csr_ros.processes import module_command, node_command


def shadow_package(root: Path) -> None:
    """A csr_ros/ whose import exits with code 7."""
    (root / "csr_ros" / "nodes").mkdir(parents=True)
    (root / "csr_ros" / "__init__.py").write_text("raise SystemExit(7)\n")
    (root / "csr_ros" / "nodes" / "__init__.py").write_text("")


def run_in(cwd: Path, command: list[str]) -> int:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    return subprocess.run(command, cwd=cwd, env=env, timeout=120, check=False).returncode


def test_module_command_ignores_the_current_directory(tmp_path: Path) -> None:
    shadow_package(tmp_path)
    assert run_in(tmp_path, [sys.executable, "-m", "csr_ros.processes"]) == 7  # plain -m finds the shadow
    assert run_in(tmp_path, module_command("csr_ros.processes")) == 0


def test_node_command_uses_module_command() -> None:
    prefix = module_command("csr_ros.nodes.detector")
    command = node_command("detector", None, ["backend:=gt"])
    assert command[: len(prefix)] == prefix
    assert command[len(prefix) :] == ["--ros-args", "-p", "backend:=gt"]
