"""Detection speed, after the paper's Table 1: inference and planning time per object count.

For scenes of 5, 10, 15 and 20 objects, runs ``GraspDetector.detect`` with the
CPN scorer (a randomly initialised network of each profile's model settings,
saved to and loaded from a checkpoint: the weights do not change the time)
and reports the mean network time ("inference") and the mean time of the
whole detect call ("planning"), with the phase breakdown, for the default and
paper profiles, on the CPU (``--threads`` torch threads) and on CUDA where
available. The antipodal scorer (no network) is timed alongside, and a short
study compares top_fraction 3 per mille with 3 percent.

``--checkpoint PT`` (repeatable) times those models instead of the random
networks, under the first of ``--profiles``: the side-by-side time of the
shipped model and, say, one with the hand-fit input, whose numbers are part
of the network time. ``--symmetries 1,4`` times each CPN with its scores
averaged over 1 and over 4 of the grid's symmetries (``detect.symmetries``).

``--recall DIR`` instead measures recall on scene files: the default profile
with the shipped checkpoint (``assets/cpn.pt``) on every ``tsdf/<n>`` of every
scene (the scene's tray given as obstacles), and reports per object count and
view count the share of volumes with no grasp, the median pairs, free poses
and planning time.

Scenes: ``--scenes DIR`` reads scene files (``tsdf/<most views>``, grouped by
their object count); otherwise synthetic TSDFs of random boxes, cylinders and
spheres on a table, seen from above (tests/eval/synthetic.py).

    python bench/bench_detect.py [--scenes DIR] [--per-count 3] [--repeats 3] [--markdown]
    python bench/bench_detect.py --scenes DIR --checkpoint A.pt --checkpoint B.pt [--symmetries 1,4] [--markdown]
    python bench/bench_detect.py --recall DIR [--markdown]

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
from cpn_eval.detect import DEFAULT_CHECKPOINT  # noqa: E402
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
    folder = Path(folder) / "scenes" if (Path(folder) / "scenes").is_dir() else Path(folder)  # OUT or OUT/scenes
    if not any(folder.glob("*.h5")):
        raise SystemExit(f"--scenes {folder}: no scene files (*.h5)")
    for path in sorted(folder.glob("*.h5")):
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
        named = r.get("checkpoint") not in (None, "random")
        scorer = f"{r['scorer']} ({Path(r['checkpoint']).name})" if named else r["scorer"]
        scorer += f", {r['symmetries']} symmetries" if r["scorer"] == "cpn" and r.get("symmetries", 1) > 1 else ""
        for n, row in r["by_count"].items():
            p = row["phases_ms_median"]
            lines.append(f"| {r['profile']} | {r['device']} | {scorer} | {n} | "
                         f"{row['inference_ms']:.1f} / {row['inference_ms_median']:.1f} | "
                         f"{row['planning_ms']:.1f} / {row['planning_ms_median']:.1f} | {p['smoothing']:.1f} | "
                         f"{p['marching_cubes']:.1f} | {p['ray_search']:.1f} | {p['approach_collision']:.1f} | "
                         f"{p['nms']:.1f} | {row['counts']['pairs']:.0f} | {row['counts']['grasps']:.1f} |")
    lines.append("(phase columns: medians, ms)")
    return "\n".join(lines)


def recall(folder: Path, profile: str, checkpoint: Path, device: str) -> dict:
    """Detect on every tsdf/<n> of every scene file in ``folder``; rows per (object count, views)."""
    import inspect

    from cpn_data.scenes import scene_tray
    from cpn_data.store import read_scene

    cfg = load_config(ROOT / "configs" / f"{profile}.toml")
    det = GraspDetector(CpnScorer(checkpoint, device), cfg, device)
    walls = scene_tray(cfg).walls()
    kwargs = {"obstacles": walls} if "obstacles" in inspect.signature(det.detect).parameters else {}
    from cpn_data.gripper import MAX_WIDTH
    from cpn_eval.collision import HandPoints, OccupancyLookup, count_occupied

    hand = HandPoints(cfg.detect.collision_spacing)
    tray = tray_counter(walls)
    calls, clear = {}, {}
    for k, path in enumerate(sorted(Path(folder).glob("*.h5"))):
        sc = read_scene(path)
        clean = Volume.from_arrays(sc.tsdf_clean, sc.origin, sc.voxel_size, sc.truncation)
        lookup = OccupancyLookup(clean.tensor(), clean.grid)
        for n, tsdf in sorted(sc.tsdf.items()):
            vol = Volume.from_arrays(tsdf, sc.origin, sc.voxel_size, sc.truncation)
            if k == 0 and not calls:
                det.detect(vol, **kwargs)  # warm-up
            res = det.detect(vol, **kwargs)
            calls.setdefault((int(sc.num_objects), n), []).append(res)
            if res.grasps:
                g = res.grasps[0]
                T = torch.as_tensor(g.pose[None], dtype=torch.float32)
                opening = torch.tensor([min(g.width + cfg.gripper.width_margin, MAX_WIDTH)])
                pts = hand.at_opening(float(opening[0])) @ g.pose[:3, :3].T + g.position
                hit = int(count_occupied(lookup, hand, T, opening)[0]) + tray(pts)
                clear.setdefault((int(sc.num_objects), n), []).append(hit == 0)
    rows = {}
    for (objects, views), res in sorted(calls.items()):
        rows[f"{objects}/{views}"] = {
            "objects": objects, "views": views, "volumes": len(res),
            "no_grasp": float(np.mean([not r.grasps for r in res])),
            "pairs_median": float(np.median([r.counts["pairs"] for r in res])),
            "free_poses_median": float(np.median([r.counts["free_poses"] for r in res])),
            "grasps_mean": float(np.mean([len(r.grasps) for r in res])),
            "planning_ms_median": float(np.median([r.timings_ms["total"] for r in res])),
            "best_clear_on_clean": float(np.mean(clear.get((objects, views), [np.nan]))),
        }
    return rows


def tray_counter(walls):
    """(P, 3) world points -> how many lie inside the tray walls."""
    def count(points):
        n = 0
        for T, half in walls:
            local = (points - T[:3, 3]) @ T[:3, :3]
            n += int(np.all(np.abs(local) <= half, axis=-1).sum())
        return n
    return count


def recall_markdown(rows: dict) -> str:
    lines = ["| objects | views | volumes | no grasp | pairs (median) | free poses (median) | grasps (mean) "
             "| planning ms (median) | best clear on clean |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows.values():
        lines.append(f"| {r['objects']} | {r['views']} | {r['volumes']} | {100 * r['no_grasp']:.0f} % | "
                     f"{r['pairs_median']:.0f} | {r['free_poses_median']:.0f} | {r['grasps_mean']:.1f} | "
                     f"{r['planning_ms_median']:.0f} | {100 * r['best_clear_on_clean']:.0f} % |")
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
    ap.add_argument("--symmetries", default=None, metavar="K[,K2...]",
                    help="time the CPN with its scores averaged over each of these symmetry counts (1, 2, 4, 8; "
                         "default: the profile's detect.symmetries)")
    ap.add_argument("--markdown", action="store_true")
    ap.add_argument("--recall", type=Path, help="folder of scene files: the recall study instead of timing")
    ap.add_argument("--checkpoint", type=Path, action="append",
                    help="a trained model to time (repeatable; default: random networks), or for --recall "
                         "(default assets/cpn.pt)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.recall:
        checkpoint = args.checkpoint[0] if args.checkpoint else DEFAULT_CHECKPOINT
        rows = recall(args.recall, args.profiles.split(",")[0], checkpoint, args.devices.split(",")[0])
        print(json.dumps({"scenes": str(args.recall), "threads": args.threads, "loadavg": os.getloadavg(),
                          "rows": rows}, indent=1))
        if args.markdown:
            print(recall_markdown(rows))
        return
    devices = [d for d in args.devices.split(",") if d == "cpu" or torch.cuda.is_available()]
    results = {"scenes": "files " + str(args.scenes) if args.scenes else
               "synthetic (tests/eval/synthetic.py random_scene, view='top')",
               "threads": args.threads, "cpu_count": os.cpu_count(),
               "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
               "loadavg_start": os.getloadavg(), "runs": []}
    with tempfile.TemporaryDirectory() as tmp:
        names = args.profiles.split(",")[:1] if args.checkpoint else args.profiles.split(",")
        profiles = {p: load_config(ROOT / "configs" / f"{p}.toml") for p in names}
        grids = {(c.tsdf.shape, c.tsdf.voxel_size, c.tsdf.origin) for c in profiles.values()}
        if len(grids) != 1:
            raise SystemExit("profiles with different TSDF grids: bench them one at a time (--profiles)")
        cfg0 = next(iter(profiles.values()))
        scenes = file_scenes(args.scenes, args.per_count) if args.scenes else \
            synthetic_scenes(cfg0, args.per_count, args.seed)
        labels, detectors = [], []
        asked = [int(k) for k in args.symmetries.split(",")] if args.symmetries else []
        for profile, cfg in profiles.items():
            counts = asked or [cfg.detect.symmetries]
            ckpts = args.checkpoint or [random_checkpoint(cfg, Path(tmp) / profile)]
            for device in devices:
                sym = [dataclasses.replace(cfg, detect=dataclasses.replace(cfg.detect, symmetries=k)) for k in counts]
                scorers = [("cpn", CpnScorer(c, device, cs), str(c) if args.checkpoint else "random", cs)
                           for c in ckpts for cs in sym]
                for name, scorer, ckpt, cs in scorers + [("antipodal", AntipodalScorer(), None, cfg)]:
                    labels.append({"profile": profile, "device": device, "scorer": name, "checkpoint": ckpt,
                                   "top_fraction": cfg.detect.top_fraction, "symmetries": cs.detect.symmetries})
                    detectors.append(GraspDetector(scorer, cs, device))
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
