"""bench_pipeline's load options: what they ask of the nodes, and the errors for bad values (no replay)."""

from __future__ import annotations

from pathlib import Path

import pytest

from csr_ros.eval.bench_pipeline import Load, main


def test_boxes_ask_the_detector_for_its_n_best_at_any_score() -> None:
    assert Load().detector_params() == []
    assert Load(boxes=10).detector_params() == ["max_detections:=10", "score_threshold:=0.0"]


def test_only_given_checkpoints_reach_the_encoder() -> None:
    # '-p scene_checkpoint:=' with an empty value makes rcl refuse the whole command line
    assert Load().encoder_params() == []
    assert Load(scene_checkpoint="a.pt").encoder_params() == ["scene_checkpoint:=a.pt"]
    assert Load(0, "a.pt", "b.pt").encoder_params() == ["scene_checkpoint:=a.pt", "object_checkpoint:=b.pt"]


@pytest.mark.parametrize(
    "args", [["--boxes", "-1"], ["--scene-checkpoint", "missing.pt"], ["--object-checkpoint", "missing.pt"]]
)
def test_bad_options_are_refused_before_anything_runs(
    args: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = [a.replace("missing.pt", str(tmp_path / "missing.pt")) for a in args]
    with pytest.raises(SystemExit) as exit_info:
        main(args)
    assert exit_info.value.code == 2
    assert "bench_pipeline: error" in capsys.readouterr().err
