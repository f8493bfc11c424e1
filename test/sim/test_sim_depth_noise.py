"""The Kinect-like depth sensor model: noise that grows with z^2, quantisation, range limits, edge holes."""

from __future__ import annotations

import numpy as np
import pytest

from csr_ros.sim.depth_noise import DepthNoise

H, W = 240, 320


def plane(z: float) -> np.ndarray:
    return np.full((H, W), z, np.float32)


def errors(model: DepthNoise, z: float, frames: int = 4) -> np.ndarray:
    out = []
    for k in range(frames):
        d = model.apply(plane(z), np.random.default_rng([7, k]))
        assert (d > 0).all()  # a flat plane in range has no edges: every pixel reads
        out.append(d.astype(np.float64) - z)
    return np.concatenate([e.ravel() for e in out])


@pytest.mark.parametrize("z", [1.0, 3.0])
def test_error_std_follows_nguyen_2012(z: float) -> None:
    model = DepthNoise()
    # z values that fall between quantisation levels differently, so the rounding error averages out.
    errs = np.concatenate([errors(model, z + dz) for dz in np.linspace(0, float(model.depth_step(z)), 5)])
    expected = float(model.sigma_z(z))  # 1.9 mm at 1 m, 14 mm at 3 m
    assert abs(errs.std() / expected - 1.0) < 0.15, (errs.std(), expected)
    assert abs(errs.mean()) < 0.25 * expected


def test_error_grows_with_the_square_of_the_distance() -> None:
    model = DepthNoise()
    std = {z: errors(model, z).std() for z in (1.0, 3.0)}
    ratio = std[3.0] / std[1.0]
    # Nguyen's sigma_z(3) / sigma_z(1) = 7.5, (3 / 1)^2 = 9: quadratic growth, not linear (3).
    assert 5.5 < ratio < 10.0, ratio


def test_readings_are_quantised_disparity_steps_in_mm() -> None:
    model = DepthNoise()
    ramp = np.tile(np.linspace(0.5, 4.4, W, dtype=np.float32), (H, 1))
    d = model.apply(ramp, np.random.default_rng(1)).astype(np.float64)
    ok = d > 0
    np.testing.assert_allclose(d[ok] * 1000, np.rint(d[ok] * 1000), atol=1e-3)  # millimetres
    # Every reading is K / n for an integer disparity n (to the mm rounding).
    k = model.disparity_constant
    n = np.rint(k / d[ok])
    assert np.abs(k / n - d[ok]).max() <= 0.0005 + 1e-6
    # Few distinct values: at 3 m one step is ~26 mm, so the far end of the ramp is banded.
    far = d[:, -40:][ok[:, -40:]]
    assert len(np.unique(far)) < 20  # of 9600 pixels


def test_no_reading_outside_the_range() -> None:
    model = DepthNoise()
    z = plane(2.0)
    z[:, :40] = 0.3  # nearer than min_range
    z[:, 40:80] = 5.0  # beyond max_range
    z[:, 80:120] = 0.0  # nothing hit
    d = model.apply(z, np.random.default_rng(2))
    assert (d[:, :120] == 0).all()
    # Away from the range edges (which are depth edges too, so may lose a pixel) every pixel reads.
    assert (d[:, 122:] > 0).all()
    assert np.isfinite(d).all() and d.dtype == np.float32


def test_holes_at_depth_edges() -> None:
    model = DepthNoise()
    z = plane(3.0)
    z[80:160, 100:200] = 1.0  # a box in front of a wall
    holes = model.edge_holes(z)
    # Only on the far side: wall pixels next to the box, none inside it.
    assert holes.any() and not holes[80:160, 100:200].any()
    assert holes[120, 99] and holes[120, 200] and holes[79, 150] and holes[160, 150]
    assert not holes[:, :98].any() and not holes[:, 202:].any()
    rates = []
    for seed in range(5):
        d = model.apply(z, np.random.default_rng(seed))
        rates.append((d[holes] == 0).mean())
        assert (d[~holes] > 0).all()  # elsewhere: no holes
    assert 0.35 < np.mean(rates) < 0.65  # edge_hole_probability 0.5
    wide = DepthNoise(edge_hole_width_px=3).edge_holes(z)
    assert wide.sum() > 2 * holes.sum() and wide[120, 97]


def test_same_rng_seed_same_depth_and_no_nan() -> None:
    model = DepthNoise()
    z = plane(2.5)
    z[50:100, 50:100] = 1.2
    z[0, 0] = np.nan  # a bad input pixel becomes no reading, not NaN
    a = model.apply(z, np.random.default_rng([200000, 200000, 0, 3]))
    b = model.apply(z, np.random.default_rng([200000, 200000, 0, 3]))
    c = model.apply(z, np.random.default_rng([200000, 200000, 0, 4]))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert np.isfinite(a).all() and a[0, 0] == 0.0


def test_parameters_are_checked_and_serialisable() -> None:
    with pytest.raises(ValueError):
        DepthNoise(min_range=5.0, max_range=4.0)
    with pytest.raises(ValueError):
        DepthNoise(edge_hole_probability=1.5)
    with pytest.raises(ValueError):
        DepthNoise(noise_cell_px=0)
    d = DepthNoise().to_dict()
    assert d["model"] == "kinect_v1" and d["max_range"] == 4.5 and d["sigma_b"] == 0.0019
