"""The detector node's 3D grounding, in a real process: boxes lifted with depth, pose and CameraInfo; the
fallback to 2D with one log line when no depth comes; bad depth or pose gives 2D frames and a log line."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from test.ros_helpers import RELIABLE, node_command, processes, ros_peer

W = H = 224
F = 112.0  # 90 degree field of view


def _header(stamp_ns: int, frame: str = "camera"):  # noqa: ANN202
    from csr_ros.nodes.conversions import make_header

    return make_header(stamp_ns, frame)


def _messages(  # noqa: ANN202
    stamp_ns: int,
    depth_m: float = 2.0,
    corrupt_depth: bool = False,
    bad_pose: bool = False,
    object_m: float = 0.0,
):
    """(image, gt detections, compressedDepth, pose) of one frame: a camera at (0, 0, 1.5) looking along +x at
    a wall depth_m away, one ground-truth box centred on the optical axis."""
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import CompressedImage, Image

    from csr_ros.bag.encoding import COMPRESSED_DEPTH_FORMAT, encode_compressed_depth
    from csr_ros.nodes.conversions import camera_pose_to_msg, detections_to_msg

    rgb = np.full((H, W, 3), 120, np.uint8)
    image = Image(
        header=_header(stamp_ns), height=H, width=W, encoding="rgb8", step=W * 3, data=rgb.tobytes()
    )
    gt = detections_to_msg(np.array([[92.0, 92.0, 132.0, 132.0]]), _header(stamp_ns), W, H,
                           instance_ids=np.array([7]), pickupable=np.array([True]))  # fmt: skip
    depth_image = np.full((H, W), depth_m, np.float32)
    if object_m:  # an object in front of the wall, where the ground-truth box is
        depth_image[92:132, 92:132] = object_m
    payload = encode_compressed_depth(depth_image)
    if corrupt_depth:
        payload = payload[: len(payload) // 2]
    depth = CompressedImage(header=_header(stamp_ns), format=COMPRESSED_DEPTH_FORMAT, data=payload.tobytes())
    t = np.eye(4)
    t[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    t[:3, 3] = (0.0, 0.0, 1.5)
    pose = PoseStamped(header=_header(stamp_ns, "map"), pose=camera_pose_to_msg(t))
    if bad_pose:
        pose.pose.orientation.w = float("nan")
    return image, gt, depth, pose


def _camera_info():  # noqa: ANN202
    from sensor_msgs.msg import CameraInfo

    return CameraInfo(header=_header(0), width=W, height=H, k=[F, 0.0, W / 2, 0.0, F, H / 2, 0.0, 0.0, 1.0])


@pytest.fixture
def detector_peer(ros_env: dict[str, str], tmp_path: Path, request: pytest.FixtureRequest):  # noqa: ANN201
    """A detector process (the gt backend, or request.param's) and a peer with publishers for every input and
    the output subscribed."""
    backend = getattr(request, "param", "gt")
    from csr_msgs.msg import DetectionArray
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import CameraInfo, CompressedImage, Image

    with processes(ros_env, tmp_path) as start, ros_peer(ros_env) as peer:
        params = (
            f"backend:={backend}",
            "compressed_image:=false",
            "image_topic:=camera/image_raw",
            "depth_wait_s:=5.0",  # generous: a loaded machine must not time a frame out
        )
        node = start("detector", node_command("detector", *params))
        node.wait_for_log(f"backend {backend}")
        got: list = []
        pubs = {
            "image": peer.create_publisher(Image, "camera/image_raw", RELIABLE),
            "gt": peer.create_publisher(DetectionArray, "csr/gt/detections", RELIABLE),
            "depth": peer.create_publisher(
                CompressedImage, "camera/depth/image_raw/compressedDepth", RELIABLE
            ),
            "pose": peer.create_publisher(PoseStamped, "camera/pose", RELIABLE),
            "info": peer.create_publisher(CameraInfo, "camera/camera_info", RELIABLE),
        }
        sub = peer.create_subscription(DetectionArray, "csr/detections", got.append, RELIABLE)
        assert peer.wait_connected(sub, *(p for k, p in pubs.items() if k != "gt" or backend == "gt"))
        yield node, peer, pubs, got


def _send(peer, pubs, msgs, with_depth: bool = True) -> None:  # noqa: ANN001
    image, gt, depth, pose = msgs
    if with_depth:
        pubs["depth"].publish(depth)
        pubs["pose"].publish(pose)
    pubs["gt"].publish(gt)
    pubs["image"].publish(image)


def test_boxes_are_lifted_with_depth_pose_and_camera_info(detector_peer) -> None:  # noqa: ANN001
    node, peer, pubs, got = detector_peer
    pubs["info"].publish(_camera_info())
    peer.spin_until(lambda: "intrinsics 224x224" in node.log(), 20)
    _send(peer, pubs, _messages(1_000_000_000, depth_m=2.0))
    assert peer.spin_until(lambda: len(got) == 1, 30), node.log()
    det = got[0].detections[0]
    assert det.position_valid and det.instance_id == 7 and det.pickupable
    assert (det.position.x, det.position.y, det.position.z) == pytest.approx((2.0, 0.0, 1.5), abs=0.01)
    assert det.extent == pytest.approx(np.hypot(40 * 2 / F, 40 * 2 / F), rel=1e-3)
    view = got[0].view
    assert view.valid and view.frame_id == "map" and view.depth_grid_width == 32
    assert set(np.asarray(view.depth_mm).tolist()) == {2000}
    # Bad depth and a bad pose: the frame still goes out, in 2D, with one log line each; the node goes on.
    _send(peer, pubs, _messages(2_000_000_000, corrupt_depth=True))
    _send(peer, pubs, _messages(3_000_000_000, bad_pose=True))
    _send(peer, pubs, _messages(4_000_000_000, depth_m=3.0))
    assert peer.spin_until(lambda: len(got) == 4, 30), node.log()
    assert [g.detections[0].position_valid for g in got] == [True, False, False, True]
    assert got[3].detections[0].position.x == pytest.approx(3.0, abs=0.01)
    assert node.log().count("frame published in 2D") == 1  # counted after the first, not logged again
    assert node.proc.poll() is None


def test_a_frame_before_the_first_camera_info_waits_for_it(detector_peer) -> None:  # noqa: ANN001
    # At start-up the CameraInfo subscription may deliver after a frame's image, depth and pose: that frame
    # waits for it (up to depth_wait_s) instead of going out in 2D.
    node, peer, pubs, got = detector_peer
    _send(peer, pubs, _messages(1_000_000_000, depth_m=2.0))
    peer.spin_until(lambda: bool(got), 0.5)
    assert got == [], "a frame went out before any CameraInfo"
    pubs["info"].publish(_camera_info())
    assert peer.spin_until(lambda: len(got) == 1, 30), node.log()
    assert got[0].detections[0].position_valid and got[0].view.valid
    assert "no CameraInfo yet" not in node.log()


def test_without_depth_boxes_go_out_in_2d_after_one_log_line(detector_peer) -> None:  # noqa: ANN001
    node, peer, pubs, got = detector_peer
    for k in range(3):
        _send(peer, pubs, _messages((k + 1) * 1_000_000_000), with_depth=False)
    assert peer.spin_until(lambda: len(got) == 3, 30), node.log()
    assert not any(g.detections[0].position_valid or g.view.valid for g in got)
    assert node.log().count("no depth image arrived with the first frame") == 1


@pytest.mark.parametrize("detector_peer", ["depth"], indirect=True)
def test_the_depth_backend_boxes_an_object_in_front_of_a_wall(detector_peer) -> None:  # noqa: ANN001
    node, peer, pubs, got = detector_peer
    _send(peer, pubs, _messages(1_000_000_000, depth_m=3.0, object_m=1.5))  # before any CameraInfo
    assert peer.spin_until(lambda: len(got) == 1, 30), node.log()
    assert len(got[0].detections) == 0 and "the depth backend needs" in node.log()
    pubs["info"].publish(_camera_info())
    peer.spin_until(lambda: "intrinsics 224x224" in node.log(), 20)
    _send(peer, pubs, _messages(2_000_000_000, depth_m=3.0, object_m=1.5))
    assert peer.spin_until(lambda: len(got) == 2, 30), node.log()
    from csr_ros.model.detector import box_iou

    boxes = np.array([(d.x_min, d.y_min, d.x_max, d.y_max) for d in got[1].detections]).reshape(-1, 4)
    iou = box_iou(np.array([[92.0, 92.0, 132.0, 132.0]]), boxes)[0]
    assert iou.max(initial=0.0) > 0.9, boxes  # the object (the cut at a depth step may take 1 px off it)
    found = got[1].detections[int(np.argmax(iou))]
    assert found.position_valid and found.position.x == pytest.approx(1.5, abs=0.02)
    assert node.proc.poll() is None
