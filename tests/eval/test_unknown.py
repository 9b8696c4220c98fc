"""cpn_eval.unknown: speckle, doubtful and occluded never-observed voxels."""
import numpy as np
import torch

from cpn_data.config import Config
from cpn_eval.unknown import box_sum, classify_unknown

D = Config().detect  # speckle_radius 1 (6^3 voxels), doubt_distance 0.015 (2 blocks of 2 voxels at 3 mm)


def test_box_sum_matches_brute_force():
    x = torch.as_tensor(np.random.default_rng(0).random((7, 6, 5)), dtype=torch.float32)
    got = box_sum(x, 2).numpy()
    a = x.numpy()
    want = np.zeros_like(a)
    for i, j, k in np.ndindex(a.shape):
        want[i, j, k] = a[max(0, i - 2):i + 3, max(0, j - 2):j + 3, max(0, k - 2):k + 3].sum()
    np.testing.assert_allclose(got, want, rtol=1e-5)
    np.testing.assert_allclose(box_sum(x, 0).numpy(), a)


def test_odd_grids_are_padded_to_whole_blocks():
    t = torch.ones((9, 7, 5))
    t[8, 6, 4] = -1.0  # a hole in the last, partial block
    u = classify_unknown(t, D, 0.003)
    assert u.speckle[8, 6, 4] and int(u.unknown.sum()) == 1
    t[:, :, :] = -1.0
    t[0, 0, 0] = 1.0
    assert not classify_unknown(t, D, 0.003).speckle.any()  # a lone free voxel in unknown space: no speckle


def _scene():
    """(48, 40, 40) free space; a solid body (band and unknown core) at one end; one speckle voxel; a blob."""
    t = np.ones((48, 40, 40), np.float32)
    t[:16] = -1.0  # the body's unknown core: x < 16
    t[16:18] = -0.5  # its observed surface band
    t[18:20] = 0.5
    t[40, 21, 21] = -1.0  # a missing-pixel hole in free space
    t[28:36, 2:10, 26:34] = -1.0  # an 8^3 unknown blob in free space, away from the body
    return torch.as_tensor(t)


def test_speckle_doubtful_and_occluded():
    u = classify_unknown(_scene(), D, 0.003)
    assert u.speckle[40, 21, 21] and not u.doubtful[40, 21, 21]
    assert not u.speckle[5, 20, 20] and u.doubtful[5, 20, 20]  # core, 11 voxels (33 mm) behind the band
    assert not u.speckle[15, 20, 20] and not u.doubtful[15, 20, 20]  # right behind the band: occluded
    assert u.unknown[15, 20, 20] and u.unknown.sum() == 16 * 40 * 40 + 1 + 512
    assert not u.speckle[31, 5, 29] and u.doubtful[31, 5, 29]  # the middle of a blob is not speckle ...
    assert u.speckle[28, 2, 26]  # ... its corners are
    assert u.cleaned[40, 21, 21] == 1.0 and u.cleaned[5, 20, 20] == -1.0  # speckle reads as free
    assert (u.cleaned[~u.speckle] == _scene()[~u.speckle]).all()
    masks = classify_unknown(_scene(), D, 0.003, fill=False)  # the masks alone, as the hand fit takes them
    assert masks.cleaned is None
    assert all(torch.equal(a, b) for a, b in zip(masks[:3], u[:3]))


def test_weights_decide_what_is_unknown():
    t = _scene()
    w = torch.ones_like(t)
    w[40, 21, 21] = 0.0
    u = classify_unknown(t, D, 0.003, weights=w)
    assert int(u.unknown.sum()) == 1 and u.speckle[40, 21, 21]  # the core counts as observed inside
