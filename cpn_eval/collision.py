"""Hand collision check on a TSDF: count the hand's collision points in blocked and doubtful space.

The points are :func:`cpn_data.gripper.collision_points` (the surface of the
hand's union of collision boxes). A point is **blocked** when it falls in a voxel with
TSDF < 0 (observed inside, or never observed and occluded: see
:mod:`cpn_eval.unknown`), lies below the table top, or belongs to a hand part
(palm, finger) whose box overlaps a known static obstacle (oriented boxes, such
as the tray's walls, given with the volume, inside the grid or not; a
separating-axis test). A point in a never-observed voxel that
:mod:`cpn_eval.unknown` calls speckle is free; one in a doubtful voxel is
counted apart (**doubtful**). With a ``clearance`` (``detect.clearance``) a
free or doubtful point within that distance of a blocked voxel is counted
apart too (**near**): a fused surface lies a voxel or so inside the true one,
and the hand's points are 5 mm apart, so a finger that passes a few
millimetres from a blocked voxel may touch the real surface. The detector
ranks poses by these points; it does not drop them. Other points outside
the grid but above the table count as free (the grid is the workspace;
nothing is known there).
"""
from __future__ import annotations

import copy
from typing import NamedTuple

import numpy as np
import torch

from cpn_data.grid import Grid
from cpn_data.gripper import LEFT, MAX_WIDTH, PALM, RIGHT, part_collision_points
from cpn_eval.hand_kernel import MASK, SHIFT, FlatStages, count_codes

# World height of the table top (DESIGN.md section 3); the table continues beyond the grid.
TABLE_Z = 0.0
# Hand points transformed per chunk (bounds the memory of one step to ~100 MB).
_CHUNK_POINTS = 2_000_000
# Occupancy codes (int32) summed over a stage's points: blocked points count in the high bits, near ones in the
# middle bits, doubtful ones in the low bits. A stage has at most _MASK points, so no field carries into the next.
_SHIFT, _MASK = SHIFT, MASK
BLOCKED, NEAR, DOUBTFUL = 1 << (2 * _SHIFT), 1 << _SHIFT, 1
# The CPU counts go through the fused kernel of cpn_eval.hand_kernel (False: the torch stages, the reference).
_FUSED = True
# Points per stage of a staged count (count_hand_points with a limit), then _MASK a stage: a pose over the limit
# is dropped after the first stage that finds it so, and most blocked poses are found within a few dozen points.
_STAGES = (8, 8, 16, 32, 64, 128, 256, 512)
# The spread-out order of the stages is built over at most this many points (the rest keep their order).
_SPREAD_POINTS = 1024


class HandPoints:
    """The hand's collision points, TCP frame, split so that one set serves every opening.

    Built once at the maximum opening; for an opening o the left finger's
    points move by (o - MAX_WIDTH) / 2 along y and the right finger's by the
    opposite, which reproduces ``collision_points(o, spacing)`` (fingers
    translate rigidly). palm: (Pp, 3) (sorted by z, nearest the fingers
    first), left: (Pl, 3), right: (Pr, 3) float32. stages: the same points
    split into the stages of a staged count (:func:`count_hand_points`), a
    list of (palm, left, right) (n, 3) float32 subsets, in a spread-out order
    (:func:`_spread_order`, farthest-point over the first _SPREAD_POINTS) so
    that the first few points already cover the whole hand.
    """

    def __init__(self, spacing: float, device="cpu"):
        pts, part = part_collision_points(MAX_WIDTH, spacing)
        as_t = lambda a: torch.as_tensor(a, dtype=torch.float32, device=device)  # noqa: E731
        palm = pts[part == PALM]
        palm = palm[np.argsort(-palm[:, 2], kind="stable")]  # nearest the fingers first
        self.palm, self.left, self.right = as_t(palm), as_t(pts[part == LEFT]), as_t(pts[part == RIGHT])
        self.stages = _stages(self.palm, self.left, self.right)

    def __len__(self) -> int:
        return len(self.palm) + len(self.left) + len(self.right)

    def flat_stages(self) -> FlatStages:
        """The stages as the fused CPU kernel reads them (:class:`cpn_eval.hand_kernel.FlatStages`), built once."""
        if getattr(self, "_flat", None) is None:
            self._flat = FlatStages(self.stages)
        return self._flat

    def to(self, device) -> "HandPoints":
        """A copy on ``device``."""
        out = object.__new__(HandPoints)
        out.palm, out.left, out.right = (a.to(device) for a in (self.palm, self.left, self.right))
        out.stages = [tuple(a.to(device) for a in stage) for stage in self.stages]
        return out

    def at_opening(self, opening: float) -> np.ndarray:
        """(P, 3) float32 all points for one opening (m), TCP frame."""
        shift = np.array([0.0, (opening - MAX_WIDTH) / 2.0, 0.0], dtype=np.float32)
        return np.concatenate([self.palm.cpu().numpy(), self.left.cpu().numpy() + shift,
                               self.right.cpu().numpy() - shift])


def _spread_order(points: np.ndarray, count: int) -> np.ndarray:
    """(N,) a permutation of N points whose first ``count`` are in farthest-point order, starting from the point
    of greatest z (a fingertip: the part that goes deepest); the rest keep their order."""
    n = len(points)
    first = np.zeros(min(n, count), dtype=np.int64)
    if n == 0:
        return first
    first[0] = int(np.argmax(points[:, 2]))
    dist = np.linalg.norm(points - points[first[0]], axis=1)
    for k in range(1, len(first)):
        first[k] = int(np.argmax(dist))
        if dist[first[k]] == 0:  # only repeats of points taken are left
            first = first[:k]
            break
        dist = np.minimum(dist, np.linalg.norm(points - points[first[k]], axis=1))
    rest = np.setdiff1d(np.arange(n), first, assume_unique=True)
    return np.concatenate([first, rest])


def _stages(palm: torch.Tensor, left: torch.Tensor, right: torch.Tensor) -> list:
    """The hand's points in stages: sizes _STAGES, then _MASK each, in :func:`_spread_order` over all parts (at the
    maximum opening). Returns a list of (palm, left, right) subsets, each (n, 3) float32, n possibly 0."""
    parts = (palm, left, right)
    every = torch.cat([p.cpu() for p in parts]).double().numpy()
    part = np.repeat(np.arange(3), [len(p) for p in parts])
    index = np.concatenate([np.arange(len(p)) for p in parts])
    order = _spread_order(every, _SPREAD_POINTS)
    sizes, done = [], 0
    for size in _STAGES + (_MASK,) * (len(order) // _MASK + 1):
        if done >= len(order):
            break
        sizes.append(min(size, len(order) - done))
        done += sizes[-1]
    out, start = [], 0
    for size in sizes:
        chunk = order[start:start + size]
        start += size
        out.append(tuple(p[torch.as_tensor(np.sort(index[chunk[part[chunk] == k]]), device=p.device)]
                         for k, p in enumerate(parts)))
    return out


class CodeTable(NamedTuple):
    """What :meth:`OccupancyLookup.cells` reads: a point in voxel-cell units is floored, clamped to
    [lo, hi] per axis, and its code is ``codes[c @ strides + strides.sum()]`` (the pad adds 1 on each axis).

    codes: (K,) int32 flat padded table, z fastest (strides[2] == 1); lo, hi: (3,) float32 whole voxels;
    strides: (3,) int64.
    """
    codes: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    strides: np.ndarray


class OccupancyLookup:
    """Nearest-voxel occupancy of a TSDF: blocked = TSDF < 0 (less speckle), or below the table top.

    tsdf: (nx, ny, nz) float32; grid: its grid. speckle, doubtful: optional
    (nx, ny, nz) bool masks of never-observed voxels (:mod:`cpn_eval.unknown`)
    that are free and doubtful instead of blocked. obstacles: optional
    :class:`Obstacles` (checked by :func:`count_hand_points`). clearance:
    metres; a free or doubtful voxel whose centre lies within it of a blocked
    voxel's centre is **near** instead (:func:`grow_blocked`), except that
    blocked voxels less than a voxel above the table top count for nothing
    here: the table is exact (the rule below it), and so are the obstacles.

    The occupancy grid is padded by one voxel on every side; a point outside
    the grid reads the pad voxel it is clamped to, which is blocked exactly
    when its centre lies below the table top (the pad of a shorter axis may be
    repeated outward, to the same effect; see the constructor). Lookups take points already in
    voxel-cell units, ``(x - origin) / voxel_size``, so a pose transform can
    fold the scaling in (see :func:`count_occupied`). ``near_source``: the
    (nx, ny, nz) bool blocked voxels that the clearance is kept from (those a
    voxel or more above the table top), for :func:`count_near_levels`.
    """

    def __init__(self, tsdf: torch.Tensor, grid: Grid, speckle: torch.Tensor | None = None,
                 doubtful: torch.Tensor | None = None, obstacles: "Obstacles | None" = None,
                 clearance: float = 0.0):
        n = grid.shape
        z = grid.origin[2] + (torch.arange(-1, n[2] + 1, device=tsdf.device) + 0.5) * grid.voxel_size
        occ = (z < TABLE_Z).expand(n[0] + 2, n[1] + 2, n[2] + 2).to(torch.int32) * BLOCKED  # pad: below the table
        blocked = tsdf < 0
        if speckle is not None:
            blocked = blocked & ~speckle
        if doubtful is not None:
            blocked = blocked & ~doubtful
        inner = blocked.to(torch.int32) * BLOCKED
        if doubtful is not None:
            inner = torch.where(doubtful, DOUBTFUL, inner)
        # the blocked voxels a hand keeps its clearance from: those a voxel or more above the table top
        self.near_source = blocked & (z[1:-1] > TABLE_Z + grid.voxel_size)[None, None, :]
        if clearance > 0:  # near: within the clearance of a blocked voxel above the table
            near = grow_blocked(self.near_source, clearance / grid.voxel_size) & ~blocked
            inner = torch.where(near, NEAR, inner)
        occ[1:-1, 1:-1, 1:-1] = inner
        self.obstacles = obstacles
        self.origin = torch.tensor(grid.origin, dtype=torch.float32, device=tsdf.device)
        self.voxel_size = float(grid.voxel_size)
        self._set_table(occ)

    def recoded(self, inner: torch.Tensor) -> "OccupancyLookup":
        """A lookup of the same grid whose voxels hold the int32 codes ``inner`` (nx, ny, nz) instead, 0 outside
        the grid, and no obstacles (:func:`count_near_levels` counts in its fields)."""
        out = copy.copy(self)
        out.obstacles = None
        occ = inner.new_zeros([k + 2 for k in inner.shape])
        occ[1:-1, 1:-1, 1:-1] = inner
        out._set_table(occ)
        return out

    def _set_table(self, occ: torch.Tensor) -> None:
        """Take the padded (nx + 2, ny + 2, nz + 2) int32 codes ``occ`` as the table that :meth:`cells` reads."""
        n = tuple(k - 2 for k in occ.shape)
        # A point is clamped to [-1, n] on each axis. With one range for all axes, [-1, N] for the longest side
        # N, the clamp takes scalar bounds (several times faster than per-axis ones); the shorter axes' last
        # pad layer is then repeated out to N, which reads as the clamp to their own side did. Where that
        # would more than double the table (or pass 2^24 voxels), the per-axis clamp stays.
        top = max(n)
        if (top + 2) ** 3 <= min(2 * occ.numel(), 2 ** 24):
            for axis, k in enumerate(n):
                if k < top:  # repeat the last pad layer out to the longest side
                    last = occ.narrow(axis, k + 1, 1)
                    occ = torch.cat([occ, last.expand(*[top - k if i == axis else m
                                                        for i, m in enumerate(occ.shape)])], dim=axis)
            self._lo, self._hi = -1.0, float(top)
        else:
            self._lo = torch.full((3,), -1.0, device=occ.device)
            self._hi = torch.tensor(n, dtype=torch.float32, device=occ.device)
        self._occ = occ.reshape(-1)
        size = occ.shape
        self._strides = torch.tensor([size[1] * size[2], size[2], 1], dtype=torch.float32,
                                     device=occ.device)  # flat index in float32 is exact below 2^24 voxels
        self._offset = float(self._strides.sum())  # + 1 on each axis: the pad

    def cells(self, cell: torch.Tensor) -> torch.Tensor:
        """cell: (..., 3) points in voxel-cell units -> (...) int32 codes (BLOCKED, NEAR, DOUBTFUL or 0 free)."""
        c = torch.floor(cell).clamp_(min=self._lo, max=self._hi)
        flat = torch.matmul(c, self._strides).add_(self._offset).to(torch.int64)  # padded flat index
        return self._occ.index_select(0, flat.reshape(-1)).view(flat.shape)

    def table(self) -> "CodeTable":
        """The padded code table and its clamp as numpy arrays, for loops that read it without torch."""
        lo, hi = (np.broadcast_to(np.asarray(b.cpu() if torch.is_tensor(b) else b, dtype=np.float32), (3,)).copy()
                  for b in (self._lo, self._hi))
        return CodeTable(self._occ.cpu().numpy(), lo, hi, self._strides.cpu().numpy().astype(np.int64))

    def __call__(self, points: torch.Tensor) -> torch.Tensor:
        """points: (..., 3) world, metres -> (...) bool blocked (obstacles not included)."""
        return self.cells((points - self.origin) / self.voxel_size) >= BLOCKED


def grow_blocked(blocked: torch.Tensor, radius: float) -> torch.Tensor:
    """(nx, ny, nz) bool ``blocked`` grown by ``radius`` voxels: a voxel is blocked when a blocked voxel's
    centre lies within ``radius`` voxel lengths of its own (a ball of whole-voxel offsets; 1.5 takes the 6
    face and 12 edge neighbours). Below 1 it is returned as it is."""
    r = int(np.floor(radius + 1e-9))
    if r < 1:
        return blocked
    n = blocked.shape
    padded = torch.nn.functional.pad(blocked[None, None].to(torch.uint8), (r,) * 6)[0, 0].bool()
    out = blocked.clone()
    for i in range(-r, r + 1):
        for j in range(-r, r + 1):
            for k in range(-r, r + 1):
                if 0 < i * i + j * j + k * k <= radius * radius + 1e-6:
                    out |= padded[r + i:r + i + n[0], r + j:r + j + n[1], r + k:r + k + n[2]]
    return out


class Obstacles:
    """Known static obstacles as oriented boxes, world frame.

    boxes: sequence of (T_world_box (4, 4), half_extents (3,)) in metres, the
    form :meth:`cpn_data.simulation.Tray.walls` returns.
    """

    def __init__(self, boxes, device="cpu"):
        T = np.asarray([b[0] for b in boxes], dtype=np.float32).reshape(-1, 4, 4)
        half = np.asarray([b[1] for b in boxes], dtype=np.float32).reshape(-1, 3)
        if len(T) != len(half) or np.any(half <= 0):
            raise ValueError("obstacles: each box needs a 4x4 pose and three positive half extents")
        self.R = torch.as_tensor(T[:, :3, :3], device=device)  # (B, 3, 3) R_world_box
        self.t = torch.as_tensor(T[:, :3, 3], device=device)  # (B, 3)
        self.half = torch.as_tensor(half, device=device)  # (B, 3)

    def __len__(self) -> int:
        return len(self.half)

    def overlap(self, R_world_part: torch.Tensor, centre: torch.Tensor, half: torch.Tensor) -> torch.Tensor:
        """Which oriented boxes (a hand part) overlap any obstacle (separating-axis test).

        R_world_part: (M, 3, 3); centre: (M, 3) world; half: (3,) half extents. Returns (M,) bool.
        """
        hit = torch.zeros(len(centre), dtype=torch.bool, device=centre.device)
        for Rb, tb, hb in zip(self.R, self.t, self.half):
            R = R_world_part.transpose(1, 2) @ Rb  # (M, 3, 3) box axes in the part frame
            t = (R_world_part.transpose(1, 2) @ (tb - centre)[:, :, None])[:, :, 0]  # (M, 3)
            A = R.abs() + 1e-6
            sep = (t.abs() > half + (A * hb).sum(-1)).any(-1)  # the part's axes
            tb_frame = (R.transpose(1, 2) @ t[:, :, None])[:, :, 0]
            sep |= (tb_frame.abs() > (A.transpose(1, 2) * half).sum(-1) + hb).any(-1)  # the obstacle's axes
            for i in range(3):  # cross products of axis i of the part with axis j of the obstacle
                i1, i2 = (i + 1) % 3, (i + 2) % 3
                for j in range(3):
                    j1, j2 = (j + 1) % 3, (j + 2) % 3
                    ra = half[i1] * A[:, i2, j] + half[i2] * A[:, i1, j]
                    rb = hb[j1] * A[:, i, j2] + hb[j2] * A[:, i, j1]
                    sep |= (t[:, i2] * R[:, i1, j] - t[:, i1] * R[:, i2, j]).abs() > ra + rb
            hit |= ~sep
        return hit

    def count(self, points: torch.Tensor) -> torch.Tensor:
        """points: (m, P, 3) world -> (m,) int64 points inside any obstacle."""
        inside = torch.zeros(points.shape[:2], dtype=torch.bool, device=points.device)
        for Rb, tb, hb in zip(self.R, self.t, self.half):
            local = (points - tb) @ Rb  # (m, P, 3) box frame
            inside |= (local.abs() <= hb).all(-1)
        return inside.sum(dim=1)


def _part_box(points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(centre (3,), half extents (3,)) of the axis-aligned box of (P, 3) points."""
    lo, hi = points.min(dim=0).values, points.max(dim=0).values
    return 0.5 * (lo + hi), 0.5 * (hi - lo) + 1e-4


class HandCounts(NamedTuple):
    """(M,) int64 hand points per pose: blocked, doubtful, and near (within the lookup's clearance of a blocked
    voxel, 0 without one)."""

    blocked: torch.Tensor
    doubtful: torch.Tensor
    near: torch.Tensor


def count_hand_points(lookup: OccupancyLookup, hand: HandPoints, T_world_tcp: torch.Tensor, opening: torch.Tensor,
                      limit: int | None = None) -> HandCounts:
    """Hand points in blocked, doubtful and near space for each pose.

    T_world_tcp: (M, 4, 4) float32 TCP poses; opening: (M,) finger openings (m).
    limit: when given, the check goes in the stages of ``hand.stages`` (8
    points, 8 more, 16, ... spread over the whole hand), then the obstacles,
    and each stage only sees the poses with at most ``limit`` blocked points
    so far, so counts above ``limit`` are lower bounds (and so are those
    poses' other counts); the counts of every pose within the limit are
    exact. Returns :class:`HandCounts`.
    """
    vs = lookup.voxel_size
    # world rotation and voxel scaling in one; a fresh contiguous tensor, as baddbmm's last bit can depend on
    # its operands' layout
    R = (T_world_tcp[:, :3, :3] / vs).contiguous()
    t = (T_world_tcp[:, :3, 3] - lookup.origin) / vs  # TCP in voxel-cell units
    shift = ((opening - MAX_WIDTH) / 2.0)[:, None] * R[:, :, 1]  # (M, 3) finger move along the closing axis
    bases = (t, t + shift, t - shift)  # palm, left finger, right finger: where each part's frame sits
    if R.device.type == "cpu" and _FUSED:  # the same counts, in one fused pass (cpn_eval.hand_kernel)
        blocked, near, doubtful = count_codes(hand.flat_stages(), R, bases, lookup, limit).unbind(1)
    else:
        blocked, near, doubtful = _staged_counts(lookup, hand, R, bases, limit)
    if lookup.obstacles is not None and len(lookup.obstacles) and len(R):
        rows = torch.arange(len(R), device=R.device)
        blocked = blocked + _obstacle_points(lookup.obstacles, hand, T_world_tcp, opening,
                                             rows if limit is None else rows[blocked <= limit])
    return HandCounts(blocked, doubtful, near)


def _staged_counts(lookup: OccupancyLookup, hand: HandPoints, R: torch.Tensor, bases: tuple,
                   limit: int | None) -> tuple:
    """(blocked, near, doubtful) (M,) int64 of :func:`count_hand_points` in torch, stage by stage, each stage
    over the poses still within the limit (any device). R: (M, 3, 3) rotation over voxel size; bases: the palm,
    left and right finger frames' origins, (M, 3) each in voxel-cell units."""
    blocked, near, doubtful = (torch.zeros(len(R), dtype=torch.int64, device=R.device) for _ in range(3))
    rows = torch.arange(len(R), device=R.device)
    for stage in hand.stages:
        if limit is not None:
            rows = rows[blocked[rows] <= limit]
        if len(rows) == 0:
            break
        codes = torch.zeros(len(rows), dtype=torch.int32, device=R.device)
        every = len(rows) == len(R)  # no pose dropped yet: no need to gather
        R_rows = R if every else R[rows]
        for points, base in zip(stage, bases):
            if len(points):
                codes += _code_sums(lookup, points, base if every else base[rows], R_rows)
        blocked[rows] += codes >> (2 * _SHIFT)
        near[rows] += (codes >> _SHIFT) & _MASK
        doubtful[rows] += codes & _MASK
    return blocked, near, doubtful


def count_near_levels(lookup: OccupancyLookup, hand: HandPoints, T_world_tcp: torch.Tensor, opening: torch.Tensor,
                      clearances) -> torch.Tensor:
    """(M, C) int64 hand points of each pose within each of C clearances (m) of a blocked voxel at least a voxel
    above the table top (the lookup's near rule at that clearance, blocked voxels themselves included); points
    outside the grid count for none. For a pose with no blocked point these are its near counts under
    ``OccupancyLookup(..., clearance=c)``, read for up to three clearances in one pass (one code field each)."""
    counts = []
    for start in range(0, len(clearances), 3):
        group = clearances[start:start + 3]
        codes = torch.zeros(lookup.near_source.shape, dtype=torch.int32, device=lookup.near_source.device)
        for c, field in zip(group, (DOUBTFUL, NEAR, BLOCKED)):
            codes += grow_blocked(lookup.near_source, c / lookup.voxel_size).to(torch.int32) * field
        fields = count_hand_points(lookup.recoded(codes), hand, T_world_tcp, opening)
        counts += [fields.doubtful, fields.near, fields.blocked][:len(group)]
    if not counts:
        return torch.zeros((len(T_world_tcp), 0), dtype=torch.int64, device=T_world_tcp.device)
    return torch.stack(counts, dim=1)


def _code_sums(lookup: OccupancyLookup, points: torch.Tensor, base: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """(m,) int32 sums of the occupancy codes of ``points`` (P, 3), TCP frame, P <= _MASK, at m poses: R (m, 3, 3)
    rotation over voxel size, base (m, 3) the part's frame in voxel-cell units."""
    if len(points) > _MASK:
        raise ValueError(f"at most {_MASK} points a stage, got {len(points)}")
    out = []
    step = max(1, _CHUNK_POINTS // len(points))
    for a in range(0, len(R), step):
        cell = torch.baddbmm(base[a:a + step, None, :], points.expand(len(R[a:a + step]), -1, -1),
                             R[a:a + step].transpose(1, 2))  # (m, P, 3)
        out.append(lookup.cells(cell).sum(dim=1, dtype=torch.int32))
    return torch.cat(out)


def _obstacle_points(obstacles: Obstacles, hand: HandPoints, T: torch.Tensor, opening: torch.Tensor,
                     rows: torch.Tensor) -> torch.Tensor:
    """(M,) hand points blocked by obstacles: every point of a hand part whose box overlaps one (only the poses
    in ``rows`` are tested). Exact for the box hand model; a known obstacle is no noise to tolerate."""
    out = torch.zeros(len(T), dtype=torch.int64, device=T.device)
    Rw, tw = T[rows, :3, :3], T[rows, :3, 3]
    shift = ((opening[rows] - MAX_WIDTH) / 2.0)[:, None] * Rw[:, :, 1]
    for points, offset in ((hand.palm, torch.zeros_like(shift)), (hand.left, shift), (hand.right, -shift)):
        centre, half = _part_box(points)
        out[rows] += obstacles.overlap(Rw, tw + offset + (Rw @ centre), half).to(torch.int64) * len(points)
    return out


def count_occupied(lookup: OccupancyLookup, hand: HandPoints, T_world_tcp: torch.Tensor, opening: torch.Tensor,
                   limit: int | None = None) -> torch.Tensor:
    """(M,) int64 hand points in blocked space for each pose (:func:`count_hand_points` without the doubtful)."""
    return count_hand_points(lookup, hand, T_world_tcp, opening, limit).blocked
