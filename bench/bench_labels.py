"""Benchmark of label-meshes: throughput on the primitive set and cost against vertex count.

Prints one JSON object. Usage: python bench/bench_labels.py [--workers 2] [--limit K]
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from cpn_data.config import load_config, override  # noqa: E402
from cpn_data.labels import label_meshes, label_object  # noqa: E402
from cpn_data.objects import resolve_objects  # noqa: E402

SCALING_OBJECTS = ("box_040x060x080", "cylinder_040x100", "block_arch_01", "ellipsoid_030x050x070")
EDGES = (0.006, 0.004, 0.003)
SCALING_PAIRS = 500  # fixed pair count, so the per-object cost isolates the vertex count


def throughput(cfg, workers: int, limit: int | None) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        s = label_meshes(cfg, "primitives", Path(tmp), workers=workers, limit=limit)
    return {"objects": s["labelled"], "workers": workers, "seconds": s["seconds"],
            "objects_per_minute": s["objects_per_minute"], "pairs_per_second": s["pairs_per_second"],
            "pairs": s["pairs"], "positives": s["positives"], "failed": len(s["failed"])}


def scaling(cfg, repeats: int = 3) -> list[dict]:
    specs = {s.name: s for s in resolve_objects(cfg, "primitives")}
    rows = []
    for edge in EDGES:
        c = override(cfg, **{"labels.max_edge": edge})
        times, verts, pairs = [], [], []
        for name in SCALING_OBJECTS:
            runs = []
            for _ in range(repeats):
                t = time.perf_counter()
                lab = label_object(specs[name], c, np.random.default_rng(0))
                runs.append(time.perf_counter() - t)
            times.append(statistics.median(runs))
            verts.append(lab.stats["vertices"])
            pairs.append(lab.stats["sampled"])
        per = [t / (p * v) for t, p, v in zip(times, pairs, verts)]  # seconds per pair per vertex
        rows.append({"max_edge": edge, "mean_vertices": round(float(np.mean(verts))),
                     "pairs_per_object": round(float(np.mean(pairs))),
                     "seconds_per_object": round(float(np.mean(times)), 4),
                     "us_per_pair_per_1000_vertices": round(1e9 * float(np.median(per)), 2)})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--limit", type=int, default=None)
    args = ap.parse_args()
    cfg = load_config()
    result = {"bench": "labels", "profile": "default", "max_pairs": cfg.labels.max_pairs,
              "primitive_set": throughput(cfg, args.workers, args.limit),
              "scaling": scaling(override(cfg, **{"labels.png": False, "labels.max_pairs": SCALING_PAIRS}))}
    rows = result["scaling"]
    # 1.0 means the time grows exactly in proportion to the vertex count
    result["time_ratio_over_vertex_ratio"] = round(
        (rows[-1]["seconds_per_object"] / rows[0]["seconds_per_object"])
        / (rows[-1]["mean_vertices"] / rows[0]["mean_vertices"]), 3)
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
