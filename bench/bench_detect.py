"""Detection speed, after the paper's Table 1: inference and planning time per object count.

For scenes of 5, 10, 15 and 20 objects, runs ``GraspDetector.detect`` with the
CPN scorer (a randomly initialised network of each profile's model settings,
saved to and loaded from a checkpoint: the weights do not change the time)
and reports the mean network time ("inference") and the mean time of the
whole detect call ("planning"), with the phase breakdown, for the default and
paper profiles, on the CPU (``--threads`` torch threads) and on CUDA where
available. The antipodal scorer (no network) is timed alongside, and a short
study compares top_fraction 3 per mille with 3 percent.

Scenes: ``--scenes DIR`` reads scene files (``tsdf/<most views>``, grouped by
their object count); otherwise synthetic TSDFs of random boxes, cylinders and
spheres on a table, seen from above (tests/eval/synthetic.py).

    python bench/bench_detect.py [--scenes DIR] [--per-count 3] [--repeats 3] [--markdown]

Prints one JSON document (and the Markdown table with --markdown).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cpn_data.config import load_config  # noqa: E402
from cpn_eval.detector import PHASES, GraspDetector  # noqa: E402
from cpn_eval.scorers import AntipodalScorer, CpnScorer  # noqa: E402
from cpn_eval.volume import Volume  # noqa: E402

COUNTS = (5, 10, 15, 20)


def synthetic_scenes(cfg, per_count: int, seed: int) -> dict:
    from cpn_data.grid import Grid
    from tests.eval.synthetic import random_scene

    g = Grid.from_config(cfg.tsdf)
    return {n: [random_scene(n, np.random.default_rng([seed, n, k]), g, view="top")[0] for k in range(per_count)]
            for n in COUNTS}


def file_scenes(folder: Path, per_count: int) -> dict:
    from cpn_data.store import read_scene

    out = {}
    for path in sorted(Path(folder).glob("*.h5")):
        sc = read_scene(path)
        n = int(sc.num_objects)
        if n in COUNTS and len(out.setdefault(n, [])) < per_count and sc.tsdf:
            tsdf = sc.tsdf[max(sc.tsdf)]
            out[n].append(Volume.from_arrays(tsdf, sc.origin, sc.voxel_size, sc.truncation))
    return out


def random_checkpoint(cfg, folder: Path) -> Path:
    from cpn_train.checkpoint import save_checkpoint
    from cpn_train.model import CPN

    torch.manual_seed(0)
    path = folder / "random_cpn.pt"
    save_checkpoint(path, CPN(cfg.model), cfg.tsdf, epoch=0, metrics={})
    return path


def summarise(calls: dict) -> dict:
    """calls: {count: [(timings_ms, counts, cpu_ms), ...]} -> the per-count means, medians and phase means."""
    rows = {}
    for n, items in calls.items():
        timings = [t for t, _, _ in items]
        counts = [c for _, c, _ in items]
        keys = list(PHASES) + ["total"]
        rows[str(n)] = {
            "calls": len(items),
            "inference_ms": float(np.mean([t["network"] for t in timings])),
            "inference_ms_median": float(np.median([t["network"] for t in timings])),
            "planning_ms": float(np.mean([t["total"] for t in timings])),
            "planning_ms_median": float(np.median([t["total"] for t in timings])),
            "planning_ms_min": float(np.min([t["total"] for t in timings])),
            "planning_cpu_ms": float(np.mean([c for _, _, c in items])),  # process CPU time, all threads
            "phases_ms": {k: float(np.mean([t[k] for t in timings])) for k in keys},
            "phases_ms_median": {k: float(np.median([t[k] for t in timings])) for k in keys},
            "counts": {k: float(np.mean([c[k] for c in counts])) for k in counts[0]},
            "with_grasp": float(np.mean([c["grasps"] > 0 for c in counts])),
        }
    return rows


def run(detectors: list, scenes: dict, repeats: int) -> list:
    """Time every detector on every scene, interleaved (round r runs each detector once per scene), so that
    load from other processes spreads over all of them. One warm-up call each first."""
    first = next(v for vols in scenes.values() for v in vols)
    for det in detectors:
        det.detect(first)
    calls = [{n: [] for n in scenes} for _ in detectors]
    for _ in range(repeats):
        for n, vols in scenes.items():
            for vol in vols:
                for det, out in zip(detectors, calls):
                    c0 = time.process_time()
                    res = det.detect(vol)
                    out[n].append((res.timings_ms, res.counts, 1e3 * (time.process_time() - c0)))
    return [summarise(c) for c in calls]


def markdown(results: dict) -> str:
    lines = ["| profile | device | scorer | objects | inference ms (mean / median) | planning ms (mean / median) "
             "| smoothing | marching cubes | ray search | approach + collision | NMS | pairs | grasps |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results["runs"]:
        for n, row in r["by_count"].items():
            p = row["phases_ms_median"]
            lines.append(f"| {r['profile']} | {r['device']} | {r['scorer']} | {n} | "
                         f"{row['inference_ms']:.1f} / {row['inference_ms_median']:.1f} | "
                         f"{row['planning_ms']:.1f} / {row['planning_ms_median']:.1f} | {p['smoothing']:.1f} | "
                         f"{p['marching_cubes']:.1f} | {p['ray_search']:.1f} | {p['approach_collision']:.1f} | "
                         f"{p['nms']:.1f} | {row['counts']['pairs']:.0f} | {row['counts']['grasps']:.1f} |")
    lines.append("(phase columns: medians, ms)")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=Path, help="folder of scene files (default: synthetic TSDFs)")
    ap.add_argument("--profiles", default="default,paper")
    ap.add_argument("--devices", default="cpu,cuda", help="cuda is skipped where unavailable")
    ap.add_argument("--per-count", type=int, default=3, help="scenes per object count")
    ap.add_argument("--repeats", type=int, default=3, help="detect calls per scene (interleaved rounds)")
    ap.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--markdown", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    devices = [d for d in args.devices.split(",") if d == "cpu" or torch.cuda.is_available()]
    results = {"scenes": "files " + str(args.scenes) if args.scenes else
               "synthetic (tests/eval/synthetic.py random_scene, view='top')",
               "threads": args.threads, "cpu_count": os.cpu_count(),
               "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
               "loadavg_start": os.getloadavg(), "runs": []}
    with tempfile.TemporaryDirectory() as tmp:
        profiles = {p: load_config(ROOT / "configs" / f"{p}.toml") for p in args.profiles.split(",")}
        grids = {(c.tsdf.shape, c.tsdf.voxel_size, c.tsdf.origin) for c in profiles.values()}
        if len(grids) != 1:
            raise SystemExit("profiles with different TSDF grids: bench them one at a time (--profiles)")
        cfg0 = next(iter(profiles.values()))
        scenes = file_scenes(args.scenes, args.per_count) if args.scenes else \
            synthetic_scenes(cfg0, args.per_count, args.seed)
        labels, detectors = [], []
        for profile, cfg in profiles.items():
            ckpt = random_checkpoint(cfg, Path(tmp) / profile)
            for device in devices:
                for name, scorer in (("cpn", CpnScorer(ckpt, device)), ("antipodal", AntipodalScorer())):
                    labels.append({"profile": profile, "device": device, "scorer": name,
                                   "top_fraction": cfg.detect.top_fraction})
                    detectors.append(GraspDetector(scorer, cfg, device))
        t = time.perf_counter()
        for label, rows in zip(labels, run(detectors, scenes, args.repeats)):
            results["runs"].append(dict(label, by_count=rows))
        print(f"timed {len(detectors)} detectors in {time.perf_counter() - t:.0f} s", file=sys.stderr)
        # top_fraction: 3 per mille against 3 percent (default profile, antipodal scores)
        base = profiles.get("default", cfg0)
        fracs = (0.003, 0.03)
        study = run([GraspDetector(AntipodalScorer(), dataclasses.replace(
            base, detect=dataclasses.replace(base.detect, top_fraction=f)), "cpu") for f in fracs], scenes, 1)
        results["top_fraction_study"] = {str(f): rows for f, rows in zip(fracs, study)}
    results["loadavg_end"] = os.getloadavg()
    print(json.dumps(results, indent=1))
    if args.markdown:
        print(markdown(results))


if __name__ == "__main__":
    main()
