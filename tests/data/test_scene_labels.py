"""Labels in a scene: pose transform, surface filter, hand check against the scene, negatives."""
import numpy as np
import pytest
import trimesh

from cpn_data import camera, gripper
from cpn_data.config import load_config, override
from cpn_data.geometry import approach_basis, grasp_frames, invert_transform, make_transform, normalize, \
    random_rotation, transform_points
from cpn_data.grid import Grid
from cpn_data.hand_sweep import HandSweep
from cpn_data.scene_labels import DEPTH_STEP, PullBack, SceneObject, hard_mismatched_pairs, label_scene, \
    mismatched_pairs, negative_kinds, scene_free, scene_pairs, surface_mask, table_collisions, world_pairs
from cpn_data.scenes import fuse, render_views, scene_tray
from cpn_data.simulation import World
from cpn_data.store import ObjectLabels

K = 64


def box_labels(name: str, size, pairs=(), labels=None, free=None) -> ObjectLabels:
    """Labels of a box (object frame at its centre) with hand-made pairs [(p1, p2, n1, n2), ...]."""
    mesh = trimesh.creation.box(size)
    v, f = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=0.004)
    mesh = trimesh.Trimesh(v, f)
    m = len(pairs)
    arr = (lambda i: np.array([p[i] for p in pairs], dtype=np.float32).reshape(-1, 3))
    labels = np.ones(m, dtype=np.uint8) if labels is None else np.asarray(labels, dtype=np.uint8)
    free = np.repeat(labels.astype(bool)[:, None], K, axis=1) if free is None else free
    return ObjectLabels(object=name, source=f"test/{name}", scale=1.0, friction=0.3, max_width=gripper.MAX_WIDTH,
                        approach_angles=K, vertices=mesh.vertices, faces=mesh.faces, normals=mesh.vertex_normals,
                        p1=arr(0), p2=arr(1), n1=arr(2), n2=arr(3), label=labels,
                        quality=np.ones(m, dtype=np.float32), free_angles=free.sum(1).astype(np.uint8),
                        free_mask=np.packbits(free, axis=1).reshape(m, K // 8))


def test_table_collisions_known_heights():
    g = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    e1, e2 = approach_basis(g)
    tip = gripper.part_bounds(0.05)[gripper.LEFT, 1, 2]  # fingertips reach this far past the TCP (8.8 mm)
    c = np.array([[0.2, 0.2, tip + 0.002], [0.2, 0.2, tip - 0.002]])
    hit = table_collisions(c, g, e1, e2, np.array([0.05, 0.05]), K)
    assert not hit[0, 0] and hit[1, 0]  # straight down: fingertips just above / below the table top
    assert hit[:, K // 2].all()  # straight up: the palm is under the table


def test_pull_back_takes_the_detectors_grasp_depth():
    """The labels' depth rule (hand boxes) against the detector's (hand collision points), pair by pair."""
    import torch

    from cpn_eval.collision import HandPoints
    from cpn_eval.poses import DepthRule

    cfg = load_config()
    rule = DepthRule(HandPoints(cfg.detect.collision_spacing), cfg.detect.table_clearance, cfg.detect.pad_margin)
    pull = PullBack.from_config(cfg)
    assert pull.max_depth == pytest.approx(rule.max_depth, abs=1e-6)  # 8.8 mm fingertips less the 2 mm pad margin
    rng = np.random.default_rng(0)
    n = 300
    g = normalize(rng.normal(size=(n, 3)))
    e1, e2 = approach_basis(g)
    c = np.c_[rng.uniform(0.1, 0.3, (n, 2)), rng.uniform(0.0, 0.03, n)]  # centres up to 3 cm above the table
    openings = rng.uniform(0.01, gripper.MAX_WIDTH, n)
    depth = pull.depths(c, g, e1, e2, openings, K)
    t = 2 * np.pi * np.arange(K) / K
    z = np.cos(t)[None, :, None] * e1[:, None] + np.sin(t)[None, :, None] * e2[:, None]  # (n, K, 3)
    frames = grasp_frames(np.repeat(c - 0.01 * g, K, 0), np.repeat(c + 0.01 * g, K, 0), z.reshape(-1, 3))
    d_rule, ok = (a.numpy().reshape(n, K) for a in rule(torch.as_tensor(frames[:, :3, :3]),
                                                        torch.as_tensor(np.repeat(c, K, 0)),
                                                        torch.as_tensor(np.repeat(openings, K))))
    down = z[..., 2] < 0
    assert (depth[down] > 0).mean() > 0.3  # many of these need a depth
    diff = (depth - d_rule)[down]
    assert diff.min() > -1e-5 and diff.max() <= DEPTH_STEP + 1e-6  # the same depth, rounded up to a millimetre
    clear = ~table_collisions(c, g, e1, e2, openings, K, table_z=pull.clearance - 1e-6, depth=depth)
    assert (clear == ok)[down].all()  # and the same verdict on the table: the hand ends the clearance above it
    lifted_too_little = ~ok & ~table_collisions(c, g, e1, e2, openings, K, depth=depth)
    assert lifted_too_little[down].any()  # slanted approaches that end under 2 mm above the table are out
    assert (depth[~down] == 0).all()


def test_a_low_pair_is_free_at_the_pulled_back_depth_and_checked_there():
    """A level pair 7 mm above the table: the fingertips (8.8 mm past the TCP) enter the table unless the hand
    moves back, 5 mm; a lid just above the hand's top is clear of it at the closing line but not 5 mm further back."""
    cfg = load_config()
    pull = PullBack.from_config(cfg)
    flat = box_labels("flat", [0.06, 0.06, 0.014], [((-0.03, 0, 0), (0.03, 0, 0), (-1, 0, 0), (1, 0, 0))])
    lid = box_labels("lid", [0.02, 0.01, 0.01])
    c = np.array([0.2, 0.2, 0.007])
    flat_obj = SceneObject(flat, make_transform(np.eye(3), c))
    lid_obj = SceneObject(lid, make_transform(np.eye(3), c + [-0.05, 0.0, 0.139]))  # bottom 13.4 cm above the pair

    def free(objects, rule):
        cat, owner = scene_pairs(objects)
        return scene_free(objects, cat, owner, np.array([0]), None, cfg.scene, cfg.gripper.width_margin, K, rule)[0]

    wp = world_pairs(flat_obj)
    np.testing.assert_allclose(wp["e1"][0], [0, 0, -1], atol=1e-12)  # angle 0 comes straight down
    assert not free([flat_obj], None).any()  # at the closing line every approach enters the table
    alone = free([flat_obj], pull)
    assert alone[0]  # moved back, straight down is free
    opening = np.array([0.06 + cfg.gripper.width_margin])
    g = normalize(wp["p2"][:1] - wp["p1"][:1])
    depth = pull.depths(c[None], g, wp["e1"][:1], wp["e2"][:1], opening, K)
    assert depth[0, 0] == pytest.approx(0.005)  # 8.8 - 7 + 2 mm clearance, rounded up to 2.5 mm steps
    margin = cfg.scene.hand_spacing / np.sqrt(3.0)
    lid_points = lid_obj.obstacle_points(cfg.scene.hand_spacing)
    assert not HandSweep(K, margin).collisions(c[None], g, wp["e1"][:1], wp["e2"][:1], opening, lid_points)[0, 0]
    assert not free([flat_obj, lid_obj], pull)[0]  # the lid is checked where the hand really goes


def test_world_pairs_follow_the_pose_and_keep_the_approach_bits():
    lab = box_labels("b", [0.04, 0.04, 0.04], [((-0.02, 0, 0), (0.02, 0, 0), (-1, 0, 0), (1, 0, 0)),
                                               ((0, -0.02, 0.01), (0, 0.02, 0.01), (0, -1, 0), (0, 1, 0))])
    R = random_rotation(np.random.default_rng(2))
    T = make_transform(R, [0.1, 0.2, 0.05])
    wp = world_pairs(SceneObject(lab, T))
    np.testing.assert_allclose(wp["p1"], lab.p1 @ R.T + T[:3, 3], atol=1e-6)
    np.testing.assert_allclose(wp["n2"], lab.n2 @ R.T, atol=1e-6)
    e1, e2 = approach_basis(normalize(lab.p2 - lab.p1))
    np.testing.assert_allclose(wp["e1"], e1 @ R.T, atol=1e-6)  # bit k = object-frame angle k, rotated
    np.testing.assert_allclose(np.cross(wp["e1"], wp["e2"]), normalize(wp["p2"] - wp["p1"]), atol=1e-6)
    same = world_pairs(SceneObject(lab, np.eye(4)))
    np.testing.assert_allclose(same["p1"], lab.p1, atol=1e-7)


def test_surface_mask_of_a_plane():
    grid = Grid((0.0, 0.0, 0.0), (20, 20, 20), 0.01)
    z = grid.centres()[..., 2]
    tsdf = np.clip((z - 0.1) / 0.02, -1, 1).astype(np.float32)
    pts = np.array([[0.1, 0.1, 0.1], [0.1, 0.1, 0.105], [0.1, 0.1, 0.125], [0.5, 0.1, 0.1]])
    assert surface_mask(tsdf, grid, pts, 0.5).tolist() == [True, True, False, False]


def test_mismatched_pairs_turn_the_grasp_vector_and_are_not_antipodal():
    rng = np.random.default_rng(4)
    pool = rng.uniform(0.0, 0.1, size=(400, 3))
    normals = normalize(rng.normal(size=(400, 3)))
    p1 = pool[:50]
    g = normalize(pool[50:100] - p1)
    m1, m2 = mismatched_pairs(rng, p1, g, normals[:50], pool, normals, 80, 0.08, 0.003, 17.0, 0.3)
    assert len(m1) == 80
    d = m2 - m1
    w = np.linalg.norm(d, axis=1)
    assert (w <= 0.08 + 1e-9).all() and (w >= 0.003).all()
    rows = [int(np.flatnonzero((p1 == a).all(1))[0]) for a in m1]
    turn = np.degrees(np.arccos(np.clip(np.sum(normalize(d) * g[rows], 1), -1, 1)))
    assert (turn > 17.0).all()


def test_hard_mismatched_pairs_slide_p2_on_its_face_just_past_the_cone():
    """Two parallel faces 4 cm apart (x = 0 facing -x, x = 0.04 facing +x) and a top face: every hard
    negative keeps p1, puts p2 on the far face and tilts the contact line by 17-40 deg, out of the cone."""
    rng = np.random.default_rng(2)
    yz = rng.uniform(-0.03, 0.03, size=(600, 2))
    near = np.c_[np.zeros(300), yz[:300]]
    far = np.c_[np.full(300, 0.04), yz[300:]]
    top = np.c_[rng.uniform(0, 0.04, 200), rng.uniform(-0.03, 0.03, 200), np.full(200, 0.03)]
    pool = np.concatenate([near, far, top])
    normals = np.concatenate([np.tile([-1.0, 0, 0], (300, 1)), np.tile([1.0, 0, 0], (300, 1)),
                              np.tile([0, 0, 1.0], (200, 1))])
    p1 = near[:40] * [1, 0.3, 0.3]  # positives straight across, near the faces' middle
    g = np.tile([1.0, 0, 0], (40, 1))
    n1, n2 = np.tile([-1.0, 0, 0], (40, 1)), np.tile([1.0, 0, 0], (40, 1))
    m1, m2 = hard_mismatched_pairs(rng, p1, g, n1, n2, pool, normals, 60, 0.08, 0.003, 17.0, 40.0, 0.3)
    assert len(m1) == 60
    assert np.allclose(m2[:, 0], 0.04)  # on the far face, not the top one
    assert all((p1 == a).all(1).any() for a in m1)
    turn = np.degrees(np.arccos(np.clip(normalize(m2 - m1) @ [1.0, 0, 0], -1, 1)))
    assert (turn > 17.0).all() and (turn <= 40.0).all()
    # the broad re-pairing from the same positives mostly leaves the far face
    b1, b2 = mismatched_pairs(rng, p1, g, n1, pool, normals, 60, 0.08, 0.003, 17.0, 0.3)
    assert np.mean(np.isclose(b2[:, 0], 0.04)) < 0.6
    # a turn band that the far face cannot give within reach finds none
    e1, _ = hard_mismatched_pairs(rng, p1, g, n1, n2, pool, normals, 60, 0.045, 0.003, 60.0, 80.0, 0.3)
    assert len(e1) == 0


@pytest.fixture(scope="module")
def two_box_scene():
    """Box A (5 cm cube) in the tray centre; a low box B 2 cm beside its +x face; clean TSDF of 8 views."""
    cfg = override(load_config(), **{"scene.views": 8, "scene.polar": [25.0, 45.0]})
    tray = scene_tray(cfg)
    cx, cy = tray.centre
    h = 0.025
    pairs = [((-h, 0, 0), (h, 0, 0), (-1, 0, 0), (1, 0, 0)),  # x: the finger on +x must enter B
             ((0, -h, 0), (0, h, 0), (0, -1, 0), (0, 1, 0)),  # y: free from above
             ((0, 0, -h), (0, 0, h), (0, 0, -1), (0, 0, 1)),  # z: bottom contact hidden by the table
             ((0, -h, 0.01), (0, h, 0.01), (0, -1, 0), (0, 1, 0))]  # labelled 0 on the object
    a = box_labels("a", [0.05, 0.05, 0.05], pairs, labels=[1, 1, 1, 0])
    b = box_labels("b", [0.02, 0.2, 0.02])
    objects = [SceneObject(a, make_transform(np.eye(3), [cx, cy, h])),
               SceneObject(b, make_transform(np.eye(3), [cx + h + 0.02 + 0.01, cy, 0.01]))]
    with World() as world:
        world.add_tray(tray)
        world.add_table()
        for o in objects:
            world.add_object(o.labels.object, o.labels.vertices, o.labels.faces, None, o.T_world_obj, 0.0, np.zeros(3))
        K_cam, extrinsics, _, depth = render_views(cfg, world, np.random.default_rng(0))
    _, tsdf_clean, _ = fuse(cfg, K_cam, extrinsics, depth, depth)
    grid = Grid.from_config(cfg.tsdf)
    out = label_scene(objects, tsdf_clean, grid, tray, cfg.scene, cfg.gripper.width_margin, np.random.default_rng(1))
    return cfg, objects, out


def _rows(pairs, p1, p2):
    return [i for i, q in enumerate(pairs) if np.allclose(q[0], p1, atol=1e-6) and np.allclose(q[1], p2, atol=1e-6)]


def test_label_scene_positive_negative_and_hidden(two_box_scene):
    cfg, objects, out = two_box_scene
    wp = world_pairs(objects[0])
    pos, neg = out["pos"], out["neg"]
    assert len(_rows(pos, wp["p1"][1], wp["p2"][1])) == 1  # y pair: free from above
    assert len(_rows(neg, wp["p1"][0], wp["p2"][0])) == 1  # x pair: every approach hits box B
    assert len(_rows(neg, wp["p1"][3], wp["p2"][3])) == 1  # labelled 0 on its object
    for i in (2,):  # z pair: hidden bottom contact, in neither set
        assert not _rows(pos, wp["p1"][i], wp["p2"][i]) and not _rows(neg, wp["p1"][i], wp["p2"][i])
    assert out["stats"]["visible"] == 3
    hard = out["stats"]["neg_hard"]
    assert len(pos) == 1 and out["stats"]["neg_mismatch"] == 1 and len(neg) == 3 + hard
    # negatives in the order the counts give them (bench_quality's breakdown by kind relies on it)
    assert (out["stats"]["neg_collision"], out["stats"]["neg_label"]) == (1, 1)
    assert _rows(neg, wp["p1"][0], wp["p2"][0]) == [0] and _rows(neg, wp["p1"][3], wp["p2"][3]) == [1]
    mis = neg[2]  # the mismatched pair starts at the positive's p1 and turns by > 17 deg
    np.testing.assert_allclose(mis[0], pos[0, 0])
    assert np.degrees(np.arccos(normalize(mis[1] - mis[0]) @ normalize(pos[0, 1] - pos[0, 0]))) > 17.0


def test_label_scene_free_approaches_are_above_and_clear_of_the_other_box(two_box_scene):
    cfg, objects, out = two_box_scene
    free = out["pos_free"][0]
    wp = world_pairs(objects[0])
    t = 2 * np.pi * np.arange(K) / K
    z = np.cos(t)[:, None] * wp["e1"][1] + np.sin(t)[:, None] * wp["e2"][1]
    assert free[0] and (z[free, 2] <= 1e-9).all()  # straight down is free; none from below
    assert free.sum() < K // 2  # tilting towards box B collides
    frames = grasp_frames(np.repeat(wp["p1"][1:2], K, 0), np.repeat(wp["p2"][1:2], K, 0), z)
    boxes = gripper.hand_boxes(min(0.05 + cfg.gripper.width_margin, gripper.MAX_WIDTH))
    b_points = objects[1].world_vertices()
    for k in np.flatnonzero(free):  # exact check against B's mesh and the table
        local = transform_points(invert_transform(frames[k]), b_points)
        assert not gripper.points_in_boxes(local, boxes).any()


def test_each_volume_gets_the_pairs_its_own_views_saw():
    """Views 1-2 look from -x, views 3-6 from +x: the +x half of a box is seen only from view 3 on."""
    cfg = override(load_config(), **{"scene.views": 6, "scene.save_views": [2, 4, 6]})
    tray = scene_tray(cfg)
    cx, cy = tray.centre
    h = 0.025
    rng = np.random.default_rng(3)
    mesh = trimesh.creation.box([2 * h] * 3)
    p1, _ = trimesh.sample.sample_surface(mesh, 300, seed=rng)  # random contacts all over the box
    p2, _ = trimesh.sample.sample_surface(mesh, 300, seed=rng)
    pairs = [(a, b, (0, 0, 1), (0, 0, 1)) for a, b in zip(p1, p2) if 0.01 < np.linalg.norm(b - a) < 0.07]
    lab = box_labels("a", [2 * h] * 3, pairs, labels=rng.integers(0, 2, size=len(pairs)))
    objects = [SceneObject(lab, make_transform(np.eye(3), [cx, cy, h]))]
    eyes = [(-0.5, 0.0, 0.4), (-0.45, 0.1, 0.45), (0.5, 0.0, 0.4), (0.45, -0.1, 0.45), (0.4, 0.2, 0.5), (0.5, 0.1, 0.3)]
    extrinsics = np.stack([camera.look_at(np.array([cx, cy, 0.0]) + e, [cx, cy, h]) for e in eyes])
    K_cam = camera.intrinsics_from_fov(cfg.scene.width, cfg.scene.height, cfg.scene.fov_y)
    with World() as world:
        world.add_tray(tray)
        world.add_table()
        world.add_object("a", lab.vertices, lab.faces, None, objects[0].T_world_obj, 0.0, np.zeros(3))
        depth = np.stack([camera.render(world.client, K_cam, T, cfg.scene.width, cfg.scene.height)[1]
                          for T in extrinsics])
    _, tsdf_clean, clean_views = fuse(cfg, K_cam, extrinsics, depth, depth)
    assert sorted(clean_views) == [2, 4, 6] and clean_views[6] is tsdf_clean
    grid = Grid.from_config(cfg.tsdf)
    out = label_scene(objects, tsdf_clean, grid, tray, cfg.scene, cfg.gripper.width_margin, np.random.default_rng(1),
                      clean_views)
    views = out["views"]
    seen = {n: views[n]["stats"]["visible"] for n in views}
    assert 0 < seen[2] < seen[4] <= seen[6] == out["stats"]["visible"]  # the far side appears from view 3 on
    assert len(views[2]["pos"]) + len(views[2]["neg"]) < len(views[6]["pos"]) + len(views[6]["neg"])
    np.testing.assert_array_equal(views[6]["pos"], out["pos"])  # all the views: the all-views set
    for n, v in views.items():  # every pair of tsdf/<n> lies on the surface of the clean TSDF of those n views
        ends = np.concatenate([v["pos"], v["neg"]]).reshape(-1, 3)
        assert len(ends) and surface_mask(clean_views[n], grid, ends, cfg.scene.surface_threshold).all()
    # the all-views pairs include contacts the first two views never saw (the old labels of tsdf/2)
    all_ends = np.concatenate([out["pos"], out["neg"]]).reshape(-1, 3)
    unseen = all_ends[~surface_mask(clean_views[2], grid, all_ends, cfg.scene.surface_threshold)]
    assert len(unseen) > 100 and np.mean(unseen[:, 0] > cx) > 0.6  # mostly on the far (+x) side (75 %)


def test_negative_kinds_follow_the_order_label_scene_writes():
    """bench_quality's breakdown and show-scene's colours read a volume's negatives by these counts."""
    stats = dict(positives=2, neg_collision=1, neg_label=2, neg_mismatch=3, neg_hard=1)
    assert negative_kinds(2, 7, stats).tolist() == [0, 0, 1, 2, 2, 3, 3, 3, 4]
    old = dict(stats, neg_mismatch=4)
    del old["neg_hard"]  # a scene made before the hard ones: none of them
    assert negative_kinds(2, 7, old).tolist() == [0, 0, 1, 2, 2, 3, 3, 3, 3]
    assert negative_kinds(2, 6, stats) is None  # not the all-views set


def test_quality_bench_reports_a_kind_without_negatives_as_empty():
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "bench_quality", Path(__file__).resolve().parents[2] / "bench" / "bench_quality.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    kinds = np.array([0, 0, 1, 2, 2, 3, 3, 3, 3])
    cpn = np.array([0.9, 0.8, 0.1, 0.95, 0.2, 0.1, 0.1, 0.1, 0.1])
    report = bench.kind_report(cpn, cpn, kinds)
    assert report["hard"] == {"negatives": 0} and report["label"]["share_of_cpn_false_positives"] == 1.0
    # the positives at 0.9 and 0.8 under the label negative at 0.95: precision 1/2 then 2/3
    assert report["label"]["cpn_ap_alone"] == round((1 / 2 + 2 / 3) / 2, 4)


def test_show_scene_colours_each_negative_by_its_kind():
    from cpn_data.show import KIND_COLOURS, negative_colours
    stats = dict(positives=2, neg_collision=1, neg_label=2, neg_mismatch=3, neg_hard=1)
    colours = negative_colours(negative_kinds(2, 7, stats), 2, 7).tolist()
    c = KIND_COLOURS
    assert colours == [c["collision"]] + [c["label"]] * 2 + [c["mismatched"]] * 3 + [c["hard"]]
    assert len(set(c.values())) == len(c)  # four kinds, four colours
    assert negative_colours(None, 2, 6).tolist() == ["red"] * 6  # kinds unknown (a per-view set)
