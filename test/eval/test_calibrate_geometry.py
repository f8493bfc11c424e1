"""calibrate_geometry end to end on one short val episode: it scores the grids and writes its choice."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from csr_ros.core.persistence import save_graphs
from csr_ros.core.scene_graph import SceneGraph
from csr_ros.eval.calibrate_geometry import CHANGE_GRID, choose_geometry, f1, grid_points
from csr_ros.pipeline import load_pipeline_configs
from test.core.test_geometric_matching import BOOK, CUP, graph_of, view_towards
from test.ros_helpers import REPO_ROOT


def test_f1_from_counts() -> None:
    assert f1(0, 0, 0) == 0.0 and f1(2, 2, 2) == 1.0 and f1(1, 3, 1) == 0.5


def test_the_geometry_is_chosen_by_f1_near_the_best_tracking() -> None:
    ari, f1s = [0.867, 0.866, 0.84, 0.866], [0.79, 0.82, 0.9, 0.82]
    ranking = [0, 1, 3, 2]  # by ARI
    assert choose_geometry(ranking, ari, f1s, 0.01) == (1, [0, 1, 3])  # 2 tracks worse; 1 before 3
    assert choose_geometry(ranking, ari, f1s, 0.0) == (0, [0])  # by ARI alone
    assert choose_geometry(ranking, ari, f1s, 0.05)[0] == 2


def static_scene(tmp_path: Path) -> list[str]:
    """Graph files of a scene where nothing moved but a cup's node landed 3.6 m apart in the two phases, each
    place seen by 5 views of the other phase and free in 1 of them (a fragment's centroid on real frames):
    rules with min_free_fraction 0 or 0.15 flag it, rules with 0.25 do not."""
    old, new = np.array([1.0, 1.0, 0.8]), np.array([4.0, 3.0, 0.9])
    views = lambda target: [view_towards(target, 2.5)] + [view_towards(target, 2.0)] * 4  # noqa: E731
    w = graph_of([(CUP, tuple(old), 0.1), (BOOK, (2.0, 0.0, 0.8), 0.2)], views(new))
    u = graph_of([(CUP, tuple(new), 0.1), (BOOK, (2.0, 0.0, 0.8), 0.2)], views(old))
    paths = [tmp_path / "static.walkthrough.npz", tmp_path / "static.unshuffle.npz"]
    for path, graph in zip(paths, (w, u), strict=True):
        save_graphs(path, scene_graph=graph)
    return [str(p) for p in paths]


def test_one_short_episode_gives_every_score_and_a_choice(tmp_path: Path) -> None:
    out = tmp_path / "geometry.json"
    command = [sys.executable, "-m", "csr_ros.eval.calibrate_geometry", "--episodes", "1", "--steps", "5",
               "--workers", "1", "--change-only", "--out", str(out), "--static-graphs",
               *static_scene(tmp_path)]  # fmt: skip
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
    # The static scene: the false alarm's rules go last, and the chosen one is the best F1 of the others.
    scores = data["change_scores"]
    assert {(r["static_flagged"], r["static_matched"]) for r in scores} == {(1, 2), (0, 1)}
    assert all(r["static_ok"] == (r["static_flagged"] == 0) for r in scores)
    ok = [r["static_ok"] for r in scores]
    assert 0 < sum(ok) < len(ok) and ok == sorted(ok, reverse=True)
    assert all(r["min_free_fraction"] == 0.25 or r["min_observations"] > 1 for r in scores if r["static_ok"])
    chosen = data["chosen"]["change_detector"]
    assert chosen == {k: scores[0][k] for k in CHANGE_GRID} and scores[0]["static_ok"]
    assert scores[0]["f1"] == max(r["f1"] for r in scores if r["static_ok"])
    assert "static scene 0 of 1" in result.stdout


def test_static_graphs_that_are_missing_or_without_positions_are_refused(tmp_path: Path) -> None:
    empty = tmp_path / "empty.npz"
    save_graphs(empty, scene_graph=SceneGraph(4, 3))
    for files in ([str(tmp_path / "missing.npz")] * 2, [str(empty)] * 2):
        command = [sys.executable, "-m", "csr_ros.eval.calibrate_geometry", "--out", str(tmp_path / "g.json"),
                   "--static-graphs", *files]  # fmt: skip
        result = subprocess.run(command, cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)
        assert result.returncode == 2 and "--static-graphs" in result.stderr, result.stderr[-2000:]
        assert not (tmp_path / "g.json").exists()
