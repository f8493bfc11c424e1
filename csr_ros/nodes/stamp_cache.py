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


class FrameAssembler:
    """Gathers one message of each stream per stamp into a frame: the `required` streams, plus the `optional`
    ones when they come within `wait_s` of the frame's first required message.

    `add` and `flush` return the frames that are ready, each a dict stream -> message (optional streams
    missing when they did not come in time). While an optional stream has never delivered anything, frames do
    not wait for it after the first timeout: a camera without depth then costs no latency. Each stream holds
    at most `capacity` unassembled messages (the oldest are evicted and counted).
    """

    def __init__(
        self, capacity: int, required: tuple[str, ...], optional: tuple[str, ...] = (), wait_s: float = 0.5
    ) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        if not required or set(required) & set(optional):
            raise ValueError(f"need at least one required stream, disjoint from the optional ones: "
                             f"{required}, {optional}")  # fmt: skip
        if not wait_s >= 0:
            raise ValueError(f"wait_s must be >= 0, got {wait_s}")
        self.capacity = capacity
        self.required = tuple(required)
        self.optional = tuple(optional)
        self.wait_s = float(wait_s)
        self._frames: OrderedDict[int, dict[str, Any]] = OrderedDict()
        self._since: dict[int, float] = {}  # stamp -> when its required streams were all there
        self.seen = dict.fromkeys((*self.required, *self.optional), False)
        self.timed_out_once = False
        self.evicted = 0
        self.duplicates = 0

    def _waits_for(self, stream: str) -> bool:
        return self.seen[stream] or not self.timed_out_once

    def add(self, stream: str, stamp: int, message: Any, now: float) -> list[dict[str, Any]]:
        if stream not in self.seen:
            raise KeyError(f"unknown stream {stream!r}; streams are {tuple(self.seen)}")
        self.seen[stream] = True
        frame = self._frames.setdefault(stamp, {})
        self._frames.move_to_end(stamp)
        if stream in frame:
            self.duplicates += 1
        frame[stream] = message
        while len(self._frames) > self.capacity * max(1, len(self.seen)):
            old, _ = self._frames.popitem(last=False)
            self._since.pop(old, None)
            self.evicted += 1
        if stamp in self._frames and stamp not in self._since and all(s in frame for s in self.required):
            self._since[stamp] = now
        return self.flush(now)

    def flush(self, now: float) -> list[dict[str, Any]]:
        """Frames complete, or whose optional streams timed out; in stamp order."""
        ready = []
        for stamp in sorted(self._since):
            frame = self._frames[stamp]
            complete = all(s in frame for s in self.optional if self._waits_for(s))
            if complete or now - self._since[stamp] >= self.wait_s:
                if not complete:
                    self.timed_out_once = True
                ready.append(stamp)
        out = []
        for stamp in ready:
            del self._since[stamp]
            out.append(self._frames.pop(stamp))
        return out

    def waiting(self) -> int:
        return len(self._frames)
