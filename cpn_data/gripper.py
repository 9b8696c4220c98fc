"""Franka Panda hand geometry: the single source for every stage.

Everything is expressed in the TCP frame of ``cpn_data.geometry``: origin
midway between the finger pads, z = approach, y = closing axis. The hand base
(the ``panda_hand`` link frame of pybullet's ``franka_panda/panda.urdf``) sits
``HAND_DEPTH`` behind the TCP along -z.

The collision model is a union of axis-aligned boxes that contains the convex
hulls of the collision meshes pybullet ships
(``franka_panda/meshes/collision/{hand,finger}.obj``), placed as the URDF
places them. Each hull's bounding box is split in two, again and again (a k-d
split: the box whose split removes the most volume, at a quarter, half or three
quarters along its best axis), and every piece is shrunk to the exact bounds of
the hull inside it: ``PALM_BOXES`` boxes for the palm, ``FINGER_BOXES`` per
finger, 1.16 times the hulls' volume in all (the three bounding boxes were 1.66
times). Each box belongs to a part, :data:`PALM`, :data:`LEFT` (+y) or
:data:`RIGHT` (-y); the fingers' boxes move along y with the opening.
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
# Boxes per part of the collision model; measured box volume / hull volume:
# palm 1.161 (16 boxes), finger 1.095 (6 boxes), the whole hand 1.157.
PALM_BOXES = 16
FINGER_BOXES = 6
SPLIT_FRACTIONS = (0.25, 0.5, 0.75)  # where along an axis a box may be split
PALM, LEFT, RIGHT = 0, 1, 2  # part ids of :func:`box_parts`
PART_SIDE = np.array([0.0, 0.5, -0.5])  # y shift of each part's boxes per metre of opening
_EPS = 1e-9  # m; geometric tolerance of the hull clipping


def pybullet_data_path() -> Path:
    import pybullet_data

    return Path(pybullet_data.getDataPath())


def panda_urdf() -> Path:
    return pybullet_data_path() / PANDA_DIR / "panda.urdf"


def _mesh_path(name: str) -> Path:
    return pybullet_data_path() / PANDA_DIR / "meshes" / "collision" / f"{name}.obj"


@lru_cache(maxsize=None)
def _hull(name: str):
    """Convex hull of a collision mesh, link frame: (vertices (H, 3), edges (E, 2), equations (F, 4), volume)."""
    import trimesh
    from scipy.spatial import ConvexHull

    mesh = trimesh.load(_mesh_path(name), force="mesh")
    hull = ConvexHull(np.unique(np.asarray(mesh.vertices, dtype=np.float64), axis=0))
    remap = np.full(len(hull.points), -1)
    remap[hull.vertices] = np.arange(len(hull.vertices))
    tri = remap[hull.simplices]
    edges = np.unique(np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [0, 2]]]), axis=1), axis=0)
    return hull.points[hull.vertices], edges, hull.equations, float(hull.volume)


def _clipped_bounds(name: str, lo: np.ndarray, hi: np.ndarray) -> np.ndarray | None:
    """(2, 3) exact bounds of the hull of mesh ``name`` inside the box [lo, hi]; None when they do not meet.

    The vertices of the intersection of two convex polytopes are among: the
    vertices of each inside the other and the crossings of each one's edges
    with the other's faces; the bounds of those points are the exact bounds.
    """
    v, edges, eq, _ = _hull(name)
    normals, offsets = eq[:, :3], eq[:, 3]  # inside: normals @ x + offsets <= 0
    in_box = lambda p: p[np.all((p >= lo - _EPS) & (p <= hi + _EPS), axis=1)]  # noqa: E731
    in_hull = lambda p: p[np.all(p @ normals.T + offsets <= _EPS, axis=1)]  # noqa: E731
    corners = np.array([[(lo, hi)[(i >> d) & 1][d] for d in range(3)] for i in range(8)])
    found = [in_box(v), in_hull(corners)]
    a, d = v[edges[:, 0]], v[edges[:, 1]] - v[edges[:, 0]]
    with np.errstate(divide="ignore", invalid="ignore"):
        for axis in range(3):
            for value in (lo[axis], hi[axis]):  # hull edges through the box's faces
                t = (value - a[:, axis]) / d[:, axis]
                ok = (t >= 0) & (t <= 1)
                found.append(in_box(a[ok] + t[ok, None] * d[ok]))
            others = [e for e in range(3) if e != axis]
            for u in (lo[others[0]], hi[others[0]]):  # box edges along ``axis`` through the hull's faces
                for w in (lo[others[1]], hi[others[1]]):
                    base = np.zeros(3)
                    base[others] = u, w
                    t = -(normals @ base + offsets) / normals[:, axis]
                    t = t[np.isfinite(t) & (t >= lo[axis] - _EPS) & (t <= hi[axis] + _EPS)]
                    p = np.repeat(base[None], len(t), axis=0)
                    p[:, axis] = t
                    found.append(in_hull(p))
    pts = np.concatenate(found)
    if len(pts) == 0:
        return None
    bounds = np.clip(np.stack([pts.min(axis=0), pts.max(axis=0)]), lo, hi)
    return np.where(np.abs(bounds - lo) < _EPS, lo, np.where(np.abs(bounds - hi) < _EPS, hi, bounds))


def _volume(boxes) -> float:
    return float(sum(np.prod(b[1] - b[0]) for b in boxes))


def _best_split(name: str, box: np.ndarray) -> tuple[float, list]:
    """(volume removed, the two tight child boxes) of the best split of ``box``."""
    best = (0.0, [box])
    for axis in range(3):
        for frac in SPLIT_FRACTIONS:
            cut = box[0, axis] + frac * (box[1, axis] - box[0, axis])
            hi, lo = box[1].copy(), box[0].copy()
            hi[axis], lo[axis] = cut, cut
            children = [c for c in (_clipped_bounds(name, box[0], hi), _clipped_bounds(name, lo, box[1]))
                        if c is not None]
            gain = _volume([box]) - _volume(children)
            if gain > best[0]:
                best = (gain, children)
    return best


@lru_cache(maxsize=None)
def _split_boxes(name: str, count: int) -> np.ndarray:
    """(count, 2, 3) boxes of disjoint interiors whose union contains the hull of mesh ``name``, link frame."""
    v = _hull(name)[0]
    boxes = [np.stack([v.min(axis=0), v.max(axis=0)])]
    splits = [_best_split(name, boxes[0])]
    while len(boxes) < count:
        i = int(np.argmax([s[0] for s in splits]))
        if splits[i][0] <= 0:
            break
        children = splits.pop(i)[1]
        boxes.pop(i)
        boxes += children
        splits += [_best_split(name, c) for c in children]
    return np.stack(boxes)


@lru_cache(maxsize=None)
def _closed_boxes() -> tuple[np.ndarray, np.ndarray]:
    """Boxes at zero opening, TCP frame, (B, 2, 3), and their parts (B,)."""
    palm = _split_boxes("hand", PALM_BOXES).copy()
    palm[:, :, 2] -= HAND_DEPTH
    left = _split_boxes("finger", FINGER_BOXES).copy()  # left finger frame: pad face at y = 0, finger towards +y
    left[:, :, 2] += FINGER_JOINT_Z - HAND_DEPTH
    right = left.copy()  # the URDF turns the right finger by pi about z: (x, y) -> (-x, -y)
    right[:, :, :2] = -left[:, ::-1, :2]
    parts = np.repeat([PALM, LEFT, RIGHT], [len(palm), len(left), len(right)])
    return np.concatenate([palm, left, right]), parts.astype(np.int64)


def box_parts() -> np.ndarray:
    """(B,) int64: the part (PALM, LEFT, RIGHT) of each box of :func:`hand_boxes`."""
    return _closed_boxes()[1].copy()


def _check_opening(opening: float) -> None:
    if not 0.0 <= opening <= MAX_WIDTH + 1e-9:
        raise ValueError(f"opening {opening} outside [0, {MAX_WIDTH}]")


def hand_boxes(opening: float) -> np.ndarray:
    """Collision boxes of the hand opened to ``opening`` metres.

    Returns (B, 2, 3) float64: each box as (min corner, max corner), TCP
    frame, metres; :func:`box_parts` says which part each belongs to (palm
    boxes first, then the left finger's (+y), then the right finger's).
    """
    _check_opening(opening)
    boxes, parts = _closed_boxes()
    out = boxes.copy()
    out[:, :, 1] += (PART_SIDE[parts] * opening)[:, None]
    return out


def part_bounds(opening: float) -> np.ndarray:
    """(3, 2, 3) bounding box of each part [palm, left, right], TCP frame (the bounds of the meshes)."""
    boxes, parts = hand_boxes(opening), box_parts()
    return np.stack([np.stack([boxes[parts == p, 0].min(axis=0), boxes[parts == p, 1].max(axis=0)])
                     for p in (PALM, LEFT, RIGHT)])


def hull_volume() -> float:
    """Volume (m^3) of the convex hulls of the palm and both fingers' collision meshes."""
    return _hull("hand")[3] + 2 * _hull("finger")[3]


def finger_depth() -> float:
    """Length (m) of the fingers along z from the palm face to the tips."""
    v = _hull("finger")[0]
    return float(v[:, 2].max() - v[:, 2].min())


def points_in_boxes(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Which points lie inside any box. points: (..., 3); boxes: (B, 2, 3). Returns (...) bool."""
    inside = np.zeros(points.shape[:-1], dtype=bool)
    for lo, hi in boxes:
        inside |= np.all((points >= lo) & (points <= hi), axis=-1)
    return inside


def _face_points(lo: np.ndarray, hi: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Grid points on the six faces of a box and their outward normals: (N, 3), (N, 3)."""
    axes = [np.linspace(lo[d], hi[d], max(2, int(np.ceil((hi[d] - lo[d]) / spacing)) + 1)) for d in range(3)]
    pts, normals = [], []
    for d in range(3):
        for value, sign in ((lo[d], -1.0), (hi[d], 1.0)):
            grid = [axes[e] if e != d else np.array([value]) for e in range(3)]
            face = np.stack(np.meshgrid(*grid, indexing="ij"), axis=-1).reshape(-1, 3)
            pts.append(face)
            normals.append(np.tile(np.eye(3)[d] * sign, (len(face), 1)))
    return np.concatenate(pts), np.concatenate(normals)


def part_collision_points(opening: float, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Points on the surface of each part's union of boxes, TCP frame.

    opening: finger opening (m); spacing: grid spacing on each box face (m).
    A face point just outside which another box of the same part lies is
    inside the part and left out. Returns (points (N, 3) float32, part (N,)
    int64); a finger's points move rigidly with the opening.
    """
    boxes, parts = hand_boxes(opening), box_parts()
    out_pts, out_parts = [], []
    for p in (PALM, LEFT, RIGHT):
        own = boxes[parts == p]
        pts, normals = zip(*(_face_points(lo, hi, spacing) for lo, hi in own))
        pts, normals = np.concatenate(pts), np.concatenate(normals)
        keep = ~points_in_boxes(pts + 1e-6 * normals, own)  # covered just outside: an inner face
        pts = np.unique(pts[keep].round(6), axis=0)
        out_pts.append(pts)
        out_parts.append(np.full(len(pts), p))
    return np.concatenate(out_pts).astype(np.float32), np.concatenate(out_parts)


def collision_points(opening: float, spacing: float) -> np.ndarray:
    """Points on the surface of the hand's collision boxes, TCP frame.

    opening: finger opening (m); spacing: grid spacing on each face (m).
    Returns (N, 3) float32. Used to count hand points in occupied TSDF voxels.
    """
    return part_collision_points(opening, spacing)[0]


def hand_mesh(opening: float):
    """The hand's collision meshes (palm and fingers) as one trimesh, TCP frame."""
    import trimesh

    palm = trimesh.load(_mesh_path("hand"), force="mesh")
    palm.apply_translation([0.0, 0.0, -HAND_DEPTH])
    left = trimesh.load(_mesh_path("finger"), force="mesh")
    left.apply_translation([0.0, opening / 2.0, FINGER_JOINT_Z - HAND_DEPTH])
    right = trimesh.load(_mesh_path("finger"), force="mesh")
    right.apply_transform(trimesh.transformations.rotation_matrix(np.pi, [0, 0, 1]))
    right.apply_translation([0.0, -opening / 2.0, FINGER_JOINT_Z - HAND_DEPTH])
    return trimesh.util.concatenate([palm, left, right])
