"""The graph_builder's files without ROS: map names confined to map_dir, injective autosave names, the
journal's framing, and loading bounded before anything is inflated (issue 20)."""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
import pytest

from csr_ros.core.journal import Journal, SlotAutosave, read_journal
from csr_ros.core.map_store import MapNameError, MapStore, NoSuchMapError, encode_id, slot_path
from csr_ros.core.persistence import GraphFileError, check_archive
from csr_ros.core.phase_map import PhaseMap, load_phase_map, save_phase_map
from csr_ros.core.types import AgentPose


def test_episode_ids_never_share_a_file_and_long_ids_fit(tmp_path: Path) -> None:
    ids = ["a/b", "a_b", "", "ü", "~", "~7E", ".", "..", "a.b", "x" * 300, "x" * 301, "ü" * 300]
    paths = [slot_path(tmp_path, i, 0) for i in ids]
    assert len(set(paths)) == len(ids)
    for path in paths:
        assert path.is_relative_to(tmp_path) and ".." not in path.relative_to(tmp_path).parts
        assert all(len(part.encode()) <= 255 for part in path.parts)
    assert slot_path(tmp_path, "room200000", 1).name == "room200000.unshuffle.npz"  # plain ids: same name
    assert encode_id("a/b") == "a~2Fb" and encode_id("") == "~"


def _phase_map() -> PhaseMap:
    phase_map = PhaseMap.create(0)
    phase_map.add_frame(None, AgentPose(1.0, 1.0, 0.0, 0.0), step=0)
    phase_map.add_frame(None, AgentPose(1.0, 1.0, 90.0, 0.0), step=4)
    return phase_map


def test_map_names_stay_inside_map_dir(tmp_path: Path) -> None:
    store = MapStore(tmp_path / "maps")
    for name in ("", "../x", "a/b", "/etc/passwd", ".hidden", "..", "a\\b", "x" * 201, "nul\0"):
        with pytest.raises(MapNameError):
            store.path(name)
    path = store.save("kept", _phase_map(), {"episode_id": "e", "stamp_ns": 3})
    assert path == store.root / "kept.npz" and path.stat().st_mode & 0o777 == 0o600
    assert (store.root.stat().st_mode & 0o777) == 0o700
    phase_map, info = store.load("kept.npz")
    assert phase_map.steps_never_seen == [[1, 3]] and phase_map.steps_without_features == [[0, 0], [4, 4]]
    (store.root / "text.npz").write_text("mine")
    with pytest.raises(MapNameError):
        store.save("text", _phase_map(), {})
    assert (store.root / "text.npz").read_text() == "mine"
    for name in ("missing", "text"):
        with pytest.raises(NoSuchMapError, match=f"^no such map: '{name}'$"):
            store.load(name)


def test_hostile_trajectory_info_and_zip_bombs_are_refused(tmp_path: Path) -> None:
    for field, value in (("stamp_ns", -1), ("last_step", 2**40), ("frames", -3), ("episode_id", 5),
                         ("steps_never_seen", [[3, 1]])):  # fmt: skip
        path = tmp_path / "hostile.npz"
        phase_map = _phase_map()
        if hasattr(phase_map, field):
            setattr(phase_map, field, value)
        save_phase_map(path, phase_map, {field: value})
        with pytest.raises(GraphFileError):
            load_phase_map(path)
    bomb = tmp_path / "bomb.npz"
    with zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as archive:
        archive.writestr("scene/x.npy", bytes(8 * 1024 * 1024))
    with pytest.raises(GraphFileError, match="over the limit"):
        check_archive(bomb, 1024 * 1024)
    lying = tmp_path / "lying.npz"  # a small member whose header declares a huge array
    header = np.lib.format.header_data_from_array_1_0(np.zeros(0, np.float64))
    header["shape"] = (10**12,)
    with zipfile.ZipFile(lying, "w") as archive, archive.open("x.npy", "w") as out:
        np.lib.format.write_array_header_1_0(out, header)
    with pytest.raises(GraphFileError, match="declares more data"):
        check_archive(lying)


def test_a_journal_cut_short_keeps_its_good_records(tmp_path: Path) -> None:
    journal = Journal(tmp_path / "j.journal")
    for k in range(3):
        journal.append(bytes([k]) * 100)
    journal.close()
    with open(journal.path, "ab") as handle:
        handle.write(b"CSRJ\x10\x00")  # a kill in the middle of a record header
    records, stopped = read_journal(journal.path, 1000)
    assert records == [bytes([k]) * 100 for k in range(3)] and "cut short" in stopped
    assert read_journal(journal.path, 1000) == (records, None)  # the bad tail was cut off
    autosave = SlotAutosave(tmp_path / "s.walkthrough.npz")
    assert autosave.journal.path.name == "s.walkthrough.journal"
    assert not autosave.record(b"x" * 1000)  # far below the 1 MiB minimum: no snapshot due
