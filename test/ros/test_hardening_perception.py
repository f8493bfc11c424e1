"""Issue 20, perception rows, in real node processes: each hostile input is refused with one clear log line
per cause and counted, the node's peak memory stays under 1.5 GB, and a valid message after it is answered.

1. a CompressedImage with empty data (detector, encoder, annotator);
2. a decodable image under 8 px: a 4x4 PNG, a raw 0x0 and 1x1 (detector);
8. a DetectionArray of 150 and of 10,000 boxes (encoder: keeps its max_boxes best by score);
9. an image that decodes to 20000 x 20000, refused from its header: the 1.17 MB PNG (in-process: a best-effort
   subscription loses a message of over ~512 kB on these wheels' Fast DDS) and a 631-byte JPEG (detector,
   encoder, annotator);
14. SIGINT to a busy encoder: a clean exit, no "terminate called without an active exception".
"""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

import pytest

from test.ros.hardening_helpers import (
    assert_alive,
    compressed,
    detections,
    header,
    jpeg_bomb,
    node_with_peer,
    peak_rss_mb,
    png,
    png_bomb,
    raw,
    scene_rgb,
    send_until_logged,
)
from test.ros_helpers import RELIABLE, REPO_ROOT, NodeProcess, node_command, processes, ros_peer

MEMORY_CEILING_MB = 1536.0
IMAGE = "camera/image_raw/compressed"


def _answered(peer, sends: list, got: list, stamp_ns: int, proc: NodeProcess) -> None:  # noqa: ANN001
    """Each (publisher, message) of `sends`, again and again, until a message stamped stamp_ns is in `got`."""
    stamped = lambda: any(m.header.stamp.nanosec == stamp_ns for m in got)  # noqa: E731
    for _ in range(5):
        for pub, msg in sends:
            pub.publish(msg)
        if peer.spin_until(stamped, timeout=20.0):
            return
    raise AssertionError(proc.log())


def _stopped_cleanly(proc: NodeProcess, *logged: str) -> str:
    """Stop `proc` (if running) with SIGINT: exit 0, no traceback, each of `logged` in its log once."""
    assert proc.stop() == 0, proc.log()
    log = proc.log()
    assert "Traceback" not in log and "terminate called" not in log, log
    for line in logged:
        assert log.count(line) == 1, (line, log)
    return log


def test_detector_refuses_empty_tiny_and_huge_images_then_detects(
    ros_env: dict[str, str], tmp_path: Path
) -> None:
    from csr_msgs.msg import DetectionArray
    from sensor_msgs.msg import CompressedImage, Image

    with processes(ros_env, tmp_path) as start:
        detector = start("detector", node_command("detector", "use_depth:=false"))
        raw_params = ("use_depth:=false", "compressed_image:=false", "image_topic:=camera/image_raw",
                      "detections_topic:=csr/detections_raw")  # fmt: skip
        raw_command = node_command("detector", *raw_params) + ["-r", "__node:=detector_raw"]
        raw_detector = start("detector_raw", raw_command)
        detector.wait_for_log(r"-> csr/detections")
        raw_detector.wait_for_log(r"-> csr/detections")
        with ros_peer(ros_env) as peer:
            got: list[DetectionArray] = []
            got_raw: list[DetectionArray] = []
            subs = [peer.create_subscription(DetectionArray, topic, out.append, RELIABLE)
                    for topic, out in (("csr/detections", got), ("csr/detections_raw", got_raw))]  # fmt: skip
            pub = peer.create_publisher(CompressedImage, IMAGE, RELIABLE)
            raw_pub = peer.create_publisher(Image, "camera/image_raw", RELIABLE)
            assert peer.wait_connected(pub, raw_pub, *subs)
            send_until_logged(peer, pub, compressed(1, b""), detector, r"compressed image with empty data")
            tiny = compressed(2, png(scene_rgb()[:4, :4]))
            send_until_logged(peer, pub, tiny, detector, r"4x4 is under 8 px")
            send_until_logged(
                peer, pub, compressed(3, jpeg_bomb()), detector, r"20000x20000 .* max_image_pixels"
            )
            send_until_logged(peer, raw_pub, raw(4, 0, 0), raw_detector, r"0x0 is under 8 px")
            send_until_logged(peer, raw_pub, raw(5, 1, 1), raw_detector, r"too-small' problems")
            assert peak_rss_mb(detector) < MEMORY_CEILING_MB, peak_rss_mb(detector)
            assert_alive(raw_detector)
            _answered(peer, [(pub, compressed(6, png(scene_rgb())))], got, 6, detector)
            _answered(peer, [(raw_pub, raw(7, 224, 224, scene_rgb().tobytes()))], got_raw, 7, raw_detector)
            rss = peak_rss_mb(detector)
        assert rss < MEMORY_CEILING_MB, rss
        print(f"detector peak RSS under rows 1, 2, 9: {rss:.0f} MiB")
        assert {m.header.stamp.nanosec for m in got} == {6}  # nothing for the refused ones
        log = _stopped_cleanly(detector, "skipping image: compressed image with empty data")
        assert "image:empty " in log and "image:too-small " in log and "image:too-large " in log, log
        _stopped_cleanly(raw_detector, "skipping image: image 0x0 is under 8 px on a side")


def test_encoder_caps_boxes_and_refuses_huge_and_empty_images(
    ros_env: dict[str, str], tmp_path: Path
) -> None:
    from csr_msgs.msg import DetectionArray, LocalGraph
    from sensor_msgs.msg import CompressedImage

    frame = png(scene_rgb())
    publish = [(CompressedImage, IMAGE), (DetectionArray, "csr/detections")]
    listen = (LocalGraph, "csr/local_graph", RELIABLE)
    with node_with_peer(ros_env, tmp_path, "encoder", ["threads:=1"], publish, listen) as connected:
        encoder, peer, got, (image_pub, det_pub) = connected
        # Row 9 and row 1: refused from the header, before any decoding.
        det_pub.publish(detections(10, 3))
        send_until_logged(peer, image_pub, compressed(10, jpeg_bomb()), encoder, r"over max_image_pixels")
        det_pub.publish(detections(11, 3))
        send_until_logged(peer, image_pub, compressed(11, b""), encoder, r"compressed image with empty")
        # Row 8: 150 boxes, then 10,000: each keeps its 20 best by score.
        for stamp, n in ((12, 150), (13, 10_000)):
            many = detections(stamp, n, seed=stamp)
            det_pub.publish(many)
            _answered(peer, [(image_pub, compressed(stamp, frame))], got, stamp, encoder)
            best = sorted((d.score for d in many.detections), reverse=True)[:20]
            kept = [g for g in got if g.header.stamp.nanosec == stamp][0].detections.detections
            assert sorted((d.score for d in kept), reverse=True) == pytest.approx(best)
        det_pub.publish(detections(14, 2))
        _answered(peer, [(image_pub, compressed(14, frame))], got, 14, encoder)
        rss = peak_rss_mb(encoder)
        print(f"encoder peak RSS under rows 1, 8, 9: {rss:.0f} MiB")
        assert rss < MEMORY_CEILING_MB, rss
        assert [len(g.detections.detections) for g in got] == [20, 20, 2]
        log = _stopped_cleanly(encoder, "keeps its max_boxes 20 best by score")
    assert "truncated to max_boxes 2;" in log and "image:too-large 1" in log and "image:empty 1" in log, log


def _cpu_ticks(proc: NodeProcess) -> int:
    """utime + stime of the process, in clock ticks."""
    fields = Path(f"/proc/{proc.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
    return int(fields[11]) + int(fields[12])


def test_sigint_to_a_busy_encoder_exits_cleanly(ros_env: dict[str, str], tmp_path: Path) -> None:
    from csr_msgs.msg import DetectionArray
    from sensor_msgs.msg import CompressedImage

    from csr_ros.model.checkpoint import save_checkpoint
    from csr_ros.model.encoder import CSREncoder, get_config

    publish = [(CompressedImage, IMAGE), (DetectionArray, "csr/detections")]
    # No cap, and a per-pair encoder (the shipped shared trunk takes every pair from one pass): 150 boxes are
    # 22,350 ResNet passes, minutes of work on one thread.
    config = get_config("fast")
    per_pair = save_checkpoint(tmp_path / "per_pair.pt", CSREncoder(config), config, {"kind": "scene"})
    params = ["threads:=1", "max_boxes:=0", f"scene_checkpoint:={per_pair}", f"object_checkpoint:={per_pair}"]
    with node_with_peer(ros_env, tmp_path, "encoder", params, publish) as connected:
        encoder, peer, _, (image_pub, det_pub) = connected
        det_pub.publish(detections(20, 150))
        before = _cpu_ticks(encoder)
        # Busy: its CPU time grows by 2 s (clock ticks of 10 ms) after the frame is sent.
        busy = lambda: _cpu_ticks(encoder) > before + 200  # noqa: E731
        assert peer.publish_until(image_pub, compressed(20, png(scene_rgb())), busy), encoder.log()
        assert_alive(encoder)
        encoder.proc.send_signal(signal.SIGINT)
        assert encoder.wait(timeout=120) == 0, encoder.log()
        log = _stopped_cleanly(encoder)
    assert "0 local graphs" in log, log  # its final report


def test_annotator_refuses_an_empty_image_then_annotates(ros_env: dict[str, str], tmp_path: Path) -> None:
    from csr_msgs.msg import DetectionArray, GraphUpdate
    from sensor_msgs.msg import CompressedImage, Image

    from csr_ros.nodes.common import SENSOR_QOS

    publish = [
        (CompressedImage, IMAGE),
        (DetectionArray, "csr/detections"),
        (GraphUpdate, "csr/graph_updates"),
    ]
    listen = (Image, "csr/annotated_image", SENSOR_QOS)
    # scale 1: a 224 x 224 output (150 kB); best effort loses messages of over ~512 kB on these wheels.
    with node_with_peer(ros_env, tmp_path, "annotator", ["scale:=1"], publish, listen) as connected:
        annotator, peer, got, (image_pub, det_pub, update_pub) = connected
        for stamp, data, cause in (
            (30, b"", "empty"),
            (31, jpeg_bomb(), "too-large"),
            (32, png(scene_rgb()), ""),
        ):
            frame = [
                (det_pub, detections(stamp, 1)),
                (update_pub, GraphUpdate(header=header(stamp), assignment=[0])),
            ]
            if cause:
                for pub, msg in frame:
                    pub.publish(msg)
                send_until_logged(peer, image_pub, compressed(stamp, data), annotator, f"'image:{cause}'")
            else:  # each try sends the whole frame: an image pairs once
                _answered(peer, [*frame, (image_pub, compressed(stamp, data))], got, stamp, annotator)
        assert got[0].width == 224
        assert peak_rss_mb(annotator) < MEMORY_CEILING_MB, peak_rss_mb(annotator)
        _stopped_cleanly(annotator, "cannot annotate: compressed image with empty data")


def test_image_limits_refuse_bombs_and_lying_headers_before_decoding() -> None:
    # In a fresh process: a pytest worker's peak memory is that of every test file it ran before this one.
    code = "from test.ros.test_hardening_perception import decode_checks; decode_checks()"
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True, text=True,
                            timeout=300)  # fmt: skip
    assert result.returncode == 0, result.stdout + result.stderr
    peak_mb = int(result.stdout.split("peak_rss_kb")[-1]) / 1024
    assert peak_mb < MEMORY_CEILING_MB, peak_mb


def decode_checks() -> None:
    """The bombs, a lying header and a good image through decode_bounded; prints this process's peak RSS."""
    from csr_ros.nodes.image_limits import ImageError, decode_bounded

    for data in (png_bomb(), jpeg_bomb()):
        with pytest.raises(ImageError, match=r"20000x20000 \(400000000 px\) is over max_image_pixels"):
            decode_bounded(compressed(1, data))
    # A header that announces less than the data holds is refused after decoding, whatever it decoded to.
    small = bytearray(png(scene_rgb()[:20, :30]))
    small[16:24] = (8).to_bytes(4, "big") * 2
    with pytest.raises(ImageError) as refused:
        decode_bounded(compressed(2, bytes(small)))
    assert refused.value.cause == "undecodable"
    assert decode_bounded(compressed(3, png(scene_rgb()))).shape == (224, 224, 3)
    # VmHWM, not getrusage's ru_maxrss: that survives fork and exec, so it would be the pytest worker's peak
    status = Path("/proc/self/status").read_text()
    print("peak_rss_kb", status.split("VmHWM:")[1].split()[0])
