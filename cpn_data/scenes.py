"""``cpn make-scenes``: simulated clutter scenes with fused TSDF volumes and contact labels.

One batch item per scene, ``OUT/scenes/scene_NNNNNN.h5`` (DESIGN.md section 4):

1. settle: draw ``n`` objects (with replacement) among those with labels, drop or
   place them in the tray (``scene.mode``), settle, remove the ones that left the
   workspace; a simulation that blows up is retried with a new seed;
2. render ``scene.views`` clean depth images from a spherical cap of cameras;
3. noise: the Kinect model of :mod:`cpn_data.noise`;
4. fuse: ``tsdf/<n>`` after the first n noisy views (``scene.save_views``),
   ``tsdf_clean`` from all clean views (both raw, not smoothed), and the clean
   TSDF of the first n views for the labels of ``tsdf/<n>``;
5. label: :func:`cpn_data.scene_labels.label_scene`: ``pairs/pos|neg`` filtered
   by ``tsdf_clean``, ``pairs/<n>/pos|neg`` by the clean TSDF of the same n
   views (a contact the first n views never saw is in neither set of tsdf/<n>);
   pairs are stored in continuous voxel coordinates.

Item k uses ``numpy.random.default_rng([seed, k])`` (retry a: ``[seed, k, a]``),
so shards and workers make identical files. Convex collision shapes are cached
next to the labels (``OUT/collision`` when the labels folder is read-only). A
scene that cannot be made (too few pairs, every object gone, an empty depth
image, a bad labels file) is recorded in ``summary.json`` with its reason and
tried again by a later run; a ``tsdf/<n>`` whose own pairs are too few is left
out of its file (``dropped_volumes`` in the record); objects without labels are left out of the draw and
listed under ``missing_labels``.
"""
from __future__ import annotations

import fcntl
import functools
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from tqdm import tqdm

from cpn_data import camera, noise
from cpn_data.batch import Item, read_summary, run_batch, shard_items, stale_items, write_text_atomic
from cpn_data.collision import collision_file
from cpn_data.config import Config, settings_diff
from cpn_data.errors import CpnError, InputError
from cpn_data.grid import Grid
from cpn_data.scene_labels import PullBack, SceneObject, label_scene
from cpn_data.simulation import ObjectShape, Tray, World, drop_objects, place_packed
from cpn_data.store import SceneData, read_labels, read_settings, write_scene
from cpn_data.tsdf import TSDFVolume

SCENE_SUFFIX = ".h5"
WORKSPACE_BELOW = 0.05  # a centre of mass this far (m) below the table top has fallen off
TRAY_WALL_THICKNESS = 0.01  # m
STACK_FENCE_HEIGHT = 0.3  # m; walls of the narrow region objects are stacked in, removed before settling
MAX_LISTED = 10  # missing objects named in the printed summary (all of them go to summary.json)
RESETTLE_FRACTION = 0.5  # after removing escaped objects, settle again for this share of settle_time


class SceneSkipped(CpnError):
    """A scene that cannot be made: too few pairs, every object gone, an empty depth image."""


def scene_name(index: int) -> str:
    return f"scene_{index:06d}"


def scene_tray(cfg) -> Tray:
    """The tray of the config, centred on the TSDF grid's x-y centre."""
    grid = Grid.from_config(cfg.tsdf)
    centre = tuple(float(grid.origin[a] + 0.5 * grid.shape[a] * grid.voxel_size) for a in range(2))
    return Tray(centre, cfg.scene.tray_size, cfg.scene.tray_depth, cfg.scene.tray_wall_angle, TRAY_WALL_THICKNESS)


def workspace_bounds(cfg) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) world box (m) a settled centre of mass must lie in: the grid's x-y square, table to grid top."""
    grid = Grid.from_config(cfg.tsdf)
    lo = np.array(grid.origin, dtype=np.float64)
    hi = lo + np.asarray(grid.shape) * grid.voxel_size
    lo[2] = -WORKSPACE_BELOW
    return lo, hi


def _tray_bounds(tray: Tray, z_min: float) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi): the tray's outer footprint, from z_min up; a body leaving it has escaped for good."""
    reach = 0.5 * tray.size + tray.depth / np.tan(np.deg2rad(tray.wall_angle)) + 2 * tray.thickness
    cx, cy = tray.centre
    return np.array([cx - reach, cy - reach, z_min]), np.array([cx + reach, cy + reach, np.inf])


# ---------------------------------------------------------------------- objects


@functools.lru_cache(maxsize=256)
def _labels(path: str, mtime: float):
    return read_labels(Path(path))


def load_object(labels_dir: Path, name: str):
    """The labels of object ``name`` (cached per process). Raises InputError when missing or corrupt."""
    path = Path(labels_dir) / f"{name}.h5"
    if not path.is_file():
        raise InputError(f"{path}: labels file not found (run cpn label-meshes first)")
    return _labels(str(path), path.stat().st_mtime)


def object_shape(cfg, lab, cache_dirs: list[Path], rgba) -> ObjectShape:
    """Simulation shape of a labelled object: exact mesh, cached convex parts, mass from volume."""
    mesh = trimesh.Trimesh(lab.vertices, lab.faces, process=False)
    volume = abs(float(mesh.volume))
    com = np.asarray(mesh.center_mass if volume > 0 else mesh.vertices.mean(axis=0), dtype=np.float64)
    radius = float(np.linalg.norm(np.asarray(lab.vertices) - com, axis=1).max())
    sc = cfg.scene
    path = collision_file(lab.object, lab.vertices, lab.faces, cache_dirs, method=sc.decomposition,
                          convex_ratio=sc.convex_ratio, resolution=sc.vhacd_resolution, concavity=sc.vhacd_concavity,
                          threshold=sc.coacd_threshold)
    mass = max(cfg.scene.density * volume, cfg.scene.min_mass)
    return ObjectShape(lab.object, np.asarray(lab.vertices), np.asarray(lab.faces), path, mass, com, radius, rgba)


# ---------------------------------------------------------------------- the phases


class _Exploded(Exception):
    """The simulation blew up: the scene is tried again with a new seed."""


def settle_scene(cfg, shapes: list[ObjectShape], rng: np.random.Generator) -> tuple[World, dict]:
    """Build the world and drop / place ``shapes`` (``cfg.scene.mode``); return it settled.

    Raises _Exploded when the simulation blows up, SceneSkipped when no object stays.
    """
    sc = cfg.scene
    world = World(time_step=sc.time_step)
    try:
        tray = scene_tray(cfg)
        world.add_tray(tray, sc.friction)
        world.add_table(sc.friction)
        half = 0.5 * tray.size
        left_out, removed = [], []
        if sc.mode == "packed":
            _, left_out = place_packed(world, shapes, rng, tray.centre, half, sc.packed_tries, sc.friction)
        elif sc.mode == "stacked":  # dropped into a narrow fence, which is then taken away
            fence = world.add_fence(tray.centre, half * sc.stacked_region, STACK_FENCE_HEIGHT)
            drop_objects(world, shapes, rng, tray.centre, half * sc.stacked_region, sc.drop_gap,
                         sc.drop_interval, sc.friction)
            inside = world.settle(sc.settle_time, sc.rest_speed, sc.rest_angular_speed, sc.explode_speed,
                                  keep=_tray_bounds(tray, -WORKSPACE_BELOW))
            removed += inside.removed
            if inside.exploded:
                raise _Exploded("simulation blew up inside the stacking fence")
            for body in fence:
                world.remove(body)
        else:
            drop_objects(world, shapes, rng, tray.centre, half, sc.drop_gap, sc.drop_interval, sc.friction)
        lo, hi = workspace_bounds(cfg)
        keep = _tray_bounds(tray, lo[2])
        steps, result = 0, None
        for timeout in (sc.settle_time, RESETTLE_FRACTION * sc.settle_time):
            result = world.settle(timeout, sc.rest_speed, sc.rest_angular_speed, sc.explode_speed, keep=keep)
            steps += result.steps
            removed += result.removed
            if result.exploded:
                raise _Exploded(f"simulation blew up (a body at {result.max_speed:.1f} m/s)")
            gone = world.outside(lo, hi)  # at rest but outside the grid's square, e.g. on a sloped wall
            for body in gone:
                world.remove(body)
            removed += [b.name for b in gone]
            if not gone:
                break
        if not world.bodies:
            raise SceneSkipped(f"every object left the workspace ({len(removed)} removed)")
        info = dict(placed=len(shapes) - len(left_out), left_out=left_out, removed=removed, at_rest=result.at_rest,
                    settle_steps=steps, max_speed=round(result.max_speed, 4))
        return world, info
    except BaseException:
        world.close()
        raise


def render_views(cfg, world: World, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Noise-free views: (K (3, 3), T_cam_world (V, 4, 4), rgb (V, H, W, 3) uint8, depth (V, H, W) float32 m)."""
    sc = cfg.scene
    K = camera.intrinsics_from_fov(sc.width, sc.height, sc.fov_y)
    centre = (*world.tray.centre, 0.0) if world.tray is not None else (0.0, 0.0, 0.0)
    extrinsics = camera.sample_views(rng, centre, sc.radius, sc.polar, sc.views)
    rgbs, depths = [], []
    for v, T in enumerate(extrinsics):
        rgb, depth, _ = camera.render(world.client, K, T, sc.width, sc.height, sc.near, sc.far)
        if not np.any(depth > 0):
            raise SceneSkipped(f"view {v}: the clean depth image is all zero (the camera sees nothing)")
        rgbs.append(rgb)
        depths.append(depth)
    return K, extrinsics, np.stack(rgbs), np.stack(depths)


def add_noise(depths: np.ndarray, K: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(V, H, W) noisy copies of clean depth images (m)."""
    out = np.stack([noise.kinect_noise(d, K, rng) for d in depths])
    for v, d in enumerate(out):
        if not np.any(d > 0):
            raise SceneSkipped(f"view {v}: the noisy depth image is all zero")
    return out


def saved_view_counts(cfg) -> list[int]:
    """View counts n at which tsdf/<n> is written: scene.save_views up to scene.views (else just views)."""
    counts = [n for n in cfg.scene.save_views if n <= cfg.scene.views]
    return counts or [cfg.scene.views]


def fuse(cfg, K, extrinsics, clean: np.ndarray, noisy: np.ndarray) -> tuple[dict, np.ndarray, dict]:
    """Fused volumes, each (nx, ny, nz): ({n: TSDF of the first n noisy views}, TSDF of all clean views,
    {n: TSDF of the first n clean views}); a clean n that is all the views is the all-views array itself."""
    save = set(saved_view_counts(cfg))
    vol_noisy, vol_clean = TSDFVolume.from_config(cfg.tsdf), TSDFVolume.from_config(cfg.tsdf)
    tsdf, clean_views = {}, {}
    for v, T in enumerate(extrinsics):
        vol_noisy.integrate(noisy[v], K, T)
        vol_clean.integrate(clean[v], K, T)
        if v + 1 in save:
            tsdf[v + 1] = vol_noisy.values()
            clean_views[v + 1] = vol_clean.values()
    everything = len(extrinsics)
    return tsdf, clean_views[everything] if everything in clean_views else vol_clean.values(), clean_views


# ---------------------------------------------------------------------- one scene


@dataclass(frozen=True)
class SceneJob:
    """Everything a worker needs to make scene k (picklable)."""

    cfg: Config
    names: tuple  # objects with labels, in a fixed order
    labels_dir: str
    cache_dirs: tuple  # where collision shapes are cached, in order of preference
    seed: int = 0


def make_scene(job: SceneJob, index: int) -> tuple[SceneData, dict]:
    """Scene ``index``: returns its data and a record (counts, removed objects, timing per phase)."""
    cfg = job.cfg
    sc = cfg.scene
    counts = sc.num_objects
    num = counts[index % len(counts)]
    retries = []
    timing = dict(settle=0.0, render=0.0, noise=0.0, fuse=0.0, label=0.0)
    for attempt in range(sc.max_attempts):
        rng = np.random.default_rng([job.seed, index] if attempt == 0 else [job.seed, index, attempt])
        names = [job.names[i] for i in rng.integers(0, len(job.names), size=num)]
        labels = [load_object(Path(job.labels_dir), n) for n in names]
        colours = rng.uniform(0.2, 0.9, size=(num, 3))
        start = time.perf_counter()
        shapes = [object_shape(cfg, lab, [Path(d) for d in job.cache_dirs], (*c, 1.0))
                  for lab, c in zip(labels, colours)]
        try:
            world, info = settle_scene(cfg, shapes, rng)
        except _Exploded as exc:
            retries.append(f"attempt {attempt}: {exc}")
            timing["settle"] += time.perf_counter() - start
            continue
        break
    else:
        raise SceneSkipped(f"simulation blew up in all {sc.max_attempts} attempts ({'; '.join(retries)})")
    try:
        by_name = {lab.object: lab for lab in labels}
        objects = [SceneObject(by_name[b.name], b.pose()) for b in world.bodies]
        timing["settle"] += time.perf_counter() - start
        t = time.perf_counter()
        K, extrinsics, _, clean = render_views(cfg, world, rng)
        timing["render"] = time.perf_counter() - t
    finally:
        world.close()
    t = time.perf_counter()
    noisy = add_noise(clean, K, rng)
    timing["noise"] = time.perf_counter() - t
    t = time.perf_counter()
    tsdf, tsdf_clean, clean_views = fuse(cfg, K, extrinsics, clean, noisy)
    timing["fuse"] = time.perf_counter() - t
    t = time.perf_counter()
    grid = Grid.from_config(cfg.tsdf)
    pairs = label_scene(objects, tsdf_clean, grid, scene_tray(cfg), sc, cfg.gripper.width_margin, rng, clean_views,
                        PullBack.from_config(cfg))
    timing["label"] = time.perf_counter() - t
    pos, neg = pairs["pos"], pairs["neg"]
    too_few = lambda p: len(p["pos"]) < sc.min_pairs or len(p["neg"]) < sc.min_pairs  # noqa: E731
    if too_few(pairs):
        raise SceneSkipped(f"{len(pos)} positives and {len(neg)} negatives, fewer than scene.min_pairs = "
                           f"{sc.min_pairs} (visible pairs: {pairs['stats']['visible']})")
    views = {n: v for n, v in pairs["views"].items() if not too_few(v)}  # a volume with too few is left out
    dropped = {n: [int(len(v["pos"])), int(len(v["neg"]))] for n, v in pairs["views"].items() if n not in views}
    if not views:
        raise SceneSkipped(f"every volume has fewer than scene.min_pairs = {sc.min_pairs} positives or negatives")
    record = dict(info, objects=len(objects), attempts=len(retries) + 1, retries=retries, pos=int(len(pos)),
                  neg=int(len(neg)), pairs_by_views={n: [int(len(v["pos"])), int(len(v["neg"]))]
                                                     for n, v in views.items()},
                  dropped_volumes=dropped, label_stats=pairs["stats"],
                  timing={k: round(v, 3) for k, v in timing.items()})
    data = SceneData(
        voxel_size=grid.voxel_size, origin=np.asarray(grid.origin), truncation=cfg.tsdf.truncation,
        seed=job.seed, num_objects=len(objects), tsdf={n: tsdf[n] for n in views}, tsdf_clean=tsdf_clean,
        names=[o.labels.object for o in objects], poses=np.stack([o.T_world_obj for o in objects]),
        scales=np.array([o.scale for o in objects]), pos=grid.world_to_voxel(pos), neg=grid.world_to_voxel(neg),
        pairs_by_views={n: (grid.world_to_voxel(v["pos"]), grid.world_to_voxel(v["neg"])) for n, v in views.items()},
        intrinsics=K, extrinsics=extrinsics,
        depth_clean=clean if sc.save_depth else None, depth_noisy=noisy if sc.save_depth else None,
        config=cfg.to_dict(),
        stats=dict({k: v for k, v in record.items() if k != "timing"}, index=index, labels_dir=job.labels_dir))
    return data, record


def _scene_item(item: Item, job: SceneJob, out_dir: Path) -> dict:
    data, record = make_scene(job, item.index)
    write_scene(out_dir / f"{item.name}{SCENE_SUFFIX}", data)
    return record


# ---------------------------------------------------------------------- the batch


def _object_names(cfg, objects) -> list[str]:
    if isinstance(objects, str):
        from cpn_data.objects import resolve_objects

        return [s.name for s in resolve_objects(cfg, objects)]
    return [o if isinstance(o, str) else o.name for o in objects]


def _note_summary(path: Path, **keys) -> None:
    """Set top-level keys of summary.json (under the batch runner's lock)."""
    with open(path.with_name(path.name + ".lock"), "w") as lf:
        fcntl.flock(lf, fcntl.LOCK_EX)
        summary = read_summary(path)
        summary.update(keys)
        write_text_atomic(path, json.dumps(summary, indent=1, sort_keys=True))


def _scene_differs(path: Path, cfg) -> list[str]:
    """Differing settings of a finished scene file: the sections that make it, and the labels' grasp depth."""
    keys = ("tsdf", "gripper", "scene")
    stored = read_settings(path, "scene")  # InputError if it cannot be read
    current = cfg.to_dict()
    diff = settings_diff({k: stored.get(k, {}) for k in keys}, {k: current[k] for k in keys})
    if cfg.scene.depth_rule:  # the hand check used these
        depth_keys = ("table_clearance", "pad_margin")
        diff += settings_diff({k: stored.get("detect", {}).get(k, "unset") for k in depth_keys},
                              {k: current["detect"][k] for k in depth_keys}, "detect.")
    return diff


def _pairs_by_views(records: list[dict]) -> dict:
    """{"n": [positives, negatives]} summed over the scene records (records of older files have none)."""
    total = {}
    for r in records:
        for n, (p, q) in r.get("pairs_by_views", {}).items():
            pos, neg = total.get(str(n), (0, 0))
            total[str(n)] = [pos + p, neg + q]
    return dict(sorted(total.items(), key=lambda kv: int(kv[0])))


def make_scenes(cfg, objects, labels_dir, out, num_scenes: int, workers: int = 1, shard: tuple[int, int] = (0, 1),
                seed: int = 0, overwrite: bool = False) -> dict:
    """Make scenes 0..num_scenes-1 (this shard's) into ``out/scenes``.

    objects: a set name or folder (as ``--objects``) or a list of object names;
    labels_dir: the folder with ``<object>.h5`` labels. Objects without labels are
    left out (listed in the summary); none with labels is an InputError. A
    finished scene made with other tsdf or scene settings, or one that cannot
    be read, is an InputError naming them, or is made again with ``overwrite``.
    Returns the run's summary; per-scene records go to ``out/scenes/summary.json``.
    """
    if num_scenes < 1:
        raise InputError(f"--num-scenes must be at least 1, got {num_scenes}")
    labels_dir = Path(labels_dir)
    if not labels_dir.is_dir():
        raise InputError(f"--labels {labels_dir}: not a folder")
    names = _object_names(cfg, objects)
    have = [n for n in names if (labels_dir / f"{n}.h5").is_file()]
    missing = [n for n in names if n not in have]
    if not have:
        raise InputError(f"--labels {labels_dir}: no labels for any of the {len(names)} objects "
                         f"(run cpn label-meshes first)")
    if missing:
        tqdm.write(f"warning: no labels in {labels_dir} for {len(missing)} of {len(names)} objects "
                   f"({', '.join(missing[:5])}{', ...' if len(missing) > 5 else ''}): left out of the scenes",
                   file=sys.stderr)
    out_dir = Path(out) / "scenes"
    out_dir.mkdir(parents=True, exist_ok=True)
    counts = cfg.scene.num_objects
    items = shard_items([Item(k, scene_name(k), f"{cfg.scene.mode}:{counts[k % len(counts)]}")
                         for k in range(num_scenes)], shard)
    redo = stale_items(items, out_dir, SCENE_SUFFIX, functools.partial(_scene_differs, cfg=cfg), overwrite)
    write_text_atomic(out_dir / "config.json", cfg.to_json())
    job = SceneJob(cfg, tuple(have), str(labels_dir.resolve()),  # absolute: show-scene finds it from anywhere
                   (str(labels_dir), str(Path(out) / "collision")), seed)
    fn = functools.partial(_scene_item, job=job, out_dir=out_dir)
    start = time.perf_counter()
    records = run_batch(items, fn, out_dir, SCENE_SUFFIX, workers=workers, desc="make-scenes", redo=redo)
    elapsed = time.perf_counter() - start
    _note_summary(out_dir / "summary.json", missing_labels=missing)
    done = [r for r in records if r["status"] == "ok"]
    phases = {}
    for key in ("settle", "render", "noise", "fuse", "label"):
        phases[key] = round(float(np.mean([r["timing"][key] for r in done])), 3) if done else 0.0
    return {
        "out": str(out_dir), "mode": cfg.scene.mode, "shard": f"{shard[0]}/{shard[1]}",
        "made": len(done), "skipped": sum(r["status"] == "skipped" for r in records),
        "failed": {r["name"]: r["reason"] for r in records if r["status"] == "failed"},
        "missing_labels": missing if len(missing) <= MAX_LISTED else
        missing[:MAX_LISTED] + [f"... {len(missing) - MAX_LISTED} more in summary.json"], "positives": sum(r["pos"] for r in done), "negatives": sum(r["neg"] for r in done),
        "pairs_by_views": _pairs_by_views(done),
        "removed_objects": sum(len(r["removed"]) for r in done), "seconds": round(elapsed, 2),
        "scenes_per_minute": round(60 * len(done) / elapsed, 2) if done else 0.0, "phase_seconds": phases,
    }
