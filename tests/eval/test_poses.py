"""cpn_eval.poses: approaches over the reachable arc, and the grasp-depth rule."""
import numpy as np
import pytest
import torch

from cpn_data.geometry import approach_basis, normalize
from cpn_eval.collision import HandPoints
from cpn_eval.poses import DepthRule, approach_arc


def _down(R_z):
    """(3, 3) TCP rotation with approach R_z and a level closing axis along world y."""
    z = np.asarray(R_z, float)
    y = np.array([0.0, 1.0, 0.0])
    return np.stack([np.cross(y, z), y, z], axis=1)


@pytest.mark.parametrize("max_z", [0.0, 0.3, -0.2])
def test_arc_spans_the_reachable_half_only(max_z):
    g = torch.as_tensor(normalize(np.random.default_rng(0).normal(size=(50, 3))))
    z = approach_arc(g, 32, max_z).numpy()
    assert z.shape == (50, 32, 3)
    np.testing.assert_allclose(np.linalg.norm(z, axis=-1), 1.0, atol=1e-9)
    np.testing.assert_allclose(np.einsum("nai,ni->na", z, g.numpy()), 0.0, atol=1e-9)  # orthogonal to g
    assert (z[..., 2] <= max_z + 1e-9).all()
    e1, _ = approach_basis(g.numpy())
    np.testing.assert_allclose(z[:, 16], e1, atol=1e-9)  # straight down (t = 0) is one of them
    if max_z == 0.0:  # the arc is a half circle: its first vector is level
        np.testing.assert_allclose(z[:, 0, 2], 0.0, atol=1e-9)
        assert (np.einsum("nai,nbi->nab", z, z) > -1 + 1e-6).all()  # no two opposite vectors


def test_vertical_grasp_vector_keeps_the_whole_level_circle():
    z = approach_arc(torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64), 8, 0.0).numpy()[0]
    np.testing.assert_allclose(z[:, 2], 0.0, atol=1e-12)
    angles = np.sort(np.arctan2(z[:, 1], z[:, 0]))
    np.testing.assert_allclose(np.diff(angles), np.pi / 4, atol=1e-9)


@pytest.fixture(scope="module")
def rule():
    return DepthRule(HandPoints(0.005), table_clearance=0.002, pad_margin=0.002)


def test_depth_lifts_the_fingertips_to_the_clearance(rule):
    hand = HandPoints(0.005)
    tip = float(hand.left[:, 2].max())  # fingertips' reach past the TCP
    assert 0.008 < tip < 0.01
    assert rule.max_depth == pytest.approx(tip - 0.002)
    R = torch.as_tensor(_down([0.0, 0.0, -1.0]))[None].repeat(3, 1, 1)
    centre = torch.tensor([[0.1, 0.1, 0.006], [0.1, 0.1, 0.05], [0.1, 0.1, 0.001]], dtype=torch.float64)
    opening = torch.full((3,), 0.03, dtype=torch.float64)
    depth, ok = rule(R, centre, opening)
    np.testing.assert_allclose(depth[0], 0.002 - (0.006 - tip), atol=1e-9)  # known answer
    assert depth[1] == 0.0  # high enough already
    assert depth[2] == pytest.approx(rule.max_depth) and not ok[2]  # the tips would still be in the table
    assert ok[:2].all()
    lowest = rule.lowest(R, centre - depth[:, None] * R[:, :, 2], opening)
    np.testing.assert_allclose(lowest[0], 0.002, atol=1e-9)
    pts = hand.at_opening(0.03).astype(np.float64) @ R[0].numpy().T + centre[1].numpy()
    assert float(rule.lowest(R[1:2], centre[1:2], opening[1:2])) == pytest.approx(pts[:, 2].min())


def test_a_level_approach_gets_no_depth(rule):
    R = torch.as_tensor(_down([1.0, 0.0, 0.0]))[None]
    depth, ok = rule(R, torch.tensor([[0.1, 0.1, 0.004]], dtype=torch.float64), torch.tensor([0.03]).double())
    assert depth[0] == 0.0 and not ok[0]  # moving back along a level approach lifts nothing
