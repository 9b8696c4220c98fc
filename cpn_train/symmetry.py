"""The 8 symmetries of a square xy grid: training augmentation and symmetry-averaged scores.

A TSDF volume (nx, ny, nz) with nx == ny keeps its meaning under the 8
rigid motions of the square about a vertical axis (4 turns about z, each with
or without a mirror of x): the table stays where it is and a grasp stays a
grasp. Training shows the network each volume in a random one of them
(:func:`augment`). The network is not exactly invariant, so its score of a
pair varies from one symmetry to another; :func:`symmetric_scores` averages
the scores over the first ``count`` of :data:`SYMMETRIES` (detect setting
``detect.symmetries``: README, "Symmetry-averaged scores"), and training can
tie the scores of each volume to those of one more symmetry of it
(:func:`augment_batch`, ``train.consistency``).

Voxel conventions: pairs are continuous voxel coordinates (..., 3) of the
volume (index i along x, j along y, k along z); one turn sends voxel (i, j, k)
to (n - 1 - j, i, k) (``np.rot90`` on axes (0, 1)), a mirror of x sends i to
nx - 1 - i, and a mirror of y sends j to ny - 1 - j.
"""
from __future__ import annotations

import numpy as np
import torch

# (turns, flip_x) in the order symmetric_scores takes them: the identity, then the other turns, then mirrors
SYMMETRIES = tuple((turns, flip_x) for flip_x in (False, True) for turns in range(4))
COUNTS = (1, 2, 4, 8)  # detect.symmetries: the identity; + one turn; the 4 turns; all 8


def augment(volume, pairs, turns: int, flip_x: bool, flip_y: bool):
    """Turn a volume and its pairs by ``turns`` x 90 degrees about z, then mirror x and/or y.

    volume: (nx, ny, nz) numpy array or torch tensor; pairs: (..., 3) continuous
    voxel coordinates of the same kind. A turn needs nx == ny. Returns
    contiguous arrays of the input's kind (new pairs; the volume itself when
    nothing moves); the value of the volume at a pair is unchanged
    (trilinear interpolation included).
    """
    nx, ny = volume.shape[:2]
    if turns % 4 and nx != ny:
        raise ValueError(f"a 90-degree turn needs a square xy grid, got {nx} x {ny}")
    if isinstance(volume, np.ndarray):
        out, u = augment(torch.from_numpy(np.ascontiguousarray(volume)), torch.as_tensor(pairs, dtype=torch.float32),
                         turns, flip_x, flip_y)
        return out.numpy(), u.numpy()
    u = pairs.to(torch.float32)
    if turns % 4:
        volume = torch.rot90(volume, turns % 4, dims=(0, 1))
    for _ in range(turns % 4):
        u = torch.stack([nx - 1 - u[..., 1], u[..., 0], u[..., 2]], dim=-1)
    if flip_x:
        volume = volume.flip(0)
        u = torch.stack([nx - 1 - u[..., 0], u[..., 1], u[..., 2]], dim=-1)
    if flip_y:
        volume = volume.flip(1)
        u = torch.stack([u[..., 0], ny - 1 - u[..., 1], u[..., 2]], dim=-1)
    return volume.contiguous(), u.clone() if u is pairs else u


def augment_batch(tsdf: torch.Tensor, pairs: torch.Tensor, which: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """A batch with sample b under ``SYMMETRIES[which[b]]`` (:func:`augment`, no mirror of y).

    tsdf: (B, C, nx, ny, nz) tensor; pairs: (B, P, 2, 3) continuous voxel
    coordinates; which: (B,) ints in [0, 8). Returns new tensors of the same shapes.
    """
    volumes, moved = [], []
    for b, s in enumerate(which.tolist()):
        turns, flip_x = SYMMETRIES[s]
        channels = [augment(tsdf[b, c], pairs[b], turns, flip_x, False) for c in range(tsdf.shape[1])]
        volumes.append(torch.stack([v for v, _ in channels]))
        moved.append(channels[0][1])
    return torch.stack(volumes), torch.stack(moved)


@torch.no_grad()
def symmetric_scores(model, tsdf: torch.Tensor, pairs: torch.Tensor, hand_fit: torch.Tensor | None = None,
                     count: int = 1, memory_format=torch.contiguous_format, chunk: int | None = None,
                     each: bool = False, quality: bool = False):
    """(P,) mean of sigmoid(model(...)) over the first ``count`` of :data:`SYMMETRIES`; with ``each``, the
    (count, P) scores under each symmetry instead. With ``quality`` (a model with a quality head), the
    pair: (scores, estimated qualities), the second the quality head's sigmoid, averaged the same way.

    model: a :class:`cpn_train.model.CPN`; tsdf: (nx, ny, nz) float32 on the
    model's device; pairs: (P, 2, 3) continuous voxel coordinates; hand_fit:
    (P, 3) numbers of a model with that input (the same under every symmetry:
    they measure the hand against the table and the TSDF round the pair).
    count: one of :data:`COUNTS`; each symmetry costs one pass of the network.
    chunk: pairs per call of the classifier (all at once by default).
    """
    if count not in COUNTS:
        raise ValueError(f"count must be one of {COUNTS}, got {count!r}")
    step = chunk or max(1, len(pairs))
    out = torch.zeros(1 + quality, count, len(pairs), device=tsdf.device)  # scores (and qualities)
    for s, (turns, flip_x) in enumerate(SYMMETRIES[:count]):
        x, u = augment(tsdf, pairs, turns, flip_x, False)
        feats = model.encode(x[None, None].contiguous(memory_format=memory_format))
        for i in range(0, len(pairs), step):
            fit = None if hand_fit is None else hand_fit[None, i:i + step]
            logits = model.classify(feats, u[None, i:i + step], fit, with_quality=quality)
            for k, logit in enumerate(logits if quality else (logits,)):
                out[k, s, i:i + step] = torch.sigmoid(logit[0].float())
    out = out if each else out.mean(1)
    return (out[0], out[1]) if quality else out[0]
