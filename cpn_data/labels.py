"""``cpn label-meshes``: label every object of a set with antipodal contact pairs.

Per object: load, check, repair (manifold3d), subdivide, sample and label pairs
(:mod:`cpn_data.antipodal`), write ``OUT/labels/<object>.h5`` and a PNG. The
batch is resumable and shardable (:mod:`cpn_data.batch`).
"""
from __future__ import annotations

import dataclasses
import functools
import time
from pathlib import Path

import numpy as np

from cpn_data import gripper
from cpn_data.antipodal import label_pairs
from cpn_data.batch import Item, run_batch, shard_items, stale_items, write_text_atomic
from cpn_data.config import fill_added, settings_diff
from cpn_data.errors import InputError
from cpn_data.mesh import check_mesh, repair, subdivide
from cpn_data.objects import ObjectSpec, load_object_mesh, resolve_objects
from cpn_data.store import ObjectLabels, read_settings, write_labels

# Settings that do not change an object's labels (a finished object is not redone for them).
COSMETIC = ("labels.png",)


def label_object(spec: ObjectSpec, cfg, rng: np.random.Generator) -> ObjectLabels:
    """Load, repair, subdivide and label one object. Raises InputError for a bad mesh."""
    mesh = load_object_mesh(spec)
    check_mesh(mesh, spec.source, cfg.objects.mm_extent, cfg.objects.min_extent)
    solid, report = repair(mesh, spec.source, cfg.objects.merge_gap)
    mesh = subdivide(solid, cfg.labels.max_edge)
    pairs = label_pairs(mesh, cfg.labels, rng, cfg.gripper.width_margin)
    free = pairs["free"]
    stats = dict(report, vertices=int(len(mesh.vertices)), faces=int(len(mesh.faces)),
                 sampled=int(pairs["sampled"]), pairs=int(len(pairs["p1"])),
                 positives=int(pairs["label"].sum()), antipodal=int(pairs["antipodal"].sum()),
                 torque_rejected=int(pairs["torque_rejected"].sum()),
                 extent=[round(float(e), 5) for e in mesh.extents])
    return ObjectLabels(
        object=spec.name, source=spec.source, scale=float(spec.scale), friction=cfg.labels.friction,
        max_width=gripper.MAX_WIDTH, approach_angles=cfg.labels.approach_angles,
        vertices=mesh.vertices, faces=mesh.faces, normals=mesh.vertex_normals,
        p1=pairs["p1"], p2=pairs["p2"], n1=pairs["n1"], n2=pairs["n2"], label=pairs["label"],
        quality=pairs["quality"], free_angles=free.sum(axis=1).astype(np.uint8),
        free_mask=np.packbits(free, axis=1),
        config=label_settings(cfg), stats=stats)


def label_settings(cfg) -> dict:
    """The settings an object's labels are made with (stored in its file)."""
    return {"objects": dataclasses.asdict(cfg.objects), "gripper": dataclasses.asdict(cfg.gripper),
            "labels": dataclasses.asdict(cfg.labels)}


def _labels_differ(path: Path, current: dict) -> list[str]:
    return settings_diff(fill_added(read_settings(path, "labels")), current, ignore=COSMETIC)  # InputError: unreadable


def _label_item(item: Item, specs: dict, cfg, out_dir: Path, seed: int) -> dict:
    spec = specs[item.name]
    lab = label_object(spec, cfg, np.random.default_rng([seed, item.index]))
    if cfg.labels.png:  # before the .h5, which marks the object as done
        from cpn_data.label_plot import plot_labels

        plot_labels(lab, out_dir / f"{item.name}.png")
    write_labels(out_dir / f"{item.name}.h5", lab)
    return dict(lab.stats)


def label_meshes(cfg, objects: str, out: Path, workers: int = 1, shard: tuple[int, int] = (0, 1),
                 seed: int = 0, limit: int | None = None, overwrite: bool = False) -> dict:
    """Label the objects of ``objects`` (set name or folder) into ``out/labels``.

    An object labelled before with other settings, or whose labels file
    cannot be read, is an InputError naming them, or is labelled again with
    ``overwrite``. Returns the run's summary
    (counts, pairs, throughput); per-object records and failures are merged
    into ``out/labels/summary.json``.
    """
    specs = resolve_objects(cfg, objects)
    if limit is not None:
        specs = specs[:limit]
    out_dir = Path(out) / "labels"
    out_dir.mkdir(parents=True, exist_ok=True)
    items = shard_items([Item(k, s.name, s.source) for k, s in enumerate(specs)], shard)
    redo = stale_items(items, out_dir, ".h5", functools.partial(_labels_differ, current=label_settings(cfg)),
                       overwrite)
    write_text_atomic(out_dir / "config.json", cfg.to_json())
    fn = functools.partial(_label_item, specs={s.name: s for s in specs}, cfg=cfg, out_dir=out_dir, seed=seed)
    start = time.perf_counter()
    records = run_batch(items, fn, out_dir, ".h5", workers=workers, desc="label-meshes", redo=redo)
    elapsed = time.perf_counter() - start
    done = [r for r in records if r["status"] == "ok"]
    pairs = sum(r.get("pairs", 0) for r in done)
    return {
        "objects": objects, "out": str(out_dir), "shard": f"{shard[0]}/{shard[1]}",
        "labelled": len(done), "skipped": sum(r["status"] == "skipped" for r in records),
        "failed": {r["name"]: r["reason"] for r in records if r["status"] == "failed"},
        "pairs": pairs, "positives": sum(r.get("positives", 0) for r in done),
        "seconds": round(elapsed, 2),
        "objects_per_minute": round(60 * len(done) / elapsed, 1) if done else 0.0,
        "pairs_per_second": round(pairs / elapsed, 1) if done else 0.0,
    }
