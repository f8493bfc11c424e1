"""detector: camera image in, csr_msgs/DetectionArray out, stamped with the image's stamp.

Backends:
- `learned` (default): the class-agnostic CenterNet of csr_ros.model.detect (shipped checkpoint), boxes with
  an objectness score >= score_threshold;
- `gt`: the bag's ground-truth boxes (/csr/gt/detections), paired with each image by stamp;
- `proposals`: classical OpenCV proposals (colour segments and edge contours), the baseline.
The boxes are then filtered (min_area, max_detections, best score first) by the same function the in-process
pipeline uses. Zero boxes give an empty DetectionArray, which downstream turns into an empty local graph.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from typing import Any

import numpy as np
from csr_msgs.msg import DetectionArray
from rclpy.node import Node
from sensor_msgs.msg import CompressedImage, Image

from csr_ros.bag.reader import decode_image
from csr_ros.conversions import detections_to_msg, stamp_to_ns
from csr_ros.core.phase_map import select_detections
from csr_ros.model.proposals import propose
from csr_ros.nodes.common import RELIABLE_QOS, SENSOR_QOS, declare, run_node
from csr_ros.stamp_cache import StampPairer

BACKENDS = ("learned", "gt", "proposals")


class Detector(Node):
    def __init__(self) -> None:
        super().__init__("detector")
        self.backend = declare(self, "backend", "learned", f"where boxes come from: {', '.join(BACKENDS)}")
        compressed = declare(self, "compressed_image", True, "subscribe to a sensor_msgs/CompressedImage "
                             "(true) or a raw sensor_msgs/Image (false) on image_topic")  # fmt: skip
        image_topic = declare(self, "image_topic", "camera/image_raw/compressed", "camera image topic")
        gt_topic = declare(self, "gt_topic", "csr/gt/detections", "ground-truth boxes (backend gt)")
        out_topic = declare(self, "detections_topic", "csr/detections", "output DetectionArray topic")
        self.min_area = float(declare(self, "min_area", 200.0, "drop boxes smaller than this (pixels)"))
        self.max_detections = int(declare(self, "max_detections", 20, "keep at most this many boxes, best "
                                          "score first (0: all); the encoder sees n^2 pairs"))  # fmt: skip
        cache = int(declare(self, "cache_size", 50, "unpaired messages held per stream (backend gt)"))
        checkpoint = declare(self, "checkpoint", "", "learned backend: detector checkpoint ('' = shipped)")
        score = float(declare(self, "score_threshold", 0.3, "learned backend: minimum objectness score"))
        threads = int(declare(self, "threads", 1, "learned backend: torch CPU threads (0: torch's default)"))
        if self.backend not in BACKENDS:
            raise ValueError(f"detector backend {self.backend!r} is not available; choose one of {BACKENDS}")
        if self.min_area < 0:
            raise ValueError(f"min_area must be >= 0, got {self.min_area}")
        self.model = None
        if self.backend == "learned":
            import torch

            from csr_ros.model.detect import LearnedDetector, shipped_detector

            if threads > 0:
                torch.set_num_threads(threads)
            path = checkpoint or shipped_detector()
            self.model = LearnedDetector(path, score_threshold=score, max_detections=0)
        self.failures: dict[str, int] = {}
        self.pairer = StampPairer(cache, ("image", "gt"))
        self.pub = self.create_publisher(DetectionArray, out_topic, RELIABLE_QOS)
        image_type = CompressedImage if compressed else Image
        self.create_subscription(image_type, image_topic, self.on_image, SENSOR_QOS)
        if self.backend == "gt":
            self.create_subscription(DetectionArray, gt_topic, self.on_gt, RELIABLE_QOS)
        self.published = 0
        source = f"{image_topic} + {gt_topic}" if self.backend == "gt" else image_topic
        self.get_logger().info(
            f"backend {self.backend}: {source} -> {out_topic} "
            f"(min_area {self.min_area:g} px, max_detections {self.max_detections})"
        )

    def on_image(self, msg: Any) -> None:
        if self.backend != "gt":
            self.detect(msg)
            return
        pair = self.pairer.add("image", stamp_to_ns(msg.header.stamp), msg)
        if pair is not None:
            self.publish(*pair)

    def detect(self, msg: Any) -> None:
        """Backends learned and proposals: boxes from the image itself."""
        try:
            rgb = decode_image(msg)
        except ValueError as exc:
            cause = getattr(msg, "encoding", None) or getattr(msg, "format", "?")
            if cause not in self.failures:
                self.get_logger().warning(f"skipping image: {exc} (further ones are only counted)")
            self.failures[cause] = self.failures.get(cause, 0) + 1
            return
        boxes, scores = self.model.detect(rgb) if self.model is not None else propose(rgb)
        keep = select_detections(boxes, scores, self.min_area, self.max_detections)
        h, w = rgb.shape[:2]
        self.pub.publish(detections_to_msg(boxes[keep], msg.header, w, h, scores=scores[keep]))
        self.published += 1

    def on_gt(self, msg: DetectionArray) -> None:
        pair = self.pairer.add("gt", stamp_to_ns(msg.header.stamp), msg)
        if pair is not None:
            self.publish(*pair)

    def publish(self, image: Any, gt: DetectionArray) -> None:
        dets = gt.detections
        boxes = np.array([[d.x_min, d.y_min, d.x_max, d.y_max] for d in dets], np.float64).reshape(-1, 4)
        if not np.all(np.isfinite(boxes)):
            self.get_logger().warning(
                f"ground-truth boxes at {stamp_to_ns(gt.header.stamp)} ns hold NaN/inf; skipped"
            )
            return
        keep = select_detections(boxes, [d.score for d in dets], self.min_area, self.max_detections)
        out = DetectionArray(
            header=image.header,
            image_width=gt.image_width,
            image_height=gt.image_height,
            detections=[dets[int(k)] for k in keep],
        )
        self.pub.publish(out)
        self.published += 1


def main(args: Sequence[str] | None = None) -> int:
    return run_node(Detector, args)


if __name__ == "__main__":
    sys.exit(main())
