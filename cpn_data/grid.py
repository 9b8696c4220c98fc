"""The voxel grid shared by the TSDF, the labels in a scene and the network.

Voxel (i, j, k) has its centre at ``origin + (ijk + 0.5) * voxel_size``; a
continuous voxel coordinate is ``u = (x - origin) / voxel_size - 0.5``, so
integer u is a voxel centre.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Grid:
    """origin: (3,) world position (m) of the grid's min corner; shape (nx, ny, nz); voxel_size (m)."""

    origin: tuple[float, float, float]
    shape: tuple[int, int, int]
    voxel_size: float

    @classmethod
    def from_config(cls, tsdf_cfg) -> "Grid":
        return cls(tuple(float(v) for v in tsdf_cfg.origin), tuple(int(n) for n in tsdf_cfg.shape),
                   float(tsdf_cfg.voxel_size))

    def world_to_voxel(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) world points (m) -> continuous voxel coordinates."""
        return (np.asarray(points) - np.asarray(self.origin)) / self.voxel_size - 0.5

    def voxel_to_world(self, u: np.ndarray) -> np.ndarray:
        """(..., 3) continuous voxel coordinates -> world points (m)."""
        return np.asarray(self.origin) + (np.asarray(u) + 0.5) * self.voxel_size

    def centres(self) -> np.ndarray:
        """(nx, ny, nz, 3) world coordinates of all voxel centres."""
        idx = np.stack(np.meshgrid(*[np.arange(n) for n in self.shape], indexing="ij"), axis=-1)
        return self.voxel_to_world(idx.astype(np.float64))

    def contains(self, u: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """(...) bool: continuous voxel coordinates u lie within the grid (centres span [0, n - 1])."""
        n = np.asarray(self.shape)
        return np.all((u >= -margin) & (u <= n - 1 + margin), axis=-1)


def trilinear(volume: np.ndarray, u: np.ndarray, fill: float = -1.0) -> np.ndarray:
    """Sample a (nx, ny, nz) volume at (N, 3) continuous voxel coordinates.

    Values at integer u are the voxel values exactly; outside the grid the
    result is ``fill`` (unknown = occupied for a TSDF). Returns (N,) float32.
    """
    volume = np.asarray(volume, dtype=np.float32)
    u = np.asarray(u, dtype=np.float64).reshape(-1, 3)
    n = np.asarray(volume.shape)
    inside = np.all((u >= 0) & (u <= n - 1), axis=-1)
    uc = np.clip(u, 0, n - 1)
    i0 = np.minimum(np.floor(uc).astype(np.int64), n - 2).clip(0)
    f = uc - i0
    out = np.zeros(len(u), dtype=np.float64)
    for dx in (0, 1):
        wx = f[:, 0] if dx else 1 - f[:, 0]
        for dy in (0, 1):
            wy = f[:, 1] if dy else 1 - f[:, 1]
            for dz in (0, 1):
                wz = f[:, 2] if dz else 1 - f[:, 2]
                ix = np.minimum(i0[:, 0] + dx, n[0] - 1)
                iy = np.minimum(i0[:, 1] + dy, n[1] - 1)
                iz = np.minimum(i0[:, 2] + dz, n[2] - 1)
                out += wx * wy * wz * volume[ix, iy, iz]
    out[~inside] = fill
    return out.astype(np.float32)
