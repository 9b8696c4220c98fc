"""Kinect-style depth noise: the model of Nguyen, Izadi and Lovell (3DIMPVT 2012).

"Modeling Kinect Sensor Noise for Improved 3D Reconstruction and Tracking",
as the CPN paper's appendix applies it to rendered depth:

- theta: the angle between the surface normal and the optical axis (the
  camera's z axis), estimated from the clean depth; clipped to
  :data:`THETA_MAX` (85 deg) so the 90 deg pole of the lateral model is never
  reached.
- lateral: each pixel takes the depth of a pixel shifted by Gaussian noise of
  sigma_L(theta) = 0.8 + 0.035 theta / (pi/2 - theta) pixels per image axis
  (nearest-neighbour sampling, so no depth is interpolated across an edge).
- axial: z += N(0, sigma_z), sigma_z = 0.0012 + 0.0019 (z - 0.4)^2 metres.
- missing: a pixel is kept with probability cos(theta), else set to 0.

A depth of 0 (or any non-positive or non-finite value) is missing on input and
stays 0.
"""
from __future__ import annotations

import numpy as np

from cpn_data.camera import unproject

# Nguyen et al. 2012, eq. for the lateral noise: sigma_L = A + B * theta / (pi/2 - theta) (pixels).
LATERAL_A = 0.8
LATERAL_B = 0.035
# Nguyen et al. 2012, axial noise (no angle term, as in the CPN appendix):
# sigma_z = A + B * (z - Z0)^2 (metres).
AXIAL_A = 0.0012
AXIAL_B = 0.0019
AXIAL_Z0 = 0.4
# Largest surface angle used (rad): the lateral model diverges at 90 deg (CPN appendix clips to 85 deg).
THETA_MAX = np.deg2rad(85.0)
# Normals shorter than this (m^2, cross product of pixel steps) are undefined: theta = THETA_MAX.
NORMAL_EPS = 1e-20


def lateral_sigma(theta) -> np.ndarray:
    """Lateral noise std (pixels) for surface angles ``theta`` (rad, array), Nguyen et al. 2012."""
    theta = np.minimum(np.asarray(theta, dtype=np.float32), np.float32(THETA_MAX))
    return (LATERAL_A + LATERAL_B * theta / (np.float32(np.pi / 2) - theta)).astype(np.float32)


def axial_sigma(z) -> np.ndarray:
    """Axial noise std (m) at depths ``z`` (m, array), Nguyen et al. 2012 without the angle term."""
    z = np.asarray(z, dtype=np.float32)
    return (AXIAL_A + AXIAL_B * (z - np.float32(AXIAL_Z0)) ** 2).astype(np.float32)


def _neighbours(a: np.ndarray, axis: int, fill) -> tuple[np.ndarray, np.ndarray]:
    """(previous, next) neighbour of each element of 2-D ``a`` along ``axis``; ``fill`` past the border."""
    prev = np.full_like(a, fill)
    nxt = np.full_like(a, fill)
    if axis == 0:
        prev[1:], nxt[:-1] = a[:-1], a[1:]
    else:
        prev[:, 1:], nxt[:, :-1] = a[:, :-1], a[:, 1:]
    return prev, nxt


def _tangent(points: list[np.ndarray], valid: np.ndarray, axis: int) -> tuple[list[np.ndarray], np.ndarray]:
    """Finite-difference derivative of camera-frame points along image ``axis`` (0 = rows, 1 = columns).

    points: [x, y, z] (H, W) float32 components. Central difference where both
    neighbours are valid, one-sided where only one is; returns ([dx, dy, dz],
    defined (H, W) bool).
    """
    prev_m, next_m = _neighbours(valid, axis, False)
    out = []
    for c in points:
        prev_c, next_c = _neighbours(c, axis, 0.0)
        out.append(np.where(next_m, next_c, c) - np.where(prev_m, prev_c, c))
    return out, valid & (prev_m | next_m)


def surface_angle(depth, intrinsics) -> np.ndarray:
    """(H, W) float32 angle theta (rad) between the surface normal and the optical axis at each pixel.

    depth: (H, W) metres (z along the optical axis, 0 = missing); intrinsics:
    (3, 3) K. The normal is the cross product of the finite differences of the
    unprojected camera-frame points along the image rows and columns (central,
    or one-sided next to a missing pixel); the optical axis is the camera's z
    axis, as in Nguyen et al. (2012). theta is clipped to THETA_MAX; a pixel whose normal is
    undefined (missing, or no valid neighbour along an axis) gets THETA_MAX.
    """
    depth = np.asarray(depth, dtype=np.float32)
    valid = depth > 0  # also False for NaN
    xyz = np.moveaxis(unproject(np.where(valid, depth, np.float32(0.0)), intrinsics), -1, 0)  # (3, H, W)
    (ax, ay, az), ok_col = _tangent(list(xyz), valid, axis=1)
    (bx, by, bz), ok_row = _tangent(list(xyz), valid, axis=0)
    nx, ny, nz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx  # normal = d/du x d/dv
    nn = nx * nx + ny * ny + nz * nz
    defined = ok_row & ok_col & (nn > NORMAL_EPS)
    with np.errstate(divide="ignore", invalid="ignore"):
        cos = np.abs(nz) / np.sqrt(nn)
    theta = np.arccos(np.clip(np.where(defined, cos, np.float32(0.0)), 0.0, 1.0))
    return np.minimum(theta, np.float32(THETA_MAX)).astype(np.float32, copy=False)


def lateral_offsets(sigma_px, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Source pixels for the lateral noise.

    sigma_px: (H, W) std of the shift (pixels) per image axis. Draws shifts
    (2, H, W) float32 ~ N(0, sigma_px) (row shift first) from ``rng`` and
    returns (rows (H, W) int64, cols (H, W) int64, shifts): pixel (v, u) takes
    its value from (rows[v, u], cols[v, u]) = nearest pixel to (v, u) + shift,
    clamped to the image.
    """
    sigma = np.asarray(sigma_px, dtype=np.float32)
    h, w = sigma.shape
    shifts = rng.standard_normal((2, h, w), dtype=np.float32) * sigma
    rows = np.rint(np.arange(h, dtype=np.float32)[:, None] + shifts[0]).astype(np.int64).clip(0, h - 1)
    cols = np.rint(np.arange(w, dtype=np.float32)[None, :] + shifts[1]).astype(np.int64).clip(0, w - 1)
    return rows, cols, shifts


def kinect_noise(depth, intrinsics, rng: np.random.Generator, lateral: bool = True, axial: bool = True,
                 missing: bool = True) -> np.ndarray:
    """Noisy copy of a clean depth image (Nguyen et al. 2012 model; see the module docstring).

    depth: (H, W) float32 metres, z along the optical axis, 0 = missing;
    intrinsics: (3, 3) K; rng: the generator all noise is drawn from (in the
    order lateral, axial, missing, each only when enabled). Returns a new
    (H, W) float32 image in metres; the input is never modified. theta comes
    from the clean depth and travels with the laterally sampled value; the
    axial noise uses the sampled depth; a value pushed to <= 0 becomes missing,
    and so does every pixel that is missing in the clean image.
    """
    depth = np.asarray(depth, dtype=np.float32)
    if depth.ndim != 2:
        raise ValueError(f"kinect_noise: depth must be (H, W), got shape {depth.shape}")
    if np.asarray(intrinsics).shape != (3, 3):
        raise ValueError(f"kinect_noise: intrinsics must be (3, 3), got shape {np.asarray(intrinsics).shape}")
    valid = depth > 0
    if not valid.any():
        return np.zeros_like(depth)
    clean = np.where(valid, depth, np.float32(0.0))
    theta = surface_angle(clean, intrinsics)
    out = clean
    if lateral:
        rows, cols, _ = lateral_offsets(lateral_sigma(theta), rng)
        out = clean[rows, cols]
        theta = theta[rows, cols]
    valid = out > 0
    if axial:
        noisy = out + rng.standard_normal(out.shape, dtype=np.float32) * axial_sigma(out)
        out = np.where(valid & (noisy > 0), noisy, np.float32(0.0))
    if missing:
        keep = rng.random(out.shape, dtype=np.float32) < np.cos(theta)
        out = np.where(keep, out, np.float32(0.0))
    # A pixel missing in the clean image stays missing, whatever its lateral source.
    return np.where(clean > 0, out, np.float32(0.0)).astype(np.float32, copy=False)
