"""Mesh preparation for labelling: checks, repair to a watertight manifold, subdivision.

A mesh from the wild (a triangle soup, holes, flipped faces) is welded and
hole-filled with trimesh, then handed to manifold3d, which accepts only a
closed, oriented 2-manifold. What manifold3d rejects is reported with its
reason. Subdivision uses manifold3d's ``refine_to_length`` so that every edge
ends up near ``max_edge`` and vertices are dense and roughly uniform.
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


def repair(mesh: trimesh.Trimesh, name: str) -> tuple[mf.Manifold, dict]:
    """Make ``mesh`` a watertight, outward-oriented manifold.

    Steps: weld duplicate vertices, drop degenerate and duplicate faces, fill
    holes, fix winding and orientation; then build a manifold3d.Manifold.
    Returns (manifold, report) where report says what was done; raises
    InputError with the reason when the mesh cannot be repaired.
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
    if not m.is_watertight:
        trimesh.repair.fill_holes(m)
        report["filled_holes"] = True
    if not m.is_watertight:
        open_edges = int(len(trimesh.grouping.group_rows(m.edges_sorted, require_count=1)))
        raise InputError(f"{name}: cannot repair to a watertight mesh ({open_edges} open edges remain)")
    trimesh.repair.fix_winding(m)
    trimesh.repair.fix_inversion(m, multibody=True)
    solid = _to_manifold(m)
    status = solid.status()
    if status != mf.Error.NoError:
        raise InputError(f"{name}: manifold3d rejects the repaired mesh ({status.name})")
    if solid.volume() <= 0:
        raise InputError(f"{name}: repaired mesh encloses no volume")
    return solid, report


def subdivide(solid: mf.Manifold, max_edge: float) -> trimesh.Trimesh:
    """Refine a manifold so edges are about ``max_edge`` metres; returns a watertight trimesh.

    Vertex normals of the result (``mesh.vertex_normals``) point outward.
    """
    mesh = _from_manifold(solid.refine_to_length(max_edge))
    mesh.merge_vertices()
    if not mesh.is_watertight:  # pragma: no cover - manifold output is closed
        raise InputError("subdivided mesh is not watertight")
    return mesh


def vertex_areas(mesh: trimesh.Trimesh) -> np.ndarray:
    """(V,) surface area attributed to each vertex (a third of each adjacent face), m^2."""
    areas = np.zeros(len(mesh.vertices))
    np.add.at(areas, mesh.faces.ravel(), np.repeat(mesh.area_faces / 3.0, 3))
    return areas
