"""cpn_eval.nms: suppression over position and orientation."""
import math

import numpy as np

from cpn_data.geometry import random_rotation
from cpn_eval.nms import nms, rotation_distance


def _rz(t):
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _rx(t):
    c, s = math.cos(t), math.sin(t)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def test_rotation_distance_known_answers():
    I = np.eye(3)[None]
    np.testing.assert_allclose(rotation_distance(I, _rx(0.3)[None]), 0.3, atol=1e-7)
    np.testing.assert_allclose(rotation_distance(I, _rz(math.pi)[None]), 0.0, atol=1e-6)  # jaw symmetry
    np.testing.assert_allclose(rotation_distance(I, _rz(math.pi - 0.2)[None]), 0.2, atol=1e-6)
    np.testing.assert_allclose(rotation_distance(I, _rz(math.pi / 2)[None]), math.pi / 2, atol=1e-6)


def test_nearby_duplicates_suppressed():
    pos = np.array([[0, 0, 0], [0.005, 0, 0], [0.005, 0, 0], [0.1, 0, 0]])
    rot = np.stack([np.eye(3), _rx(0.1), _rx(1.2), np.eye(3)])
    kept = nms(pos, rot, radius=0.02, angle=math.radians(30))
    assert kept.tolist() == [0, 2, 3]  # 1 is a near copy of 0; 2 is turned by 69 deg; 3 is far
    assert nms(pos, rot, 0.02, math.radians(30), max_keep=2).tolist() == [0, 2]
    assert nms(np.zeros((0, 3)), np.zeros((0, 3, 3)), 0.02, 0.5).tolist() == []


def test_no_two_kept_within_radius_and_angle():
    rng = np.random.default_rng(0)
    pos = rng.uniform(0, 0.05, size=(300, 3))
    rot = np.stack([random_rotation(rng) for _ in range(300)])
    radius, angle = 0.02, math.radians(30)
    kept = nms(pos, rot, radius, angle)
    assert 1 < len(kept) < 300 and kept[0] == 0
    d = np.linalg.norm(pos[kept, None] - pos[None, kept], axis=-1)
    a = rotation_distance(rot[kept], rot[kept])
    close = (d < radius) & (a < angle)
    np.fill_diagonal(close, False)
    assert not close.any()
    # every dropped grasp has a better kept one close to it
    dropped = np.setdiff1d(np.arange(300), kept)
    d = np.linalg.norm(pos[dropped, None] - pos[None, kept], axis=-1)
    a = rotation_distance(rot[dropped], rot[kept])
    better = kept[None, :] < dropped[:, None]
    assert (((d < radius) & (a < angle)) & better).any(axis=1).all()
