"""The paper's training augmentations on RGB only, in plain torch (no torchvision here).

ColorJitter(brightness=0.4, contrast=0.4, saturation=0.4, hue=0.2) then RandomGrayscale(p=0.2), applied per
image with factors drawn from a torch Generator. The four jitters run in a fixed order (torchvision draws a
random order per call): that keeps the batch fully vectorised, 4x cheaper, and changes the distribution of
colours only slightly. The box-mask channels are never augmented: they say where the boxes are.
"""

from __future__ import annotations

from dataclasses import dataclass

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


def _shift_hue(x: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
    """Rotate hue by `shift` (B, 1, 1) turns, through HSV."""
    r, g, b = x[:, 0], x[:, 1], x[:, 2]
    maxc, _ = x.max(dim=1)
    minc, _ = x.min(dim=1)
    v = maxc
    delta = maxc - minc
    s = torch.where(maxc > 0, delta / maxc.clamp_min(1e-12), torch.zeros_like(maxc))
    safe = delta.clamp_min(1e-12)
    rc, gc, bc = (maxc - r) / safe, (maxc - g) / safe, (maxc - b) / safe
    h = torch.where(maxc == r, bc - gc, torch.where(maxc == g, 2.0 + rc - bc, 4.0 + gc - rc))
    h = torch.where(delta > 0, (h / 6.0) % 1.0, torch.zeros_like(h))
    h = (h + shift) % 1.0
    # HSV -> RGB in closed form: channel = v - v * s * clamp(min(k, 4 - k), 0, 1), k = (n + 6h) mod 6.
    n = torch.tensor([5.0, 3.0, 1.0], dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    k = (n + 6.0 * h.unsqueeze(1)) % 6.0
    return v.unsqueeze(1) - (v * s).unsqueeze(1) * torch.minimum(k, 4.0 - k).clamp(0.0, 1.0)
