"""bag_player resends chosen steps (issue 20, part 5): `from_step` and `steps` play only those steps of the
bag, with all their messages (a step's messages share its header stamp), to a real subscriber."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from csr_ros.nodes.conversions import stamp_to_ns
from test.ros_helpers import RELIABLE, REPO_ROOT, node_command, processes, ros_peer

BAG = REPO_ROOT / "bags" / "room200000" / "walkthrough"
STEPS = "/agent/step"
IMAGES = "/camera/image_raw/compressed"
DEPTH = "/camera/depth/image_raw/compressedDepth"


@pytest.mark.parametrize(
    ("params", "expected", "logged"),
    [
        (["from_step:=146"], [146, 147, 148, 149, 150], "resending 5 of 151 steps (146-150), skipping 0-145"),
        (["steps:=[3, 7, 8, 140]"], [3, 7, 8, 140], "resending 4 of 151 steps (3, 7-8, 140)"),
    ],
)
def test_player_resends_only_the_chosen_steps(
    params: list[str], expected: list[int], logged: str, ros_env: dict[str, str], tmp_path: Path
) -> None:
    from csr_msgs.msg import AgentStep
    from sensor_msgs.msg import CompressedImage

    got: dict[str, list] = {STEPS: [], IMAGES: [], DEPTH: []}
    with processes(ros_env, tmp_path) as start, ros_peer(ros_env) as peer:
        peer.create_subscription(AgentStep, STEPS, got[STEPS].append, RELIABLE)
        peer.create_subscription(CompressedImage, IMAGES, got[IMAGES].append, RELIABLE)
        peer.create_subscription(CompressedImage, DEPTH, got[DEPTH].append, RELIABLE)
        waits = f"wait_for:=[{STEPS}=1, {IMAGES}=1, {DEPTH}=1]"
        player = start("bag_player", node_command("bag_player", f"bags:=[{BAG}]", "rate:=5.0", waits,
                                                  "settle_s:=1.0", *params))  # fmt: skip
        assert peer.spin_until(lambda: player.proc.poll() is not None, timeout=120), player.log()
        peer.spin_until(lambda: False, timeout=0.5)
    log = player.log()
    assert player.proc.returncode == 0, log
    assert logged in log, log
    assert [m.step_index for m in got[STEPS]] == expected, log
    stamps = [stamp_to_ns(m.header.stamp) for m in got[STEPS]]
    assert [stamp_to_ns(m.header.stamp) for m in got[IMAGES]] == stamps
    assert [stamp_to_ns(m.header.stamp) for m in got[DEPTH]] == stamps
    # 6 topics, one message each per step.
    finished = re.search(rf"finished {BAG}: (\d+) messages \((\d+) messages", log)
    assert finished is not None, log
    assert (int(finished[1]), int(finished[2])) == (6 * len(expected), 6 * (151 - len(expected))), log


def test_the_bag_clock_jumps_over_the_steps_left_out() -> None:
    """The schedule, not the wall clock (a loaded machine plays late): each chosen step is due one period
    after the chosen step before it when the steps between were left out, at its own offset otherwise."""
    from csr_ros.bag.reader import read_episode
    from csr_ros.nodes.bag_player import clock_cut, skipped_slots

    stamps = [s.stamp_ns for s in read_episode(BAG).steps]
    period, first = stamps[1] - stamps[0], stamps[0]
    for chosen_steps in ([146, 147, 148, 149, 150], [3, 7, 8, 140]):
        chosen = {stamps[k]: k for k in chosen_steps}
        slots = skipped_slots(stamps, chosen, first)
        due = [stamps[k] - clock_cut(slots, stamps[k]) - first for k in chosen_steps]
        assert due[0] == 0  # the first chosen step plays at once
        assert all(b - a == period for a, b in zip(due, due[1:], strict=False)), due
    everything = skipped_slots(stamps, dict.fromkeys(stamps), first)
    assert everything == [] and clock_cut(everything, stamps[-1]) == 0  # nothing left out: nothing cut


def test_player_refuses_a_negative_from_step(ros_env: dict[str, str], tmp_path: Path) -> None:
    with processes(ros_env, tmp_path) as start:
        player = start("bag_player", node_command("bag_player", f"bags:=[{BAG}]", "from_step:=-1"))
        assert player.wait(timeout=60) == 2, player.log()
    assert "from_step and steps must be >= 0" in player.log()
