"""The shared versioned-npz layer: write_set, the one reader (format, version, members), FrameStore."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

from csr_ros.core.types import AgentPose
from csr_ros.datasets.npz import (
    FRAME_MEMBERS,
    DatasetError,
    FrameStore,
    NpzSet,
    read_npz,
    set_metadata,
    write_set,
)
from csr_ros.datasets.object_matching import ObjectMatchingSet
from csr_ros.datasets.probes import ProbeSet
from csr_ros.datasets.retrieval import RetrievalSet
from csr_ros.datasets.training_set import TrainingSet


class _Shot:
    def __init__(self, value: int, pose: AgentPose) -> None:
        self.rgb = np.full((8, 8, 3), value, np.uint8)
        self.pose = pose


class _Tiny(NpzSet):
    FORMAT = "csr_ros.test_tiny"
    VERSION = 3
    MEMBERS = (*FRAME_MEMBERS, "value")

    def check_stored_frames(self) -> None:
        self.check_frames(self.value, "tiny set: a value is not a stored frame")


def _write_tiny(path: Path, value: np.ndarray, version: int = 3) -> dict:
    store = FrameStore(90)
    for k in range(3):
        assert store.add(7, k, _Shot(40 * k, AgentPose(k, 0.0, 90.0, 0.0)), moved=k == 2) == k
    meta = set_metadata("csr_ros.test_tiny", version, [7], time.monotonic(), note="x")
    size = write_set(path, {**store.arrays(with_moved=False), "value": value}, meta)
    assert meta["file_bytes"] == size == path.stat().st_size
    return meta


def test_write_set_and_the_shared_reader_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "tiny.npz"
    _write_tiny(path, np.asarray([0, 2]))
    meta, arrays = read_npz(path, "csr_ros.test_tiny", 3, _Tiny.MEMBERS)
    assert meta["room_seeds"] == [7] and meta["note"] == "x" and "file_bytes" not in meta
    assert set(arrays) == set(_Tiny.MEMBERS)  # frame_moved left out, metadata popped
    np.testing.assert_array_equal(arrays["frame_pose"][:, 0], [0, 1, 2])
    tiny = _Tiny.load(path)
    assert isinstance(tiny, _Tiny) and tiny.meta == meta and len(tiny.frames) == 3
    assert abs(int(tiny.decode(2).astype(int).mean()) - 80) <= 2 and tiny.decode([0, 1]).shape == (2, 8, 8, 3)


def test_the_shared_reader_refuses_other_versions_kinds_and_missing_members(tmp_path: Path) -> None:
    old = tmp_path / "old.npz"
    _write_tiny(old, np.asarray([0]), version=2)
    with pytest.raises(DatasetError, match="version 2; this code reads version 3"):
        _Tiny.load(old)
    bad = tmp_path / "bad.npz"
    _write_tiny(bad, np.asarray([5]))
    with pytest.raises(DatasetError, match="tiny set: a value is not a stored frame"):
        _Tiny.load(bad)
    # Every set class reads through the same reader: a file of another kind is refused by name.
    for cls in (TrainingSet, RetrievalSet, ProbeSet, ObjectMatchingSet):
        with pytest.raises(DatasetError, match=f"holds 'csr_ros.test_tiny', expected {cls.FORMAT!r}"):
            cls.load(bad)
    with np.load(bad, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files if k != "value"}
    np.savez(tmp_path / "short.npz", **arrays)
    with pytest.raises(DatasetError, match=r"lacks members \['value'\]"):
        _Tiny.load(tmp_path / "short.npz")
    assert json.loads(arrays["metadata"].tobytes())["format"] == "csr_ros.test_tiny"


def test_frame_store_arrays() -> None:
    store = FrameStore()
    assert len(store) == 0 and store.arrays()["frame_pose"].shape == (0, 4)
    store.add_jpeg(3, 1, AgentPose(1.0, 2.0, 30.0, -10.0), b"\xff\xd8", moved=True)
    arrays = store.arrays()
    assert list(arrays) == [*FRAME_MEMBERS, "frame_moved"] and arrays["frame_moved"].tolist() == [True]
    assert arrays["frame_room"].dtype == np.int64 and arrays["frame_configuration"].dtype == np.int32
    np.testing.assert_array_equal(arrays["frame_pose"], [[1.0, 2.0, 30.0, -10.0]])
    np.testing.assert_array_equal(arrays["jpeg_offsets"], [0, 2])
