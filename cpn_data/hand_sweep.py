"""The Panda hand against points, at every approach angle around a grasp vector at once.

Used for the object labels (:mod:`cpn_data.antipodal`, the object's own
surface) and the scene labels (:mod:`cpn_data.scene_labels`, the other
objects and the tray). Points stand for a surface: :func:`split_points` splits
a mesh until no edge is longer than e, and a hand box inflated by e / sqrt(3)
then catches every face that enters the box (any point of a face lies within
that distance of one of its vertices).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import trimesh

from cpn_data import gripper

RHO_BIN = 0.001  # radial bin of the hand lookup tables (m)
PHI_BINS_PER_ANGLE = 8  # angular bins of the lookup tables per approach-angle step
Y_TOLERANCE = 1e-6  # m; box y ranges grow by this for the float32 rounding of the point coordinates
CHUNK_ELEMENTS = 4_000_000  # (pairs x points) handled at once by HandSweep (memory ~ 40 bytes each)


def split_points(vertices: np.ndarray, faces: np.ndarray, max_edge: float) -> np.ndarray:
    """(N, 3) float64 vertices of the mesh after splitting every edge longer than ``max_edge`` (m)."""
    v, _ = trimesh.remesh.subdivide_to_size(vertices, faces, max_edge=max_edge, max_iter=30)
    return np.asarray(v, dtype=np.float64)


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
    tested exactly: the y ranges of a part's boxes (fingers move with the
    opening) cut the y axis into intervals, each with the table of the boxes
    that cover it, so a point needs one lookup per part.

    num_angles: K; margin: inflation of every box (m) on all sides; depth: the
    hand moved back along the approach by this much (m; TCP frame z - depth),
    the grasp depth of :class:`cpn_data.scene_labels.PullBack`.
    """

    def __init__(self, num_angles: int, margin: float, depth: float = 0.0):
        self.k = int(num_angles)
        self.margin = float(margin)
        self.depth = float(depth)
        self.parts, self.rho_max, self.phi_bins = _sweep_tables(self.k, round(self.margin, 6), round(self.depth, 6))
        self.words = -(-self.k // 64)
        # every point in a box lies in this y band, at any opening
        ends = [(p.edges[0] + min(0.0, p.side * gripper.MAX_WIDTH), p.edges[-1] + max(0.0, p.side * gripper.MAX_WIDTH))
                for p in self.parts]
        self.band = (min(e[0] for e in ends), max(e[1] for e in ends))

    def collisions(self, centres, g, e1, e2, openings, points, pair_owner=None, point_owner=None) -> np.ndarray:
        """(P, K) bool: approach k of pair p puts a point inside an (inflated) hand box.

        centres, g, e1, e2: (P, 3) grasp centres, unit grasp vectors and approach
        basis, world; openings: (P,) hand openings (m), at most MAX_WIDTH;
        points: (N, 3) world. pair_owner (P,), point_owner (N,): ints; a pair
        ignores the points of its own owner (its object, whose collisions its
        labels already hold).
        """
        P = len(centres)
        hit = np.zeros((P, self.words), dtype=np.uint64)
        if P == 0 or len(points) == 0:
            return _unpack(hit, self.k)
        pts = np.asarray(points, dtype=np.float32)
        openings = np.asarray(openings, dtype=np.float64)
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
        out = np.zeros((C, self.words), dtype=np.uint64)
        if len(ci) == 0:
            return out
        flat = ci * N + ni
        rho = np.sqrt(R2.ravel()[flat])
        palm, left, right = self.parts
        rho_bin = np.minimum((rho * f32(1.0 / RHO_BIN)).astype(np.int64), palm.rho_bins - 1)  # rho >= 0: floor
        phi_bin = np.floor(np.arctan2(B.ravel()[flat], A.ravel()[flat]) * f32(self.phi_bins / (2 * np.pi)))
        phi_bin = phi_bin.astype(np.int64)
        phi_bin[phi_bin < 0] += self.phi_bins  # floor, then wrap: just below 0 is the last bin
        cell = rho_bin * self.phi_bins + phi_bin
        y = Y.ravel()[flat]
        words = np.take(palm.tables, palm.rows(y, cell), axis=0)  # the palm reaches every candidate
        near = np.flatnonzero(rho_bin < left.rho_bins)  # within reach of the fingers
        if len(near) < len(ci):
            y, cell = y[near], cell[near]
        opening = openings.astype(f32)[ci[near]]
        for part in (left, right):
            y_part = y - f32(part.side) * opening
            inside = np.flatnonzero((y_part >= part.edges[0]) & (y_part < part.edges[-1]))  # in the finger's y range
            words[near[inside]] |= np.take(part.tables, part.rows(y_part[inside], cell[inside]), axis=0)
        starts = np.flatnonzero(np.r_[True, ci[1:] != ci[:-1]])
        out[ci[starts]] = np.bitwise_or.reduceat(words, starts, axis=0)
        return out


@dataclass(frozen=True)
class _PartTables:
    """Lookup tables of one hand part.

    edges: (I - 1,) y values (m, at zero opening, boxes inflated) that cut the
    y axis into I intervals (np.searchsorted(edges, y, "right") is the
    interval of y); side: y shift per metre of opening; rho_bins: R;
    tables: (I * R * PHI, W) uint64 colliding-angle bits per (interval, rho
    bin, phi bin), the union over the part's boxes that cover the interval.
    """

    edges: np.ndarray
    side: float
    rho_bins: int
    tables: np.ndarray

    def rows(self, y: np.ndarray, cell: np.ndarray) -> np.ndarray:
        """Table rows of points at y (part frame, m) in (rho, phi) cells ``rho_bin * PHI + phi_bin``."""
        stride = len(self.tables) // (len(self.edges) + 1)  # R * PHI rows per interval
        return np.searchsorted(self.edges, y, side="right") * stride + cell


@lru_cache(maxsize=16)
def _sweep_tables(num_angles: int, margin: float, depth: float = 0.0) -> tuple[list[_PartTables], float, int]:
    """Tables of the palm and the fingers moved back by ``depth`` (m), rho_max (m) and the number of phi bins."""
    boxes, parts = gripper.hand_boxes(0.0), gripper.box_parts()
    boxes[:, :, 2] -= depth
    nphi = PHI_BINS_PER_ANGLE * num_angles
    dphi = 2 * np.pi / nphi
    psi = (np.arange(nphi) + 0.5)[:, None] * dphi - 2 * np.pi * np.arange(num_angles)[None, :] / num_angles
    part_rho = [float(np.sqrt((np.abs(boxes[parts == p][:, :, [0, 2]]).max(axis=1) ** 2).sum(axis=1)).max()
                      + margin + 2 * RHO_BIN) for p in (gripper.PALM, gripper.LEFT, gripper.RIGHT)]
    out = []
    for p, rho_max in zip((gripper.PALM, gripper.LEFT, gripper.RIGHT), part_rho):
        nr = int(np.ceil(rho_max / RHO_BIN))
        rho = (np.arange(nr) + 0.5) * RHO_BIN  # (R,) bin centres
        x = rho[:, None, None] * np.sin(psi)[None]  # (R, PHI, K)
        z = rho[:, None, None] * np.cos(psi)[None]
        cell = np.sqrt((0.5 * RHO_BIN) ** 2 + ((rho + 0.5 * RHO_BIN) * 0.5 * dphi) ** 2)  # half-diagonal of a bin
        grow = (margin + cell)[:, None, None]
        own = boxes[parts == p]
        y_lo, y_hi = own[:, 0, 1] - margin - Y_TOLERANCE, own[:, 1, 1] + margin + Y_TOLERANCE
        edges = np.unique(np.concatenate([y_lo, y_hi]))
        per_box = [_pack((x >= lo[0] - grow) & (x <= hi[0] + grow) & (z >= lo[2] - grow) & (z <= hi[2] + grow))
                   for lo, hi in own]  # (R, PHI, W) each
        tables = np.zeros((len(edges) + 1, nr, nphi, per_box[0].shape[-1]), dtype=np.uint64)
        for i in range(1, len(edges)):  # interval i is [edges[i-1], edges[i])
            for b in np.flatnonzero((y_lo <= edges[i - 1]) & (y_hi >= edges[i])):
                tables[i] |= per_box[b]
        out.append(_PartTables(edges.astype(np.float32), float(gripper.PART_SIDE[p]), nr,
                               tables.reshape(-1, tables.shape[-1])))
    if part_rho[0] < max(part_rho) or part_rho[1] != part_rho[2]:
        raise ValueError("HandSweep: expects the palm to reach farthest and the fingers alike")
    return out, max(part_rho), nphi
