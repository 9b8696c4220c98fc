"""Mesh checks, repair and subdivision."""
import numpy as np
import pytest

from cpn_data.errors import InputError
from cpn_data.mesh import check_mesh, repair, subdivide, vertex_areas
from tests import meshes


def test_soup_with_a_hole_is_repaired():
    broken = meshes.soup(meshes.box((0.04, 0.05, 0.06)), drop_faces=1)
    assert not broken.is_watertight
    solid, report = repair(broken, "soup")
    assert report["welded"] and report["filled_holes"]
    assert solid.volume() == pytest.approx(0.04 * 0.05 * 0.06, rel=1e-6)


def test_inverted_mesh_is_turned_outward():
    m = meshes.box((0.03, 0.03, 0.03))
    m.invert()
    solid, _ = repair(m, "inverted")
    assert solid.volume() == pytest.approx(0.03 ** 3, rel=1e-6)


def test_subdivision_edges_and_normals():
    solid, _ = repair(meshes.sphere(0.06), "sphere")
    mesh = subdivide(solid, 0.004)
    assert mesh.is_watertight
    assert mesh.edges_unique_length.max() < 0.004 * 1.6
    assert len(mesh.vertices) > 500
    outward = np.einsum("ij,ij->i", mesh.vertex_normals, mesh.vertices / np.linalg.norm(mesh.vertices, axis=1)[:, None])
    assert outward.min() > 0.95
    assert vertex_areas(mesh).sum() == pytest.approx(mesh.area)


@pytest.mark.parametrize("vertices, message", [
    (np.zeros((0, 3)), "empty"),
    (np.array([[0, 0, 0], [np.nan, 0, 0], [0, 1, 0.0]]), "non-finite"),
    (np.array([[0, 0, 0], [50.0, 0, 0], [0, 50.0, 0]]), "millimetres"),
])
def test_bad_meshes_give_one_clear_reason(vertices, message):
    import trimesh

    faces = np.zeros((0, 3), dtype=int) if len(vertices) == 0 else np.array([[0, 1, 2]])
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    with pytest.raises(InputError, match=message):
        check_mesh(mesh, "bad.obj", mm_extent=2.0, min_extent=0.005)


def test_open_surface_is_rejected_with_reason():
    import trimesh

    plane = trimesh.Trimesh([[0, 0, 0], [0.05, 0, 0], [0.05, 0.05, 0], [0, 0.05, 0.0]], [[0, 1, 2], [0, 2, 3]])
    plane.faces = plane.faces  # a flat open patch: filling holes cannot close it into a solid
    with pytest.raises(InputError, match="plane"):
        repair(plane, "plane")
