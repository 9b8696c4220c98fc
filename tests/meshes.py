"""Fixture factories: tiny meshes and mesh files built in code (no binary fixtures)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh


def sphere(diameter: float) -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions=3, radius=diameter / 2)


def box(extents) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=extents)


def split_bar(extents, gap: float) -> trimesh.Trimesh:
    """Two boxes of ``extents`` (m) side by side along x, ``gap`` (m) apart, centred on the origin: a bar
    twice as long in x made of two closed parts (as pybullet's procedural objects are made of touching pieces)."""
    a, b = box(extents), box(extents)
    a.apply_translation((-(extents[0] + gap) / 2, 0, 0))
    b.apply_translation(((extents[0] + gap) / 2, 0, 0))
    return trimesh.util.concatenate([a, b])


def soup(mesh: trimesh.Trimesh, drop_faces: int = 0) -> trimesh.Trimesh:
    """The same surface as an unwelded triangle soup (3 vertices per face), minus some faces."""
    tri = mesh.triangles[drop_faces:]
    return trimesh.Trimesh(tri.reshape(-1, 3), np.arange(len(tri) * 3).reshape(-1, 3), process=False)


def write_obj(mesh: trimesh.Trimesh, path: Path) -> Path:
    """Write vertices and faces as a plain OBJ (no processing, NaNs kept)."""
    path = Path(path)
    lines = [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in np.asarray(mesh.vertices, dtype=float)]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in np.asarray(mesh.faces)]
    path.write_text("\n".join(lines) + "\n")
    return path


def write_urdf(path: Path, mesh_name: str, scale: float) -> Path:
    path = Path(path)
    path.write_text(f"""<robot name="{path.stem}"><link name="base">
  <visual><geometry><mesh filename="{mesh_name}" scale="{scale} {scale} {scale}"/></geometry></visual>
  <collision><geometry><mesh filename="{mesh_name}" scale="{scale} {scale} {scale}"/></geometry></collision>
</link></robot>
""")
    return path
