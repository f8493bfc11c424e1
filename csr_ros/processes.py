"""The node graph as processes, without ROS's launch: which nodes, their command lines, and a launcher that
starts them, prefixes their log lines with their names, supervises them and stops them cleanly (SIGINT,
then SIGKILL). csr_launch, csr_demo and bench_pipeline start the node graph through it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

PIPELINE = ("detector", "encoder", "graph_builder", "change_detector", "planner")
OPTIONAL = ("annotator", "map_markers")
PLAYER = "bag_player"
PACE_TOPIC = "csr/graph_updates"  # the last per-frame output: a frame is done once its graph update is out
# Paced, the player waits for the pipeline, so the nodes may wait longer for a frame's parts than live (a
# loaded 2-core machine took more than 10 s for one encoder frame, and more than 0.5 s to hand the detector a
# frame's depth): node -> {parameter: paced value}.
PACED_PARAMS = {"graph_builder": {"pair_timeout_s": 120.0}, "detector": {"depth_wait_s": 5.0}}


@dataclass
class ProcessSpec:
    """One process to start: a name for its log prefix and its command line."""

    name: str
    command: list[str]
    env: dict[str, str] = field(default_factory=dict)


def module_command(module: str) -> list[str]:
    """Run `module` with this Python. -P: not from the current directory, which `python -m` would search
    first (a csr_ros/ or rclpy.py there would run in place of the installed code; `ros2 run` never looks
    there either)."""
    return [sys.executable, "-P", "-m", module]


def node_command(node: str, params_file: Path | None, overrides: Sequence[str] = ()) -> list[str]:
    """The command line of one csr_ros node (its module run by this Python), with its ROS arguments."""
    command = [*module_command(f"csr_ros.nodes.{node}"), "--ros-args"]
    if params_file is not None:
        command += ["--params-file", str(params_file)]
    for item in overrides:
        command += ["-p", item]
    return command


def pace_params(max_in_flight: int) -> list[str]:
    """The bag_player parameters that pace it by the graph updates (none for 0)."""
    return [f"pace_topic:={PACE_TOPIC}", f"max_in_flight:={max_in_flight}"] if max_in_flight else []


# Who subscribes to what a bag plays, per node: the player waits until these are matched, since a
# subscription matched late loses the first messages (the detector's CameraInfo, depth and pose included: a
# frame without them goes out in 2D).
BAG_SUBSCRIPTIONS = {
    "detector": ("/camera/image_raw/compressed", "/camera/camera_info",
                 "/camera/depth/image_raw/compressedDepth", "/camera/pose"),
    "encoder": ("/camera/image_raw/compressed",),
    "annotator": ("/camera/image_raw/compressed",),
    "graph_builder": ("/agent/step",),
    "change_detector": ("/agent/step",),
    "planner": ("/agent/step",),
}  # fmt: skip


def player_wait_for(nodes: Sequence[str], extra: dict[str, int] | None = None) -> list[str]:
    """The bag_player's wait_for items (TOPIC=COUNT) for these nodes' subscriptions, plus `extra` ones (a
    recorder's); topics a bag does not hold are not waited for."""
    counts: dict[str, int] = {}
    for node in nodes:
        for topic in BAG_SUBSCRIPTIONS.get(node, ()):
            counts[topic] = counts.get(topic, 0) + 1
    for topic, n in (extra or {}).items():
        counts[topic] = counts.get(topic, 0) + n
    return [f"{topic}={n}" for topic, n in counts.items()]


def paced_params(node: str, max_in_flight: int, overrides: Sequence[str] = ()) -> list[str]:
    """The node's PACED_PARAMS as PARAM:=VALUE for a paced run (none for 0), but those the overrides set."""
    if not max_in_flight:
        return []
    given = {o.partition(":=")[0] for o in overrides}
    return [f"{k}:={v}" for k, v in PACED_PARAMS.get(node, {}).items() if k not in given]


class Launcher:
    """Runs processes, prefixes their output, and stops them all together."""

    def __init__(self, stop_timeout_s: float = 10.0, out=sys.stdout) -> None:  # noqa: ANN001
        self.stop_timeout_s = stop_timeout_s
        self.out = out
        self.procs: dict[str, subprocess.Popen] = {}
        self.readers: list[threading.Thread] = []
        self.lock = threading.Lock()
        self.width = 12
        self.final_usage: dict[str, dict[str, float]] = {}

    def log(self, name: str, line: str) -> None:
        with self.lock:
            self.out.write(f"[{name:<{self.width}}] {line}\n")
            self.out.flush()

    def start(self, spec: ProcessSpec) -> subprocess.Popen:
        env = dict(os.environ)
        env.setdefault("PYTHONUNBUFFERED", "1")
        env.setdefault("RCUTILS_LOGGING_BUFFERED_STREAM", "0")
        env.update(spec.env)
        proc = subprocess.Popen(
            spec.command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, text=True, bufsize=1,
            start_new_session=True,  # Ctrl-C reaches the launcher only; it forwards the stop itself
        )  # fmt: skip
        self.procs[spec.name] = proc
        reader = threading.Thread(target=self._pump, args=(spec.name, proc), daemon=True)
        reader.start()
        self.readers.append(reader)
        self.log("launch", f"started {spec.name} (pid {proc.pid})")
        return proc

    def _pump(self, name: str, proc: subprocess.Popen) -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            self.log(name, line.rstrip("\n"))

    def finished(self) -> dict[str, int]:
        return {name: p.returncode for name, p in self.procs.items() if p.poll() is not None}

    def usage(self) -> dict[str, dict[str, float]]:
        """CPU seconds and peak resident memory (MB) of every process still running (Linux /proc)."""
        out = {}
        tick = os.sysconf("SC_CLK_TCK")
        for name, proc in self.procs.items():
            try:
                stat = Path(f"/proc/{proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
                status = Path(f"/proc/{proc.pid}/status").read_text()
            except OSError:
                continue
            peak = next((int(ln.split()[1]) for ln in status.splitlines() if ln.startswith("VmHWM:")), 0)
            out[name] = {"cpu_s": (int(stat[11]) + int(stat[12])) / tick, "peak_rss_mb": peak / 1024}
        return out

    def stop_all(self) -> None:
        self.final_usage = self.usage()
        for name, u in self.final_usage.items():
            self.log("launch", f"{name}: cpu {u['cpu_s']:.1f} s, peak memory {u['peak_rss_mb']:.0f} MB")
        running = [(n, p) for n, p in self.procs.items() if p.poll() is None]
        for name, proc in running:
            self.log("launch", f"stopping {name}")
            try:
                proc.send_signal(signal.SIGINT)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + self.stop_timeout_s
        for name, proc in running:
            try:
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                self.log("launch", f"{name} did not stop in {self.stop_timeout_s:g} s: killing it")
                proc.kill()
                proc.wait()
        for reader in self.readers:
            reader.join(timeout=2.0)


def run(
    launcher: Launcher,
    specs: Sequence[ProcessSpec],
    player: ProcessSpec | None,
    until: str | None,
    drain_timeout_s: float,
    startup_s: float = 0.0,
) -> int:
    """Start specs, then the player; supervise until done. Returns the exit code."""
    interrupted = threading.Event()

    def on_signal(signum: int, frame: object) -> None:
        interrupted.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    code = 0
    try:
        for spec in specs:
            launcher.start(spec)
        if startup_s:
            time.sleep(startup_s)
        if player is not None:
            launcher.start(player)
        bag_done_at: float | None = None
        while True:
            if interrupted.is_set():
                launcher.log("launch", "interrupted: stopping everything")
                code = 130
                break
            done = launcher.finished()
            failed = {n: c for n, c in done.items() if c != 0}
            if failed:
                name, code = next(iter(failed.items()))
                launcher.log("launch", f"{name} exited with code {code}: stopping everything")
                break
            if until is not None and until in done:
                launcher.log("launch", f"{until} finished: stopping everything")
                break
            if player is not None and player.name in done and bag_done_at is None:
                bag_done_at = time.monotonic()
                launcher.log("launch", "the bag ended" + (f"; waiting for {until}" if until else ""))
            if bag_done_at is not None and time.monotonic() - bag_done_at > drain_timeout_s:
                if until is not None:
                    launcher.log(
                        "launch", f"{until} did not finish {drain_timeout_s:g} s after the bag ended"
                    )
                    code = 3
                break
            if player is None and until is None and len(done) == len(launcher.procs):
                break
            time.sleep(0.1)
    finally:
        launcher.stop_all()
        for s, handler in previous.items():
            signal.signal(s, handler)
    return code
