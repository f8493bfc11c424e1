"""Retrieval triplets: the negative moves exactly one object of the pair; training rooms are refused."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from csr_ros.core.types import AgentPose
from csr_ros.datasets.npz import DatasetError
from csr_ros.datasets.retrieval import RetrievalSet, build_retrieval_triplets
from csr_ros.sim.boxes import boxes_from_mask
from csr_ros.sim.rooms import configure_room, generate_room
from csr_ros.sim.world import RoomWorld


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    w = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    h = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - w * h
    return float(w * h / union)


def _pose(row: np.ndarray) -> AgentPose:
    return AgentPose(*(float(v) for v in row))


@pytest.fixture(scope="module")
def retrieval(tmp_path_factory: pytest.TempPathFactory) -> RetrievalSet:
    path = tmp_path_factory.mktemp("ret") / "ret.npz"
    build_retrieval_triplets([100_000], path, per_room=8, node_fraction=0.25, poses=12, progress=None)
    return RetrievalSet.load(path)


def test_retrieval_negative_moves_exactly_one_object_of_the_pair(retrieval: RetrievalSet) -> None:
    rs = retrieval
    assert len(rs) >= 4 and rs.is_node.any() and not rs.is_node.all()
    assert (rs.query_frame != rs.positive_frame).all()
    assert (rs.frame_moved[rs.negative_frame]).all() and not rs.frame_moved[rs.positive_frame].any()
    world = RoomWorld(configure_room(generate_room(100_000), 0))
    try:
        for t in range(len(rs)):
            q, p, n = rs.query_frame[t], rs.positive_frame[t], rs.negative_frame[t]
            assert _pose(rs.frame_pose[q]) != _pose(rs.frame_pose[p])
            np.testing.assert_array_equal(rs.frame_pose[p], rs.frame_pose[n])  # the negative is from pose B
            i, j, moved = rs.instance_i[t], rs.instance_j[t], rs.moved_instance[t]
            assert moved in (i, j) and world.is_pickupable(int(moved))
            k_moved = 0 if moved == i else 1
            assert _iou(rs.positive_boxes[t, k_moved], rs.negative_boxes[t, k_moved]) < 0.5
            if i != j:
                assert _iou(rs.positive_boxes[t, 1 - k_moved], rs.negative_boxes[t, 1 - k_moved]) >= 0.9
            assert np.abs(rs.decode(p).astype(int) - rs.decode(n).astype(int)).mean() > 0.05
            # Query and positive are the untouched room: re-rendering gives their boxes back.
            for frame, boxes in ((q, rs.query_boxes[t]), (p, rs.positive_boxes[t])):
                got, ids = boxes_from_mask(world.render(_pose(rs.frame_pose[frame]))[1], 0.004)
                np.testing.assert_array_equal(got[ids == i][0], boxes[0])
                np.testing.assert_array_equal(got[ids == j][0], boxes[1])
    finally:
        world.close()


def test_retrieval_refuses_train_rooms(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="test/val split only"):
        build_retrieval_triplets([5], tmp_path / "r.npz", progress=None)
    with pytest.raises(DatasetError, match="does not exist"):
        RetrievalSet.load(tmp_path / "r.npz")
