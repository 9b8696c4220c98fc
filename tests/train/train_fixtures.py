"""Factory for the training tests: tiny synthetic scenes of boxes on a table.

Everything is in voxel units: the TSDF is the exact signed distance to a table
(half-space below ``TABLE``) and a few axis-aligned boxes standing on it,
divided by a truncation of ``TRUNC`` voxels and clipped to [-1, 1]. Positive
pairs join opposite side faces of one box (a parallel-jaw grasp across it);
negatives have one contact on a box face and the other in free space, or both
on the table top.
"""
from __future__ import annotations

import dataclasses
import textwrap
from pathlib import Path

import numpy as np

from cpn_data.config import Config, ModelConfig, TrainConfig
from cpn_data.store import SceneData, write_scene

SHAPE = (24, 24, 16)  # voxels
VOXEL = 0.003  # m
TABLE = 3.0  # table top height (voxel coordinate)
TRUNC = 2.0  # truncation (voxels)


def box_tsdf(shape, boxes, table=TABLE, trunc=TRUNC) -> np.ndarray:
    """(nx, ny, nz) float32 TSDF of the table and boxes [(centre (3,), half size (3,)), ...] in voxel units."""
    u = np.stack(np.meshgrid(*[np.arange(n, dtype=np.float64) for n in shape], indexing="ij"), -1)
    sdf = u[..., 2] - table  # table: solid below z = table
    for c, h in boxes:
        q = np.abs(u - c) - h
        d = np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)
        sdf = np.minimum(sdf, d)
    return np.clip(sdf / trunc, -1, 1).astype(np.float32)


def make_scene(rng: np.random.Generator, shape=SHAPE, n_boxes: int = 2, n_pairs: int = 60,
               views=(2, 4), noise: float = 0.05) -> SceneData:
    """A scene of ``n_boxes`` boxes on a table with ``n_pairs`` positive and negative pairs each."""
    nx, ny, nz = shape
    boxes = []
    for b in range(n_boxes):
        h = np.array([rng.uniform(1.5, 2.5), rng.uniform(1.5, 2.5), rng.uniform(1.5, min(4.0, (nz - TABLE - 4) / 2))])
        x0 = (b + 0.5) * nx / n_boxes  # boxes side by side along x, never touching
        c = np.array([x0 + rng.uniform(-1, 1), rng.uniform(h[1] + 4, ny - h[1] - 5), TABLE + h[2]])
        boxes.append((c, h))
    pos = []
    for m in range(n_pairs):
        c, h = boxes[m % n_boxes]
        axis = int(rng.integers(2))  # grasp across x or y
        other = 1 - axis
        p = c.copy()
        p[other] += rng.uniform(-0.7, 0.7) * h[other]
        p[2] = rng.uniform(TABLE + 0.5, c[2] + 0.7 * h[2])
        p1, p2 = p.copy(), p.copy()
        p1[axis], p2[axis] = c[axis] - h[axis], c[axis] + h[axis]
        pos.append((p1, p2) if rng.random() < 0.5 else (p2, p1))
    neg = []
    for m in range(n_pairs):
        c, h = boxes[m % n_boxes]
        if m % 2:  # a box face and a point in free space above the table
            p1 = c.copy()
            p1[0] = c[0] - h[0]
            p2 = np.array([rng.uniform(1, nx - 2), rng.uniform(1, ny - 2), rng.uniform(c[2] + h[2] + 2, nz - 2)])
        else:  # two points on the table top, away from the boxes
            y = rng.uniform(1, 2.5)
            p1 = np.array([rng.uniform(1, nx - 8), y, TABLE])
            p2 = p1 + np.array([rng.uniform(3, 6), 0.0, 0.0])
        neg.append((p1, p2))
    clean = box_tsdf(shape, boxes)
    tsdf = {n: np.clip(clean + rng.normal(0, noise / n, clean.shape), -1, 1).astype(np.float32) for n in views}
    return SceneData(
        voxel_size=VOXEL, origin=np.array([0.0, 0.0, -TABLE * VOXEL - VOXEL / 2]), truncation=TRUNC * VOXEL,
        seed=0, num_objects=n_boxes, tsdf=tsdf, tsdf_clean=clean, names=[f"box{b}" for b in range(n_boxes)],
        poses=np.tile(np.eye(4, dtype=np.float32), (n_boxes, 1, 1)), scales=np.ones(n_boxes, dtype=np.float32),
        pos=np.array(pos, dtype=np.float32), neg=np.array(neg, dtype=np.float32),
        intrinsics=np.eye(3, dtype=np.float32), extrinsics=np.tile(np.eye(4, dtype=np.float32), (max(views), 1, 1)),
        config={"tsdf": {"shape": list(shape), "voxel_size": VOXEL, "truncation": TRUNC * VOXEL}})


def write_scenes(out: Path, count: int = 4, seed: int = 0, **kwargs) -> list[Path]:
    """Write ``count`` scenes to OUT/scenes/scene_<k>.h5 (scene k from default_rng([seed, k]))."""
    paths = []
    for k in range(count):
        path = Path(out) / "scenes" / f"scene_{k:03d}.h5"
        write_scene(path, make_scene(np.random.default_rng([seed, k]), **kwargs))
        paths.append(path)
    return paths


# a plain model, without the default profile's pair normals and hand fit: the tests that need an extra input add it
TINY_MODEL = ModelConfig(encoder=(4, 8), decoder=(8, 4), feature_levels=2, mlp=(16, 16), groups=2, pair_normals=False,
                         hand_fit=0)
TINY_TRAIN = TrainConfig(epochs=2, batch_size=2, lr=5e-3, pairs_per_volume=32, val_fraction=0.25, seed=0)


def tiny_config(**train) -> Config:
    """The default config with the tiny model and training settings (``train`` overrides TrainConfig fields)."""
    return dataclasses.replace(Config(), model=TINY_MODEL, train=dataclasses.replace(TINY_TRAIN, **train))


TINY_TOML = textwrap.dedent("""
    [model]
    encoder = [4, 8]
    decoder = [8, 4]
    feature_levels = 2
    mlp = [16, 16]
    groups = 2
    pair_normals = false
    hand_fit = 0

    [train]
    epochs = 2
    batch_size = 2
    lr = 5e-3
    pairs_per_volume = 32
    val_fraction = 0.25
    """)


def damage_dataset(path: Path, name: str) -> None:
    """Overwrite the first stored chunk of dataset ``name`` in an HDF5 file with junk (a damaged disk block)."""
    import h5py

    with h5py.File(path, "r") as f:
        info = f[name].id.get_chunk_info(0)
    with open(path, "r+b") as fh:
        fh.seek(info.byte_offset)
        fh.write(b"\xff" * info.size)
