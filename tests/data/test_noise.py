"""Tests for cpn_data.noise: the Nguyen et al. 2012 Kinect model, with its real values."""
import time
import warnings

import numpy as np
import pytest
from scipy.stats import norm

from cpn_data.camera import intrinsics_from_fov
from cpn_data.noise import (THETA_MAX, axial_sigma, kinect_noise, lateral_offsets, lateral_sigma,
                            surface_angle)

W, H = 640, 480
NARROW_FOV = 4.0  # deg: every ray within ~2.7 deg of the optical axis, so theta ~ the plane's tilt


def _tilted_plane(K, tilt_deg, distance=1.0):
    """Depth (H, W) of a plane through (0, 0, distance) whose normal is tilted by tilt_deg about camera x."""
    t = np.deg2rad(tilt_deg)
    n = np.array([0.0, np.sin(t), -np.cos(t)])
    v, u = np.mgrid[0:H, 0:W]
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(u.shape)], -1)
    return (n[2] * distance / (rays @ n)).astype(np.float32)


def test_sigma_known_values():
    assert np.isclose(axial_sigma(1.0), 0.0012 + 0.0019 * 0.36)
    assert np.isclose(axial_sigma(0.4), 0.0012)
    assert np.isclose(lateral_sigma(0.0), 0.8)
    assert np.isclose(lateral_sigma(np.pi / 3), 0.8 + 0.035 * 2.0)
    # Clipped at 85 deg, never infinite.
    assert np.isclose(lateral_sigma(np.pi / 2), lateral_sigma(THETA_MAX))
    assert np.isfinite(lateral_sigma(np.pi / 2))


def test_surface_angle_known_answer():
    K = intrinsics_from_fov(W, H, NARROW_FOV)
    theta = surface_angle(_tilted_plane(K, 60.0), K)
    assert theta.shape == (H, W) and theta.dtype == np.float32
    assert abs(np.degrees(theta[H // 2, W // 2]) - 60.0) < 0.05
    assert np.all(np.abs(np.degrees(theta) - 60.0) < 3.0)
    # A fronto-parallel plane: theta is 0 everywhere, image edges included
    # (the angle is to the optical axis, not to the pixel's ray).
    K_wide = intrinsics_from_fov(W, H, 42.0)
    theta = surface_angle(np.ones((H, W), np.float32), K_wide)
    assert np.abs(theta).max() < 1e-3
    # Seen at grazing incidence the angle is clipped.
    assert np.degrees(surface_angle(_tilted_plane(K, 89.0), K)).max() <= 85.0 + 1e-4


def test_axial_std_at_one_metre():
    K = intrinsics_from_fov(W, H, 42.0)
    depth = np.ones((H, W), np.float32)
    noisy = kinect_noise(depth, K, np.random.default_rng(0), lateral=False, missing=False)
    assert noisy.dtype == np.float32 and noisy.shape == (H, W)
    std = np.std(noisy - depth)
    assert abs(std - 0.001884) < 0.1 * 0.001884
    assert abs(np.mean(noisy - depth)) < 1e-4


def test_missing_fraction_on_tilted_plane():
    K = intrinsics_from_fov(W, H, NARROW_FOV)
    depth = _tilted_plane(K, 60.0)
    noisy = kinect_noise(depth, K, np.random.default_rng(1), lateral=False, axial=False)
    missing = np.mean(noisy == 0)
    assert abs(missing - (1 - np.cos(np.deg2rad(60.0)))) < 0.05
    kept = noisy > 0
    np.testing.assert_array_equal(noisy[kept], depth[kept])  # only dropped, never changed


def test_lateral_offsets_sigma():
    rng = np.random.default_rng(2)
    for theta in (0.0, np.pi / 3):
        sigma = np.full((H, W), lateral_sigma(theta), np.float32)
        rows, cols, shifts = lateral_offsets(sigma, rng)
        assert shifts.shape == (2, H, W) and rows.shape == cols.shape == (H, W)
        assert np.all((rows >= 0) & (rows < H) & (cols >= 0) & (cols < W))
        for s in shifts:
            assert abs(np.std(s) / sigma[0, 0] - 1.0) < 0.02
            assert abs(np.mean(s)) < 0.01
        # The source pixel is the nearest to pixel + shift (away from the clamped border).
        v, u = np.mgrid[0:H, 0:W].astype(np.float32)
        inner = (slice(10, -10), slice(10, -10))
        np.testing.assert_array_equal(cols[inner], np.rint(u + shifts[1])[inner])
        np.testing.assert_array_equal(rows[inner], np.rint(v + shifts[0])[inner])


def test_lateral_sigma_measured_on_step_edges():
    """Vertical step edges: how often a pixel takes the other side's depth gives sigma_L back."""
    K = intrinsics_from_fov(W, H, NARROW_FOV)
    period = 16
    cols = np.arange(W)
    depth = np.where((cols // (period // 2)) % 2 == 0, 1.0, 1.1).astype(np.float32)[None].repeat(H, 0)
    noisy = kinect_noise(depth, K, np.random.default_rng(3), axial=False, missing=False)
    assert set(np.unique(noisy)) <= {np.float32(1.0), np.float32(1.1)}
    # Columns two to the left of each edge (column c - 2, edge between c - 1 and c): their
    # neighbours share their depth, so theta ~ 0 and sigma_L = 0.8 px; the value flips
    # when the column shift rounds to >= 2, i.e. shift >= 1.5 px.
    edges = np.arange(period // 2, W - period, period // 2)
    left2 = edges - 2
    crossed = np.mean(noisy[5:-5, left2] != depth[5:-5, left2])
    sigma_est = 1.5 / norm.ppf(1.0 - crossed)
    assert abs(sigma_est - 0.8) < 0.05 * 0.8
    # Columns next to an edge see the step in their finite differences: theta is clipped to
    # 85 deg and sigma_L = 0.8 + 0.035 * 85 / 5 px; they flip when the shift is >= 0.5 px.
    left1 = edges - 1
    crossed = np.mean(noisy[5:-5, left1] != depth[5:-5, left1])
    sigma_est = 0.5 / norm.ppf(1.0 - crossed)
    assert abs(sigma_est - float(lateral_sigma(THETA_MAX))) < 0.05 * float(lateral_sigma(THETA_MAX))


def test_all_zero_depth():
    K = intrinsics_from_fov(W, H, 42.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = kinect_noise(np.zeros((H, W), np.float32), K, np.random.default_rng(0))
    assert out.dtype == np.float32 and out.shape == (H, W) and not out.any()


def test_zeros_stay_zero_pure_and_reproducible():
    K = intrinsics_from_fov(W, H, 42.0)
    rng = np.random.default_rng(4)
    depth = rng.uniform(0.5, 1.0, (H, W)).astype(np.float32)
    depth[rng.random((H, W)) < 0.3] = 0.0
    depth[100:200, 100:300] = 0.0
    before = depth.copy()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        a = kinect_noise(depth, K, np.random.default_rng(5))
    b = kinect_noise(depth, K, np.random.default_rng(5))
    np.testing.assert_array_equal(depth, before)  # input untouched
    np.testing.assert_array_equal(a, b)  # same generator seed, same noise
    assert np.all(a[depth == 0] == 0)
    assert np.all(a >= 0) and np.isfinite(a).all()
    # Everything off: a copy of the input.
    same = kinect_noise(depth, K, rng, lateral=False, axial=False, missing=False)
    np.testing.assert_array_equal(same, depth)
    assert same is not depth
    with pytest.raises(ValueError):
        kinect_noise(depth[None], K, rng)


def test_fast_enough():
    """640x480 takes tens of ms (bench/bench_tsdf.py measures it); this only guards against loops."""
    K = intrinsics_from_fov(W, H, 42.0)
    depth = _tilted_plane(intrinsics_from_fov(W, H, 42.0), 30.0, distance=0.6)
    rng = np.random.default_rng(6)
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        kinect_noise(depth, K, rng)
        times.append(time.perf_counter() - t0)
    assert np.median(times) < 0.5
