"""Images from a topic are checked before they are decoded: the size a compressed image decodes to is read
from its header (PNG IHDR, JPEG SOF marker), a raw image's from its fields against its data length, and an
image over `max_image_pixels`, under the node's minimum side, empty or of a format whose size cannot be read
is refused with an `ImageError` naming its cause. A 1 MB PNG of 20000 x 20000 pixels therefore costs nothing.

Depth images (compressedDepth: a 12-byte header, then a PNG) are checked the same way.
"""

from __future__ import annotations

import struct
from typing import Any

import numpy as np
from rclpy.node import Node

from csr_ros.bag.encoding import DEPTH_CONFIG_HEADER
from csr_ros.bag.reader import decode_depth, decode_image
from csr_ros.nodes.common import declare

# The default ceiling on width * height: 4096 x 4096 (50 MB as RGB), far above any camera the graph is for.
MAX_IMAGE_PIXELS = 4096 * 4096
# The learned detector's smallest input side (csr_ros.model.detect.ObjectDetector.detect refuses less).
MIN_DETECT_SIDE = 8

_PNG = b"\x89PNG\r\n\x1a\n"
# JPEG start-of-frame markers (they hold the frame's size); C4 (DHT), C8 (JPG) and CC (DAC) are not frames.
_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
# Markers without a length field.
_STANDALONE = {0x01, *range(0xD0, 0xD9)}
_RAW_CHANNELS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}
_DEPTH_BYTES = {"16UC1": 2, "mono16": 2, "32FC1": 4}


class ImageError(ValueError):
    """An image refused before decoding; `cause` is a short key to count it by."""

    def __init__(self, cause: str, detail: str) -> None:
        super().__init__(detail)
        self.cause = cause


def _buffer(data: Any) -> bytes | memoryview:
    if isinstance(data, bytes | bytearray):
        return data
    if isinstance(data, np.ndarray):
        return memoryview(np.ascontiguousarray(data, np.uint8)).cast("B")
    try:
        return memoryview(data).cast("B")  # array.array('B'), memoryview
    except TypeError:
        return bytes(data)


def _png_size(buf: bytes | memoryview) -> tuple[int, int]:
    if len(buf) < 24 or bytes(buf[12:16]) != b"IHDR":
        raise ImageError("bad-header", "PNG without a complete IHDR chunk")
    width, height = struct.unpack(">II", bytes(buf[16:24]))
    return width, height


def _jpeg_size(buf: bytes | memoryview) -> tuple[int, int]:
    i, n = 2, len(buf)
    while i + 4 <= n:
        if buf[i] != 0xFF:
            raise ImageError("bad-header", f"JPEG marker expected at byte {i}")
        marker = buf[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in _STANDALONE:
            i += 2
            continue
        if marker == 0xD9 or marker == 0xDA:  # end of image, or scan data before any frame header
            break
        length = (buf[i + 2] << 8) | buf[i + 3]
        if marker in _SOF:
            if i + 9 > n:
                break
            height = (buf[i + 5] << 8) | buf[i + 6]
            width = (buf[i + 7] << 8) | buf[i + 8]
            return width, height
        if length < 2:
            raise ImageError("bad-header", f"JPEG segment of length {length} at byte {i}")
        i += 2 + length
    raise ImageError("bad-header", "JPEG without a frame header (SOF) before its scan data")


def compressed_size(data: Any) -> tuple[int, int]:
    """(width, height) that PNG or JPEG bytes decode to, from the header alone; ImageError otherwise."""
    buf = _buffer(data)
    if len(buf) == 0:
        raise ImageError("empty", "compressed image with empty data")
    if bytes(buf[:8]) == _PNG:
        return _png_size(buf)
    if bytes(buf[:2]) == b"\xff\xd8":
        return _jpeg_size(buf)
    raise ImageError("format", f"compressed image is neither PNG nor JPEG (starts {bytes(buf[:4]).hex()})")


def check_size(width: int, height: int, max_pixels: int, min_side: int, what: str = "image") -> None:
    """ImageError for an image under min_side on a side, or over max_pixels (<= 0: no ceiling)."""
    if width < min_side or height < min_side:
        raise ImageError("too-small", f"{what} {width}x{height} is under {min_side} px on a side")
    if max_pixels > 0 and width * height > max_pixels:
        raise ImageError(
            "too-large",
            f"{what} {width}x{height} ({width * height} px) is over max_image_pixels {max_pixels}: not "
            "decoded",
        )


def image_size(msg: Any) -> tuple[int, int]:
    """(width, height) of a sensor_msgs Image or CompressedImage, without decoding it. A raw image's data
    must hold height rows of step >= width * channels bytes."""
    if hasattr(msg, "format"):
        return compressed_size(msg.data)
    width, height, step = int(msg.width), int(msg.height), int(msg.step)
    channels = _RAW_CHANNELS.get(msg.encoding)
    if channels is None:
        raise ImageError("encoding", f"unsupported image encoding {msg.encoding!r}")
    size = len(_buffer(msg.data))
    if step < width * channels or size < step * height:
        raise ImageError(
            "short-data",
            f"image data too short: {size} bytes for {width}x{height} {msg.encoding}, step {step}",
        )
    return width, height


def decode_bounded(msg: Any, max_pixels: int = MAX_IMAGE_PIXELS, min_side: int = 1) -> np.ndarray:
    """decode_image (H, W, 3) uint8 RGB of an image that passes the checks above; ImageError for one that
    does not, or ImageError('undecodable') for one whose header is fine but whose data does not decode."""
    width, height = image_size(msg)
    check_size(width, height, max_pixels, min_side)
    try:
        rgb = decode_image(msg)
    except ValueError as exc:
        raise ImageError("undecodable", str(exc)) from None
    if rgb.shape[:2] != (height, width):  # the header lied: refuse what it did not announce
        raise ImageError(
            "undecodable", f"image decoded to {rgb.shape[1]}x{rgb.shape[0]}, its header says {width}x{height}"
        )
    return rgb


def depth_size(msg: Any) -> tuple[int, int]:
    """(width, height) of a depth Image or compressedDepth CompressedImage, without decoding it."""
    if not hasattr(msg, "format"):
        b = _DEPTH_BYTES.get(msg.encoding, 1)
        width, height = int(msg.width), int(msg.height)
        if len(_buffer(msg.data)) < width * height * b:
            raise ImageError("short-data", f"depth data too short for {width}x{height} {msg.encoding}")
        return width, height
    buf = _buffer(msg.data)
    if len(buf) <= DEPTH_CONFIG_HEADER.size:
        raise ImageError("empty", f"compressed depth of {len(buf)} bytes: no image after its header")
    return compressed_size(buf[DEPTH_CONFIG_HEADER.size :])


def decode_depth_bounded(msg: Any, max_pixels: int = MAX_IMAGE_PIXELS) -> np.ndarray:
    """decode_depth of a depth image within max_pixels; ImageError otherwise."""
    width, height = depth_size(msg)
    check_size(width, height, max_pixels, 1, "depth image")
    return decode_depth(msg)


def declare_max_pixels(node: Node) -> int:
    """The node's `max_image_pixels` parameter."""
    return int(declare(node, "max_image_pixels", MAX_IMAGE_PIXELS, "refuse an image (width x height) larger "
                       "than this, read from its header before decoding (0: no limit)"))  # fmt: skip
