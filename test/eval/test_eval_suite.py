"""The evaluation suite: the closed-loop rearrangement harness on a real simulated episode, the table and
threshold helpers, and `csr_eval --tiny` producing every table (the harness, not the numbers)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import pytest
import torch

from csr_ros.eval import suite
from csr_ros.eval.metrics import MISS_CAUSES
from csr_ros.eval.rearrangement import (
    MOVED_DISTANCE_GRID,
    NO_OP,
    SETTINGS,
    EpisodeRunner,
    setting_by_name,
    summarize,
)
from csr_ros.pipeline import load_pipeline_configs

SEED = 201_000  # a test-split room the suite's reduced size also runs


@pytest.fixture(scope="module")
def runner() -> EpisodeRunner:
    torch.set_num_threads(1)
    detection, mapping, change = load_pipeline_configs()
    r = EpisodeRunner(mapping, change, detection, steps=50)  # GT-T sees every moved object in both phases
    yield r
    r.close()


def test_ground_truth_matching_with_every_object_flagged_fixes_the_room(runner: EpisodeRunner) -> None:
    # Threshold 1.0 flags every matched object as moved: the plan then picks up and puts back everything the
    # agent saw, so a truly moved object it reaches ends at its goal (Place snaps near the goal). Putting back
    # everything may also misplace a little (a receptacle's box picks up what stands on it), so this only
    # asks for a real fix.
    name = "CSR (GT-MBT)"
    out = runner.run(SEED, [setting_by_name(name)], moved_thresholds={name: 1.0}, figure_setting=name)
    r = out["settings"][name]
    assert r["ari"] == {"walkthrough": 1.0, "unshuffle": 1.0}  # ground-truth matching tracks perfectly
    assert r["changes"]["flagged"] > 0 and r["changes"]["matched"] > 0
    ex, m = r["execution"], r["metrics"]
    assert ex["picked"] >= 1 and ex["placed"] == ex["picked"], ex
    assert m["start_misplaced"] == len(out["moved"]) > 0
    assert m["fixed"] >= 1 and m["energy"] < 1.0, (m, ex)
    # Every object's end pose is kept (position, unit quaternion), so the episode can be scored again.
    assert len(r["end_poses"]) >= m["start_misplaced"] > 0  # every pickupable object, moved or not
    for pose in r["end_poses"].values():
        assert len(pose) == 7 and abs(sum(v * v for v in pose[3:]) - 1.0) < 1e-4
    assert out[NO_OP]["end_misplaced"] == out[NO_OP]["start_misplaced"] and not out[NO_OP]["success"]
    figure = runner.figure
    assert figure.ndim == 3 and figure.shape[2] == 3 and figure.shape[0] > 200 and figure.std() > 10


def test_a_threshold_that_flags_nothing_leaves_the_room_as_it_was(runner: EpisodeRunner) -> None:
    name = "CSR (GT-MBT)"
    out = runner.run(SEED, [setting_by_name(name)], moved_thresholds={name: -1.0})
    r = out["settings"][name]
    assert r["changes"]["flagged"] == 0 and r["execution"]["actions"] == 0
    assert r["metrics"] == out[NO_OP]
    # Nothing flagged, so every moved object is missed, each for one cause; the in-view ones whose two nodes
    # ground-truth matching paired were missed in place.
    missed = r["changes"]["missed"]
    assert sum(missed.values()) == len(out["moved"]) > 0
    assert missed["in_place"] >= 1 and missed["wrong_partner"] == missed["unpaired"] == 0, missed


def _episode(moved: int, found: int, success: bool) -> dict:
    metrics = {
        "success": success,
        "fixed_strict": 1.0 if success else 0.0,
        "misplaced": 0.0 if success else 1.0,
        "energy": 0.0 if success else 1.0,
        "start_misplaced": moved,
        "end_misplaced": 0 if success else moved,
        "newly_misplaced": 0,
    }
    noop = dict(metrics, success=False, fixed_strict=0.0, misplaced=1.0, energy=1.0, end_misplaced=moved)
    setting = {
        "metrics": metrics,
        "execution": {"actions": 10},
        "ari": {"walkthrough": 0.5, "unshuffle": 0.7},
        "changes": {
            "correct": found,
            "flagged": found + 1,
            "missed": dict.fromkeys(MISS_CAUSES, 0) | {"undetected": moved - found},
        },  # fmt: skip
        "sweep": {
            **{f"{t:g}": {"f1": 1.0 if t == 0.95 else 0.2} for t in suite.MOVED_GRID},
            # the 3D rows sweep moved distances in metres
            **{f"{t:g}": {"f1": 1.0 if t == 0.2 else 0.1} for t in MOVED_DISTANCE_GRID},
        },
    }
    return {"moved": list(range(moved)), NO_OP: noop, "settings": {s.name: setting for s in SETTINGS}}


def test_summary_means_and_threshold_choice() -> None:
    episodes = [_episode(2, 1, True), _episode(4, 0, False)]
    rows = summarize(episodes, SETTINGS)
    assert [r["row"] for r in rows] == [NO_OP] + [s.name for s in SETTINGS]
    assert rows[0]["success"] == 0.0 and rows[0]["misplaced"] == 100.0
    full = rows[1]
    assert full["success"] == 50.0 and full["fixed_strict"] == 50.0 and full["energy"] == 50.0
    assert (full["moved_found"], full["moved_total"], full["flagged"]) == (1, 6, 3)
    assert full["ari"] == pytest.approx(0.6) and full["actions"] == 10.0
    chosen, table = suite.choose_thresholds(episodes, 0.8, 0.15)
    assert {chosen[s.name] for s in SETTINGS if not s.geometric} == {0.95}
    assert {chosen[s.name] for s in SETTINGS if s.geometric} == {0.2}
    assert len(table) == len(SETTINGS)
    text = suite.rearrangement_table(rows)
    for s in SETTINGS:
        assert s.name in text
    assert full["missed"]["undetected"] == 5 and sum(full["missed"].values()) == 5
    misses = suite.miss_table(rows)
    assert all(s.name in misses for s in SETTINGS) and NO_OP not in misses
    assert suite.miss_table([rows[0]]) == ""  # the do-nothing row has no moved objects to miss
    # on val, the sweep's counts at each row's chosen value (none in these episodes: no val table)
    assert suite.val_miss_rows(episodes, chosen) == []
    for e, (correct, flagged) in zip(episodes, [(1, 2), (0, 1)], strict=True):
        for s in SETTINGS:
            missed = dict.fromkeys(MISS_CAUSES, 0) | {"unseen": 1 - correct}
            e["settings"][s.name]["sweep"][f"{chosen[s.name]:g}"].update(
                correct=correct, flagged=flagged, missed=missed
            )
    val_rows = suite.val_miss_rows(episodes, chosen)
    assert [r["row"] for r in val_rows] == [s.name for s in SETTINGS]
    assert {(r["moved_found"], r["moved_total"], r["flagged"], r["missed"]["unseen"]) for r in val_rows} == {
        (1, 2, 3, 1)
    }
    assert all(s.name in suite.miss_table(val_rows) for s in SETTINGS)


def test_tiny_suite_produces_every_table(tmp_path: Path, ros_env: dict[str, str]) -> None:
    out = tmp_path / "results"
    command = [sys.executable, "-m", "csr_ros.eval.suite", "--tiny", "--workers", "1", "--out", str(out)]
    result = subprocess.run(command, env=ros_env, capture_output=True, text=True, timeout=900, cwd=tmp_path)
    assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-4000:]
    report = (out / "report.md").read_text()
    for heading in (
        "## Calibration",
        "## Rearrangement",
        "## Why the moved objects were missed (test",
        "## Why the moved objects were missed (val",
        "## Tracking",
        "## Representation",
        "## Speed and scale",
        "Encoder (n^2",
        "Graph update (M_CSR)",
        "Pipeline (ROS / in-process",
    ):
        assert heading in report, heading
    for row in [
        NO_OP,
        *(s.name for s in SETTINGS),
        "No-Update",
        "Opt (best threshold",
        "random init",
        "CSR object",
        "object matching %",
        "in-process",
        "through ROS",
    ]:
        assert row in report, row
    data = json.loads((out / "report.json").read_text())
    assert set(data) >= {
        "rearrangement",
        "tracking",
        "representation",
        "speed",
        "moved_thresholds",
        "machine",
    }
    assert len(data["rearrangement"]) == len(SETTINGS) + 1
    assert data["tracking"]["sequences"] == 2
    lines = (out / "rearrangement_episodes.jsonl").read_text().splitlines()
    assert len(lines) == 1 and json.loads(lines[0])["room_seed"] == SEED
    image = cv2.imread(str(out / "episode.png"))
    assert image is not None and image.shape[0] > 200
    assert os.path.getsize(out / "suite.log") > 0


def test_bad_arguments_exit_with_a_usage_error(tmp_path: Path) -> None:
    for args in (
        ["--test-episodes", "0"],
        ["--skip", "everything"],
        ["--tiny", "--full"],
        ["--scene-checkpoint", str(tmp_path / "missing.pt")],
        ["--object-checkpoint", str(tmp_path / "missing.pt")],
    ):
        with pytest.raises(SystemExit) as exc:
            suite.main([*args, "--out", str(tmp_path)])
        assert exc.value.code == 2


def test_the_action_budget_is_never_exceeded(runner: EpisodeRunner) -> None:
    # max_actions is the unshuffle phase's whole budget (RoomR's 500): the exploration's steps count too.
    name = "CSR (GT-MBT)"
    for extra, expect in ((7, 7), (-1, 0)):
        runner.max_actions = runner.steps + extra
        try:
            out = runner.run(SEED, [setting_by_name(name)], moved_thresholds={name: 1.0})
        finally:
            runner.max_actions = 500
        explored = out["settings"][name]["frames"]["unshuffle"] - 1
        assert explored == runner.steps
        assert out["settings"][name]["execution"]["actions"] == expect


def test_a_failing_episode_is_recorded_and_does_not_stop_the_others(tmp_path: Path) -> None:
    record = tmp_path / "episodes.jsonl"
    lines: list[str] = []
    # Room seed -1 is invalid (make_episode raises); the other episode must still run.
    out = suite.run_episodes([-1, SEED], False, None, 1, 6, None, lines.append, "test", record)
    assert out[0]["room_seed"] == -1 and "room_seed must be" in out[0]["error"]
    assert "error" not in out[1] and out[1]["room_seed"] == SEED
    assert len(record.read_text().splitlines()) == 2
    assert any("room -1 FAILED" in line for line in lines)


def test_episodes_run_on_the_scene_encoder_given(tmp_path: Path) -> None:
    # Another scene encoder in place of the shipped one: the "shipped" rows use it, and the "random" rows a
    # random init of its config.
    from csr_ros.eval.rearrangement import make_episode_runner
    from csr_ros.model.checkpoint import read_checkpoint, shipped_checkpoint
    from csr_ros.model.shared_trunk import random_checkpoint

    scene = random_checkpoint(tmp_path / "scene.pt", "shared_tiny_colour")
    runner = make_episode_runner(6, load_pipeline_configs(), (str(scene), ""))
    try:
        for name in ("shipped", "random"):
            assert runner.encoders[name].scene_config.name == "shared_tiny_colour", name
        shipped_object = read_checkpoint(shipped_checkpoint("object"))["config"]
        assert runner.encoders["shipped"].object_config == shipped_object
    finally:
        runner.close()
    lines: list[str] = []
    out = suite.run_episodes([SEED], False, None, 1, 6, None, lines.append, "test", None,
                             checkpoints=(str(scene), ""))  # fmt: skip
    assert "error" not in out[0] and out[0]["room_seed"] == SEED, out[0].get("error")


def test_every_checkpoint_option_refuses_a_missing_file_as_a_usage_error(tmp_path: Path) -> None:
    from csr_ros.eval import bench_pipeline, calibrate_geometry

    missing = str(tmp_path / "missing.pt")
    commands = ((calibrate_geometry.main, ["--out", str(tmp_path / "g.json")]), (bench_pipeline.main, []))
    for main, extra in commands:
        for option in ("--scene-checkpoint", "--object-checkpoint"):
            with pytest.raises(SystemExit) as exc:
                main([option, missing, *extra])
            assert exc.value.code == 2, (main, option)
