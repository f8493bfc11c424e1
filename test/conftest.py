"""Shared fixtures: an isolated ROS environment for tests that start ROS processes, and one torch thread."""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent
VENV_BIN = Path(sys.executable).parent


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
