"""Tests for cpn_data.tsdf: projective TSDF fusion against analytic signed distances."""
import numpy as np
import pytest
import torch

from cpn_data.camera import intrinsics_from_fov, look_at
from cpn_data.config import TsdfConfig
from cpn_data.grid import Grid
from cpn_data.tsdf import TSDFVolume, gaussian_smooth

W, H, FOV = 640, 480, 42.0
RADIUS = 0.05  # sphere radius (m)


def _sphere_depth(K, T_cam_world, centre, radius, width=W, height=H):
    """(H, W) float32 depth of a sphere, ray-cast analytically at pixel centres; 0 where missed."""
    v, u = np.mgrid[0:height, 0:width]
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(u.shape)], -1)  # z = 1
    c = T_cam_world[:3, :3] @ centre + T_cam_world[:3, 3]  # sphere centre, camera frame
    a = np.sum(rays * rays, -1)
    b = -2.0 * rays @ c
    q = c @ c - radius ** 2
    disc = b * b - 4 * a * q
    t = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2 * a)
    return np.where(disc > 0, t, 0.0).astype(np.float32)


@pytest.fixture(scope="module")
def sphere_volume():
    cfg = TsdfConfig()
    vol = TSDFVolume.from_config(cfg)
    centre = np.asarray(cfg.origin) + 0.5 * np.asarray(cfg.size)
    K = intrinsics_from_fov(W, H, FOV)
    directions = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0.1, 0.1, 1], [0, 0, -1]], float)
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    for d in directions:
        T = look_at(centre + 0.4 * d, centre)
        vol.integrate(_sphere_depth(K, T, centre, RADIUS), K, T)
    sdf = np.linalg.norm(vol.grid.centres() - centre, axis=-1) - RADIUS  # analytic, m
    return cfg, vol, sdf


def test_sphere_against_analytic_sdf(sphere_volume):
    cfg, vol, sdf = sphere_volume
    values, weights = vol.values(), vol.weights()
    assert values.shape == tuple(cfg.shape) and values.dtype == np.float32
    assert weights.shape == tuple(cfg.shape) and weights.dtype == np.float32
    assert values.min() >= -1.0 and values.max() <= 1.0
    observed = weights > 0
    vs = cfg.voxel_size
    near = observed & (np.abs(sdf) < vs)
    assert near.sum() > 5000
    error = np.abs(values[near] * cfg.truncation - sdf[near]) / vs  # voxels
    assert error.mean() < 0.75
    band = observed & (np.abs(sdf) < 2 * vs)
    assert np.mean(np.sign(values[band]) == np.sign(sdf[band])) >= 0.97
    # Every voxel just outside the surface is seen; observed free space farther out is +1.
    assert np.all(observed[(sdf > 0) & (sdf < 2 * vs)])
    free = observed & (sdf > 2 * cfg.truncation)
    assert free.sum() > 0 and np.all(values[free] == 1.0)


def test_unobserved_voxels_are_minus_one(sphere_volume):
    cfg, vol, sdf = sphere_volume
    values, weights = vol.values(), vol.weights()
    unobserved = weights == 0
    assert np.all(values[unobserved] == -1.0)
    # Deep inside the sphere nothing is ever seen.
    assert np.all(unobserved[sdf < -(cfg.truncation + cfg.voxel_size)])
    fresh = TSDFVolume.from_config(cfg)
    assert np.all(fresh.values() == -1.0) and not fresh.weights().any()


def _top_down(grid_shape=(16, 16, 12), voxel_size=0.01, truncation=0.03, weight_cap=64.0, height=1.0):
    origin = (0.0, 0.0, 0.0)
    vol = TSDFVolume(origin, grid_shape, voxel_size, truncation, weight_cap=weight_cap)
    centre_xy = 0.5 * np.asarray(grid_shape[:2]) * voxel_size
    K = intrinsics_from_fov(64, 48, FOV)
    T = look_at([centre_xy[0], centre_xy[1], height], [centre_xy[0], centre_xy[1], 0.0])
    return vol, K, T


def test_plane_known_answer_voxel_centres():
    """A horizontal plane at z = 0.05 seen from straight above: value = (z_centre - 0.05) / truncation."""
    vol, K, T = _top_down()
    z_plane = 0.05
    depth = np.full((48, 64), 1.0 - z_plane, np.float32)  # camera at z = 1 looking down
    vol.integrate(depth, K, T)
    values, weights = vol.values(), vol.weights()
    z = vol.grid.origin[2] + (np.arange(12) + 0.5) * vol.grid.voxel_size  # voxel centre heights
    sdf = z - z_plane
    expected = np.clip(sdf / vol.truncation, -1.0, 1.0)
    seen = sdf >= -vol.truncation - 1e-9
    column = values[8, 8]
    np.testing.assert_allclose(column[seen], expected[seen], atol=1e-5)
    assert np.all(column[~seen] == -1.0) and np.all(weights[8, 8][~seen] == 0)
    assert np.all(weights[8, 8][seen] == 1.0)


def test_weight_cap_and_running_average():
    vol, K, T = _top_down(weight_cap=3.0)
    near_depth = np.full((48, 64), 0.95, np.float32)
    far_depth = np.full((48, 64), 0.93, np.float32)  # plane 2 cm lower
    for _ in range(5):
        vol.integrate(near_depth, K, T)
    weights = vol.weights()
    assert weights.max() == 3.0
    first = vol.values()[8, 8, 5]  # centre z = 0.055: sdf 0.005
    assert np.isclose(first, 0.005 / 0.03, atol=1e-5)
    vol.integrate(far_depth, K, T)  # observation (0.055 - 0.07) / 0.03 = -0.5, weight 1 vs 3
    assert np.isclose(vol.values()[8, 8, 5], (3 * first + (-0.5)) / 4, atol=1e-5)
    assert vol.weights().max() == 3.0
    vol.reset()
    assert np.all(vol.values() == -1) and not vol.weights().any()


def test_world_voxel_round_trip():
    cfg = TsdfConfig()
    vol = TSDFVolume.from_config(cfg)
    grid = vol.grid
    assert grid == Grid.from_config(cfg)
    rng = np.random.default_rng(0)
    u = rng.uniform(-0.5, np.asarray(cfg.shape) - 0.5, size=(100, 3))
    np.testing.assert_allclose(grid.world_to_voxel(grid.voxel_to_world(u)), u, atol=1e-9)
    ijk = np.array([[0, 0, 0], [127, 127, 95], [10, 20, 30]])
    np.testing.assert_allclose(grid.voxel_to_world(ijk), np.asarray(cfg.origin) + (ijk + 0.5) * cfg.voxel_size)
    np.testing.assert_allclose(grid.world_to_voxel(grid.centres()[10, 20, 30]), [10, 20, 30], atol=1e-9)


def test_from_config_smoothing_and_inputs():
    cfg = TsdfConfig(shape=(16, 16, 12), voxel_size=0.01, origin=(0.0, 0.0, 0.0), truncation=0.03,
                     weight_cap=10.0, smooth_kernel=3, smooth_sigma2=0.7)
    vol = TSDFVolume.from_config(cfg, device=torch.device("cpu"))
    assert vol.shape == (16, 16, 12) and vol.truncation == 0.03 and vol.weight_cap == 10.0
    _, K, T = _top_down()
    depth = np.full((48, 64), 0.95, np.float32)
    before = depth.copy()
    vol.integrate(depth, K, T)
    np.testing.assert_array_equal(depth, before)  # input untouched
    other = TSDFVolume.from_config(cfg)
    other.integrate(torch.from_numpy(depth), torch.as_tensor(K), T)  # tensors work too
    np.testing.assert_array_equal(vol.values(), other.values())
    np.testing.assert_allclose(vol.smoothed(), gaussian_smooth(vol.values(), 3, 0.7))
    np.testing.assert_array_equal(vol.smoothed(kernel=1), vol.values())
    assert torch.equal(vol.values_tensor(), torch.from_numpy(vol.values()))
    copy = vol.values()
    copy[:] = 5.0
    assert vol.values().max() <= 1.0  # values() is a copy
    with pytest.raises(ValueError):
        vol.integrate(depth[None], K, T)
    with pytest.raises(ValueError):
        vol.integrate(depth, K[:2], T)
    with pytest.raises(ValueError):
        TSDFVolume((0, 0, 0), (16, 16), 0.01, 0.03)


def test_missing_and_outside_pixels_do_not_update():
    vol, K, T = _top_down()
    depth = np.full((48, 64), 0.95, np.float32)
    depth[:, :32] = 0.0  # left half missing
    depth[0, 40] = np.nan  # a non-finite pixel is missing too
    vol.integrate(depth, K, T)
    weights = vol.weights()
    assert weights.any() and np.isfinite(vol.values()).all()
    # Camera x = world x, so the left image half is low x: never observed.
    assert not weights[:7].any() and weights[9:].any()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu():
    vol_cpu, K, T = _top_down()
    vol_gpu = TSDFVolume(vol_cpu.grid.origin, vol_cpu.shape, vol_cpu.grid.voxel_size, vol_cpu.truncation,
                         device="cuda")
    depth = np.full((48, 64), 0.95, np.float32)
    vol_cpu.integrate(depth, K, T)
    vol_gpu.integrate(depth, K, T)
    np.testing.assert_allclose(vol_gpu.values(), vol_cpu.values(), atol=1e-5)
    np.testing.assert_array_equal(vol_gpu.weights(), vol_cpu.weights())


def test_gaussian_smooth_known_answer():
    rng = np.random.default_rng(0)
    v = rng.random((9, 10, 11)).astype(np.float32)
    x = np.arange(3) - 1.0
    w = np.exp(-x ** 2 / (2 * 0.7))
    w /= w.sum()
    kernel = np.einsum("i,j,k->ijk", w, w, w)
    padded = np.pad(v, 1, mode="edge")
    ref = np.zeros_like(v)
    for di in range(3):
        for dj in range(3):
            for dk in range(3):
                ref += kernel[di, dj, dk] * padded[di:di + 9, dj:dj + 10, dk:dk + 11]
    np.testing.assert_allclose(gaussian_smooth(v, 3, 0.7), ref, atol=1e-6)
    np.testing.assert_allclose(gaussian_smooth(torch.from_numpy(v), 3, 0.7).numpy(), ref, atol=1e-6)
    np.testing.assert_allclose(gaussian_smooth(np.full((5, 5, 5), 0.3, np.float32)), 0.3, atol=1e-6)


def test_gaussian_smooth_gives_scipys_filter_to_the_bit():
    """The compiled filter of odd kernels is scipy's correlate1d, bit for bit (contacts and their normals, and
    so every grasp, stay as they were), on thin grids and TSDF-like values alike; an even kernel goes to scipy."""
    from scipy.ndimage import correlate1d

    rng = np.random.default_rng(1)
    grid = np.clip(rng.normal(0.0, 0.6, (40, 33, 24)), -1, 1).astype(np.float32)
    for v in (rng.normal(size=(7, 5, 3)).astype(np.float32), rng.normal(size=(1, 4, 9)).astype(np.float32), grid):
        for kernel, sigma2 in ((3, 0.7), (5, 1.3), (7, 2.0), (4, 0.7)):
            x = np.arange(kernel, dtype=np.float64) - (kernel - 1) / 2
            w = np.exp(-x ** 2 / (2 * sigma2))
            w = (w / w.sum()).astype(np.float32)
            want = v
            for axis in range(3):
                want = correlate1d(want, w, axis=axis, mode="nearest")
            got = gaussian_smooth(v, kernel, sigma2)
            assert got.dtype == np.float32 and np.array_equal(got, want), (v.shape, kernel)
