"""Clutter-removal figures: ``cpn eval-clutter`` over a grid of protocols and scorers, side by side.

Each cell (robot, mode, object count, scorer, noise) is one resumable
evaluation in ``OUT/<cell>/`` with the same seed, so every scorer meets the
same rounds (the same objects, poses and scales). Prints one JSON document
with each cell's summary and wall time per attempt, and a Markdown table
with ``--markdown``. Where a run holds the cpn cell and a baseline cell of the
same protocol, ``versus`` gives cpn's GSR and DR minus the baseline's, with
95 % intervals from a bootstrap over the paired rounds
(:func:`cpn_eval.eval_metrics.paired_difference`): an interval that holds 0
means 100 rounds do not tell the two apart.

    python bench/bench_eval.py --suite hand --rounds 40 --workers 2 [--objects procedural-test] [--markdown]
    python bench/bench_eval.py --suite arm --rounds 20 --workers 2
    python bench/bench_eval.py --suite table --num-objects 10 --only hand_pile --rounds 100   # fuller piles
    python bench/bench_eval.py --suite table --only arm_pile --set detect.max_checked_pairs=0   # a setting changed

Suites: ``hand`` (VGN protocol: pile and packed, 5 objects, cpn / antipodal /
random, clean depth), ``hand-noise`` (the same with Kinect noise), ``arm``
(closed loop, pile, 5 and 10 objects, cpn / antipodal, Kinect noise), ``arm-clean``
(5 objects, clean depth), ``table`` (the README's table: hand pile and packed
and arm pile, 5 objects, noise off and on, cpn / antipodal / random).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cpn_data.config import load_config, override, parse_setting  # noqa: E402
from cpn_data.errors import CpnError  # noqa: E402
from cpn_eval.clutter import evaluate  # noqa: E402
from cpn_eval.detect import DEFAULT_CHECKPOINT  # noqa: E402
from cpn_eval.eval_metrics import paired_difference  # noqa: E402

SUITES = {
    "hand": [("hand", mode, 5, scorer, False) for mode in ("pile", "packed") for scorer in ("cpn", "antipodal", "random")],
    "hand-noise": [("hand", mode, 5, scorer, True) for mode in ("pile", "packed") for scorer in ("cpn", "antipodal")],
    "arm": [("arm", "pile", n, scorer, True) for n in (5, 10) for scorer in ("cpn", "antipodal")],
    "arm-clean": [("arm", "pile", n, scorer, False) for n in (5,) for scorer in ("cpn", "antipodal")],
    # the README's table: hand pile and packed, arm pile, 5 objects, noise off and on, every scorer
    "table": [(robot, mode, 5, scorer, noisy) for robot, mode in (("hand", "pile"), ("hand", "packed"), ("arm", "pile"))
              for noisy in (False, True) for scorer in ("cpn", "antipodal", "random")],
}


def cell_name(robot, mode, n, scorer, noisy) -> str:
    return f"{robot}_{mode}_{n}_{scorer}_{'noisy' if noisy else 'clean'}"


def _points(v: dict, key: str) -> str:
    """'+1.2 (-0.5 to +2.9)': a paired difference and its interval in points of %."""
    if v[key] is None:
        return "-"
    lo, hi = v[key + "_95"]
    return f"{100 * v[key]:+.1f} ({100 * lo:+.1f} to {100 * hi:+.1f})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suite", choices=sorted(SUITES), action="append", help="(repeatable; default: hand)")
    ap.add_argument("--objects", default="procedural-test")
    ap.add_argument("--rounds", type=int, default=40)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--checkpoint", default=str(DEFAULT_CHECKPOINT))
    ap.add_argument("--config", default=None)
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="a setting over --config's, e.g. detect.max_checked_pairs=0 (repeatable)")
    ap.add_argument("--out", default=str(ROOT / "out" / "bench_eval"))
    ap.add_argument("--num-objects", type=int, default=None, help="Objects per round in every cell instead of "
                    "the suite's own count (e.g. 10 for fuller piles)")
    ap.add_argument("--only", action="append", default=[], help="Run only cells whose name holds this text "
                    "(repeatable), e.g. hand_pile")
    ap.add_argument("--markdown", action="store_true")
    args = ap.parse_args()
    args.suite = args.suite or ["hand"]
    if args.num_objects is not None and args.num_objects < 1:
        ap.error(f"--num-objects must be a positive integer, got {args.num_objects}")

    try:
        base = load_config(args.config)
    except CpnError as err:
        ap.error(f"--config {err}")
    try:
        base = override(base, **dict(parse_setting(item) for item in args.set))
    except CpnError as err:
        ap.error(f"--set {err}")
    rows, seen, records = [], set(), {}
    for suite in args.suite:
        for robot, mode, n, scorer, noisy in SUITES[suite]:
            n = args.num_objects or n
            cfg = override(base, **{"eval.robot": robot, "eval.mode": mode, "eval.num_objects": [n],
                                    "eval.rounds": args.rounds})
            name = cell_name(robot, mode, n, scorer, noisy)
            if name in seen or (args.only and not any(o in name for o in args.only)):
                continue  # a cell once, though --num-objects or two suites name it twice
            seen.add(name)
            start = time.perf_counter()
            res = evaluate(cfg, args.objects, Path(args.out) / name, scorer=scorer,
                           checkpoint=args.checkpoint if scorer == "cpn" else None, noise_on=noisy,
                           workers=args.workers, seed=args.seed)
            s, records[name] = res["summary"], res["rounds"]
            times = [a["timing_ms"]["total"] / 1e3 for r in res["rounds"] for a in r["attempts"]]
            times.sort()
            rows.append({"cell": name, "robot": robot, "mode": mode, "objects": n, "scorer": scorer,
                         "noise": noisy, **{k: s[k] for k in ("gsr", "gsr_without_joint_limit", "dr", "attempts",
                                                             "successes", "removed", "rounds", "no_grasp_rounds",
                                                             "ends", "failures")},
                         "objects_placed": s["objects"],
                         "median_attempt_s": round(times[len(times) // 2], 2) if times else None,
                         "wall_s": round(time.perf_counter() - start, 1), "environments": res["environments"]})
            print(json.dumps(rows[-1]), file=sys.stderr)
    versus = []
    for r in rows:
        if r["scorer"] != "cpn":
            continue
        for other in ("antipodal", "random"):
            name = cell_name(r["robot"], r["mode"], r["objects"], other, r["noise"])
            if name in records:
                versus.append({"cell": r["cell"], "against": name,
                               **paired_difference(records[r["cell"]], records[name])})
    print(json.dumps({"objects": args.objects, "seed": args.seed, "cells": rows, "versus": versus}, indent=1))
    if args.markdown:
        print("\n| robot | mode | objects | scorer | noise | rounds | attempts | GSR % | DR % | no-grasp rounds | "
              "failures | s / attempt (median) |")
        print("|---|---|---|---|---|---|---|---|---|---|---|---|")
        for r in rows:
            # from the counts: the summary's ratios are rounded to 4 digits, and rounding those again can be off
            pct = lambda a, b: "-" if not b else f"{100 * a / b:.1f}"  # noqa: E731
            fails = ", ".join(f"{k} {v}" for k, v in r["failures"].items()) or "-"
            print(f"| {r['robot']} | {r['mode']} | {r['objects']} | {r['scorer']} | {'on' if r['noise'] else 'off'} | "
                  f"{r['rounds']} | {r['attempts']} | {pct(r['successes'], r['attempts'])} | "
                  f"{pct(r['removed'], r['objects_placed'])} | {r['no_grasp_rounds']} | "
                  f"{fails} | {r['median_attempt_s']} |")
        if versus:
            print("\n| cell | against | paired rounds | GSR difference, points (95 %) | DR difference, points (95 %) |")
            print("|---|---|---|---|---|")
            for v in versus:
                print(f"| {v['cell']} | {v['against']} | {v['rounds']} | {_points(v, 'gsr_diff')} | "
                      f"{_points(v, 'dr_diff')} |")


if __name__ == "__main__":
    try:
        main()
    except CpnError as exc:  # a user's mistake (a settings clash in --out, a missing file): one line
        sys.exit(f"error: {exc}")
