"""TSDF fusion (torch, CPU and CUDA) and Gaussian smoothing of a volume.

:class:`TSDFVolume` is the projective TSDF of KinectFusion (Newcombe et al.
2011) on the grid of DESIGN.md section 3: each depth image updates the voxels
whose centres project onto a valid pixel, with the signed distance measured
along the optical axis (depth - voxel z), truncated, and averaged over views.
The same code runs on any torch device.
"""
from __future__ import annotations

import numba
import numpy as np
import torch
import torch.nn.functional as F

from cpn_data.config import TsdfConfig
from cpn_data.grid import Grid


def gaussian_smooth(volume, kernel: int = 3, sigma2: float = 0.7):
    """Smooth a (nx, ny, nz) TSDF with a separable Gaussian (size ``kernel``, variance ``sigma2`` voxels^2).

    Accepts a numpy array or a torch tensor and returns the same kind (a tensor
    stays on its device). Borders are replicated. kernel <= 1 returns the input
    unchanged. On the CPU an odd kernel runs in a compiled loop that gives scipy's
    ``correlate1d`` to the bit (:func:`_correlate_symmetric`); other kernels go to scipy, which is about
    3x faster than conv3d.
    """
    if kernel <= 1:
        return volume
    x = np.arange(kernel, dtype=np.float64) - (kernel - 1) / 2
    w = np.exp(-x ** 2 / (2 * sigma2))
    w = (w / w.sum()).astype(np.float32)
    if isinstance(volume, torch.Tensor) and volume.device.type != "cpu":
        out = volume.to(torch.float32)[None, None]
        wt = torch.as_tensor(w, device=volume.device)
        pad = kernel // 2
        for axis in range(3):
            shape = [1, 1, 1, 1, 1]
            shape[2 + axis] = kernel
            pads = [0, 0, 0, 0, 0, 0]
            pads[2 * (2 - axis)] = pads[2 * (2 - axis) + 1] = pad
            out = F.conv3d(F.pad(out, pads, mode="replicate"), wt.view(shape))
        return out[0, 0]
    out = volume.detach().numpy() if isinstance(volume, torch.Tensor) else volume
    out = np.asarray(out, dtype=np.float32)
    if kernel % 2 and out.ndim == 3 and np.array_equal(w, w[::-1]):
        for axis in range(3):
            out = _correlate_symmetric(np.ascontiguousarray(out), w.astype(np.float64), axis)
    else:
        from scipy.ndimage import correlate1d

        for axis in range(3):
            out = correlate1d(out, w, axis=axis, mode="nearest")
    return torch.from_numpy(out) if isinstance(volume, torch.Tensor) else out


@numba.njit(cache=True)
def _correlate_symmetric(x, w, axis):  # pragma: no cover
    """scipy.ndimage.correlate1d(x, w, axis, mode="nearest") of a (nx, ny, nz) float32 array with odd, symmetric
    float64 weights w (2r + 1,), to the bit: each output is x[i] * w[r] + sum over j = r .. 1 of
    (x[i - j] + x[i + j]) * w[r - j] in float64 (scipy's order for symmetric weights), borders replicated,
    rounded to float32 once. Several times faster than scipy's line buffers."""
    nx, ny, nz = x.shape
    r = w.shape[0] // 2
    n = x.shape[axis]
    out = np.empty_like(x)
    for a in range(nx):
        for b in range(ny):
            for c in range(nz):
                i = a if axis == 0 else (b if axis == 1 else c)
                acc = np.float64(x[a, b, c]) * w[r]
                for j in range(r, 0, -1):
                    lo, hi = max(i - j, 0), min(i + j, n - 1)
                    if axis == 0:
                        pair = np.float64(x[lo, b, c]) + np.float64(x[hi, b, c])
                    elif axis == 1:
                        pair = np.float64(x[a, lo, c]) + np.float64(x[a, hi, c])
                    else:
                        pair = np.float64(x[a, b, lo]) + np.float64(x[a, b, hi])
                    acc += pair * w[r - j]
                out[a, b, c] = np.float32(acc)
    return out


# Voxels closer to the camera plane than this (m) are never updated (avoids dividing by ~0).
MIN_VOXEL_Z = 1e-6
# Pixel offset of integrate()'s index arithmetic: +0.5 rounds to the nearest pixel centre,
# +1 skips the border of missing pixels padded around the depth image.
PAD_SHIFT = 1.5
# On the CPU the volume is fused in slabs of about this many voxels, so that a slab's
# temporaries (~1 MiB each) stay in cache; a GPU fuses the whole volume at once.
CPU_SLAB_VOXELS = 1 << 18
# torch threads for CPU fusion (None: leave torch's setting). Fusion is ~20 small
# element-wise ops per slab; with a second thread each op waits for the other core,
# which on a busy or oversubscribed machine (other processes, `--workers N`) made a
# view 10-30x slower in bench/bench_tsdf.py, while one thread stays within ~1.5x of
# two threads on an idle 2-core machine.
CPU_FUSION_THREADS = 1


class TSDFVolume:
    """Projective TSDF on the grid of DESIGN.md section 3, fused with a weighted running average.

    origin: (3,) world position (m) of the grid's min corner; shape: (nx, ny, nz);
    voxel_size (m); truncation (m); device: a torch device (CPU or CUDA, the
    same code); weight_cap: the running-average weight stops growing here;
    smooth_kernel, smooth_sigma2: defaults of :meth:`smoothed`; cpu_threads:
    torch threads while fusing on the CPU (see CPU_FUSION_THREADS; None keeps
    torch's own setting).

    Voxel (i, j, k) has its centre at origin + (ijk + 0.5) * voxel_size. Its
    value is the signed distance / truncation, clipped to [-1, 1]: positive in
    observed free space, negative behind the surface, -1 where never observed
    (weight 0).
    """

    def __init__(self, origin, shape, voxel_size: float, truncation: float, device="cpu",
                 weight_cap: float = TsdfConfig.weight_cap, smooth_kernel: int = TsdfConfig.smooth_kernel,
                 smooth_sigma2: float = TsdfConfig.smooth_sigma2, cpu_threads: int | None = CPU_FUSION_THREADS):
        if len(origin) != 3 or len(shape) != 3 or min(shape) <= 0:
            raise ValueError(f"TSDFVolume: origin must be (3,) and shape three positive ints, "
                             f"got {list(origin)} and {list(shape)}")
        if not (voxel_size > 0 and truncation > 0 and weight_cap > 0):
            raise ValueError(f"TSDFVolume: voxel_size, truncation and weight_cap must be positive, got "
                             f"{voxel_size}, {truncation}, {weight_cap}")
        self.grid = Grid(tuple(float(v) for v in origin), tuple(int(n) for n in shape), float(voxel_size))
        self.truncation = float(truncation)
        self.weight_cap = float(weight_cap)
        self.smooth_kernel = int(smooth_kernel)
        self.smooth_sigma2 = float(smooth_sigma2)
        self.device = torch.device(device)
        self.cpu_threads = cpu_threads
        # Voxel centres, precomputed once in factored form: centre (i, j, k) = (xs[i], ys[j], zs[k]).
        self._axes = [torch.as_tensor(self.grid.origin[a] + (np.arange(n) + 0.5) * self.grid.voxel_size,
                                      dtype=torch.float64, device=self.device)
                      for a, n in enumerate(self.grid.shape)]
        self._tsdf = torch.full(self.grid.shape, -1.0, dtype=torch.float32, device=self.device)
        self._weight = torch.zeros(self.grid.shape, dtype=torch.float32, device=self.device)

    @classmethod
    def from_config(cls, tsdf_cfg, device="cpu") -> "TSDFVolume":
        """A volume with the settings of a :class:`cpn_data.config.TsdfConfig`."""
        return cls(tsdf_cfg.origin, tsdf_cfg.shape, tsdf_cfg.voxel_size, tsdf_cfg.truncation, device=device,
                   weight_cap=tsdf_cfg.weight_cap, smooth_kernel=tsdf_cfg.smooth_kernel,
                   smooth_sigma2=tsdf_cfg.smooth_sigma2)

    @property
    def shape(self) -> tuple[int, int, int]:
        return self.grid.shape

    def reset(self) -> None:
        """Forget every view: all voxels unobserved (-1, weight 0)."""
        self._tsdf.fill_(-1.0)
        self._weight.zero_()

    def integrate(self, depth, intrinsics, extrinsic) -> None:
        """Fuse one depth image.

        depth: (H, W) metres, z along the optical axis, 0 = missing (numpy array
        or torch tensor, any device; non-finite pixels count as missing);
        intrinsics: (3, 3) K; extrinsic: (4, 4) T_cam_world (world-to-camera,
        OpenCV axes). A voxel is updated when its centre projects (nearest pixel)
        inside the image onto a valid depth d > 0 with sdf = d - z_voxel >=
        -truncation (z_voxel: the centre's depth along the optical axis); its
        observation is min(sdf / truncation, 1) with weight 1.
        """
        K = np.asarray(intrinsics, dtype=np.float64)
        T = np.asarray(extrinsic, dtype=np.float64)
        if K.shape != (3, 3) or T.shape != (4, 4):
            raise ValueError(f"integrate: intrinsics must be (3, 3) and extrinsic (4, 4), got {K.shape}, {T.shape}")
        if isinstance(depth, torch.Tensor):
            depth = depth.to(device=self.device, dtype=torch.float32)
        else:
            depth = torch.from_numpy(np.array(depth, dtype=np.float32)).to(self.device)
        if depth.dim() != 2:
            raise ValueError(f"integrate: depth must be (H, W), got shape {tuple(depth.shape)}")
        h, w = depth.shape
        # Depth with a border of missing (0) pixels: voxels projecting outside the image read 0.
        padded = torch.zeros((h + 2, w + 2), dtype=torch.float32, device=self.device)
        padded[1:-1, 1:-1] = torch.nan_to_num(depth, nan=0.0, posinf=0.0, neginf=0.0)
        # Shift the principal point by PAD_SHIFT so that the integer part of (u, v) is the
        # nearest pixel in the padded image (and never negative inside it).
        K_pad = K.copy()
        K_pad[:2, 2] += PAD_SHIFT
        KT = (K_pad @ T[:3]).tolist()  # (3, 4): [U, V, Z] = KT @ (x, y, z, 1), u = U / Z, v = V / Z
        nx, ny, nz = self.grid.shape
        on_cpu = self.device.type == "cpu"
        step = max(1, CPU_SLAB_VOXELS // (ny * nz)) if on_cpu else nx
        threads = torch.get_num_threads()
        switch = on_cpu and self.cpu_threads is not None and self.cpu_threads != threads
        if switch:
            torch.set_num_threads(self.cpu_threads)
        try:
            for i0 in range(0, nx, step):
                self._fuse_slab(slice(i0, min(i0 + step, nx)), padded, KT)
        finally:
            if switch:
                torch.set_num_threads(threads)

    def _fuse_slab(self, slab: slice, padded: torch.Tensor, KT: list) -> None:
        """Fuse the voxels tsdf[slab] with one padded (H + 2, W + 2) depth image."""
        xs, ys, zs = self._axes
        xs = xs[slab]
        h, w = padded.shape[0] - 2, padded.shape[1] - 2
        U, V, Z = [((r[0] * xs).view(-1, 1, 1).float()  # (sx, 1, 1) + (1, ny, nz) -> (sx, ny, nz)
                    + ((r[1] * ys).view(1, -1, 1) + (r[2] * zs + r[3]).view(1, 1, -1)).float())
                   for r in KT]
        u = U.div_(Z).clamp_(0, w + 1)
        v = V.div_(Z).clamp_(0, h + 1)
        flat = v.to(torch.int64).mul_(w + 2).add_(u.to(torch.int64))
        flat.masked_fill_(Z <= MIN_VOXEL_Z, 0)  # behind the camera: the padded corner (0)
        d = torch.take(padded, flat)  # depth at each voxel's pixel
        valid = d > 0
        obs = d.sub_(Z).div_(self.truncation)  # signed distance / truncation along the optical axis
        valid &= obs >= -1.0
        obs.clamp_(max=1.0)
        # Running average: tsdf += (obs - tsdf) / (w + 1) where observed; weight capped.
        tsdf, weight = self._tsdf[slab], self._weight[slab]
        tsdf.add_(obs.sub_(tsdf).div_(weight + 1.0).mul_(valid))
        weight.add_(valid).clamp_(max=self.weight_cap)

    def values(self) -> np.ndarray:
        """(nx, ny, nz) float32 TSDF in [-1, 1] (a copy); -1 where never observed."""
        return self._tsdf.detach().cpu().numpy().copy()

    def values_tensor(self) -> torch.Tensor:
        """(nx, ny, nz) float32 TSDF as a torch tensor on the volume's device (a copy)."""
        return self._tsdf.clone()

    def weights(self) -> np.ndarray:
        """(nx, ny, nz) float32 fusion weights (a copy): number of updates, capped at weight_cap."""
        return self._weight.detach().cpu().numpy().copy()

    def smoothed(self, kernel: int | None = None, sigma2: float | None = None) -> np.ndarray:
        """(nx, ny, nz) float32 TSDF after :func:`gaussian_smooth` (defaults: the volume's smoothing settings)."""
        kernel = self.smooth_kernel if kernel is None else kernel
        sigma2 = self.smooth_sigma2 if sigma2 is None else sigma2
        return np.asarray(gaussian_smooth(self.values(), kernel, sigma2), dtype=np.float32)
