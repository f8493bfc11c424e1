"""How the recorded (and live) camera data is encoded: the image and depth formats of sensor_msgs messages.

- JPEG: ``CompressedImage`` with format ``JPEG_FORMAT`` (``"rgb8; jpeg compressed bgr8"``, the string
  compressed_image_transport writes); the JPEG holds BGR pixels, as every JPEG written by OpenCV-based ROS
  code does.
- compressedDepth: ``CompressedImage`` with format ``COMPRESSED_DEPTH_FORMAT`` in
  compressed_depth_image_transport's layout: its 12-byte ConfigHeader, then the PNG of the 16-bit image.
- raw depth: ``Image`` with encoding ``DEPTH_ENCODING`` (16UC1).
Depth is millimetres (uint16), 0 = no reading.
"""

from __future__ import annotations

import struct

import cv2
import numpy as np

__all__ = [
    "COMPRESSED_DEPTH_FORMAT",
    "DEFAULT_JPEG_QUALITY",
    "DEPTH_CONFIG_HEADER",
    "DEPTH_ENCODING",
    "DEPTH_PNG_COMPRESSION",
    "JPEG_FORMAT",
    "depth_to_mm",
    "encode_compressed_depth",
    "encode_jpeg",
]

JPEG_FORMAT = "rgb8; jpeg compressed bgr8"
COMPRESSED_DEPTH_FORMAT = "16UC1; compressedDepth png"
DEPTH_ENCODING = "16UC1"  # millimetres, 0 = no reading
# compressed_depth_image_transport's ConfigHeader: enum compressionFormat (int32; INV_DEPTH = 0) and float
# depthParam[2] (the inverse-depth quantisation, used only for 32FC1), little-endian, no padding: 12 bytes.
DEPTH_CONFIG_HEADER = struct.Struct("<iff")
# zlib level of recorded depth PNGs. 9 is the smallest (bags/ has a size limit) but slow: a 224 x 224 noisy
# frame takes ~40 ms at 9, ~3 ms at 6 (+5% bytes), ~1.5 ms at 3 (+24%); live publishers pass a lower level.
DEPTH_PNG_COMPRESSION = 9
DEFAULT_JPEG_QUALITY = 90


def encode_jpeg(rgb: np.ndarray, quality: int = DEFAULT_JPEG_QUALITY) -> np.ndarray:
    """JPEG bytes (uint8) of an RGB image, as the bags store it (OpenCV encodes BGR: "compressed bgr8")."""
    ok, buf = cv2.imencode(
        ".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)]
    )
    if not ok:
        raise RuntimeError("OpenCV failed to JPEG-encode the image")
    return buf.reshape(-1)


def depth_to_mm(depth: np.ndarray) -> np.ndarray:
    """(H, W) uint16 millimetres of float metres (0 for no reading, NaN, negative; clipped at 65.535 m)."""
    d = np.asarray(depth, np.float64)
    mm = np.where(np.isfinite(d) & (d > 0.0), np.rint(d * 1000.0), 0.0)
    return np.clip(mm, 0, 65535).astype(np.uint16)


def encode_compressed_depth(depth: np.ndarray, level: int = DEPTH_PNG_COMPRESSION) -> np.ndarray:
    """compressedDepth payload (uint8) of float metres: the 12-byte ConfigHeader, then a 16-bit PNG of mm
    (zlib `level` 0-9)."""
    ok, png = cv2.imencode(".png", depth_to_mm(depth), [cv2.IMWRITE_PNG_COMPRESSION, int(level)])
    if not ok:
        raise RuntimeError("OpenCV failed to PNG-encode the depth image")
    header = np.frombuffer(DEPTH_CONFIG_HEADER.pack(0, 0.0, 0.0), np.uint8)
    return np.concatenate([header, png.reshape(-1)])
