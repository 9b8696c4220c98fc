"""Hand collision check on a TSDF: count the hand's collision points in occupied space.

The points are :func:`cpn_data.gripper.collision_points` (the surface of the
hand's union of collision boxes). A point is occupied when it falls in a voxel with
TSDF < 0 (unknown space, -1, included) or lies below the table top; points
outside the grid but above the table count as free (the grid is the
workspace; nothing is known to be there).
"""
from __future__ import annotations

import numpy as np
import torch

from cpn_data.grid import Grid
from cpn_data.gripper import LEFT, MAX_WIDTH, PALM, RIGHT, part_collision_points

# World height of the table top (DESIGN.md section 3); the table continues beyond the grid.
TABLE_Z = 0.0
# Hand points transformed per chunk (bounds the memory of one step to ~100 MB).
_CHUNK_POINTS = 2_000_000


class HandPoints:
    """The hand's collision points, TCP frame, split so that one set serves every opening.

    Built once at the maximum opening; for an opening o the left finger's
    points move by (o - MAX_WIDTH) / 2 along y and the right finger's by the
    opposite, which reproduces ``collision_points(o, spacing)`` (fingers
    translate rigidly). palm: (Pp, 3) (sorted by z, nearest the fingers
    first), left: (Pl, 3), right: (Pr, 3) float32.
    """

    def __init__(self, spacing: float, device="cpu"):
        pts, part = part_collision_points(MAX_WIDTH, spacing)
        as_t = lambda a: torch.as_tensor(a, dtype=torch.float32, device=device)  # noqa: E731
        palm = pts[part == PALM]
        palm = palm[np.argsort(-palm[:, 2], kind="stable")]  # nearest the fingers first
        self.palm, self.left, self.right = as_t(palm), as_t(pts[part == LEFT]), as_t(pts[part == RIGHT])

    def __len__(self) -> int:
        return len(self.palm) + len(self.left) + len(self.right)

    def to(self, device) -> "HandPoints":
        """A copy on ``device``."""
        out = object.__new__(HandPoints)
        out.palm, out.left, out.right = (a.to(device) for a in (self.palm, self.left, self.right))
        return out

    def at_opening(self, opening: float) -> np.ndarray:
        """(P, 3) float32 all points for one opening (m), TCP frame."""
        shift = np.array([0.0, (opening - MAX_WIDTH) / 2.0, 0.0], dtype=np.float32)
        return np.concatenate([self.palm.cpu().numpy(), self.left.cpu().numpy() + shift,
                               self.right.cpu().numpy() - shift])


class OccupancyLookup:
    """Nearest-voxel occupancy of a TSDF: occupied = TSDF < 0, or below the table top.

    The occupancy grid is padded by one voxel on every side; a point outside
    the grid reads the pad voxel it is clamped to, which is occupied exactly
    when its centre lies below the table top. Lookups take points already in
    voxel-cell units, ``(x - origin) / voxel_size``, so a pose transform can
    fold the scaling in (see :func:`count_occupied`).
    """

    def __init__(self, tsdf: torch.Tensor, grid: Grid):
        n = grid.shape
        z = grid.origin[2] + (torch.arange(-1, n[2] + 1, device=tsdf.device) + 0.5) * grid.voxel_size
        occ = (z < TABLE_Z).expand(n[0] + 2, n[1] + 2, n[2] + 2).clone()  # pad: below the table
        occ[1:-1, 1:-1, 1:-1] = tsdf < 0
        self._occ = occ.reshape(-1).to(torch.uint8)
        self._hi = torch.tensor(n, dtype=torch.float32, device=tsdf.device)  # clamp to [-1, n]
        self._strides = torch.tensor([(n[1] + 2) * (n[2] + 2), n[2] + 2, 1], dtype=torch.float32,
                                     device=tsdf.device)  # flat index in float32 is exact below 2^24 voxels
        self.origin = torch.tensor(grid.origin, dtype=torch.float32, device=tsdf.device)
        self.voxel_size = float(grid.voxel_size)

    def cells(self, cell: torch.Tensor) -> torch.Tensor:
        """cell: (..., 3) points in voxel-cell units -> (...) uint8, 1 = occupied."""
        c = torch.floor(cell)
        c = torch.minimum(torch.maximum(c, c.new_tensor(-1.0)), self._hi) + 1.0  # padded index
        flat = torch.matmul(c, self._strides).to(torch.int64)
        return self._occ[flat]

    def __call__(self, points: torch.Tensor) -> torch.Tensor:
        """points: (..., 3) world, metres -> (...) bool occupied."""
        return self.cells((points - self.origin) / self.voxel_size).bool()


def count_occupied(lookup: OccupancyLookup, hand: HandPoints, T_world_tcp: torch.Tensor, opening: torch.Tensor,
                   limit: int | None = None) -> torch.Tensor:
    """Hand points in occupied space for each pose.

    T_world_tcp: (M, 4, 4) float32 TCP poses; opening: (M,) finger openings (m).
    limit: when given, the check goes in stages (fingers, the palm's half
    nearer the fingers, its far half) and each stage only sees the poses with
    at most ``limit`` occupied points so far, so counts above ``limit`` are
    lower bounds.
    Returns (M,) int64.
    """
    vs = lookup.voxel_size
    R = T_world_tcp[:, :3, :3] / vs  # world rotation and voxel scaling in one
    t = (T_world_tcp[:, :3, 3] - lookup.origin) / vs  # TCP in voxel-cell units
    shift = ((opening - MAX_WIDTH) / 2.0)[:, None] * R[:, :, 1]  # (M, 3) finger move along the closing axis

    def count(points, rows, offset):
        out = []
        step = max(1, _CHUNK_POINTS // max(1, len(points)))
        for a in range(0, len(rows), step):
            r = rows[a:a + step]
            cell = torch.baddbmm((t[r] + offset[r])[:, None, :], points.expand(len(r), -1, -1),
                                 R[r].transpose(1, 2))  # (m, P, 3)
            out.append(lookup.cells(cell).sum(dim=1, dtype=torch.int64))
        return torch.cat(out) if out else torch.zeros(0, dtype=torch.int64, device=R.device)

    all_rows = torch.arange(len(R), device=R.device)
    n = count(hand.left, all_rows, shift) + count(hand.right, all_rows, -shift)
    zero = torch.zeros_like(t)
    half = len(hand.palm) // 2
    for part in (hand.palm[:half], hand.palm[half:]):  # the palm's half nearer the fingers first
        rows = all_rows if limit is None else all_rows[n <= limit]
        n[rows] += count(part, rows, zero)
    return n
