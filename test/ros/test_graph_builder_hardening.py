"""A hostile peer on the domain against the real graph_builder process (issue 20, rows 3-7 and 10-13): every
refused message or call gets one log line naming its cause, the node keeps answering, and the saved maps and
autosaves are unchanged; steps it never saw are recorded."""

from __future__ import annotations

import hashlib
import os
import re
import signal
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from test.ros.test_nodes_bad_input import _local_graph, _step
from test.ros_helpers import RELIABLE, node_command, processes, ros_peer


def _call(peer: Any, srv_type: Any, name: str, resend: bool = False, **fields: Any) -> Any:
    """One service call, answered within 60 s. With resend (read-only services only), the request goes out
    again every 15 s until one is answered: a server that has just started can be ready to take requests
    before it has matched the client's response reader, and DDS drops that first response."""
    client = peer.create_client(srv_type, name)
    assert peer.spin_until(client.service_is_ready, timeout=30), f"{name} not offered"
    sends = 4 if resend else 1
    futures: list[Any] = []
    for _ in range(sends):
        futures.append(client.call_async(srv_type.Request(**fields)))
        if peer.spin_until(lambda: any(f.done() for f in futures), timeout=60 / sends):
            return next(f for f in futures if f.done()).result()
    raise AssertionError(f"{name}: no answer")


def _peer_topics(peer: Any) -> tuple[Any, Any, list]:
    from csr_msgs.msg import AgentStep, GraphUpdate, LocalGraph

    updates: list = []
    sub = peer.create_subscription(GraphUpdate, "csr/graph_updates", updates.append, RELIABLE)
    local_pub = peer.create_publisher(LocalGraph, "csr/local_graph", RELIABLE)
    step_pub = peer.create_publisher(AgentStep, "agent/step", RELIABLE)
    assert peer.wait_connected(local_pub, step_pub, sub)
    return local_pub, step_pub, updates


def _digests(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}  # fmt: skip


def _autosaving(tmp_path: Path) -> tuple[Path, list[str]]:
    """(autosave dir, graph_builder command autosaving there)."""
    autosave = tmp_path / "autosave"
    return autosave, node_command("graph_builder", f"autosave_dir:={autosave}", "pair_timeout_s:=1.0")


def _start_builder(start: Any, name: str, command: list[str]) -> Any:
    builder = start(name, command)
    builder.wait_for_log(r"-> csr/graph_updates")
    return builder


def _frame(local_pub: Any, step_pub: Any, stamp: int, index: int, n: int = 3, end: bool = False) -> None:
    local_pub.publish(_local_graph(stamp, n))
    step_pub.publish(_step(stamp, index, end))


def test_bad_stamps_duplicate_stamps_and_step_jumps_are_refused_and_never_saved(
    ros_env: dict[str, str], tmp_path: Path
) -> None:
    from csr_msgs.srv import GetSceneGraph

    autosave, command = _autosaving(tmp_path)
    with processes(ros_env, tmp_path) as start:
        builder = _start_builder(start, "graph_builder", command)
        with ros_peer(ros_env) as peer:
            local_pub, step_pub, updates = _peer_topics(peer)
            _frame(local_pub, step_pub, 100, 0)
            assert peer.spin_until(lambda: len(updates) >= 1), builder.log()
            saved = _digests(autosave)
            # Row 3: a negative stamp on both messages.
            bad_local, bad_step = _local_graph(200, 3), _step(200, 1)
            bad_local.header.stamp.sec = bad_step.header.stamp.sec = -1
            local_pub.publish(bad_local)
            step_pub.publish(bad_step)
            # Row 6: a step index far beyond the last step.
            step_pub.publish(_step(300, 4294967295))
            # Row 5: two local graphs with one stamp; the second is refused, the first is applied.
            local_pub.publish(_local_graph(400, 3))
            local_pub.publish(_local_graph(400, 2))
            assert peer.spin_until(lambda: builder.log().count("refused (") >= 4), builder.log()
            assert _digests(autosave) == saved  # nothing refused reached the autosave
            answer = _call(peer, GetSceneGraph, "csr/get_scene_graph", episode_id="bad-input", phase=0)
            assert answer.success and answer.scene_graph.header.stamp.sec >= 0
            step_pub.publish(_step(400, 1))
            _frame(local_pub, step_pub, 500, 2)
            # A far jump twice in a row is the trajectory really being there: the second is taken.
            _frame(local_pub, step_pub, 600, 2000)
            _frame(local_pub, step_pub, 700, 2001, end=True)
            assert peer.spin_until(lambda: len(updates) >= 4), builder.log()
            answer = _call(peer, GetSceneGraph, "csr/get_scene_graph", episode_id="bad-input", phase=0)
            assert list(answer.steps_never_seen) == [3, 2000]
        assert [u.step_index for u in updates] == [0, 1, 2, 2001]
        assert len(updates[1].assignment) == 3  # the first local graph of stamp 400, not the second
        assert builder.stop() == 0
    log = builder.log()
    for cause in ("stamp", "step_jump", "duplicate_stamp"):
        assert re.search(rf"refused \({cause}\)", log), log
    assert log.count("refused (stamp)") == 2, log  # the local graph and the step: one line each
    assert re.search(r"5 refused \(1 duplicate_stamp, 2 stamp, 2 step_jump\)", log), log
    assert "Traceback" not in log
    # The autosave holds no refused message: a restart resumes at step 2 and answers.
    with processes(ros_env, tmp_path) as start:
        again = start("graph_builder_2", command)
        again.wait_for_log(r"resumed \('bad-input', 0\): revision 4, up to step 2001")
        with ros_peer(ros_env) as peer:
            answer = _call(peer, GetSceneGraph, "csr/get_scene_graph", episode_id="bad-input", phase=0)
            assert answer.success and answer.scene_graph.revision == 4
        assert again.stop() == 0


def _map_file(path: Path, stamp_ns: int, episode: str = "crafted") -> None:
    from csr_ros.core.local_graph import LocalGraph
    from csr_ros.core.phase_map import PhaseMap, save_phase_map
    from csr_ros.core.types import AgentPose

    rng = np.random.default_rng(0)
    local = LocalGraph([[0, 0, 10, 10], [5, 5, 20, 20]], rng.normal(size=(2, 8)), rng.normal(size=(2, 8)),
                       rng.normal(size=(2, 4)), 0)  # fmt: skip
    phase_map = PhaseMap.create(0)
    phase_map.add_frame(local, AgentPose(1.0, 1.0, 0.0, 0.0), step=0)
    save_phase_map(path, phase_map, {"episode_id": episode, "stamp_ns": stamp_ns})


def _peak_rss_bytes(pid: int) -> int:
    status = Path(f"/proc/{pid}/status").read_text()
    return int(re.search(r"VmHWM:\s+(\d+) kB", status).group(1)) * 1024


def _zip_bomb(path: Path, megabytes: int) -> None:
    """A graph file of ours with one more member that inflates to `megabytes` MB of zeros."""
    _map_file(path, 5)
    header = np.lib.format.header_data_from_array_1_0(np.zeros(0, np.uint8))
    header["shape"] = (megabytes * 1024 * 1024,)
    with zipfile.ZipFile(path, "a", zipfile.ZIP_DEFLATED) as archive, archive.open("scene/x.npy", "w") as out:
        np.lib.format.write_array_header_1_0(out, header)
        chunk = bytes(1024 * 1024)
        for _ in range(megabytes):
            out.write(chunk)


def test_save_and_load_are_confined_to_map_dir(ros_env: dict[str, str], tmp_path: Path) -> None:
    from csr_msgs.srv import GetSceneGraph, LoadSceneGraph, SaveSceneGraph

    maps, outside = tmp_path / "maps", tmp_path / "outside"
    maps.mkdir()
    outside.mkdir()
    (outside / "x.npz").write_bytes(b"precious")
    (maps / "notes.npz").write_text("not a graph")
    (maps / "escape.npz").symlink_to(outside / "x.npz")
    _map_file(maps / "readonly.npz", 5)
    (maps / "readonly.npz").chmod(0o444)
    _map_file(maps / "hostile.npz", -1)  # row 4: valid when saved, hostile when loaded
    _zip_bomb(maps / "bomb.npz", 64)  # row 10, with max_map_mb 16
    _map_file(outside / "elsewhere.npz", 5)
    (maps / ".orphan.npz.123.tmp").write_bytes(b"left by a kill")  # row 13
    command = node_command("graph_builder", f"map_dir:={maps}", "max_map_mb:=16", "pair_timeout_s:=1.0")
    with processes(ros_env, tmp_path) as start:
        builder = _start_builder(start, "graph_builder", command)
        assert not (maps / ".orphan.npz.123.tmp").exists()
        before = {**_digests(maps), **{"outside/" + k: v for k, v in _digests(outside).items()}}
        with ros_peer(ros_env) as peer:
            local_pub, step_pub, updates = _peer_topics(peer)
            _frame(local_pub, step_pub, 100, 0, end=True)
            assert peer.spin_until(lambda: len(updates) >= 1), builder.log()

            def save(name: str) -> Any:
                return _call(peer, SaveSceneGraph, "csr/save_scene_graph", episode_id="bad-input", path=name)

            def load(name: str) -> Any:
                return _call(peer, LoadSceneGraph, "csr/load_scene_graph", episode_id="loaded", path=name)

            # Row 11: no path leaves map_dir, nothing that is not a writable graph file of ours is replaced.
            for name in ("../outside/x.npz", str(outside / "y.npz"), "sub/x", "..", ".hidden", "escape",
                         "notes", "readonly", "/dev/null"):  # fmt: skip
                answer = save(name)
                assert not answer.success, name
            good = save("kept")
            assert good.success and Path(good.path) == (maps / "kept.npz").resolve()
            assert (os.stat(maps / "kept.npz").st_mode & 0o777) == 0o600
            assert save("kept").success  # our own graph file may be replaced
            # Row 12: one answer for a missing name and for anything there that is not a graph of ours.
            messages = {name: load(name).message for name in ("missing", "notes", "escape", "../outside/x")}
            assert messages["missing"] == "no such map: 'missing'"
            assert messages["notes"] == "no such map: 'notes'"
            assert messages["escape"] == "no such map: 'escape'"
            assert "refused" in messages["../outside/x"]
            for name, cause in (("hostile", "stamp_ns must be"), ("bomb", "over the limit")):
                answer = load(name)
                assert not answer.success and cause in answer.message, answer.message
            assert _peak_rss_bytes(builder.proc.pid) < 1.5e9  # the bomb was never inflated
            get = _call(peer, GetSceneGraph, "csr/get_scene_graph", episode_id="loaded", phase=0)
            assert not get.success  # nothing was loaded
            assert load("kept").success
            get = _call(peer, GetSceneGraph, "csr/get_scene_graph", episode_id="loaded", phase=0)
            assert get.success and get.scene_graph.revision == 1
        assert builder.stop() == 0
    after = {**_digests(maps), **{"outside/" + k: v for k, v in _digests(outside).items()}}
    assert {k: v for k, v in after.items() if k != "kept.npz"} == before
    assert sorted(p.name for p in outside.iterdir()) == ["elsewhere.npz", "x.npz"]
    log = builder.log()
    assert "Traceback" not in log
    assert re.search(r"refused \(save\).*\n", log) and re.search(r"refused \(load\)", log)


def test_without_map_dir_there_are_no_save_and_load_services(ros_env: dict[str, str], tmp_path: Path) -> None:
    with processes(ros_env, tmp_path) as start:
        builder = start("graph_builder", node_command("graph_builder"))
        builder.wait_for_log(r"-> csr/graph_updates.*maps off")
        with ros_peer(ros_env) as peer:
            assert peer.spin_until(lambda: "/csr/get_scene_graph" in dict(peer.get_service_names_and_types()))
            names = dict(peer.get_service_names_and_types())
            assert "/csr/save_scene_graph" not in names and "/csr/load_scene_graph" not in names
        assert builder.stop() == 0


def test_killed_builder_resumes_from_its_journal_and_records_the_gap(
    ros_env: dict[str, str], tmp_path: Path
) -> None:
    from csr_msgs.srv import GetSceneGraph

    from csr_ros.core.phase_map import load_phase_map

    autosave, command = _autosaving(tmp_path)
    # Rows 7 and 13: episode ids that a lossy file name would merge, and one of 300 characters.
    episodes = ["a/b", "a_b", "", "ü", "x" * 300]
    with processes(ros_env, tmp_path) as start:
        builder = _start_builder(start, "graph_builder", command)
        with ros_peer(ros_env) as peer:
            local_pub, step_pub, updates = _peer_topics(peer)
            for k, episode in enumerate(episodes):
                for index in range(k + 1):
                    step = _step(1000 * k + index + 1, index)
                    step.episode_id = episode
                    local_pub.publish(_local_graph(1000 * k + index + 1, 2))
                    step_pub.publish(step)
            total = sum(range(1, len(episodes) + 1))
            assert peer.spin_until(lambda: len(updates) >= total), builder.log()
        builder.proc.send_signal(signal.SIGKILL)  # no snapshot yet: all of it is in the journals
        builder.proc.wait()
        assert not list(autosave.rglob("*.npz")) and len(list(autosave.rglob("*.journal"))) == len(episodes)
        (autosave / ".a_b.walkthrough.npz.x1.tmp").write_bytes(b"x" * 1000)
        _map_file(autosave / "evil.walkthrough.npz", -1, "evil")  # an autosave replaced by a hostile one
        evil = (autosave / "evil.walkthrough.npz").read_bytes()
        again = _start_builder(start, "graph_builder_2", command)
        assert not list(autosave.rglob("*.tmp"))
        assert re.search(r"cannot resume from .*evil.walkthrough.npz: .*stamp_ns must be", again.log())
        with ros_peer(ros_env) as peer:
            for k, episode in enumerate(episodes):
                if episode == "":
                    continue  # '' asks for the latest episode; the file is checked below
                answer = _call(peer, GetSceneGraph, "csr/get_scene_graph", episode_id=episode, phase=0)
                assert answer.success and answer.scene_graph.episode_id == episode
                assert answer.scene_graph.revision == k + 1, (episode, answer.scene_graph.revision)
            # Part 5: steps 1-4 of 'a/b' never arrive (sent while it was down), step 5 comes without features.
            local_pub, step_pub, updates = _peer_topics(peer)
            step = _step(9000, 5, end=True)
            step.episode_id = "a/b"
            step_pub.publish(step)
            assert again.wait_for_log(r"steps 1-4 never seen \(4 missing", timeout=30)
            assert peer.spin_until(lambda: "ended at step 5" in again.log()), again.log()
            answer = _call(peer, GetSceneGraph, "csr/get_scene_graph", episode_id="a/b", phase=0)
            assert list(answer.steps_never_seen) == [1, 4] and list(answer.steps_without_features) == [5, 5]
            assert again.wait_for_log(r"4 steps never seen", timeout=1)
        assert again.stop() == 0
    phase_map, info = load_phase_map(next(autosave.glob("a~2Fb.walkthrough.npz")))
    assert info["episode_id"] == "a/b" and phase_map.last_step == 5
    assert phase_map.steps_never_seen == [[1, 4]] and phase_map.steps_without_features == [[5, 5]]
    assert not list(autosave.rglob("*.journal"))  # a clean stop leaves snapshots only
    assert (autosave / "evil.walkthrough.npz").read_bytes() == evil  # left as it is, never served
    (autosave / "evil.walkthrough.npz").unlink()
    saved = {load_phase_map(p)[1]["episode_id"]: load_phase_map(p)[0] for p in autosave.rglob("*.npz")}
    assert sorted(saved) == sorted(episodes)
    assert [saved[e].scene_graph.revision for e in episodes] == [1, 2, 3, 4, 5]
    assert "Traceback" not in again.log()
