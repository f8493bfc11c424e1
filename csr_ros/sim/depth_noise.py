"""A Kinect-v1-like depth sensor: what a structured-light RGB-D camera makes of the simulator's exact depth.

`DepthNoise().apply(depth_true, rng)` turns planar depth in metres (0.0 = nothing hit) into what the sensor
reports, float32 metres with 0.0 = no reading (never NaN):

1. Range: no reading nearer than `min_range` or farther than `max_range` (Kinect v1: 0.4 .. ~4.5 m).
2. Axial noise: the total error's standard deviation follows Nguyen, Izadi & Lovell, "Modeling Kinect Sensor
   Noise for Improved 3D Reconstruction and Tracking", 3DIMPVT 2012, eq. for the axial noise at 10-60 deg:
   sigma_z(z) = sigma_a + sigma_b * (z - sigma_z0)^2 with 0.0012 m, 0.0019 m^-1, 0.4 m. It grows with z^2.
3. Quantisation: a structured-light sensor measures disparity, not depth, in steps of 1/`subpixel` pixel
   (Kinect v1: 1/8 px, focal length 580 px, baseline 7.5 cm; Khoshelham & Elberink, Sensors 2012). Depth is
   K / d with K = focal_px * baseline_m * subpixel and d an integer, so the depth step grows as z^2 / K (3 mm
   at 1 m, 26 mm at 3 m) and flat surfaces come out as piecewise-constant bands. The noise is added in
   disparity before rounding, with a variance from which the rounding's own (step^2 / 12) is subtracted, so
   that the total error matches sigma_z(z). The result is then rounded to millimetres, the unit the OpenNI
   driver (and a 16UC1 image) reports: a bag's 16UC1 depth holds it exactly.
4. Spatial correlation: disparity comes from block matching over a window, so neighbouring pixels share
   their error. The noise is drawn once per `noise_cell_px` x `noise_cell_px` block. Kinect v1's 9 x 9
   matching window spans ~0.8 deg, 2 pixels of the simulator's 224 px / 90 deg camera; the default of 3
   (1.2 deg) is a little coarser, chosen for size: the entropy of the flips is what the 16-bit PNG of a
   frame pays for (measured on the sample episodes: ~14 KB/frame with 2, ~11 KB with 3, 2 KB noise-free),
   and inside a band a whole block flips to the next step or none of it does.
5. Holes at depth edges: the projector and the IR camera are a baseline apart, so the background next to a
   foreground edge is in the projector's shadow. A pixel whose depth exceeds a 4-neighbour's by more than
   `edge_jump_m + edge_jump_fraction * z` (on the exact depth), widened to `edge_hole_width_px` pixels, gets
   no reading with probability `edge_hole_probability`.

Everything random comes from the `rng` argument: the environment seeds one per frame from (room seed,
episode seed, phase, step), so an episode always gives the same depth.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class DepthNoise:
    """Parameters of the sensor model (see the module docstring); the defaults are a Kinect v1.

    min_range, max_range: metres; outside them there is no reading.
    sigma_a, sigma_b, sigma_z0: Nguyen et al. 2012's axial noise sigma_z(z) = a + b (z - z0)^2 (metres).
    focal_px, baseline_m, subpixel: the disparity quantisation, d in 1/subpixel px, z = focal*baseline/d.
    noise_cell_px: side of the square blocks that share one noise draw (1 = independent pixels).
    edge_jump_m, edge_jump_fraction: a depth edge is a jump to a 4-neighbour of more than m + fraction * z.
    edge_hole_width_px: how many pixels on the far side of an edge may lose their reading (>= 1).
    edge_hole_probability: the probability that each of them does.
    round_mm: report millimetres (as a Kinect driver does) rather than the exact K / d.
    """

    min_range: float = 0.4
    max_range: float = 4.5
    sigma_a: float = 0.0012
    sigma_b: float = 0.0019
    sigma_z0: float = 0.4
    focal_px: float = 580.0
    baseline_m: float = 0.075
    subpixel: int = 8
    noise_cell_px: int = 3
    edge_jump_m: float = 0.03
    edge_jump_fraction: float = 0.05
    edge_hole_width_px: int = 1
    edge_hole_probability: float = 0.5
    round_mm: bool = True

    def __post_init__(self) -> None:
        if not 0.0 <= self.min_range < self.max_range or not math.isfinite(self.max_range):
            raise ValueError(f"need 0 <= min_range < max_range < inf, got {self.min_range}, {self.max_range}")
        if min(self.sigma_a, self.sigma_b) < 0.0:
            raise ValueError("sigma_a and sigma_b must be >= 0")
        if not (self.focal_px > 0 and self.baseline_m > 0 and int(self.subpixel) >= 1):
            raise ValueError("focal_px and baseline_m must be > 0 and subpixel >= 1")
        if int(self.noise_cell_px) < 1 or int(self.edge_hole_width_px) < 1:
            raise ValueError("noise_cell_px and edge_hole_width_px must be >= 1")
        if not 0.0 <= self.edge_hole_probability <= 1.0:
            raise ValueError(f"edge_hole_probability must be in [0, 1], got {self.edge_hole_probability}")

    @property
    def disparity_constant(self) -> float:
        """K = focal_px * baseline_m * subpixel: depth z = K / d for a disparity d in 1/subpixel px."""
        return self.focal_px * self.baseline_m * self.subpixel

    def sigma_z(self, z: np.ndarray | float) -> np.ndarray:
        """Nguyen et al. 2012's axial noise standard deviation (metres) at depth z (metres)."""
        return self.sigma_a + self.sigma_b * (np.asarray(z, np.float64) - self.sigma_z0) ** 2

    def depth_step(self, z: np.ndarray | float) -> np.ndarray:
        """The quantisation step of depth at z: z^2 / K (metres)."""
        return np.asarray(z, np.float64) ** 2 / self.disparity_constant

    def to_dict(self) -> dict[str, Any]:
        """The parameters as plain JSON data (for a bag's csr_episode.json)."""
        return {"model": "kinect_v1", **asdict(self)}

    def edge_holes(self, depth_true: np.ndarray) -> np.ndarray:
        """(H, W) bool: pixels on the far side of a depth edge that may lose their reading."""
        z = np.asarray(depth_true, np.float64)
        hit = z > 0.0
        edge = np.zeros(z.shape, bool)
        # Far side of each 4-neighbour pair: this pixel lies behind its neighbour by more than the threshold.
        for axis in (0, 1):
            a = np.take(z, range(0, z.shape[axis] - 1), axis=axis)
            b = np.take(z, range(1, z.shape[axis]), axis=axis)
            both = np.take(hit, range(0, z.shape[axis] - 1), axis=axis) & np.take(
                hit, range(1, z.shape[axis]), axis=axis
            )
            thresh = self.edge_jump_m + self.edge_jump_fraction * np.minimum(a, b)
            a_far = both & (a - b > thresh)
            b_far = both & (b - a > thresh)
            if axis == 0:
                edge[:-1] |= a_far
                edge[1:] |= b_far
            else:
                edge[:, :-1] |= a_far
                edge[:, 1:] |= b_far
        # Widen across the edge (a shadow band edge_hole_width_px wide), in both directions for simplicity.
        out = edge.copy()
        for k in range(1, int(self.edge_hole_width_px)):
            out[k:] |= edge[:-k]
            out[:-k] |= edge[k:]
            out[:, k:] |= edge[:, :-k]
            out[:, :-k] |= edge[:, k:]
        return out & hit

    def apply(self, depth_true: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """The sensor's reading, (H, W) float32 metres with 0.0 = no reading, of exact planar depth."""
        z = np.asarray(depth_true, np.float64)
        if z.ndim != 2:
            raise ValueError(f"depth_true must be (H, W), got shape {z.shape}")
        z = np.where(np.isfinite(z), z, 0.0)
        h, w = z.shape
        valid = (z >= self.min_range) & (z <= self.max_range) & (z > 0.0)
        k = self.disparity_constant
        safe = np.where(valid, z, 1.0)
        # Noise std in disparity units: sigma_z converted through dd/dz = -K / z^2, less the rounding's share.
        step = safe**2 / k
        var = np.maximum(self.sigma_z(safe) ** 2 - step**2 / 12.0, 0.0)
        sigma_d = np.sqrt(var) / step
        c = int(self.noise_cell_px)
        cells = rng.standard_normal((-(-h // c), -(-w // c)))
        noise = np.repeat(np.repeat(cells, c, axis=0), c, axis=1)[:h, :w]
        d = np.rint(k / safe + sigma_d * noise)
        valid &= d >= 1.0
        out = k / np.maximum(d, 1.0)
        if self.round_mm:
            out = np.rint(out * 1000.0) / 1000.0
        valid &= (out >= self.min_range) & (out <= self.max_range)
        holes = self.edge_holes(z)
        if self.edge_hole_probability > 0.0 and holes.any():
            drop = rng.random(int(holes.sum())) < self.edge_hole_probability
            valid[holes] &= ~drop
        return np.where(valid, out, 0.0).astype(np.float32)


__all__ = ["DepthNoise"]
