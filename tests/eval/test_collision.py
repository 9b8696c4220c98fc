"""cpn_eval.collision: hand points in occupied voxels."""
import numpy as np
import torch

from cpn_data.gripper import PALM, collision_points, part_bounds
from cpn_data.gripper import MAX_WIDTH
from cpn_eval.collision import (BLOCKED, DOUBTFUL, NEAR, HandPoints, Obstacles, OccupancyLookup, count_hand_points,
                                 count_near_levels, count_occupied, grow_blocked)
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


def _box(centre, half, yaw=0.0, pitch=0.0):
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = Rz @ Ry, centre
    return T, np.asarray(half, float)


def test_obstacle_points_inside_a_turned_box():
    obs = Obstacles([_box((0.1, 0.1, 0.05), (0.05, 0.01, 0.02), yaw=np.pi / 2)])  # long along world y
    pts = torch.tensor([[[0.1, 0.1, 0.05], [0.1, 0.14, 0.05], [0.115, 0.1, 0.05], [0.1, 0.16, 0.05]]])
    assert obs.count(pts).tolist() == [2]


def test_separating_axis_test_agrees_with_dense_points():
    rng = np.random.default_rng(1)
    obs = Obstacles([_box((0.0, 0.0, 0.0), (0.1, 0.005, 0.05), yaw=0.4, pitch=0.3)])
    half = torch.tensor([0.01, 0.03, 0.02])
    R = torch.as_tensor(np.stack([np.linalg.qr(rng.normal(size=(3, 3)))[0] for _ in range(300)]), dtype=torch.float32)
    R[torch.det(R) < 0, :, 0] *= -1
    centre = torch.as_tensor(rng.uniform(-0.06, 0.06, size=(300, 3)), dtype=torch.float32)
    hit = obs.overlap(R, centre, half)
    grid = torch.stack(torch.meshgrid(*[torch.linspace(-1, 1, 9)] * 3, indexing="ij"), -1).reshape(-1, 3) * half
    inside = obs.count(centre[:, None] + grid @ R.transpose(1, 2)) > 0
    assert (hit | ~inside).all()  # every box with a point inside overlaps
    assert 20 < int(hit.sum()) < 280 and int((hit & ~inside).sum()) < 0.3 * int(hit.sum())


def test_obstacles_block_hand_points():
    table = tsdf_volume([], GRID)
    T = _pose((0.096, 0.096, 0.05))
    wall = _box((0.096 + 0.06, 0.096, 0.05), (0.1, 0.005, 0.05), yaw=np.pi / 2)  # plane x = 0.156, across y
    free = OccupancyLookup(table.tensor(), table.grid)
    walled = OccupancyLookup(table.tensor(), table.grid, obstacles=Obstacles([wall]))
    hand = HandPoints(0.005)
    assert count_hand_points(free, hand, T, torch.tensor([0.06]))[0].item() == 0
    assert count_hand_points(walled, hand, T, torch.tensor([0.06]))[0].item() == 0  # closing along y: clear
    turned = _pose((0.096, 0.096, 0.05), closing=(1.0, 0.0, 0.0))  # fingers along x: one reaches x = 0.16
    assert count_hand_points(walled, hand, turned, torch.tensor([0.06]))[0].item() == len(hand.palm) + len(hand.left)
    assert count_hand_points(walled, hand, turned, torch.tensor([0.06]), limit=0)[0].item() > 0


def test_grow_blocked_takes_the_ball_of_whole_voxel_offsets():
    blocked = torch.zeros((9, 9, 9), dtype=torch.bool)
    blocked[4, 4, 4] = True
    assert int(grow_blocked(blocked, 0.9).sum()) == 1  # under a voxel: unchanged
    assert int(grow_blocked(blocked, 1.0).sum()) == 7  # the 6 face neighbours
    grown = grow_blocked(blocked, 1.5)
    assert int(grown.sum()) == 19  # and the 12 edge neighbours, not the 8 corners (1.73 voxels)
    assert grown[5, 5, 4] and not grown[5, 5, 5] and not grown[6, 4, 4]
    assert int(grow_blocked(blocked, 2.0).sum()) == 33  # 19 + the 8 corners + the 6 two voxels out


def test_clearance_marks_points_near_surfaces_but_not_near_the_table():
    cube = cube_on_table(0.04, GRID, (0.096, 0.096))
    vs = GRID.voxel_size
    pts = torch.tensor([[0.096 + 0.02 + 0.002, 0.096, 0.02],  # 2 mm beside a side face, in the next voxel
                        [0.096 + 0.02 + 0.009, 0.096, 0.02],  # 9 mm beside it
                        [0.01, 0.01, 0.002],  # 2 mm above the table
                        [0.096, 0.096, 0.02]])  # inside the cube
    grown = OccupancyLookup(cube.tensor(), cube.grid, clearance=1.5 * vs)
    plain = OccupancyLookup(cube.tensor(), cube.grid)
    near, blocked = NEAR, BLOCKED
    cells = lambda look: look.cells((pts - look.origin) / vs).tolist()  # noqa: E731
    assert cells(grown) == [near, 0, 0, blocked]
    assert cells(plain) == [0, 0, 0, blocked]
    assert grown(pts).tolist() == [False, False, False, True]  # near is not blocked
    # a doubtful voxel within the clearance is near, a farther one stays doubtful
    t = torch.ones((8, 8, 8))
    t[2, 2, 2] = -1.0
    doubtful = torch.zeros((8, 8, 8), dtype=torch.bool)
    doubtful[3, 2, 2] = doubtful[6, 6, 6] = True
    look = OccupancyLookup(t, grid_for((8, 8, 8), origin=(0.0, 0.0, 0.0)), doubtful=doubtful, clearance=1.5 * vs)
    assert look.cells(torch.tensor([[3.5, 2.5, 2.5], [6.5, 6.5, 6.5], [4.5, 2.5, 2.5]])).tolist() == [near, DOUBTFUL, 0]


def test_hand_counts_split_blocked_near_and_doubtful():
    cube = cube_on_table(0.04, GRID, (0.096, 0.096))
    hand = HandPoints(0.005)
    look = OccupancyLookup(cube.tensor(), cube.grid, clearance=0.0045)
    wide, snug, inside = (torch.tensor([o]) for o in (0.06, 0.045, 0.03))
    T = _pose((0.096, 0.096, 0.02))
    c = count_hand_points(look, hand, T, wide)
    assert (c.blocked.item(), c.near.item(), c.doubtful.item()) == (0, 0, 0)  # fingers 10 mm off the faces
    c = count_hand_points(look, hand, T, snug)
    assert c.blocked.item() == 0 and c.near.item() > 0  # 2.5 mm off: near, not blocked
    assert count_hand_points(OccupancyLookup(cube.tensor(), cube.grid), hand, T, snug).near.item() == 0
    assert count_hand_points(look, hand, T, inside).blocked.item() > 20


def test_stages_split_every_hand_point_once_spread_over_the_hand():
    for spacing in (0.005, 0.015):
        hand = HandPoints(spacing)
        sizes = [sum(len(p) for p in stage) for stage in hand.stages]
        assert sizes[:6] == [8, 8, 16, 32, 64, 128] and max(sizes) <= 1023 and sum(sizes) == len(hand)
        for k, part in enumerate((hand.palm, hand.left, hand.right)):
            got = torch.cat([stage[k] for stage in hand.stages])
            assert len(got) == len(part)
            assert torch.equal(torch.unique(got, dim=0), torch.unique(part, dim=0))
        first = hand.stages[0]
        assert all(len(p) > 0 for p in first)  # the first 8 points already touch the palm and both fingers
        tip = torch.cat([hand.left, hand.right])[:, 2].max()
        assert torch.cat(first)[:, 2].max() == tip  # starting from a fingertip


def _reference_counts(lookup, hand, T, opening):
    """Every hand point of every pose looked up in one transform (no stages): (blocked, doubtful, near)."""
    vs = lookup.voxel_size
    R, t = T[:, :3, :3] / vs, (T[:, :3, 3] - lookup.origin) / vs
    shift = ((opening - MAX_WIDTH) / 2.0)[:, None] * R[:, :, 1]
    codes = []
    for points, base in ((hand.palm, t), (hand.left, t + shift), (hand.right, t - shift)):
        cell = torch.baddbmm(base[:, None, :], points.expand(len(R), -1, -1), R.transpose(1, 2))
        codes.append(lookup.cells(cell).to(torch.int64))
    c = torch.cat(codes, dim=1)
    return (c == BLOCKED).sum(1), (c == DOUBTFUL).sum(1), (c == NEAR).sum(1)


def _cube_beside_doubt():
    """A 4 cm cube on the table with a doubtful block beside it: (cube volume, TSDF, doubtful mask)."""
    cube = cube_on_table(0.04, GRID, (0.096, 0.096))
    tsdf = cube.tensor().clone()
    doubtful = torch.zeros(GRID.shape, dtype=torch.bool)
    doubtful[40:50, 20:40, 5:30] = True
    tsdf[doubtful] = -1.0
    return cube, tsdf, doubtful


def _random_poses(seed: int, n: int, lo, hi):
    """(n, 4, 4) poses at uniform positions in the box lo-hi, approaching from above at random tilts, and (n,)
    random openings."""
    rng = np.random.default_rng(seed)
    poses = []
    for _ in range(n):
        z = rng.normal(size=3)
        z[2] = -abs(z[2]) - 0.3
        z /= np.linalg.norm(z)
        y = np.cross(z, rng.normal(size=3))
        poses.append(_pose(rng.uniform(lo, hi), approach=z, closing=y / np.linalg.norm(y))[0])
    return torch.stack(poses), torch.as_tensor(rng.uniform(0.0, 0.08, size=n), dtype=torch.float32)


def test_staged_counts_are_exact_within_the_limit_and_lower_bounds_above_it():
    cube, tsdf, doubtful = _cube_beside_doubt()
    lookup = OccupancyLookup(tsdf, cube.grid, doubtful=doubtful, clearance=0.0045)
    T, opening = _random_poses(3, 400, [0.05, 0.05, 0.01], [0.15, 0.15, 0.09])
    hand = HandPoints(0.005)
    ref = _reference_counts(lookup, hand, T, opening)
    full = count_hand_points(lookup, hand, T, opening)
    for got, want in zip((full.blocked, full.doubtful, full.near), ref):
        assert torch.equal(got, want)
    assert 40 < int((ref[0] == 0).sum()) < 360 and int(ref[1].sum()) > 0 and int(ref[2].sum()) > 0
    for limit in (0, 5):
        part = count_hand_points(lookup, hand, T, opening, limit=limit)
        within = ref[0] <= limit
        assert torch.equal(part.blocked <= limit, within)
        for got, want in zip((part.blocked, part.doubtful, part.near), ref):
            assert torch.equal(got[within], want[within])
            assert (got <= want).all()
        assert (part.blocked[~within] > limit).all()


def test_near_levels_are_the_near_counts_of_each_clearance_for_free_poses():
    """count_near_levels reads up to three clearances a pass; for every pose with no blocked point its counts
    are the near counts of a lookup made with that clearance (doubtful voxels near the cube included), in
    either group of a pass, and they grow with the clearance."""
    cube, tsdf, doubtful = _cube_beside_doubt()
    T, opening = _random_poses(5, 300, [0.05, 0.05, 0.02], [0.15, 0.15, 0.1])
    hand = HandPoints(0.005)
    clearances = (0.003, 0.0045, 0.0065, 0.009)  # two passes: three, then one
    plain = OccupancyLookup(tsdf, cube.grid, doubtful=doubtful)
    free = count_hand_points(plain, hand, T, opening).blocked == 0
    levels = count_near_levels(plain, hand, T[free], opening[free], clearances)
    assert levels.shape == (int(free.sum()), 4) and 40 < len(levels) < 280
    for k, c in enumerate(clearances):
        want = count_hand_points(OccupancyLookup(tsdf, cube.grid, doubtful=doubtful, clearance=c), hand, T[free],
                                 opening[free]).near
        assert torch.equal(levels[:, k], want), c
    assert (levels[:, 1:] >= levels[:, :-1]).all() and (levels[:, 0] == 0).any() and (levels[:, 3] > 0).any()
    assert count_near_levels(plain, hand, T, opening, ()).shape == (len(T), 0)


def test_counts_do_not_carry_between_fields_when_every_point_is_one_kind():
    hand = HandPoints(0.005)  # 3598 points: stages of up to 1023 of one kind
    grid = grid_for((96, 96, 96))
    T = _pose((0.144, 0.144, 0.05))
    pts = hand.at_opening(0.05) @ T[0, :3, :3].numpy().T + T[0, :3, 3].numpy()
    lo, hi = np.asarray(grid.origin), np.asarray(grid.origin) + np.asarray(grid.shape) * grid.voxel_size
    assert (pts > lo + 0.01).all() and (pts < hi - 0.01).all()  # the whole hand inside the grid
    ones = torch.ones(grid.shape)
    every = torch.ones(grid.shape, dtype=torch.bool)
    c = count_hand_points(OccupancyLookup(-ones, grid), hand, T, torch.tensor([0.05]))
    assert (c.blocked.item(), c.doubtful.item(), c.near.item()) == (len(hand), 0, 0)
    c = count_hand_points(OccupancyLookup(-ones, grid, doubtful=every), hand, T, torch.tensor([0.05]))
    assert (c.blocked.item(), c.doubtful.item(), c.near.item()) == (0, len(hand), 0)
    near = OccupancyLookup(ones, grid)
    near._occ.fill_(NEAR)  # every voxel near (a clearance that wide would take long to grow)
    c = count_hand_points(near, hand, T, torch.tensor([0.05]))
    assert (c.blocked.item(), c.doubtful.item(), c.near.item()) == (0, 0, len(hand))


def test_points_far_outside_read_the_pad_they_clamp_to_on_any_grid_shape():
    rng = np.random.default_rng(4)
    for shape in ((20, 16, 12), (24, 24, 4)):  # the first repeats its shorter axes' pad layers, the second cannot
        tsdf = torch.as_tensor(rng.choice([-1.0, 1.0], size=shape), dtype=torch.float32)
        grid = grid_for(shape, origin=(0.0, 0.0, -0.009))  # the lowest three layers below the table
        lookup = OccupancyLookup(tsdf, grid)
        n = np.asarray(shape)
        cell = rng.uniform(-8, n + 8, size=(4000, 3)).astype(np.float32)
        idx = np.clip(np.floor(cell), -1, n).astype(int)  # the pad voxel a point clamps to, per axis
        inside = ((idx >= 0) & (idx < n)).all(1)
        want = np.zeros(len(cell), dtype=np.int64)
        want[inside] = (tsdf.numpy()[tuple(idx[inside].T)] < 0) * BLOCKED
        z_centre = grid.origin[2] + (idx[:, 2] + 0.5) * grid.voxel_size
        want[~inside] = (z_centre[~inside] < 0) * BLOCKED
        assert lookup.cells(torch.as_tensor(cell)).tolist() == want.tolist()


def test_fused_cpu_kernel_gives_the_torch_stages_counts(monkeypatch):
    """The fused CPU kernel (cpn_eval.hand_kernel) and the torch stages count the same points, with and without
    a limit, on a lookup with doubtful and near voxels and one with recoded fields (count_near_levels)."""
    import cpn_eval.collision as collision

    cube, tsdf, doubtful = _cube_beside_doubt()
    lookup = OccupancyLookup(tsdf, cube.grid, doubtful=doubtful, clearance=0.0045)
    T, opening = _random_poses(7, 600, [0.03, 0.03, 0.0], [0.17, 0.17, 0.1])
    hand = HandPoints(0.005)
    for limit in (None, 0, 5):
        fused = count_hand_points(lookup, hand, T, opening, limit=limit)
        monkeypatch.setattr(collision, "_FUSED", False)
        staged = count_hand_points(lookup, hand, T, opening, limit=limit)
        monkeypatch.setattr(collision, "_FUSED", True)
        for got, want in zip(fused, staged):
            assert torch.equal(got, want), limit
    assert 60 < int((staged.blocked == 0).sum()) < 540 and int(staged.near.sum()) > 0
    plain = OccupancyLookup(tsdf, cube.grid, doubtful=doubtful)
    fused = count_near_levels(plain, hand, T, opening, (0.003, 0.0065, 0.009))
    monkeypatch.setattr(collision, "_FUSED", False)
    assert torch.equal(fused, count_near_levels(plain, hand, T, opening, (0.003, 0.0065, 0.009)))
    assert (fused[:, 2] > fused[:, 0]).any()


def test_fused_counts_match_float64_points_away_from_voxel_faces():
    """Away from voxel faces (3e-5 voxel, several float32 roundings of cell coordinates up to about 70), each
    pose's counts are those of its points placed in float64."""
    cube, tsdf, doubtful = _cube_beside_doubt()
    lookup = OccupancyLookup(tsdf, cube.grid, doubtful=doubtful)
    T, opening = _random_poses(8, 200, [0.03, 0.03, 0.0], [0.17, 0.17, 0.1])
    hand = HandPoints(0.015)  # the hand fit's 614 points
    got = count_hand_points(lookup, hand, T, opening)
    n = max(GRID.shape) + 2
    table = lookup._occ.view(n, n, n).numpy()
    origin, vs = np.asarray(cube.grid.origin, np.float64), cube.grid.voxel_size
    clean = 0
    for m in range(len(T)):
        pts = hand.at_opening(float(opening[m])).astype(np.float64)
        Tm = T[m].double().numpy()
        cell = ((pts @ Tm[:3, :3].T + Tm[:3, 3]) - origin) / vs
        if (np.abs(cell - np.round(cell)) < 3e-5).any():
            continue  # a point on a voxel face: float32 may floor it either way
        idx = np.clip(np.floor(cell), -1, n - 2).astype(int) + 1
        codes = table[idx[:, 0], idx[:, 1], idx[:, 2]]
        assert int(got.blocked[m]) == int((codes == BLOCKED).sum()), m
        assert int(got.doubtful[m]) == int((codes == DOUBTFUL).sum()), m
        clean += 1
    assert clean > 150 and int((got.blocked > 0).sum()) > 20 and int(got.doubtful.sum()) > 0
