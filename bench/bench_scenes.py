"""Scene generation speed: scenes per minute of ``make-scenes`` and the time split by phase.

Labels a spread of the built-in primitives (every ``--every``-th, once, into
OUT/labels, reused on later runs), builds their collision shapes (once, not
timed), then makes ``--num-scenes`` scenes (object counts cycling through the
profile's ``scene.num_objects``) with ``--workers`` processes and reports:

- ``scenes_per_minute`` (wall clock, all workers together; target >= 6 with
  ``--workers 2`` on a 2-core CPU with the default profile),
- ``phase_seconds``: mean seconds per scene in settle, render, noise, fuse and
  label (inside one worker), their shares, and the same per object count.

    python bench/bench_scenes.py [--out DIR] [--num-scenes 8] [--workers 2] [--config F] [--mode pile]

Prints one JSON document.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cpn_data.config import load_config, override  # noqa: E402
from cpn_data.labels import label_object  # noqa: E402
from cpn_data.objects import resolve_objects  # noqa: E402
from cpn_data.scenes import load_object, make_scenes, object_shape  # noqa: E402
from cpn_data.store import write_labels  # noqa: E402

PHASES = ("settle", "render", "noise", "fuse", "label")


def prepare_labels(cfg, labels_dir: Path, every: int) -> tuple[list[str], float]:
    """Label every ``every``-th primitive into labels_dir (missing ones only); returns names and seconds."""
    specs = resolve_objects(cfg, "primitives")[::every]
    labels_dir.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    for k, spec in enumerate(specs):
        path = labels_dir / f"{spec.name}.h5"
        if not path.exists():
            write_labels(path, label_object(spec, cfg, np.random.default_rng([0, k])))
    return [s.name for s in specs], time.perf_counter() - start


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=None, help="work folder (default: a temporary one)")
    ap.add_argument("--num-scenes", type=int, default=8)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--every", type=int, default=6, help="label every n-th primitive (191 in all)")
    ap.add_argument("--config", type=Path, default=None)
    ap.add_argument("--mode", default=None)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    cfg = override(load_config(args.config), **{"scene.mode": args.mode})
    work = args.out or Path(tempfile.mkdtemp(prefix="cpn_bench_scenes_"))
    names, label_seconds = prepare_labels(cfg, work / "labels", args.every)
    start = time.perf_counter()
    for name in names:  # convex decompositions are cached once per object: keep them out of the timing
        object_shape(cfg, load_object(work / "labels", name), [work / "labels"], (0.5, 0.5, 0.5, 1.0))
    collision_seconds = time.perf_counter() - start

    shutil.rmtree(work / "scenes", ignore_errors=True)
    summary = make_scenes(cfg, names, work / "labels", work, args.num_scenes, workers=args.workers, seed=args.seed)
    items = json.loads((work / "scenes" / "summary.json").read_text())["items"]
    done = [r for r in items.values() if r["status"] == "ok"]
    mean = {p: float(np.mean([r["timing"][p] for r in done])) if done else 0.0 for p in PHASES}
    total = sum(mean.values()) or 1.0
    by_count = {}
    for r in done:
        by_count.setdefault(r["source"].split(":")[1], []).append(r)
    result = {
        "config": str(args.config or "configs/default.toml"), "mode": cfg.scene.mode, "views": cfg.scene.views,
        "workers": args.workers, "cpus": os.cpu_count(), "objects": len(names),
        "scenes": args.num_scenes, "made": summary["made"], "failed": summary["failed"],
        "seconds": summary["seconds"], "scenes_per_minute": summary["scenes_per_minute"],
        "phase_seconds": {p: round(v, 3) for p, v in mean.items()},
        "phase_share": {p: round(v / total, 3) for p, v in mean.items()},
        "scene_seconds_in_worker": round(float(np.mean([r["seconds"] for r in done])) if done else 0.0, 3),
        "by_object_count": {n: {"scenes": len(rs), "seconds": round(float(np.mean([r["seconds"] for r in rs])), 3),
                                **{p: round(float(np.mean([r["timing"][p] for r in rs])), 3) for p in PHASES},
                                "pos": int(np.mean([r["pos"] for r in rs])),
                                "neg": int(np.mean([r["neg"] for r in rs]))}
                            for n, rs in sorted(by_count.items(), key=lambda kv: int(kv[0]))},
        "positives": summary["positives"], "negatives": summary["negatives"],
        "setup_seconds": {"labels": round(label_seconds, 2), "collision_shapes": round(collision_seconds, 2)},
        "load_average": [round(v, 2) for v in os.getloadavg()],
    }
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
