"""Mesh preparation for labelling: checks, repair to a watertight manifold, subdivision.

A mesh from the wild (a triangle soup, holes, flipped faces) is welded and
hole-filled with trimesh, then handed to manifold3d, which accepts only a
closed, oriented 2-manifold. What manifold3d rejects is reported with its
reason. Subdivision uses manifold3d's ``refine_to_length`` so that every edge
ends up near ``max_edge`` and vertices are dense and roughly uniform.

Many meshes are several closed parts that only touch: pybullet's procedural
objects are unions of convex pieces a few micrometres apart. Kept as they are,
the faces where parts meet lie inside the object, and labels sampled there, or
rays that stop there, describe no surface a hand can touch. With a merge gap
(``objects.merge_gap``) each part is made closed and outward on its own, a
convex part grows by the gap (its Minkowski sum with a cube of that half-side),
and manifold3d joins the parts into their union, which has the outer surface
only. Two kinds of part that do not close on their own are mended there: a
sheet of faces with no volume (a stray triangle, a face split off its piece)
is dropped, and a convex part with a hole is closed by its convex hull.
"""
from __future__ import annotations

import manifold3d as mf
import numpy as np
import trimesh

from cpn_data.errors import InputError


def check_mesh(mesh: trimesh.Trimesh, name: str, mm_extent: float, min_extent: float) -> None:
    """Reject non-finite coordinates and meshes of implausible size (one clear reason each)."""
    v = np.asarray(mesh.vertices)
    if len(v) == 0 or len(mesh.faces) == 0:
        raise InputError(f"{name}: empty mesh")
    if not np.isfinite(v).all():
        raise InputError(f"{name}: non-finite vertex coordinates (NaN or inf)")
    extent = float(np.ptp(v, axis=0).max())
    if extent > mm_extent:
        raise InputError(f"{name}: largest extent {extent:.1f} m looks like millimetres; "
                         f"pass --scale 0.001 (or set objects.scale)")
    if extent < min_extent:
        raise InputError(f"{name}: largest extent {extent:.4f} m is smaller than objects.min_extent")


def _to_manifold(mesh: trimesh.Trimesh) -> mf.Manifold:
    m = mf.Manifold(mf.Mesh(vert_properties=np.asarray(mesh.vertices, dtype=np.float32),
                            tri_verts=np.asarray(mesh.faces, dtype=np.uint32)))
    return m


def _from_manifold(m: mf.Manifold) -> trimesh.Trimesh:
    out = m.to_mesh()
    return trimesh.Trimesh(np.asarray(out.vert_properties)[:, :3].astype(np.float64),
                           np.asarray(out.tri_verts, dtype=np.int64), process=False)


# Unit cube corners: a convex part's Minkowski sum with a cube of half-side g is the hull of its vertices
# moved by g times each corner.
_CUBE_CORNERS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
# A part of a several-part mesh whose vertices lie within this distance (m) of one plane has no volume; one whose
# vertices lie within it of their convex hull's surface is convex.
_FLAT_TOL = 1e-6


def _close(m: trimesh.Trimesh, name: str, report: dict) -> trimesh.Trimesh:
    """Fill holes, then fix winding and orientation; InputError naming what stays open.

    An edge of more than two faces (two parts sharing it) is not watertight either: the message counts both.
    """
    if not m.is_watertight:
        trimesh.repair.fill_holes(m)
        report["filled_holes"] = True
    if not m.is_watertight:
        edges = len(trimesh.grouping.group_rows(m.edges_sorted, require_count=1))
        extra = len(m.edges_sorted) - 2 * len(m.edges_unique) + edges  # uses of edges beyond two faces
        why = ", ".join(([f"{edges} open edges remain"] if edges else [])
                        + ([f"{extra} edge uses beyond two faces"] if extra else []))
        raise InputError(f"{name}: cannot repair to a watertight mesh ({why})")
    trimesh.repair.fix_winding(m)
    trimesh.repair.fix_inversion(m, multibody=True)
    return m


def _close_part(part: trimesh.Trimesh, name: str, report: dict) -> trimesh.Trimesh | None:
    """One part of a several-part mesh, closed as by :func:`_close`; where that fails, None for a sheet of
    faces with no volume (dropped) and the convex hull of a convex part with a hole; else its InputError."""
    try:
        return _close(part, name, report)
    except InputError:
        v = np.asarray(part.vertices)
        if len(v) < 4 or np.linalg.svd(v - v.mean(axis=0), compute_uv=False)[-1] <= _FLAT_TOL:
            report["dropped_flat_parts"] = report.get("dropped_flat_parts", 0) + 1
            return None
        hull = trimesh.convex.convex_hull(v)
        offsets = (hull.face_normals * hull.triangles[:, 0]).sum(axis=1)  # (H,) the hull's planes n . x = offset
        inside = (offsets[:, None] - hull.face_normals @ v.T).min(axis=0)  # (V,) each vertex's depth in the hull, m
        if inside.max() > _FLAT_TOL:  # a vertex off the hull's surface: the part is not convex
            raise
        report["hull_closed_parts"] = report.get("hull_closed_parts", 0) + 1
        return hull


def _manifold(m: trimesh.Trimesh, name: str) -> mf.Manifold:
    try:
        solid = _to_manifold(m)
    except Exception as exc:  # manifold3d raises for input that is not a 2-manifold
        raise InputError(f"{name}: manifold3d rejects the repaired mesh ({exc})") from None
    if solid.status() != mf.Error.NoError:
        raise InputError(f"{name}: manifold3d rejects the repaired mesh ({solid.status().name})")
    return solid


def _grown(part: trimesh.Trimesh, gap: float) -> trimesh.Trimesh:
    """A convex ``part`` grown by ``gap`` (m; its Minkowski sum with a cube of half-side gap); others as they are."""
    try:
        hull = part.convex_hull
    except Exception:  # qhull fails on a flat part
        return part
    if hull.volume <= 0 or abs(part.volume) < 0.999 * hull.volume:
        return part
    return trimesh.convex.convex_hull((np.asarray(part.vertices)[:, None] + gap * _CUBE_CORNERS).reshape(-1, 3))


def repair(mesh: trimesh.Trimesh, name: str, merge_gap: float = 0.0) -> tuple[mf.Manifold, dict]:
    """Make ``mesh`` a watertight, outward-oriented manifold.

    Steps: weld duplicate vertices, drop degenerate and duplicate faces, fill
    holes, fix winding and orientation; then build a manifold3d.Manifold.
    With ``merge_gap`` > 0 (m) and a mesh of several parts (connected sets
    of faces) this is done for each part on its own, convex parts grow by the
    gap, and the result is the parts' union (module docstring): parts closer
    than twice the gap join and the faces between them go; a mesh of one part
    is repaired as it is; a part that stays open is dropped if it is a flat
    sheet and closed by its hull if it is convex (``dropped_flat_parts``,
    ``hull_closed_parts``). Returns (manifold, report) where report says what
    was done (for several parts: ``parts`` in, ``merged_parts`` out);
    raises InputError with the reason when the mesh cannot be repaired.
    """
    report = {"input_vertices": int(len(mesh.vertices)), "input_faces": int(len(mesh.faces))}
    m = trimesh.Trimesh(np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces), process=False)
    m.merge_vertices(digits_vertex=7)
    m.update_faces(m.nondegenerate_faces(height=1e-10))
    m.update_faces(m.unique_faces())
    m.remove_unreferenced_vertices()
    report["welded"] = bool(len(m.vertices) != report["input_vertices"])
    if len(m.faces) == 0:
        raise InputError(f"{name}: no non-degenerate triangles")
    parts = m.split(only_watertight=False) if merge_gap > 0 else [m]
    if len(parts) > 1:
        names = [f"{name} (part {k + 1} of {len(parts)})" for k in range(len(parts))]
        closed = [(c, n) for c, n in ((_close_part(p, n, report), n) for p, n in zip(parts, names)) if c is not None]
        if not closed:
            raise InputError(f"{name}: every part is a sheet of faces with no volume")
        solid = mf.Manifold.batch_boolean([_manifold(_grown(c, merge_gap), n) for c, n in closed], mf.OpType.Add)
        report.update(parts=len(parts), merged_parts=len(solid.decompose()))
    else:
        solid = _manifold(_close(m, name, report), name)
    if solid.volume() <= 0:
        raise InputError(f"{name}: repaired mesh encloses no volume")
    return solid, report


def subdivide(solid: mf.Manifold, max_edge: float) -> trimesh.Trimesh:
    """Refine a manifold so edges are about ``max_edge`` metres; returns a watertight trimesh.

    Vertex normals of the result (``mesh.vertex_normals``) point outward.
    """
    refined = _from_manifold(solid.refine_to_length(max_edge))
    mesh = refined.copy()
    mesh.merge_vertices()
    if not mesh.is_watertight:  # two parts of a union touching at an edge or a point share its position only
        mesh = refined
    if not mesh.is_watertight:  # pragma: no cover - manifold output is closed
        raise InputError("subdivided mesh is not watertight")
    return mesh


def vertex_areas(mesh: trimesh.Trimesh) -> np.ndarray:
    """(V,) surface area attributed to each vertex (a third of each adjacent face), m^2."""
    areas = np.zeros(len(mesh.vertices))
    np.add.at(areas, mesh.faces.ravel(), np.repeat(mesh.area_faces / 3.0, 3))
    return areas
