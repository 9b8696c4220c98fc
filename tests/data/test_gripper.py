"""Panda hand geometry from pybullet's meshes."""
import numpy as np
import pytest
import trimesh

from cpn_data import gripper


def _union_volume(boxes: np.ndarray) -> float:
    """Exact volume of a union of axis-aligned boxes (B, 2, 3), on the grid of their faces."""
    edges = [np.unique(boxes[:, :, d]) for d in range(3)]
    mids = np.stack(np.meshgrid(*[0.5 * (e[1:] + e[:-1]) for e in edges], indexing="ij"), axis=-1)
    cells = np.prod(np.stack(np.meshgrid(*[np.diff(e) for e in edges], indexing="ij"), axis=-1), axis=-1)
    return float(cells[gripper.points_in_boxes(mids, boxes)].sum())


def test_boxes_contain_the_hand_meshes_and_their_hulls():
    rng = np.random.default_rng(0)
    for opening in (0.0, 0.04, 0.08):
        mesh = gripper.hand_mesh(opening)
        boxes = gripper.hand_boxes(opening) + np.array([[-1e-9], [1e-9]])
        assert gripper.points_in_boxes(np.asarray(mesh.vertices), boxes).all()
        surface, _ = trimesh.sample.sample_surface(mesh, 50_000, seed=rng)  # faces, not only vertices
        assert gripper.points_in_boxes(surface, boxes).all()
        # the convex hulls too (placed as hand_mesh places the meshes)
        palm = trimesh.convex.convex_hull(gripper._hull("hand")[0])
        palm.apply_translation([0.0, 0.0, -gripper.HAND_DEPTH])
        left = trimesh.convex.convex_hull(gripper._hull("finger")[0])
        left.apply_translation([0.0, opening / 2.0, gripper.FINGER_JOINT_Z - gripper.HAND_DEPTH])
        for hull in (palm, left):
            pts = np.concatenate([hull.vertices, trimesh.sample.sample_surface(hull, 20_000, seed=rng)[0]])
            assert gripper.points_in_boxes(pts, boxes).all()


def test_box_volume_is_within_1_2_of_the_hulls():
    boxes, parts = gripper.hand_boxes(0.08), gripper.box_parts()
    assert boxes.shape == (gripper.PALM_BOXES + 2 * gripper.FINGER_BOXES, 2, 3)
    assert np.bincount(parts).tolist() == [gripper.PALM_BOXES, gripper.FINGER_BOXES, gripper.FINGER_BOXES]
    palm_hull = trimesh.convex.convex_hull(gripper._hull("hand")[0]).volume
    finger_hull = trimesh.convex.convex_hull(gripper._hull("finger")[0]).volume
    assert gripper.hull_volume() == pytest.approx(palm_hull + 2 * finger_hull, rel=1e-6)
    palm = _union_volume(boxes[parts == gripper.PALM]) / palm_hull
    finger = _union_volume(boxes[parts == gripper.LEFT]) / finger_hull
    whole = _union_volume(boxes) / (palm_hull + 2 * finger_hull)
    assert 1.0 < palm <= 1.2 and 1.0 < finger <= 1.2 and whole <= 1.2
    total = float(np.prod(boxes[:, 1] - boxes[:, 0], axis=1).sum()) / gripper.hull_volume()
    assert total == pytest.approx(1.157, abs=0.003) and palm == pytest.approx(1.161, abs=0.003)  # README figures
    assert whole < total  # at the full opening the palm's boxes overlap the finger roots
    # the bounding boxes of the parts (the former model) were 1.66 times the hulls
    assert _union_volume(gripper.part_bounds(0.08)) / (palm_hull + 2 * finger_hull) > 1.6


def test_finger_placement():
    palm, left, right = gripper.part_bounds(0.05)
    assert left[0, 1] == pytest.approx(0.025, abs=2e-4) and right[1, 1] == pytest.approx(-0.025, abs=2e-4)
    # finger tips reach just past the TCP, the palm sits behind the fingers
    assert 0.0 < left[1, 2] < 0.02
    assert 0.0 < palm[1, 2] - left[0, 2] < 0.01  # the housing overlaps the finger roots by 7.5 mm
    assert palm[0, 2] == pytest.approx(-gripper.HAND_DEPTH - 0.026, abs=2e-3)
    boxes = gripper.hand_boxes(0.05)
    assert gripper.points_in_boxes(np.zeros((1, 3)), boxes).sum() == 0  # the TCP is free
    # near the fingers the palm is narrower than its +-31.6 mm bounds, and the fingertips thinner than 26 mm
    near_fingers = boxes[(gripper.box_parts() == gripper.PALM) & (boxes[:, 1, 2] > palm[1, 2] - 1e-9)]
    assert np.abs(near_fingers[:, :, 0]).max() < 0.025
    tips = boxes[(gripper.box_parts() == gripper.LEFT) & (boxes[:, 1, 2] > left[1, 2] - 1e-9)]
    assert (tips[:, 1, 1] - tips[:, 0, 1]).max() < 0.02
    with pytest.raises(ValueError):
        gripper.hand_boxes(0.09)


def test_collision_points_lie_on_the_surface_of_the_boxes():
    pts, parts = gripper.part_collision_points(0.06, 0.005)
    boxes = gripper.hand_boxes(0.06)
    assert 3000 < len(pts) < 4000
    assert np.array_equal(pts, gripper.collision_points(0.06, 0.005))
    assert gripper.points_in_boxes(pts.astype(np.float64), boxes + np.array([[-1e-6], [1e-6]])).all()
    for p in (gripper.PALM, gripper.LEFT, gripper.RIGHT):  # no point inside its own part
        own = boxes[gripper.box_parts() == p] + np.array([[1e-5], [-1e-5]])
        assert not gripper.points_in_boxes(pts[parts == p].astype(np.float64), own).any()
    # the fingers' points move rigidly with the opening
    wide, wide_parts = gripper.part_collision_points(0.08, 0.005)
    np.testing.assert_allclose(wide[wide_parts == gripper.LEFT] - [0, 0.01, 0], pts[parts == gripper.LEFT], atol=2e-6)
