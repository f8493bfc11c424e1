"""The encoder node, unchanged, pointed at shared-trunk checkpoints (issue 22): the same messages."""

from __future__ import annotations

from pathlib import Path

from csr_ros.model.encoder import get_config
from csr_ros.model.shared_trunk import random_checkpoint
from test.ros.hardening_helpers import node_with_peer
from test.ros.test_nodes_bad_input import _detections, _image
from test.ros_helpers import RELIABLE


def test_encoder_node_runs_a_shared_trunk_checkpoint(ros_env: dict[str, str], tmp_path: Path) -> None:
    from csr_msgs.msg import DetectionArray, LocalGraph
    from sensor_msgs.msg import Image

    path = random_checkpoint(tmp_path / "shared.pt")
    dim = get_config("shared_tiny").embedding_dim
    params = ["compressed_image:=false", "image_topic:=camera/image_raw", "threads:=1",
              f"scene_checkpoint:={path}", f"object_checkpoint:={path}"]  # fmt: skip
    publish = [(Image, "camera/image_raw"), (DetectionArray, "csr/detections")]
    listen = (LocalGraph, "csr/local_graph", RELIABLE)
    with node_with_peer(ros_env, tmp_path, "encoder", params, publish, listen) as connected:
        encoder, peer, got, (image_pub, det_pub) = connected
        det_pub.publish(_detections(5_000, [[10, 10, 60, 60], [100, 100, 150, 180], [30, 120, 90, 200]]))
        assert peer.publish_until(image_pub, _image(5_000), lambda: len(got) >= 1), encoder.log()
        msg = got[0]
        assert msg.feature_dim == dim and len(msg.detections.detections) == 3
        assert len(msg.node_features) == 3 * dim and len(msg.edge_features) == 6 * dim
        assert encoder.stop() == 0
