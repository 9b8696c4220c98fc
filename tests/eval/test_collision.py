"""cpn_eval.collision: hand points in occupied voxels."""
import numpy as np
import torch

from cpn_data.gripper import PALM, collision_points, part_bounds
from cpn_eval.collision import HandPoints, OccupancyLookup, count_occupied
from tests.eval.synthetic import cube_on_table, grid_for, tsdf_volume

GRID = grid_for((64, 64, 48))


def _pose(position, approach=(0.0, 0.0, -1.0), closing=(0.0, 1.0, 0.0)) -> torch.Tensor:
    z, y = np.asarray(approach, float), np.asarray(closing, float)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = np.cross(y, z), y, z, position
    return torch.tensor(T[None], dtype=torch.float32)


def test_points_at_any_opening_match_the_gripper_module():
    hand = HandPoints(0.005)
    for opening in (0.0, 0.031, 0.08):
        want = np.unique(collision_points(opening, 0.005).round(5), axis=0)
        got = np.unique(hand.at_opening(opening).round(5), axis=0)
        np.testing.assert_allclose(got, want, atol=2e-5)
    assert len(hand) == len(collision_points(0.08, 0.005))


def _count(vol, T, opening):
    lookup = OccupancyLookup(vol.tensor(), vol.grid)
    return int(count_occupied(lookup, HandPoints(0.005), T, torch.tensor([opening]))[0])


def test_free_space_table_and_object():
    table = tsdf_volume([], GRID)
    assert _count(table, _pose((0.096, 0.096, 0.05)), 0.06) == 0
    assert _count(table, _pose((0.096, 0.096, 0.0)), 0.06) > 20  # fingertips 8.8 mm into the table
    cube = cube_on_table(0.04, GRID, (0.096, 0.096))
    assert _count(cube, _pose((0.096, 0.096, 0.02)), 0.06) == 0  # open around it, from above
    assert _count(cube, _pose((0.096, 0.096, 0.02)), 0.03) > 20  # fingers inside the cube
    # from the side, the palm would go through the table
    assert _count(cube, _pose((0.06, 0.096, 0.02), approach=(1.0, 0.0, 0.0)), 0.06) > 20


def test_points_outside_the_grid_are_free_above_the_table_only():
    table = tsdf_volume([], GRID)
    lookup = OccupancyLookup(table.tensor(), table.grid)
    pts = torch.tensor([[-0.5, 0.1, 0.05], [0.1, 0.1, 1.0], [-0.5, 0.1, -0.001], [0.1, 0.1, -0.001]])
    assert lookup(pts).tolist() == [False, False, True, True]


def test_palm_skipped_above_the_limit():
    cube = cube_on_table(0.04, GRID, (0.096, 0.096))
    lookup = OccupancyLookup(cube.tensor(), cube.grid)
    T = _pose((0.096, 0.096, 0.02))
    full = count_occupied(lookup, HandPoints(0.005), T, torch.tensor([0.02]))
    part = count_occupied(lookup, HandPoints(0.005), T, torch.tensor([0.02]), limit=0)
    assert 0 < part <= full
    palm = part_bounds(0.02)[PALM]
    assert palm[1, 2] < 0  # the palm sits behind the TCP
