"""Rotations, quaternions (x, y, z, w) and grasp frames."""
import numpy as np

from cpn_data.geometry import (approach_basis, approach_directions, grasp_frames, invert_transform,
                               make_transform, matrix_to_quat, quat_to_matrix, random_rotation,
                               transform_points)


def test_quaternion_known_answer_and_round_trip():
    q = np.array([0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)])  # 90 deg about z
    np.testing.assert_allclose(quat_to_matrix(q) @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    rng = np.random.default_rng(0)
    for _ in range(50):
        R = random_rotation(rng)
        np.testing.assert_allclose(quat_to_matrix(matrix_to_quat(R)), R, atol=1e-9)


def test_transform_round_trip():
    rng = np.random.default_rng(1)
    T = make_transform(random_rotation(rng), rng.normal(size=3))
    p = rng.normal(size=(10, 3))
    np.testing.assert_allclose(transform_points(invert_transform(T), transform_points(T, p)), p, atol=1e-12)


def test_approach_basis_is_orthonormal_and_top_down_first():
    rng = np.random.default_rng(2)
    g = rng.normal(size=(100, 3))
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    g[0] = [0, 0, 1]
    e1, e2 = approach_basis(g)
    for a, b in [(e1, e2), (e1, g), (e2, g)]:
        np.testing.assert_allclose(np.sum(a * b, axis=1), 0, atol=1e-9)
    np.testing.assert_allclose(np.cross(e1, e2), g, atol=1e-9)
    horizontal = np.array([[1.0, 0, 0]])
    np.testing.assert_allclose(approach_basis(horizontal)[0], [[0, 0, -1]], atol=1e-12)
    dirs = approach_directions(horizontal, 4)
    np.testing.assert_allclose(dirs[0, 0], [0, 0, -1], atol=1e-12)


def test_grasp_frame_axes():
    p1, p2 = np.array([[0.0, -0.02, 0.1]]), np.array([[0.0, 0.02, 0.1]])
    T = grasp_frames(p1, p2, np.array([[0.0, 0.0, -1.0]]))[0]
    np.testing.assert_allclose(T[:3, 3], [0, 0, 0.1])
    np.testing.assert_allclose(T[:3, 1], [0, 1, 0])
    np.testing.assert_allclose(T[:3, 2], [0, 0, -1])
    np.testing.assert_allclose(T[:3, 0], np.cross(T[:3, 1], T[:3, 2]))
    assert np.linalg.det(T[:3, :3]) > 0.999
