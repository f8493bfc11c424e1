"""Pacing a frame source by its slowest consumer: at most N frames in flight (no ROS import).

A replayed bag or a simulator can wait for the pipeline, a camera cannot. `InFlightWindow` keeps the stamps
of the frames sent and not yet acknowledged (a downstream message with the same header stamp). The pipeline
keeps frame order, so an acknowledgement of frame s also retires every frame sent before s: those were
handled or dropped (a skipped frame produces no output, and must not stall the source). When nothing is
retired for `timeout_s`, the window gives up on the frames in it, so a dead consumer slows the source down
instead of stopping it.
"""

from __future__ import annotations

import bisect


class InFlightWindow:
    """Stamps of the frames sent and not yet acknowledged, oldest first."""

    def __init__(self, max_in_flight: int, timeout_s: float) -> None:
        if max_in_flight < 1:
            raise ValueError(f"max_in_flight must be >= 1, got {max_in_flight}")
        if not timeout_s > 0:
            raise ValueError(f"the pacing timeout must be > 0 s, got {timeout_s}")
        self.max_in_flight = max_in_flight
        self.timeout_s = timeout_s
        self.pending: list[int] = []  # sorted stamps (ns)
        self._sent_at: dict[int, float] = {}
        self._last_retired_at = float("-inf")
        self.acknowledged = 0  # frames retired by an acknowledgement (directly or by a later one)
        self.given_up = 0  # frames retired by the timeout

    def __len__(self) -> int:
        return len(self.pending)

    def sent(self, stamp_ns: int, now: float) -> None:
        """Frame `stamp_ns` went out at monotonic time `now`."""
        if stamp_ns in self._sent_at:
            return
        bisect.insort(self.pending, stamp_ns)
        self._sent_at[stamp_ns] = now

    def acknowledge(self, stamp_ns: int, now: float) -> int:
        """A consumer finished frame `stamp_ns`; returns how many frames that retired (0 for a stamp this
        window does not hold, e.g. another source's frame)."""
        if stamp_ns not in self._sent_at:
            return 0
        k = bisect.bisect_right(self.pending, stamp_ns)
        self._retire(k, now)
        self.acknowledged += k
        return k

    def full(self) -> bool:
        return len(self.pending) >= self.max_in_flight

    def waited_s(self, now: float) -> float:
        """How long the window has gone without progress: since the later of the last retirement and the
        oldest pending frame's send."""
        if not self.pending:
            return 0.0
        return now - max(self._last_retired_at, self._sent_at[self.pending[0]])

    def give_up_if_stalled(self, now: float) -> int:
        """After `timeout_s` without progress, retire every pending frame; returns how many."""
        if not self.pending or self.waited_s(now) < self.timeout_s:
            return 0
        k = len(self.pending)
        self._retire(k, now)
        self.given_up += k
        return k

    def _retire(self, k: int, now: float) -> None:
        for stamp in self.pending[:k]:
            del self._sent_at[stamp]
        del self.pending[:k]
        if k:
            self._last_retired_at = now
