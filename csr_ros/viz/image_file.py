"""Writing a picture: the one place that knows cv2's imwrite fails by returning False."""

from __future__ import annotations

import os

import cv2
import numpy as np

JPEG_QUALITY = 80  # the README's pictures: small files, no visible loss in flat drawings


def write_image(path: str | os.PathLike[str], bgr: np.ndarray) -> None:
    """Write a BGR image, its format by the suffix (.jpg/.jpeg at JPEG_QUALITY); OSError when it cannot."""
    jpeg = str(path).lower().endswith((".jpg", ".jpeg"))
    try:
        written = cv2.imwrite(str(path), bgr, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY] if jpeg else [])
    except cv2.error as exc:  # no writer for the suffix
        raise OSError(f"could not write {path}: {str(exc).strip().splitlines()[-1]}") from None
    if not written:
        raise OSError(f"could not write {path}")
