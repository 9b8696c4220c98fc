"""cpn_train/symmetry.py: the 8 symmetries move volume and pairs together; averaged scores are invariant."""
import itertools

import numpy as np
import pytest
import torch

from cpn_data.grid import trilinear
from cpn_train.model import CPN
from cpn_train.symmetry import SYMMETRIES, augment, augment_batch, symmetric_scores

from tests.train.train_fixtures import SHAPE, TINY_MODEL, make_scene


def test_augmentation_moves_volume_and_pairs_together():
    rng = np.random.default_rng(3)
    sc = make_scene(rng, shape=(16, 16, 10))
    volume = sc.tsdf_clean + rng.normal(0, 0.1, sc.tsdf_clean.shape).astype(np.float32)  # no symmetry
    u = rng.uniform(0, [15, 15, 9], size=(40, 2, 3)).astype(np.float32)
    before = trilinear(volume, u.reshape(-1, 3))
    results = set()
    for turns, fx, fy in itertools.product(range(4), (False, True), (False, True)):
        v2, u2 = augment(volume, u, turns, fx, fy)
        assert v2.shape == volume.shape and v2.flags.c_contiguous and u2.shape == u.shape
        np.testing.assert_allclose(trilinear(v2, u2.reshape(-1, 3)), before, atol=1e-5)
        results.add(v2.tobytes())
        # torch tensors in, the same arrays out as tensors
        t2, w2 = augment(torch.from_numpy(volume), torch.from_numpy(u), turns, fx, fy)
        assert torch.equal(t2, torch.from_numpy(v2)) and torch.equal(w2, torch.from_numpy(u2))
    assert len(results) == 8  # the 8 symmetries of the square, each once
    assert len({augment(volume, u, t, fx, False)[0].tobytes() for t, fx in SYMMETRIES}) == 8  # mirrors of y not needed
    # known answer: one turn sends voxel (i, j, k) to (n - 1 - j, i, k)
    v2, u2 = augment(volume, np.array([[2.0, 7.0, 3.0]]), 1, False, False)
    np.testing.assert_array_equal(u2, [[8.0, 2.0, 3.0]])
    assert v2[8, 2, 3] == volume[2, 7, 3]
    _, u2 = augment(volume, np.array([[2.0, 7.0, 3.0]]), 0, True, True)
    np.testing.assert_array_equal(u2, [[13.0, 8.0, 3.0]])
    kept = u.copy()
    augment(volume, u, 1, True, True)
    np.testing.assert_array_equal(u, kept)  # the input pairs are not moved
    with pytest.raises(ValueError, match="square"):
        augment(np.zeros((4, 5, 3)), u, 1, False, False)


def _model_volume_pairs():
    torch.manual_seed(0)
    model = CPN(TINY_MODEL).eval()
    rng = np.random.default_rng(1)
    sc = make_scene(rng, shape=SHAPE)
    tsdf = torch.from_numpy(sc.tsdf_clean + rng.normal(0, 0.05, SHAPE).astype(np.float32))
    n = SHAPE[0]
    pairs = torch.from_numpy(rng.uniform(0, [n - 1, n - 1, SHAPE[2] - 1], size=(30, 2, 3)).astype(np.float32))
    return model, tsdf, pairs


def test_one_symmetry_is_the_plain_score_and_each_symmetry_its_own():
    model, tsdf, pairs = _model_volume_pairs()
    with torch.no_grad():
        plain = torch.sigmoid(model(tsdf[None, None], pairs[None]))[0]
    torch.testing.assert_close(symmetric_scores(model, tsdf, pairs, count=1), plain)
    # each symmetry's own scores: the second is the plain score of the scene turned once, pairs with it
    each = symmetric_scores(model, tsdf, pairs, count=4, each=True, chunk=7)
    t1, p1 = augment(tsdf, pairs, 1, False, False)
    with torch.no_grad():
        torch.testing.assert_close(each[1], torch.sigmoid(model(t1[None, None], p1[None]))[0])
    assert each.shape == (4, 30)
    torch.testing.assert_close(each[0], plain)
    torch.testing.assert_close(each.mean(0), symmetric_scores(model, tsdf, pairs, count=4))
    with pytest.raises(ValueError, match="count"):
        symmetric_scores(model, tsdf, pairs, count=3)


def test_the_average_over_a_group_is_invariant_under_it():
    """A turned or mirrored scene scores its moved pairs as the scene scores its own, once averaged over the
    symmetries; a single network pass does not (an untrained network is far from invariant)."""
    model, tsdf, pairs = _model_volume_pairs()
    scores = {c: symmetric_scores(model, tsdf, pairs, count=c) for c in (1, 4, 8)}
    for turns, flip_x in [(1, False), (3, False), (2, True)]:
        t2, p2 = augment(tsdf, pairs, turns, flip_x, False)
        moved = {c: symmetric_scores(model, t2, p2, count=c) for c in (1, 4, 8)}
        torch.testing.assert_close(moved[8], scores[8], rtol=0, atol=1e-5)
        assert (moved[1] - scores[1]).abs().max() > 1e-3
        if not flip_x:  # the 4 turns are a group of their own; the mirrors are not in it
            torch.testing.assert_close(moved[4], scores[4], rtol=0, atol=1e-5)
        else:
            assert (moved[4] - scores[4]).abs().max() > 1e-4


def test_augment_batch_moves_each_sample_by_its_own_symmetry():
    model, tsdf, pairs = _model_volume_pairs()
    batch = torch.stack([tsdf, -tsdf, tsdf.flip(2)])[:, None]  # (3, 1, nx, ny, nz): three different volumes
    many = torch.stack([pairs, pairs + 0.5, pairs.flip(1)])  # (3, P, 2, 3)
    which = torch.tensor([0, 5, 3])
    moved, moved_pairs = augment_batch(batch, many, which)
    assert moved.shape == batch.shape and moved_pairs.shape == many.shape
    for b, s in enumerate(which.tolist()):
        v, u = augment(batch[b, 0], many[b], *SYMMETRIES[s], False)
        assert torch.equal(moved[b, 0], v) and torch.equal(moved_pairs[b], u)
    assert torch.equal(moved[0], batch[0]) and not torch.equal(moved[1], batch[1])
