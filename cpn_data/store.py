"""HDF5 store: the only code that knows the dataset names of cpn's files.

Formats (see README "File formats"):

- ``labels/<object>.h5``: :class:`ObjectLabels` (``LABELS_FORMAT``)
- ``scenes/<scene>.h5``: :class:`SceneData` (``SCENE_FORMAT``)

Files are written to a temporary name and renamed when complete, so a killed
run never leaves a half-written file under the final name.
"""
from __future__ import annotations

import contextlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from cpn_data.errors import InputError

LABELS_FORMAT = 1
# Scene files: 2 adds pairs/<n>/pos|neg, the pairs of tsdf/<n> (filtered by the clean TSDF of those n
# views); version 1 files (pairs/pos|neg only) are still read.
SCENE_FORMAT = 2
SCENE_FORMATS_READ = (1, 2)
_GZIP = dict(compression="gzip", compression_opts=4, shuffle=True)


@contextlib.contextmanager
def atomic_h5(path: Path):
    """Open ``path``.tmp for writing; rename it to ``path`` only if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with h5py.File(tmp, "w", track_order=True) as f:
            yield f
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _put(group, name: str, data: np.ndarray, dtype) -> None:
    data = np.asarray(data, dtype=dtype)
    opts = _GZIP if data.size > 0 and data.ndim > 0 else {}
    group.create_dataset(name, data=data, **opts)


@contextlib.contextmanager
def _open(path: Path, kind: str):
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: {kind} file not found")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise InputError(f"{path}: not a readable HDF5 {kind} file ({exc.__class__.__name__})") from None
    try:
        _check_kind(f, path, kind)
        yield f
    except KeyError as exc:
        raise InputError(f"{path}: corrupt {kind} file, missing {exc}") from None
    except (OSError, RuntimeError) as exc:  # h5py's errors for damaged data, e.g. a wrong B-tree signature
        raise InputError(f"{path}: damaged {kind} file ({exc})") from None
    finally:
        f.close()


# What each kind of file holds at least, to tell one kind from another.
_KIND_KEYS = {"labels": ("vertices", "pairs/p1"), "scene": ("tsdf", "tsdf_clean")}


def _check_kind(f, path: Path, kind: str) -> None:
    """InputError if ``f`` is not a ``kind`` file (saying what it is, where that can be told)."""
    if all(key in f for key in _KIND_KEYS[kind]):
        return
    other = [k for k, keys in _KIND_KEYS.items() if k != kind and all(key in f for key in keys)]
    what = f" (it is a {other[0]} file)" if other else ""
    raise InputError(f"{path}: not a {kind} file{what}")


def read_settings(path: Path, kind: str) -> dict:
    """The settings stored with a labels or scene file (its ``config`` attribute); InputError if unreadable."""
    with _open(path, kind) as f:
        text = f.attrs.get("config", "{}")
    try:
        return json.loads(text)
    except (json.JSONDecodeError, TypeError) as exc:
        raise InputError(f"{path}: damaged {kind} file, its settings are not JSON ({exc})") from None


# ---------------------------------------------------------------- object labels

@dataclass
class ObjectLabels:
    """Antipodal contact labels of one object; object frame, metres.

    vertices (V, 3), faces (F, 3) int, normals (V, 3): the subdivided mesh.
    p1, p2, n1, n2 (M, 3): contacts and their outward normals.
    label (M,) uint8 (1 graspable), quality (M,) in [0, 1], free_angles (M,)
    uint8 (collision-free approach count of ``approach_angles``), free_mask
    (M, ceil(A / 8)) uint8: the free angles as packed bits (np.packbits,
    angle k at bit k).
    """

    object: str
    source: str
    scale: float
    friction: float
    max_width: float
    approach_angles: int
    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    p1: np.ndarray
    p2: np.ndarray
    n1: np.ndarray
    n2: np.ndarray
    label: np.ndarray
    quality: np.ndarray
    free_angles: np.ndarray
    free_mask: np.ndarray
    config: dict = field(default_factory=dict)
    stats: dict = field(default_factory=dict)

    @property
    def num_pairs(self) -> int:
        return len(self.p1)

    def free(self) -> np.ndarray:
        """(M, A) bool: approach angle k of pair m is collision-free."""
        return np.unpackbits(self.free_mask, axis=1, count=self.approach_angles).astype(bool)


def write_labels(path: Path, lab: ObjectLabels) -> None:
    with atomic_h5(path) as f:
        f.attrs["format_version"] = LABELS_FORMAT
        for key in ("object", "source"):
            f.attrs[key] = getattr(lab, key)
        for key in ("scale", "friction", "max_width"):
            f.attrs[key] = float(getattr(lab, key))
        f.attrs["approach_angles"] = int(lab.approach_angles)
        f.attrs["config"] = json.dumps(lab.config, sort_keys=True)
        f.attrs["stats"] = json.dumps(lab.stats, sort_keys=True)
        _put(f, "vertices", lab.vertices, "f4")
        _put(f, "faces", lab.faces, "i4")
        _put(f, "normals", lab.normals, "f4")
        g = f.create_group("pairs")
        for key in ("p1", "p2", "n1", "n2"):
            _put(g, key, np.asarray(lab.__dict__[key]).reshape(-1, 3), "f4")
        _put(g, "label", lab.label, "u1")
        _put(g, "quality", lab.quality, "f4")
        _put(g, "free_angles", lab.free_angles, "u1")
        _put(g, "free_mask", lab.free_mask, "u1")


def read_labels(path: Path) -> ObjectLabels:
    with _open(path, "labels") as f:
        if int(f.attrs.get("format_version", -1)) != LABELS_FORMAT:
            raise InputError(f"{path}: labels format_version {f.attrs.get('format_version')} "
                             f"is not {LABELS_FORMAT}")
        g = f["pairs"]
        return ObjectLabels(
            object=str(f.attrs["object"]), source=str(f.attrs["source"]),
            scale=float(f.attrs["scale"]), friction=float(f.attrs["friction"]),
            max_width=float(f.attrs["max_width"]), approach_angles=int(f.attrs["approach_angles"]),
            vertices=f["vertices"][()], faces=f["faces"][()], normals=f["normals"][()],
            p1=g["p1"][()], p2=g["p2"][()], n1=g["n1"][()], n2=g["n2"][()],
            label=g["label"][()], quality=g["quality"][()], free_angles=g["free_angles"][()],
            free_mask=g["free_mask"][()],
            config=json.loads(f.attrs["config"]), stats=json.loads(f.attrs.get("stats", "{}")),
        )


# ---------------------------------------------------------------------- scenes

@dataclass
class SceneData:
    """One scene: TSDF volumes, objects, labelled pairs, cameras.

    tsdf: {n_views: (nx, ny, nz) float} noisy fusions; tsdf_clean: (nx, ny, nz).
    origin (3,) world position of the grid's min corner, voxel_size and
    truncation in metres. names (K,), poses (K, 4, 4) object-to-world, scales (K,).
    pos, neg: (P, 2, 3) contact pairs (p1, p2) in continuous voxel coordinates,
    filtered by tsdf_clean (all views); pairs_by_views: {n: (pos, neg)} the
    pairs of tsdf[n], filtered by the clean TSDF of the same n views (empty
    for a version 1 file). intrinsics (3, 3); extrinsics (V, 4, 4) world-to-camera.
    depth_clean, depth_noisy: optional (V, H, W) metric depth, 0 = missing.
    """

    voxel_size: float
    origin: np.ndarray
    truncation: float
    seed: int
    num_objects: int
    tsdf: dict
    tsdf_clean: np.ndarray
    names: list
    poses: np.ndarray
    scales: np.ndarray
    pos: np.ndarray
    neg: np.ndarray
    intrinsics: np.ndarray
    extrinsics: np.ndarray
    depth_clean: np.ndarray | None = None
    depth_noisy: np.ndarray | None = None
    config: dict = field(default_factory=dict)
    stats: dict = field(default_factory=dict)
    pairs_by_views: dict = field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.tsdf_clean.shape)


def write_scene(path: Path, sc: SceneData) -> None:
    with atomic_h5(path) as f:
        f.attrs["format_version"] = SCENE_FORMAT
        f.attrs["voxel_size"] = float(sc.voxel_size)
        f.attrs["origin"] = np.asarray(sc.origin, dtype=np.float64)
        f.attrs["truncation"] = float(sc.truncation)
        f.attrs["seed"] = int(sc.seed)
        f.attrs["num_objects"] = int(sc.num_objects)
        f.attrs["config"] = json.dumps(sc.config, sort_keys=True)
        f.attrs["stats"] = json.dumps(sc.stats, sort_keys=True)
        g = f.create_group("tsdf")
        for n in sorted(sc.tsdf):
            _put(g, str(int(n)), sc.tsdf[n], "f2")
        _put(f, "tsdf_clean", sc.tsdf_clean, "f2")
        g = f.create_group("objects")
        g.create_dataset("names", data=np.array([str(n) for n in sc.names], dtype=h5py.string_dtype()))
        _put(g, "poses", np.asarray(sc.poses).reshape(-1, 4, 4), "f4")
        _put(g, "scales", sc.scales, "f4")
        g = f.create_group("pairs")
        _put(g, "pos", np.asarray(sc.pos).reshape(-1, 2, 3), "f4")
        _put(g, "neg", np.asarray(sc.neg).reshape(-1, 2, 3), "f4")
        for n in sorted(sc.pairs_by_views):
            sub = g.create_group(str(int(n)))
            for key, pairs in zip(("pos", "neg"), sc.pairs_by_views[n]):
                pairs = np.asarray(pairs, dtype=np.float32).reshape(-1, 2, 3)
                if np.array_equal(pairs, g[key][()]):
                    sub[key] = g[key]  # the all-views set (n is every view): a hard link, stored once
                else:
                    _put(sub, key, pairs, "f4")
        g = f.create_group("cameras")
        _put(g, "intrinsics", sc.intrinsics, "f4")
        _put(g, "extrinsics", np.asarray(sc.extrinsics).reshape(-1, 4, 4), "f4")
        if sc.depth_clean is not None:
            g = f.create_group("depth")
            _put(g, "clean", sc.depth_clean, "f2")
            _put(g, "noisy", sc.depth_noisy, "f2")


def _check_scene_version(f, path) -> None:
    if int(f.attrs.get("format_version", -1)) not in SCENE_FORMATS_READ:
        raise InputError(f"{path}: scene format_version {f.attrs.get('format_version')} is not one of "
                         f"{list(SCENE_FORMATS_READ)}")


def _view_pairs(f) -> dict:
    """{n: (pos, neg)} of the pairs/<n> groups (none in a version 1 file)."""
    g = f["pairs"]
    return {int(k): (g[k]["pos"][()], g[k]["neg"][()]) for k in g if isinstance(g[k], h5py.Group)}


def read_scene(path: Path, depth: bool = False) -> SceneData:
    with _open(path, "scene") as f:
        _check_scene_version(f, path)
        has_depth = depth and "depth" in f
        return SceneData(
            voxel_size=float(f.attrs["voxel_size"]), origin=np.asarray(f.attrs["origin"]),
            truncation=float(f.attrs["truncation"]), seed=int(f.attrs["seed"]),
            num_objects=int(f.attrs["num_objects"]),
            tsdf={int(k): f["tsdf"][k][()].astype(np.float32) for k in f["tsdf"]},
            tsdf_clean=f["tsdf_clean"][()].astype(np.float32),
            names=_names(f),
            poses=f["objects/poses"][()], scales=f["objects/scales"][()],
            pos=f["pairs/pos"][()], neg=f["pairs/neg"][()],
            intrinsics=f["cameras/intrinsics"][()], extrinsics=f["cameras/extrinsics"][()],
            depth_clean=f["depth/clean"][()].astype(np.float32) if has_depth else None,
            depth_noisy=f["depth/noisy"][()].astype(np.float32) if has_depth else None,
            config=json.loads(f.attrs.get("config", "{}")), stats=json.loads(f.attrs.get("stats", "{}")),
            pairs_by_views=_view_pairs(f),
        )


def _names(f) -> list[str]:
    return [n.decode() if isinstance(n, bytes) else str(n) for n in f["objects/names"][()]]


def scene_object_names(path: Path) -> list[str]:
    """The names of the objects in a scene file (without reading its volumes)."""
    with _open(path, "scene") as f:
        _check_scene_version(f, path)
        return _names(f)


def scene_stats(path: Path) -> dict:
    """The ``stats`` attribute of a scene file (its ``label_stats``: the pair counts of all its views, by kind)."""
    with _open(path, "scene") as f:
        _check_scene_version(f, path)
        return json.loads(f.attrs.get("stats", "{}"))


def scene_volume_keys(path: Path) -> list[int]:
    """View counts n of the ``tsdf/<n>`` volumes in a scene file, ascending."""
    with _open(path, "scene") as f:
        _check_scene_version(f, path)
        return sorted(int(k) for k in f["tsdf"])


def read_scene_volume(path: Path, n: int | str) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """One training sample of a scene: (tsdf (nx, ny, nz) float32, pos (P, 2, 3), neg (Q, 2, 3), grid).

    ``n`` is a view count or ``"clean"``; the pairs are those of that volume
    (``pairs/<n>``; ``pairs/pos|neg`` for ``"clean"`` and in version 1 files).
    grid holds origin, voxel_size, truncation.
    """
    with _open(path, "scene") as f:
        _check_scene_version(f, path)
        key = "clean" if str(n) == "clean" else str(int(n))
        vol = f["tsdf_clean"] if key == "clean" else f["tsdf"][key]
        pairs = f["pairs"][key] if key in f["pairs"] else f["pairs"]
        grid = dict(origin=np.asarray(f.attrs["origin"]), voxel_size=float(f.attrs["voxel_size"]),
                    truncation=float(f.attrs["truncation"]))
        return vol[()].astype(np.float32), pairs["pos"][()], pairs["neg"][()], grid


def read_clean_tsdf(path: Path) -> np.ndarray:
    """The scene's ``tsdf_clean`` (nx, ny, nz) as float32: the TSDF of noise-free depth from all its views."""
    with _open(path, "scene") as f:
        _check_scene_version(f, path)
        return f["tsdf_clean"][()].astype(np.float32)
