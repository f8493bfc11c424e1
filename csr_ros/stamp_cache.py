"""Pair messages of two streams by header stamp in bounded memory (a stand-in for message_filters'
exact-time synchroniser, which is not available here). No ROS import: plain objects keyed by int stamps."""

from __future__ import annotations

from collections import OrderedDict
from typing import Any

__all__ = ["StampPairer"]


class StampPairer:
    """Holds at most `capacity` unpaired messages per stream; `add` returns (a, b) once both stamps met.

    When a stream's cache is full its oldest message is evicted and counted in `evicted` (it can never be
    paired any more: stamps only grow on a replayed or live stream). A second message with a stamp already
    waiting replaces the first and counts as a duplicate.
    """

    def __init__(self, capacity: int, streams: tuple[str, str] = ("a", "b")) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        self.streams = streams
        self._waiting: dict[str, OrderedDict[int, Any]] = {s: OrderedDict() for s in streams}
        self.evicted = {s: 0 for s in streams}
        self.duplicates = {s: 0 for s in streams}
        self.paired = 0

    def add(self, stream: str, stamp: int, message: Any) -> tuple[Any, Any] | None:
        if stream not in self._waiting:
            raise KeyError(f"unknown stream {stream!r}; streams are {self.streams}")
        other = self.streams[1] if stream == self.streams[0] else self.streams[0]
        mine, theirs = self._waiting[stream], self._waiting[other]
        if stamp in theirs:
            partner = theirs.pop(stamp)
            self.paired += 1
            return (message, partner) if stream == self.streams[0] else (partner, message)
        if stamp in mine:
            self.duplicates[stream] += 1
        mine[stamp] = message
        mine.move_to_end(stamp)
        while len(mine) > self.capacity:
            mine.popitem(last=False)
            self.evicted[stream] += 1
        return None

    def waiting(self, stream: str) -> int:
        return len(self._waiting[stream])

    def drop_older_than(self, stamp: int) -> int:
        """Forget waiting messages stamped before `stamp` (counted as evicted); returns how many."""
        dropped = 0
        for stream, waiting in self._waiting.items():
            for key in [k for k in waiting if k < stamp]:
                del waiting[key]
                self.evicted[stream] += 1
                dropped += 1
        return dropped
