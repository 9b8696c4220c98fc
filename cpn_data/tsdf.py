"""TSDF fusion (torch, CPU and CUDA) and Gaussian smoothing of a volume."""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F


def gaussian_smooth(volume, kernel: int = 3, sigma2: float = 0.7):
    """Smooth a (nx, ny, nz) TSDF with a separable Gaussian (size ``kernel``, variance ``sigma2`` voxels^2).

    Accepts a numpy array or a torch tensor and returns the same kind. Borders
    are replicated. kernel <= 1 returns the input unchanged.
    """
    if kernel <= 1:
        return volume
    is_numpy = isinstance(volume, np.ndarray)
    v = torch.as_tensor(volume, dtype=torch.float32)
    x = torch.arange(kernel, dtype=torch.float32, device=v.device) - (kernel - 1) / 2
    w = torch.exp(-x ** 2 / (2 * sigma2))
    w = w / w.sum()
    out = v[None, None]
    pad = kernel // 2
    for axis in range(3):
        shape = [1, 1, 1, 1, 1]
        shape[2 + axis] = kernel
        pads = [0, 0, 0, 0, 0, 0]
        pads[2 * (2 - axis)] = pads[2 * (2 - axis) + 1] = pad
        out = F.conv3d(F.pad(out, pads, mode="replicate"), w.view(shape))
    out = out[0, 0]
    return out.cpu().numpy() if is_numpy else out
