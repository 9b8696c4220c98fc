"""Graded training targets: how antipodal a labelled pair is on the scene's noise-free TSDF.

    clean_pair_quality(tsdf_clean, pairs, kernel, sigma2)  ->  (P,) quality in [0, 1]

A positive label says only that a pair's normals lie inside the friction cone
and the hand fits; a pair near an edge or on a bump passes as well as one
squarely across two faces. ``train.graded_positives`` (g > 0) makes a
positive's BCE target ``quality ** g`` instead of 1, so the network learns to
rank the pairs it is sure of, as the detector's ``detect.quality_weight`` does
with the normals of the TSDF it is given. The quality is read from the scene's
``tsdf_clean`` (noise-free depth from all views), smoothed as the detector
smooths, so the network learns what the noise hides.
"""
from __future__ import annotations

import numpy as np
import torch

from cpn_data.antipodal import antipodal_quality
from cpn_data.geometry import normalize
from cpn_data.tsdf import gaussian_smooth
from cpn_eval.volume import Sampler


def clean_pair_quality(tsdf_clean: np.ndarray, pairs: np.ndarray, kernel: int, sigma2: float) -> np.ndarray:
    """(P,) float32 antipodal quality (:func:`cpn_data.antipodal.antipodal_quality`) of each pair on a TSDF.

    tsdf_clean: (nx, ny, nz) float32; pairs: (P, 2, 3) contacts (p1, p2) in
    continuous voxel coordinates. The normals are the central-difference
    gradient (one voxel either side) of the TSDF after Gaussian smoothing
    (``kernel``, ``sigma2`` in voxels^2, the ``tsdf`` settings); a pair with a
    zero gradient at a contact gets quality 0.
    """
    if len(pairs) == 0:
        return np.zeros(0, dtype=np.float32)
    sample = Sampler(torch.from_numpy(np.ascontiguousarray(gaussian_smooth(tsdf_clean, kernel, sigma2))))
    u = torch.from_numpy(np.asarray(pairs, dtype=np.float32))
    p1, p2 = u[:, 0], u[:, 1]
    n1, n2 = normalize(sample.gradient(p1).numpy()), normalize(sample.gradient(p2).numpy())  # zero stays zero
    return antipodal_quality(p1.numpy(), p2.numpy(), n1, n2)[1].astype(np.float32)  # a zero normal: 90 deg, 0
