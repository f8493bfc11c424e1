"""csr_eval's episodes on a dask.distributed cluster (csr_ros/eval/cluster.py): a local cluster of 2 workers
gives exactly what the serial run gives, a failing episode is recorded once, a worker killed in the middle of
an episode has the episode run again, and a task that kills every worker it lands on is reported, not
retried forever. Nothing here times anything: a loaded machine only makes it slower."""

from __future__ import annotations

import json
import os
import signal
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import pytest
from distributed import Client

from csr_ros.eval import cluster, suite

# Calibration episodes (change detection only, every moved threshold of the sweep): a val room, and room -1,
# which is invalid (make_episode raises), so that episode fails. The closed-loop episodes, the picture and
# the rest of csr_eval run in the csr_eval test.
SEEDS = [101_000, -1]
STEPS = 10  # csr_eval --tiny's phases
WAIT_S = 900  # for anything to happen on a loaded machine


def _without_times(episode: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in episode.items() if k != "seconds"}


def _same(a: list[dict[str, Any]], b: list[dict[str, Any]]) -> bool:
    """Byte for byte, as the suite writes them, but for the wall time of each episode."""
    return json.dumps([_without_times(e) for e in a]) == json.dumps([_without_times(e) for e in b])


def _record(path: Path) -> list[dict[str, Any]]:
    """The JSON-lines record in seed order (it is written as episodes finish, in any order)."""
    return sorted((json.loads(line) for line in path.read_text().splitlines()), key=lambda e: e["room_seed"])


@pytest.fixture(scope="module")
def serial_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[list[dict[str, Any]], Path]:
    out = tmp_path_factory.mktemp("serial")
    lines: list[str] = []
    episodes = suite.run_episodes(SEEDS, False, None, 1, STEPS, None, lines.append, "serial", out / "r.jsonl")
    assert "error" not in episodes[0] and episodes[0]["settings"], lines
    return episodes, out


@pytest.fixture(scope="module")
def client() -> Iterator[Client]:
    """A running 2-worker local cluster, as `dask scheduler` + `dask worker` would give one."""
    with cluster.connect(None, 2) as c:
        yield c


def test_a_local_cluster_of_2_workers_gives_what_the_serial_run_gives(
    serial_run: tuple[list[dict[str, Any]], Path], tmp_path: Path
) -> None:
    serial, serial_out = serial_run
    lines: list[str] = []
    record = tmp_path / "r.jsonl"
    # workers=2 and no client: run_episodes makes its own local cluster and closes it
    episodes = suite.run_episodes(SEEDS, False, None, 2, STEPS, None, lines.append, "cluster", record)
    assert [e["room_seed"] for e in episodes] == SEEDS
    assert _same(episodes, serial)
    assert _same(_record(record), _record(serial_out / "r.jsonl"))
    # The failing episode is recorded as failed, with its traceback, and the other one ran.
    assert "room_seed must be" in episodes[1]["error"]
    assert any("room -1 FAILED" in line for line in lines)


def _executing(dask_worker: Any) -> list[str]:
    return [str(ts.key) for ts in dask_worker.state.executing]


async def _kill_this_process() -> None:  # a coroutine: client.run(wait=False) wants one
    os.kill(os.getpid(), signal.SIGKILL)


def _times_processed(key: str, dask_scheduler: Any) -> int:
    return sum(1 for t in dask_scheduler.story(key) if t[0] == key and t[2] == "processing")


def test_an_episode_whose_worker_is_killed_runs_again(
    client: Client, serial_run: tuple[list[dict[str, Any]], Path], tmp_path: Path
) -> None:
    serial, _ = serial_run
    lines: list[str] = []
    with ThreadPoolExecutor(1) as pool:
        args = ([SEEDS[0]], False, None, 0, STEPS, None, lines.append, "killed")
        running = pool.submit(suite.run_episodes, *args, client=client)
        deadline = time.monotonic() + WAIT_S
        victim = None
        while victim is None and time.monotonic() < deadline and not running.done():
            busy = {w: keys for w, keys in client.run(_executing).items() if keys}
            victim = next(iter(busy.items()), None)
            time.sleep(0.5)
        assert victim is not None, "no episode was ever executing"
        worker, (key, *_) = victim
        time.sleep(2.0)  # into the episode (or the runner it builds first)
        client.run(_kill_this_process, workers=[worker], wait=False)
        episodes = running.result(timeout=WAIT_S)
    assert _same(episodes, serial[:1])
    assert client.run_on_scheduler(_times_processed, key) >= 2, "the killed episode did not run again"
    client.wait_for_workers(2, timeout=WAIT_S)  # the nanny replaced the killed worker


def test_csr_eval_on_a_running_cluster_writes_what_the_serial_run_writes(
    client: Client, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # main() sets these defaults in os.environ: keep them out of the other tests
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "1")
    common = ["--tiny", "--val-episodes", "0", "--skip", "representation,speed"]  # 1 closed-loop episode
    serial, on_cluster = tmp_path / "serial", tmp_path / "cluster"
    assert suite.main([*common, "--workers", "0", "--out", str(serial)]) == 0
    assert suite.main([*common, "--scheduler", client.scheduler.address, "--out", str(on_cluster)]) == 0

    def report(out: Path) -> str:  # as text: NaN (an ARI of under 2 boxes) is not equal to itself
        data = json.loads((out / "report.json").read_text())
        assert data["rearrangement"] and data["tracking"]
        return json.dumps({k: v for k, v in data.items() if k != "seconds"})

    assert report(on_cluster) == report(serial)
    name = "rearrangement_episodes.jsonl"
    assert _same(_record(on_cluster / name), _record(serial / name))
    md = [(out / "report.md").read_text().splitlines() for out in (serial, on_cluster)]
    assert [line for line in md[0] if not line.startswith("Suite time")] == [
        line for line in md[1] if not line.startswith("Suite time")
    ]
    assert (on_cluster / "episode.png").read_bytes() == (serial / "episode.png").read_bytes()
    assert "on the dask cluster at tcp://127.0.0.1:" in (on_cluster / "suite.log").read_text()


def _engine_task(runner: Any, what: str, calls: str) -> str:
    with open(calls, "a") as f:  # noqa: PTH123 - one line per run of the task, on any worker
        f.write(what + "\n")
    if what == "kill":
        os.kill(os.getpid(), signal.SIGKILL)
    if what == "raise":
        raise ValueError("a task's own error")
    return f"{what} {type(runner()).__name__}"


def test_a_task_that_kills_every_worker_is_reported_and_a_raising_task_runs_once(
    client: Client, tmp_path: Path
) -> None:
    calls = tmp_path / "calls"
    # The killing task alone: a worker it kills takes the tasks queued there, finished results too, with it
    # (dask re-runs them, and gives up on one that was there too often).
    results = dict(cluster.on_cluster(client, dict, _engine_task, [("kill", str(calls))]))
    assert type(results[0]).__name__ == "KilledWorker"
    allowed = int(client.run_on_scheduler(lambda dask_scheduler: dask_scheduler.allowed_failures))
    assert calls.read_text().splitlines().count("kill") == allowed + 1  # the first run, each rerun, given up
    client.wait_for_workers(2, timeout=WAIT_S)
    calls.unlink()
    todo = [("raise", str(calls)), ("a", str(calls)), ("b", str(calls))]
    results = dict(cluster.on_cluster(client, dict, _engine_task, todo))
    assert isinstance(results[0], ValueError) and results[1] == "a dict" and results[2] == "b dict"
    assert calls.read_text().splitlines().count("raise") == 1  # no retries for a task's own exception


def test_a_scheduler_address_without_a_protocol_is_a_usage_error(tmp_path: Path) -> None:
    for args in (["--scheduler", "localhost:8786"], ["--workers", "-1"]):
        with pytest.raises(SystemExit) as exc:
            suite.main([*args, "--out", str(tmp_path)])
        assert exc.value.code == 2
