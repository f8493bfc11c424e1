"""Issue 20, part 6, for graph_builder: a real graph_builder process is fed a few hundred hypothesis-drawn
AgentStep and LocalGraph messages (stamps negative, huge and colliding so that streams pair; step indices 0
to 2^32-1; any phase; episode ids '', '/', '..', unicode, 300 characters; features of random lengths and
dimensions, NaN and inf; hostile poses and camera views) and a few GetSceneGraph / SaveSceneGraph /
LoadSceneGraph calls with hostile map names. After it the node is alive, applies a valid frame and answers
for it; nothing was written outside map_dir and autosave_dir; and a restart after a SIGKILL resumes from what
the fuzz left in the autosaves (snapshots and journals) without refusing or failing on any of it.

Bounded in count (FUZZ_MESSAGES, FUZZ_REQUESTS; derandomized) and not in time: nothing asserts a duration.
"""

from __future__ import annotations

import hashlib
import itertools
import math
import signal
import time
from pathlib import Path
from typing import Any

import numpy as np
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from test.ros.test_graph_builder_hardening import _call, _digests, _frame, _peer_topics, _start_builder
from test.ros.test_nodes_bad_input import _local_graph, _step
from test.ros_helpers import node_command, processes, ros_peer

FUZZ_MESSAGES = 300
FUZZ_REQUESTS = 30
FUZZ_SETTINGS = settings(deadline=None, database=None, derandomize=True,
                         phases=[Phase.explicit, Phase.generate],
                         suppress_health_check=list(HealthCheck))  # fmt: skip
U32 = 2**32 - 1
VALID = 9_000_000_000  # the valid frame's stamp (9 s); the fuzz draws stamps of 0-3 s or anything

HOSTILE_IDS = ["", "/", "..", "ü", "x" * 300, "a/b", "a_b", "fuzz", "../../etc", "\u202e", "日本語/..", " "]
HOSTILE_NAMES = [*HOSTILE_IDS, "../outside/sentinel", "/tmp/x", "sub/x", ".hidden", "kept", "a" * 300,
                 "/dev/null", "~", "x.npz", "%2F", "\\..\\x"]  # fmt: skip
text = st.text(st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00"), max_size=24)
floats = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=32), st.floats(-5, 5, width=32))
doubles = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-10, 400))
stamps = st.one_of(st.tuples(st.integers(0, 3), st.sampled_from([0, 1, 500_000_000])),
                   st.tuples(st.integers(-(2**31), 2**31 - 1), st.integers(0, U32)))  # fmt: skip
STEPS = itertools.count()  # the step indices of `frames`
episodes = st.one_of(st.sampled_from(HOSTILE_IDS), text)


def _stamp(msg: Any, stamp: tuple[int, int]) -> None:
    msg.header.stamp.sec, msg.header.stamp.nanosec = stamp
    msg.header.frame_id = "camera"


@st.composite
def agent_steps(draw: Any) -> Any:
    from csr_msgs.msg import AgentPose, AgentStep

    step = AgentStep(
        episode_id=draw(episodes), phase=draw(st.one_of(st.sampled_from([0, 1]), st.integers(0, 255))),
        step_index=draw(st.one_of(st.integers(0, 5), st.sampled_from([1000, 1001, U32 - 1, U32]),
                                  st.integers(0, U32))),
        action=draw(st.one_of(st.sampled_from(["", "MoveAhead", "RotateLeft", "Pickup"]), text,
                              st.just("A" * 100))),
        action_success=draw(st.booleans()), end_of_phase=draw(st.booleans()),
        pose=AgentPose(x=draw(doubles), y=draw(doubles), yaw_deg=draw(doubles), horizon_deg=draw(doubles)),
    )  # fmt: skip
    _stamp(step, draw(stamps))
    return step


@st.composite
def local_graphs(draw: Any, sane: bool = False) -> Any:
    """A LocalGraph; `sane`: of consistent sizes (values still drawn, NaN and inf included), so that it is
    applied far enough to reach the graph's own checks and the M_CSR update."""
    from csr_msgs.msg import Detection, DetectionArray, LocalGraph

    from csr_ros.nodes.conversions import float_array

    n = draw(st.integers(int(sane), 4))
    dim, object_dim = draw(st.sampled_from([0, 1, 4, 8, U32])), draw(st.sampled_from([0, 1, 4, U32]))
    if sane:
        dim, object_dim = draw(st.sampled_from([8, 16])), 4
    sizes = {"node": n * dim, "edge": n * (n - 1) * dim, "object": n * object_dim}

    def features(kind: str) -> Any:
        length = draw(st.one_of(st.just(sizes[kind] if sizes[kind] < 400 else 0), st.integers(0, 64)))
        if sane:  # unit-normal rows, now and then one NaN
            values = np.random.default_rng(draw(st.integers(0, U32))).normal(size=sizes[kind])
            if sizes[kind] and draw(st.integers(0, 9)) == 0:
                values[draw(st.integers(0, sizes[kind] - 1))] = math.nan
            return float_array(values)
        values = draw(st.one_of(st.lists(floats, min_size=length, max_size=length),
                                st.just([math.nan] * length), st.just([0.5] * length)))  # fmt: skip
        return float_array(values)

    boxes = [Detection(x_min=draw(floats), y_min=draw(floats), x_max=draw(floats), y_max=draw(floats),
                       score=draw(floats), instance_id=draw(st.integers(-(2**31), 2**31 - 1)),
                       position_valid=draw(st.booleans()), extent=draw(floats))
             for _ in range(draw(st.integers(0, 5)) if draw(st.booleans()) and not sane else n)]  # fmt: skip
    for box in boxes:
        box.position.x, box.position.y, box.position.z = draw(doubles), draw(doubles), draw(doubles)
        if sane:  # a box inside the image, of a drawn size; its position is still drawn
            box.x_min, box.y_min = draw(st.floats(0, 150, width=32)), draw(st.floats(0, 150, width=32))
            box.x_max = box.x_min + draw(st.floats(1, 70, width=32))
            box.y_max = box.y_min + draw(st.floats(1, 70, width=32))
            box.score, box.extent = draw(st.floats(0, 1, width=32)), draw(st.floats(0, 3, width=32))
            box.position.x, box.position.y, box.position.z = (draw(st.floats(-5, 5)) for _ in range(3))
    det = DetectionArray(detections=boxes, image_width=draw(st.sampled_from([0, 224, U32])),
                         image_height=draw(st.sampled_from([0, 224, U32])))  # fmt: skip
    if draw(st.booleans()) and not sane:
        view = det.view
        view.valid, view.frame_id = True, draw(st.sampled_from(["map", "room", ""]))
        view.fx, view.fy, view.cx, view.cy = draw(doubles), draw(doubles), draw(doubles), draw(doubles)
        view.width, view.height = draw(st.sampled_from([0, 224, U32])), draw(st.sampled_from([0, 224, U32]))
        view.depth_grid_width, view.depth_grid_height = draw(st.integers(0, 65)), draw(st.integers(0, 65))
        view.depth_mm = draw(st.lists(st.integers(0, 65535), max_size=64))
        view.pose.orientation.w = draw(doubles)
    graph = LocalGraph(detections=det, feature_dim=dim, object_feature_dim=object_dim,
                       episode_id=draw(episodes), phase=draw(st.integers(0, 255)),
                       step_index=draw(st.integers(0, U32)), node_features=features("node"),
                       edge_features=features("edge"), object_features=features("object"))  # fmt: skip
    _stamp(graph, draw(stamps))
    _stamp(det, draw(st.one_of(st.just((graph.header.stamp.sec, graph.header.stamp.nanosec)), stamps)))
    return graph


@st.composite
def frames(draw: Any) -> tuple[Any, Any]:
    """A local graph of consistent sizes and a valid agent step with its stamp (of a few episodes, random step
    indices), so that many are applied: pairs that the graph merges, extends or refuses."""
    from csr_msgs.msg import AgentPose, AgentStep

    local = draw(local_graphs(sane=True))
    index = next(STEPS) + draw(st.integers(0, 2))  # mostly the next step, now and then a gap or a repeat
    pose = AgentPose(x=draw(st.floats(-5, 5)), y=draw(st.floats(-5, 5)),
                     yaw_deg=float(draw(st.integers(0, 3)) * 90), horizon_deg=0.0)  # fmt: skip
    episode, phase = draw(st.sampled_from(["fuzz", "ü", "a/b"])), draw(st.sampled_from([0, 1]))
    step = AgentStep(
        episode_id=episode,
        phase=phase,
        step_index=index,
        action="MoveAhead" if index else "",
        action_success=True,
        pose=pose,
    )
    _stamp(step, (draw(st.integers(10, 2**31 - 1)), draw(st.integers(0, 999_999_999))))
    local.header.stamp = local.detections.header.stamp = step.header.stamp
    return local, step


def _requests() -> Any:
    from csr_msgs.srv import GetSceneGraph, LoadSceneGraph, SaveSceneGraph

    names = st.one_of(st.sampled_from(HOSTILE_NAMES), text)
    phases = st.one_of(st.sampled_from([0, 1]), st.integers(0, 255))

    def request(kind: Any, name: str, *fields: str) -> Any:
        drawn = {"episode_id": episodes, "phase": phases, "path": names}
        return st.builds(
            lambda **values: (kind, name, kind.Request(**values)), **{f: drawn[f] for f in fields}
        )

    return st.one_of(
        request(GetSceneGraph, "csr/get_scene_graph", "episode_id", "phase"),
        request(SaveSceneGraph, "csr/save_scene_graph", "episode_id", "phase", "path"),
        request(LoadSceneGraph, "csr/load_scene_graph", "episode_id", "phase", "path"),
    )


def _files(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*") if not p.is_dir()}


def test_fuzz_graph_builder(ros_env: dict[str, str], tmp_path: Path) -> None:
    from csr_msgs.srv import GetSceneGraph

    maps, autosave, outside = tmp_path / "maps", tmp_path / "autosave", tmp_path / "outside"
    maps.mkdir()
    outside.mkdir()
    (outside / "sentinel.npz").write_bytes(b"precious")
    command = node_command("graph_builder", f"autosave_dir:={autosave}", f"map_dir:={maps}", "max_map_mb:=16",
                           "pair_timeout_s:=0.2")  # fmt: skip
    before = _files(tmp_path)
    with processes(ros_env, tmp_path) as start:
        builder = _start_builder(start, "graph_builder", command)
        with ros_peer(ros_env) as peer:
            local_pub, step_pub, updates = _peer_topics(peer)
            _frame(local_pub, step_pub, 100, 0)  # a graph to save, get and load during the fuzz
            assert peer.spin_until(lambda: len(updates) >= 1), builder.log()

            @settings(FUZZ_SETTINGS, max_examples=FUZZ_MESSAGES)
            @given(
                st.one_of(agent_steps(), local_graphs(), st.tuples(local_graphs(), agent_steps()), frames())
            )
            def publish(drawn: Any) -> None:
                for msg in drawn if isinstance(drawn, tuple) else (drawn,):
                    (step_pub if type(msg).__name__ == "AgentStep" else local_pub).publish(msg)
                time.sleep(0.002)  # a stream, not one burst
                assert builder.proc.poll() is None, builder.log()

            @settings(FUZZ_SETTINGS, max_examples=FUZZ_REQUESTS)
            @given(_requests())
            def call(drawn: tuple[Any, str, Any]) -> None:
                kind, name, request = drawn
                client = clients.setdefault(name, peer.create_client(kind, name))
                assert peer.spin_until(client.service_is_ready), name
                future = client.call_async(request)
                assert peer.spin_until(future.done, timeout=60), builder.log()

            clients: dict[str, Any] = {}
            publish()
            call()
            peer.spin_until(lambda: False, timeout=1.0)  # whatever is still waiting for its pair times out
            assert builder.proc.poll() is None, builder.log()
            # A valid frame of a fresh episode is applied and answered for.
            received = len(updates)
            local = _local_graph(VALID, 3)
            step = _step(VALID, 0)
            step.episode_id = local.episode_id = "after-fuzz"
            local_pub.publish(local)
            step_pub.publish(step)
            assert peer.spin_until(lambda: any(u.episode_id == "after-fuzz" for u in updates[received:])), \
                builder.log()  # fmt: skip
            answer = _call(
                peer, GetSceneGraph, "csr/get_scene_graph", resend=True, episode_id="after-fuzz", phase=0
            )
            assert answer.success and answer.scene_graph.revision == 1 and len(answer.scene_graph.nodes) == 3
        log = builder.log()
        assert "Traceback" not in log and "refused (" in log, log
        builder.proc.send_signal(signal.SIGKILL)  # what the fuzz left is in the journals, not yet snapshotted
        builder.proc.wait()
        written = _files(tmp_path) - before
        elsewhere = sorted(p for p in written if not p.startswith(("maps/", "autosave/", "ros_log/"))
                           and not (p.endswith(".log") and "/" not in p))  # fmt: skip
        assert not elsewhere, elsewhere  # nothing outside map_dir and autosave_dir (and the logs)
        assert _digests(outside) == {"sentinel.npz": hashlib.sha256(b"precious").hexdigest()}
        assert not any(p.is_symlink() for p in tmp_path.rglob("*"))
        # The restart takes everything the fuzz left in the autosaves: no file it cannot resume, no record
        # refused on replay, and the frame applied after the fuzz is there.
        again = _start_builder(start, "graph_builder_2", command)
        with ros_peer(ros_env) as peer:
            answer = _call(
                peer, GetSceneGraph, "csr/get_scene_graph", resend=True, episode_id="after-fuzz", phase=0
            )
            assert answer.success and answer.scene_graph.revision == 1, again.log()
        assert again.stop() == 0, again.log()
    log = again.log()
    assert "Traceback" not in log and "cannot resume" not in log and "cannot replay" not in log, log
    assert "refused (" not in log, log
    assert "resumed ('after-fuzz', 0): revision 1, up to step 0" in log, log
