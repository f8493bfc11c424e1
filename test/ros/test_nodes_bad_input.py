"""Bad input to the real node processes: each case gets a clear log line, loses nothing, and the node keeps
working (a good message after the bad one still goes through)."""

from __future__ import annotations

import math
import re
import signal
import subprocess
from pathlib import Path

import numpy as np
import pytest

from test.ros.hardening_helpers import node_with_peer
from test.ros_helpers import RELIABLE, REPO_ROOT, node_command, processes, ros_peer

BAG = REPO_ROOT / "bags" / "room200000" / "walkthrough"


def _header(stamp_ns: int):  # noqa: ANN202
    from csr_ros.nodes.conversions import make_header

    return make_header(stamp_ns, "camera")


def _image(stamp_ns: int, encoding: str = "rgb8"):  # noqa: ANN202
    from sensor_msgs.msg import Image

    rgb = np.random.default_rng(stamp_ns % 1000).integers(0, 255, (224, 224, 3), dtype=np.uint8)
    channels = 2 if encoding == "yuv422" else 3
    data = rgb[:, :, :channels].tobytes()
    return Image(
        header=_header(stamp_ns), height=224, width=224, encoding=encoding, step=224 * channels, data=data
    )


def _detections(stamp_ns: int, boxes: list[list[float]]):  # noqa: ANN202
    from csr_ros.nodes.conversions import detections_to_msg

    return detections_to_msg(np.array(boxes, np.float32).reshape(-1, 4), _header(stamp_ns), 224, 224)


def _step(stamp_ns: int, index: int, end: bool = False):  # noqa: ANN202
    from csr_msgs.msg import AgentPose, AgentStep

    return AgentStep(
        header=_header(stamp_ns), episode_id="bad-input", phase=0, step_index=index,
        action="" if index == 0 else "RotateLeft", action_success=True,
        pose=AgentPose(x=1.0, y=1.0, yaw_deg=float(90 * index % 360), horizon_deg=0.0), end_of_phase=end,
    )  # fmt: skip


def _local_graph(stamp_ns: int, n: int, nan: bool = False):  # noqa: ANN202
    from csr_msgs.msg import LocalGraph

    from csr_ros.nodes.conversions import float_array

    rng = np.random.default_rng(n)
    nodes = rng.normal(size=(n, 8)).astype(np.float32)
    if nan:
        nodes[0, 0] = math.nan
    det = _detections(stamp_ns, [[10 * k, 10, 10 * k + 30, 50] for k in range(n)])
    return LocalGraph(
        header=det.header, detections=det, feature_dim=8, object_feature_dim=4,
        node_features=float_array(nodes), edge_features=float_array(rng.normal(size=(n * (n - 1), 8))),
        object_features=float_array(rng.normal(size=(n, 4))),
    )  # fmt: skip


def test_bag_player_missing_and_corrupt_bag(ros_env: dict[str, str], tmp_path: Path) -> None:
    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    (corrupt / "metadata.yaml").write_text((BAG / "metadata.yaml").read_text())
    data = (BAG / "walkthrough.mcap").read_bytes()
    (corrupt / "walkthrough.mcap").write_bytes(data[: len(data) // 3])
    for bag, expected in (
        (tmp_path / "nope", "bag not found"),
        (corrupt, "is not a readable bag (truncated or corrupt?)"),
    ):
        result = subprocess.run(
            node_command("bag_player", f"bags:=[{bag}]"),
            env=ros_env,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert result.returncode == 2, result.stdout + result.stderr
        assert expected in result.stdout + result.stderr


def test_encoder_survives_wrong_encoding_lone_detections_and_empty_frames(
    ros_env: dict[str, str], tmp_path: Path
) -> None:
    from csr_msgs.msg import DetectionArray, LocalGraph
    from sensor_msgs.msg import Image

    params = ["compressed_image:=false", "image_topic:=camera/image_raw", "cache_size:=5", "threads:=1"]
    publish = [(Image, "camera/image_raw"), (DetectionArray, "csr/detections")]
    listen = (LocalGraph, "csr/local_graph", RELIABLE)
    with node_with_peer(ros_env, tmp_path, "encoder", params, publish, listen) as connected:
        encoder, peer, got, (image_pub, det_pub) = connected
        # A wrong encoding: skipped and logged once, with its cause.
        for k in range(3):
            det_pub.publish(_detections(1_000 + k, [[10, 10, 60, 60]]))
            yuv = _image(1_000 + k, "yuv422")
            if k == 0:  # the first at least arrives (best effort), for the log line below
                seen = lambda: "unsupported image encoding" in encoder.log()  # noqa: E731
                assert peer.publish_until(image_pub, yuv, seen), encoder.log()
            else:
                image_pub.publish(yuv)
        # Detections with no image: held in the bounded cache, then evicted (counted), never encoded.
        for k in range(8):
            det_pub.publish(_detections(2_000 + k, [[10, 10, 60, 60]]))
        # An empty frame: an empty local graph.  A good frame: a full one. Images go best effort, so each
        # is sent again until its graph comes (its detections pair once: a repeat makes no second graph).
        det_pub.publish(_detections(3_000, []))
        assert peer.publish_until(image_pub, _image(3_000), lambda: len(got) >= 1), encoder.log()
        det_pub.publish(_detections(4_000, [[10, 10, 60, 60], [100, 100, 150, 180]]))
        assert peer.publish_until(image_pub, _image(4_000), lambda: len(got) >= 2), encoder.log()
        peer.spin_until(lambda: False, timeout=1.0)
        stamps = [m.header.stamp.nanosec for m in got]
        assert stamps == [3_000, 4_000], stamps
        assert len(got[0].detections.detections) == 0 and len(got[0].node_features) == 0
        assert len(got[1].detections.detections) == 2 and len(got[1].edge_features) == 2 * got[1].feature_dim
        assert encoder.stop() == 0
        log = encoder.log()
        assert log.count("unsupported image encoding 'yuv422'") == 1, log
        # 8 lone detections with a cache of 5: at least the 3 oldest were evicted, and counted.
        assert int(re.findall(r"unpaired (\d+)", log)[-1]) >= 3, log


def test_graph_builder_rejects_nan_features_and_keeps_going(ros_env: dict[str, str], tmp_path: Path) -> None:
    from csr_msgs.msg import AgentStep, GraphUpdate, LocalGraph

    publish = [(LocalGraph, "csr/local_graph"), (AgentStep, "agent/step")]
    listen = (GraphUpdate, "csr/graph_updates", RELIABLE)
    with node_with_peer(
        ros_env, tmp_path, "graph_builder", ["pair_timeout_s:=1.0"], publish, listen
    ) as connected:
        builder, peer, updates, (local_pub, step_pub) = connected
        local_pub.publish(_local_graph(100, 3, nan=True))
        step_pub.publish(_step(100, 0))
        local_pub.publish(_local_graph(200, 0))  # an empty frame
        step_pub.publish(_step(200, 1))
        local_pub.publish(_local_graph(300, 3))
        step_pub.publish(_step(300, 2, end=True))
        assert peer.spin_until(lambda: len(updates) >= 2, timeout=30), builder.log()
        assert [u.step_index for u in updates] == [1, 2]
        assert (
            list(updates[0].assignment) == [] and updates[0].revision == 0
        )  # the empty frame changes nothing
        assert list(updates[1].assignment) == [0, 1, 2] and updates[1].revision == 1
        assert "rejected" in builder.log() and "NaN" in builder.log()


def test_graph_builder_killed_mid_bag_keeps_every_accepted_update(
    ros_env: dict[str, str], tmp_path: Path
) -> None:
    from csr_msgs.msg import GraphUpdate

    from csr_ros.core.phase_map import load_phase_map

    autosave = tmp_path / "graphs"
    builder_cmd = node_command("graph_builder", f"autosave_dir:={autosave}")
    with processes(ros_env, tmp_path) as start:
        start("detector", node_command("detector"))
        start("encoder", node_command("encoder", "threads:=1")).wait_for_log(r"-> csr/local_graph")
        builder = start("graph_builder", builder_cmd)
        builder.wait_for_log(r"-> csr/graph_updates")
        with ros_peer(ros_env) as peer:
            updates: list[GraphUpdate] = []
            peer.create_subscription(GraphUpdate, "csr/graph_updates", updates.append, RELIABLE)
            wait = "wait_for:=[/camera/image_raw/compressed=2, /agent/step=1]"
            # Paced by the encoder's output (the graph builder's would stall while it is dead), so a slow CPU
            # drops no frame at the encoder either.
            # After the SIGKILL the encoder's local graphs can reach the other readers minutes late (a fresh
            # clone's CI run and one run here: its reliable writer still serving the dead builder's reader):
            # give up on unanswered frames after 5 s, not 30, so that the bag still ends in time.
            pace = ("pace_topic:=csr/local_graph", "max_in_flight:=2", "pace_timeout_s:=5.0")
            player_cmd = node_command("bag_player", f"bags:=[{BAG}]", "rate:=2.0", wait, *pace)
            player = start("bag_player", player_cmd)
            assert peer.spin_until(lambda: len(updates) >= 30, timeout=180), builder.log()
            builder.proc.send_signal(signal.SIGKILL)
            builder.proc.wait()
            peer.spin_until(lambda: False, timeout=0.5)
            before_kill = list(updates)
            restarted = start("graph_builder_2", builder_cmd)
            restarted.wait_for_log(r"resumed \('room200000', 0\)")
            assert player.wait(timeout=300) == 0
            peer.spin_until(lambda: False, timeout=3.0)
        assert restarted.stop() == 0
    phase_map, _ = load_phase_map(autosave / "room200000.walkthrough.npz")
    graph = phase_map.scene_graph
    last = max(before_kill, key=lambda u: u.revision)
    assert graph.revision >= last.revision
    seen_nodes = {n.id for u in before_kill for n in u.added_nodes}
    assert seen_nodes and max(seen_nodes) < graph.num_nodes
    for u in before_kill:
        for n in u.added_nodes + u.updated_nodes:
            assert graph.node(n.id).observation_count >= n.observation_count
    assert phase_map.last_step == 150  # the restarted builder went on to the end of the bag
    assert "resumed" in restarted.log()


@pytest.mark.parametrize(
    "node", ["bag_player", "detector", "encoder", "graph_builder", "change_detector", "planner"]
)
def test_each_node_starts_alone_with_its_parameter_file(
    node: str, ros_env: dict[str, str], tmp_path: Path
) -> None:
    extra = (
        [f"bags:=[{BAG}]", "wait_for:=[/agent/step=1]", "wait_timeout_s:=60.0"]
        if node == "bag_player"
        else []
    )
    with processes(ros_env, tmp_path) as start:
        proc = start(node, node_command(node, *extra))
        proc.wait_for_log(r"waiting for subscribers" if node == "bag_player" else r"->", timeout=60)
        assert proc.stop() == 0, proc.log()
    assert "Traceback" not in proc.log()
    assert "does not declare" not in proc.log()  # every key of config/csr.yaml is one of its parameters


@pytest.mark.parametrize("backend", ["learned", "proposals"])
def test_detector_image_backends_on_a_real_and_a_black_frame(
    backend: str, ros_env: dict[str, str], tmp_path: Path
) -> None:
    from csr_msgs.msg import DetectionArray
    from sensor_msgs.msg import Image

    from csr_ros.bag.reader import read_episode

    frame = read_episode(BAG).steps[60]
    params = [f"backend:={backend}", "compressed_image:=false", "image_topic:=camera/image_raw"]
    with processes(ros_env, tmp_path) as start:
        detector = start("detector", node_command("detector", *params))
        detector.wait_for_log(r"-> csr/detections")
        with ros_peer(ros_env) as peer:
            got: list[DetectionArray] = []
            sub = peer.create_subscription(DetectionArray, "csr/detections", got.append, RELIABLE)
            pub = peer.create_publisher(Image, "camera/image_raw", RELIABLE)
            assert peer.wait_connected(pub, sub)
            real = Image(header=_header(5_000), height=224, width=224, encoding="rgb8", step=224 * 3,
                         data=frame.rgb.tobytes())  # fmt: skip
            black = Image(header=_header(6_000), height=224, width=224, encoding="rgb8", step=224 * 3,
                          data=bytes(224 * 224 * 3))  # fmt: skip
            # Best-effort images: each is sent again until its detections come.
            assert peer.publish_until(pub, real, lambda: len(got) >= 1), detector.log()
            assert peer.publish_until(pub, black, lambda: len(got) >= 2), detector.log()
            yuv = _image(7_000, "yuv422")
            assert peer.publish_until(pub, yuv, lambda: "skipping image" in detector.log()), detector.log()
            peer.spin_until(lambda: False, timeout=1.0)
    assert [m.header.stamp.nanosec for m in got] == [5_000, 6_000]  # the yuv422 image is skipped
    boxes = got[0].detections
    assert 1 <= len(boxes) <= 20 and all(d.instance_id == -1 for d in boxes)
    assert all(0 <= d.x_min < d.x_max <= 224 and 0 <= d.y_min < d.y_max <= 224 for d in boxes)
    assert len(got[1].detections) <= 1  # nothing object-like on a black frame
    if backend == "learned":
        assert all(d.score >= 0.3 for d in boxes)
        from csr_ros.model.detector import box_iou

        truth = frame.boxes
        found = box_iou(truth, [[d.x_min, d.y_min, d.x_max, d.y_max] for d in boxes]).max(axis=1) >= 0.5
        assert found.mean() >= 0.5, (truth, boxes)
    assert "skipping image" in detector.log()
