"""calibrate_geometry end to end on one short val episode: it scores the grids and writes its choice."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from csr_ros.eval.calibrate_geometry import CHANGE_GRID, f1, grid_points
from csr_ros.pipeline import load_pipeline_configs
from test.ros_helpers import REPO_ROOT


def test_f1_from_counts() -> None:
    assert f1(0, 0, 0) == 0.0 and f1(2, 2, 2) == 1.0 and f1(1, 3, 1) == 0.5


def test_one_short_episode_gives_every_score_and_a_choice(tmp_path: Path) -> None:
    out = tmp_path / "geometry.json"
    command = [sys.executable, "-m", "csr_ros.eval.calibrate_geometry", "--episodes", "1", "--steps", "5",
               "--workers", "1", "--change-only", "--out", str(out)]  # fmt: skip
    result = subprocess.run(command, cwd=REPO_ROOT, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    data = json.loads(out.read_text())
    assert data["seeds"] == [101000] and len(data["change_scores"]) == len(grid_points(CHANGE_GRID))
    assert set(data["chosen"]) == {"graph_builder", "change_detector"}
    assert all(0.0 <= r["f1"] <= 1.0 and r["found"] <= r["moved"] for r in data["change_scores"])
    assert "chosen (graph_builder / change_detector parameters)" in result.stdout
    # --change-only builds the configured M_CSR geometry only; the configured change rule's counts on its
    # graphs are the ones the change grid gives that rule.
    _, _, change = load_pipeline_configs(None)  # config/csr.yaml, as the run
    configured_map = [k for k, a in enumerate(data["ari"]) if a == a]  # not NaN
    assert len(configured_map) == 1 and len(data["map_change_scores"]) == len(data["map_grid"])
    on_map = data["map_change_scores"][configured_map[0]]
    rule = next(r for r in data["change_scores"] if all(r[k] == getattr(change, k) for k in CHANGE_GRID))
    counts = ("found", "flagged", "moved")
    assert [on_map[k] for k in counts] == [rule[k] for k in counts]
    assert on_map["moved"] > 0
