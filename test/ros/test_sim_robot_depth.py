"""sim_robot publishes depth (compressedDepth png by default, 16UC1 with depth_format raw), /camera/pose and
/camera/camera_info with each frame's image stamp, so the detector lifts its boxes to 3D as from a bag;
bag_player's pacing counts the colour image, never the depth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from csr_ros.bag.episode_bag import camera_matrix
from csr_ros.bag.reader import decode_camera_pose, decode_depth
from csr_ros.nodes.bag_player import depth_topics, image_topics
from csr_ros.nodes.conversions import stamp_to_ns
from test.ros_helpers import RELIABLE, node_command, processes, ros_peer

FRAMES = 4  # the start frame and 3 steps


def test_image_topics_leave_depth_out() -> None:
    topics = {
        "/camera/camera_info": "sensor_msgs/msg/CameraInfo",
        "/camera/depth/image_raw/compressedDepth": "sensor_msgs/msg/CompressedImage",
        "/camera/depth/image_raw": "sensor_msgs/msg/Image",
        "/camera/pose": "geometry_msgs/msg/PoseStamped",
        "/camera/image_raw/compressed": "sensor_msgs/msg/CompressedImage",
    }
    assert image_topics(topics) == ["/camera/image_raw/compressed"]
    assert depth_topics(topics) == ["/camera/depth/image_raw/compressedDepth", "/camera/depth/image_raw"]


@pytest.mark.parametrize("depth_format", ["png", "raw"])
def test_sim_robot_publishes_depth_pose_and_camera_info_with_the_image_stamp(
    ros_env: dict[str, str], tmp_path: Path, depth_format: str
) -> None:
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import CameraInfo, CompressedImage, Image

    got: dict[str, dict[int, object]] = {"image": {}, "depth": {}, "pose": {}, "info": {}}
    with processes(ros_env, tmp_path) as start, ros_peer(ros_env) as peer:

        def keep(kind: str):  # noqa: ANN202
            return lambda msg: got[kind].__setitem__(stamp_to_ns(msg.header.stamp), msg)

        depth_type, depth_name = (
            (CompressedImage, "camera/depth/image_raw/compressedDepth")
            if depth_format == "png"
            else (Image, "camera/depth/image_raw")
        )
        peer.create_subscription(CompressedImage, "camera/image_raw/compressed", keep("image"), RELIABLE)
        peer.create_subscription(depth_type, depth_name, keep("depth"), RELIABLE)
        peer.create_subscription(PoseStamped, "camera/pose", keep("pose"), RELIABLE)
        peer.create_subscription(CameraInfo, "camera/camera_info", keep("info"), RELIABLE)
        params = ["room_seed:=200000", "steps:=3", "rate_hz:=20.0", "image_subscribers:=1",
                  "step_subscribers:=0", "settle_s:=1.0", "plan_timeout_s:=1.0",
                  f"depth_format:={depth_format}"]  # fmt: skip
        robot = start("sim_robot", node_command("sim_robot", *params))
        done = peer.spin_until(lambda: all(len(v) >= 2 * FRAMES for v in got.values()), timeout=180)
        assert done, (robot.log()[-3000:], {k: len(v) for k, v in got.items()})
    # Both phases: 2 x FRAMES frames, and every frame's four messages share one stamp.
    assert set(got["image"]) == set(got["depth"]) == set(got["pose"]) == set(got["info"])
    for stamp, msg in got["depth"].items():
        if depth_format == "png":
            assert msg.format == "16UC1; compressedDepth png"
        else:
            assert msg.encoding == "16UC1"
        depth = decode_depth(msg)
        assert depth.shape == (224, 224) and depth.dtype == np.float32 and (depth > 0).mean() > 0.5
        assert msg.header.frame_id == "camera"
        pose = got["pose"][stamp]
        assert pose.header.frame_id == "map"
        t = decode_camera_pose(pose)
        np.testing.assert_allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3), atol=1e-9)
        assert t[2, 3] == pytest.approx(1.5)  # the eye height
        info = got["info"][stamp]
        assert (info.width, info.height, info.header.frame_id) == (224, 224, "camera")
        np.testing.assert_allclose(np.reshape(info.k, (3, 3)), camera_matrix(224, 224, 90.0))  # the sim's fov
