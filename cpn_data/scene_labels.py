"""Contact labels in a scene: object labels moved by the settled poses and checked against the scene.

1. Each object's pairs are moved to the world by its pose (``world = T_world_obj @ (scale * p)``).
2. Surface filter: a pair is kept only when |clean TSDF| < ``scene.surface_threshold``
   at both contacts (an occluded contact is not ground truth): the clean TSDF
   of all views for the all-views set, and the clean TSDF of the first n views
   for the pairs of ``tsdf/<n>``.
3. Positive: graspable on its object (label 1) and, in the scene, at least one
   approach angle that was free on the object is free of the other objects, the
   tray and the table, and does not come from below (approach z > 0).
4. Negative: labelled 0 on the object, every approach colliding in the scene,
   or mismatched: a positive's p1 re-paired with another visible contact within
   the gripper's reach so that the grasp vector turns by more than
   ``scene.mismatch_angle`` and the new pair fails the antipodal test; and hard
   mismatched: p2 slid along the surface of the positive's p2 (facing the same
   way) so that the grasp vector turns by between ``scene.mismatch_angle`` and
   ``scene.hard_mismatch_angle``, the friction cone on one pair of faces.
   A volume stores its negatives as the colliding pairs, then those labelled 0,
   then the mismatched ones, then the hard mismatched ones; the scene's
   ``label_stats`` count the four (``neg_collision``, ``neg_label``,
   ``neg_mismatch``, ``neg_hard``) for the labels of all its views.

Grasp depth (``scene.depth_rule``): the hand takes the detector's grasp depth
(:mod:`cpn_eval.poses`): where its lowest box corner at the closing line would
lie less than ``detect.table_clearance`` above the table, the TCP moves back
along the approach just far enough, at most the fingertips' reach past the TCP
less ``detect.pad_margin`` (:class:`PullBack`, depths rounded up to
``DEPTH_STEP``). The table and the other objects are checked with the hand
there, and a hand still less than the clearance above the table (a slanted
approach, which moving back lifts too little) collides, as in the detector;
the object's own free angles stay those of its labels (at the closing line:
moving back takes the hand away from its own object). Without the rule, a
pair low on an object whose fingertips would dip into the table is a collision
negative, though the detector grasps it from a little further back.

Hand check (exact geometry, not the TSDF): the other objects are their labelled
meshes with every edge split to at most ``scene.hand_spacing`` = e; a pair's
approach angle k collides when a vertex lies in a hand box inflated by
``e / sqrt(3)``, which is conservative: any point of a face lies within that
distance of one of its vertices, so a face that enters a box puts a vertex into
the inflated box. The tray walls are faces sampled on a grid as fine, the
table (z < 0) is analytic. This is more faithful than the
TSDF, which counts every unseen voxel as occupied, and as fast: the angles are
handled at once by a lookup table (:class:`cpn_data.hand_sweep.HandSweep`).

Frames: world, metres; the approach basis (e1, e2) of a pair is the object-frame
basis of :func:`cpn_data.geometry.approach_basis` rotated by the pose, so bit k
of the labels' ``free_mask`` is approach angle k here too.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from cpn_data import gripper
from cpn_data.geometry import approach_basis, normalize
from cpn_data.grid import Grid, trilinear
from cpn_data.hand_sweep import HandSweep, split_points
from cpn_data.store import ObjectLabels

# An approach whose z component exceeds this points upwards: the hand would come from below the table top.
APPROACH_MAX_Z = 0.0
DEPTH_STEP = 0.0025  # m; grasp depths are rounded up to this (one hand check per distinct depth)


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
        _SPLIT_CACHE[key] = split_points(vertices, faces, max_edge)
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


def scene_pairs(objects: list[SceneObject]) -> tuple[dict, np.ndarray]:
    """The objects' world pairs (:func:`world_pairs`) concatenated, and (M,) the object index of each pair."""
    parts = [world_pairs(o) for o in objects]
    cat = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
    return cat, np.concatenate([np.full(len(p["p1"]), i) for i, p in enumerate(parts)])


def surface_mask(tsdf_clean: np.ndarray, grid: Grid, points: np.ndarray, threshold: float) -> np.ndarray:
    """(N,) bool: |TSDF| < threshold at world points (N, 3) (trilinear; outside the grid fails)."""
    return np.abs(trilinear(tsdf_clean, grid.world_to_voxel(points), fill=-1.0)) < threshold


# ------------------------------------------------------------------ hand check


def approach_z(e1, e2, num_angles: int) -> np.ndarray:
    """(P, K) world z component of approach k = cos t_k e1 + sin t_k e2 of pairs with bases e1, e2 (P, 3)."""
    t = 2 * np.pi * np.arange(num_angles) / num_angles
    return np.cos(t)[None] * e1[:, 2:3] + np.sin(t)[None] * e2[:, 2:3]


def hand_lowest(g, e1, e2, openings, num_angles: int) -> np.ndarray:
    """(P, K) world z of the hand boxes' lowest corner at approach k, relative to the TCP (m, exact for boxes).

    g, e1, e2: (P, 3) grasp vectors and approach bases; openings: (P,) m.
    """
    t = 2 * np.pi * np.arange(num_angles) / num_angles
    zk = approach_z(e1, e2, num_angles)  # (P, K) z of the approach
    xk = np.cos(t)[None] * e2[:, 2:3] - np.sin(t)[None] * e1[:, 2:3]  # (P, K) z of the TCP x axis
    lowest = np.full(zk.shape, np.inf)
    side = gripper.PART_SIDE[gripper.box_parts()]
    for (lo, hi), s in zip(gripper.hand_boxes(0.0), side):  # a box's lowest corner: the lowest end on each axis
        y = np.minimum((lo[1] + s * openings) * g[:, 2], (hi[1] + s * openings) * g[:, 2])  # (P,)
        z = np.minimum(lo[0] * xk, hi[0] * xk) + np.minimum(lo[2] * zk, hi[2] * zk) + y[:, None]
        lowest = np.minimum(lowest, z)
    return lowest


def table_collisions(centres, g, e1, e2, openings, num_angles: int, table_z: float = 0.0,
                     depth: np.ndarray | None = None) -> np.ndarray:
    """(P, K) bool: some hand box corner lies below the table top at approach k (exact for boxes).

    depth: (P, K) grasp depths (m; the TCP moved back along approach k), zero when None.
    """
    low = centres[:, 2:3] + hand_lowest(g, e1, e2, openings, num_angles)
    if depth is not None:
        low = low - depth * approach_z(e1, e2, num_angles)  # moving back by d lifts the hand by -d z_k
    return low < table_z


@dataclass(frozen=True)
class PullBack:
    """The detector's grasp-depth rule for the label's hand boxes (module docstring).

    clearance: the hand's lowest point is moved this far (m) above the table
    top; max_depth: the farthest (m) the TCP moves back along the approach.
    """

    clearance: float
    max_depth: float

    @classmethod
    def from_config(cls, cfg) -> "PullBack | None":
        """The rule of ``cfg.detect``, or None where ``cfg.scene.depth_rule`` is off."""
        if not cfg.scene.depth_rule:
            return None
        tips = float(gripper.part_bounds(0.0)[[gripper.LEFT, gripper.RIGHT], 1, 2].max())  # fingertips past the TCP
        return cls(float(cfg.detect.table_clearance), max(0.0, tips - float(cfg.detect.pad_margin)))

    def depths(self, centres, g, e1, e2, openings, num_angles: int, table_z: float = 0.0) -> np.ndarray:
        """(P, K) grasp depth (m) at approach k: the least that lifts the hand to the clearance, rounded up to
        DEPTH_STEP, at most max_depth; 0 where the hand clears already or moving back does not lift it."""
        low = centres[:, 2:3] + hand_lowest(g, e1, e2, openings, num_angles)
        down = -approach_z(e1, e2, num_angles)  # how much moving back lifts the hand, per metre
        need = (table_z + self.clearance - low) / np.maximum(down, 1e-9)
        need = np.where((need > 0) & (down > 1e-9), need, 0.0)
        steps = np.ceil(np.round(need / DEPTH_STEP, 6))  # the rounding keeps an exact multiple where it is
        return np.minimum(steps * DEPTH_STEP, self.max_depth)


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


def _repair(rng: np.random.Generator, p1, n1, pool, pool_normals, count: int, max_width: float, min_width: float,
            friction: float, accept) -> tuple[np.ndarray, np.ndarray]:
    """Re-pair ``count`` first contacts drawn from p1 (P, 3), outward normals n1, with pool points.

    For a drawn row i, p2 is a random pool point within [min_width, max_width] of p1[i] that fails the
    antipodal test with ``friction`` and that ``accept(i, u (C, 3), cand (C,))`` allows (u: the unit
    vectors from p1[i] to the candidates ``cand``, indices into pool). Returns (p1 (R, 3), p2 (R, 3)),
    R <= count.
    """
    if count <= 0 or len(p1) == 0 or len(pool) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    cos_cone = np.cos(np.arctan(friction))
    tree = cKDTree(pool)
    picks = rng.choice(len(p1), size=count, replace=count > len(p1))
    near = tree.query_ball_point(p1[picks], r=max_width)
    rows, out2 = [], []
    for i, cand in zip(picks, near):
        if not cand:
            continue
        cand = np.asarray(cand)
        d = pool[cand] - p1[i]
        w = np.linalg.norm(d, axis=1)
        u = d / np.maximum(w, 1e-12)[:, None]
        antipodal = (u @ -n1[i] >= cos_cone) & (np.sum(u * pool_normals[cand], axis=1) >= cos_cone)
        ok = (w >= min_width) & ~antipodal & accept(i, u, cand)
        if ok.any():
            rows.append(i)
            out2.append(pool[cand[rng.choice(np.flatnonzero(ok))]])
    if not rows:
        return np.zeros((0, 3)), np.zeros((0, 3))
    return p1[np.asarray(rows)], np.asarray(out2)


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
    cos_turn = np.cos(np.deg2rad(min_angle_deg))
    return _repair(rng, p1, n1, pool, pool_normals, count, max_width, min_width, friction,
                   lambda i, u, cand: u @ g[i] < cos_turn)


def hard_mismatched_pairs(rng: np.random.Generator, p1, g, n1, n2, pool, pool_normals, count: int,
                          max_width: float, min_width: float, min_angle_deg: float, max_angle_deg: float,
                          friction: float) -> tuple[np.ndarray, np.ndarray]:
    """Hard mismatched negatives: p2 slid along the surface of the positive's p2, out of the friction cone.

    As :func:`mismatched_pairs`, with n2 (P, 3) the positives' second outward
    normals, but p2 must face as the positive's p2 does (its normal within
    ``min_angle_deg`` of n2) and the grasp vector turns by between
    ``min_angle_deg`` and ``max_angle_deg`` from g: the same two faces, the
    contact line tilted just past the cone. These are the negatives that teach
    the cone on one surface; a broad re-pairing mostly lands on other faces.
    Returns (p1 (R, 3), p2 (R, 3)), R <= count.
    """
    cos_min, cos_max = np.cos(np.deg2rad(min_angle_deg)), np.cos(np.deg2rad(max_angle_deg))

    def accept(i, u, cand):
        turn = u @ g[i]
        return (turn < cos_min) & (turn >= cos_max) & (pool_normals[cand] @ n2[i] >= cos_min)

    return _repair(rng, p1, n1, pool, pool_normals, count, max_width, min_width, friction, accept)


NEGATIVE_KINDS = ("collision", "label", "mismatched", "hard")  # the order of a volume's negatives


def negative_kinds(num_pos: int, num_neg: int, label_stats: dict) -> np.ndarray | None:
    """(num_pos + num_neg,) int8: 0 for positives, 1 + the index in NEGATIVE_KINDS for negatives.

    label_stats: a scene's counts for the pairs of all its views (``neg_collision``, ``neg_label``,
    ``neg_mismatch``, ``neg_hard``; scenes made before the hard mismatched negatives count none).
    None when the counts do not describe these pairs (a volume of fewer views).
    """
    counts = [label_stats.get(f"neg_{k}", -1) for k in ("collision", "label", "mismatch")]
    counts.append(label_stats.get("neg_hard", 0))
    if num_pos != label_stats.get("positives", -1) or num_neg != sum(counts) or min(counts) < 0:
        return None
    return np.repeat(np.arange(len(NEGATIVE_KINDS) + 1), [num_pos] + counts).astype(np.int8)


# ------------------------------------------------------------------ the whole scene


def scene_free(objects: list[SceneObject], cat: dict, owner: np.ndarray, idx: np.ndarray, tray, scene_cfg,
               width_margin: float, K: int, pull_back: PullBack | None = None) -> np.ndarray:
    """(len(idx), K) bool: approach k of pair idx[i] is free on its object, not from below, and clear of the scene.

    cat: the objects' world pairs concatenated (:func:`world_pairs`); owner: (M,) object of each pair;
    pull_back: the grasp depth of the hand checked against the table, tray and other objects (none: zero).
    """
    p1, p2 = cat["p1"][idx], cat["p2"][idx]
    c = 0.5 * (p1 + p2)
    g = normalize(p2 - p1)
    e1, e2 = cat["e1"][idx], cat["e2"][idx]
    openings = np.minimum(np.linalg.norm(p2 - p1, axis=1) + width_margin, gripper.MAX_WIDTH)
    free = cat["free"][idx] & (approach_z(e1, e2, K) <= APPROACH_MAX_Z)
    depth = np.zeros(free.shape) if pull_back is None else pull_back.depths(c, g, e1, e2, openings, K)
    # with the rule, as in the detector, a hand that moving back cannot lift to the clearance collides
    table_z = 0.0 if pull_back is None else pull_back.clearance - 1e-6
    free &= ~table_collisions(c, g, e1, e2, openings, K, table_z=table_z, depth=depth)
    spacing = scene_cfg.hand_spacing
    margin = spacing / np.sqrt(3.0)  # every face point lies this close to a vertex of the split mesh
    # cheapest first; only pairs with an angle still free go on to the next obstacle
    obstacles = [o.obstacle_points(spacing) for o in objects]
    stages = [(wall_points(tray, spacing / np.sqrt(1.5)), None)] if tray is not None else []
    stages.append((np.concatenate(obstacles), np.concatenate([np.full(len(v), i) for i, v in enumerate(obstacles)])))
    for points, point_owner in stages:
        for d in np.unique(depth[free]):  # one sweep per grasp depth still in play; it answers that depth's angles
            at_d = free & (depth == d)
            live = np.flatnonzero(at_d.any(axis=1))
            hit = HandSweep(K, margin, d).collisions(c[live], g[live], e1[live], e2[live], openings[live], points,
                                                     owner[idx][live], point_owner)
            free[live] &= ~(hit & at_d[live])
    return free


def _pairs_in_view(objects, cat, owner, visible, graspable, free, grid, scene_cfg, rng, mismatched=None) -> dict:
    """Positives and negatives among the pairs ``visible`` (M,) bool in one clean TSDF.

    graspable: (M,) bool, labelled 1 with a free angle on the object; free: (M, K) bool scene-free approaches
    (:func:`scene_free`, for every graspable pair visible in some volume); mismatched: (m1, m2, hard) mismatched
    negatives to use (hard: (R,) bool, which are hard ones), else drawn from these positives and visible contacts. The result's ``mismatched``
    holds them.
    """
    p1, p2 = cat["p1"], cat["p2"]
    cand = visible & graspable
    ok = cand & free.any(axis=1)
    pos_idx, collide_idx = np.flatnonzero(ok), np.flatnonzero(cand & ~ok)
    label_neg_idx = np.flatnonzero(visible & ~graspable)

    if mismatched is None:  # mismatched negatives from the positives, the broad ones then the hard ones
        vis = np.flatnonzero(visible)
        pool = np.concatenate([p1[vis], p2[vis]])
        pool_n = np.concatenate([cat["n1"][vis], cat["n2"][vis]])
        max_width = min(min(o.labels.max_width for o in objects), gripper.MAX_WIDTH)
        friction = min(o.labels.friction for o in objects)
        q1, g, n1 = p1[pos_idx], normalize(p2[pos_idx] - p1[pos_idx]), cat["n1"][pos_idx]
        broad = mismatched_pairs(rng, q1, g, n1, pool, pool_n, int(round(scene_cfg.mismatch_ratio * len(pos_idx))),
                                 max_width, grid.voxel_size, scene_cfg.mismatch_angle, friction)
        hard = hard_mismatched_pairs(rng, q1, g, n1, cat["n2"][pos_idx], pool, pool_n,
                                     int(round(scene_cfg.hard_mismatch_ratio * len(pos_idx))), max_width,
                                     grid.voxel_size, scene_cfg.mismatch_angle, scene_cfg.hard_mismatch_angle,
                                     friction)
        mismatched = (np.concatenate([broad[0], hard[0]]), np.concatenate([broad[1], hard[1]]),
                      np.repeat([False, True], [len(broad[0]), len(hard[0])]))
    m1, m2, is_hard = mismatched
    neg_idx = np.concatenate([collide_idx, label_neg_idx])
    pos = np.stack([p1[pos_idx], p2[pos_idx]], axis=1)
    neg = np.concatenate([np.stack([p1[neg_idx], p2[neg_idx]], axis=1), np.stack([m1, m2], axis=1).reshape(-1, 2, 3)])
    stats = dict(pairs=int(len(p1)), visible=int(visible.sum()), candidates=int(cand.sum()),
                 positives=int(len(pos_idx)), neg_collision=int(len(collide_idx)),
                 neg_label=int(len(label_neg_idx)), neg_mismatch=int((~is_hard).sum()), neg_hard=int(is_hard.sum()))
    return dict(pos=pos, neg=neg, pos_free=free[pos_idx], pos_owner=owner[pos_idx], stats=stats,
                mismatched=(m1, m2, is_hard))


def label_scene(objects: list[SceneObject], tsdf_clean: np.ndarray, grid: Grid, tray, scene_cfg, width_margin: float,
                rng: np.random.Generator, clean_views: dict | None = None, pull_back: PullBack | None = None) -> dict:
    """Positive and negative pairs of a settled scene.

    objects: the settled objects; tsdf_clean: (nx, ny, nz) noise-free TSDF of
    all views on ``grid``; tray: the :class:`cpn_data.simulation.Tray` (or None);
    width_margin: the hand opens to min(width + margin, MAX_WIDTH);
    clean_views: {n: (nx, ny, nz) noise-free TSDF of the first n views};
    pull_back: the grasp depth of the hand check (:meth:`PullBack.from_config`; none: zero).
    Returns pos (P, 2, 3), neg (Q, 2, 3) float64 world pairs (p1, p2), the
    positives' free approach masks ``pos_free`` (P, K) bool, ``pos_owner``
    and ``stats``, all filtered by ``tsdf_clean``; and ``views``: {n: the same
    keys, filtered by clean_views[n]}. The hand check does not depend on the
    views: it runs once, on every graspable pair visible in some volume; the
    mismatched negatives of view count n are those of the all-views set whose
    two contacts lie on the surface of clean_views[n].
    """
    if not objects:
        raise ValueError("label_scene: no objects")
    ks = {o.labels.approach_angles for o in objects}
    if len(ks) != 1:
        raise ValueError(f"label_scene: objects labelled with different approach_angles {sorted(ks)}")
    K = ks.pop()
    cat, owner = scene_pairs(objects)
    clean_views = dict(clean_views or {})

    def visible_in(volume):
        return (surface_mask(volume, grid, cat["p1"], scene_cfg.surface_threshold)
                & surface_mask(volume, grid, cat["p2"], scene_cfg.surface_threshold))

    same = {n for n, vol in clean_views.items() if np.array_equal(vol, tsdf_clean)}  # all the views: reuse
    visible = {None: visible_in(tsdf_clean)} | {n: visible_in(v) for n, v in clean_views.items() if n not in same}
    graspable = cat["label"] & cat["free"].any(axis=1)
    check = np.flatnonzero(np.logical_or.reduce(list(visible.values())) & graspable)
    free = np.zeros((len(owner), K), dtype=bool)
    free[check] = scene_free(objects, cat, owner, check, tray, scene_cfg, width_margin, K, pull_back)
    result = _pairs_in_view(objects, cat, owner, visible.pop(None), graspable, free, grid, scene_cfg, rng)
    result["stats"]["hand_margin"] = round(float(scene_cfg.hand_spacing / np.sqrt(3.0)), 5)
    m1, m2, is_hard = result["mismatched"]
    views = {}
    for n, vis in visible.items():
        seen = (surface_mask(clean_views[n], grid, m1, scene_cfg.surface_threshold)
                & surface_mask(clean_views[n], grid, m2, scene_cfg.surface_threshold))
        views[n] = _pairs_in_view(objects, cat, owner, vis, graspable, free, grid, scene_cfg, rng,
                                  (m1[seen], m2[seen], is_hard[seen]))
    result["views"] = {n: views.get(n, dict(result)) for n in sorted(clean_views)}
    return result
