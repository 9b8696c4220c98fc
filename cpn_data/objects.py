"""Object sets: where the meshes to label and to drop in scenes come from.

``--objects`` takes a built-in set name or a folder:

- ``primitives``: 191 shapes generated in code (:mod:`cpn_data.primitives`).
- ``procedural``: the 1000 procedural objects shipped with pybullet
  (``pybullet_data/random_urdfs/NNN/NNN.urdf``); ``procedural-train`` is
  000-899 and ``procedural-test`` 900-999 (a fixed split by number). Their
  URDF mesh scale is applied, times ``objects.procedural_scale``.
- a folder of ``.obj``/``.stl``/``.ply`` meshes, or of VGN-style URDFs (a
  ``.urdf`` naming a collision and a visual mesh; when a folder holds URDFs
  only they are used), times ``objects.scale``.
"""
from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cpn_data.errors import InputError

BUILTIN_SETS = ("primitives", "procedural", "procedural-train", "procedural-test")
PROCEDURAL_TRAIN = range(0, 900)
PROCEDURAL_TEST = range(900, 1000)
MESH_SUFFIXES = (".obj", ".stl", ".ply")


@dataclass(frozen=True)
class ObjectSpec:
    """One object: ``name`` (id of labels/<name>.h5), ``source`` (where it comes from),
    ``kind`` (primitive | mesh | urdf), ``path`` (file or primitive name), ``scale`` (applied on load)."""

    name: str
    source: str
    kind: str
    path: str
    scale: float = 1.0


def _safe_name(stem: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]", "_", stem)


def _procedural(cfg, numbers) -> list[ObjectSpec]:
    from cpn_data.gripper import pybullet_data_path

    root = pybullet_data_path() / "random_urdfs"
    specs = []
    for k in numbers:
        urdf = root / f"{k:03d}" / f"{k:03d}.urdf"
        specs.append(ObjectSpec(f"procedural_{k:03d}", f"pybullet_data/random_urdfs/{k:03d}/{k:03d}.urdf",
                                "urdf", str(urdf), cfg.objects.procedural_scale))
    return specs


def held_out_names(names) -> list[str]:
    """The names among ``names`` that belong to ``procedural-test``, the set kept out of training."""
    test = {f"procedural_{k:03d}" for k in PROCEDURAL_TEST}
    return sorted({n for n in names if n in test})


def resolve_objects(cfg, spec: str) -> list[ObjectSpec]:
    """The objects of a set name or folder, in a fixed order (item k is the k-th)."""
    if spec == "primitives":
        from cpn_data.primitives import primitive_names

        return [ObjectSpec(n, f"primitives/{n}", "primitive", n, 1.0) for n in primitive_names()]
    if spec == "procedural":
        return _procedural(cfg, range(0, 1000))
    if spec == "procedural-train":
        return _procedural(cfg, PROCEDURAL_TRAIN)
    if spec == "procedural-test":
        return _procedural(cfg, PROCEDURAL_TEST)
    folder = Path(spec)
    if not folder.is_dir():
        raise InputError(f"--objects {spec}: not a built-in set ({', '.join(BUILTIN_SETS)}) nor a folder")
    urdfs = sorted(folder.glob("*.urdf"))
    files = urdfs or sorted(p for p in folder.iterdir() if p.suffix.lower() in MESH_SUFFIXES)
    if not files:
        raise InputError(f"--objects {spec}: no .urdf, .obj, .stl or .ply files in the folder")
    kind = "urdf" if urdfs else "mesh"
    specs, seen = [], set()
    for f in files:
        name = _safe_name(f.stem)
        if name in seen:
            raise InputError(f"--objects {spec}: two files give the object name '{name}'")
        seen.add(name)
        specs.append(ObjectSpec(name, str(f), kind, str(f), cfg.objects.scale))
    return specs


def urdf_mesh(path: Path) -> tuple[Path, np.ndarray]:
    """(mesh file, (3,) scale) of a URDF's collision geometry (visual if it has none)."""
    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError) as exc:
        raise InputError(f"{path}: unreadable URDF ({exc})") from None
    for tag in ("collision", "visual"):
        mesh = root.find(f".//{tag}/geometry/mesh")
        if mesh is not None and mesh.get("filename"):
            name = re.sub(r"^package://", "", mesh.get("filename"))
            scale = np.array([float(s) for s in mesh.get("scale", "1 1 1").split()], dtype=np.float64)
            if scale.size == 1:
                scale = np.repeat(scale, 3)
            return path.parent / name, scale
    raise InputError(f"{path}: URDF names no collision or visual mesh")


def _check_format(path: Path) -> None:
    """InputError if the file's bytes cannot be a mesh of its suffix (before trimesh guesses at them).

    A binary STL is an 80-byte header, a uint32 triangle count and 50 bytes per
    triangle; an ASCII STL and an OBJ are text; a PLY starts with ``ply``.
    """
    data = path.read_bytes()
    suffix = path.suffix.lower()
    if suffix == ".stl":
        binary = len(data) >= 84 and len(data) == 84 + 50 * int.from_bytes(data[80:84], "little")
        if not binary and not (data.lstrip().startswith(b"solid") and _is_text(data)):
            raise InputError(f"{path}: not an STL mesh (neither a binary STL, whose size matches its triangle "
                             f"count, nor ASCII text starting with 'solid')")
    elif suffix == ".obj" and not _is_text(data):
        raise InputError(f"{path}: not an OBJ mesh (not text)")
    elif suffix == ".ply" and not data.startswith(b"ply"):
        raise InputError(f"{path}: not a PLY mesh (does not start with 'ply')")


def _is_text(data: bytes) -> bool:
    try:
        data.decode("utf-8")
    except UnicodeDecodeError:
        return False
    return b"\x00" not in data


def load_object_mesh(spec: ObjectSpec):
    """Load an object as a trimesh in metres with ``spec.scale`` applied (not yet repaired).

    Raises InputError for a missing, unreadable or empty file.
    """
    import trimesh

    if spec.kind == "primitive":
        from cpn_data.primitives import primitive_mesh

        return primitive_mesh(spec.path)
    scale = np.full(3, spec.scale)
    path = Path(spec.path)
    if spec.kind == "urdf":
        path, urdf_scale = urdf_mesh(path)
        scale = scale * urdf_scale
    if not path.is_file():
        raise InputError(f"{path}: mesh file not found")
    if path.stat().st_size == 0:
        raise InputError(f"{path}: empty mesh file")
    _check_format(path)
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many kinds for a bad file
        raise InputError(f"{path}: unreadable mesh ({type(exc).__name__}: {exc})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0 or len(mesh.vertices) == 0:
        raise InputError(f"{path}: mesh has no triangles")
    mesh = trimesh.Trimesh(np.asarray(mesh.vertices, dtype=np.float64) * scale, np.asarray(mesh.faces),
                           process=False)
    return mesh


def list_objects(cfg, spec: str) -> list[str]:
    """Lines 'name  extent_x x extent_y x extent_z mm  source' for ``cpn objects``."""
    lines = []
    for s in resolve_objects(cfg, spec):
        try:
            mesh = load_object_mesh(s)
            ext = mesh.extents
            note = ""
            if np.isfinite(ext).all() and ext.max() > cfg.objects.mm_extent:
                note = "  (looks like millimetres: use --scale 0.001)"
            size = " x ".join(f"{1000 * e:6.1f}" for e in ext) + " mm"
        except InputError as exc:
            size, note = "unreadable", f"  ({exc})"
        lines.append(f"{s.name:32s} {size}  {s.source}{note}")
    lines.append(f"{len(lines)} objects")
    return lines
