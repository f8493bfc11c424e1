"""encoder: image + detections (paired by stamp) -> csr_msgs/LocalGraph with the CSR features of the frame.

Node, edge and object features of all n^2 ordered box pairs come from `FrameEncoder.encode_frame`. Pairing
happens in the subscription callbacks; encoding runs in a worker thread fed by a bounded queue, so a slow
frame never blocks the subscriptions and an overload drops the oldest frames (counted) instead of growing.

Work per frame is bounded: a DetectionArray of more than max_boxes boxes keeps the max_boxes best by score
(the detector's max_detections, so the n^2 pairs stay few), and an image larger than max_image_pixels is
refused from its header before it is decoded. Ctrl-C stops the worker between two forward passes, so the
process never exits with torch still at work in another thread.
"""

from __future__ import annotations

import sys
import threading
from collections import Counter, deque
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from csr_msgs.msg import DetectionArray, LocalGraph
from rclpy.node import Node

from csr_ros.core.detections import DetectionConfig, select_detections
from csr_ros.model.checkpoint import resolve_checkpoint
from csr_ros.model.colour_signature import DEFAULT_COLOUR_WEIGHT, DEFAULT_NODE_COLOUR_WEIGHT
from csr_ros.model.inference import FrameEncoder, to_local_graph
from csr_ros.model.precision import AUTO
from csr_ros.nodes.common import RELIABLE_QOS, SENSOR_QOS, declare, declare_image_input, final_log, run_node
from csr_ros.nodes.conversions import boxes_from_msg, local_graph_to_msg, stamp_to_ns
from csr_ros.nodes.guard import CallbackGuard
from csr_ros.nodes.image_limits import ImageError, declare_max_pixels, decode_bounded
from csr_ros.nodes.stamp_cache import StampPairer

# One definition of the box budget: the detector's max_detections default.
MAX_BOXES = DetectionConfig().max_detections


class _Stopping(Exception):  # noqa: N818 - not an error: raised inside a forward pass to end the worker
    """Raised by the models' forward pre-hook once the node is stopping."""


class Encoder(Node):
    def __init__(self) -> None:
        super().__init__("encoder")
        image_type, image_topic = declare_image_input(self)
        det_topic = declare(self, "detections_topic", "csr/detections", "DetectionArray topic")
        out_topic = declare(self, "local_graph_topic", "csr/local_graph", "output LocalGraph topic")
        scene = declare(self, "scene_checkpoint", "", "scene encoder checkpoint ('' = the shipped one)")
        objects = declare(self, "object_checkpoint", "", "object encoder checkpoint ('' = the shipped one)")
        device = declare(self, "device", "cpu", "torch device: cpu, cuda, cuda:1, ...")
        bf16 = declare(self, "bf16", True, "bf16 autocast where the hardware has it (CUDA, CPUs with AMX or "
                       "AVX512-BF16), fp32 elsewhere; false: always fp32")  # fmt: skip
        batch = int(declare(self, "batch_size", 100, "box pairs per encoder forward pass"))
        colour = float(declare(self, "colour_weight", DEFAULT_COLOUR_WEIGHT, "weight in [0, 1) of each box's "
                               "colour signature in its object feature (0: the object encoder's alone, the "
                               "paper's)"))  # fmt: skip
        node_colour = float(declare(self, "node_colour_weight", DEFAULT_NODE_COLOUR_WEIGHT,
                                    "weight in [0, 1) of each box's colour signature in its node feature, "
                                    "which the graph builder matches (0: the scene encoder's alone, the "
                                    "paper's)"))  # fmt: skip
        threads = int(declare(self, "threads", 0, "torch CPU threads (0: torch's default)"))
        self.queue_size = int(declare(self, "queue_size", 8, "frames waiting for the encoder; beyond, "
                                      "the oldest is dropped"))  # fmt: skip
        cache = int(declare(self, "cache_size", 50, "unpaired messages held per stream"))
        self.max_boxes = int(declare(self, "max_boxes", MAX_BOXES, "keep at most this many boxes of a frame, "
                                     "best score first (0: all); the encoder sees n^2 pairs"))  # fmt: skip
        self.max_pixels = declare_max_pixels(self)
        if self.queue_size < 1:
            raise ValueError(f"queue_size must be >= 1, got {self.queue_size}")
        if threads > 0:
            torch.set_num_threads(threads)
        scene_path, object_path = resolve_checkpoint(scene, "scene"), resolve_checkpoint(objects, "object")
        # Emulated bf16 (AVX2-only CPUs) is several times slower than fp32: true means "where it is fast".
        precision = AUTO if bf16 else False
        self.encoder = FrameEncoder(
            scene_path,
            object_path,
            device=device,
            batch_size=batch,
            bf16=precision,
            colour_weight=colour,
            node_colour_weight=node_colour,
        )
        for model in (self.encoder.scene_model, self.encoder.object_model):
            model.register_forward_pre_hook(self._stop_check)
        self.pairer = StampPairer(cache, ("image", "detections"))
        self.queue: deque[tuple[Any, DetectionArray]] = deque()
        self.ready = threading.Condition()
        self.stopping = False
        self.dropped_queue_full = 0
        self.truncated = 0
        self.skipped: Counter[str] = Counter()
        self.published = 0
        self.pub = self.create_publisher(LocalGraph, out_topic, RELIABLE_QOS)
        self.guard = guard = CallbackGuard(self)
        guard.subscribe(image_type, image_topic, self.on_image, SENSOR_QOS)
        guard.subscribe(DetectionArray, det_topic, self.on_detections, RELIABLE_QOS)
        self.worker = threading.Thread(target=self.work, name="encoder-worker", daemon=True)
        self.worker.start()
        self.create_timer(10.0, self.report)
        fallback = " (bf16 on, but this hardware has no fast bf16)" if bf16 and not self.encoder.bf16 else ""
        self.get_logger().info(
            f"{image_topic} + {det_topic} -> {out_topic}; scene {scene_path}, object {object_path}, "
            f"device {device}, {'bf16' if self.encoder.bf16 else 'fp32'}{fallback}, batch {batch}, "
            f"queue {self.queue_size}, colour weight {colour:g}"
        )

    def on_image(self, msg: Any) -> None:
        self._paired(self.pairer.add("image", stamp_to_ns(msg.header.stamp), msg))

    def on_detections(self, msg: DetectionArray) -> None:
        self._paired(self.pairer.add("detections", stamp_to_ns(msg.header.stamp), self.capped(msg)))

    def capped(self, msg: DetectionArray) -> DetectionArray:
        """`msg`, or a copy with only its max_boxes best-scored detections (in their order), logged once."""
        n = len(msg.detections)
        if self.max_boxes <= 0 or n <= self.max_boxes:
            return msg
        scores = np.nan_to_num(np.array([d.score for d in msg.detections], np.float64), nan=-np.inf)
        keep = select_detections(np.zeros((n, 4)), scores, 0.0, self.max_boxes)
        if self.truncated == 0:
            self.get_logger().warning(
                f"a DetectionArray of {n} boxes keeps its max_boxes {self.max_boxes} best by score (further "
                "truncations are only counted)"
            )
        self.truncated += 1
        return DetectionArray(
            header=msg.header, image_width=msg.image_width, image_height=msg.image_height,
            detections=[msg.detections[int(k)] for k in keep], view=msg.view,
        )  # fmt: skip

    def _stop_check(self, *_: Any) -> None:
        if self.stopping:
            raise _Stopping

    def _paired(self, pair: tuple[Any, DetectionArray] | None) -> None:
        if pair is None:
            return
        with self.ready:
            self.queue.append(pair)
            while len(self.queue) > self.queue_size:
                self.queue.popleft()
                self.dropped_queue_full += 1
            self.ready.notify()

    def skip(self, cause: str, detail: str) -> None:
        """Count a skipped frame; log its cause the first time only."""
        if self.skipped[cause] == 0:
            self.get_logger().warning(f"skipping frame: {detail} (further '{cause}' frames are only counted)")
        self.skipped[cause] += 1

    def work(self) -> None:
        while True:
            with self.ready:
                while not self.queue and not self.stopping:
                    self.ready.wait()
                if self.stopping:
                    return
                image_msg, detections = self.queue.popleft()
            try:
                self.encode(image_msg, detections)
            except _Stopping:
                return
            except Exception as exc:  # keep the worker alive whatever one frame does
                self.skip(type(exc).__name__, f"{type(exc).__name__}: {exc}")

    def encode(self, image_msg: Any, detections: DetectionArray) -> None:
        try:
            rgb = decode_bounded(image_msg, self.max_pixels)
        except ImageError as exc:
            self.skip(f"image:{exc.cause}", str(exc))
            return
        boxes = boxes_from_msg(detections)
        if not np.all(np.isfinite(boxes)):
            self.skip("nan-boxes", "detections hold NaN or infinite coordinates")
            return
        try:
            features = self.encoder.encode_frame(rgb, boxes)
        except ValueError as exc:  # degenerate boxes
            self.skip("bad-boxes", str(exc))
            return
        ids = np.array([d.instance_id for d in detections.detections], np.int64)
        local = to_local_graph(features, 0, instance_ids=ids)
        self.pub.publish(local_graph_to_msg(local, detections))
        self.published += 1

    def report(self, final: bool = False) -> None:
        skipped = ", ".join(f"{k} {v}" for k, v in sorted(self.skipped.items())) or "none"
        log = final_log(self) if final else self.get_logger().info
        log(
            f"{self.published} local graphs; dropped: queue full {self.dropped_queue_full}, unpaired "
            f"{sum(self.pairer.evicted.values())}; truncated to max_boxes {self.truncated}; "
            f"skipped: {skipped}"
        )

    def close(self) -> None:
        with self.ready:
            self.stopping = True
            self.ready.notify_all()
        # The worker ends at its next forward pass (_stop_check): joined, no thread is left in torch when the
        # interpreter exits (which printed "terminate called without an active exception").
        self.worker.join(timeout=60.0)
        self.report(final=True)


def main(args: Sequence[str] | None = None) -> int:
    return run_node(Encoder, args)


if __name__ == "__main__":
    sys.exit(main())
