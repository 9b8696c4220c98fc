"""Antipodal contact pairs on one object, with the Panda hand's collision test.

For each sampled surface point p1 (a mesh vertex, drawn with probability
proportional to its surface area), a ray starts just inside the surface and
runs along the inverse normal; its first exit through the surface is the
opposite contact p2. Everything here is in the object frame, metres.

Antipodal test (Coulomb friction, coefficient mu): the contact line d = p2 - p1
lies inside both friction cones, i.e. the angle between -n1 and d, and between
n2 and d, are both at most atan(mu). Quality = 1 - max(angle1, angle2) / (pi/2),
clipped to [0, 1]: 1 when both normals lie on the contact line.

Collision test: the hand, opened to min(width + margin, MAX_WIDTH), is placed
at each of A approach angles around the grasp vector (cpn_data.geometry
convention) and an angle is free when no object point lies inside any of the
hand's collision boxes (cpn_data.gripper), grown by max_edge / sqrt(3). The
points are the mesh split until no edge exceeds ``labels.max_edge``, so a box
that cuts the surface anywhere is caught (:mod:`cpn_data.hand_sweep`, the same
test the scene labels use).

Torque test (``labels.torque_ratio`` = k, 0: off): a pair is graspable only when
the object's centre of mass (uniform density) lies within k times the pair's
width of the contact line. Lifted, the weight turns the object about that line
with an arm up to this distance, and the pads' friction resists it over a patch
that a thin part keeps small: narrow pairs far from the centre of mass (a thin
rim or fin at the end of an object) are the ones that slip. In physics trials
of visible free positives under ``configs/stress.toml`` (400 grasps of 16
procedural-test piles, ``bench/bench_label_trials.py``) the pairs above k = 3
failed 16 times in 37, the others 9 times in 362.
"""
from __future__ import annotations

import numpy as np
import trimesh

from cpn_data import gripper
from cpn_data.geometry import approach_basis, normalize
from cpn_data.hand_sweep import HandSweep, split_points
from cpn_data.mesh import vertex_areas

# Rays whose exit lies closer than this (m) hit a face next to their own start
# (a concave corner), not the far side.
MIN_WIDTH = 1e-3


def _intersector(mesh: trimesh.Trimesh):
    try:
        from trimesh.ray.ray_pyembree import RayMeshIntersector

        return RayMeshIntersector(mesh)
    except ImportError:  # pragma: no cover - embreex missing
        from trimesh.ray.ray_triangle import RayMeshIntersector

        return RayMeshIntersector(mesh)


def sample_vertices(mesh: trimesh.Trimesh, count: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of up to ``count`` distinct vertices drawn with probability proportional to their area."""
    areas = vertex_areas(mesh)
    count = min(count, int(np.count_nonzero(areas > 0)))
    return np.sort(rng.choice(len(areas), size=count, replace=False, p=areas / areas.sum()))


def opposite_contacts(mesh: trimesh.Trimesh, idx: np.ndarray, ray_length: float, ray_offset: float):
    """Cast rays from vertices ``idx`` along their inverse normals.

    Returns (keep (K,) indices into idx, p2 (K, 3), n2 (K, 3)) for rays that
    exit the object within ``ray_length``; n2 is the interpolated outward
    vertex normal at the exit point.
    """
    v = np.asarray(mesh.vertices)[idx]
    n = np.asarray(mesh.vertex_normals)[idx]
    origins = v - ray_offset * n
    dirs = -n
    locations, ray_ids, tri_ids = _intersector(mesh).intersects_location(origins, dirs, multiple_hits=False)
    dist = np.einsum("ij,ij->i", locations - origins[ray_ids], dirs[ray_ids])
    exits = np.einsum("ij,ij->i", mesh.face_normals[tri_ids], dirs[ray_ids]) > 0
    ok = exits & (dist > MIN_WIDTH) & (dist <= ray_length)
    ray_ids, tri_ids, locations = ray_ids[ok], tri_ids[ok], locations[ok]
    order = np.argsort(ray_ids)
    ray_ids, tri_ids, locations = ray_ids[order], tri_ids[order], locations[order]
    bary = trimesh.triangles.points_to_barycentric(mesh.triangles[tri_ids], locations)
    vn = np.asarray(mesh.vertex_normals)[mesh.faces[tri_ids]]  # (K, 3, 3)
    n2 = normalize(np.einsum("kj,kjd->kd", bary, vn))
    return ray_ids, locations, n2


def antipodal_quality(p1, p2, n1, n2) -> tuple[np.ndarray, np.ndarray]:
    """Angles of the two normals to the contact line and the quality.

    p1, p2, n1, n2: (M, 3); n outward unit normals. Returns (max_angle (M,)
    radians, quality (M,) in [0, 1]).
    """
    d = normalize(p2 - p1)
    a1 = np.arccos(np.clip(np.einsum("ij,ij->i", -n1, d), -1, 1))
    a2 = np.arccos(np.clip(np.einsum("ij,ij->i", n2, d), -1, 1))
    worst = np.maximum(a1, a2)
    return worst, np.clip(1.0 - worst / (np.pi / 2), 0.0, 1.0)


def free_approaches(points: np.ndarray, p1: np.ndarray, p2: np.ndarray, num_angles: int, margin: float,
                    spacing: float = 0.0) -> np.ndarray:
    """Collision-free approach angles of the hand for each pair, against ``points``.

    points: (V, 3) object points; p1, p2: (M, 3) contacts, all in one frame (m);
    margin: extra opening (m); spacing: the points' spacing, by which the hand
    boxes grow by spacing / sqrt(3) so that a surface between the points is
    caught too (:mod:`cpn_data.hand_sweep`). Returns (M, num_angles) bool;
    pairs wider than the gripper get no free angle.
    """
    g = normalize(p2 - p1)
    e1, e2 = approach_basis(g)
    widths = np.linalg.norm(p2 - p1, axis=1)
    openings = np.minimum(widths + margin, gripper.MAX_WIDTH)
    sweep = HandSweep(num_angles, round(spacing / np.sqrt(3.0), 6))
    free = ~sweep.collisions(0.5 * (p1 + p2), g, e1, e2, openings, points)
    free[widths > gripper.MAX_WIDTH] = False
    return free


def torque_ratios(p1: np.ndarray, p2: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """(M,) distance of ``centre`` (3,) from each contact line through p1, p2 (M, 3), over the width |p2 - p1|."""
    d = p2 - p1
    widths = np.linalg.norm(d, axis=1)
    arm = np.linalg.norm(np.cross(centre[None] - p1, d), axis=1) / np.maximum(widths, 1e-12)
    return arm / np.maximum(widths, 1e-12)


def label_pairs(mesh: trimesh.Trimesh, cfg, rng: np.random.Generator, width_margin: float) -> dict:
    """Sample and label contact pairs on a watertight, subdivided mesh (object frame, metres).

    cfg: LabelsConfig; width_margin: the hand opens to min(width + margin, MAX_WIDTH) (``gripper.width_margin``). Returns a dict of arrays p1, p2, n1, n2 (M, 3), label
    (M,) uint8, quality (M,) float32, free (M, A) bool, and the tests' parts: antipodal (M,) bool,
    widths (M,) m, torque (M,) the torque ratio (:func:`torque_ratios`), torque_rejected (M,) bool: graspable
    but for the torque test.
    """
    idx = sample_vertices(mesh, cfg.max_pairs, rng)
    keep, p2, n2 = opposite_contacts(mesh, idx, cfg.ray_length, cfg.ray_offset)
    p1 = np.asarray(mesh.vertices)[idx[keep]]
    n1 = np.asarray(mesh.vertex_normals)[idx[keep]]
    worst, quality = antipodal_quality(p1, p2, n1, n2)
    antipodal = worst <= np.arctan(cfg.friction)
    widths = np.linalg.norm(p2 - p1, axis=1)
    points = split_points(np.asarray(mesh.vertices), np.asarray(mesh.faces), cfg.max_edge)
    free = free_approaches(points, p1, p2, cfg.approach_angles, width_margin, cfg.max_edge)
    torque = torque_ratios(p1, p2, np.asarray(mesh.center_mass, dtype=np.float64))
    graspable = antipodal & (widths <= gripper.MAX_WIDTH) & free.any(axis=1)
    label = graspable & (torque <= cfg.torque_ratio) if cfg.torque_ratio > 0 else graspable
    return dict(p1=p1, p2=p2, n1=n1, n2=n2, label=label.astype(np.uint8), quality=quality.astype(np.float32),
                free=free, antipodal=antipodal, widths=widths, torque=torque,
                torque_rejected=graspable & ~label, sampled=len(idx))
