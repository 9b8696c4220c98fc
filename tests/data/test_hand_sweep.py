"""cpn_data.hand_sweep: all approach angles at once against a brute-force point-in-box test."""
import numpy as np
import pytest

from cpn_data import gripper
from cpn_data.geometry import approach_basis, grasp_frames, invert_transform, normalize, transform_points
from cpn_data.hand_sweep import PHI_BINS_PER_ANGLE, HandSweep

K = 64



def _pair_frames(rng, n):
    c = rng.uniform(0.1, 0.3, size=(n, 3))
    g = normalize(rng.normal(size=(n, 3)))
    e1, e2 = approach_basis(g)
    return c, g, e1, e2


def _brute_force(c, g, e1, e2, openings, points, margin, depth=0.0):
    t = 2 * np.pi * np.arange(K) / K
    hit = np.zeros((len(c), K), dtype=bool)
    for m in range(len(c)):
        boxes = gripper.hand_boxes(openings[m])
        boxes[:, 0] -= margin
        boxes[:, 1] += margin
        z = np.cos(t)[:, None] * e1[m] + np.sin(t)[:, None] * e2[m]
        back = c[m:m + 1] - depth * z  # (K, 3) the TCP moved back along each approach
        frames = grasp_frames(back - 0.01 * g[m], back + 0.01 * g[m], z)
        for k in range(K):
            hit[m, k] = gripper.points_in_boxes(transform_points(invert_transform(frames[k]), points), boxes).any()
    return hit


@pytest.mark.parametrize("margin,depth", [(0.0, 0.0), (0.003, 0.0), (0.003, 0.006)])
def test_hand_sweep_is_conservative_and_close_to_the_exact_box_test(margin, depth):
    rng = np.random.default_rng(0)
    c, g, e1, e2 = _pair_frames(rng, 25)
    openings = rng.uniform(0.02, gripper.MAX_WIDTH, size=25)
    points = rng.uniform(0.0, 0.4, size=(60, 3))
    sweep = HandSweep(K, margin, depth).collisions(c, g, e1, e2, openings, points)
    exact = _brute_force(c, g, e1, e2, openings, points, margin, depth)
    if depth:  # a deeper hand is another hand: some angles change
        assert (exact != _brute_force(c, g, e1, e2, openings, points, margin)).sum() > 5
    assert 0.2 < exact.mean() < 0.9
    assert not (exact & ~sweep).any()  # never misses a collision
    assert (sweep & ~exact).sum() <= 0.04 * exact.sum()  # and adds few (bins are 1 mm; 28 boxes have more edge)


def test_hand_sweep_known_point_and_owner_exclusion():
    c, g = np.array([[0.2, 0.2, 0.1]]), np.array([[1.0, 0.0, 0.0]])
    e1, e2 = approach_basis(g)  # e1 = -z: angle 0 approaches straight down
    np.testing.assert_allclose(e1[0], [0, 0, -1], atol=1e-12)
    palm = c + np.array([0.0, 0.0, 0.08])  # 8 cm above the TCP: inside the palm when approaching downwards
    hit = HandSweep(K, 0.0).collisions(c, g, e1, e2, np.array([0.05]), palm)[0]
    assert hit[0] and not hit[K // 2]  # from below, the point is 8 cm in front of the fingertips
    assert hit.sum() < K // 4
    none = HandSweep(K, 0.0).collisions(c, g, e1, e2, np.array([0.05]), palm, pair_owner=[3], point_owner=[3])
    assert not none.any()


def test_hand_sweep_agrees_with_brute_force_just_below_angle_zero():
    """One point per pair, at a polar angle just below 0 in the pair frame: the angle bin must wrap round to the last."""
    rng = np.random.default_rng(5)
    n, opening = 4000, 0.05
    centres = np.stack(np.meshgrid(np.arange(20), np.arange(20), np.arange(10), indexing="ij"), -1).reshape(-1, 3)
    centres = centres[:n] * 1.0  # 1 m apart: each pair sees its own point only
    g = normalize(rng.normal(size=(n, 3)))
    e1, e2 = approach_basis(g)
    dphi = 2 * np.pi / (PHI_BINS_PER_ANGLE * K)
    phi = -rng.uniform(0.0, dphi, size=n)
    rho, y = rng.uniform(0.0, 0.135, size=n), rng.uniform(-0.105, 0.105, size=n)
    points = centres + y[:, None] * g + rho[:, None] * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2)
    sweep = HandSweep(K, 0.0).collisions(centres, g, e1, e2, np.full(n, opening), points)
    t = 2 * np.pi * np.arange(K) / K
    z = np.cos(t)[None, :, None] * e1[:, None] + np.sin(t)[None, :, None] * e2[:, None]  # (n, K, 3) approaches
    c = np.repeat(centres, K, axis=0)
    frames = grasp_frames(c - 0.01 * np.repeat(g, K, 0), c + 0.01 * np.repeat(g, K, 0), z.reshape(-1, 3))
    local = np.einsum("mji,mj->mi", frames[:, :3, :3], np.repeat(points, K, 0) - frames[:, :3, 3])
    exact = gripper.points_in_boxes(local, gripper.hand_boxes(opening)).reshape(n, K)
    assert exact.sum() > 10_000  # the points hit the hand at many angles
    assert not (exact & ~sweep).any()  # and none of those collisions is missed
    assert (sweep & ~exact).sum() <= 0.07 * exact.sum()  # single points: the ~1 mm bin rim is seen, not hidden
