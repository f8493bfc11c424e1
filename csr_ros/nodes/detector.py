"""detector: camera image (+ depth and camera pose) in, csr_msgs/DetectionArray out, stamped with the image's.

Backends (`csr_ros.model.detect.box_source`, as in the in-process pipeline; options: `DetectionConfig`):
- `learned` (default): the class-agnostic CenterNet of csr_ros.model.detect (shipped checkpoint), boxes with
  an objectness score >= score_threshold;
- `gt`: the bag's ground-truth boxes (/csr/gt/detections), paired with each image by stamp;
- `proposals`: classical OpenCV proposals (colour segments and edge contours), the baseline.
The boxes are then filtered (min_area, max_detections, best score first) by the same function the in-process
pipeline uses. Zero boxes give an empty DetectionArray, which downstream turns into an empty local graph.

3D grounding happens here, because this is where boxes and pixels meet: with a depth image and a camera pose
of the same stamp (and the latest CameraInfo), each box gets a 3D position and extent
(`csr_ros.core.geometry.ground_frame`) and the array gets the frame's CameraView (pose and coarse depth), so
the encoder only passes them on and the graph builder gets them inside its LocalGraph. A frame waits at most
depth_wait_s for its depth and pose, and until the first CameraInfo for that too (at start-up the
subscriptions deliver in any order). A camera without depth (an old bag) is found out at the first frame: one
log line, and from then on boxes go out at once without 3D, which makes the graph appearance-only.
"""

from __future__ import annotations

import sys
import time
from collections import Counter
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from csr_msgs.msg import DetectionArray
from geometry_msgs.msg import PoseStamped
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, CompressedImage, Image

from csr_ros.core.detections import DetectionConfig, select_detections
from csr_ros.core.geometry import Intrinsics, ground_frame
from csr_ros.model.detect import box_source
from csr_ros.nodes.common import (
    RELIABLE_QOS,
    SENSOR_QOS,
    declare,
    declare_config,
    declare_image_input,
    final_log,
    run_node,
)
from csr_ros.nodes.conversions import camera_pose_from_msg, detections_to_msg, stamp_to_ns
from csr_ros.nodes.guard import CallbackGuard
from csr_ros.nodes.image_limits import (
    MIN_DETECT_SIDE,
    ImageError,
    declare_max_pixels,
    decode_bounded,
    decode_depth_bounded,
)
from csr_ros.nodes.stamp_cache import FrameAssembler


class Detector(Node):
    def __init__(self) -> None:
        super().__init__("detector")
        self.config = c = declare_config(self, DetectionConfig)
        self.backend, self.use_depth, self.lift = c.backend, c.use_depth, c.lift_config()
        image_type, image_topic = declare_image_input(self)
        gt_topic = declare(self, "gt_topic", "csr/gt/detections", "ground-truth boxes (backend gt)")
        out_topic = declare(self, "detections_topic", "csr/detections", "output DetectionArray topic")
        cache = int(declare(self, "cache_size", 50, "unassembled messages held per stream"))
        threads = int(declare(self, "threads", 1, "learned backend: torch CPU threads (0: torch's default)"))
        compressed_depth = declare(self, "compressed_depth", True, "depth as a compressedDepth "
                                   "CompressedImage (true) or a raw 16UC1/32FC1 Image (false)")  # fmt: skip
        depth_topic = declare(self, "depth_topic", "camera/depth/image_raw/compressedDepth", "depth image "
                              "topic, registered to the colour image (REP 118)")  # fmt: skip
        pose_topic = declare(self, "camera_pose_topic", "camera/pose", "PoseStamped of the camera optical "
                             "frame in the room frame, one per image")  # fmt: skip
        info_topic = declare(self, "camera_info_topic", "camera/camera_info", "CameraInfo (intrinsics)")
        wait = float(declare(self, "depth_wait_s", 0.5, "how long an image waits for its depth and pose"))
        self.max_pixels = declare_max_pixels(self)
        # The learned detector needs 8 px a side; the other backends take any image of at least a pixel.
        self.min_side = MIN_DETECT_SIDE if self.backend == "learned" else 1
        if threads > 0 and self.backend == "learned":
            torch.set_num_threads(threads)
        self.source = box_source(c.backend, c.checkpoint, c.score_threshold)
        self.failures: Counter[str] = Counter()
        self.intrinsics: Intrinsics | None = None
        required = ("image", "gt") if self.backend == "gt" else ("image",)
        optional = ("depth", "pose") if self.use_depth else ()
        self.frames = FrameAssembler(cache, required, optional, wait)
        # Frames that came before any CameraInfo (the subscriptions run in any order at start-up) wait for
        # one up to depth_wait_s instead of going out in 2D; after one such timeout, no frame waits again.
        self.before_info: list[tuple[float, dict[str, Any]]] = []
        self.info_wait_s, self.info_timed_out, self.cache_size = wait, False, cache
        self.published = 0
        self.grounded = 0
        self.announced_no_depth = False
        self.pub = self.create_publisher(DetectionArray, out_topic, RELIABLE_QOS)
        self.guard = guard = CallbackGuard(self)
        guard.subscribe(image_type, image_topic, lambda m: self.on("image", m), SENSOR_QOS)
        if self.backend == "gt":
            guard.subscribe(DetectionArray, gt_topic, lambda m: self.on("gt", m), RELIABLE_QOS)
        if self.use_depth:
            depth_type = CompressedImage if compressed_depth else Image
            guard.subscribe(depth_type, depth_topic, lambda m: self.on("depth", m), SENSOR_QOS)
            guard.subscribe(PoseStamped, pose_topic, lambda m: self.on("pose", m), RELIABLE_QOS)
            guard.subscribe(CameraInfo, info_topic, self.on_camera_info, RELIABLE_QOS)
            self.create_timer(0.05, lambda: self.emit(self.frames.flush(time.monotonic())))
        self.create_timer(10.0, self.report)
        source = f"{image_topic} + {gt_topic}" if self.backend == "gt" else image_topic
        depth = f"; 3D from {depth_topic} + {pose_topic} + {info_topic}" if self.use_depth else "; 2D only"
        self.get_logger().info(
            f"backend {self.backend}: {source} -> {out_topic} "
            f"(min_area {c.min_area:g} px, max_detections {c.max_detections}){depth}"
        )

    # ------------------------------------------------------------------------------------------- inputs
    def on(self, stream: str, msg: Any) -> None:
        self.emit(self.frames.add(stream, stamp_to_ns(msg.header.stamp), msg, time.monotonic()))

    def on_camera_info(self, msg: CameraInfo) -> None:
        try:
            intrinsics = Intrinsics.from_matrix(
                np.asarray(msg.k, np.float64), int(msg.width), int(msg.height)
            )
        except ValueError as exc:
            self.fail("camera_info", f"CameraInfo rejected: {exc}")
            return
        if intrinsics != self.intrinsics:
            self.get_logger().info(
                f"intrinsics {intrinsics.width}x{intrinsics.height}, fx {intrinsics.fx:.1f}, "
                f"fy {intrinsics.fy:.1f}, c ({intrinsics.cx:.1f}, {intrinsics.cy:.1f})"
            )
        self.intrinsics = intrinsics
        self.emit([])  # the frames that waited for it

    def fail(self, cause: str, detail: str) -> None:
        """Count a problem; log it the first time only."""
        if self.failures[cause] == 0:
            self.get_logger().warning(f"{detail} (further '{cause}' problems are only counted)")
        self.failures[cause] += 1

    def emit(self, frames: list[dict[str, Any]]) -> None:
        if self.use_depth and self.intrinsics is None and not self.info_timed_out:
            now = time.monotonic()
            self.before_info += [(now, f) for f in frames]
            if (over := len(self.before_info) - self.cache_size) > 0:
                del self.before_info[:over]
                self.failures["evicted-before-camera-info"] += over
            if not self.before_info or now - self.before_info[0][0] < self.info_wait_s:
                return
            self.info_timed_out = True  # no CameraInfo in time: frames go on, in 2D
        frames = [f for _, f in self.before_info] + frames
        self.before_info = []
        for frame in frames:
            try:
                self.process(frame)
            except Exception as exc:  # one hostile frame must not stop the node
                self.fail(type(exc).__name__, f"frame skipped: {type(exc).__name__}: {exc}")

    # ------------------------------------------------------------------------------------------- boxes
    def process(self, frame: dict[str, Any]) -> None:
        image = frame["image"]
        try:
            rgb = decode_bounded(image, self.max_pixels, self.min_side)
        except ImageError as exc:
            self.fail(f"image:{exc.cause}", f"skipping image: {exc}")
            return
        h, w = rgb.shape[:2]
        if self.backend == "gt":
            gt: DetectionArray = frame["gt"]
            dets = gt.detections
            boxes = np.array([[d.x_min, d.y_min, d.x_max, d.y_max] for d in dets], np.float64).reshape(-1, 4)
            if not np.all(np.isfinite(boxes)):
                self.fail("gt-nan", f"ground-truth boxes at {stamp_to_ns(gt.header.stamp)} ns hold NaN/inf; "
                          "skipped")  # fmt: skip
                return
            scores = np.array([d.score for d in dets], np.float64)
            ids = np.array([d.instance_id for d in dets], np.int64)
            pickupable = np.array([d.pickupable for d in dets], bool)
        else:
            depth, k = self.depth_for_boxes(frame, (h, w)) if self.backend == "depth" else (None, None)
            boxes, scores = self.source(rgb, depth, k)
            ids, pickupable = None, None
        keep = select_detections(boxes, scores, self.config.min_area, self.config.max_detections)
        lifted, view = self.ground(frame, boxes[keep], (h, w))
        msg = detections_to_msg(
            boxes[keep], image.header, w, h, scores=np.asarray(scores)[keep],
            instance_ids=None if ids is None else ids[keep],
            pickupable=None if pickupable is None else pickupable[keep], lifted=lifted, view=view,
        )  # fmt: skip
        self.pub.publish(msg)
        self.published += 1
        self.grounded += view is not None

    def depth_for_boxes(
        self, frame: dict[str, Any], image_hw: tuple[int, int]
    ) -> tuple[np.ndarray | None, np.ndarray | None]:
        """The frame's depth (metres) and K for the depth backend; (None, None), logged, when it has none."""
        if "depth" not in frame or self.intrinsics is None:
            self.fail(
                "depth-backend", "the depth backend needs each frame's depth and a CameraInfo: no boxes"
            )
            return None, None
        try:
            depth = decode_depth_bounded(frame["depth"], self.max_pixels)
        except ValueError as exc:
            self.fail("bad-depth", f"no boxes from the depth backend: {exc}")
            return None, None
        if depth.shape != image_hw:
            self.fail(
                "bad-depth", f"depth {depth.shape[1]}x{depth.shape[0]} is not the image's size: no boxes"
            )
            return None, None
        return depth, self.intrinsics.matrix()

    def ground(self, frame: dict[str, Any], boxes: np.ndarray, image_hw: tuple[int, int]) -> tuple[Any, Any]:
        """(lifted, view) of the kept boxes, or (None, None) when the frame cannot be grounded (logged)."""
        if not self.use_depth:
            return None, None
        if "depth" not in frame or "pose" not in frame:
            if not self.frames.seen["depth"] and not self.announced_no_depth:
                self.announced_no_depth = True
                self.get_logger().warning(
                    "no depth image arrived with the first frame: boxes go out without 3D positions and the "
                    "graph is appearance-only (the paper's CSR) until depth arrives"
                )
            elif self.frames.seen["depth"]:
                self.fail("no-depth", "a frame came without its depth or pose in time; published in 2D")
            return None, None
        if self.intrinsics is None:
            self.fail("no-camera-info", "no CameraInfo yet: frames are published in 2D until one arrives")
            return None, None
        try:
            depth = decode_depth_bounded(frame["depth"], self.max_pixels)
            pose = camera_pose_from_msg(frame["pose"].pose)
            if depth.shape != image_hw or (self.intrinsics.height, self.intrinsics.width) != image_hw:
                raise ValueError(
                    f"depth {depth.shape[1]}x{depth.shape[0]}, image {image_hw[1]}x{image_hw[0]} and "
                    f"CameraInfo {self.intrinsics.width}x{self.intrinsics.height} must agree"
                )
            lifted, view = ground_frame(boxes, depth, self.intrinsics, pose, self.lift)
        except ValueError as exc:
            self.fail("bad-depth", f"frame published in 2D: {exc}")
            return None, None
        return lifted, view

    def report(self, final: bool = False) -> None:
        log = final_log(self) if final else self.get_logger().info
        problems = ", ".join(f"{k} {v}" for k, v in sorted(self.failures.items())) or "none"
        log(f"{self.published} detection arrays ({self.grounded} with 3D); problems: {problems}")

    def close(self) -> None:
        self.report(final=True)


def main(args: Sequence[str] | None = None) -> int:
    return run_node(Detector, args)


if __name__ == "__main__":
    sys.exit(main())
