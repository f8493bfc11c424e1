"""map_markers in a real process (issue 21, part 4): a walkthrough and an unshuffle SceneGraph and a
ChangeReport in, a MarkerArray in frame `map` out, with a shape per node at its position, the moved pair red
with an arrow; csr_echo, joining late, records it into an mcap the offline renderer reads back. Hostile
graphs (NaN and infinite positions, repeated ids, ids beyond int32, a bad phase, 5000 nodes) and a hostile
report (ids beyond int32, NaN positions, repeated pairs) leave it running."""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any

from test.ros.hardening_helpers import assert_alive, header, node_with_peer
from test.ros_helpers import RELIABLE, processes

WALK = [(1.0, 1.0, 0.5), (3.0, 1.0, 0.4), (2.0, 4.0, 0.9)]
UNSHUFFLE = [(1.0, 1.0, 0.5), (3.5, 3.0, 0.4)]


def scene_graph(
    episode: str, phase: int, points: list, ids: list | None = None, stamp_ns: int = 1_000
) -> Any:
    from csr_msgs.msg import SceneEdge, SceneGraph, SceneNode
    from geometry_msgs.msg import Point

    nodes = [
        SceneNode(id=i, position=Point(x=x, y=y, z=z), extent=0.3, position_valid=True)
        for i, (x, y, z) in zip(ids or range(len(points)), points, strict=True)
    ]
    edges = [SceneEdge(source_id=0, target_id=1)] if len(points) > 1 else []
    return SceneGraph(header=header(stamp_ns, ""), episode_id=episode, phase=phase, nodes=nodes, edges=edges)


def change_report(episode: str) -> Any:
    from csr_msgs.msg import ChangeReport, MatchedObject
    from geometry_msgs.msg import Point

    moved = MatchedObject(walkthrough_node_id=1, unshuffle_node_id=1, moved=True, positions_valid=True,
                          walkthrough_position=Point(x=3.0, y=1.0, z=0.4),
                          unshuffle_position=Point(x=3.5, y=3.0, z=0.4))  # fmt: skip
    still = MatchedObject(walkthrough_node_id=0, unshuffle_node_id=0, moved=False)
    return ChangeReport(header=header(2_000, ""), episode_id=episode, matches=[still, moved])


def viewer_state(arrays: list) -> dict:
    from csr_ros.viz.markers import apply_markers, spec_from_marker

    shown: dict = {}
    for array in arrays:
        apply_markers(shown, [spec_from_marker(m) for m in array.markers])
    return shown


def has_arrow(arrays: list) -> bool:
    return any(m.ns == "moved/arrows" for a in arrays for m in a.markers)


def test_map_markers_shows_the_graphs_and_the_moved_object(ros_env: dict[str, str], tmp_path: Path) -> None:
    from csr_msgs.msg import ChangeReport, SceneGraph
    from visualization_msgs.msg import Marker, MarkerArray

    from csr_ros.viz.marker_render import markers_of_recording, render_markers

    publish = [(SceneGraph, "csr/scene_graph"), (ChangeReport, "csr/changes")]
    listen = (MarkerArray, "csr/markers", RELIABLE)
    with node_with_peer(ros_env, tmp_path, "map_markers", ["period_s:=0.2"], publish, listen) as connected:
        proc, peer, got, (graph_pub, report_pub) = connected
        graph_pub.publish(scene_graph("ep", 0, WALK))
        graph_pub.publish(scene_graph("ep", 1, UNSHUFFLE))
        report_pub.publish(change_report("ep"))
        assert peer.spin_until(lambda: has_arrow(got), 60.0), proc.log()
        peer.spin_until(lambda: False, 1.0)  # nothing more comes: no new graph or report
        # A recorder that joins late gets the arrays all the same (snapshot QoS keeps the last 4).
        assert len(got) <= 4
        rec = tmp_path / "rec"
        with processes(ros_env, tmp_path) as start:
            command = [sys.executable, "-m", "csr_ros.tools.echo", "/csr/markers", "--record", str(rec),
                       "--quiet", "--count", str(len(got)), "--timeout", "120"]  # fmt: skip
            echo = start("echo", command)
            assert echo.wait(180.0) == 0, echo.log()
        assert got[0].markers[0].action == Marker.DELETEALL  # the first array clears the viewer
        assert {m.header.frame_id for a in got for m in a.markers} == {"map"}
        shown = viewer_state(got)
        cubes = {k[1]: v for k, v in shown.items() if k[0] == "walkthrough/nodes"}
        spheres = {k[1]: v for k, v in shown.items() if k[0] == "unshuffle/nodes"}
        assert {i: m.position for i, m in cubes.items()} == dict(enumerate(WALK))
        assert {i: m.position for i, m in spheres.items()} == dict(enumerate(UNSHUFFLE))
        assert cubes[1].color[0] > 0.8 and cubes[1].color[1] < 0.2  # moved: red
        assert shown[("moved/arrows", 1)].points == (WALK[1], UNSHUFFLE[1])
        assert shown[("walkthrough/labels", 2)].text == "w2"
        assert ("walkthrough/edges", 0) in shown
        assert_alive(proc)

    recorded = markers_of_recording(rec)
    assert {m.key for m in recorded} == set(shown)
    assert render_markers(recorded).ndim == 3


def hostile_report(episode: str) -> Any:
    from csr_msgs.msg import MatchedObject
    from geometry_msgs.msg import Point

    report = change_report(episode)
    nan = Point(x=math.nan, y=math.inf, z=0.0)
    report.matches = [
        MatchedObject(walkthrough_node_id=2**32 - 1, unshuffle_node_id=0, moved=True),
        MatchedObject(walkthrough_node_id=0, unshuffle_node_id=7, moved=True, positions_valid=True,
                      walkthrough_position=nan, unshuffle_position=nan),
        *report.matches, *report.matches,
    ]  # fmt: skip
    return report


def test_map_markers_skips_hostile_graphs_and_keeps_running(ros_env: dict[str, str], tmp_path: Path) -> None:
    from csr_msgs.msg import ChangeReport, SceneGraph
    from visualization_msgs.msg import MarkerArray

    listen = (MarkerArray, "csr/markers", RELIABLE)
    params = ["period_s:=0.0", "max_markers:=500"]
    publish = [(SceneGraph, "csr/scene_graph"), (ChangeReport, "csr/changes")]
    with node_with_peer(ros_env, tmp_path, "map_markers", params, publish, listen) as c:
        proc, peer, got, (graph_pub, report_pub) = c
        report_pub.publish(hostile_report("ok"))
        for msg in (
            scene_graph("nan", 0, [(math.nan, 0.0, 0.0), (math.inf, 1.0, 1.0), (-math.inf, 0.0, math.nan)]),
            scene_graph("repeated", 0, WALK, ids=[1, 1, 2]),
            scene_graph("far ids", 0, WALK[:1], ids=[2**32 - 1]),
            scene_graph("phase", 9, WALK),
            scene_graph("huge", 1, [(i * 1e-3, 0.0, 0.0) for i in range(5000)]),
        ):
            graph_pub.publish(msg)
            peer.spin_until(lambda: False, 0.1)
        graph_pub.publish(scene_graph("ok", 0, WALK))

        def shown_ok() -> bool:
            node = viewer_state(got).get(("walkthrough/nodes", 2))
            return node is not None and node.position == WALK[2]

        assert peer.spin_until(shown_ok, 30.0), proc.log()
        assert_alive(proc)
        log = proc.log()
        assert "not unique" in log and "phase 9 ignored" in log and "not shown" in log, log
        assert "max_markers 500" in log, log
        for array in got:
            assert len(array.markers) <= 501  # a DELETEALL and at most max_markers
            for m in array.markers:
                assert all(
                    math.isfinite(v) for v in (m.pose.position.x, m.pose.position.y, m.pose.position.z)
                )
