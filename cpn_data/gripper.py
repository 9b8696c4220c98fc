"""Franka Panda hand geometry: the single source for every stage.

Everything is expressed in the TCP frame of ``cpn_data.geometry``: origin
midway between the finger pads, z = approach, y = closing axis. The hand base
(the ``panda_hand`` link frame of pybullet's ``franka_panda/panda.urdf``) sits
``HAND_DEPTH`` behind the TCP along -z.

The collision model is three axis-aligned boxes (palm, left finger, right
finger), the bounding boxes of the collision meshes that pybullet ships
(``franka_panda/meshes/collision/{hand,finger}.obj``), placed as the URDF
places them. Boxes are conservative: they contain the meshes.
"""
from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np

# Distance from the hand base (panda_hand frame) to the TCP, metres. Franka's
# default flange-to-TCP offset for the Franka Hand (F_T_EE, z = 0.1034 m), the
# value the paper uses.
HAND_DEPTH = 0.1034
# Maximum opening, metres: twice the finger joint limit (0.04 m) in panda.urdf.
MAX_WIDTH = 0.08
# Finger joints sit this far along the hand's z axis (panda.urdf, panda_finger_joint1).
FINGER_JOINT_Z = 0.0584
PANDA_DIR = "franka_panda"


def pybullet_data_path() -> Path:
    import pybullet_data

    return Path(pybullet_data.getDataPath())


def panda_urdf() -> Path:
    return pybullet_data_path() / PANDA_DIR / "panda.urdf"


@lru_cache(maxsize=None)
def _mesh_bounds(name: str) -> np.ndarray:
    """(2, 3) bounds of a collision mesh of the Panda, in its link frame."""
    import trimesh

    path = pybullet_data_path() / PANDA_DIR / "meshes" / "collision" / f"{name}.obj"
    mesh = trimesh.load(path, force="mesh")
    return np.asarray(mesh.bounds, dtype=np.float64)


def _to_tcp_z(z_hand: np.ndarray) -> np.ndarray:
    return z_hand - HAND_DEPTH


def hand_boxes(opening: float) -> np.ndarray:
    """Collision boxes of the hand opened to ``opening`` metres.

    Returns (3, 2, 3) float64: boxes [palm, left finger (+y), right finger (-y)],
    each as (min corner, max corner), TCP frame, metres.
    """
    if not 0.0 <= opening <= MAX_WIDTH + 1e-9:
        raise ValueError(f"opening {opening} outside [0, {MAX_WIDTH}]")
    palm = _mesh_bounds("hand").copy()
    palm[:, 2] = _to_tcp_z(palm[:, 2])
    finger = _mesh_bounds("finger").copy()  # left finger frame: pad face at y = 0, finger towards +y
    finger[:, 2] = _to_tcp_z(finger[:, 2] + FINGER_JOINT_Z)
    left = finger.copy()
    left[:, 1] += opening / 2.0
    right = finger.copy()  # the URDF turns the right finger by pi about z
    right[:, 0] = -finger[::-1, 0]
    right[:, 1] = -finger[::-1, 1] - opening / 2.0
    return np.stack([palm, left, right])


def finger_depth() -> float:
    """Length (m) of the fingers along z from the palm face to the tips."""
    b = _mesh_bounds("finger")
    return float(b[1, 2] - b[0, 2])


def points_in_boxes(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Which points lie inside any box. points: (..., 3); boxes: (B, 2, 3). Returns (...) bool."""
    inside = np.zeros(points.shape[:-1], dtype=bool)
    for lo, hi in boxes:
        inside |= np.all((points >= lo) & (points <= hi), axis=-1)
    return inside


def collision_points(opening: float, spacing: float) -> np.ndarray:
    """Points on the surfaces of the hand's collision boxes, TCP frame.

    opening: finger opening (m); spacing: grid spacing on each face (m).
    Returns (N, 3) float32. Used to count hand points in occupied TSDF voxels.
    """
    pts = []
    for lo, hi in hand_boxes(opening):
        axes = [np.linspace(lo[d], hi[d], max(2, int(np.ceil((hi[d] - lo[d]) / spacing)) + 1)) for d in range(3)]
        for d in range(3):
            for value in (lo[d], hi[d]):
                grid = [axes[e] if e != d else np.array([value]) for e in range(3)]
                pts.append(np.stack(np.meshgrid(*grid, indexing="ij"), axis=-1).reshape(-1, 3))
    return np.unique(np.concatenate(pts).round(6), axis=0).astype(np.float32)


def hand_mesh(opening: float):
    """The hand's collision meshes (palm and fingers) as one trimesh, TCP frame."""
    import trimesh

    root = pybullet_data_path() / PANDA_DIR / "meshes" / "collision"
    palm = trimesh.load(root / "hand.obj", force="mesh")
    palm.apply_translation([0.0, 0.0, -HAND_DEPTH])
    left = trimesh.load(root / "finger.obj", force="mesh")
    left.apply_translation([0.0, opening / 2.0, FINGER_JOINT_Z - HAND_DEPTH])
    right = trimesh.load(root / "finger.obj", force="mesh")
    right.apply_transform(trimesh.transformations.rotation_matrix(np.pi, [0, 0, 1]))
    right.apply_translation([0.0, -opening / 2.0, FINGER_JOINT_Z - HAND_DEPTH])
    return trimesh.util.concatenate([palm, left, right])
