"""The graph_builder writes its snapshots off the executor (issue 20): the graph is copied, the journal so far
becomes the previous segment, frames go on to a new journal, and the previous segment is removed only once the
new snapshot is in place. A kill at any point leaves a snapshot and segments that a restart replays in order,
so every published update is there."""

from __future__ import annotations

import signal
from pathlib import Path

from csr_ros.core.journal import SlotAutosave, read_journal
from test.ros.test_graph_builder_hardening import _autosaving, _call, _frame, _peer_topics, _start_builder
from test.ros.test_nodes_bad_input import _local_graph, _step
from test.ros_helpers import processes, ros_peer


def test_rotate_keeps_the_covered_segment_until_the_snapshot_is_in_place(tmp_path: Path) -> None:
    autosave = SlotAutosave(tmp_path / "s.walkthrough.npz")
    assert autosave.previous.name == "s.walkthrough.previous.journal"
    autosave.record(b"a")
    autosave.record(b"b")
    autosave.rotate()  # the graph was copied: a and b are the previous segment
    assert read_journal(autosave.previous, 10)[0] == [b"a", b"b"] and autosave.journal.size == 0
    autosave.record(b"c")  # a frame while the snapshot is being written
    autosave.rotate()  # a second snapshot before the first one is in place: the segment stays
    assert read_journal(autosave.previous, 10)[0] == [b"a", b"b"]
    autosave.record(b"d")
    autosave.snapshot.write_bytes(b"snapshot")  # (renamed into place)
    autosave.snapshotted(covers_journal=False)
    assert not autosave.previous.exists()
    assert read_journal(autosave.journal.path, 10)[0] == [b"c", b"d"]
    autosave.snapshotted()  # a snapshot written while nothing was appended covers the journal too
    assert not autosave.journal.path.exists() and autosave.snapshot_bytes == len(b"snapshot")


def _records(path: Path, steps: range) -> None:
    from csr_ros.nodes.graph_conversions import journal_record

    autosave = SlotAutosave(path)
    for index in steps:
        autosave.record(journal_record(_step(100 * (index + 1), index), _local_graph(100 * (index + 1), 3)))
    autosave.journal.close()


def test_a_kill_while_a_snapshot_is_written_loses_nothing(ros_env: dict[str, str], tmp_path: Path) -> None:
    from csr_msgs.srv import GetSceneGraph

    autosave, command = _autosaving(tmp_path)
    # Killed after the copy, before the rename: the old snapshot (none here), the previous segment (steps
    # 0-2) and the new journal (steps 3-4); and a journal record of step 2 again, replayed as applied.
    snapshot = autosave / "bad-input.walkthrough.npz"
    autosave.mkdir()
    _records(snapshot, range(3))
    SlotAutosave(snapshot).rotate()
    _records(snapshot, range(2, 5))
    with processes(ros_env, tmp_path) as start:
        builder = _start_builder(start, "graph_builder", command)
        builder.wait_for_log(r"resumed \('bad-input', 0\): revision 5, up to step 4, 0 steps without")
        # Every frame ends the phase, so a snapshot is written in the writer thread after each one (or
        # left to the next one while one is in flight) while frames keep coming; then a SIGKILL.
        with ros_peer(ros_env) as peer:
            local_pub, step_pub, updates = _peer_topics(peer)
            for index in range(5, 45):
                _frame(local_pub, step_pub, 100 * (index + 1), index, end=True)
            assert peer.spin_until(lambda: len(updates) >= 40), builder.log()
            assert peer.spin_until(snapshot.is_file), builder.log()  # one was written in the writer thread
        builder.proc.send_signal(signal.SIGKILL)
        builder.proc.wait()
        assert "failed" not in builder.log(), builder.log()
        again = _start_builder(start, "graph_builder_2", command)
        again.wait_for_log(r"resumed \('bad-input', 0\): revision 45, up to step 44")
        with ros_peer(ros_env) as peer:
            answer = _call(peer, GetSceneGraph, "csr/get_scene_graph", episode_id="bad-input", phase=0)
            assert answer.success and answer.scene_graph.revision == 45
            assert list(answer.steps_never_seen) == [] and list(answer.steps_without_features) == []
        assert again.stop() == 0
    log = again.log()
    assert "Traceback" not in log and "refused (" not in log and "failed" not in log, log
    assert sorted(p.name for p in autosave.iterdir()) == ["bad-input.walkthrough.npz"]  # snapshots only
