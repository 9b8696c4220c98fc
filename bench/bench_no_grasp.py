"""Why clutter rounds end with no grasp: where the objects left lie, and (with --trace) what blocks the hand.

For each ``--out`` (a ``cpn eval-clutter`` OUT folder), the rounds that ended
``no_grasp``:

- the objects left (in the rounds with an attempt: a round whose first
  detector call found nothing recorded no poses), each with its distance (m)
  from the edge of the workspace footprint (:func:`cpn_eval.clutter_scene.workspace_bounds`: the
  tray's inner floor for ``--robot arm``), from the poses recorded before the
  round's last attempt; beside them the same distance of every object before
  every attempt of the folder, the base rate;
- how many of those rounds each object was left in.

With ``--trace N`` the first N such rounds are run again with the folder's
own settings (its config.json; a round repeats exactly only in the
environment that made it, which is checked against its record). The TSDF of
the round's last detector call is kept and detected on again with every pair
checked (``detect.min_pairs`` and ``detect.max_top_pairs`` raised to all),
once with the tray's walls and once without them. Per round: the pairs within
``--radius`` of each object left, the hand poses checked, and how many are
free with the walls and without. Free without the walls but not with them
means the walls, not the detector's pairs, leave no grasp; ``traced_summary``
counts the rounds free with the walls, free only without them, and free in
neither. ``--set
detect.KEY=VALUE`` detects once more, with the walls, under other settings.
Prints one JSON document.

    python bench/bench_no_grasp.py --out runs/eval/arm_pile_5_cpn_noisy --trace 10
"""
from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from cpn_data import environment  # noqa: E402
from cpn_data.config import config_from_dict, override, parse_setting  # noqa: E402
from cpn_data.errors import ConfigError  # noqa: E402
from cpn_data.objects import resolve_objects  # noqa: E402
from cpn_eval import clutter, clutter_scene  # noqa: E402
from cpn_eval.volume import Volume  # noqa: E402


def edge_distance(position, lo, hi) -> float:
    """Distance (m) of a point's (x, y) from the edge of the footprint [lo, hi] (negative outside)."""
    p = np.asarray(position, dtype=np.float64)[:2]
    return float(min((p - np.asarray(lo)[:2]).min(), (np.asarray(hi)[:2] - p).min()))


def left_objects(records: list[dict], lo, hi) -> tuple[list[dict], list[float]]:
    """(one row per object left in a no_grasp round, every object's edge distance before every attempt)."""
    rows, base = [], []
    for r in records:
        for a in r["attempts"]:
            base += [edge_distance(np.asarray(o["pose"])[:3, 3], lo, hi) for o in a.get("objects_before", [])]
        if r["end"] != "no_grasp" or not r["attempts"]:
            continue  # a round with no attempt at all recorded no poses
        before = {o["name"]: o for o in r["attempts"][-1].get("objects_before", [])}
        for name in r["left"]:
            if name in before:
                p = np.asarray(before[name]["pose"])[:3, 3]
                rows.append({"round": r["index"], "object": name, "position": np.round(p, 4).tolist(),
                             "edge_m": round(edge_distance(p, lo, hi), 4)})
    return rows, base


def trace_round(settings: dict, out: Path, index: int, radius: float, changes: dict | None = None) -> dict:
    """Run round ``index`` of ``out`` again; detect on its last TSDF with every pair, with and without walls
    (and, with ``changes``, {"detect.key": value}, once more with the walls and those settings)."""
    cfg = config_from_dict(settings["config"])
    specs = resolve_objects(cfg, settings["objects"])
    calls = []

    class Recording:
        """The round's detector, keeping each call's volume and obstacles."""

        def __init__(self, detector):
            self.inner = detector

        def detect(self, volume, obstacles=None):
            weights = volume.weights_tensor("cpu")  # copies: the fusion goes on after the call
            calls.append((Volume(volume.tensor("cpu").clone(), volume.grid, volume.truncation,
                                 None if weights is None else weights.clone()), obstacles))
            return self.inner.detect(volume, obstacles)

    make = clutter.detector_for
    with tempfile.TemporaryDirectory() as tmp:
        if (out / "collision").is_dir():  # the folder's collision shapes, not made again
            (Path(tmp) / "collision").symlink_to((out / "collision").resolve(), target_is_directory=True)
        job = clutter.EvalJob(cfg, tuple(specs), tmp, settings["scorer"], settings["checkpoint"], "cpu",
                              bool(settings["noise"]), bool(settings["open_loop"]), int(settings["seed"]))
        clutter.detector_for = lambda j, i: Recording(make(j, i))
        try:
            record = clutter.run_round(job, index)
        finally:
            clutter.detector_for = make
    row = {"round": index, "end": record["end"], "left": record["left"], "detector_calls": len(calls)}
    if not calls:
        return row
    volume, walls = calls[-1]
    every = dataclasses.replace(cfg.detect, min_pairs=10 ** 9, max_top_pairs=10 ** 9)
    detector = clutter._detector(dataclasses.replace(cfg, detect=every), settings["scorer"], settings["checkpoint"],
                                 "cpu", 0)
    with_walls = detector.detect(volume, walls)
    without = detector.detect(volume, None)
    p1 = with_walls.contacts.p1.cpu().numpy()
    before = {o["name"]: np.asarray(o["pose"])[:3, 3] for o in record["attempts"][-1]["objects_before"]} \
        if record["attempts"] else {}
    if changes:
        changed = override(dataclasses.replace(cfg, detect=every), **changes)
        other = clutter._detector(changed, settings["scorer"], settings["checkpoint"], "cpu", 0).detect(volume, walls)
        row.update(changed_pairs=other.counts["pairs"], changed_free_with_walls=other.counts["free_poses"],
                   changed_grasps=len(other.grasps))
    row.update(pairs=with_walls.counts["pairs"],
               pairs_near_left={n: int((np.linalg.norm(p1[:, :2] - before[n][:2], axis=1) < radius).sum())
                                for n in record["left"] if n in before},
               poses=with_walls.counts["poses"], free_with_walls=with_walls.counts["free_poses"],
               free_without_walls=without.counts["free_poses"])
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, action="append", required=True, help="eval-clutter OUT folder (repeatable)")
    ap.add_argument("--near", type=float, default=0.06, help="an object this close (m) to the edge counts as near it")
    ap.add_argument("--trace", type=int, default=0, help="run this many no_grasp rounds of each folder again")
    ap.add_argument("--radius", type=float, default=0.06, help="pairs within this (m, in x-y) of an object left")
    ap.add_argument("--round", type=int, action="append", default=[], help="trace only this round (repeatable)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="with --trace: detect once more with this setting, e.g. detect.ray_min=0.004 (repeatable)")
    args = ap.parse_args()
    changes = {}
    for item in args.set:
        try:
            key, value = parse_setting(item)
        except ConfigError as err:
            ap.error(f"--set {err}")
        if not key.startswith("detect."):
            ap.error(f"--set {item}: give detect.KEY=VALUE")
        changes[key] = value
    here = environment.fingerprint()
    report = []
    for out in args.out:
        if not (out / "rounds").is_dir() or not (out / "config.json").is_file():
            sys.exit(f"error: --out {out}: no rounds/ folder or config.json (an eval-clutter OUT folder?)")
        settings = json.loads((out / "config.json").read_text())
        cfg = config_from_dict(settings["config"])
        try:
            override(cfg, **changes)  # checks across settings, on this folder's config, before any round reruns
        except ConfigError as err:
            ap.error(f"--set with --out {out}: {err}")
        lo, hi = clutter_scene.workspace_bounds(cfg)
        records = clutter.read_records(out / "rounds")
        rows, base = left_objects(records, lo, hi)
        by_index = {r["index"]: r for r in records}
        edge = np.array([r["edge_m"] for r in rows])
        base = np.array(base)
        ended = sorted(r["index"] for r in records if r["end"] == "no_grasp")
        entry = {"out": str(out), "rounds": len(records), "no_grasp_rounds": len(ended),
                 "without_attempts": sum(not by_index[i]["attempts"] for i in ended),
                 "objects_left": len(rows), "walls": cfg.eval.robot == "arm",
                 "left_edge_median_m": round(float(np.median(edge)), 4) if len(edge) else None,
                 "left_near_edge": int((edge < args.near).sum()),
                 "all_edge_median_m": round(float(np.median(base)), 4) if len(base) else None,
                 "all_near_edge_share": round(float((base < args.near).mean()), 3) if len(base) else None,
                 "by_object": dict(collections.Counter(r["object"] for r in rows).most_common()),
                 "left": rows}
        traced = []
        for index in [i for i in ended if not args.round or i in args.round][:args.trace]:
            made = by_index[index].get("environment")
            if made != here:
                print(f"warning: round {index} of {out} was made in environment {made}, this is {here}: "
                      "it may not repeat", file=sys.stderr)
            traced.append(trace_round(settings, out, index, args.radius, changes))
            print(json.dumps(traced[-1]), file=sys.stderr)
        if traced:
            entry["traced"] = traced
            done = [t for t in traced if t["end"] == "no_grasp" and "poses" in t]
            entry["traced_summary"] = {
                "repeated_no_grasp": len(done),
                "free_with_walls": sum(t["free_with_walls"] > 0 for t in done),
                "walls_only": sum(t["free_with_walls"] == 0 and t["free_without_walls"] > 0 for t in done),
                "none_free_without_walls": sum(t["free_without_walls"] == 0 for t in done)}
        report.append(entry)
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
