"""Never-observed voxels of a TSDF: speckle, doubtful space and occlusion.

A TSDF holds -1 where no view ever observed a voxel (DESIGN.md section 3),
whatever the reason. The detector tells three reasons apart from each voxel's
neighbourhood: the grid is cut into blocks of 2 x 2 x 2 voxels, and a voxel's
neighbourhood is its block and the blocks within ``detect.speckle_radius``
blocks (a cube of 6 voxels a side for radius 1):

- **speckle**: unknown, but at most ``detect.speckle_unknown`` of the
  neighbourhood is unknown and at least ``detect.speckle_free`` of its
  observed part is free. Missing depth pixels leave such holes in seen free
  space; nothing solid fits in them unseen (a solid body shows its surface
  band). Speckle is free space: the collision check ignores it and contact
  sampling reads it as the mean of its observed neighbours (free, +1, in open
  space), so it makes no false surfaces and dents no real one.
- **doubtful**: unknown, not speckle, and no observed-occupied voxel (observed,
  TSDF < 0) in the blocks within ``detect.doubt_distance`` (rounded down to
  whole blocks, at least one): space that no camera saw, far
  from every seen surface (out of view, or the core of a big body, which a
  hand reaches only through the body's observed surface band). The detector
  ranks poses by these points instead of rejecting them.
- **occluded**: every other unknown voxel (behind or inside seen surfaces,
  near them): occupied.

Where the fusion weights are known (:attr:`cpn_eval.volume.Volume.weights`),
unknown means weight 0; otherwise TSDF <= -1 + ``UNKNOWN_TOLERANCE``.
"""
from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F

# A stored TSDF value this close to -1 counts as never observed (float16 files round -0.9998 to -1).
UNKNOWN_TOLERANCE = 1e-3
# Neighbourhoods are counted on blocks of BLOCK^3 voxels (8 times fewer cells to sum over).
BLOCK = 2
# Free counts are packed above unknown counts in one box sum; exact while a neighbourhood has < 1024 voxels.
_PACK = 1024.0


class UnknownSpace(NamedTuple):
    """The classes of a TSDF's voxels, (nx, ny, nz) tensors on the TSDF's device.

    unknown, speckle, doubtful: bool masks (speckle and doubtful are subsets of
    unknown); cleaned: float32 TSDF with every speckle voxel set to the mean of its observed
    neighbours (:func:`fill_speckle`),
    the source of contact sampling (None when :func:`classify_unknown` was told not to fill).
    """

    unknown: torch.Tensor
    speckle: torch.Tensor
    doubtful: torch.Tensor
    cleaned: torch.Tensor | None


def box_sum(x: torch.Tensor, r: int) -> torch.Tensor:
    """Sum of a (nx, ny, nz) tensor over the cube of side 2r + 1 around every voxel (zero outside the grid).

    Separable: along each axis, the tensor plus its copies shifted by 1 .. r either way (r is small here;
    torch's CPU cumsum is far slower than 2r shifted adds). Returns float32 (nx, ny, nz).
    """
    out = x.to(torch.float32)
    for axis in range(3):
        n = out.shape[axis]
        acc = out.clone()
        for k in range(1, min(r, n - 1) + 1):
            acc.narrow(axis, k, n - k).add_(out.narrow(axis, 0, n - k))
            acc.narrow(axis, 0, n - k).add_(out.narrow(axis, k, n - k))
        out = acc
    return out


def classify_unknown(tsdf: torch.Tensor, d, voxel_size: float, weights: torch.Tensor | None = None,
                     fill: bool = True) -> UnknownSpace:
    """Split the never-observed voxels of ``tsdf`` into speckle, doubtful and occluded (module docstring).

    tsdf: (nx, ny, nz) float32; d: :class:`cpn_data.config.DetectConfig`;
    voxel_size: metres; weights: optional (nx, ny, nz) fusion weights on the same device.
    fill: make ``cleaned`` (:func:`fill_speckle`, half the time here); without it ``cleaned`` is None, for a
    caller that needs only the masks.
    """
    unknown = (weights <= 0) if weights is not None else (tsdf <= -1.0 + UNKNOWN_TOLERANCE)
    negative = tsdf < 0  # observed inside, or unknown (-1)
    if weights is not None:
        negative = negative | unknown
    # per block: unknown, free and observed-occupied voxels, packed in one float (each count <= BLOCK^3 < 16)
    packed = _blocks(unknown.to(torch.float32) + 16.0 * ~negative + 256.0 * negative)
    neg = torch.floor(packed / 256.0)
    free = torch.floor((packed - 256.0 * neg) / 16.0)
    unk = packed - 256.0 * neg - 16.0 * free
    occupied = neg - unk
    r = int(d.speckle_radius)
    counts = box_sum(unk + _PACK * free, r)  # both counts in one sum, exact
    n_free = torch.floor(counts / _PACK)
    n_unknown = counts - _PACK * n_free
    n = box_sum(_block_sizes(tsdf.shape, tsdf.device), r)  # voxels of each neighbourhood inside the grid
    n_observed = (n - n_unknown).clamp(min=1.0)
    sparse = (n_unknown <= d.speckle_unknown * n) & (n_free >= d.speckle_free * n_observed) & (n_free > 0)
    near = box_sum(occupied, max(1, int(d.doubt_distance / (BLOCK * voxel_size)))) > 0
    kind = _unblock(torch.where(sparse, 1, torch.where(near, 0, 2)).to(torch.uint8), tsdf.shape)  # per voxel
    speckle = unknown & (kind == 1)
    doubtful = unknown & (kind == 2)
    return UnknownSpace(unknown, speckle, doubtful, fill_speckle(tsdf, unknown, speckle) if fill else None)


def fill_speckle(tsdf: torch.Tensor, unknown: torch.Tensor, speckle: torch.Tensor) -> torch.Tensor:
    """``tsdf`` with each speckle voxel set to the mean of its observed 3x3x3 neighbours (+1 if none).

    A missing pixel's voxel next to a surface keeps the surface where its neighbours
    put it (+1 there would dent the surface and move contacts and normals). Only the
    speckle voxels' neighbourhoods are read.
    """
    out = tsdf.clone()
    flat_speckle = torch.nonzero(speckle.reshape(-1)).squeeze(1)  # (S,)
    if len(flat_speckle) == 0:
        return out
    nx, ny, nz = tsdf.shape
    # pad by one voxel (unknown, so it never counts) and read the 27 neighbours by flat index
    seen = F.pad((~unknown).to(torch.float32)[None, None], (1, 1, 1, 1, 1, 1))[0, 0].reshape(-1)
    values = F.pad(tsdf[None, None], (1, 1, 1, 1, 1, 1))[0, 0].reshape(-1) * seen
    i, rest = flat_speckle // (ny * nz), flat_speckle % (ny * nz)
    j, k = rest // nz, rest % nz
    sy, sz = (nz + 2), 1
    sx = (ny + 2) * (nz + 2)
    centre = (i + 1) * sx + (j + 1) * sy + (k + 1) * sz  # (S,) flat index in the padded grid
    d = torch.arange(-1, 2, device=tsdf.device)
    offsets = (d[:, None, None] * sx + d[None, :, None] * sy + d[None, None, :] * sz).reshape(-1)  # (27,)
    idx = centre[:, None] + offsets  # (S, 27)
    count = seen[idx].sum(dim=1)
    mean = torch.where(count > 0, values[idx].sum(dim=1) / count.clamp(min=1.0), 1.0)
    out.view(-1)[flat_speckle] = mean.to(out.dtype)
    return out


def _blocks(x: torch.Tensor) -> torch.Tensor:
    """(nx, ny, nz) float32 -> sums over BLOCK^3 blocks (the grid padded with zeros to whole blocks). The
    callers sum whole numbers, which any order of addition gives exactly."""
    if any(n % BLOCK for n in x.shape):
        padded = x.new_zeros([-(-n // BLOCK) * BLOCK for n in x.shape])
        padded[:x.shape[0], :x.shape[1], :x.shape[2]] = x
        x = padded
    for axis in range(3):  # strided adds along one axis at a time, many times faster than a 6-D reduction
        n = x.shape[axis]
        parts = [x.narrow(axis, o, n - o)[(slice(None),) * axis + (slice(None, None, BLOCK),)] for o in range(BLOCK)]
        x = sum(parts[1:], parts[0])
    return x


def _block_sizes(shape, device) -> torch.Tensor:
    """(a, b, c) float32: voxels of the grid in each block (BLOCK^3, fewer in the last blocks of an odd side)."""
    sizes = [(torch.arange(-(-n // BLOCK), device=device) * BLOCK).neg().add(n).clamp(max=BLOCK).float()
             for n in shape]
    return sizes[0][:, None, None] * sizes[1][None, :, None] * sizes[2][None, None, :]


def _unblock(x: torch.Tensor, shape) -> torch.Tensor:
    """Block values back to every voxel of the block: (a, b, c) -> ``shape``."""
    a, b, c = x.shape
    full = x[:, None, :, None, :, None].expand(a, BLOCK, b, BLOCK, c, BLOCK).reshape(a * BLOCK, b * BLOCK, c * BLOCK)
    return full[:shape[0], :shape[1], :shape[2]]
