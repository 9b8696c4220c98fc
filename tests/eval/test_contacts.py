"""cpn_eval.contacts: marching-cubes vertices and their opposite contacts on analytic TSDFs."""
import numpy as np
import pytest
import torch

from cpn_data.config import PROJECT_ROOT, Config, load_config, override
from cpn_eval.contacts import sample_contacts
from tests.eval.synthetic import box, box_sd, cube_on_table, grid_for, lying_cylinder, ring, tsdf_volume

GRID = grid_for((64, 64, 48))  # 0.192 x 0.192 x 0.144 m at 3 mm, table top at z = 0
CENTRE = (0.096, 0.096)


@pytest.fixture(scope="module")
def cube_contacts():
    return sample_contacts(cube_on_table(0.04, GRID, CENTRE), Config())


def test_pairs_cross_the_cube(cube_contacts):
    c = cube_contacts
    assert len(c) > 50
    p1, p2, n1, n2 = (t.numpy() for t in (c.p1, c.p2, c.n1, c.n2))
    width = np.linalg.norm(p2 - p1, axis=1)
    assert width.min() >= 0.01 - 1e-6 and width.max() <= 0.08 + 1e-6
    # every pair joins two faces of the cube (no ray ends in the table or in the air)
    centre = np.array([CENTRE[0], CENTRE[1], 0.02])
    for p in (p1, p2):
        sd = box_sd(p, centre, (0.04, 0.04, 0.04))
        assert np.abs(sd).max() < 0.003
    # side-face centres: horizontal pairs 0.04 m wide, normals antipodal
    flat = (np.abs(n1[:, 2]) < 0.05) & (np.abs(p1[:, 2] - 0.02) < 0.01)
    side = flat & (np.abs(n1[:, :2]).max(axis=1) > 0.99)
    assert side.sum() >= 8
    np.testing.assert_allclose(width[side], 0.04, atol=0.002)
    np.testing.assert_allclose((n1 * n2).sum(axis=1)[side], -1.0, atol=0.02)


def test_thin_objects_profile_reaches_a_stick_the_default_misses():
    """A 9 mm stick lying flat (README "Thin objects"): its width is under the paper's 1 cm ray start, so the
    default finds no pair on it; configs/thin_objects.toml (4 mm for the vertices under 8 mm) pairs its long
    sides across at the 7.5 mm layer, near its top (where the smoothed TSDF rounds its edges, so the pairs are
    narrower than the stick), and with contacts from 4 mm at its mid-height."""
    size = (0.009, 0.04, 0.009)
    centre = (CENTRE[0], CENTRE[1], size[2] / 2)
    volume = tsdf_volume([box(centre, size)], GRID)
    assert len(sample_contacts(volume, Config())) == 0
    thin = load_config(PROJECT_ROOT / "configs" / "thin_objects.toml")
    for cfg, count, low, high in [(thin, 5, 0.0045, 0.0095), (override(thin, **{"detect.min_contact_z": 0.004}), 10,
                                                               0.0075, 0.0105)]:
        c = sample_contacts(volume, cfg)
        p1, p2 = c.p1.numpy(), c.p2.numpy()
        for p in (p1, p2):
            assert np.abs(box_sd(p, centre, size)).max() < 0.003
        d = (p2 - p1) / np.linalg.norm(p2 - p1, axis=1, keepdims=True)
        across = (np.abs(d[:, 0]) > 0.99) & (np.abs(d[:, 2]) < 0.05)  # level pairs across the stick's width
        assert across.sum() >= count
        width = np.linalg.norm(p2 - p1, axis=1)[across]
        assert width.min() > low and width.max() < high
        assert p1[:, 2].min() >= cfg.detect.min_contact_z and p1[:, 2].max() < cfg.detect.thin_height


def test_thin_objects_profile_keeps_short_pairs_near_the_table():
    """A 9 mm plate standing 4 cm tall: configs/thin_objects.toml pairs it across its thickness only from its
    vertices under detect.thin_height (8 mm); higher up, where short pairs slipped a fifth of the time in clutter
    (README "Thin objects"), the search starts at 1 cm as by default, while a 4 mm start everywhere pairs it
    across at every height."""
    size = (0.009, 0.04, 0.04)
    centre = (CENTRE[0], CENTRE[1], size[2] / 2)
    volume = tsdf_volume([box(centre, size)], GRID)
    thin = load_config(PROJECT_ROOT / "configs" / "thin_objects.toml")
    c = sample_contacts(volume, thin)
    width = np.linalg.norm((c.p2 - c.p1).numpy(), axis=1)
    short = width < 0.01
    assert short.sum() >= 5
    assert c.p1.numpy()[short, 2].max() < thin.detect.thin_height
    everywhere = override(thin, **{"detect.ray_min": 0.004, "detect.thin_height": 0.0})
    c = sample_contacts(volume, everywhere)
    width = np.linalg.norm((c.p2 - c.p1).numpy(), axis=1)
    assert (c.p1.numpy()[width < 0.01, 2] > 0.02).sum() >= 5
    # nor does it pair the 4 cm cube across its edges (the 4 mm start everywhere did, 3 mm off its faces)
    c = sample_contacts(cube_on_table(0.04, GRID, CENTRE), thin)
    assert len(c) > 50 and torch.linalg.norm(c.p2 - c.p1, dim=1).min() >= 0.01 - 1e-6


def test_thin_objects_profile_changes_only_the_pairs_under_ray_min():
    """configs/thin_objects.toml adds samples in front of the default ones: a scene of a stick, a lying
    cylinder, a tilted box and a ring seen from above gets every pair of the default, exactly, except where a
    thin vertex's ray crosses before 1 cm, and those pairs are the new short ones."""
    shapes = [box((0.05, 0.05, 0.0045), (0.009, 0.05, 0.009), yaw=0.3),
              lying_cylinder((0.13, 0.06, 0.012), 0.012, 0.06, yaw=1.0), box((0.06, 0.14, 0.015), (0.05, 0.03, 0.03),
                                                                              yaw=0.7),
              ring((0.14, 0.14, 0.006), 0.025, 0.019, 0.012)]
    volume = tsdf_volume(shapes, GRID, view="top")
    thin_cfg = load_config(PROJECT_ROOT / "configs" / "thin_objects.toml")
    default, thin = sample_contacts(volume, Config()), sample_contacts(volume, thin_cfg)

    def by_ray(c):
        key = np.round(c.u1.numpy(), 4)
        return {(tuple(k), bool(level)): row for k, level, row in zip(key, c.level.numpy(), range(len(c)))}

    d, s = by_ray(default), by_ray(thin)
    short = {k for k, i in s.items() if thin.width[i] < thin_cfg.detect.ray_min}
    assert torch.equal(thin.thin, thin.width < thin_cfg.detect.ray_min) and not default.thin.any()
    assert len(short) >= 5 and len(default) > 200
    assert all(k[0][2] * GRID.voxel_size + GRID.origin[2] + 0.0015 < 0.008 for k in short)  # thin vertices only
    assert set(s) - short <= set(d)
    assert {k for k in set(d) - set(s)} <= short  # a default pair is lost only to a short one from its vertex
    same = sorted(set(s) - short)
    np.testing.assert_array_equal(thin.u2.numpy()[[s[k] for k in same]], default.u2.numpy()[[d[k] for k in same]])
    assert len(same) >= len(default) - len(short)
    # a thin start at ray_min adds nothing
    level = sample_contacts(volume, override(thin_cfg, **{"detect.thin_ray_min": 0.01}))
    np.testing.assert_array_equal(level.u2.numpy(), default.u2.numpy())


def test_world_and_voxel_coordinates_agree(cube_contacts):
    c = cube_contacts
    np.testing.assert_allclose(GRID.voxel_to_world(c.u1.numpy()), c.p1.numpy(), atol=1e-6)
    np.testing.assert_allclose(GRID.world_to_voxel(c.p2.numpy()), c.u2.numpy(), atol=1e-4)
    np.testing.assert_allclose(torch.linalg.norm(c.n1, dim=1).numpy(), 1.0, atol=1e-5)
    assert c.pairs().shape == (len(c), 2, 3)
    assert set(c.timings_ms) == {"smoothing", "marching_cubes", "ray_search"}


def test_vertices_below_min_contact_z_are_skipped(cube_contacts):
    assert cube_contacts.p1[:, 2].min() >= Config().detect.min_contact_z
    assert len(cube_contacts.vertices) and cube_contacts.faces.max() < len(cube_contacts.vertices)


def test_wide_cube_gives_no_pairs():
    assert len(sample_contacts(cube_on_table(0.12, GRID, CENTRE), Config())) == 0


def test_empty_scene_gives_no_pairs():
    assert len(sample_contacts(tsdf_volume([], GRID), Config())) == 0


def test_no_contacts_on_the_edge_of_the_views():
    vol = cube_on_table(0.04, GRID, CENTRE)
    tsdf = np.array(vol.tsdf, copy=True)
    tsdf[5:15, 5:40, 20:35] = -1.0  # a 3 cm slab no camera saw in free space (a shadow): its faces are zero levels
    edge = type(vol)(tsdf, vol.grid, vol.truncation)
    cfg = Config()
    kept = sample_contacts(edge, cfg)
    import dataclasses

    off = sample_contacts(edge, dataclasses.replace(cfg, detect=dataclasses.replace(cfg.detect, observed_surface=False)))
    slab = lambda p: (p[:, 0] < 16 * 0.003) & (p[:, 1] < 41 * 0.003)  # noqa: E731
    assert int(slab(off.p1.numpy()).sum()) > 10  # without the rule the slab's faces give pairs
    assert int(slab(kept.p1.numpy()).sum()) == 0
    cube = sample_contacts(vol, cfg)
    assert len(kept) == len(cube)  # the cube's own pairs are all kept


def test_observed_faces_drop_the_edge_of_the_views():
    from cpn_eval.contacts import observed_faces

    vol = cube_on_table(0.04, GRID, CENTRE)
    tsdf = np.array(vol.tsdf, copy=True)
    tsdf[5:15, 5:40, 20:35] = -1.0
    c = sample_contacts(type(vol)(tsdf, vol.grid, vol.truncation), Config())
    kept = observed_faces(c, vol.grid)
    centres = c.vertices[kept].mean(axis=1)
    assert 0 < len(kept) < len(c.faces)
    assert not np.any((centres[:, 0] < 16 * 0.003) & (centres[:, 1] < 41 * 0.003) & (centres[:, 2] > 0.04))
