"""Non-maximum suppression of grasp poses over position and orientation."""
from __future__ import annotations

import numpy as np


def rotation_distance(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Angle (rad) between grasp orientations, the gripper's symmetry included.

    Ra: (A, 3, 3), Rb: (B, 3, 3) TCP rotations. Turning a parallel-jaw grasp by
    pi about its approach axis (z) gives the same grasp, so the result is the
    smaller of the geodesic angles to Rb and to Rb turned by pi about z.
    Returns (A, B) in [0, pi/2].
    """
    dots = np.einsum("aic,bic->abc", Ra, Rb)  # (A, B, 3): column-wise dot products
    trace = dots.sum(axis=-1)  # tr(Ra^T Rb)
    trace_flip = -dots[..., 0] - dots[..., 1] + dots[..., 2]  # tr(Ra^T Rb Rz(pi))
    cos = (np.maximum(trace, trace_flip) - 1.0) / 2.0
    return np.arccos(np.clip(cos, -1.0, 1.0))


def nms(positions: np.ndarray, rotations: np.ndarray, radius: float, angle: float,
        max_keep: int | None = None) -> np.ndarray:
    """Greedy suppression over grasps already sorted best first.

    positions: (M, 3) metres; rotations: (M, 3, 3); radius (m) and angle (rad):
    a grasp is dropped when a better kept grasp lies closer than ``radius``
    and turned by less than ``angle``. Returns the kept indices (K,) int64,
    best first, at most ``max_keep``.
    """
    positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    rotations = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    alive = np.ones(len(positions), dtype=bool)
    kept = []
    while alive.any() and (max_keep is None or len(kept) < max_keep):
        i = int(np.argmax(alive))  # best remaining
        kept.append(i)
        near = np.linalg.norm(positions - positions[i], axis=-1) < radius
        turned = rotation_distance(rotations[i:i + 1], rotations)[0] < angle
        alive &= ~(near & turned)
        alive[i] = False
    return np.asarray(kept, dtype=np.int64)
