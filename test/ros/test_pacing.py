"""InFlightWindow: the frames a paced source (bag_player, sim_robot) has out, retired by acknowledgements."""

from __future__ import annotations

import pytest

from csr_ros.nodes.pacing import InFlightWindow


def test_the_window_fills_and_an_acknowledgement_makes_room() -> None:
    window = InFlightWindow(2, timeout_s=10.0)
    window.sent(100, now=0.0)
    assert not window.full()
    window.sent(200, now=0.1)
    assert window.full() and len(window) == 2
    assert window.acknowledge(100, now=0.5) == 1
    assert not window.full() and window.pending == [200]


def test_an_acknowledgement_retires_every_earlier_frame() -> None:
    # A frame the pipeline skipped (zero boxes, NaNs) never gets an answer; the next answer retires it.
    window = InFlightWindow(3, timeout_s=10.0)
    for k, stamp in enumerate((10, 20, 30)):
        window.sent(stamp, now=float(k))
    assert window.acknowledge(20, now=3.0) == 2
    assert window.pending == [30] and window.acknowledged == 2


def test_foreign_and_repeated_stamps_change_nothing() -> None:
    window = InFlightWindow(2, timeout_s=10.0)
    window.sent(10, now=0.0)
    window.sent(10, now=0.1)
    assert len(window) == 1
    assert window.acknowledge(999, now=0.2) == 0  # another source's frame
    assert window.acknowledge(5, now=0.2) == 0
    assert window.pending == [10]
    assert window.acknowledge(10, now=0.3) == 1
    assert window.acknowledge(10, now=0.4) == 0  # a duplicate answer


def test_a_stalled_window_gives_up_after_the_timeout() -> None:
    window = InFlightWindow(2, timeout_s=5.0)
    window.sent(10, now=0.0)
    window.sent(20, now=1.0)
    assert window.give_up_if_stalled(now=4.9) == 0
    assert window.waited_s(now=4.9) == pytest.approx(4.9)
    assert window.give_up_if_stalled(now=5.0) == 2
    assert len(window) == 0 and window.given_up == 2 and window.acknowledged == 0


def test_the_timeout_counts_from_the_last_progress() -> None:
    window = InFlightWindow(2, timeout_s=5.0)
    window.sent(10, now=0.0)
    window.sent(20, now=0.0)
    window.acknowledge(10, now=4.0)
    # 20 was sent at 0 but the window moved at 4: it is not stalled until 9.
    assert window.give_up_if_stalled(now=8.0) == 0
    assert window.give_up_if_stalled(now=9.0) == 1
    window.sent(30, now=20.0)  # a frame sent long after the last progress waits its own timeout
    assert window.waited_s(now=21.0) == pytest.approx(1.0)


def test_bad_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="max_in_flight"):
        InFlightWindow(0, timeout_s=1.0)
    with pytest.raises(ValueError, match="timeout"):
        InFlightWindow(1, timeout_s=0.0)
