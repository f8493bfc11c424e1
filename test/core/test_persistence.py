"""Graph files: exact round trips, and clear errors that never destroy an existing file."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from csr_ros.core import persistence
from csr_ros.core.local_graph import LocalGraph
from csr_ros.core.persistence import GraphFileError, load_graphs, save_graphs
from csr_ros.core.scene_graph import SceneGraph
from csr_ros.core.scene_graph_arrays import graphs_equal
from csr_ros.core.state_graph import StateGraph
from csr_ros.core.types import AgentPose, Phase


def random_frame(
    rng: np.random.Generator,
    n: int,
    step: int,
    dim: int = 16,
    obj_dim: int = 8,
    near: np.ndarray | None = None,
) -> LocalGraph:
    """A frame of n random nodes; with `near`, its nodes are noisy re-observations of those features."""
    x0 = rng.uniform(0, 100, size=(n, 2))
    boxes = np.hstack([x0, x0 + rng.uniform(5, 50, size=(n, 2))])
    if near is not None:
        nodes = near[rng.choice(len(near), size=n, replace=False)] + rng.normal(scale=0.05, size=(n, dim))
    else:
        nodes = rng.normal(size=(n, dim))
    return LocalGraph(
        boxes=boxes,
        node_features=nodes,
        edge_features=rng.normal(size=(n * (n - 1), dim)),
        object_features=rng.normal(size=(n, obj_dim)),
        step=step,
    )


def built_graphs(averaging: str = "ema", seed: int = 0) -> tuple[SceneGraph, StateGraph]:
    rng = np.random.default_rng(seed)
    scene = SceneGraph(16, 8, averaging=averaging)
    states = StateGraph()
    previous = None
    actions = ["MoveAhead", "RotateLeft", "MoveAhead", "LookDown", "MoveBack", "RotateRight"]
    pose = AgentPose(0.0, 0.0, 0.0, 0.0)
    for step in range(12):
        # Every other frame re-observes nodes of the graph, so that matches and averaging are exercised.
        near = scene.node_features if step % 2 and scene.num_nodes >= 4 else None
        frame = random_frame(rng, n=int(rng.integers(0, 5)), step=step, near=near)
        result = scene.update(frame)
        action = actions[step % len(actions)] if step else None
        if action == "MoveAhead":
            pose = AgentPose(pose.x + 0.25, pose.y, pose.yaw_deg, pose.horizon_deg)
        elif action == "MoveBack":
            pose = AgentPose(pose.x - 0.25, pose.y, pose.yaw_deg, pose.horizon_deg)
        elif action == "RotateLeft":
            pose = AgentPose(pose.x, pose.y, (pose.yaw_deg + 90) % 360, pose.horizon_deg)
        elif action == "RotateRight":
            pose = AgentPose(pose.x, pose.y, (pose.yaw_deg - 90) % 360, pose.horizon_deg)
        elif action == "LookDown":
            pose = AgentPose(pose.x, pose.y, pose.yaw_deg, pose.horizon_deg + 30)
        previous = states.add_observation(
            pose, result.assignment.tolist(), Phase.WALKTHROUGH, action=action, previous_state=previous
        )
    assert scene.num_nodes > 5 and scene.num_edges > 5 and states.num_states > 3
    assert scene.observation_counts.max() > 1, "no frame matched: the averaging is not exercised"
    return scene, states


def state_graphs_equal(a: StateGraph, b: StateGraph) -> bool:
    meta_a, arrays_a = a.to_arrays()
    meta_b, arrays_b = b.to_arrays()
    return (
        meta_a == meta_b
        and arrays_a.keys() == arrays_b.keys()
        and all(
            arrays_a[k].dtype == arrays_b[k].dtype and np.array_equal(arrays_a[k], arrays_b[k])
            for k in arrays_a
        )
    )


@pytest.mark.parametrize("averaging", ["ema", "mean"])
def test_round_trip_is_exact_and_resumes_identically(tmp_path: Path, averaging: str) -> None:
    scene, states = built_graphs(averaging)
    path = save_graphs(tmp_path / "g.npz", scene, states, info={"episode_id": "ep-1", "phase": 0})
    loaded = load_graphs(path)
    assert loaded.info == {"episode_id": "ep-1", "phase": 0}
    assert graphs_equal(loaded.scene_graph, scene)
    assert state_graphs_equal(loaded.state_graph, states)
    assert loaded.scene_graph.revision == scene.revision

    # The loaded graph continues exactly like the one that was never saved.
    frame = random_frame(np.random.default_rng(5), n=4, step=20, near=scene.node_features)
    a, b = scene.update(frame), loaded.scene_graph.update(frame)
    assert np.array_equal(a.assignment, b.assignment) and a.revision == b.revision
    assert len(a.delta.updated_nodes) == 4
    assert graphs_equal(loaded.scene_graph, scene)


def test_scene_only_and_state_only(tmp_path: Path) -> None:
    scene, states = built_graphs()
    assert load_graphs(save_graphs(tmp_path / "s.npz", scene_graph=scene)).state_graph is None
    assert load_graphs(save_graphs(tmp_path / "t.npz", state_graph=states)).scene_graph is None
    with pytest.raises(ValueError, match="needs a scene graph"):
        save_graphs(tmp_path / "none.npz")


def test_empty_graphs_round_trip(tmp_path: Path) -> None:
    loaded = load_graphs(save_graphs(tmp_path / "e.npz", SceneGraph(4, 3), StateGraph()))
    assert loaded.scene_graph.num_nodes == 0 and loaded.state_graph.num_states == 0


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="graph file not found"):
        load_graphs(tmp_path / "nope.npz")


@pytest.mark.parametrize("damage", ["garbage", "truncated", "flipped", "empty"])
def test_corrupt_files_raise_a_clear_error(tmp_path: Path, damage: str) -> None:
    scene, states = built_graphs()
    path = save_graphs(tmp_path / "g.npz", scene, states)
    data = path.read_bytes()
    if damage == "garbage":
        path.write_bytes(b"not a zip file at all" * 10)
    elif damage == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif damage == "flipped":
        # Flip bytes inside the first member's data: the zip CRC check must catch it.
        with zipfile.ZipFile(path) as zf:
            info = zf.infolist()[0]
        offset = info.header_offset + 30 + len(info.filename) + len(info.extra) + 200
        path.write_bytes(
            data[:offset] + bytes(b ^ 0xFF for b in data[offset : offset + 8]) + data[offset + 8 :]
        )
    else:
        path.write_bytes(b"")
    with pytest.raises(GraphFileError, match=r"not a readable graph file|inconsistent"):
        load_graphs(path)


def _rewrite_meta(path: Path, edit) -> None:
    with np.load(path, allow_pickle=False) as archive:
        arrays = {k: archive[k] for k in archive.files}
    meta = json.loads(arrays["meta.json"].tobytes())
    edit(meta)
    arrays["meta.json"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    with open(path, "wb") as handle:
        np.savez(handle, **arrays)


def test_wrong_version_and_format(tmp_path: Path) -> None:
    scene, _ = built_graphs()
    path = save_graphs(tmp_path / "g.npz", scene)
    _rewrite_meta(path, lambda m: m.update(version=99))
    with pytest.raises(GraphFileError, match="version 99; this csr_ros reads version 1"):
        load_graphs(path)
    _rewrite_meta(path, lambda m: m.update(version=1, format="something.else"))
    with pytest.raises(GraphFileError, match="not a csr_ros graph file"):
        load_graphs(path)


def test_inconsistent_contents(tmp_path: Path) -> None:
    scene, _ = built_graphs()
    path = save_graphs(tmp_path / "g.npz", scene)
    _rewrite_meta(path, lambda m: m["scene_graph"].update(feature_dim=17))
    with pytest.raises(GraphFileError, match="inconsistent graph contents"):
        load_graphs(path)


def test_a_pickled_member_is_refused(tmp_path: Path) -> None:
    scene, _ = built_graphs()
    path = save_graphs(tmp_path / "g.npz", scene)
    with np.load(path, allow_pickle=False) as archive:
        arrays = {k: archive[k] for k in archive.files}
    arrays["scene/evil"] = np.array([{"x": 1}], dtype=object)
    with open(path, "wb") as handle:
        np.savez(handle, **arrays)
    with pytest.raises(GraphFileError):
        load_graphs(path)


def test_failed_write_keeps_the_existing_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    scene, states = built_graphs()
    path = save_graphs(tmp_path / "g.npz", scene, states)
    before = path.read_bytes()

    def failing_savez(handle, **arrays) -> None:
        handle.write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(persistence.np, "savez", failing_savez)
    with pytest.raises(OSError, match="disk full"):
        save_graphs(path, scene, states)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["g.npz"], "the temporary file was left behind"
