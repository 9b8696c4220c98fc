"""cpn_eval.contacts: marching-cubes vertices and their opposite contacts on analytic TSDFs."""
import numpy as np
import pytest
import torch

from cpn_data.config import Config, override
from cpn_eval.contacts import sample_contacts
from tests.eval.synthetic import box, box_sd, cube_on_table, grid_for, lying_cylinder, ring, tsdf_volume

GRID = grid_for((64, 64, 48))  # 0.192 x 0.192 x 0.144 m at 3 mm, table top at z = 0
CENTRE = (0.096, 0.096)
PAPER = override(Config(), **{"detect.thin_height": 0.0})  # the paper's search: every ray from 1 cm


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


def test_thin_search_reaches_a_stick_the_papers_search_misses():
    """A 9 mm stick lying flat (README "Thin objects"): its width is under the paper's 1 cm ray start, so the
    paper's search finds no pair on it; the default's thin search (4 mm for the vertices under 8 mm) pairs its long
    sides across at the 7.5 mm layer, near its top (where the smoothed TSDF rounds its edges, so the pairs are
    narrower than the stick), and with contacts from 4 mm at its mid-height."""
    size = (0.009, 0.04, 0.009)
    centre = (CENTRE[0], CENTRE[1], size[2] / 2)
    volume = tsdf_volume([box(centre, size)], GRID)
    assert len(sample_contacts(volume, PAPER)) == 0
    thin = Config()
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


def test_thin_search_keeps_short_pairs_near_the_table():
    """A 9 mm plate standing 4 cm tall: the thin search pairs it across its thickness only from its vertices
    under detect.thin_height (8 mm); higher up, where short pairs slipped a fifth of the time in clutter
    (README "Thin objects"), the search starts at 1 cm as the paper's, while a 4 mm start everywhere pairs it
    across at every height."""
    size = (0.009, 0.04, 0.04)
    centre = (CENTRE[0], CENTRE[1], size[2] / 2)
    volume = tsdf_volume([box(centre, size)], GRID)
    thin = Config()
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


def test_thin_search_adds_thin_pairs_after_the_papers():
    """The thin search adds samples in front of the paper's: a scene of a stick, a lying cylinder, a tilted box
    and a ring seen from above gets every pair of the paper's search, exactly and in its order, then the thin
    pairs: a thin vertex's crossing before 1 cm, which keeps that vertex's paper pair where it has one."""
    shapes = [box((0.05, 0.05, 0.0045), (0.009, 0.05, 0.009), yaw=0.3),
              lying_cylinder((0.13, 0.06, 0.012), 0.012, 0.06, yaw=1.0), box((0.06, 0.14, 0.015), (0.05, 0.03, 0.03),
                                                                              yaw=0.7),
              ring((0.14, 0.14, 0.006), 0.025, 0.019, 0.012)]
    volume = tsdf_volume(shapes, GRID, view="top")
    cfg = Config()
    paper, thin = sample_contacts(volume, PAPER), sample_contacts(volume, cfg)
    assert len(paper) > 200 and not paper.thin.any()
    n = len(paper)
    assert not thin.thin[:n].any() and thin.thin[n:].all() and len(thin) - n >= 5
    for key in ("p1", "p2", "u1", "u2", "n1", "n2", "level"):
        assert torch.equal(getattr(thin, key)[:n], getattr(paper, key)), key
    extra = thin.subset(thin.thin)
    assert extra.width.max() < cfg.detect.ray_min and extra.p1[:, 2].max() < cfg.detect.thin_height
    # a thin start at ray_min adds nothing
    level = sample_contacts(volume, override(cfg, **{"detect.thin_ray_min": 0.01}))
    np.testing.assert_array_equal(level.u2.numpy(), paper.u2.numpy())


def test_a_thin_vertex_keeps_its_papers_pair_beside_the_thin_one():
    """A 6 mm stick 3 mm from a 2 cm block, at 1.5 mm voxels (at 3 mm the smoothing closes the gap): from the
    stick's far side the ray leaves the stick at about 6 mm, its thin pair, and at 1 cm is inside the block, whose
    far side is the paper's pair. Both are kept (a clutter round's first detection had such a ray, and dropping
    its paper pair changed the random scorer's draws for every pair after it)."""
    grid = grid_for((128, 128, 64), voxel_size=0.0015, origin=(0.0, 0.0, -0.006))
    stick = box((0.06, 0.096, 0.0045), (0.006, 0.04, 0.009))
    block = box((0.06 + 0.003 + 0.003 + 0.01, 0.096, 0.0045), (0.02, 0.04, 0.009))
    volume = tsdf_volume([stick, block], grid, view="top")
    paper, thin = sample_contacts(volume, PAPER), sample_contacts(volume, Config())
    n = len(paper)
    for key in ("p1", "p2", "n1", "n2", "level"):
        assert torch.equal(getattr(thin, key)[:n], getattr(paper, key)), key
    extra = thin.subset(thin.thin)
    rays = {(tuple(u), bool(lv)): i for i, (u, lv) in enumerate(zip(np.round(paper.u1.numpy(), 4),
                                                                    paper.level.numpy()))}
    both = [(j, rays[k]) for j, k in enumerate(zip(map(tuple, np.round(extra.u1.numpy(), 4)),
                                                   map(bool, extra.level.numpy()))) if k in rays]
    assert len(both) >= 5
    for j, i in both:  # the thin pair ends on the stick's side facing the block, the paper's across the block
        assert float(extra.width[j]) < 0.01 < 0.02 < float(paper.width[i])
        assert abs(float(extra.p2[j, 0]) - 0.063) < 0.003 and abs(float(paper.p2[i, 0]) - 0.086) < 0.003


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
