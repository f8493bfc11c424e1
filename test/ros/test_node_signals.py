"""How a node process ends and shows where it is: SIGINT and SIGTERM stop it with exit 0, and SIGUSR1 prints
its threads' stacks (run_node's faulthandler) while it goes on (real processes on the test's domain)."""

from __future__ import annotations

import signal
from pathlib import Path

import pytest

from test.ros_helpers import node_command, processes


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_node_stops_cleanly_and_dumps_stacks_on_sigusr1(
    sig: int, ros_env: dict[str, str], tmp_path: Path
) -> None:
    with processes(ros_env, tmp_path) as start:
        proc = start("change_detector", node_command("change_detector"))
        proc.wait_for_log(r"->", timeout=120)
        proc.proc.send_signal(signal.SIGUSR1)
        # faulthandler writes the dump frame by frame (CI once read it before run_node's frame was there).
        proc.wait_for_log(r"most recent call first[\s\S]*run_node", timeout=30)
        log = proc.log()
        assert proc.proc.poll() is None, f"SIGUSR1 ended the node ({proc.proc.returncode}):\n{log}"
        assert proc.stop(sig, timeout=60) == 0, proc.log()
        assert "Traceback" not in proc.log(), proc.log()
