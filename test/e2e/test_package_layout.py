"""The installed layout: the venv install used here, and a colcon build as on a native ROS 2 install."""

from __future__ import annotations

import os
import subprocess
import sys
import xml.etree.ElementTree as ET
from importlib.metadata import distribution
from pathlib import Path

import pytest

from test.conftest import REPO_ROOT, VENV_BIN

PREFIX = Path(sys.prefix)


def console_scripts() -> list[str]:
    names = [ep.name for ep in distribution("csr_ros").entry_points if ep.group == "console_scripts"]
    assert names, "csr_ros declares no executables"
    return sorted(names)


def test_package_xml_is_ament_python_format_3() -> None:
    root = ET.parse(REPO_ROOT / "package.xml").getroot()
    assert root.tag == "package" and root.get("format") == "3"
    assert root.findtext("name") == "csr_ros"
    assert root.findtext("export/build_type") == "ament_python"
    msgs = ET.parse(REPO_ROOT / "msg_defs" / "package.xml").getroot()
    assert msgs.findtext("name") == "csr_msgs" and msgs.findtext("export/build_type") == "ament_cmake"
    assert msgs.findtext("member_of_group") == "rosidl_interface_packages"


def test_venv_install_layout(monkeypatch: pytest.MonkeyPatch) -> None:
    share = PREFIX / "share" / "csr_ros"
    assert (share / "package.xml").read_bytes() == (REPO_ROOT / "package.xml").read_bytes()
    for cfg in (REPO_ROOT / "config").glob("*.yaml"):
        assert (share / "config" / cfg.name).read_bytes() == cfg.read_bytes()
    assert (PREFIX / "share" / "ament_index" / "resource_index" / "packages" / "csr_ros").is_file()
    for phase in ("walkthrough", "unshuffle"):  # the sample episode, for csr_demo and the benchmarks
        episode = share / "bags" / "room200000" / phase
        assert (episode / "metadata.yaml").read_bytes() == (
            REPO_ROOT / "bags" / "room200000" / phase / "metadata.yaml"
        ).read_bytes()

    from ament_index_python.packages import get_package_share_directory

    # What sourcing a ROS setup file would set; csr_ros itself finds its files through sys.prefix.
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(PREFIX))
    assert Path(get_package_share_directory("csr_ros")) == share
    assert (Path(get_package_share_directory("csr_msgs")) / "msg" / "LocalGraph.msg").is_file()


def test_demo_finds_the_shipped_episode_from_any_directory(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from csr_ros.config import default_episode

    monkeypatch.chdir(tmp_path)
    assert (default_episode() / "walkthrough" / "metadata.yaml").is_file()


@pytest.mark.parametrize("name", console_scripts())
def test_venv_executables_run(name: str) -> None:
    exe = VENV_BIN / name
    assert exe.is_file() and os.access(exe, os.X_OK)
    out = subprocess.run([str(exe), "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "usage" in out.stdout.lower()


def test_colcon_build_gives_the_ros2_run_layout(tmp_path: Path) -> None:
    """`colcon build` of both packages, as a native ROS user would, with the venv as the ROS underlay."""
    env = dict(os.environ)
    env.update(
        PATH=f"{VENV_BIN}{os.pathsep}{env.get('PATH', '')}",
        AMENT_PREFIX_PATH=str(PREFIX),
        CMAKE_PREFIX_PATH=str(PREFIX),
    )
    install = tmp_path / "install"
    cmd = [
        str(VENV_BIN / "colcon"),
        "--log-base",
        str(tmp_path / "log"),
        "build",
        "--base-paths",
        str(REPO_ROOT),
        str(REPO_ROOT / "msg_defs"),
        "--build-base",
        str(tmp_path / "build"),
        "--install-base",
        str(install),
        "--merge-install",
        "--event-handlers",
        "console_direct-",
        "--cmake-args",
        f"-DPython3_EXECUTABLE={VENV_BIN / 'python'}",
        "-DBUILD_TESTING=OFF",
    ]
    out = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-4000:]
    assert "2 packages finished" in out.stdout

    # `ros2 run csr_ros <exe>` runs <prefix>/lib/csr_ros/<exe>.
    for name in console_scripts():
        exe = install / "lib" / "csr_ros" / name
        assert exe.is_file() and os.access(exe, os.X_OK), f"missing {exe}"
    assert (install / "share" / "csr_ros" / "package.xml").is_file()
    assert (install / "share" / "csr_ros" / "config" / "csr.yaml").is_file()
    assert (install / "share" / "ament_index" / "resource_index" / "packages" / "csr_ros").is_file()
    assert (install / "share" / "csr_msgs" / "msg" / "SceneGraph.msg").is_file()
    site = next(install.glob("lib/python3*/site-packages"))
    assert (site / "csr_msgs" / "msg" / "_local_graph.py").is_file()

    # The colcon-installed executable runs and imports csr_ros from the colcon install, not the repo.
    run_env = dict(env, PYTHONPATH=str(site))
    exe = install / "lib" / "csr_ros" / console_scripts()[0]
    check = subprocess.run(
        [str(VENV_BIN / "python"), str(exe), "--help"],
        cwd=tmp_path,
        env=run_env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert check.returncode == 0, check.stderr
    where = subprocess.run(
        [str(VENV_BIN / "python"), "-c", "import csr_ros; print(csr_ros.__file__)"],
        cwd=tmp_path,
        env=run_env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert where.stdout.strip().startswith(str(install)), where.stdout + where.stderr
