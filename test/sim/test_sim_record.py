"""The `record`, `draw_episode` and `bench_sim` commands end to end, on short phases."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from csr_ros.bag.reader import read_episode
from csr_ros.eval import bench_sim
from csr_ros.sim import record
from csr_ros.sim.episode import Episode, make_episode
from csr_ros.viz import top_down as draw


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("bags")
    assert record.main(["--seed", "200002", "--episodes", "1", "--out", str(out), "--steps", "6"]) == 0
    return out / "room200002"


def test_record_writes_both_phases_with_ground_truth(recorded: Path, capsys: pytest.CaptureFixture) -> None:
    walk, unshuffle = read_episode(recorded / "walkthrough"), read_episode(recorded / "unshuffle")
    assert len(walk.steps) == len(unshuffle.steps) == 7  # the start frame + 6 actions
    assert [s.step_index for s in walk.steps] == list(range(7))
    assert walk.steps[-1].end_of_phase and not any(s.end_of_phase for s in walk.steps[:-1])
    meta = walk.metadata["episode"]
    episode = Episode.from_metadata(meta)
    assert episode.moved == make_episode(200002).moved and meta["trajectory"] == "coverage"
    assert len(meta["actions"]["walkthrough"]) == 6
    assert [s.action for s in walk.steps[1:]] == meta["actions"]["walkthrough"]
    assert walk.steps[0].pose == episode.start_pose == unshuffle.steps[0].pose


def test_record_refuses_to_overwrite_and_bad_seeds(recorded: Path, capsys: pytest.CaptureFixture) -> None:
    assert record.main(["--seed", "200002", "--out", str(recorded.parent), "--steps", "2"]) == 1
    err = capsys.readouterr().err
    assert "already exists; --overwrite replaces it" in err and "overwrite=True" not in err
    with pytest.raises(SystemExit) as exit_info:
        record.main(["--seed", "150000", "--out", str(recorded.parent)])
    assert exit_info.value.code == 2
    assert "in no split" in capsys.readouterr().err


def test_heuristic_trajectory_recording(tmp_path: Path) -> None:
    assert (
        record.main(
            [
                "--seed",
                "200004",
                "--out",
                str(tmp_path),
                "--trajectory",
                "heuristic",
                "--storage",
                "sqlite3",
                "--image-format",
                "raw",
            ]
        )
        == 0
    )
    walk = read_episode(tmp_path / "room200004" / "walkthrough")
    assert walk.image_format == "raw"
    shuffled = set(walk.metadata["episode"]["shuffled"])
    seen = set()
    for step in walk.steps:
        seen.update(step.instance_ids.tolist())
    assert shuffled <= seen


def test_draw_episode(recorded: Path, tmp_path: Path) -> None:
    out = tmp_path / "top.png"
    assert draw.main([str(recorded), "--out", str(out)]) == 0
    image = cv2.imread(str(out))
    assert image is not None and image.shape[0] > 300 and image.shape[1] > 300
    red = (image[..., 2] > 180) & (image[..., 1] < 80) & (image[..., 0] < 80)
    assert red.sum() > 50, "the moved objects' arrows are missing"
    assert draw.main([str(tmp_path / "missing"), "--out", str(out)]) == 1


def test_bench_sim_prints_its_report(capsys: pytest.CaptureFixture) -> None:
    assert bench_sim.main(["--rooms", "1", "--frames", "3", "--steps", "2"]) == 0
    printed = capsys.readouterr().out
    assert "frames/s" in printed and "peak resident memory" in printed and "simulated and written" in printed
    assert np.isfinite(float(printed.split("RGB+seg at 224x224: ")[1].split()[0]))
