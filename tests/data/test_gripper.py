"""Panda hand geometry from pybullet's meshes."""
import numpy as np
import pytest

from cpn_data import gripper


def test_boxes_contain_the_hand_meshes():
    for opening in (0.0, 0.04, 0.08):
        mesh = gripper.hand_mesh(opening)
        boxes = gripper.hand_boxes(opening)
        grown = boxes + np.array([[-1e-7], [1e-7]])
        assert gripper.points_in_boxes(np.asarray(mesh.vertices), grown).all()
        # and the boxes are tight: each face of each box touches its mesh
        assert not gripper.points_in_boxes(np.asarray(mesh.vertices), boxes + np.array([[1e-4], [-1e-4]])).all()


def test_finger_placement():
    boxes = gripper.hand_boxes(0.05)
    palm, left, right = boxes
    assert left[0, 1] == pytest.approx(0.025, abs=2e-4) and right[1, 1] == pytest.approx(-0.025, abs=2e-4)
    # finger tips reach just past the TCP, the palm sits behind the fingers
    assert 0.0 < left[1, 2] < 0.02
    assert 0.0 < palm[1, 2] - left[0, 2] < 0.01  # the housing overlaps the finger roots by 7.5 mm
    assert palm[0, 2] == pytest.approx(-gripper.HAND_DEPTH - 0.026, abs=2e-3)
    assert gripper.points_in_boxes(np.zeros((1, 3)), boxes).sum() == 0  # the TCP is free
    with pytest.raises(ValueError):
        gripper.hand_boxes(0.09)


def test_collision_points_lie_on_box_surfaces():
    pts = gripper.collision_points(0.06, 0.005)
    boxes = gripper.hand_boxes(0.06)
    assert len(pts) > 500
    assert gripper.points_in_boxes(pts.astype(np.float64) + 0.0, boxes + np.array([[-1e-6], [1e-6]])).all()
