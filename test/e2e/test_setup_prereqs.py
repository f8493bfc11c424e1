"""`make setup` stops with a clear message when a prerequisite is missing, before anything is built."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

from test.conftest import REPO_ROOT


def run_setup(tmp_path: Path, path_dirs: list[Path], python: str) -> subprocess.CompletedProcess[str]:
    env = {"PATH": os.pathsep.join(str(p) for p in path_dirs), "HOME": str(tmp_path)}
    make = shutil.which("make")
    assert make is not None
    return subprocess.run(
        [make, "-C", str(REPO_ROOT), f"VENV={tmp_path / 'venv'}", f"PYTHON={python}", "setup"],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_missing_python(tmp_path: Path) -> None:
    out = run_setup(tmp_path, [Path("/usr/bin"), Path("/bin")], python="python3.11-not-installed")
    assert out.returncode != 0
    assert "ERROR: python3.11-not-installed not found" in out.stderr
    assert not (tmp_path / "venv").exists()


def test_wrong_python_version(tmp_path: Path) -> None:
    out = run_setup(tmp_path, [Path("/usr/bin"), Path("/bin")], python="/bin/true")
    assert out.returncode != 0
    assert "is not Python 3.11" in out.stderr


def test_missing_cmake(tmp_path: Path) -> None:
    # A PATH with a Python 3.11 and the basic tools, but no cmake.
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    python = Path(sys.base_prefix) / "bin" / "python3.11"
    (bin_dir / "python3.11").symlink_to(python if python.exists() else sys.executable)
    for tool in ("cc", "c++", "sh", "env", "touch", "head", "test"):
        found = shutil.which(tool)
        if found:
            (bin_dir / tool).symlink_to(found)
    out = run_setup(tmp_path, [bin_dir], python="python3.11")
    assert out.returncode != 0
    assert "ERROR: cmake not found" in out.stderr
    assert not (tmp_path / "venv").exists()
