"""The encoders' training set: positives, the 0.8% cut, the file format, batches."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from csr_ros.core.types import AgentPose
from csr_ros.datasets.npz import DatasetError, pack_jpegs
from csr_ros.datasets.training_set import TrainingSet, build_training_set, main
from csr_ros.sim.captures import capture_room

TRAIN_SEEDS = [0, 1]
CONFS, POSES = 2, 4
CUT = 0.008 * 224 * 224


def _pose(row: np.ndarray) -> AgentPose:
    return AgentPose(*(float(v) for v in row))


@pytest.fixture(scope="module")
def train_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("train") / "train.npz"
    messages: list[str] = []
    build_training_set(TRAIN_SEEDS, path, configurations=CONFS, poses=POSES, progress=messages.append)
    assert len(messages) == len(TRAIN_SEEDS) + 1 and "ETA" in messages[0] and "MB" in messages[-1]
    return path


@pytest.fixture(scope="module")
def train_set(train_file: Path) -> TrainingSet:
    return TrainingSet.load(train_file)


# ------------------------------------------------------------------------------------------ training set


def test_round_trip_matches_the_captures_and_applies_the_cut(
    train_file: Path, train_set: TrainingSet
) -> None:
    ts = train_set
    assert ts.num_frames == len(TRAIN_SEEDS) * CONFS * POSES
    assert list(train_file.parent.iterdir()) == [train_file]  # atomic write: no temporary left behind
    with np.load(train_file, allow_pickle=False) as z:  # no pickled member anywhere
        meta = json.loads(z["metadata"].tobytes())
    assert meta["room_seeds"] == TRAIN_SEEDS and meta["num_boxes"] == ts.num_boxes
    assert meta["min_box_fraction"] == 0.008 and meta["generation_s"] > 0
    frame = 0
    fewer = 0
    for seed in TRAIN_SEEDS:
        for cap in capture_room(seed, CONFS, POSES, min_box_fraction=0.004):
            assert ts.frame_room[frame] == seed and ts.frame_configuration[frame] == cap.configuration
            assert _pose(ts.frame_pose[frame]) == cap.pose
            boxes, ids = ts.boxes_of(frame)
            area = (cap.boxes[:, 2] - cap.boxes[:, 0]) * (cap.boxes[:, 3] - cap.boxes[:, 1])
            keep = area >= CUT
            np.testing.assert_array_equal(boxes, cap.boxes[keep])
            np.testing.assert_array_equal(ids, cap.instance_ids[keep])
            fewer += int((~keep).sum())
            if frame % 5 == 0:  # JPEG at quality 95, RGB order kept
                diff = np.abs(ts.decode(frame).astype(int) - cap.rgb.astype(int))
                assert diff.mean() < 3.0
            frame += 1
    assert fewer > 0, "the 0.4% captures should hold boxes that the 0.8% training cut drops"
    area = (ts.box_xyxy[:, 2] - ts.box_xyxy[:, 0]) * (ts.box_xyxy[:, 3] - ts.box_xyxy[:, 1])
    assert area.min() >= CUT - 1e-6
    assert ts.decode([0, 3, 0]).shape == (3, 224, 224, 3)
    stats = ts.statistics()
    assert stats["frames"] == ts.num_frames and stats["node_groups"] == ts.num_node_groups > 0
    assert ts.num_edge_groups > 0 and ts.num_object_groups > 0


def test_scene_groups_are_one_ordered_pair_seen_from_different_frames(train_set: TrainingSet) -> None:
    ts = train_set
    for g in range(ts.num_node_groups + ts.num_edge_groups):
        rows = ts.scene_group(g)
        assert len(rows) >= 2 and len(set(rows[:, 0].tolist())) == len(rows)
        keys = {
            (ts.frame_room[f], ts.frame_configuration[f], ts.box_instance[i], ts.box_instance[j])
            for f, i, j in rows
        }
        assert len(keys) == 1
        assert (ts.box_frame[rows[:, 1]] == rows[:, 0]).all() and (
            ts.box_frame[rows[:, 2]] == rows[:, 0]
        ).all()
        is_node = ts.box_instance[rows[0, 1]] == ts.box_instance[rows[0, 2]]
        assert is_node == (g < ts.num_node_groups)


def test_scene_pairs_are_positives_and_alternate_nodes_and_edges(train_set: TrainingSet) -> None:
    ts = train_set
    q, k = ts.sample_scene_pairs(np.random.default_rng(3), 201)
    assert len(q) == len(k) == 201
    assert (q.frames != k.frames).all()
    assert (ts.frame_room[q.frames] == ts.frame_room[k.frames]).all()
    assert (ts.frame_configuration[q.frames] == ts.frame_configuration[k.frames]).all()
    for b in (q, k):
        assert (ts.box_frame[b.box_i] == b.frames).all() and (ts.box_frame[b.box_j] == b.frames).all()
        np.testing.assert_array_equal(b.rect_i, ts.box_xyxy[b.box_i])
    # The same ORDERED pair: i matches i and j matches j.
    assert (ts.box_instance[q.box_i] == ts.box_instance[k.box_i]).all()
    assert (ts.box_instance[q.box_j] == ts.box_instance[k.box_j]).all()
    assert (q.is_node == (ts.box_instance[q.box_i] == ts.box_instance[q.box_j])).all()
    assert (q.is_node[0::2]).all() and not q.is_node[1::2].any()
    assert abs(q.is_node.mean() - 0.5) < 0.01
    assert (q.group == k.group).all()
    again, _ = ts.sample_scene_pairs(np.random.default_rng(3), 201)
    np.testing.assert_array_equal(again.frames, q.frames)
    with pytest.raises(ValueError, match="batch"):
        ts.sample_scene_pairs(np.random.default_rng(0), 0)


def test_object_pairs_are_one_instance_in_two_configurations(train_set: TrainingSet) -> None:
    ts = train_set
    q, k = ts.sample_object_pairs(np.random.default_rng(1), 64)
    assert q.is_node.all() and k.is_node.all()
    assert (ts.frame_room[q.frames] == ts.frame_room[k.frames]).all()
    assert (ts.frame_configuration[q.frames] != ts.frame_configuration[k.frames]).all()
    assert (ts.box_instance[q.box_i] == ts.box_instance[k.box_i]).all()


def _synthetic_set() -> TrainingSet:
    """Room 5: configuration 0 has frames 0-2, configuration 1 frames 3-4; instances 0, 1 receptacles."""
    frame_boxes = [[0, 1, 7], [0, 7], [1, 7, 8], [0, 8], [8]]
    box_frame = np.repeat(np.arange(5), [len(b) for b in frame_boxes]).astype(np.int32)
    inst = np.concatenate(frame_boxes).astype(np.int32)
    arrays = {
        "frame_room": np.full(5, 5, np.int64),
        "frame_configuration": np.array([0, 0, 0, 1, 1], np.int32),
        "frame_pose": np.zeros((5, 4), np.float32),
        "box_frame": box_frame,
        "box_xyxy": np.tile(np.array([0, 0, 40, 40], np.float32), (inst.size, 1)),
        "box_instance": inst,
        "box_pickupable": inst >= 2,
    }
    arrays["jpeg"], arrays["jpeg_offsets"] = pack_jpegs([b"x"] * 5)
    return TrainingSet({"room_seeds": [5]}, arrays)


def test_groups_on_a_hand_made_set() -> None:
    ts = _synthetic_set()
    # Nodes seen twice in one configuration: 0 (f0, f1), 1 (f0, f2), 7 (f0, f1, f2), 8 (f3, f4); edges:
    # (0, 7) and (7, 0) in f0, f1; (1, 7) and (7, 1) in f0, f2. (7, 8) is only in f2: no group.
    assert (ts.num_node_groups, ts.num_edge_groups) == (4, 4)
    assert sorted(len(ts.scene_group(g)) for g in range(4)) == [2, 2, 2, 3]
    # Across configurations: 0 (c0, c1), 8 (c0, c1); 1 and 7 are in configuration 0 only.
    assert ts.num_object_groups == 2
    q, k = ts.sample_object_pairs(np.random.default_rng(0), 32, pickupable_only=True)
    assert (ts.box_instance[q.box_i] == 8).all() and (ts.box_instance[k.box_i] == 8).all()
    assert (ts.frame_configuration[q.frames] != ts.frame_configuration[k.frames]).all()
    q, k = ts.sample_scene_pairs(np.random.default_rng(0), 40)
    assert {int(ts.frame_configuration[f]) for f in q.frames[1::2]} == {0}  # edges exist in c0 only
    assert (q.frames != k.frames).all()


def test_errors_wrong_split_missing_corrupt_and_version(tmp_path: Path, train_file: Path) -> None:
    with pytest.raises(ValueError, match="train split"):
        build_training_set([0, 100_000], tmp_path / "x.npz", configurations=1, poses=1, progress=None)
    with pytest.raises(ValueError, match="duplicate"):
        build_training_set([3, 3], tmp_path / "x.npz", configurations=1, poses=1, progress=None)
    assert not (tmp_path / "x.npz").exists()
    with pytest.raises(DatasetError, match="does not exist"):
        TrainingSet.load(tmp_path / "missing.npz")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip file at all")
    with pytest.raises(DatasetError, match="corrupt"):
        TrainingSet.load(bad)
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(train_file.read_bytes()[:5000])
    with pytest.raises(DatasetError):
        TrainingSet.load(truncated)
    with np.load(train_file, allow_pickle=False) as z:
        arrays = {name: z[name] for name in z.files}
    meta = json.loads(arrays["metadata"].tobytes())
    old = tmp_path / "old.npz"
    np.savez(
        old, **{**arrays, "metadata": np.frombuffer(json.dumps({**meta, "version": 99}).encode(), np.uint8)}
    )
    with pytest.raises(DatasetError, match="version 99"):
        TrainingSet.load(old)
    other = tmp_path / "other.npz"
    np.savez(
        other, **{**arrays, "metadata": np.frombuffer(json.dumps({**meta, "format": "x"}).encode(), np.uint8)}
    )
    with pytest.raises(DatasetError, match="expected 'csr_ros.training_set'"):
        TrainingSet.load(other)


def test_cli_builds_train_rooms_and_refuses_others(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "cli.npz"
    args = ["--rooms", "1", "--first-seed", "7", "--out", str(out), "--configurations", "1", "--poses", "2"]
    assert main(args) == 0
    assert TrainingSet.load(out).num_frames == 2 and "frames" in capsys.readouterr().out
    assert main(["--rooms", "2", "--first-seed", "99999", "--out", str(tmp_path / "no.npz")]) == 2
    assert "train split" in capsys.readouterr().err


def test_decode_cache_is_bounded(train_file: Path) -> None:
    ts = TrainingSet.load(train_file, cache_frames=2)
    first = ts.decode(0)
    ts.decode([1, 2, 3])
    assert len(ts.frames._cache) == 2
    np.testing.assert_array_equal(ts.decode(0), first)


def test_room_focused_scene_batches(train_set: TrainingSet) -> None:
    rng = np.random.default_rng(4)
    for rooms in (1, 2):
        q, k = train_set.sample_scene_pairs(rng, 12, rooms_per_batch=rooms)
        assert len(set(train_set.frame_room[q.frames].tolist())) <= rooms
        assert np.array_equal(train_set.frame_room[q.frames], train_set.frame_room[k.frames])
        assert np.array_equal(
            train_set.frame_configuration[q.frames], train_set.frame_configuration[k.frames]
        )
        assert np.all(q.frames != k.frames)
        assert q.is_node.tolist() == [True, False] * 6
    both = train_set.sample_scene_pairs(rng, 40, rooms_per_batch=5)[0]
    assert len(set(train_set.frame_room[both.frames].tolist())) == len(TRAIN_SEEDS)


@pytest.mark.parametrize("across", [False, True])
def test_frame_pair_batches_hold_the_shared_objects_of_two_views(
    train_set: TrainingSet, across: bool
) -> None:  # noqa: E501
    rng = np.random.default_rng(9)
    q, k = train_set.sample_frame_pairs(rng, 24, frame_pairs=3, across_configurations=across)
    assert len(q) == len(k) == 24
    # Every sample is a positive: the same ordered instance pair in the same room.
    for a, b in ((q.box_i, k.box_i), (q.box_j, k.box_j)):
        assert np.array_equal(train_set.box_instance[a], train_set.box_instance[b])
    assert np.array_equal(train_set.frame_room[q.frames], train_set.frame_room[k.frames])
    same_config = train_set.frame_configuration[q.frames] == train_set.frame_configuration[k.frames]
    assert not same_config.any() if across else (same_config.all() and np.all(q.frames != k.frames))
    if across:
        assert q.is_node.all()
    # Equal keys mark equal positives only; the first draw (a run of one query frame) holds distinct ones.
    assert np.array_equal(q.group, k.group)
    run = int(np.argmax(q.frames != q.frames[0])) or len(q)
    assert len(set(q.group[:run].tolist())) == run
