"""Antipodal labelling on shapes with known answers."""
import numpy as np
import pytest

from cpn_data.antipodal import antipodal_quality, free_approaches, label_pairs, torque_ratios
from cpn_data.config import GripperConfig, LabelsConfig
from cpn_data.geometry import normalize
from cpn_data.mesh import repair, subdivide
from tests import meshes

CFG = LabelsConfig(max_pairs=600)
GRIPPER = GripperConfig()


def _label(mesh, seed=0):
    solid, _ = repair(mesh, "test")
    return label_pairs(subdivide(solid, CFG.max_edge), CFG, np.random.default_rng(seed), GRIPPER.width_margin)


def test_small_sphere_is_graspable_everywhere():
    r = _label(meshes.sphere(0.05))
    assert len(r["p1"]) > 500
    assert r["label"].mean() >= 0.95
    assert np.abs(r["widths"] - 0.05).max() < 1e-3
    assert np.abs(r["p2"] + r["p1"]).max() < 1e-3  # p2 is the antipode of p1
    assert r["quality"].min() > 0.95


def test_large_sphere_is_too_wide():
    r = _label(meshes.sphere(0.10))
    assert len(r["p1"]) > 500
    assert r["label"].sum() == 0
    assert r["widths"].min() > 0.099


def test_box_positives_only_across_thin_axis():
    r = _label(meshes.box((0.03, 0.12, 0.12)))
    pos = r["label"].astype(bool)
    assert pos.sum() > 100
    g = normalize(r["p2"][pos] - r["p1"][pos])
    assert np.abs(g[:, 0]).min() > np.cos(np.radians(17))
    assert np.abs(r["widths"][pos] - 0.03).max() < 1e-3
    # grasps from the middle of the big faces collide with the palm: not every pair across x is free
    across = (np.abs(normalize(r["p2"] - r["p1"])[:, 0]) > 0.99)
    assert (~pos[across]).sum() > 0


def test_quality_known_angles():
    p1 = np.zeros((3, 3))
    p2 = np.array([[0.04, 0, 0]] * 3)
    n1 = np.array([[-1.0, 0, 0]] * 3)
    tilt = np.radians([0.0, 45.0, 90.0])
    n2 = np.stack([np.cos(tilt), np.sin(tilt), np.zeros(3)], axis=1)
    worst, q = antipodal_quality(p1, p2, n1, n2)
    np.testing.assert_allclose(worst, tilt, atol=1e-7)
    np.testing.assert_allclose(q, [1.0, 0.5, 0.0], atol=1e-7)


def test_free_approaches_palm_blocked_by_wall():
    # pair across x at the origin; a wall of points at z = -0.06 (behind the TCP from above)
    p1, p2 = np.array([[-0.01, 0, 0]]), np.array([[0.01, 0, 0]])
    free_empty = free_approaches(np.zeros((0, 3)) + 10.0, p1, p2, 8, 0.01)
    assert free_empty.all()
    xs, ys = np.meshgrid(np.linspace(-0.1, 0.1, 41), np.linspace(-0.1, 0.1, 41))
    wall = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, 0.06)], axis=1)
    free = free_approaches(wall, p1, p2, 8, 0.01)[0]
    # grasp vector x: angle 0 approaches along -z (from above, palm at +z, into the wall)
    assert not free[0]
    assert free[4]  # approaching from below keeps the palm away from the wall


def test_pairs_wider_than_gripper_have_no_free_angle():
    p1, p2 = np.array([[-0.05, 0, 0]]), np.array([[0.05, 0, 0]])
    assert not free_approaches(np.array([[1.0, 1.0, 1.0]]), p1, p2, 16, 0.01).any()



def test_split_points_bound_the_spacing():
    from scipy.spatial import cKDTree

    from cpn_data.hand_sweep import split_points

    mesh = meshes.box((0.05, 0.03, 0.02))  # 12 triangles, edges up to 6 cm
    pts = split_points(mesh.vertices, mesh.faces, 0.004)
    # every surface point lies within 0.004 / sqrt(3) of a point (what the grown hand boxes assume)
    surface = mesh.sample(5000, seed=0)
    d, _ = cKDTree(pts).query(surface)
    assert len(pts) > 100 and d.max() <= 0.004 / np.sqrt(3) + 1e-9


def test_torque_ratio_known_distance():
    p1, p2 = np.array([[0.0, 0, 0], [0.0, 0, 0]]), np.array([[0.02, 0, 0], [0.0, 0.01, 0]])
    # the centre 3 cm from the first line (width 2 cm), 1 cm from the second (width 1 cm)
    np.testing.assert_allclose(torque_ratios(p1, p2, np.array([0.01, 0.03, 0.0])), [1.5, 1.0], atol=1e-9)


def test_torque_test_rejects_a_thin_fin_far_from_the_body():
    import trimesh

    body = meshes.box((0.04, 0.04, 0.04))  # centred at the origin
    fin = meshes.box((0.05, 0.006, 0.03))
    fin.apply_translation((0.045, 0.0, 0.0))  # x from 0.02 to 0.07, 6 mm thick across y
    mesh = trimesh.boolean.union([body, fin], engine="manifold")
    solid, _ = repair(mesh, "test")
    sub = subdivide(solid, CFG.max_edge)
    on, off = (label_pairs(sub, cfg, np.random.default_rng(0), GRIPPER.width_margin)
               for cfg in (CFG, LabelsConfig(max_pairs=600, torque_ratio=0.0)))
    assert np.array_equal(on["p1"], off["p1"])  # the same pairs, only the labels differ
    centre = np.asarray(sub.center_mass)
    fin_tip = ((np.abs(on["widths"] - 0.006) < 1e-3) & (on["p1"][:, 0] > 0.045))
    across_body = (np.abs(on["widths"] - 0.04) < 1e-3)
    assert fin_tip.sum() > 5 and across_body.sum() > 20
    # across the fin's tip: antipodal, with a free approach, but the centre of mass is over 5 widths away
    assert off["label"][fin_tip].sum() > 0
    assert (on["torque"][fin_tip] > 5).all() and on["label"][fin_tip].sum() == 0
    np.testing.assert_array_equal(on["torque_rejected"], off["label"].astype(bool) & ~on["label"].astype(bool))
    assert not off["torque_rejected"].any()
    # across the body the centre of mass is within a width of the line: the labels are the same
    assert (on["torque"][across_body] < 1).all()
    np.testing.assert_array_equal(on["label"][across_body], off["label"][across_body])
    assert on["label"][across_body].sum() > 0
    assert np.linalg.norm(centre[1:]) < 1e-3  # symmetric in y and z: the centre lies on the x axis


def test_labels_across_touching_parts_reach_the_far_side():
    """A bar of two boxes a few micrometres apart: kept as two parts, rays stop on the faces between them."""
    bar = meshes.split_bar((0.03, 0.06, 0.06), 3e-6)  # 6 x 6 x 6 cm, split at x = 0
    for gap, inner_contacts in ((0.0, True), (2e-5, False)):
        solid, _ = repair(bar, "bar", merge_gap=gap)
        r = label_pairs(subdivide(solid, CFG.max_edge), CFG, np.random.default_rng(0), GRIPPER.width_margin)
        inside = [(np.abs(p[:, 0]) < 1e-4) & (np.abs(p[:, 1:]).max(axis=1) < 0.03 - 1e-3) for p in (r["p1"], r["p2"])]
        on_split = inside[0] | inside[1]  # a contact on the faces between the parts
        across_x = np.abs(np.abs(r["p2"][:, 0] - r["p1"][:, 0]) - 0.06) < 1e-3
        if inner_contacts:
            assert on_split.sum() > 20 and across_x.sum() == 0  # every x ray stops at the split
        else:
            assert on_split.sum() == 0 and across_x.sum() > 20
            assert np.abs(r["p2"]).max(axis=1).min() > 0.03 - 1e-4  # every p2 on the cube's outer faces
