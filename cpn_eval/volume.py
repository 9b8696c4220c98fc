"""The detector's input: a TSDF array and its grid, plus a trilinear sampler.

A :class:`Volume` is everything :class:`cpn_eval.detector.GraspDetector`
needs and nothing of the simulator, so any program that fuses depth images
(a ROS node, :class:`cpn_data.tsdf.TSDFVolume`, a scene file) can build one.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from cpn_data.errors import InputError
from cpn_data.grid import Grid

# Value of unobserved space and of everything outside the grid (DESIGN.md section 3).
UNKNOWN = -1.0


@dataclass(frozen=True)
class Volume:
    """A TSDF on a grid.

    tsdf: (nx, ny, nz) float numpy array or torch tensor (any device): signed
    distance / truncation clipped to [-1, 1], positive in observed free space,
    -1 where never observed. grid: its :class:`cpn_data.grid.Grid` (origin of
    the min corner in the world frame, metres; shape == tsdf.shape; voxel size
    in metres). truncation: metres. weights: optional (nx, ny, nz) fusion
    weights (0 = never observed); without them the detector takes TSDF = -1
    as never observed.
    """

    tsdf: object
    grid: Grid
    truncation: float
    weights: object = None

    def __post_init__(self):
        shape = tuple(self.tsdf.shape)
        if len(shape) != 3:
            raise InputError(f"TSDF volume must be (nx, ny, nz), got shape {shape}")
        if shape != tuple(self.grid.shape):
            raise InputError(f"TSDF volume shape {shape} does not match its grid {tuple(self.grid.shape)}")
        if self.weights is not None and tuple(self.weights.shape) != shape:
            raise InputError(f"TSDF weights shape {tuple(self.weights.shape)} does not match the TSDF {shape}")
        if min(shape) < 2:
            raise InputError(f"TSDF volume needs at least 2 voxels along each axis, got {shape}")
        if not (self.grid.voxel_size > 0 and self.truncation > 0):
            raise InputError(f"voxel_size and truncation must be positive, got {self.grid.voxel_size}, "
                             f"{self.truncation}")

    @classmethod
    def from_arrays(cls, tsdf, origin, voxel_size: float, truncation: float, weights=None) -> "Volume":
        """Build from a (nx, ny, nz) array, its (3,) origin (m), voxel size (m), truncation (m) and optional
        fusion weights."""
        shape = tuple(int(n) for n in tsdf.shape)
        origin = tuple(float(v) for v in np.asarray(origin, dtype=np.float64).reshape(-1))
        if len(origin) != 3:
            raise InputError(f"origin must have three values, got {list(origin)}")
        return cls(tsdf, Grid(origin, shape, float(voxel_size)), float(truncation), weights)

    @classmethod
    def from_tsdf(cls, fusion) -> "Volume":
        """From a :class:`cpn_data.tsdf.TSDFVolume` after fusing depth images (its device is kept)."""
        return cls(fusion.values_tensor(), fusion.grid, float(fusion.truncation), fusion.weights())

    def tensor(self, device=None) -> torch.Tensor:
        """(nx, ny, nz) float32 tensor on ``device`` (default: where the TSDF already is)."""
        t = torch.as_tensor(self.tsdf)
        t = t.to(device=device if device is not None else t.device, dtype=torch.float32)
        if not bool(torch.isfinite(t).all()):
            raise InputError("TSDF volume holds NaN or infinite values")
        return t

    def weights_tensor(self, device) -> torch.Tensor | None:
        """(nx, ny, nz) float32 fusion weights on ``device``, or None where the volume has none."""
        if self.weights is None:
            return None
        return torch.as_tensor(self.weights).to(device=device, dtype=torch.float32)


class Sampler:
    """Trilinear reads of a (nx, ny, nz) volume at continuous voxel coordinates.

    Integer coordinates give the voxel values exactly; outside the grid the
    volume continues as :data:`UNKNOWN` (-1, occupied): a read between the last
    voxel centre (u = n - 1) and one voxel beyond it blends towards -1 like
    any other neighbour (at u = n - 0.5, the grid's face, it is the midpoint).
    """

    def __init__(self, volume: torch.Tensor):
        # grid_sample pads with zeros: sample (v - UNKNOWN) and add UNKNOWN back.
        self._v = (volume - UNKNOWN)[None, None]  # (1, 1, nx, ny, nz)
        self._scale = 2.0 / (torch.tensor(volume.shape, dtype=torch.float32, device=volume.device) - 1)

    def __call__(self, u: torch.Tensor) -> torch.Tensor:
        """u: (..., 3) continuous voxel coordinates (i, j, k) -> (...) float32 values."""
        shape = u.shape[:-1]
        g = (u.reshape(1, 1, 1, -1, 3).to(torch.float32) * self._scale - 1).flip(-1)  # grid_sample: (k, j, i)
        out = F.grid_sample(self._v, g, mode="bilinear", padding_mode="zeros", align_corners=True)
        return (out.reshape(shape) + UNKNOWN)

    def gradient(self, u: torch.Tensor) -> torch.Tensor:
        """(..., 3) central differences (one voxel either side) at u, in value per voxel."""
        e = torch.eye(3, dtype=torch.float32, device=u.device)
        up = self(u[..., None, :] + e)  # (..., 3)
        down = self(u[..., None, :] - e)
        return 0.5 * (up - down)
