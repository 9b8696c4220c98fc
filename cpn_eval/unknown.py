"""Never-observed voxels of a TSDF: speckle, doubtful space and occlusion.

A TSDF holds -1 where no view ever observed a voxel (DESIGN.md section 3),
whatever the reason. The detector tells three reasons apart from each voxel's
neighbourhood (a cube of ``2 * detect.speckle_radius + 1`` voxels a side):

- **speckle**: unknown, but at most ``detect.speckle_unknown`` of the
  neighbourhood is unknown and at least ``detect.speckle_free`` of its
  observed part is free. Missing depth pixels leave such holes in seen free
  space; nothing solid fits in them unseen (a solid body shows its surface
  band). Speckle is free space: the collision check ignores it and contact
  sampling reads it as the mean of its observed free neighbours, so it makes
  no false surfaces.
- **doubtful**: unknown, not speckle, and no observed-occupied voxel (observed,
  TSDF < 0) within ``detect.doubt_distance``: space that no camera saw, far
  from every seen surface (out of view, or the core of a big body, which a
  hand reaches only through the body's observed surface band). The detector
  ranks poses by these points instead of rejecting them.
- **occluded**: every other unknown voxel (behind or inside seen surfaces):
  occupied, as before.

Where the fusion weights are known (:attr:`cpn_eval.volume.Volume.weights`),
unknown means weight 0; otherwise TSDF <= -1 + ``UNKNOWN_TOLERANCE``.
"""
from __future__ import annotations

from typing import NamedTuple

import torch

# A stored TSDF value this close to -1 counts as never observed (float16 files round -0.9998 to -1).
UNKNOWN_TOLERANCE = 1e-3


class UnknownSpace(NamedTuple):
    """The classes of a TSDF's voxels, (nx, ny, nz) tensors on the TSDF's device.

    unknown, speckle, doubtful: bool masks (speckle and doubtful are subsets of
    unknown); cleaned: float32 TSDF with every speckle voxel replaced by the
    mean of its observed free neighbours (the source of contact sampling).
    """

    unknown: torch.Tensor
    speckle: torch.Tensor
    doubtful: torch.Tensor
    cleaned: torch.Tensor


def box_sum(x: torch.Tensor, r: int) -> torch.Tensor:
    """Sum of a (nx, ny, nz) tensor over the cube of side 2r + 1 around every voxel (zero outside the grid).

    Three running sums (one per axis), so the cost does not grow with r. Returns float32 (nx, ny, nz).
    """
    out = x.to(torch.float32)
    if r <= 0:
        return out.clone()
    for axis in range(3):
        n = out.shape[axis]
        c = torch.cumsum(out, dim=axis)
        pad_shape = list(c.shape)
        pad_shape[axis] = 1
        c = torch.cat([torch.zeros(pad_shape, dtype=c.dtype, device=c.device), c], dim=axis)  # c[i] = sum x[:i]
        idx = torch.arange(n, device=x.device)
        hi = (idx + r + 1).clamp(max=n)
        lo = (idx - r).clamp(min=0)
        out = (c.index_select(axis, hi) - c.index_select(axis, lo)).to(torch.float32)
    return out


def classify_unknown(tsdf: torch.Tensor, d, voxel_size: float, weights: torch.Tensor | None = None) -> UnknownSpace:
    """Split the never-observed voxels of ``tsdf`` into speckle, doubtful and occluded (module docstring).

    tsdf: (nx, ny, nz) float32; d: :class:`cpn_data.config.DetectConfig`;
    voxel_size: metres; weights: optional (nx, ny, nz) fusion weights on the same device.
    """
    unknown = (weights <= 0) if weights is not None else (tsdf <= -1.0 + UNKNOWN_TOLERANCE)
    free = ~unknown & (tsdf >= 0)
    occupied = ~unknown & (tsdf < 0)
    r = int(d.speckle_radius)
    ones = torch.ones_like(tsdf)
    n = box_sum(ones, r)  # voxels of the neighbourhood inside the grid
    n_unknown = box_sum(unknown, r)
    n_free = box_sum(free, r)
    n_observed = (n - n_unknown).clamp(min=1.0)
    speckle = unknown & (n_unknown <= d.speckle_unknown * n) & (n_free >= d.speckle_free * n_observed) & (n_free > 0)
    near_surface = box_sum(occupied, max(1, int(round(d.doubt_distance / voxel_size)))) > 0
    doubtful = unknown & ~speckle & ~near_surface
    fill = box_sum(torch.where(free, tsdf, torch.zeros_like(tsdf)), r) / n_free.clamp(min=1.0)
    cleaned = torch.where(speckle, fill, tsdf)
    return UnknownSpace(unknown, speckle, doubtful, cleaned)
