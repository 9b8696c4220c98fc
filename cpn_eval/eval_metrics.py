"""Clutter-removal figures from round records (pure arithmetic, DESIGN.md section 4).

A round record: ``{"num_objects": requested, "objects": placed, "removed": n,
"end": reason, "attempts": [{"success": bool, "reason": str, ...}, ...]}``.
GSR = successes / attempts and DR = objects removed / objects placed, both
pooled over rounds. The paper leaves attempts that ended at a joint limit out
of its figures: ``gsr_without_joint_limit`` does the same, ``gsr`` counts them.
"""
from __future__ import annotations

from collections import Counter

import numpy as np


def _ratio(a: int, b: int) -> float | None:
    return round(a / b, 4) if b else None


def summarize(rounds: list[dict]) -> dict:
    """The ``summary`` of results.json for a list of round records."""
    attempts = [a for r in rounds for a in r["attempts"]]
    successes = sum(bool(a["success"]) for a in attempts)
    joint_limit = sum(a["reason"] == "joint_limit" for a in attempts)
    objects = sum(int(r["objects"]) for r in rounds)
    removed = sum(int(r["removed"]) for r in rounds)
    no_grasp_left = sum(r["end"] == "no_grasp" and r["removed"] < r["objects"] for r in rounds)
    return {
        "gsr": _ratio(successes, len(attempts)),
        "dr": _ratio(removed, objects),
        "attempts": len(attempts),
        "successes": successes,
        "objects": objects,
        "removed": removed,
        "rounds": len(rounds),
        "gsr_without_joint_limit": _ratio(successes, len(attempts) - joint_limit),
        "failures": dict(sorted(Counter(a["reason"] for a in attempts if not a["success"]).items())),
        "ends": dict(sorted(Counter(r["end"] for r in rounds).items())),
        "no_grasp_rounds": no_grasp_left,  # rounds that ended with no grasp while objects remained
        "no_grasp_share": _ratio(no_grasp_left, len(rounds)),
    }


def paired_difference(a: list[dict], b: list[dict], samples: int = 2000, seed: int = 0) -> dict:
    """GSR and DR of rounds ``a`` minus those of ``b``, with 95 % bootstrap intervals (fractions, not %).

    Rounds are paired by their ``index``: with the same seed, round k of every
    scorer starts from the same scene, so only rounds both lists hold count.
    The bootstrap resamples those rounds (``samples`` times, with replacement)
    and pools each resample as :func:`summarize` does, so a hard scene stays
    hard for both sides. An interval that holds 0 means the rounds do not tell
    the two apart. A figure with no attempts (or objects) on either side is None.

    ``environments`` counts the pairs whose two records name the same
    environment (``same``), different ones (``different``: the pair shares
    its draws but not its settling, :mod:`cpn_data.environment`) or not both
    one (``unknown``, records from before fingerprints).
    """
    ia, ib = {int(r["index"]): r for r in a}, {int(r["index"]): r for r in b}
    common = sorted(set(ia) & set(ib))
    out = {"rounds": len(common), "samples": samples, "environments": environment_pairs(
        [ia[i].get("environment") for i in common], [ib[i].get("environment") for i in common])}

    def counts(rounds):  # (R, 4): successes, attempts, removed, objects per round
        return np.array([[sum(bool(x["success"]) for x in r["attempts"]), len(r["attempts"]),
                          int(r["removed"]), int(r["objects"])] for r in rounds], float).reshape(-1, 4)

    ca, cb = counts([ia[i] for i in common]), counts([ib[i] for i in common])
    pick = np.random.default_rng(seed).integers(0, len(common), (samples, len(common))) if common else None
    for name, num, den in (("gsr", 0, 1), ("dr", 2, 3)):
        if not common or min(ca[:, den].sum(), cb[:, den].sum()) == 0:
            out[f"{name}_diff"], out[f"{name}_diff_95"] = None, None
            continue
        out[f"{name}_diff"] = round(float(ca[:, num].sum() / ca[:, den].sum() - cb[:, num].sum() / cb[:, den].sum()), 4)
        with np.errstate(invalid="ignore", divide="ignore"):  # a resample may draw only rounds without attempts
            d = (ca[pick, num].sum(1) / ca[pick, den].sum(1)) - (cb[pick, num].sum(1) / cb[pick, den].sum(1))
        lo, hi = np.nanpercentile(d, [2.5, 97.5])
        out[f"{name}_diff_95"] = [round(float(lo), 4), round(float(hi), 4)]
    return out


def environment_pairs(ea: list, eb: list) -> dict:
    """{"same", "different", "unknown"}: counts of the pairs (ea[k], eb[k]) of environment fingerprints."""
    out = {"same": 0, "different": 0, "unknown": 0}
    for x, y in zip(ea, eb):
        out["unknown" if x is None or y is None else "same" if x == y else "different"] += 1
    return out


def by_count(rounds: list[dict]) -> dict:
    """``by_count`` of results.json: :func:`summarize` per requested object count (keys are strings)."""
    counts = sorted({int(r["num_objects"]) for r in rounds})
    return {str(n): summarize([r for r in rounds if int(r["num_objects"]) == n]) for n in counts}


def table(summary: dict, by: dict) -> list[str]:
    """Printable lines: one row per object count and one for all rounds."""
    head = f"{'objects':>8} {'rounds':>6} {'attempts':>8} {'GSR %':>6} {'DR %':>6} {'no-grasp':>8}  failures"
    rows = [head]

    def pct(v):
        return "   -  " if v is None else f"{100 * v:6.1f}"

    for key, s in list(by.items()) + [("all", summary)]:
        fails = ", ".join(f"{k} {v}" for k, v in s["failures"].items()) or "-"
        rows.append(f"{key:>8} {s['rounds']:>6} {s['attempts']:>8} {pct(s['gsr'])} {pct(s['dr'])} "
                    f"{s['no_grasp_rounds']:>8}  {fails}")
    return rows
