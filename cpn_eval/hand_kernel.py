"""The hand check's inner loop on the CPU, fused: transform, voxel lookup and code sums in one pass per pose.

:func:`cpn_eval.collision.count_hand_points` counts, for M poses, the hand's
points (about 3600 at the detector's spacing, 614 in the hand fit) that fall
in blocked, near and doubtful voxels. In torch every step of that is a pass
over an (M, P, 3) array in memory: the transform, the floor, the clamp, the
flat index, the gather and the sum. This kernel (compiled by numba on first
use and cached beside this file) does them point by point in registers, and
leaves a pose as soon as a stage finds it over the limit. It runs on one
thread: split over two, it came out no faster inside a detection on 2 cores,
where torch's own threads want them, and a threaded numba needs a threading
layer that survives the forks of training's data loaders.

The arithmetic is the torch path's, operation for operation, in float32: a
point's voxel-cell coordinate on axis j is ``base[j] + ((p[0] * R[j, 0] +
p[1] * R[j, 1]) + p[2] * R[j, 2])`` (the order in which torch's batched
product adds, with no fused multiply-add), floored, clamped to the lookup's
range and turned into the padded table's flat index. So both paths give the
same counts; ``tests/eval/test_collision.py`` checks them against each other
and against a float64 reference away from voxel faces.
"""
from __future__ import annotations

import numba
import numpy as np
import torch

# Field layout of the occupancy codes (cpn_eval.collision): blocked << 2 * SHIFT | near << SHIFT | doubtful.
SHIFT = 10
MASK = (1 << SHIFT) - 1


@numba.njit(cache=True, error_model="numpy")
def _count(points, seg_part, seg_end, stage_last, R, bases, occ, lo, hi, strides, limit, out):  # pragma: no cover
    """points: (N, 3) float32 hand points in stage order, each stage's palm, left and right finger points one
    segment each; seg_part: (G,) int64 the part of each segment (0 palm, 1 left, 2 right); seg_end: (G,) int64
    cumulative segment ends; stage_last: (G,) bool whether a segment ends its stage; R: (M, 3, 3) float32
    rotation over voxel size; bases: (M, 3, 3) float32 the three parts' frame origins (part, xyz) in voxel-cell
    units; occ: flat int32 code table padded by one voxel; lo, hi: (3,) float32 clamp bounds (whole voxels, -1
    the pad); strides: (3,) int64 of the padded table (z fastest); limit: int64 (< 0: no limit); out: (M, 3)
    int64 blocked, near, doubtful, filled here."""
    lx, ly, lz = np.float32(lo[0]), np.float32(lo[1]), np.float32(lo[2])
    hx, hy, hz = np.float32(hi[0]), np.float32(hi[1]), np.float32(hi[2])
    sx, sy = np.int32(strides[0]), np.int32(strides[1])
    pad = sx + sy + np.int32(1)  # the voxel (0, 0, 0) of the grid in the padded table
    for m in range(R.shape[0]):
        r00, r01, r02 = R[m, 0, 0], R[m, 0, 1], R[m, 0, 2]
        r10, r11, r12 = R[m, 1, 0], R[m, 1, 1], R[m, 1, 2]
        r20, r21, r22 = R[m, 2, 0], R[m, 2, 1], R[m, 2, 2]
        blocked = 0
        near = 0
        doubtful = 0
        codes = np.int32(0)
        start = 0
        for g in range(seg_end.shape[0]):
            b = seg_part[g]
            bx, by, bz = bases[m, b, 0], bases[m, b, 1], bases[m, b, 2]
            for i in range(start, seg_end[g]):
                px, py, pz = points[i, 0], points[i, 1], points[i, 2]
                cx = min(max(np.floor(bx + ((px * r00 + py * r01) + pz * r02)), lx), hx)  # float32 throughout
                cy = min(max(np.floor(by + ((px * r10 + py * r11) + pz * r12)), ly), hy)
                cz = min(max(np.floor(bz + ((px * r20 + py * r21) + pz * r22)), lz), hz)
                codes += occ[np.int32(cx) * sx + np.int32(cy) * sy + np.int32(cz) + pad]
            start = seg_end[g]
            if stage_last[g]:
                blocked += codes >> (2 * SHIFT)
                near += (codes >> SHIFT) & MASK
                doubtful += codes & MASK
                codes = np.int32(0)
                if limit >= 0 and blocked > limit:
                    break
        out[m, 0] = blocked
        out[m, 1] = near
        out[m, 2] = doubtful


class FlatStages:
    """A :class:`cpn_eval.collision.HandPoints`' stages as the kernel reads them: points (N, 3) float32 in stage
    order, each stage's palm, left and right finger points one segment each (empty ones left out); seg_part
    (G,) int64 the part of each segment (0 palm, 1 left finger, 2 right finger), seg_end (G,) int64 cumulative
    segment ends, stage_last (G,) bool where a stage ends."""

    def __init__(self, stages):
        pts, part, ends, last = [], [], [], []
        for stage in stages:
            segments = [(k, p) for k, p in enumerate(stage) if len(p)]
            for n, (k, p) in enumerate(segments):
                pts.append(p.cpu().numpy().reshape(-1, 3))
                part.append(k)
                ends.append((ends[-1] if ends else 0) + len(p))
                last.append(n == len(segments) - 1)
        self.points = np.ascontiguousarray(np.concatenate(pts), dtype=np.float32)
        self.seg_part = np.asarray(part, dtype=np.int64)
        self.seg_end = np.asarray(ends, dtype=np.int64)
        self.stage_last = np.asarray(last, dtype=np.bool_)


def count_codes(flat: FlatStages, R: torch.Tensor, bases: tuple, lookup, limit: int | None) -> torch.Tensor:
    """(M, 3) int64 blocked, near and doubtful points of M poses (CPU tensors).

    R: (M, 3, 3) float32 world rotation over voxel size; bases: the (M, 3) float32 origins of the palm, left
    and right finger frames in voxel-cell units; lookup: :class:`cpn_eval.collision.OccupancyLookup`; limit:
    as :func:`cpn_eval.collision.count_hand_points` (None: every stage for every pose).
    """
    M = len(R)
    out = np.zeros((M, 3), dtype=np.int64)
    if M == 0:
        return torch.from_numpy(out)
    table = lookup.table()
    if table.strides[2] != 1:
        raise ValueError("the kernel reads a table with z fastest")
    _count(flat.points, flat.seg_part, flat.seg_end, flat.stage_last,
           np.ascontiguousarray(R.numpy(), dtype=np.float32),
           np.ascontiguousarray(torch.stack(bases, dim=1).numpy(), dtype=np.float32), table.codes,
           table.lo, table.hi, table.strides, -1 if limit is None else int(limit), out)
    return torch.from_numpy(out)
