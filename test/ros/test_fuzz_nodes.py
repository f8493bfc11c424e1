"""Issue 20, part 6: a fuzz test per node (perception, reasoning, bag_player, sim_robot). Hypothesis draws
messages of every type the node subscribes to (random field values with their edges, NaN and inf, random
sizes, image encodings and formats, lying PNG/JPEG headers, stamps that collide so streams pair) and service
requests; each goes to a real node process. After a few hundred, the node must be alive and answer a valid
message (bag_player plays on, sim_robot goes on with its episode).

Bounded in count (FUZZ_MESSAGES per node) and not in time: nothing here asserts a duration.
"""

from __future__ import annotations

import re
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from test.ros.hardening_helpers import (
    assert_alive,
    compressed,
    detections,
    header,
    message,
    node_with_peer,
    png,
    raw,
    scene_rgb,
)
from test.ros_helpers import RELIABLE, REPO_ROOT, node_command, processes, ros_peer

FUZZ_MESSAGES = 300
FUZZ_REQUESTS = 40
VALID = 7_000_000_000  # the valid message's stamp (7 s): the fuzz draws stamps of 0-2 s or random ones


def _fuzz(
    proc: Any,
    peer: Any,
    pubs: Sequence[Any],
    publish: Sequence[tuple[type, str]],
    count: int,
    strategy: Callable[[type], st.SearchStrategy] = message,
    may_finish: bool = False,
) -> None:
    """Publish `count` hypothesis-drawn messages (`strategy(type)`), each of one of the types of `publish` on
    its publisher. With `may_finish`, a node that exits 0 meanwhile (its run is over) ends the fuzz."""
    drawn = st.one_of([st.tuples(st.just(k), strategy(kind)) for k, (kind, _) in enumerate(publish)])

    @settings(max_examples=count, deadline=None, database=None, derandomize=True,
              phases=[Phase.explicit, Phase.generate], suppress_health_check=list(HealthCheck))  # fmt: skip
    @given(drawn)
    def publish(item: tuple[int, Any]) -> None:
        k, msg = item
        if may_finish and proc.proc.poll() == 0:
            return
        pubs[k].publish(msg)
        time.sleep(0.002)  # a stream, not one burst that the subscriptions' queues would mostly drop
        if not (may_finish and proc.proc.poll() == 0):
            assert_alive(proc)

    publish()


def _fuzz_service(proc: Any, peer: Any, kind: type, name: str, count: int) -> Any:
    """Call service `name` with `count` drawn requests; each must be answered. Returns a client."""
    client = peer.create_client(kind, name)
    assert client.wait_for_service(timeout_sec=30.0)

    @settings(max_examples=count, deadline=None, database=None, derandomize=True,
              phases=[Phase.explicit, Phase.generate], suppress_health_check=list(HealthCheck))  # fmt: skip
    @given(message(kind.Request))
    def call(request: Any) -> None:
        assert _call(peer, client, request) is not None, proc.log()

    call()
    return client


def _call(peer: Any, client: Any, request: Any) -> Any:
    future = client.call_async(request)
    peer.spin_until(future.done, timeout=30.0)
    return future.result()


def _alive_after(proc: Any, peer: Any, answered: Callable[[], bool], send: Callable[[], None]) -> None:
    """The node survived the fuzz and answers a valid message (sent again until answered)."""
    peer.spin_until(lambda: False, timeout=1.0)
    assert_alive(proc)
    for _ in range(5):
        send()
        if peer.spin_until(answered, timeout=30.0):
            break
    assert answered(), proc.log()
    assert "Traceback" not in proc.log(), proc.log()
    # A generous stop timeout: on a loaded CI machine the annotator once took more than 15 s to exit.
    assert proc.stop(timeout=60.0) == 0, "SIGINT, then SIGKILL after 60 s (-9)?\n" + proc.log()


def _stamped(got: list, stamp_ns: int = VALID) -> Callable[[], bool]:
    from csr_ros.nodes.conversions import stamp_to_ns

    return lambda: any(stamp_to_ns(m.header.stamp) == stamp_ns for m in got)


@pytest.mark.parametrize("backend", ["learned", "gt"])
def test_fuzz_detector(backend: str, ros_env: dict[str, str], tmp_path: Path) -> None:
    from csr_msgs.msg import DetectionArray
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import CameraInfo, CompressedImage, Image

    # Both image message types for colour and depth, over the two runs; gt adds its DetectionArray stream.
    colour, depth = (CompressedImage, Image) if backend == "learned" else (Image, CompressedImage)
    publish = [(colour, "camera/image"), (depth, "camera/depth"), (PoseStamped, "camera/pose"),
               (CameraInfo, "camera/camera_info")]  # fmt: skip
    params = [f"backend:={backend}", f"compressed_image:={colour is CompressedImage}".lower(),
              f"compressed_depth:={depth is CompressedImage}".lower(), "image_topic:=camera/image",
              "depth_topic:=camera/depth", "depth_wait_s:=0.1"]  # fmt: skip
    if backend == "gt":
        publish.append((DetectionArray, "csr/gt/detections"))
    listen = (DetectionArray, "csr/detections", RELIABLE)
    with node_with_peer(ros_env, tmp_path, "detector", params, publish, listen) as connected:
        proc, peer, got, pubs = connected
        _fuzz(proc, peer, pubs, publish, FUZZ_MESSAGES)
        if backend == "gt":
            valid = [(pubs[4], detections(VALID, 2)), (pubs[0], raw(VALID, 224, 224, scene_rgb().tobytes()))]
        else:
            valid = [(pubs[0], compressed(VALID, png(scene_rgb())))]
        _alive_after(proc, peer, _stamped(got), lambda: [pub.publish(m) for pub, m in valid])


def test_fuzz_encoder(ros_env: dict[str, str], tmp_path: Path) -> None:
    from csr_msgs.msg import DetectionArray, LocalGraph
    from sensor_msgs.msg import Image

    publish = [(Image, "camera/image_raw"), (DetectionArray, "csr/detections")]
    params = ["compressed_image:=false", "image_topic:=camera/image_raw", "threads:=1"]
    listen = (LocalGraph, "csr/local_graph", RELIABLE)
    with node_with_peer(ros_env, tmp_path, "encoder", params, publish, listen) as connected:
        proc, peer, got, (image_pub, det_pub) = connected
        _fuzz(proc, peer, [image_pub, det_pub], publish, FUZZ_MESSAGES)
        det_pub.publish(detections(VALID, 2))
        valid = raw(VALID, 224, 224, scene_rgb().tobytes())
        _alive_after(proc, peer, _stamped(got), lambda: image_pub.publish(valid))


def test_fuzz_annotator(ros_env: dict[str, str], tmp_path: Path) -> None:
    from csr_msgs.msg import ChangeReport, DetectionArray, GraphUpdate
    from sensor_msgs.msg import CompressedImage, Image

    from csr_ros.nodes.common import SENSOR_QOS

    publish = [(CompressedImage, "camera/image_raw/compressed"), (DetectionArray, "csr/detections"),
               (GraphUpdate, "csr/graph_updates"), (ChangeReport, "csr/changes")]  # fmt: skip
    listen = (Image, "csr/annotated_image", SENSOR_QOS)
    # scale 1: a 150 kB output (best effort loses messages of over ~512 kB on these wheels' Fast DDS)
    with node_with_peer(ros_env, tmp_path, "annotator", ["scale:=1"], publish, listen) as connected:
        proc, peer, got, pubs = connected
        _fuzz(proc, peer, pubs, publish, FUZZ_MESSAGES)
        valid = [detections(VALID, 1), GraphUpdate(header=header(VALID), assignment=[3]),
                 compressed(VALID, png(scene_rgb()))]  # fmt: skip
        _alive_after(
            proc,
            peer,
            _stamped(got),
            lambda: [pubs[k].publish(m) for k, m in ((1, valid[0]), (2, valid[1]), (0, valid[2]))],
        )


@pytest.mark.parametrize("node", ["change_detector", "planner"])
def test_fuzz_reasoning_node(node: str, ros_env: dict[str, str], tmp_path: Path) -> None:
    from csr_msgs.msg import AgentStep, ChangeReport, SceneGraph, StateGraph
    from csr_msgs.srv import PlanToNode
    from std_srvs.srv import Trigger

    if node == "change_detector":
        publish = [(SceneGraph, "csr/scene_graph"), (AgentStep, "agent/step")]
        service, name = Trigger, "csr/detect_changes"
    else:
        publish = [(StateGraph, "csr/state_graph"), (ChangeReport, "csr/changes"), (AgentStep, "agent/step")]
        service, name = PlanToNode, "csr/plan_to_node"
    with node_with_peer(ros_env, tmp_path, node, [], publish) as (proc, peer, _, pubs):
        _fuzz(proc, peer, pubs, publish, FUZZ_MESSAGES)
        client = _fuzz_service(proc, peer, service, name, FUZZ_REQUESTS)
        answers: list = []

        def ask() -> None:
            if (answer := _call(peer, client, service.Request())) is not None:
                answers.append(answer)

        _alive_after(proc, peer, lambda: bool(answers), ask)


def test_fuzz_bag_player(ros_env: dict[str, str], tmp_path: Path) -> None:
    """bag_player paced on csr/graph_updates: drawn GraphUpdates while it waits for answers, then it plays on
    when the frames are answered."""
    from csr_msgs.msg import GraphUpdate
    from sensor_msgs.msg import CompressedImage

    images = "/camera/image_raw/compressed"
    got: list = []
    answering = [False]
    with processes(ros_env, tmp_path) as start, ros_peer(ros_env) as peer:
        pace = peer.create_publisher(GraphUpdate, "csr/graph_updates", RELIABLE)

        def on_image(msg: CompressedImage) -> None:
            got.append(msg)
            if answering[0]:
                pace.publish(GraphUpdate(header=msg.header))

        peer.create_subscription(CompressedImage, images, on_image, RELIABLE)
        bag = REPO_ROOT / "bags" / "room200000" / "walkthrough"
        params = [f"bags:=[{bag}]", f"topics:=[{images}]", f"wait_for:=[{images}=1]", "settle_s:=0.5",
                  "pace_topic:=csr/graph_updates", "max_in_flight:=2", "pace_timeout_s:=120.0"]  # fmt: skip
        proc = start("bag_player", node_command("bag_player", *params))
        assert peer.spin_until(lambda: len(got) >= 2, timeout=60), proc.log()  # the window is full
        _fuzz(proc, peer, [pace], [(GraphUpdate, "csr/graph_updates")], FUZZ_MESSAGES)
        peer.spin_until(lambda: False, timeout=0.5)
        assert_alive(proc)
        answering[0] = True
        sent = len(got)
        pace.publish(GraphUpdate(header=got[-1].header))  # answers every frame sent so far
        assert peer.spin_until(lambda: len(got) >= sent + 3, timeout=30), proc.log()  # it plays on, paced
        assert_alive(proc)
        assert "Traceback" not in proc.log(), proc.log()
        assert proc.stop() == 0, proc.log()


def test_fuzz_sim_robot(ros_env: dict[str, str], tmp_path: Path) -> None:
    """sim_robot's subscriptions (detections, local graphs, graph updates, the walkthrough scene graph, the
    fused state graph, the plan) get drawn messages while it explores, half of them of its own episode and
    stamped after its unshuffle's start (what it takes). It finishes exploring, then waits for a valid plan
    and fused state graph, or executes the (drawn) plan it got and exits 0."""
    from csr_msgs.msg import (
        DetectionArray,
        GraphUpdate,
        LocalGraph,
        RearrangementPlan,
        SceneGraph,
        StateGraph,
    )

    from csr_ros.nodes.common import SNAPSHOT_QOS
    from csr_ros.sim.record import episode_id_of

    seed = 201000
    ours = episode_id_of(seed)

    def strategy(kind: type) -> st.SearchStrategy:
        def own(item: tuple[Any, bool]) -> Any:
            msg, mine = item
            if mine and hasattr(msg, "episode_id"):
                msg.episode_id = ours
                if kind is StateGraph:
                    msg.phase = StateGraph.PHASE_FUSED
                if kind is SceneGraph:
                    msg.phase = 0  # the walkthrough's, which sim_robot takes for the Pickup check
                msg.header.stamp.sec = 2**31 - 1  # after the unshuffle's start: taken, when valid
            return msg

        return st.tuples(message(kind), st.booleans()).map(own)

    publish = [(DetectionArray, "csr/detections"), (LocalGraph, "csr/local_graph"),
               (GraphUpdate, "csr/graph_updates"), (SceneGraph, "csr/scene_graph"),
               (StateGraph, "csr/state_graph"), (RearrangementPlan, "csr/plan")]  # fmt: skip
    qos = [RELIABLE, RELIABLE, RELIABLE, SNAPSHOT_QOS, SNAPSHOT_QOS, SNAPSHOT_QOS]
    params = [f"room_seed:={seed}", "steps:=20", "rate_hz:=10.0", "image_subscribers:=0",
              "step_subscribers:=0", "settle_s:=0.0", "plan_timeout_s:=600.0"]  # fmt: skip
    with processes(ros_env, tmp_path) as start, ros_peer(ros_env) as peer:
        proc = start("sim_robot", node_command("sim_robot", *params))
        pubs = [peer.create_publisher(kind, topic, q) for (kind, topic), q in zip(publish, qos, strict=True)]
        assert peer.wait_connected(*pubs, timeout=60), proc.log()
        _fuzz(proc, peer, pubs, publish, FUZZ_MESSAGES, strategy, may_finish=True)
        if proc.proc.poll() is None:
            proc.wait_for_log(r"unshuffle: \d+ frames published", timeout=120)
            peer.spin_until(lambda: False, timeout=1.0)
        if "executed" in proc.log():  # it executed a drawn plan it took: it exits by itself, 0.5 s later
            proc.proc.wait(timeout=60)
        assert "Traceback" not in proc.log(), proc.log()
        assert proc.stop() == 0, proc.log()
        assert re.search(r"unshuffle: 21 frames published", proc.log()), proc.log()
