"""cpn_train/dataset.py: scene discovery, split, balanced pairs, samples, bad files."""

import numpy as np
import pytest
import torch

from cpn_data.errors import InputError
from cpn_data.grid import trilinear
from cpn_data.store import read_scene, read_scene_volume, scene_volume_keys
from cpn_train.dataset import SceneVolumes, balanced_pairs, draw_pairs, scene_files, split_scenes

from tests.train.train_fixtures import SHAPE, make_scene, write_scenes


def test_scene_files_accepts_the_output_folder_or_its_scenes_folder(scenes, tmp_path):
    files = scene_files(scenes)
    assert [f.name for f in files] == [f"scene_{k:03d}.h5" for k in range(4)]
    assert scene_files(scenes / "scenes") == files
    with pytest.raises(InputError, match="no scene files"):
        scene_files(tmp_path)
    with pytest.raises(InputError, match="missing_dir: data folder not found"):
        scene_files(tmp_path / "missing_dir")


def test_scene_files_joins_several_folders(scenes, tmp_path):
    other = tmp_path / "other"
    write_scenes(other, 2)
    files = scene_files([scenes, other])
    assert len(files) == 6 and files[:4] == scene_files(scenes) and files[4:] == scene_files(other)
    # the same file names in two folders are two scenes, split apart deterministically
    train, val = split_scenes(files, 0.5)
    assert len(val) == 3 and set(train).isdisjoint(val) and set(train) | set(val) == set(files)
    assert split_scenes(list(reversed(files)), 0.5) == (train, val)
    with pytest.raises(InputError, match="missing: data folder not found"):
        scene_files([scenes, tmp_path / "missing"])
    assert scene_files([scenes, scenes / "scenes", scenes]) == scene_files(scenes)  # each file once


def test_split_is_by_scene_deterministic_and_disjoint(tmp_path):
    files = [tmp_path / f"s{k:03d}.h5" for k in range(20)]
    train, val = split_scenes(files, 0.2)
    assert len(val) == 4 and len(train) == 16
    assert set(train).isdisjoint(val) and set(train) | set(val) == set(files)
    assert split_scenes(list(reversed(files)), 0.2) == (train, val)
    # adding scenes keeps most of the old validation scenes there
    _, val_more = split_scenes(files + [tmp_path / f"t{k}.h5" for k in range(5)], 0.2)
    assert len(set(val) & set(val_more)) >= 3
    assert split_scenes(files[:3], 0.1)[1] != []  # at least one held out
    assert split_scenes(files[:1], 0.1) == (files[:1], [])
    assert split_scenes(files, 0.0) == (sorted(files), [])


def test_balanced_pairs():
    rng = np.random.default_rng(0)
    pos = np.zeros((5, 2, 3), np.float32) + 1
    neg = np.zeros((100, 2, 3), np.float32)
    pairs, labels = balanced_pairs(pos, neg, 32, rng)
    assert pairs.shape == (32, 2, 3) and labels.shape == (32,)
    assert labels.sum() == 16 and np.all(pairs[labels == 1] == 1) and np.all(pairs[labels == 0] == 0)
    pairs, labels = balanced_pairs(pos[:0], neg, 32, rng)  # negatives only
    assert labels.sum() == 0 and len(pairs) == 32
    pairs, labels = balanced_pairs(pos, neg[:0], 31, rng)  # positives only
    assert labels.sum() == 31
    _, labels = balanced_pairs(pos, neg, 7, rng)
    assert labels.sum() == 3


def test_draw_pairs_mixes_natural_and_balanced_draws():
    pos = np.ones((10, 2, 3), np.float32)
    neg = np.zeros((990, 2, 3), np.float32)  # 1 % positive
    rng = np.random.default_rng(0)
    pairs, labels = draw_pairs(pos, neg, 1000, 0.0, rng)  # 0: the balanced draw
    assert labels.sum() == 500
    shares = [draw_pairs(pos, neg, 1000, 1.0, np.random.default_rng(k))[1].mean() for k in range(20)]
    assert 0.005 < np.mean(shares) < 0.015  # 1: the data's own balance
    pairs, labels = draw_pairs(pos, neg, 1000, 0.5, rng)  # half and half: about 250 + 5 positives
    assert pairs.shape == (1000, 2, 3) and 250 <= labels.sum() <= 275
    assert np.all(pairs[labels == 1] == 1) and np.all(pairs[labels == 0] == 0)  # labels follow the pairs


def test_every_pair_when_pairs_per_volume_is_none(scenes):
    files = scene_files(scenes)
    ds = SceneVolumes(files[:1], None)
    n = scene_volume_keys(files[0])[-1]
    _, pos, neg, _ = read_scene_volume(files[0], n)
    s = ds[len(ds) - 1]
    assert s["pairs"].shape == (len(pos) + len(neg), 2, 3) and int(s["labels"].sum()) == len(pos)


def test_samples_are_deterministic_per_epoch_and_hold_the_scene(scenes):
    files = scene_files(scenes)
    ds = SceneVolumes(files, 16, augment=True, seed=5, shape=SHAPE)
    assert len(ds) == 8  # four scenes with two volumes each
    s = ds[3]
    assert s["tsdf"].shape == (1, *SHAPE) and s["tsdf"].dtype == torch.float32
    assert s["pairs"].shape == (16, 2, 3) and s["labels"].tolist() == [1.0] * 8 + [0.0] * 8
    again = SceneVolumes(files, 16, augment=True, seed=5)[3]
    assert all(torch.equal(s[k], again[k]) for k in ("tsdf", "pairs", "labels"))
    ds.set_epoch(1)
    assert not torch.equal(ds[3]["pairs"], s["pairs"])
    # without augmentation, a sample's pairs are the scene's own pairs
    sc = read_scene(files[1])
    plain = SceneVolumes(files, 16, augment=False)[2]  # scene 1, first volume
    np.testing.assert_array_equal(plain["tsdf"][0].numpy(), sc.tsdf[min(sc.tsdf)])
    stored = {tuple(p.ravel()) for p in np.concatenate([sc.pos, sc.neg])}
    assert all(tuple(p.ravel()) in stored for p in plain["pairs"].numpy())
    # contacts of positives lie on the surface of the clean TSDF, before and after augmentation
    for sample in (s, plain):
        on = sample["pairs"][sample["labels"] == 1].reshape(-1, 3).numpy()
        assert np.abs(trilinear(sample["tsdf"][0].numpy(), on)).max() < 0.3


def test_corrupt_or_missing_scene_file_names_it(tmp_path):
    good = write_scenes(tmp_path / "data", 1)[0]
    bad = tmp_path / "data" / "scenes" / "broken.h5"
    bad.write_bytes(b"not an hdf5 file at all" * 10)
    with pytest.raises(InputError, match="broken.h5: not a readable HDF5 scene file"):
        SceneVolumes(scene_files(tmp_path / "data"), 8)
    with pytest.raises(InputError, match="gone.h5: scene file not found"):
        SceneVolumes([good, tmp_path / "gone.h5"], 8)
    # a readable file whose volume has another grid
    other = write_scenes(tmp_path / "other", 1, shape=(20, 20, 12))[0]
    with pytest.raises(InputError, match=r"scene_000.h5: tsdf/2 has shape \[20, 20, 12\], expected"):
        SceneVolumes([other], 8, shape=SHAPE)[0]


def test_dataloader_workers_give_the_same_batches(scenes):
    from torch.utils.data import DataLoader

    ds = SceneVolumes(scene_files(scenes), 16, augment=True, seed=1)
    ds.set_epoch(3)  # the epoch reaches the worker processes
    one = list(DataLoader(ds, batch_size=3, num_workers=0))
    two = list(DataLoader(ds, batch_size=3, num_workers=2))
    assert len(one) == len(two) == 3
    for a, b in zip(one, two):
        assert all(torch.equal(a[k], b[k]) for k in ("tsdf", "pairs", "labels", "index"))


def test_each_volume_draws_the_pairs_of_its_own_view_count(tmp_path):
    """A scene with pairs/<n>: tsdf/<n> samples only those; an old-style scene falls back to pairs/pos|neg."""
    from dataclasses import replace

    from cpn_data.store import write_scene

    sc = make_scene(np.random.default_rng(7))
    few, many = sorted(sc.tsdf)
    per_view = replace(sc, pairs_by_views={few: (sc.pos[:3], sc.neg[:2]), many: (sc.pos, sc.neg)})
    write_scene(tmp_path / "scenes" / "new.h5", per_view)
    write_scene(tmp_path / "scenes" / "old.h5", sc)  # no pairs/<n>
    files = scene_files(tmp_path)
    ds = SceneVolumes(files, 64, augment=False)
    by_item = {(f.stem, n): ds[i] for i, (f, n) in enumerate(ds.items)}
    drawn = {tuple(p.ravel()) for p in by_item[("new", few)]["pairs"].numpy()}
    allowed = {tuple(p.ravel()) for p in np.concatenate([sc.pos[:3], sc.neg[:2]]).astype(np.float32)}
    assert drawn <= allowed and len(drawn) == 5  # all five pairs of tsdf/<few>, and nothing else
    assert by_item[("new", few)]["labels"].sum() == 32  # still balanced
    for key in (("new", many), ("old", few), ("old", many)):
        drawn = {tuple(p.ravel()) for p in by_item[key]["pairs"].numpy()}
        assert len(drawn) > 20 and drawn <= {tuple(p.ravel()) for p in np.concatenate([sc.pos, sc.neg])}
