"""Rigid-body geometry shared by every stage.

Conventions (said once, here):

- Quaternions are (x, y, z, w), scalar last, as PyBullet uses them.
- A transform ``T_a_b`` is a 4x4 float matrix that maps points in frame b to
  frame a: ``p_a = T_a_b @ p_b``; chain them so inner frames cancel,
  ``T_world_tcp = T_world_obj @ T_obj_tcp``.
- Grasp (TCP) frame: z = approach direction (from the hand into the object),
  y = closing axis (the grasp vector p1 -> p2), x = y cross z.
- Approach angle k of A around a grasp vector g: z = cos(t) e1 + sin(t) e2 with
  t = 2 pi k / A and (e1, e2) = :func:`approach_basis` (g).
"""
from __future__ import annotations

import numpy as np


def normalize(v: np.ndarray, axis: int = -1, eps: float = 1e-12) -> np.ndarray:
    """Unit vectors along ``axis``; zero vectors stay zero."""
    n = np.linalg.norm(v, axis=axis, keepdims=True)
    return v / np.maximum(n, eps)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions (x, y, z, w) -> (..., 3, 3) rotation matrices."""
    q = normalize(np.asarray(q, dtype=np.float64))
    x, y, z, w = np.moveaxis(q, -1, 0)
    R = np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ], axis=-1)
    return R.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions (x, y, z, w), w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    m = R.reshape(-1, 3, 3)
    q = np.empty((len(m), 4))
    for i, r in enumerate(m):
        t = np.trace(r)
        if t > 0:
            s = 2.0 * np.sqrt(t + 1.0)
            q[i] = [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, 0.25 * s]
        else:
            a = int(np.argmax(np.diag(r)))
            b, c = (a + 1) % 3, (a + 2) % 3
            s = 2.0 * np.sqrt(1.0 + r[a, a] - r[b, b] - r[c, c])
            v = np.empty(4)
            v[a] = 0.25 * s
            v[b] = (r[b, a] + r[a, b]) / s
            v[c] = (r[c, a] + r[a, c]) / s
            v[3] = (r[c, b] - r[b, c]) / s
            q[i] = v
    q = normalize(q)
    q[q[:, 3] < 0] *= -1
    return q.reshape(R.shape[:-2] + (4,))


def make_transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(3, 3) rotation and (3,) translation -> (4, 4) transform."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def invert_transform(T: np.ndarray) -> np.ndarray:
    """Inverse of a (..., 4, 4) rigid transform."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) transform to (N, 3) points."""
    T = np.asarray(T)
    return points @ T[:3, :3].T + T[:3, 3]


def rotate_vectors(T: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """Rotate (N, 3) direction vectors by the rotation part of a (4, 4) transform."""
    return vectors @ np.asarray(T)[:3, :3].T


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random (3, 3) rotation matrix."""
    q = rng.normal(size=4)
    return quat_to_matrix(q / np.linalg.norm(q))


def approach_basis(g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Orthonormal basis (e1, e2) of the plane orthogonal to grasp vectors ``g``.

    g: (..., 3) unit vectors. Returns e1, e2 of the same shape, with e1 x e2 = g
    and e1 the direction in that plane closest to world -z (a top-down approach
    is angle 0); for g parallel to z, e1 = x.
    """
    g = normalize(np.asarray(g, dtype=np.float64))
    down = np.broadcast_to(np.array([0.0, 0.0, -1.0]), g.shape)
    e1 = down - np.sum(down * g, axis=-1, keepdims=True) * g
    small = np.linalg.norm(e1, axis=-1) < 1e-6
    if np.any(small):
        alt = np.broadcast_to(np.array([1.0, 0.0, 0.0]), g.shape)
        alt = alt - np.sum(alt * g, axis=-1, keepdims=True) * g
        e1 = np.where(small[..., None], alt, e1)
    e1 = normalize(e1)
    e2 = np.cross(g, e1)
    return e1, e2


def approach_directions(g: np.ndarray, num: int) -> np.ndarray:
    """Approach vectors around grasp vectors.

    g: (N, 3) unit grasp vectors. Returns (N, num, 3): for angle t_k = 2 pi k / num,
    z_k = cos(t_k) e1 + sin(t_k) e2, all orthogonal to g.
    """
    e1, e2 = approach_basis(g)
    t = 2.0 * np.pi * np.arange(num) / num
    return np.cos(t)[None, :, None] * e1[:, None, :] + np.sin(t)[None, :, None] * e2[:, None, :]


def grasp_frames(p1: np.ndarray, p2: np.ndarray, approach: np.ndarray) -> np.ndarray:
    """TCP poses of grasps: origin midway between the contacts.

    p1, p2: (N, 3) contacts (any frame); approach: (N, 3) unit approach vectors
    orthogonal to p2 - p1. Returns (N, 4, 4) transforms T_frame_tcp with
    y = closing axis (p1 -> p2), z = approach, x = y cross z.
    """
    y = normalize(p2 - p1)
    z = normalize(approach - np.sum(approach * y, axis=-1, keepdims=True) * y)
    x = np.cross(y, z)
    T = np.tile(np.eye(4), (len(p1), 1, 1))
    T[:, :3, 0] = x
    T[:, :3, 1] = y
    T[:, :3, 2] = z
    T[:, :3, 3] = 0.5 * (p1 + p2)
    return T


def angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle (rad) between (..., 3) vectors."""
    c = np.sum(normalize(a) * normalize(b), axis=-1)
    return np.arccos(np.clip(c, -1.0, 1.0))
