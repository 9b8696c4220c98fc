"""Clutter-removal figures from round records (pure arithmetic, DESIGN.md section 4).

A round record: ``{"num_objects": requested, "objects": placed, "removed": n,
"end": reason, "attempts": [{"success": bool, "reason": str, ...}, ...]}``.
GSR = successes / attempts and DR = objects removed / objects placed, both
pooled over rounds. The paper leaves attempts that ended at a joint limit out
of its figures: ``gsr_without_joint_limit`` does the same, ``gsr`` counts them.
"""
from __future__ import annotations

from collections import Counter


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
