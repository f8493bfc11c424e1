"""The node graph across two hosts (issue 23): two network namespaces joined by a veth pair
(test/netns_helpers.py), the robot's side (bag_player, detector, encoder) in one and the mapping side
(graph_builder, change_detector, planner, a recorder) in the other, each started by its own csr_launch, with
Fast DDS on UDPv4 only so that everything between them crosses the link. The shipped episode replays across
them and must give what the in-process pipeline gives, by the parity test's criteria (test_pipeline_e2e).
Discovery: by multicast on the subnet (the full episode), and with multicast off on the link by
ROS_STATIC_PEERS (a round trip across it, after checking that nothing is found without the peers) and by a
Fast DDS discovery server (the same round trip)."""

from __future__ import annotations

import os
import shlex
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from csr_ros.bag.episode_bag import write_json_atomic
from csr_ros.bag.reader import decode, open_bag, read_episode
from csr_ros.nodes.conversions import boxes_from_msg, stamp_to_ns
from csr_ros.processes import player_wait_for
from csr_ros.tools import launch
from csr_ros.tools.demo import message_dict, read_recording
from test.e2e import test_pipeline_e2e as parity
from test.netns_helpers import (
    DISCOVERY_PORT,
    Host,
    discovery_server_command,
    netns_ros_env,
    netns_unavailable,
    server_env,
    shm_mappings,
    veth_pair,
)
from test.ros_helpers import node_command, processes

EPISODE = parity.EPISODE
ROBOT_NODES = ("detector", "encoder")  # with the bag_player: the camera is on the robot, so the image stays
MAPPING_NODES = ("graph_builder", "change_detector", "planner")
RECORDED = ("/csr/plan:csr_msgs/msg/RearrangementPlan", "/csr/changes:csr_msgs/msg/ChangeReport",
            "/csr/graph_updates:csr_msgs/msg/GraphUpdate", "/csr/local_graph:csr_msgs/msg/LocalGraph",
            "/agent/step:csr_msgs/msg/AgentStep")  # fmt: skip
HANG_S = 900.0  # only a guard against a hung run; a loaded 2-core machine needs about 2-4 min


@pytest.fixture(scope="module")
def netns_ready() -> None:
    reason = netns_unavailable()
    if reason is not None:
        pytest.skip(f"the two-host tests make network namespaces: {reason}")


def base_env(log_dir: Path) -> dict[str, str]:
    return {**os.environ, "ROS_LOG_DIR": str(log_dir / "ros_log"), "PYTHONUNBUFFERED": "1",
            "RCUTILS_LOGGING_BUFFERED_STREAM": "0", "OPENBLAS_NUM_THREADS": "1"}  # fmt: skip


@dataclass
class TwoHostRun:
    """What the multicast run left: its result folder (csr_demo's layout) and what the link saw."""

    out: Path
    robot: Host
    mapping: Host
    before: dict[str, dict[str, int]]
    after: dict[str, dict[str, int]]
    interfaces: dict[str, set[str]]
    peer_route: dict[str, str]
    modules: dict[str, set[str]] = field(default_factory=dict)  # namespace -> csr_ros modules seen running
    shm: set[str] = field(default_factory=set)  # Fast DDS shared-memory segments mapped by any of them

    def delta(self, host: Host) -> dict[str, int]:
        return {k: self.after[host.netns][k] - self.before[host.netns][k] for k in self.after[host.netns]}


def watch(run: TwoHostRun, hosts: tuple[Host, ...]) -> None:
    """Note which csr_ros modules run in which namespace and whether any maps Fast DDS shared memory."""
    for host in hosts:
        for pid in host.pids():
            try:
                argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            run.modules.setdefault(host.netns, set()).update(
                a.decode() for a in argv if a.startswith(b"csr_ros.")
            )
            run.shm.update(shm_mappings(pid))


@pytest.fixture(scope="module")
def multicast_run(
    netns_ready: None, tmp_path_factory: pytest.TempPathFactory, worker_domain_id: int
) -> TwoHostRun:
    root = tmp_path_factory.mktemp("two_hosts")
    out, logs = root / "run", root / "logs"
    out.mkdir()
    logs.mkdir()
    env = netns_ros_env(base_env(logs), worker_domain_id, "SUBNET")
    recorder = [*echo_command(*RECORDED), "--record", str(out / "recording"), "--count", "1",
                "--until-topic", "/csr/plan"]  # fmt: skip
    mapping_launch = [
        sys.executable, "-m", "csr_ros.tools.launch", "--pace", "2", "--nodes", *MAPPING_NODES,
        "--set", f"graph_builder.autosave_dir={out / 'graphs'}",
        "--until", "recorder", "--extra", f"recorder={shlex.join(recorder)}",
    ]  # fmt: skip
    # The player also waits for the recorder's /agent/step subscription, so that it misses no graph update.
    wait = player_wait_for(ROBOT_NODES + MAPPING_NODES, extra={"/agent/step": 1})
    robot_launch = [
        sys.executable, "-m", "csr_ros.tools.launch", "--bags", str(EPISODE / "walkthrough"),
        str(EPISODE / "unshuffle"), "--rate", "1.0", "--pace", "2", "--nodes", *ROBOT_NODES,
        "--remote-nodes", *MAPPING_NODES, "--set", "encoder.threads=1", "--set", "detector.backend=gt",
        "--set", f"bag_player.wait_for=[{', '.join(wait)}]", "--drain-timeout", str(HANG_S),
    ]  # fmt: skip
    with veth_pair(multicast=True) as (robot, mapping), processes(env, logs) as start:
        run = TwoHostRun(
            out, robot, mapping, before={h.netns: h.counters() for h in (robot, mapping)}, after={},
            interfaces={h.netns: h.interfaces() for h in (robot, mapping)},
            peer_route={h.netns: h.route_dev(p.address) for h, p in ((robot, mapping), (mapping, robot))},
        )  # fmt: skip
        mapping_side = start("mapping", mapping.command(mapping_launch))
        robot_side = start("robot", robot.command(robot_launch))
        deadline = time.monotonic() + HANG_S
        while mapping_side.proc.poll() is None and time.monotonic() < deadline:
            watch(run, (robot, mapping))
            time.sleep(2.0)
        code = mapping_side.wait(timeout=10.0)
        run.after = {h.netns: h.counters() for h in (robot, mapping)}
        assert code == 0, (
            f"the mapping side exited {code}:\n{mapping_side.log()[-8000:]}\n{robot_side.log()[-4000:]}"
        )
        # The robot side's bag ended long ago; it drains until stopped (exit 130 on SIGINT, 0 if it ended).
        assert robot_side.stop() in (0, 130), robot_side.log()[-8000:]
        # With --remote-nodes the player settles longer before the first frame (the nodes on the two sides
        # match each other's topics after it sees the remote subscriptions; step 0 was lost with 2 s).
        assert f"then {launch.REMOTE_SETTLE_S:g} s to settle" in robot_side.log(), robot_side.log()[-4000:]
    recording = read_recording(out / "recording")
    write_json_atomic(out / "changes.json", message_dict(recording["/csr/changes"][-1]))
    write_json_atomic(out / "plan.json", message_dict(recording["/csr/plan"][-1]))
    return run


def test_each_side_ran_in_its_namespace_over_udp_only(multicast_run: TwoHostRun) -> None:
    run = multicast_run
    robot, mapping = run.robot, run.mapping
    on_robot, on_mapping = run.modules[robot.netns], run.modules[mapping.netns]
    assert {f"csr_ros.nodes.{n}" for n in ("bag_player", *ROBOT_NODES)} <= on_robot
    assert {f"csr_ros.nodes.{n}" for n in MAPPING_NODES} | {"csr_ros.tools.echo"} <= on_mapping
    assert not {f"csr_ros.nodes.{n}" for n in MAPPING_NODES} & on_robot
    assert not {f"csr_ros.nodes.{n}" for n in ROBOT_NODES} & on_mapping
    # Each namespace has its own loopback and the veth end, nothing else; the peer is reached over the veth.
    assert run.interfaces == {robot.netns: {"lo", robot.ifname}, mapping.netns: {"lo", mapping.ifname}}
    assert run.peer_route == {robot.netns: robot.ifname, mapping.netns: mapping.ifname}
    assert run.shm == set(), "a node used Fast DDS shared memory, which bypasses the link"


def test_the_pipeline_traffic_crossed_the_link(multicast_run: TwoHostRun) -> None:
    run = multicast_run
    sizes: dict[str, int] = {}
    with open_bag(run.out / "recording") as bag:
        for message in bag.messages(["/csr/local_graph", "/csr/graph_updates"]):
            sizes[message.topic] = sizes.get(message.topic, 0) + len(message.rawdata)
    robot, mapping = run.delta(run.robot), run.delta(run.mapping)
    # Kept with the run for docs/multi_host.md (pytest -s prints it too).
    write_json_atomic(run.out / "link.json", {"robot": robot, "mapping": mapping, "recorded_bytes": sizes})
    print(f"veth robot {robot}, mapping {mapping}; recorded {sizes}")
    # Every local graph went robot -> mapping (to the graph builder and the recorder: at least once), and
    # every graph update mapping -> robot (the bag_player paces on them).
    assert sizes["/csr/local_graph"] > 1_000_000
    assert mapping["rx_bytes"] >= sizes["/csr/local_graph"], (mapping, sizes)
    assert robot["rx_bytes"] >= sizes["/csr/graph_updates"], (robot, sizes)


def test_every_frame_is_merged_across_the_link(multicast_run: TwoHostRun) -> None:
    parity.test_revisions_are_monotonic_and_every_frame_is_merged((multicast_run.out, ""))


def test_two_hosts_give_the_in_process_assignments_matches_and_plan(
    multicast_run: TwoHostRun, in_process_reference: dict[str, Any]
) -> None:
    parity.assert_matches_in_process(multicast_run.out, in_process_reference)


def test_the_two_host_plan_is_valid_on_the_fused_state_graph(multicast_run: TwoHostRun) -> None:
    parity.test_plan_is_non_empty_and_valid_on_the_fused_state_graph((multicast_run.out, ""))


def test_csr_launch_refuses_a_node_both_here_and_remote(capsys: pytest.CaptureFixture[str]) -> None:
    assert launch.main(["--nodes", "detector", "encoder", "--remote-nodes", "encoder", "planner"]) == 2
    assert "both started here and remote: ['encoder']" in capsys.readouterr().err
    assert launch.main(["--nodes", "detector", "--remote-nodes", "mapper"]) == 2
    assert "unknown nodes ['mapper']" in capsys.readouterr().err
    # Paced by a graph_builder that runs elsewhere: refused without --remote-nodes naming it.
    assert launch.main(["--bags", str(EPISODE / "walkthrough"), "--pace", "2", "--nodes", "detector"]) == 2
    assert "--remote-nodes" in capsys.readouterr().err


STEPS = [0, 1, 2, 3, 4]
REPLAYS, REPLAY_WAIT_S = 4, 60.0  # round_trip: plays of the frames, and how long each waits for one back
PLAYER_PARAMS = (f"bags:=[{EPISODE / 'walkthrough'}]", f"steps:={STEPS}", "settle_s:=1.0",
                 "topics:=[/camera/image_raw/compressed, /csr/gt/detections]")  # fmt: skip


def round_trip(
    robot: Host, mapping: Host, robot_env: dict[str, str], mapping_env: dict[str, str], log_dir: Path
) -> None:
    """The bag's first frames go robot -> mapping (image and ground-truth boxes to a detector there) and its
    detections come back to a recorder on the robot: discovery and data both ways across the link."""
    before = {h.netns: h.counters() for h in (robot, mapping)}
    with processes(mapping_env, log_dir) as start_mapping, processes(robot_env, log_dir) as start_robot:
        start_mapping(
            "detector", mapping.command(node_command("detector", "backend:=gt", "use_depth:=false"))
        )
        recorder = [*echo_command("/csr/detections:csr_msgs/msg/DetectionArray"), "--record",
                    str(log_dir / "rec"), "--count", "1"]  # fmt: skip
        echo = start_robot("echo", robot.command(recorder))
        wait = "wait_for:=[/camera/image_raw/compressed=1, /csr/gt/detections=1]"
        # The player waits for its own subscribers only: the detector's publisher can still be matching the
        # recorder when the frames' detections go out (volatile: lost; a loaded CI run lost all five), so the
        # frames are replayed until one comes back.
        for attempt in range(REPLAYS):
            player = start_robot(
                f"player{attempt}", robot.command(node_command("bag_player", *PLAYER_PARAMS, wait))
            )
            assert player.wait(timeout=HANG_S) == 0, player.log()
            try:
                echo.wait(timeout=REPLAY_WAIT_S if attempt < REPLAYS - 1 else HANG_S)
                break
            except AssertionError:
                continue
        assert echo.wait(timeout=1.0) == 0, echo.log()
    after = {h.netns: h.counters() for h in (robot, mapping)}
    with open_bag(log_dir / "rec") as bag:
        received = {
            stamp_to_ns(msg.header.stamp): msg for msg in map(decode, bag.messages(["/csr/detections"]))
        }
    played = {s.stamp_ns: s for s in read_episode(EPISODE / "walkthrough").steps if s.step_index in STEPS}
    assert received and set(received) <= set(played)
    for stamp, msg in received.items():  # each detection array came back with boxes of its frame's truth
        boxes, truth = boxes_from_msg(msg), played[stamp].boxes
        assert len(boxes) > 0 and all(np.isclose(truth, box, atol=1e-3).all(axis=1).any() for box in boxes)
    # The images of the frames that came back crossed the link to the detector.
    with open_bag(EPISODE / "walkthrough") as bag:
        image_bytes = sum(len(m.rawdata) for m in bag.messages(["/camera/image_raw/compressed"])
                          if stamp_to_ns(decode(m).header.stamp) in received)  # fmt: skip
    assert after[mapping.netns]["rx_bytes"] - before[mapping.netns]["rx_bytes"] >= image_bytes


def test_static_peers_discover_with_multicast_off(
    netns_ready: None, tmp_path: Path, worker_domain_id: int
) -> None:
    """Multicast off on the link: nothing is found without ROS_STATIC_PEERS (so neither shared memory nor
    anything but the link joins the namespaces); with each other's address as a static peer, a round trip."""
    with veth_pair(multicast=False) as (robot, mapping):
        alone = netns_ros_env(base_env(tmp_path), worker_domain_id, "SUBNET")
        with processes(alone, tmp_path) as start:
            start(
                "echo_alone", mapping.command(echo_command("/csr/gt/detections:csr_msgs/msg/DetectionArray"))
            )
            player = start("player_alone", robot.command(node_command(
                "bag_player", *PLAYER_PARAMS, "wait_for:=[/csr/gt/detections=1]", "wait_timeout_s:=10.0"
            )))  # fmt: skip
            assert player.wait(timeout=120.0) == 2, player.log()
            assert "subscribers still missing" in player.log()
        robot_env = netns_ros_env(base_env(tmp_path), worker_domain_id, "SUBNET", mapping.address)
        mapping_env = netns_ros_env(base_env(tmp_path), worker_domain_id, "SUBNET", robot.address)
        round_trip(robot, mapping, robot_env, mapping_env, tmp_path)


def test_a_discovery_server_with_multicast_off(
    netns_ready: None, tmp_path: Path, worker_domain_id: int
) -> None:
    """The same round trip with Fast DDS's discovery server (the wheels' fast-discovery-server) on the
    mapping side and every node its client (ROS_DISCOVERY_SERVER), multicast off on the link."""
    server = discovery_server_command()
    if server is None:
        pytest.skip("no runnable fast-discovery-server in this environment")
    with veth_pair(multicast=False) as (robot, mapping):
        env = netns_ros_env(base_env(tmp_path), worker_domain_id, "SUBNET")
        env["ROS_DISCOVERY_SERVER"] = f"{mapping.address}:{DISCOVERY_PORT}"
        with processes(server_env(env), tmp_path) as start:
            start("discovery_server", mapping.command([*server, "-i", "0", "-l", mapping.address,
                                                       "-p", str(DISCOVERY_PORT)]))  # fmt: skip
            round_trip(robot, mapping, env, env, tmp_path)


def echo_command(*args: str) -> list[str]:
    return [sys.executable, "-m", "csr_ros.tools.echo", *args, "--quiet", "--timeout", str(HANG_S)]
