"""csr_launch: start the CSR node graph as separate processes (what `ros2 launch` would do; it is not
available here).

    csr_launch --bags bags/room200000/walkthrough bags/room200000/unshuffle [--rate 1] [--pace N]
               [--params FILE]
               [--nodes detector encoder graph_builder change_detector planner annotator map_markers]
               [--set NODE.PARAM=VALUE ...] [--until NAME] [--drain-timeout S] [--remote-nodes NODE ...]

Every process gets the parameter file (default: the shipped config/csr.yaml) and its log lines are printed
with its name in front. The bag_player starts last and waits until the pipeline subscribes. The run stops
every process cleanly (SIGINT, then SIGKILL after --stop-timeout) on Ctrl-C, when a process dies (exit code:
that process's), or after the bag ended: once the --until process exits, or --drain-timeout later.
With --pace N the frame source (bag_player or sim_robot) also waits for the graph builder: at most N frames
are out without their graph update, so a slow CPU merges every frame instead of dropping some (and the nodes
wait longer for a frame's parts: processes.PACED_PARAMS, e.g. the graph_builder's pair_timeout_s 120 s, not
10; unless --set).
--remote-nodes names nodes another csr_launch runs on another machine (docs/multi_host.md): the bag_player
waits for their subscriptions as well, then settles longer (REMOTE_SETTLE_S) before the first frame, and
--pace may wait for a remote graph_builder.
Exit codes: 0 done, 130 interrupted, else the code of the process that failed.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path

from csr_ros.config import default_config_path
from csr_ros.processes import (
    OPTIONAL,
    PIPELINE,
    PLAYER,
    Launcher,
    ProcessSpec,
    node_command,
    pace_params,
    paced_params,
    player_wait_for,
    run,
)

# The bag_player's settle_s with --remote-nodes (its own default, 2 s, lost a first frame across a link).
REMOTE_SETTLE_S = 8.0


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
    parser.add_argument("--remote-nodes", nargs="*", default=[], metavar="NODE",
                        help="nodes started elsewhere (another machine): the bag_player waits for their "
                        "subscriptions too, and --pace accepts a remote graph_builder")  # fmt: skip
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
        unknown = [n for n in args.nodes + args.remote_nodes if n not in PIPELINE + OPTIONAL]
        if unknown:
            raise ValueError(f"unknown nodes {unknown}; choose from {PIPELINE + OPTIONAL}")
        if any("=" not in e or not e.partition("=")[2].strip() for e in args.extra):
            raise ValueError("--extra expects NAME=COMMAND")
        if args.bags and args.sim_room is not None:
            raise ValueError("give --bags or --sim-room, not both")
        if args.pace < 0:
            raise ValueError(f"--pace must be >= 0, got {args.pace}")
        if args.pace and "graph_builder" not in args.nodes + args.remote_nodes:
            raise ValueError(
                "--pace waits for the graph_builder's updates: start graph_builder too (or name it in "
                "--remote-nodes)"
            )
        if both := set(args.nodes) & set(args.remote_nodes):
            raise ValueError(f"nodes both started here and remote: {sorted(both)}")
        for bag in args.bags:
            if not Path(bag).exists():
                raise FileNotFoundError(f"bag not found: {bag}")
    except (ValueError, FileNotFoundError) as exc:
        print(f"[csr_launch] error: {exc}", file=sys.stderr)
        return 2
    for node in args.nodes:
        given = overrides.get(node, [])
        overrides[node] = paced_params(node, args.pace, given) + given
    specs = [ProcessSpec(n, node_command(n, params, overrides.get(n, ()))) for n in args.nodes]
    for extra in args.extra:
        name, _, command = extra.partition("=")
        specs.append(ProcessSpec(name, shlex.split(command)))
    player = None
    if args.bags:
        # Wait until the started (and remote) nodes' subscriptions to the bag's topics are matched.
        wait = player_wait_for(args.nodes + args.remote_nodes)
        # The player sees the remote subscriptions, but the nodes here and there match each other's topics
        # on their own, later across a link: a longer settle before the first frame (--set overrides it).
        settle = [f"settle_s:={REMOTE_SETTLE_S}"] if args.remote_nodes else []
        player_overrides = [
            f"bags:=[{', '.join(str(b) for b in args.bags)}]", f"rate:={args.rate}",
            f"wait_for:=[{', '.join(wait)}]", *settle, *pace_params(args.pace), *overrides.get(PLAYER, []),
        ]  # fmt: skip
        player = ProcessSpec(PLAYER, node_command(PLAYER, params, player_overrides))
    until = args.until
    if args.sim_room is not None:
        image_subs = sum(n in ("detector", "encoder", "annotator") for n in args.nodes + args.remote_nodes)
        step_subs = sum(
            n in ("graph_builder", "change_detector", "planner") for n in args.nodes + args.remote_nodes
        )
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
