"""annotator: the camera image with every detection boxed and labelled with its global node id; objects the
latest change report flags as moved are drawn in red. Publishes sensor_msgs/Image (rgb8) for rqt or Foxglove.

Inputs are paired by stamp: image + csr/detections + csr/graph_updates (whose assignment is per detection).
"""

from __future__ import annotations

import sys
from collections import Counter
from collections.abc import Sequence
from typing import Any

import numpy as np
from csr_msgs.msg import ChangeReport, DetectionArray, GraphUpdate
from rclpy.node import Node
from sensor_msgs.msg import Image

from csr_ros.nodes.common import (
    RELIABLE_QOS,
    SENSOR_QOS,
    SNAPSHOT_QOS,
    declare,
    declare_image_input,
    run_node,
)
from csr_ros.nodes.conversions import boxes_from_msg, stamp_to_ns
from csr_ros.nodes.guard import CallbackGuard
from csr_ros.nodes.image_limits import ImageError, declare_max_pixels, decode_bounded
from csr_ros.nodes.stamp_cache import StampPairer
from csr_ros.viz.episode_figure import GREEN, RED, label_boxes


class Annotator(Node):
    def __init__(self) -> None:
        super().__init__("annotator")
        image_type, image_topic = declare_image_input(self)
        out_topic = declare(self, "annotated_topic", "csr/annotated_image", "output image topic")
        self.scale = int(declare(self, "scale", 2, "upscale factor of the output image"))
        cache = int(declare(self, "cache_size", 50, "unpaired messages held per stream"))
        self.max_pixels = declare_max_pixels(self)
        if self.scale < 1:
            raise ValueError(f"scale must be >= 1, got {self.scale}")
        self.frames = StampPairer(cache, ("image", "detections"))
        self.updates = StampPairer(cache, ("frame", "update"))
        self.moved: dict[tuple[str, int], set[int]] = {}  # (episode, phase) -> node ids flagged as moved
        self.skipped: Counter[str] = Counter()
        self.pub = self.create_publisher(Image, out_topic, SENSOR_QOS)
        self.guard = guard = CallbackGuard(self)
        guard.subscribe(image_type, image_topic, self.on_image, SENSOR_QOS)
        guard.subscribe(DetectionArray, "csr/detections", self.on_detections, RELIABLE_QOS)
        guard.subscribe(GraphUpdate, "csr/graph_updates", self.on_update, RELIABLE_QOS)
        guard.subscribe(ChangeReport, "csr/changes", self.on_changes, SNAPSHOT_QOS)
        self.get_logger().info(f"{image_topic} + csr/detections + csr/graph_updates -> {out_topic}")

    def on_image(self, msg: Any) -> None:
        self._frame(self.frames.add("image", stamp_to_ns(msg.header.stamp), msg))

    def on_detections(self, msg: DetectionArray) -> None:
        self._frame(self.frames.add("detections", stamp_to_ns(msg.header.stamp), msg))

    def _frame(self, pair: tuple[Any, DetectionArray] | None) -> None:
        if pair is not None:
            self._draw(self.updates.add("frame", stamp_to_ns(pair[0].header.stamp), pair))

    def on_update(self, msg: GraphUpdate) -> None:
        self._draw(self.updates.add("update", stamp_to_ns(msg.header.stamp), msg))

    def skip(self, cause: str, detail: str) -> None:
        """Count a frame not annotated; log its cause the first time only."""
        if self.skipped[cause] == 0:
            self.get_logger().warning(f"cannot annotate: {detail} (further '{cause}' are only counted)")
        self.skipped[cause] += 1

    def on_changes(self, msg: ChangeReport) -> None:
        self.moved[(msg.episode_id, 0)] = {m.walkthrough_node_id for m in msg.matches if m.moved}
        self.moved[(msg.episode_id, 1)] = {m.unshuffle_node_id for m in msg.matches if m.moved}

    def _draw(self, pair: tuple[tuple[Any, DetectionArray], GraphUpdate] | None) -> None:
        if pair is None:
            return
        (image_msg, detections), update = pair
        try:
            rgb = decode_bounded(image_msg, self.max_pixels)
        except ImageError as exc:
            self.skip(f"image:{exc.cause}", str(exc))
            return
        boxes = boxes_from_msg(detections)
        nodes = np.asarray(update.assignment, np.int64)
        if len(nodes) != len(boxes):
            return  # the update belongs to another detection set: nothing sensible to draw
        if not np.all(np.isfinite(boxes)):
            self.skip("nan-boxes", "detections hold NaN or infinite coordinates")
            return
        h, w = rgb.shape[:2]  # boxes far outside the image would overflow OpenCV's int coordinates
        boxes = np.clip(boxes, -1.0, np.array([w, h, w, h], np.float32) + 1.0)
        moved = self.moved.get((update.episode_id, int(update.phase)), set())
        colors = [RED if int(n) in moved else GREEN for n in nodes]
        out = label_boxes(rgb, boxes, [str(int(n)) for n in nodes], colors, self.scale)
        msg = Image(header=image_msg.header, height=out.shape[0], width=out.shape[1], encoding="rgb8",
                    step=out.shape[1] * 3, data=out.tobytes())  # fmt: skip
        self.pub.publish(msg)


def main(args: Sequence[str] | None = None) -> int:
    return run_node(Annotator, args)


if __name__ == "__main__":
    sys.exit(main())
