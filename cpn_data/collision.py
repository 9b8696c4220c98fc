"""Collision shapes of dynamic objects: convex parts of the labelled mesh, computed once and cached.

A dynamic mesh body in PyBullet collides as the convex hull of its mesh, so a
mug would have its opening filled. Concave objects are split into convex parts
with PyBullet's own V-HACD (``pybullet.vhacd``); an object whose volume is
nearly that of its hull is kept as the hull alone. The parts are written as one
OBJ with an ``o`` group per part (PyBullet makes a compound of their hulls),
next to the labels: ``labels/<object>.collision.obj``. The first line holds a
key of the mesh and the settings, so a cache made from other geometry is
rebuilt, and concurrent workers take a file lock per object
(``.collision_locks/<object>.lock``) so an object is decomposed once while
other workers decompose other objects.

Why V-HACD by default and not CoACD: pybullet ships it (no extra dependency)
and it takes about 1 s per object (resolution 200k, concavity 0.001), against
1.5-25 s for CoACD (measured on primitives and pybullet's procedural objects).
CoACD's parts are tighter (about 10-35 % of the object's volume added, against
10-45 % for V-HACD and 60-100 % for the plain hull); for settling objects in a
tray, the only use of these shapes (grasp labels and the hand checks use the
exact mesh), V-HACD is good enough. ``scene.decomposition = "coacd"`` switches
when the coacd package is installed.
"""
from __future__ import annotations

import fcntl
import hashlib
import os
import tempfile
from pathlib import Path

import numpy as np
import trimesh

from cpn_data.errors import InputError

CACHE_VERSION = 1
SUFFIX = ".collision.obj"
LOCK_DIR = ".collision_locks"  # one lock file per object: workers decompose different objects at once


def _key(vertices: np.ndarray, faces: np.ndarray, settings: dict) -> str:
    h = hashlib.sha1()
    h.update(np.ascontiguousarray(vertices, dtype=np.float32).tobytes())
    h.update(np.ascontiguousarray(faces, dtype=np.int32).tobytes())
    h.update(f"v{CACHE_VERSION} {sorted(settings.items())}".encode())
    return h.hexdigest()


def convex_parts(vertices: np.ndarray, faces: np.ndarray, method: str = "vhacd", convex_ratio: float = 0.97,
                 resolution: int = 200000, concavity: float = 0.001, threshold: float = 0.05) -> list[trimesh.Trimesh]:
    """Convex parts covering a watertight mesh.

    vertices: (V, 3), faces: (F, 3), object frame, metres. Returns convex
    trimeshes: the hull alone when volume / hull volume >= ``convex_ratio``;
    else, for method "vhacd", V-HACD's parts (``resolution`` voxels, maximum
    ``concavity``), for "coacd", CoACD's (concavity ``threshold``; needs the
    coacd package). The hull when the decomposition gives nothing.
    """
    mesh = trimesh.Trimesh(np.asarray(vertices, dtype=np.float64), np.asarray(faces), process=False)
    hull = mesh.convex_hull
    if hull.volume <= 0 or abs(mesh.volume) / hull.volume >= convex_ratio:
        return [hull]
    if method == "coacd":
        try:
            import coacd
        except ImportError:
            raise InputError("scene.decomposition = 'coacd' needs the coacd package (pip install coacd)") from None
        coacd.set_log_level("error")
        parts = [trimesh.Trimesh(v, f, process=False)
                 for v, f in coacd.run_coacd(coacd.Mesh(mesh.vertices, mesh.faces), threshold=threshold)]
    elif method == "vhacd":
        from cpn_data.bullet import pybullet, quiet_fd

        with tempfile.TemporaryDirectory() as tmp:
            src, dst, log = (Path(tmp) / n for n in ("in.obj", "out.obj", "log.txt"))
            mesh.export(src)
            with quiet_fd(1):  # V-HACD prints progress bars
                pybullet.vhacd(str(src), str(dst), str(log), resolution=int(resolution), concavity=float(concavity))
            parts = _read_parts(dst) if dst.is_file() else []
    else:
        raise InputError(f"scene.decomposition must be vhacd or coacd, got '{method}'")
    parts = [p.convex_hull for p in parts if len(p.vertices) >= 4 and p.convex_hull.volume > 0]
    return parts or [hull]


def _read_parts(path: Path) -> list[trimesh.Trimesh]:
    """The ``o`` groups of an OBJ file as separate meshes (vertex indices are global)."""
    verts, groups = [], []
    for line in path.read_text().splitlines():
        if line.startswith("v "):
            verts.append([float(x) for x in line.split()[1:4]])
        elif line.startswith("o ") or (line.startswith("f ") and not groups):
            groups.append([])
        if line.startswith("f "):
            groups[-1].append([int(x.split("/")[0]) - 1 for x in line.split()[1:4]])
    verts = np.asarray(verts, dtype=np.float64)
    out = []
    for g in groups:
        if g:
            f = np.asarray(g)
            used, inv = np.unique(f, return_inverse=True)
            out.append(trimesh.Trimesh(verts[used], inv.reshape(-1, 3), process=False))
    return out


def _write_parts(path: Path, parts: list[trimesh.Trimesh], key: str) -> None:
    lines = [f"# cpn collision key={key}", f"# {len(parts)} convex parts"]
    offset = 1
    for i, part in enumerate(parts):
        lines.append(f"o part_{i}")
        lines += [f"v {x:.7f} {y:.7f} {z:.7f}" for x, y, z in part.vertices]
        lines += [f"f {a + offset} {b + offset} {c + offset}" for a, b, c in part.faces]
        offset += len(part.vertices)
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, path)


def _cached_key(path: Path) -> str | None:
    try:
        with open(path) as f:
            first = f.readline().strip()
    except OSError:
        return None
    return first.split("key=", 1)[1] if "key=" in first else None


def collision_file(name: str, vertices: np.ndarray, faces: np.ndarray, cache_dirs: list[Path], **settings) -> Path:
    """Path of the cached convex decomposition of object ``name``; computed if missing or stale.

    cache_dirs: folders tried in order (the labels folder, then a fallback for a
    read-only labels folder); settings: keyword arguments of :func:`convex_parts`,
    part of the cache key. Returns ``<dir>/<name>.collision.obj``.
    """
    key = _key(vertices, faces, settings)
    for d in cache_dirs:
        path = Path(d) / f"{name}{SUFFIX}"
        if _cached_key(path) == key:
            return path
    last_error = None
    for d in cache_dirs:
        path = Path(d) / f"{name}{SUFFIX}"
        try:
            (path.parent / LOCK_DIR).mkdir(parents=True, exist_ok=True)
            with open(path.parent / LOCK_DIR / f"{name}.lock", "w") as lock:  # one decomposition per object
                fcntl.flock(lock, fcntl.LOCK_EX)
                if _cached_key(path) != key:  # another worker may have written it meanwhile
                    _write_parts(path, convex_parts(vertices, faces, **settings), key)
            return path
        except OSError as exc:  # read-only folder: try the next one
            last_error = exc
    raise OSError(f"cannot write a collision shape for {name} in {[str(d) for d in cache_dirs]}: {last_error}")


def num_parts(path: Path) -> int:
    """How many convex parts a collision OBJ holds."""
    return sum(1 for line in Path(path).read_text().splitlines() if line.startswith("o "))
