"""Pinhole cameras: intrinsics, extrinsics, view sampling, projection and PyBullet rendering.

Conventions (DESIGN.md section 3):

- OpenCV camera frame: x right, y down, z forward (along the optical axis).
- ``K`` (``intrinsics``) is the (3, 3) pinhole matrix; pixel (u, v) is column u,
  row v, and integer (u, v) is a pixel *centre* (the image spans
  [-0.5, W - 0.5] x [-0.5, H - 0.5]).
- ``T_cam_world`` (``extrinsic``) is the (4, 4) world-to-camera transform.
- Depth images hold metric z along the optical axis (m), 0 where missing.

:func:`render` converts this convention to OpenGL's (x right, y up, z backward,
column-major matrices) for ``pybullet.getCameraImage``.
"""
from __future__ import annotations

import numpy as np

from cpn_data.bullet import pybullet
from cpn_data.geometry import invert_transform, normalize, transform_points

# Two directions whose cross product is shorter than this are taken as parallel in look_at.
PARALLEL_EPS = 1e-9
# OpenCV camera frame -> OpenGL camera frame: flip y (down -> up) and z (forward -> backward).
T_GL_CV = np.diag([1.0, -1.0, -1.0, 1.0])
# OpenGL depth-buffer values at or above this are the far plane / empty background.
DEPTH_BUFFER_FAR = 1.0 - 1e-7
# ER_TINY_RENDERER samples each pixel at its lower-left corner in OpenGL window
# coordinates, not at its centre: uncorrected, buffer pixel (u, v) shows the ray
# of pixel (u - 0.5, v + 0.5) of K (measured against an analytic plane with
# pybullet 3.2.6; tests/data/test_camera.py checks it). render() shifts the
# principal point by this much (pixels) to cancel it.
TINY_RENDERER_PRINCIPAL_SHIFT = (-0.5, 0.5)


def intrinsics_from_fov(width: int, height: int, fov_y_deg: float) -> np.ndarray:
    """(3, 3) float64 K for a ``width`` x ``height`` image with vertical field of view ``fov_y_deg`` (deg).

    Square pixels (fx = fy); the principal point is the exact image centre,
    ((W - 1) / 2, (H - 1) / 2) in the pixel-centre convention of this module.
    """
    if width <= 0 or height <= 0 or not 0.0 < fov_y_deg < 180.0:
        raise ValueError(f"bad camera: width={width}, height={height}, fov_y_deg={fov_y_deg}")
    f = 0.5 * height / np.tan(0.5 * np.deg2rad(fov_y_deg))
    return np.array([[f, 0.0, 0.5 * (width - 1)],
                     [0.0, f, 0.5 * (height - 1)],
                     [0.0, 0.0, 1.0]])


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """(4, 4) float64 T_cam_world of a camera at ``eye`` looking at ``target`` (world frame, m).

    OpenCV axes: z = unit(target - eye), x = unit(z x up) (image right), y = z x x
    (image down, so ``up`` points up in the image). When the view direction is
    parallel to ``up`` (eye straight above the target), ``up`` is replaced by the
    world axis least aligned with the view direction (+y for a top-down view, so
    image x is world +x and image down is world -y).
    """
    eye = np.asarray(eye, dtype=np.float64).reshape(3)
    target = np.asarray(target, dtype=np.float64).reshape(3)
    up = np.asarray(up, dtype=np.float64).reshape(3)
    forward = target - eye
    if np.linalg.norm(forward) < PARALLEL_EPS:
        raise ValueError(f"look_at: eye {eye.tolist()} and target coincide")
    z = normalize(forward)
    x = np.cross(z, up)
    if np.linalg.norm(x) < PARALLEL_EPS * max(np.linalg.norm(up), 1.0):
        axes = np.eye(3)[[1, 0, 2]]  # prefer +y, then +x, then +z
        up = axes[int(np.argmin(np.abs(axes @ z)))]
        x = np.cross(z, up)
    x = normalize(x)
    y = np.cross(z, x)
    T_world_cam = np.eye(4)
    T_world_cam[:3, 0], T_world_cam[:3, 1], T_world_cam[:3, 2], T_world_cam[:3, 3] = x, y, z, eye
    return invert_transform(T_world_cam)


def sample_views(rng: np.random.Generator, centre, radius, polar_deg, num: int) -> np.ndarray:
    """(num, 4, 4) float64 T_cam_world of cameras on a spherical cap, all looking at ``centre``.

    centre: (3,) world point (m); radius: (lo, hi) distance to the centre (m),
    uniform; polar_deg: (lo, hi) angle from world +z (deg), uniform in angle;
    azimuth uniform in [0, 2 pi). Draws radius, polar and azimuth arrays (in that
    order) from ``rng``.
    """
    centre = np.asarray(centre, dtype=np.float64).reshape(3)
    if num < 0 or radius[0] > radius[1] or polar_deg[0] > polar_deg[1]:
        raise ValueError(f"sample_views: bad num={num}, radius={tuple(radius)} or polar_deg={tuple(polar_deg)}")
    r = rng.uniform(radius[0], radius[1], size=num)
    polar = np.deg2rad(rng.uniform(polar_deg[0], polar_deg[1], size=num))
    azimuth = rng.uniform(0.0, 2.0 * np.pi, size=num)
    direction = np.stack([np.sin(polar) * np.cos(azimuth), np.sin(polar) * np.sin(azimuth), np.cos(polar)], -1)
    eyes = centre + r[:, None] * direction
    if num == 0:
        return np.zeros((0, 4, 4))
    return np.stack([look_at(eye, centre) for eye in eyes])


def project(points_world, K, T_cam_world) -> tuple[np.ndarray, np.ndarray]:
    """Project (N, 3) world points (m) into the image.

    Returns uv: (N, 2) float64 pixel coordinates (u = column, v = row; NaN for
    points with z <= 0) and z: (N,) float64 depth along the optical axis (m).
    """
    points = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
    p_cam = transform_points(T_cam_world, points)
    z = p_cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (p_cam[:, :2] / z[:, None]) @ np.asarray(K, dtype=np.float64)[:2, :2].T + np.asarray(K)[:2, 2]
    uv[z <= 0] = np.nan
    return uv, z


def unproject(depth, K) -> np.ndarray:
    """(H, W) depth (m, z along the optical axis) -> (H, W, 3) float32 points in the camera frame (m).

    Pixel (v, u) maps to z * K^-1 (u, v, 1); a pixel with depth 0 maps to (0, 0, 0).
    """
    depth = np.asarray(depth, dtype=np.float32)
    if depth.ndim != 2:
        raise ValueError(f"unproject: depth must be (H, W), got shape {depth.shape}")
    K = np.asarray(K, dtype=np.float64)
    h, w = depth.shape
    x = ((np.arange(w) - K[0, 2]) / K[0, 0]).astype(np.float32)  # (W,)
    y = ((np.arange(h) - K[1, 2]) / K[1, 1]).astype(np.float32)  # (H,)
    return np.stack([depth * x[None, :], depth * y[:, None], depth], axis=-1)


def unproject_world(depth, K, T_cam_world) -> np.ndarray:
    """(H, W) depth (m) -> (H, W, 3) float32 points in the world frame (m).

    Pixels with depth 0 map to the camera centre; mask them with ``depth > 0``.
    """
    p_cam = unproject(depth, K)
    T_world_cam = invert_transform(T_cam_world)
    return transform_points(T_world_cam, p_cam.reshape(-1, 3)).astype(np.float32).reshape(p_cam.shape)


def opengl_view_matrix(T_cam_world) -> np.ndarray:
    """(4, 4) OpenGL view matrix (world -> OpenGL camera: x right, y up, z backward), row-major."""
    return T_GL_CV @ np.asarray(T_cam_world, dtype=np.float64)


def opengl_projection_matrix(K, width: int, height: int, near: float, far: float) -> np.ndarray:
    """(4, 4) OpenGL projection matrix (row-major) equivalent to K for a ``width`` x ``height`` image.

    Maps the image's left/right edges (u = -0.5, W - 0.5) to NDC x = -1/+1 and
    its top/bottom edges (v = -0.5, H - 0.5) to NDC y = +1/-1 (row 0 of the
    buffer PyBullet returns is the top row), and depths near/far (m) to NDC
    z = -1/+1.
    """
    K = np.asarray(K, dtype=np.float64)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    P = np.zeros((4, 4))
    P[0, 0] = 2.0 * fx / width
    P[0, 1] = -2.0 * K[0, 1] / width  # skew (0 for intrinsics_from_fov)
    P[0, 2] = 1.0 - (2.0 * cx + 1.0) / width
    P[1, 1] = 2.0 * fy / height
    P[1, 2] = (2.0 * cy + 1.0) / height - 1.0
    P[2, 2] = -(far + near) / (far - near)
    P[2, 3] = -2.0 * far * near / (far - near)
    P[3, 2] = -1.0
    return P


def depth_from_buffer(buffer, near: float, far: float) -> np.ndarray:
    """OpenGL depth-buffer values in [0, 1] -> metric z (m) as float32; far plane / background -> 0."""
    d = np.asarray(buffer, dtype=np.float64)
    z = far * near / (far - (far - near) * d)
    z[(d >= DEPTH_BUFFER_FAR) | (z >= far)] = 0.0
    return z.astype(np.float32)


def render(client_id: int, K, T_cam_world, width: int, height: int, near: float = 0.05,
           far: float = 2.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render a PyBullet world with ER_TINY_RENDERER (works in DIRECT mode).

    K: (3, 3) intrinsics; T_cam_world: (4, 4) world-to-camera (OpenCV axes);
    near, far: clip distances (m). Returns rgb (H, W, 3) uint8, depth (H, W)
    float32 metric z along the optical axis (m; 0 where nothing is hit or at
    and beyond ``far``), seg (H, W) int32 PyBullet body ids (-1 = background).
    """
    K_render = np.array(K, dtype=np.float64)
    K_render[:2, 2] += TINY_RENDERER_PRINCIPAL_SHIFT
    view = opengl_view_matrix(T_cam_world)
    proj = opengl_projection_matrix(K_render, width, height, near, far)
    _, _, rgba, buffer, seg = pybullet.getCameraImage(
        width, height,
        viewMatrix=view.T.reshape(-1).tolist(),  # column-major, as OpenGL wants
        projectionMatrix=proj.T.reshape(-1).tolist(),
        renderer=pybullet.ER_TINY_RENDERER,
        physicsClientId=client_id)
    rgb = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[..., :3].copy()
    buffer = np.asarray(buffer, dtype=np.float32).reshape(height, width)
    seg = np.asarray(seg, dtype=np.int64).reshape(height, width).astype(np.int32)
    depth = depth_from_buffer(buffer, near, far)
    depth[seg < 0] = 0.0
    return rgb, depth, seg
