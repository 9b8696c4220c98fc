"""Cartesian control of the arm: pose errors and the damped-least-squares velocity law (paper, Eq. 1).

    dq = lambda (J^T J + damping I)^-1 J^T [p_target - p; r]

J: (6, n) Jacobian of the TCP (linear rows first, world frame); r: the
rotation error as a rotation vector, world frame. The twist lambda * error is
clipped to speed limits before it is mapped to joint velocities, so a far
target is approached at constant speed. A secondary task in the Jacobian's
null space pulls the joints towards the middle of their range (it moves no
part of the TCP), which keeps the wrist away from its limits. Everything here is pure numpy; the
simulated arm is :class:`cpn_eval.panda.PandaArm`.
"""
from __future__ import annotations

import numpy as np

from cpn_data.geometry import normalize


def rotation_vector(R: np.ndarray) -> np.ndarray:
    """(3,) axis * angle (rad) of a (3, 3) rotation matrix, angle in [0, pi]."""
    R = np.asarray(R, dtype=np.float64)
    cos = np.clip(0.5 * (np.trace(R) - 1.0), -1.0, 1.0)
    angle = float(np.arccos(cos))
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if angle < 1e-6:
        return 0.5 * w
    if np.pi - angle < 1e-4:  # near pi the antisymmetric part vanishes: use the symmetric part
        axis = np.sqrt(np.clip((np.diag(R) + 1.0) / 2.0, 0.0, None))
        k = int(np.argmax(axis))
        axis[np.arange(3) != k] = (R[k] + R[:, k])[np.arange(3) != k] / (4.0 * axis[k])
        return normalize(axis) * angle
    return w * (angle / (2.0 * np.sin(angle)))


def pose_error(T_target: np.ndarray, T: np.ndarray) -> np.ndarray:
    """(6,) [p_target - p; r], world frame: r rotates T's orientation onto T_target's (rotation vector)."""
    T_target, T = np.asarray(T_target, dtype=np.float64), np.asarray(T, dtype=np.float64)
    return np.concatenate([T_target[:3, 3] - T[:3, 3], rotation_vector(T_target[:3, :3] @ T[:3, :3].T)])


def limit_twist(twist: np.ndarray, max_speed: float, max_angular_speed: float) -> np.ndarray:
    """Scale a (6,) twist (m/s, rad/s) down uniformly so both parts respect their limits."""
    twist = np.asarray(twist, dtype=np.float64)
    lin, ang = np.linalg.norm(twist[:3]), np.linalg.norm(twist[3:])
    factor = min(1.0, max_speed / lin if lin > 0 else np.inf, max_angular_speed / ang if ang > 0 else np.inf)
    return twist * factor


def dls_velocity(J: np.ndarray, twist: np.ndarray, damping: float) -> np.ndarray:
    """(n,) joint velocities (J^T J + damping I)^-1 J^T twist for a (6, n) Jacobian and a (6,) twist."""
    J = np.asarray(J, dtype=np.float64)
    n = J.shape[1]
    return np.linalg.solve(J.T @ J + damping * np.eye(n), J.T @ np.asarray(twist, dtype=np.float64))


def nullspace_velocity(J: np.ndarray, dq_secondary: np.ndarray) -> np.ndarray:
    """(n,) the part of ``dq_secondary`` that leaves the TCP still: (I - J^+ J) dq_secondary."""
    J = np.asarray(J, dtype=np.float64)
    return dq_secondary - np.linalg.pinv(J) @ (J @ dq_secondary)


def reached(T_target: np.ndarray, T: np.ndarray, tolerance: float, angle_tolerance: float) -> bool:
    """Whether T is within ``tolerance`` (m) and ``angle_tolerance`` (rad) of T_target."""
    e = pose_error(T_target, T)
    return bool(np.linalg.norm(e[:3]) <= tolerance and np.linalg.norm(e[3:]) <= angle_tolerance)


def pointing_rotation(z: np.ndarray, x_hint: np.ndarray) -> np.ndarray:
    """(3, 3) rotation whose z axis is ``z`` and whose x axis is as close to ``x_hint`` as possible."""
    z = normalize(np.asarray(z, dtype=np.float64))
    x = np.asarray(x_hint, dtype=np.float64) - np.dot(x_hint, z) * z
    if np.linalg.norm(x) < 1e-6:  # hint along z: any perpendicular will do
        x = np.cross(z, [0.0, 1.0, 0.0] if abs(z[1]) < 0.9 else [1.0, 0.0, 0.0])
    x = normalize(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def flip_closer(T_target: np.ndarray, R_current: np.ndarray) -> np.ndarray:
    """T_target or T_target turned by pi about its z, whichever is the smaller rotation from R_current.

    A parallel-jaw grasp is the same grasp after that turn (the fingers swap),
    and the nearer one spares the wrist half a turn.
    """
    flip = np.diag([-1.0, -1.0, 1.0, 1.0])
    other = np.asarray(T_target) @ flip
    a = np.linalg.norm(rotation_vector(T_target[:3, :3] @ R_current.T))
    b = np.linalg.norm(rotation_vector(other[:3, :3] @ R_current.T))
    return other if b < a else np.asarray(T_target)
