"""Contact labels in a scene: object labels moved by the settled poses and checked against the scene.

1. Each object's pairs are moved to the world by its pose (``world = T_world_obj @ (scale * p)``).
2. Surface filter: a pair is kept only when |clean TSDF| < ``scene.surface_threshold``
   at both contacts (an occluded contact is not ground truth).
3. Positive: graspable on its object (label 1) and, in the scene, at least one
   approach angle that was free on the object is free of the other objects, the
   tray and the table, and does not come from below (approach z > 0).
4. Negative: labelled 0 on the object, every approach colliding in the scene,
   or mismatched: a positive's p1 re-paired with another visible contact within
   the gripper's reach so that the grasp vector turns by more than
   ``scene.mismatch_angle`` and the new pair fails the antipodal test.

Hand check (exact geometry, not the TSDF): the other objects are their labelled
meshes with every edge split to at most ``scene.hand_spacing`` = e; a pair's
approach angle k collides when a vertex lies in a hand box inflated by
``e / sqrt(3)``, which is conservative: any point of a face lies within that
distance of one of its vertices, so a face that enters a box puts a vertex into
the inflated box. The tray walls are faces sampled on a grid as fine, the
table (z < 0) is analytic. This is more faithful than the
TSDF, which counts every unseen voxel as occupied, and as fast: the angles are
handled at once by a lookup table (see :class:`HandSweep`).

Frames: world, metres; the approach basis (e1, e2) of a pair is the object-frame
basis of :func:`cpn_data.geometry.approach_basis` rotated by the pose, so bit k
of the labels' ``free_mask`` is approach angle k here too.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from cpn_data import gripper
from cpn_data.geometry import approach_basis, normalize
from cpn_data.grid import Grid, trilinear
from cpn_data.store import ObjectLabels

# An approach whose z component exceeds this points upwards: the hand would come from below the table top.
APPROACH_MAX_Z = 0.0
RHO_BIN = 0.001  # radial bin of the hand lookup tables (m)
PHI_BINS_PER_ANGLE = 8  # angular bins of the lookup tables per approach-angle step
CHUNK_ELEMENTS = 4_000_000  # (pairs x points) handled at once by HandSweep (memory ~ 40 bytes each)


@dataclass
class SceneObject:
    """An object in the scene: its labels, pose (4, 4) T_world_obj and extra scale."""

    labels: ObjectLabels
    T_world_obj: np.ndarray
    scale: float = 1.0

    def world_vertices(self) -> np.ndarray:
        """(V, 3) float64 mesh vertices, world frame."""
        v = self.scale * np.asarray(self.labels.vertices, dtype=np.float64)
        return v @ self.T_world_obj[:3, :3].T + self.T_world_obj[:3, 3]

    def obstacle_points(self, spacing: float) -> np.ndarray:
        """(N, 3) world vertices of the mesh split until no edge is longer than ``spacing`` (m)."""
        v = _split_vertices(self.labels.object, np.asarray(self.labels.vertices), np.asarray(self.labels.faces),
                            spacing / self.scale)
        return self.scale * v @ self.T_world_obj[:3, :3].T + self.T_world_obj[:3, 3]


_SPLIT_CACHE: dict = {}


def _split_vertices(name: str, vertices: np.ndarray, faces: np.ndarray, max_edge: float) -> np.ndarray:
    """Vertices of the mesh after splitting every edge longer than ``max_edge`` (cached per process)."""
    key = (name, hashlib.sha1(np.ascontiguousarray(vertices).tobytes()).hexdigest(), round(max_edge, 7))
    if key not in _SPLIT_CACHE:
        if len(_SPLIT_CACHE) > 512:
            _SPLIT_CACHE.clear()
        v, _ = trimesh.remesh.subdivide_to_size(vertices, faces, max_edge=max_edge, max_iter=30)
        _SPLIT_CACHE[key] = np.asarray(v, dtype=np.float64)
    return _SPLIT_CACHE[key]


def world_pairs(obj: SceneObject) -> dict:
    """An object's labelled pairs in the world frame.

    Returns p1, p2, n1, n2 (M, 3) float64; e1, e2 (M, 3) the rotated approach
    basis; label (M,) bool; free (M, A) bool object-level free angles.
    """
    lab, T = obj.labels, np.asarray(obj.T_world_obj, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    p1 = obj.scale * np.asarray(lab.p1, dtype=np.float64) @ R.T + t
    p2 = obj.scale * np.asarray(lab.p2, dtype=np.float64) @ R.T + t
    g_obj = normalize(np.asarray(lab.p2, dtype=np.float64) - np.asarray(lab.p1, dtype=np.float64))
    e1, e2 = approach_basis(g_obj)
    return dict(p1=p1, p2=p2, n1=np.asarray(lab.n1, dtype=np.float64) @ R.T,
                n2=np.asarray(lab.n2, dtype=np.float64) @ R.T, e1=e1 @ R.T, e2=e2 @ R.T,
                label=np.asarray(lab.label).astype(bool), free=lab.free())


def surface_mask(tsdf_clean: np.ndarray, grid: Grid, points: np.ndarray, threshold: float) -> np.ndarray:
    """(N,) bool: |TSDF| < threshold at world points (N, 3) (trilinear; outside the grid fails)."""
    return np.abs(trilinear(tsdf_clean, grid.world_to_voxel(points), fill=-1.0)) < threshold


# ------------------------------------------------------------------ hand check


def _pack(bits: np.ndarray) -> np.ndarray:
    """(..., K) bool -> (..., W) uint64 words, bit k of the packed string = angle k."""
    k = bits.shape[-1]
    words = -(-k // 64)
    padded = np.zeros(bits.shape[:-1] + (words * 64,), dtype=bool)
    padded[..., :k] = bits
    return np.packbits(padded, axis=-1, bitorder="little").view(np.uint64)


def _unpack(words: np.ndarray, k: int) -> np.ndarray:
    """(..., W) uint64 -> (..., K) bool."""
    return np.unpackbits(words.view(np.uint8), axis=-1, bitorder="little")[..., :k].astype(bool)


class HandSweep:
    """Which approach angles of the hand collide with points, all angles at once.

    In a pair's frame (y = grasp vector g, approach z_k = cos t_k e1 + sin t_k e2,
    t_k = 2 pi k / K) a point at r from the grasp centre has TCP coordinates
    y = r.g, z = rho cos(phi - t_k), x = rho sin(phi - t_k), with (rho, phi) the
    polar coordinates of (r.e1, r.e2). So whether a point is inside a box's
    x-z rectangle at angle k depends on (rho, phi) only: a table over
    (rho, phi) bins holds the set of colliding angles as bits, made
    conservative by inflating the rectangles by the bin size. The y extent is
    tested exactly (fingers move with the opening).

    num_angles: K; margin: inflation of every box (m) on all sides.
    """

    def __init__(self, num_angles: int, margin: float):
        self.k = int(num_angles)
        self.margin = float(margin)
        boxes = gripper.hand_boxes(0.0)  # (3, 2, 3) palm, left, right; only y moves with the opening
        self.y0 = boxes[:, :, 1].copy()  # (3, 2) y ranges at zero opening
        self.side = np.array([0.0, 0.5, -0.5])  # y shift per unit opening
        self.tables, self.rho_max = _sweep_tables(self.k, round(self.margin, 6))
        self.phi_bins = self.tables.shape[2]
        self.flat_tables = self.tables.reshape(3, -1, self.tables.shape[-1])  # (3, R * PHI, W)
        # every point in a box lies in this y band (the palm's, which spans the fingers at any opening)
        top = boxes[1:, :, 1] + 0.5 * gripper.MAX_WIDTH * self.side[1:, None]
        self.band = (min(self.y0[0, 0], top.min()) - self.margin, max(self.y0[0, 1], top.max()) + self.margin)
        if self.band != (self.y0[0, 0] - self.margin, self.y0[0, 1] + self.margin):
            raise ValueError("HandSweep: the fingers reach past the palm along y")
        xz = boxes[1:, :, [0, 2]]
        self.finger_rho = float(np.sqrt((np.abs(xz).max(axis=1) ** 2).sum(axis=1)).max() + self.margin + 2 * RHO_BIN)

    def collisions(self, centres, g, e1, e2, openings, points, pair_owner=None, point_owner=None) -> np.ndarray:
        """(P, K) bool: approach k of pair p puts a point inside an (inflated) hand box.

        centres, g, e1, e2: (P, 3) grasp centres, unit grasp vectors and approach
        basis, world; openings: (P,) hand openings (m), at most MAX_WIDTH;
        points: (N, 3) world. pair_owner (P,), point_owner (N,): ints; a pair
        ignores the points of its own owner (its object, whose collisions its
        labels already hold).
        """
        P = len(centres)
        hit = np.zeros((P, self.tables.shape[-1]), dtype=np.uint64)
        if P == 0 or len(points) == 0:
            return _unpack(hit, self.k)
        pts = np.asarray(points, dtype=np.float32)
        pair_owner = np.full(P, -2) if pair_owner is None else np.asarray(pair_owner)
        point_owner = np.full(len(pts), -1) if point_owner is None else np.asarray(point_owner)
        reach = float(np.hypot(max(-self.band[0], self.band[1]), self.rho_max))  # farthest a box point gets
        cell_size = 0.25 * reach
        cells = np.floor(centres / cell_size).astype(np.int64)
        order = np.lexsort(cells.T[::-1])
        bounds = np.flatnonzero(np.r_[True, np.any(np.diff(cells[order], axis=0) != 0, axis=1), True])
        for a, b in zip(bounds[:-1], bounds[1:]):  # pairs of one cell share the points near it
            idx = order[a:b]
            mid = centres[idx].mean(axis=0)
            radius = reach + np.linalg.norm(centres[idx] - mid, axis=1).max()
            near = np.flatnonzero(np.sum((pts - mid.astype(np.float32)) ** 2, axis=1) <= radius ** 2)
            if len(near) == 0:
                continue
            step = max(1, CHUNK_ELEMENTS // len(near))
            for s in range(0, len(idx), step):
                sub = idx[s:s + step]
                hit[sub] = self._chunk(centres[sub], g[sub], e1[sub], e2[sub], openings[sub], pts[near],
                                       pair_owner[sub], point_owner[near])
        return _unpack(hit, self.k)

    def _chunk(self, c, g, e1, e2, openings, pts, pair_owner, point_owner) -> np.ndarray:
        f32 = np.float32
        C, N = len(c), len(pts)
        basis = np.concatenate([g, e1, e2]).astype(f32)  # (3C, 3)
        offset = np.concatenate([np.sum(g * c, 1), np.sum(e1 * c, 1), np.sum(e2 * c, 1)]).astype(f32)
        YAB = basis @ pts.T  # (3C, N): y, a, b of every point in every pair's frame
        YAB -= offset[:, None]
        Y, A, B = YAB[:C], YAB[C:2 * C], YAB[2 * C:]
        R2 = A * A
        R2 += B * B
        cand = R2 < f32(self.rho_max ** 2)
        cand &= Y >= f32(self.band[0])
        cand &= Y <= f32(self.band[1])
        cand &= point_owner.astype(np.int32)[None, :] != pair_owner.astype(np.int32)[:, None]
        ci, ni = np.nonzero(cand)  # sorted by pair
        out = np.zeros((C, self.tables.shape[-1]), dtype=np.uint64)
        if len(ci) == 0:
            return out
        flat = ci * N + ni
        rho = np.sqrt(R2.ravel()[flat])
        rho_bin = np.minimum((rho * f32(1.0 / RHO_BIN)).astype(np.int64), self.tables.shape[1] - 1)
        phi_bin = (np.arctan2(B.ravel()[flat], A.ravel()[flat]) * f32(self.phi_bins / (2 * np.pi))).astype(np.int64)
        phi_bin = np.where(phi_bin < 0, phi_bin + self.phi_bins - 1, phi_bin)  # truncation -> floor below 0
        cell = rho_bin * self.phi_bins + phi_bin
        words = np.take(self.flat_tables[0], cell, axis=0)  # palm: its y range is the band itself
        fingers = np.flatnonzero(rho < f32(self.finger_rho))
        if len(fingers):
            y = Y.ravel()[flat[fingers]]
            shift = 0.5 * openings[ci[fingers]]
            for box in (1, 2):
                lo = self.y0[box, 0] + self.side[box] * 2 * shift - self.margin
                hi = self.y0[box, 1] + self.side[box] * 2 * shift + self.margin
                inside = fingers[(y >= lo) & (y <= hi)]
                words[inside] |= np.take(self.flat_tables[box], cell[inside], axis=0)
        starts = np.flatnonzero(np.r_[True, ci[1:] != ci[:-1]])
        out[ci[starts]] = np.bitwise_or.reduceat(words, starts, axis=0)
        return out


@lru_cache(maxsize=8)
def _sweep_tables(num_angles: int, margin: float) -> tuple[np.ndarray, float]:
    """(3, R, PHI, W) uint64 colliding-angle bits per (box, rho bin, phi bin), and rho_max (m)."""
    boxes = gripper.hand_boxes(0.0)
    xz = boxes[:, :, [0, 2]]  # (3, 2, 2) x-z rectangles in the TCP frame
    corners = np.abs(xz).max(axis=1)
    rho_max = float(np.sqrt((corners ** 2).sum(axis=1)).max() + margin + 2 * RHO_BIN)
    nr = int(np.ceil(rho_max / RHO_BIN))
    nphi = PHI_BINS_PER_ANGLE * num_angles
    rho = (np.arange(nr) + 0.5) * RHO_BIN  # (R,)
    dphi = 2 * np.pi / nphi
    phi = (np.arange(nphi) + 0.5) * dphi  # (PHI,)
    t = 2 * np.pi * np.arange(num_angles) / num_angles  # (K,)
    cell = np.sqrt((0.5 * RHO_BIN) ** 2 + ((rho + 0.5 * RHO_BIN) * 0.5 * dphi) ** 2)  # (R,) half-diagonal of a bin
    psi = phi[:, None] - t[None, :]  # (PHI, K)
    x = rho[:, None, None] * np.sin(psi)[None]  # (R, PHI, K)
    z = rho[:, None, None] * np.cos(psi)[None]
    grow = (margin + cell)[:, None, None]
    tables = []
    for (xlo, zlo), (xhi, zhi) in xz:
        inside = (x >= xlo - grow) & (x <= xhi + grow) & (z >= zlo - grow) & (z <= zhi + grow)
        tables.append(_pack(inside))
    return np.stack(tables), rho_max


def table_collisions(centres, g, e1, e2, openings, num_angles: int, table_z: float = 0.0) -> np.ndarray:
    """(P, K) bool: some hand box corner lies below the table top at approach k (exact for boxes)."""
    t = 2 * np.pi * np.arange(num_angles) / num_angles
    zk = np.cos(t)[None] * e1[:, 2:3] + np.sin(t)[None] * e2[:, 2:3]  # (P, K) z of the approach
    xk = np.cos(t)[None] * e2[:, 2:3] - np.sin(t)[None] * e1[:, 2:3]  # (P, K) z of the TCP x axis
    lowest = np.full(zk.shape, np.inf)
    boxes = gripper.hand_boxes(0.0)
    side = (0.0, 0.5, -0.5)
    for (lo, hi), s in zip(boxes, side):
        for cx in (lo[0], hi[0]):
            for cz in (lo[2], hi[2]):
                for cy in (lo[1], hi[1]):
                    y = cy + s * openings  # (P,)
                    z = centres[:, 2:3] + cx * xk + cz * zk + (y * g[:, 2])[:, None]
                    lowest = np.minimum(lowest, z)
    return lowest < table_z


def wall_points(tray, spacing: float) -> np.ndarray:
    """(N, 3) points on the inner and top faces of the tray walls, ``spacing`` apart (m)."""
    pts = []
    for T, half in tray.walls():
        for axis_fixed, sign in ((1, 1.0), (2, 1.0)):  # inner face (+y of the box) and top face (+z)
            others = [a for a in range(3) if a != axis_fixed]
            axes = [np.linspace(-half[a], half[a], max(2, int(np.ceil(2 * half[a] / spacing)) + 1)) for a in others]
            u, v = np.meshgrid(*axes, indexing="ij")
            local = np.zeros(u.shape + (3,))
            local[..., others[0]], local[..., others[1]] = u, v
            local[..., axis_fixed] = sign * half[axis_fixed]
            pts.append(local.reshape(-1, 3) @ T[:3, :3].T + T[:3, 3])
    return np.concatenate(pts)


# ------------------------------------------------------------------ mismatched pairs


def mismatched_pairs(rng: np.random.Generator, p1, g, n1, pool, pool_normals, count: int, max_width: float,
                     min_width: float, min_angle_deg: float, friction: float) -> tuple[np.ndarray, np.ndarray]:
    """Re-pair contacts into negatives.

    p1, g, n1: (P, 3) first contacts of positives, their unit grasp vectors and
    outward normals; pool, pool_normals: (Q, 3) visible contacts and normals.
    For ``count`` positives drawn at random, p2 is a random pool point within
    [min_width, max_width] of p1 whose grasp vector turns by more than
    ``min_angle_deg`` from g and that fails the antipodal test with ``friction``.
    Returns (p1 (R, 3), p2 (R, 3)), R <= count.
    """
    if count <= 0 or len(p1) == 0 or len(pool) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    cos_turn = np.cos(np.deg2rad(min_angle_deg))
    cos_cone = np.cos(np.arctan(friction))
    tree = cKDTree(pool)
    picks = rng.choice(len(p1), size=count, replace=count > len(p1))
    near = tree.query_ball_point(p1[picks], r=max_width)
    out1, out2 = [], []
    for i, cand in zip(picks, near):
        if not cand:
            continue
        cand = np.asarray(cand)
        d = pool[cand] - p1[i]
        w = np.linalg.norm(d, axis=1)
        u = d / np.maximum(w, 1e-12)[:, None]
        antipodal = (u @ -n1[i] >= cos_cone) & (np.sum(u * pool_normals[cand], axis=1) >= cos_cone)
        ok = (w >= min_width) & (u @ g[i] < cos_turn) & ~antipodal
        if ok.any():
            j = cand[rng.choice(np.flatnonzero(ok))]
            out1.append(p1[i])
            out2.append(pool[j])
    if not out1:
        return np.zeros((0, 3)), np.zeros((0, 3))
    return np.asarray(out1), np.asarray(out2)


# ------------------------------------------------------------------ the whole scene


def label_scene(objects: list[SceneObject], tsdf_clean: np.ndarray, grid: Grid, tray, scene_cfg, width_margin: float,
                rng: np.random.Generator) -> dict:
    """Positive and negative pairs of a settled scene.

    objects: the settled objects; tsdf_clean: (nx, ny, nz) noise-free TSDF on
    ``grid``; tray: the :class:`cpn_data.simulation.Tray` (or None);
    width_margin: the hand opens to min(width + margin, MAX_WIDTH).
    Returns pos (P, 2, 3), neg (Q, 2, 3) float64 world pairs (p1, p2), the
    positives' free approach masks ``pos_free`` (P, K) bool, and ``stats``.
    """
    if not objects:
        raise ValueError("label_scene: no objects")
    ks = {o.labels.approach_angles for o in objects}
    if len(ks) != 1:
        raise ValueError(f"label_scene: objects labelled with different approach_angles {sorted(ks)}")
    K = ks.pop()
    parts = [world_pairs(o) for o in objects]
    cat = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
    owner = np.concatenate([np.full(len(p["p1"]), i) for i, p in enumerate(parts)])
    p1, p2 = cat["p1"], cat["p2"]
    visible = (surface_mask(tsdf_clean, grid, p1, scene_cfg.surface_threshold)
               & surface_mask(tsdf_clean, grid, p2, scene_cfg.surface_threshold))
    graspable = cat["label"] & cat["free"].any(axis=1)
    cand = np.flatnonzero(visible & graspable)

    # scene check of the candidates' approaches
    c = 0.5 * (p1[cand] + p2[cand])
    g = normalize(p2[cand] - p1[cand])
    e1, e2 = cat["e1"][cand], cat["e2"][cand]
    widths = np.linalg.norm(p2[cand] - p1[cand], axis=1)
    openings = np.minimum(widths + width_margin, gripper.MAX_WIDTH)
    t = 2 * np.pi * np.arange(K) / K
    approach_z = np.cos(t)[None] * e1[:, 2:3] + np.sin(t)[None] * e2[:, 2:3]
    free = cat["free"][cand] & (approach_z <= APPROACH_MAX_Z)
    spacing = scene_cfg.hand_spacing
    margin = spacing / np.sqrt(3.0)  # every face point lies this close to a vertex of the split mesh
    sweep = HandSweep(K, margin)
    free &= ~table_collisions(c, g, e1, e2, openings, K)
    # cheapest first; only pairs with an angle still free go on to the next obstacle
    obstacles = [o.obstacle_points(spacing) for o in objects]
    stages = [(wall_points(tray, spacing / np.sqrt(1.5)), None)] if tray is not None else []
    stages.append((np.concatenate(obstacles), np.concatenate([np.full(len(v), i) for i, v in enumerate(obstacles)])))
    for points, point_owner in stages:
        live = np.flatnonzero(free.any(axis=1))
        free[live] &= ~sweep.collisions(c[live], g[live], e1[live], e2[live], openings[live], points,
                                        owner[cand][live], point_owner)
    ok = free.any(axis=1)
    pos_idx, collide_idx = cand[ok], cand[~ok]
    label_neg_idx = np.flatnonzero(visible & ~graspable)

    # mismatched negatives from the positives
    vis = np.flatnonzero(visible)
    pool = np.concatenate([p1[vis], p2[vis]])
    pool_n = np.concatenate([cat["n1"][vis], cat["n2"][vis]])
    max_width = min(min(o.labels.max_width for o in objects), gripper.MAX_WIDTH)
    count = int(round(scene_cfg.mismatch_ratio * len(pos_idx)))
    m1, m2 = mismatched_pairs(rng, p1[pos_idx], normalize(p2[pos_idx] - p1[pos_idx]), cat["n1"][pos_idx],
                              pool, pool_n, count, max_width, grid.voxel_size, scene_cfg.mismatch_angle,
                              min(o.labels.friction for o in objects))
    neg_idx = np.concatenate([collide_idx, label_neg_idx])
    pos = np.stack([p1[pos_idx], p2[pos_idx]], axis=1)
    neg = np.concatenate([np.stack([p1[neg_idx], p2[neg_idx]], axis=1), np.stack([m1, m2], axis=1).reshape(-1, 2, 3)])
    stats = dict(pairs=int(len(p1)), visible=int(visible.sum()), candidates=int(len(cand)),
                 positives=int(len(pos_idx)), neg_collision=int(len(collide_idx)),
                 neg_label=int(len(label_neg_idx)), neg_mismatch=int(len(m1)), hand_margin=round(float(margin), 5))
    return dict(pos=pos, neg=neg, pos_free=free[ok], pos_owner=owner[pos_idx], stats=stats)
