"""The paper's training augmentations on RGB, in plain torch (no torchvision here), and an optional crop.

ColorJitter(brightness=0.4, contrast=0.4, saturation=0.4, hue=0.2) then RandomGrayscale(p=0.2), applied per
image with factors drawn from a torch Generator. The four jitters run in a fixed order (torchvision draws a
random order per call): that keeps the batch fully vectorised, 4x cheaper, and changes the distribution of
colours only slightly. The box-mask channels are never colour-augmented: they say where the boxes are.
`crop_around_pair` (off by default) crops image and boxes together, so the masks move with the pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

# ITU-R 601 luma weights, the usual grayscale conversion.
_LUMA = (0.299, 0.587, 0.114)


@dataclass(frozen=True)
class ColorAugment:
    """Jitter strengths and grayscale probability (the paper's values by default)."""

    brightness: float = 0.4
    contrast: float = 0.4
    saturation: float = 0.4
    hue: float = 0.2
    grayscale_p: float = 0.2

    def __call__(self, rgb: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Augment a batch (B, 3, H, W) of RGB in [0, 1]; returns a new tensor in [0, 1]."""
        if rgb.ndim != 4 or rgb.shape[1] != 3:
            raise ValueError(f"expected (B, 3, H, W) RGB, got {tuple(rgb.shape)}")
        b = rgb.shape[0]
        x = rgb.float().clamp(0, 1)

        def factor(strength: float) -> torch.Tensor:
            u = torch.rand(b, 1, 1, 1, generator=generator)
            return (1 - strength) + 2 * strength * u

        factors = {
            "brightness": factor(self.brightness),
            "contrast": factor(self.contrast),
            "saturation": factor(self.saturation),
            "hue": (torch.rand(b, 1, 1, generator=generator) * 2 - 1) * self.hue,
        }
        for name in ("brightness", "contrast", "saturation", "hue"):
            x = _apply(name, x, factors[name])
        gray = torch.rand(b, generator=generator) < self.grayscale_p
        if bool(gray.any()):
            x[gray] = grayscale(x[gray]).expand(-1, 3, -1, -1)
        return x.clamp(0, 1)


def grayscale(x: torch.Tensor) -> torch.Tensor:
    """(B, 3, H, W) -> (B, 1, H, W) luma."""
    w = torch.tensor(_LUMA, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    return (x * w).sum(dim=1, keepdim=True)


def _apply(name: str, x: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
    if name == "brightness":
        return (x * f).clamp(0, 1)
    if name == "contrast":
        mean = grayscale(x).mean(dim=(1, 2, 3), keepdim=True)
        return (mean + (x - mean) * f).clamp(0, 1)
    if name == "saturation":
        g = grayscale(x)
        return (g + (x - g) * f).clamp(0, 1)
    return _shift_hue(x, f)


# RGB <-> YIQ (NTSC): a hue shift is a rotation of the chroma plane (I, Q) that keeps luma Y.
_RGB_TO_YIQ = torch.tensor([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]])
_YIQ_TO_RGB = torch.linalg.inv(_RGB_TO_YIQ)


def _shift_hue(x: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
    """Rotate hue by `shift` (B, 1, 1) turns as a rotation of the YIQ chroma plane.

    This is the linear hue rotation (one 3x3 matrix per image), ~30x cheaper on the CPU than an HSV round
    trip; it keeps luma exactly and differs from HSV's hue shift in how it treats saturated colours.
    """
    angle = shift.reshape(-1).to(x.dtype) * (2.0 * torch.pi)
    cos, sin = torch.cos(angle), torch.sin(angle)
    rot = torch.zeros(len(angle), 3, 3, dtype=x.dtype, device=x.device)
    rot[:, 0, 0] = 1.0
    rot[:, 1, 1], rot[:, 1, 2] = cos, -sin
    rot[:, 2, 1], rot[:, 2, 2] = sin, cos
    to_yiq, to_rgb = _RGB_TO_YIQ.to(x), _YIQ_TO_RGB.to(x)
    matrices = to_rgb @ rot @ to_yiq  # (B, 3, 3), applied to every pixel's RGB
    return torch.einsum("bij,bjhw->bihw", matrices, x).clamp(0.0, 1.0)


def crop_around_pair(
    images: np.ndarray,
    boxes_i: np.ndarray,
    boxes_j: np.ndarray,
    image_size: int,
    min_scale: float,
    generator: torch.Generator | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Random crops that keep the pair in view, resized to image_size (a geometric augmentation).

    Each image (B, H, W, 3) uint8 is cropped to a window of a random side fraction in [min_scale, 1] of each
    axis (the same fraction for both, so the aspect is kept), placed at random among the windows that hold
    the union of its two boxes; a union wider than the window widens the window to the union on that axis.
    Boxes are [x_min, y_min, x_max, y_max) pixels of the input; returns the crops (B, S, S, 3) uint8 and the
    boxes in crop pixels, clipped to the crop. The hard-negative stages learned the exact views they trained
    on; a crop shows a view at another offset and scale each time it is drawn.
    """
    if images.ndim != 4 or images.shape[3] != 3:
        raise ValueError(f"expected (B, H, W, 3) images, got {images.shape}")
    if not 0.0 < min_scale <= 1.0:
        raise ValueError(f"min_scale must be in (0, 1], got {min_scale}")
    b, h, w = images.shape[:3]
    bi = np.asarray(boxes_i, np.float64).reshape(b, 4)
    bj = np.asarray(boxes_j, np.float64).reshape(b, 4)
    u = torch.rand(b, 3, generator=generator, dtype=torch.float64).numpy()
    scale = min_scale + (1.0 - min_scale) * u[:, 0]
    union_lo = np.clip(np.minimum(bi[:, :2], bj[:, :2]), 0, [w, h])
    union_hi = np.clip(np.maximum(bi[:, 2:], bj[:, 2:]), 0, [w, h])
    size = np.array([w, h], np.float64)
    out = np.empty((b, image_size, image_size, 3), np.uint8)
    new_i, new_j = np.empty_like(bi), np.empty_like(bj)
    for n in range(b):
        side = np.maximum(np.round(scale[n] * size), np.ceil(union_hi[n] - union_lo[n])).clip(1, size)
        # Window origins that hold the union: [union_hi - side, union_lo], within the image.
        lo = np.clip(np.ceil(union_hi[n] - side), 0, size - side)
        hi = np.clip(np.floor(union_lo[n]), lo, size - side)
        origin = np.floor(lo + (hi - lo + 1) * u[n, 1:]).clip(lo, hi)
        x0, y0 = int(origin[0]), int(origin[1])
        cw, ch = int(side[0]), int(side[1])
        crop = images[n, y0 : y0 + ch, x0 : x0 + cw]
        out[n] = cv2.resize(crop, (image_size, image_size), interpolation=cv2.INTER_AREA)
        factor = np.array([image_size / cw, image_size / ch] * 2)
        shift = np.array([x0, y0, x0, y0], np.float64)
        for src, dst in ((bi, new_i), (bj, new_j)):
            dst[n] = np.clip((src[n] - shift) * factor, 0, image_size)
    return out, new_i, new_j
