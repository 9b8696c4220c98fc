"""Training samples from scene files: one TSDF volume with P balanced contact pairs.

Every ``tsdf/<n>`` volume of every ``scenes/*.h5`` file is a sample; its pairs
are the scene's positives and negatives for that volume (``pairs/<n>``: the
contacts the first n views saw; ``pairs/pos|neg`` in a version 1 file). Sample ``idx`` of epoch ``e`` draws its
pairs and augmentation from ``numpy.random.default_rng([seed, e, idx])``, so an
epoch is the same whichever process or worker loads it, and a resumed run sees
the same data as an uninterrupted one.
"""
from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from cpn_data.errors import InputError
from cpn_data.grid import Grid
from cpn_data.store import read_clean_tsdf, read_scene_volume, scene_volume_keys
from cpn_train.pair_quality import clean_pair_quality
from cpn_train.symmetry import augment


def scene_files(data: Path | list[Path]) -> list[Path]:
    """The scene files of ``data``: DIR/scenes/*.h5, or DIR/*.h5 when DIR is the scenes folder itself.

    ``data`` may be a list of such folders (say one per object set or scene mode); their files are joined,
    each file once.
    """
    if isinstance(data, (list, tuple)):
        if not data:
            raise InputError("no data folder given")
        files, seen = [], set()
        for d in data:
            for f in scene_files(d):
                if f.resolve() not in seen:  # a folder given twice (or as OUT and OUT/scenes) counts once
                    seen.add(f.resolve())
                    files.append(f)
        return files
    data = Path(data)
    if not data.is_dir():
        raise InputError(f"{data}: data folder not found")
    folder = data / "scenes" if (data / "scenes").is_dir() else data
    files = sorted(folder.glob("*.h5"))
    if not files:
        raise InputError(f"{folder}: no scene files (*.h5); run `cpn make-scenes` first")
    return files


def split_scenes(files: list[Path], val_fraction: float) -> tuple[list[Path], list[Path]]:
    """Deterministic train/validation split by scene: (train, val).

    Scenes are ordered by a hash of their file name (then their path, for the
    same name in several folders) and the first
    ``round(val_fraction * n)`` (at least one, when ``val_fraction > 0`` and
    there are two or more scenes) go to validation, so adding scenes moves few
    of the old ones. With a single scene, or ``val_fraction = 0``, val is empty.
    """
    files = sorted(files, key=str)
    if val_fraction <= 0 or len(files) < 2:
        return files, []
    n_val = min(len(files) - 1, max(1, round(val_fraction * len(files))))
    ranked = sorted(files, key=lambda f: (zlib.crc32(f.name.encode()), f.name, str(f)))
    val = set(ranked[:n_val])
    return [f for f in files if f not in val], [f for f in files if f in val]


def balanced_pairs(pos: np.ndarray, neg: np.ndarray, count: int, rng: np.random.Generator):
    """Draw ``count`` pairs, half positive and half negative where both exist.

    pos: (Np, 2, 3), neg: (Nn, 2, 3). A class with fewer pairs than its share
    is drawn with replacement; a scene with one class gives all from it.
    Returns pairs (count, 2, 3) float32 and labels (count,) float32 (1 = positive).
    """
    n_pos = count // 2 if len(neg) else count
    n_pos = n_pos if len(pos) else 0
    parts, labels = [], []
    for source, n, label in ((pos, n_pos, 1.0), (neg, count - n_pos, 0.0)):
        if n:
            idx = rng.choice(len(source), size=n, replace=len(source) < n)
            parts.append(source[idx])
            labels.append(np.full(n, label, dtype=np.float32))
    return np.concatenate(parts).astype(np.float32), np.concatenate(labels)


def draw_pairs(pos: np.ndarray, neg: np.ndarray, count: int, natural_fraction: float, rng: np.random.Generator):
    """``count`` pairs: ``round(natural_fraction * count)`` drawn uniformly from all pairs (the data's own
    class balance), the rest by :func:`balanced_pairs`. Shapes as :func:`balanced_pairs`."""
    n_nat = int(round(natural_fraction * count))
    if n_nat == 0:
        return balanced_pairs(pos, neg, count, rng)
    everything = np.concatenate([pos, neg])
    idx = rng.choice(len(everything), size=n_nat, replace=len(everything) < n_nat)
    pairs, labels = everything[idx].astype(np.float32), (idx < len(pos)).astype(np.float32)
    if n_nat == count:
        return pairs, labels
    bal_pairs, bal_labels = balanced_pairs(pos, neg, count - n_nat, rng)
    return np.concatenate([bal_pairs, pairs]), np.concatenate([bal_labels, labels])


class SceneVolumes(Dataset):
    """Samples ``{"tsdf": (1, nx, ny, nz), "pairs": (P, 2, 3), "labels": (P,), "index": ()}``,
    ``"targets": (P,)`` with ``graded`` > 0 and ``"quality": (P,)`` with ``quality`` (training draws
    only), and ``"hand_fit": (P, 3)`` when the
    attribute ``hand_fit`` holds a :class:`cpn_train.hand_fit.HandFit` (computed on the volume as
    augmented, on the scene's grid).

    files: scene files; pairs_per_volume: P, or None for every labelled pair
    of the volume (P varies: load with batch size 1); otherwise drawn by :func:`draw_pairs` with
    ``natural_fraction``; augment: random turns (square xy
    grid) and flips; seed: see the module docstring; shape: (nx, ny, nz) every
    volume must have, if given; graded: ``train.graded_positives`` (> 0: the
    targets are the labels with each positive's 1 replaced by its
    :func:`cpn_train.pair_quality.clean_pair_quality` to this power; smooth:
    the detector's (kernel, sigma2) for it); quality: also give every drawn pair's
    :func:`cpn_train.pair_quality.clean_pair_quality`, the target of the quality head
    (``train.quality_loss``). Missing or corrupt files raise InputError
    naming the file when the dataset is built.
    """

    def __init__(self, files: list[Path], pairs_per_volume: int | None, augment: bool = False, seed: int = 0,
                 shape: tuple[int, int, int] | None = None, natural_fraction: float = 0.0, graded: float = 0.0,
                 smooth: tuple[int, float] = (3, 0.7), quality: bool = False):
        self.files = [Path(f) for f in files]
        self.shape = tuple(shape) if shape is not None else None
        self.items = [(f, n) for f in self.files for n in scene_volume_keys(f)]
        self.pairs_per_volume = pairs_per_volume
        self.natural_fraction = natural_fraction
        self.augment = augment
        self.graded, self.smooth, self.quality = graded, smooth, quality
        self.seed = seed
        self.epoch = 0
        self.hand_fit = None  # a HandFit, for a model with the hand-fit input

    def set_epoch(self, epoch: int) -> None:
        """Pairs and augmentation of epoch ``epoch`` (call before iterating)."""
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, idx: int) -> dict:
        path, n = self.items[idx]
        training = self.pairs_per_volume is not None
        graded, quality = training and self.graded > 0, training and self.quality
        try:
            volume, pos, neg, grid = read_scene_volume(path, n)
            clean = read_clean_tsdf(path) if graded or quality else None
        except OSError as exc:
            raise InputError(f"{path}: corrupt scene file, cannot read tsdf/{n} or tsdf_clean ({exc})") from None
        if self.shape is not None and volume.shape != self.shape:
            raise InputError(f"{path}: tsdf/{n} has shape {list(volume.shape)}, expected {list(self.shape)} "
                             "like the other scenes")
        if len(pos) + len(neg) == 0:
            raise InputError(f"{path}: scene has no contact pairs")
        if not (np.isfinite(volume).all() and np.isfinite(pos).all() and np.isfinite(neg).all()):
            raise InputError(f"{path}: tsdf/{n} or its contact pairs hold NaN or inf")
        for pairs in (pos, neg):  # continuous voxel coordinates: a contact lies in the grid, at most a voxel out
            if len(pairs) and ((pairs < -1).any() or (pairs > np.asarray(volume.shape, dtype=np.float32)).any()):
                raise InputError(f"{path}: contact pairs of tsdf/{n} lie outside its {list(volume.shape)} grid")
        rng = np.random.default_rng([self.seed, self.epoch, idx])
        if self.pairs_per_volume is None:  # every labelled pair (validation at the data's class balance)
            pairs = np.concatenate([pos, neg]).astype(np.float32)
            labels = np.r_[np.ones(len(pos)), np.zeros(len(neg))].astype(np.float32)
        else:
            pairs, labels = draw_pairs(pos, neg, self.pairs_per_volume, self.natural_fraction, rng)
        targets = clean_quality = None
        if quality:  # before augmenting (the quality keeps), as the graded targets
            clean_quality = clean_pair_quality(clean, pairs, *self.smooth)
        if graded:
            positive = labels > 0.5
            targets = labels.copy()
            q = clean_quality[positive] if quality else clean_pair_quality(clean, pairs[positive], *self.smooth)
            targets[positive] = q ** self.graded
        if self.augment:
            square = volume.shape[0] == volume.shape[1]
            turns = int(rng.integers(4)) if square else 0
            flip_x, flip_y = (bool(b) for b in rng.integers(2, size=2))
            volume, pairs = augment(volume, pairs, turns, flip_x, flip_y)
        out = {"tsdf": torch.from_numpy(volume)[None], "pairs": torch.from_numpy(pairs),
               "labels": torch.from_numpy(labels), "index": idx}
        if targets is not None:
            out["targets"] = torch.from_numpy(targets)
        if clean_quality is not None:
            out["quality"] = torch.from_numpy(clean_quality)
        if self.hand_fit is not None:  # turns about z and x/y flips keep the table where it is
            g = Grid(tuple(float(v) for v in grid["origin"]), tuple(volume.shape), grid["voxel_size"])
            out["hand_fit"] = self.hand_fit(out["tsdf"][0], g, out["pairs"])
        return out
