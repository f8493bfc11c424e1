"""csr_launch: start the CSR node graph as separate processes (what `ros2 launch` would do; it is not
available here).

    csr_launch --bags bags/room200000/walkthrough bags/room200000/unshuffle [--rate 1] [--pace N]
               [--params FILE] [--nodes detector encoder graph_builder change_detector planner annotator]
               [--set NODE.PARAM=VALUE ...] [--until NAME] [--drain-timeout S]

Every process gets the parameter file (default: the shipped config/csr.yaml) and its log lines are printed
with its name in front. The bag_player starts last and waits until the pipeline subscribes. The run stops
every process cleanly (SIGINT, then SIGKILL after --stop-timeout) on Ctrl-C, when a process dies (exit code:
that process's), or after the bag ended: once the --until process exits, or --drain-timeout later.
With --pace N the frame source (bag_player or sim_robot) also waits for the graph builder: at most N frames
are out without their graph update, so a slow CPU merges every frame instead of dropping some.
Exit codes: 0 done, 130 interrupted, else the code of the process that failed.
"""

from __future__ import annotations

import argparse
import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from csr_ros.config import default_config_path

PIPELINE = ("detector", "encoder", "graph_builder", "change_detector", "planner")
OPTIONAL = ("annotator",)
PLAYER = "bag_player"
PACE_TOPIC = "csr/graph_updates"  # the last per-frame output: a frame is done once its graph update is out


@dataclass
class ProcessSpec:
    """One process to start: a name for its log prefix and its command line."""

    name: str
    command: list[str]
    env: dict[str, str] = field(default_factory=dict)


def node_command(node: str, params_file: Path | None, overrides: Sequence[str] = ()) -> list[str]:
    """The command line of one csr_ros node (its module run by this Python), with its ROS arguments."""
    command = [sys.executable, "-m", f"csr_ros.nodes.{node}", "--ros-args"]
    if params_file is not None:
        command += ["--params-file", str(params_file)]
    for item in overrides:
        command += ["-p", item]
    return command


def pace_params(max_in_flight: int) -> list[str]:
    """The bag_player parameters that pace it by the graph updates (none for 0)."""
    return [f"pace_topic:={PACE_TOPIC}", f"max_in_flight:={max_in_flight}"] if max_in_flight else []


def parse_overrides(items: Sequence[str]) -> dict[str, list[str]]:
    """NODE.PARAM=VALUE items grouped by node, as PARAM:=VALUE strings."""
    grouped: dict[str, list[str]] = {}
    for item in items:
        key, sep, value = item.partition("=")
        node, dot, param = key.partition(".")
        if not sep or not dot or not node or not param:
            raise ValueError(f"--set expects NODE.PARAM=VALUE, got {item!r}")
        grouped.setdefault(node, []).append(f"{param}:={value}")
    return grouped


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


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="csr_launch", description=__doc__.splitlines()[0])
    parser.add_argument(
        "--bags", nargs="*", default=[], help="bags to replay, in order (none: no bag_player)"
    )
    parser.add_argument("--rate", type=float, default=1.0, help="bag playback rate multiplier")
    parser.add_argument("--pace", type=int, default=0, metavar="N",
                        help="the bag_player (or sim_robot) waits for csr/graph_updates: at most N "
                        "frames without their graph update (0: play at --rate whatever the pipeline "
                        "does)")  # fmt: skip
    parser.add_argument("--sim-room", type=int, default=None, metavar="SEED",
                        help="instead of bags: the simulator as the robot (sim_robot) runs this room's "
                        "episode closed loop, and the launch ends when it does")  # fmt: skip
    parser.add_argument(
        "--params", type=Path, default=None, help="ROS parameter file (default: config/csr.yaml)"
    )
    parser.add_argument(
        "--nodes", nargs="*", default=list(PIPELINE), help=f"nodes to start: {PIPELINE + OPTIONAL}"
    )
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="NODE.PARAM=VALUE",
                        help="override one parameter of one node (repeatable)")  # fmt: skip
    parser.add_argument("--until", default=None, help="after the bag ends, stop once this process exits")
    parser.add_argument("--extra", action="append", default=[], metavar="NAME=COMMAND",
                        help="also run a command (a quoted string) under NAME, e.g. a recorder")  # fmt: skip
    parser.add_argument(
        "--drain-timeout", type=float, default=30.0, help="seconds to wait after the bag ends"
    )
    parser.add_argument("--stop-timeout", type=float, default=10.0, help="SIGINT grace before SIGKILL")
    args = parser.parse_args(argv)
    try:
        params = args.params or default_config_path()
        if not params.is_file():
            raise FileNotFoundError(f"parameter file not found: {params}")
        overrides = parse_overrides(args.overrides)
        unknown = [n for n in args.nodes if n not in PIPELINE + OPTIONAL]
        if unknown:
            raise ValueError(f"unknown nodes {unknown}; choose from {PIPELINE + OPTIONAL}")
        if any("=" not in e or not e.partition("=")[2].strip() for e in args.extra):
            raise ValueError("--extra expects NAME=COMMAND")
        if args.bags and args.sim_room is not None:
            raise ValueError("give --bags or --sim-room, not both")
        if args.pace < 0:
            raise ValueError(f"--pace must be >= 0, got {args.pace}")
        if args.pace and "graph_builder" not in args.nodes:
            raise ValueError("--pace waits for the graph_builder's updates: start graph_builder too")
        for bag in args.bags:
            if not Path(bag).exists():
                raise FileNotFoundError(f"bag not found: {bag}")
    except (ValueError, FileNotFoundError) as exc:
        print(f"[csr_launch] error: {exc}", file=sys.stderr)
        return 2
    specs = [ProcessSpec(n, node_command(n, params, overrides.get(n, ()))) for n in args.nodes]
    for extra in args.extra:
        name, _, command = extra.partition("=")
        specs.append(ProcessSpec(name, shlex.split(command)))
    player = None
    if args.bags:
        # Wait until the image and agent-step subscribers of the started nodes are matched.
        image_subs = sum(n in ("detector", "encoder", "annotator") for n in args.nodes)
        step_subs = sum(n in ("graph_builder", "change_detector", "planner") for n in args.nodes)
        wait = [f"/camera/image_raw/compressed={image_subs}", f"/agent/step={step_subs}"]
        player_overrides = [
            f"bags:=[{', '.join(str(b) for b in args.bags)}]", f"rate:={args.rate}",
            f"wait_for:=[{', '.join(wait)}]", *pace_params(args.pace), *overrides.get(PLAYER, []),
        ]  # fmt: skip
        player = ProcessSpec(PLAYER, node_command(PLAYER, params, player_overrides))
    until = args.until
    if args.sim_room is not None:
        image_subs = sum(n in ("detector", "encoder", "annotator") for n in args.nodes)
        step_subs = sum(n in ("graph_builder", "change_detector", "planner") for n in args.nodes)
        robot = [f"room_seed:={args.sim_room}", f"image_subscribers:={image_subs}",
                 f"step_subscribers:={step_subs}", f"max_in_flight:={args.pace}",
                 *overrides.get("sim_robot", [])]  # fmt: skip
        player = ProcessSpec("sim_robot", node_command("sim_robot", params, robot))
        until = until or "sim_robot"
    launcher = Launcher(args.stop_timeout)
    launcher.width = max(
        len(s.name) for s in [*specs, *([player] if player else [])] + [ProcessSpec("launch", [])]
    )
    code = run(launcher, specs, player, until, args.drain_timeout)
    launcher.log("launch", f"exit code {code}")
    return code


if __name__ == "__main__":
    sys.exit(main())
