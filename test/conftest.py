"""Shared fixtures (an isolated ROS environment for tests that start ROS processes, one torch thread) and the
order of the test files."""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent
VENV_BIN = Path(sys.executable).parent

# The longest test files, longest first (seconds on 2 AMD EPYC cores, one process). `make test` hands whole
# files to its workers in collection order (pytest-xdist --dist loadfile --no-loadscope-reorder), so these
# start first and the short files fill in around them: a long file that started last would run alone at the
# end while the other workers idle (on 2 cores the CPU is busy either way; this is for larger machines).
LONGEST_FILES_FIRST = (
    "test_two_hosts.py",  # ~370 s: the shipped episode across two network namespaces, its reference
    "test_eval_suite.py",  # ~200 s: the tiny evaluation suite, the episode runner
    "test_pipeline_e2e.py",  # ~185 s: the demo through the node graph, the in-process reference
    "test_package_layout.py",  # ~160 s: colcon build, every executable's --help
    "test_nodes_bad_input.py",  # ~120 s: every node's bad-input cases, the kill test
    "test_sim_robot_closed_loop.py",  # ~60 s
    "test_sim_trajectories.py",
    "test_detector.py",
    "test_bag_player_pacing.py",
    "test_node_annotator.py",
)


# Tests that start ROS processes: test/ros/ and test/e2e/ (`-m "not ros"` runs the rest without a ROS graph).
ROS_DIRS = ("ros", "e2e")


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    rank = {name: i for i, name in enumerate(LONGEST_FILES_FIRST)}
    for item in items:
        relative = item.path.relative_to(REPO_ROOT / "test").parts
        if relative[0] in ROS_DIRS:
            item.add_marker(pytest.mark.ros)
        if item.path.name in rank:
            item.add_marker(pytest.mark.slow)
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: a file keeps its own order


@pytest.fixture
def ros_env(tmp_path: Path, worker_domain_id: int) -> dict[str, str]:
    """Environment for ROS child processes: its own domain id, loopback-only discovery, unbuffered logs."""
    env = dict(os.environ)
    env.update(
        ROS_DOMAIN_ID=str(worker_domain_id),
        ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
        ROS_LOG_DIR=str(tmp_path / "ros_log"),
        RCUTILS_LOGGING_BUFFERED_STREAM="0",
        PYTHONUNBUFFERED="1",
    )
    return env


@pytest.fixture(scope="session")
def worker_domain_id() -> Iterator[int]:
    """A ROS_DOMAIN_ID no other process on this machine holds (domain_coordinator hands out free ids)."""
    from domain_coordinator import domain_id

    with domain_id() as value:
        yield int(value)


@pytest.fixture(scope="module")
def one_torch_thread() -> Iterator[None]:
    """torch on one thread for a module (`pytestmark = pytest.mark.usefixtures("one_torch_thread")`): tiny
    convolutions on 2 threads stall badly when another process holds a core; 1 thread is steady."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
