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


def test_parts_micrometres_apart_merge_into_their_outer_surface():
    bar = meshes.split_bar((0.04, 0.03, 0.03), 3e-6)  # convex pieces a few micrometres apart
    kept, report_kept = repair(bar, "bar", merge_gap=0.0)
    merged, report = repair(bar, "bar", merge_gap=2e-5)
    outer_area = 2 * (0.08 * 0.03 * 2 + 0.03 * 0.03)  # the 8 x 3 x 3 cm bar's surface
    assert kept.surface_area() == pytest.approx(outer_area + 2 * 0.03 * 0.03, rel=1e-4)  # both inner faces kept
    assert len(kept.decompose()) == 2 and "parts" not in report_kept
    assert report["parts"] == 2 and report["merged_parts"] == 1 and len(merged.decompose()) == 1
    # the union of the parts, each grown by 20 um: the bar's surface and volume to within the gap
    assert merged.surface_area() == pytest.approx(outer_area, rel=2e-3)
    assert merged.volume() == pytest.approx((0.08 + 3e-6 + 4e-5) * (0.03 + 4e-5) ** 2, rel=1e-5)  # the grown bar
    box = np.asarray(merged.bounding_box())  # (min x, y, z, max x, y, z)
    lo, hi = box[:3], box[3:]
    np.testing.assert_allclose(hi - lo, [0.08 + 3e-6 + 4e-5, 0.03 + 4e-5, 0.03 + 4e-5], atol=1e-6)


def test_parts_farther_apart_than_the_gap_stay_apart():
    merged, report = repair(meshes.split_bar((0.04, 0.03, 0.03), 0.001), "apart", merge_gap=2e-5)
    assert report["merged_parts"] == 2
    assert merged.surface_area() == pytest.approx(2 * (0.04 * 0.03 * 4 + 2 * 0.03 * 0.03), rel=3e-3)


def _open_sphere(dent: bool):
    """An icosphere of 5 cm with the five faces round one vertex cut out (a hole that filling cannot close);
    ``dent`` pushes another vertex in, so that the part is not convex."""
    import trimesh

    s = meshes.sphere(0.05)
    v = s.vertices.copy()
    if dent:
        v[0] *= 0.3
    cut = trimesh.Trimesh(v, np.delete(s.faces, np.where((s.faces == 5).any(axis=1))[0], axis=0), process=False)
    cut.remove_unreferenced_vertices()
    return cut


def _plane(x0: float):
    import trimesh

    return trimesh.Trimesh([[x0, 0, 0], [x0 + 0.05, 0, 0], [x0 + 0.05, 0.05, 0], [x0, 0.05, 0.0]], [[0, 1, 2], [0, 2, 3]])


def test_a_part_that_cannot_be_closed_is_named():
    import trimesh

    both = trimesh.util.concatenate([_open_sphere(dent=True), meshes.box((0.02, 0.02, 0.02))])
    with pytest.raises(InputError, match=r"both \(part \d of 2\): cannot repair to a watertight mesh"):
        repair(both, "both", merge_gap=2e-5)
    with pytest.raises(InputError, match="every part is a sheet of faces with no volume"):
        repair(trimesh.util.concatenate([_plane(0.1), _plane(0.2)]), "sheets", merge_gap=2e-5)


def test_a_flat_sheet_part_is_dropped():
    import trimesh

    sphere = meshes.sphere(0.05)
    merged, report = repair(trimesh.util.concatenate([sphere, _plane(0.1)]), "fin", merge_gap=2e-5)
    assert report["dropped_flat_parts"] == 1 and report["merged_parts"] == 1
    # the sphere alone, grown by the gap (its Minkowski sum with a cube of half-side 20 um)
    assert sphere.volume < merged.volume() < sphere.volume + sphere.area * 2e-5 * 3 ** 0.5


def test_a_convex_part_with_a_hole_is_closed_by_its_hull():
    import trimesh

    cut = _open_sphere(dent=False)
    box = meshes.box((0.02, 0.02, 0.02))
    box.apply_translation((0.05, 0, 0))  # apart from the sphere: two solids
    merged, report = repair(trimesh.util.concatenate([cut, box]), "cut", merge_gap=2e-5)
    assert report["hull_closed_parts"] == 1 and report["merged_parts"] == 2
    hull = cut.convex_hull  # the sphere less the vertex of the cut
    assert hull.volume + 0.02 ** 3 < merged.volume() < hull.volume + 0.02 ** 3 + (hull.area + box.area) * 2e-5 * 3 ** 0.5


def test_edges_of_more_than_two_faces_are_counted_in_the_message():
    import trimesh

    a, b = meshes.box((0.02, 0.02, 0.02)), meshes.box((0.02, 0.02, 0.02))
    b.apply_translation((0.02, 0.02, 0.0))  # touching a along one vertical edge only
    both = trimesh.util.concatenate([a, b])
    with pytest.raises(InputError, match="edge uses beyond two faces"):
        repair(both, "edge", merge_gap=0.0)
    merged, report = repair(both, "edge", merge_gap=2e-5)  # parts closed one by one; the grown boxes overlap
    assert report["merged_parts"] == 1 and subdivide(merged, 0.004).is_watertight
