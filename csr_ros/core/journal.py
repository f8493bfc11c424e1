"""The graph_builder's autosave: per (episode, phase) a snapshot (a graph file) plus an append-only journal.

Every applied frame appends one record (its input messages, a few hundred kB at most) to the journal and
flushes it before the frame's update is published, so what a subscriber has seen survives a SIGKILL (the
kernel has the bytes; `fsync` makes it survive a power loss too, at a cost). When the journal has grown as
big as the snapshot (`ratio`), or at least `MIN_JOURNAL_BYTES`, the snapshot is rewritten atomically and the
journal removed: the cost per frame stays that of one record plus an amortised share of snapshots that is
constant, where rewriting the whole graph every frame grows with the map. A restart loads the snapshot, then
replays the journal's records after its last step.

The graph_builder copies the graph's arrays on its executor and writes the snapshot in a worker thread
(`SlotAutosave.rotate`): meanwhile frames go to a new journal segment, and the previous segment is removed
only once the new snapshot has been renamed into place; a restart replays the previous segment, then the
journal.

A record is `CSRJ`, its length and its CRC-32 (little-endian uint32s), then the payload. Reading stops at the
first incomplete or corrupt record (a write cut short by a kill), and `read_journal` says so.
"""

from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path
from typing import IO

MAGIC = b"CSRJ"
_HEAD = struct.Struct("<4sII")
MIN_JOURNAL_BYTES = 1024 * 1024
JOURNAL_SUFFIX = ".journal"
PREVIOUS_SUFFIX = ".previous" + JOURNAL_SUFFIX  # the segment a snapshot being written covers


class Journal:
    """An append-only file of records, opened on the first append."""

    def __init__(self, path: Path, fsync: bool = False) -> None:
        self.path = path
        self.fsync = fsync
        self.size = path.stat().st_size if path.is_file() else 0
        self._file: IO[bytes] | None = None

    def append(self, payload: bytes) -> None:
        if self._file is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "ab")  # noqa: SIM115 - kept open across appends, closed in close()
        self._file.write(_HEAD.pack(MAGIC, len(payload), zlib.crc32(payload)) + payload)
        self._file.flush()
        if self.fsync:
            os.fsync(self._file.fileno())
        self.size += _HEAD.size + len(payload)

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def remove(self) -> None:
        self.close()
        self.path.unlink(missing_ok=True)
        self.size = 0


def read_journal(path: Path, max_record_bytes: int) -> tuple[list[bytes], str | None]:
    """The records of a journal up to the first bad one, and why reading stopped early (None: a clean end).
    A bad tail is cut off the file, so the next append follows the last good record."""
    records: list[bytes] = []
    reason = None
    with open(path, "r+b") as handle:
        good = 0
        while head := handle.read(_HEAD.size):
            if len(head) < _HEAD.size:
                reason = "a record header cut short"
                break
            magic, length, crc = _HEAD.unpack(head)
            if magic != MAGIC or length > max_record_bytes:
                reason = f"a bad record header at byte {good}"
                break
            payload = handle.read(length)
            if len(payload) < length or zlib.crc32(payload) != crc:
                reason = f"a record cut short or corrupt at byte {good}"
                break
            records.append(payload)
            good = handle.tell()
        if reason is not None:
            handle.truncate(good)
    return records, reason


class SlotAutosave:
    """One slot's snapshot file and journal, and when the snapshot is due."""

    def __init__(self, snapshot: Path, ratio: float = 1.0, fsync: bool = False) -> None:
        self.snapshot = snapshot
        self.journal = Journal(snapshot.with_suffix(JOURNAL_SUFFIX), fsync)
        self.previous = snapshot.with_suffix(PREVIOUS_SUFFIX)
        self.ratio = ratio
        self.snapshot_bytes = snapshot.stat().st_size if snapshot.is_file() else 0

    def record(self, payload: bytes) -> bool:
        """Append one frame's record; True when a snapshot is due."""
        self.journal.append(payload)
        return self.journal.size >= max(self.ratio * self.snapshot_bytes, MIN_JOURNAL_BYTES)

    def rotate(self) -> None:
        """Called when the graph is copied for a snapshot that is written later (in another thread): the
        journal so far becomes the previous segment, which the snapshot covers, and the frames from now on
        go to a new journal. A previous segment still there (its snapshot failed) stays: the journal then
        goes on, and the next snapshot covers both. A restart replays the previous segment, then the
        journal, each record after the snapshot's last step."""
        if self.previous.exists():
            return
        self.journal.close()
        if self.journal.path.exists():
            os.replace(self.journal.path, self.previous)
        self.journal.size = 0

    def snapshotted(self, covers_journal: bool = True) -> None:
        """The snapshot was just written and renamed into place: the previous segment is no longer needed,
        and neither is the journal when `covers_journal` (nothing was appended since the graph was copied).
        Only now is anything of the journal removed."""
        self.snapshot_bytes = self.snapshot.stat().st_size
        self.previous.unlink(missing_ok=True)
        if covers_journal:
            self.journal.remove()
