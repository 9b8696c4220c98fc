"""Tests for cpn_data.camera: intrinsics, look_at, view sampling, projection round trips, PyBullet render."""
import numpy as np
import pybullet
import pytest

from cpn_data.camera import (intrinsics_from_fov, look_at, project, render, sample_views, unproject,
                             unproject_world)
from cpn_data.geometry import invert_transform

W, H, FOV = 640, 480, 42.0


def test_intrinsics_known_answer():
    K = intrinsics_from_fov(W, H, FOV)
    f = 240.0 / np.tan(np.deg2rad(21.0))
    np.testing.assert_allclose(K, [[f, 0, 319.5], [0, f, 239.5], [0, 0, 1]])
    assert K.dtype == np.float64
    with pytest.raises(ValueError):
        intrinsics_from_fov(W, H, 0.0)


def _check_rigid(T):
    R = T[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(R), 1.0)


def test_look_at_axes():
    eye, target = np.array([0.5, -0.3, 0.4]), np.array([0.1, 0.2, 0.0])
    T = look_at(eye, target)
    _check_rigid(T)
    np.testing.assert_allclose(T @ np.append(eye, 1), [0, 0, 0, 1], atol=1e-12)
    p = T[:3, :3] @ target + T[:3, 3]
    np.testing.assert_allclose(p[:2], 0, atol=1e-12)  # target on the optical axis
    np.testing.assert_allclose(p[2], np.linalg.norm(target - eye))
    # World up shows as image up (smaller v); camera x stays horizontal.
    K = intrinsics_from_fov(W, H, FOV)
    uv, _ = project(np.array([target, target + [0, 0, 0.05]]), K, T)
    assert uv[1, 1] < uv[0, 1]
    assert abs(invert_transform(T)[2, 0]) < 1e-12


def test_look_at_straight_down():
    T = look_at([0.2, 0.2, 1.0], [0.2, 0.2, 0.0])
    _check_rigid(T)
    R_world_cam = T[:3, :3].T
    np.testing.assert_allclose(R_world_cam[:, 2], [0, 0, -1], atol=1e-12)  # looks down
    np.testing.assert_allclose(R_world_cam[:, 0], [1, 0, 0], atol=1e-12)  # image x = world x
    T_up = look_at([0.0, 0.0, 0.0], [0.0, 0.0, 1.0])
    _check_rigid(T_up)
    with pytest.raises(ValueError):
        look_at([1, 1, 1], [1, 1, 1])


def test_sample_views_on_cap():
    centre = np.array([0.192, 0.192, 0.132])
    views = sample_views(np.random.default_rng(3), centre, (0.5, 0.7), (10.0, 45.0), 50)
    assert views.shape == (50, 4, 4)
    eyes = invert_transform(views)[:, :3, 3]
    offset = eyes - centre
    r = np.linalg.norm(offset, axis=1)
    polar = np.degrees(np.arccos(offset[:, 2] / r))
    assert np.all((r >= 0.5) & (r <= 0.7))
    assert np.all((polar >= 10.0 - 1e-9) & (polar <= 45.0 + 1e-9))
    K = intrinsics_from_fov(W, H, FOV)
    for T in views:
        _check_rigid(T)
        uv, _ = project(centre[None], K, T)
        np.testing.assert_allclose(uv[0], K[:2, 2], atol=1e-9)
    again = sample_views(np.random.default_rng(3), centre, (0.5, 0.7), (10.0, 45.0), 50)
    np.testing.assert_array_equal(views, again)
    assert sample_views(np.random.default_rng(0), centre, (0.5, 0.7), (0, 45), 0).shape == (0, 4, 4)


def test_project_unproject_round_trip():
    rng = np.random.default_rng(0)
    K = intrinsics_from_fov(64, 48, FOV)
    T = look_at([0.4, -0.2, 0.5], [0.0, 0.0, 0.0])
    depth = rng.uniform(0.3, 1.5, size=(48, 64)).astype(np.float32)
    p_cam = unproject(depth, K)
    assert p_cam.shape == (48, 64, 3) and p_cam.dtype == np.float32
    np.testing.assert_allclose(p_cam[..., 2], depth)
    points = unproject_world(depth, K, T)
    uv, z = project(points.reshape(-1, 3), K, T)
    v, u = np.mgrid[0:48, 0:64]
    np.testing.assert_allclose(uv, np.stack([u.ravel(), v.ravel()], 1), atol=1e-3)
    np.testing.assert_allclose(z, depth.ravel(), rtol=1e-5)
    # Points behind the camera have no pixel.
    behind, z_b = project(np.array([[0.8, -0.4, 1.0]]), K, T)
    assert z_b[0] < 0 and np.all(np.isnan(behind))


@pytest.fixture
def client():
    cid = pybullet.connect(pybullet.DIRECT)
    yield cid
    pybullet.disconnect(cid)


def _box(cid, half, pos):
    col = pybullet.createCollisionShape(pybullet.GEOM_BOX, halfExtents=half, physicsClientId=cid)
    vis = pybullet.createVisualShape(pybullet.GEOM_BOX, halfExtents=half, physicsClientId=cid)
    return pybullet.createMultiBody(0, col, vis, basePosition=pos, physicsClientId=cid)


def _plane_depth(K, T, width, height, z_plane=0.0):
    """Analytic depth of the horizontal plane z = z_plane (world) at every pixel centre."""
    T_world_cam = invert_transform(T)
    v, u = np.mgrid[0:height, 0:width]
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(u.shape)], -1)
    return (z_plane - T_world_cam[2, 3]) / (rays @ T_world_cam[2, :3])


@pytest.mark.parametrize("size", [(160, 120), (101, 77)])
def test_render_matches_analytic_plane(client, size):
    """Render depth of a tilted, rolled view of the table equals ray-cast depth at pixel centres."""
    width, height = size
    _box(client, [2.0, 2.0, 0.01], [0.0, 0.0, -0.01])  # top face at z = 0
    K = intrinsics_from_fov(width, height, FOV)
    T = look_at([0.5, -0.3, 0.4], [0.0, 0.0, 0.0], up=(1.0, 1.0, 0.0))  # depth varies along u and v
    rgb, depth, seg = render(client, K, T, width, height)
    assert rgb.shape == (height, width, 3) and rgb.dtype == np.uint8
    assert depth.shape == (height, width) and depth.dtype == np.float32
    hit = depth > 0  # the plane beyond `far` towards the horizon is clipped
    assert seg.dtype == np.int32 and np.all(seg[hit] == 0) and np.all(seg[~hit] == -1)
    assert hit.mean() > 0.8
    expected = _plane_depth(K, T, width, height)
    # A half-pixel error would show as ~1e-3 m here; float depth-buffer error is ~1e-6 m.
    assert np.abs(depth[hit] - expected[hit]).max() < 1e-4


def test_render_known_point_and_background(client):
    width, height = 160, 120
    box = _box(client, [0.05, 0.05, 0.05], [0.1, 0.05, 0.05])
    K = intrinsics_from_fov(width, height, FOV)
    T = look_at([0.4, -0.3, 0.6], [0.1, 0.05, 0.0])
    _, depth, seg = render(client, K, T, width, height, far=2.0)
    top_centre = np.array([[0.1, 0.05, 0.1]])
    uv, z = project(top_centre, K, T)
    u, v = np.rint(uv[0]).astype(int)
    assert seg[v, u] == box
    assert abs(depth[v, u] - z[0]) < 3e-3  # within the pixel's footprint on the tilted top face
    # Every box pixel around it shows the top face exactly where its ray meets z = 0.1.
    top = _plane_depth(K, T, width, height, z_plane=0.1)
    window = (slice(v - 3, v + 4), slice(u - 3, u + 4))
    assert np.all(seg[window] == box)
    np.testing.assert_allclose(depth[window], top[window], atol=1e-4)
    seen = unproject_world(depth, K, T)[v, u]
    assert abs(seen[2] - 0.1) < 1e-4
    # Nothing behind the box: background is depth 0, seg -1.
    assert np.all(depth[seg == -1] == 0) and np.any(seg == -1)
    assert np.all(depth[seg == box] > 0)
    # A far plane in front of the box drops it too.
    _, clipped, _ = render(client, K, T, width, height, far=0.3)
    assert np.all(clipped == 0)
