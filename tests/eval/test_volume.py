"""cpn_eval.volume: the detector's input and its trilinear sampler."""
import numpy as np
import pytest
import torch

from cpn_data.errors import InputError
from cpn_data.grid import Grid, trilinear
from cpn_eval.volume import Sampler, Volume


def test_sampler_matches_trilinear_inside_and_is_unknown_outside():
    rng = np.random.default_rng(0)
    vol = rng.uniform(-1, 1, size=(6, 5, 4)).astype(np.float32)
    u = rng.uniform([0, 0, 0], [5, 4, 3], size=(200, 3))
    got = Sampler(torch.from_numpy(vol))(torch.from_numpy(u).float()).numpy()
    np.testing.assert_allclose(got, trilinear(vol, u), atol=1e-5)
    # voxel centres exactly, and -1 well outside
    idx = np.array([[0, 0, 0], [5, 4, 3], [2, 1, 3]])
    np.testing.assert_allclose(Sampler(torch.from_numpy(vol))(torch.from_numpy(idx).float()).numpy(),
                               vol[tuple(idx.T)], atol=1e-6)
    far = torch.tensor([[-3.0, 1, 1], [1, 1, 9.0]])
    np.testing.assert_allclose(Sampler(torch.from_numpy(vol))(far).numpy(), -1.0)


def test_gradient_of_a_linear_field():
    x = np.arange(8, dtype=np.float32)
    vol = np.broadcast_to(0.1 * x[:, None, None] - 0.2 * x[None, None, :4], (8, 8, 4)).copy()
    g = Sampler(torch.from_numpy(vol)).gradient(torch.tensor([[3.3, 4.0, 1.5]]))
    np.testing.assert_allclose(g.numpy()[0], [0.1, 0.0, -0.2], atol=1e-5)


def test_volume_checks_shapes():
    grid = Grid((0.0, 0.0, 0.0), (4, 4, 4), 0.01)
    Volume(np.zeros((4, 4, 4), np.float32), grid, 0.02)
    with pytest.raises(InputError, match="does not match"):
        Volume(np.zeros((4, 4, 5), np.float32), grid, 0.02)
    with pytest.raises(InputError, match="NaN"):
        Volume(np.full((4, 4, 4), np.nan, np.float32), grid, 0.02).tensor()
    v = Volume.from_arrays(np.zeros((4, 4, 4)), np.array([1.0, 2.0, 3.0]), 0.01, 0.02)
    assert v.grid.origin == (1.0, 2.0, 3.0) and v.tensor().dtype == torch.float32


def test_from_a_fusion_volume():
    from cpn_data.tsdf import TSDFVolume

    fusion = TSDFVolume((0.0, 0.0, -0.01), (8, 6, 4), 0.01, 0.02)
    v = Volume.from_tsdf(fusion)
    assert v.grid == fusion.grid and v.truncation == 0.02
    assert torch.equal(v.tensor(), torch.full((8, 6, 4), -1.0))  # nothing fused yet: all unknown


def test_weights_travel_with_the_volume():
    from cpn_data.tsdf import TSDFVolume

    fusion = TSDFVolume((0.0, 0.0, 0.0), (4, 5, 6), 0.01, 0.02)
    vol = Volume.from_tsdf(fusion)
    assert vol.weights.shape == (4, 5, 6) and float(vol.weights_tensor("cpu").max()) == 0.0  # nothing fused yet
    assert Volume.from_arrays(np.zeros((4, 5, 6)), (0, 0, 0), 0.01, 0.02).weights_tensor("cpu") is None
    with pytest.raises(InputError, match="weights shape"):
        Volume.from_arrays(np.zeros((4, 5, 6)), (0, 0, 0), 0.01, 0.02, weights=np.zeros((4, 5, 5)))
