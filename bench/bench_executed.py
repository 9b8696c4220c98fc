"""The executed grasps of clutter runs, looked at on the true geometry of the objects they met.

Each ``cpn eval-clutter`` attempt records the objects as it found them
(``objects_before``: name, scale, pose). This script takes each attempt's two
contacts into the frame of the object they lie nearest to and measures there,
on the object's labelled mesh (``labels/<name>.h5`` of ``cpn label-meshes``):

- off_surface_mm: the larger distance of the two contacts from the surface;
- angle_deg: the larger angle between the closing line and the mesh's
  inward normals at the nearest surface points (inside the friction cone when
  at most atan(labels' friction));
- torque: the centre of mass's distance from the closing line over the width
  (:func:`cpn_data.antipodal.torque_ratios`; the labels reject above
  ``labels.torque_ratio``);
- passes: inside the cone and within the torque ratio (the labels' tests
  but the hand's collision check, which the executed grasp has passed or
  failed in the simulation itself);
- width_mm.

(The labelled pairs themselves are too sparse to stand for an executed
pair: a few hundred to a few thousand per object, the nearest typically 1-2 cm
away. So the tests are applied to the executed contacts directly.)

Then it counts slips (and every failure) by these, so a run's failures can
be told apart: contacts off the true surface, pairs the labels would reject,
or good pairs that still slip. Prints one JSON document.

    python bench/bench_executed.py --out runs/eval/hand_pile_5_cpn_noisy --labels data/test/labels
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from cpn_data.antipodal import antipodal_quality, torque_ratios  # noqa: E402
from cpn_data.config import load_config  # noqa: E402
from cpn_data.store import read_labels  # noqa: E402
from cpn_eval.clutter import read_records  # noqa: E402


class LabelledObject:
    """An object's labelled mesh (object frame) and its centre of mass, for nearest-surface queries."""

    def __init__(self, path: Path):
        import trimesh

        lab = read_labels(path)
        self.mesh = trimesh.Trimesh(lab.vertices, lab.faces, process=False)
        self.centre = np.asarray(self.mesh.center_mass, dtype=np.float64)
        self.friction = float(lab.friction)

    def measure(self, c: np.ndarray) -> dict:
        """c: (2, 3) contacts, object frame (m) -> the figures of the module docstring."""
        _, dist, tri = self.mesh.nearest.on_surface(c)
        n = np.asarray(self.mesh.face_normals)[tri]  # outward
        width = float(np.linalg.norm(c[1] - c[0]))
        worst, _ = antipodal_quality(c[:1], c[1:], n[:1], n[1:])  # the worse of the two contacts' angles
        angle = float(np.degrees(worst[0]))
        return {"off_surface_mm": round(1e3 * float(dist.max()), 2), "angle_deg": round(angle, 1),
                "in_cone": bool(angle <= np.degrees(np.arctan(self.friction))),
                "torque": round(float(torque_ratios(c[:1], c[1:], self.centre)[0]), 3),
                "width_mm": round(1e3 * width, 1)}


def attempt_rows(records: list[dict], labels: Path) -> list[dict]:
    """One row per attempt with a grasp and recorded objects: its outcome and :meth:`LabelledObject.measure`
    on the object whose surface both contacts lie nearest to."""
    cache: dict[str, LabelledObject | None] = {}
    rows = []
    for r in records:
        for a in r["attempts"]:
            if not a.get("grasp") or "objects_before" not in a:
                continue
            contacts = np.asarray(a["grasp"]["contacts"], dtype=np.float64)
            best = None
            for obj in a["objects_before"]:
                name = obj["name"]
                if name not in cache:
                    path = labels / f"{name}.h5"
                    cache[name] = LabelledObject(path) if path.is_file() else None
                lab = cache[name]
                if lab is None:
                    continue
                T, s = np.asarray(obj["pose"]), float(obj["scale"])
                local = ((np.linalg.inv(T) @ np.c_[contacts, np.ones(2)].T).T[:, :3]) / s
                m = lab.measure(local)
                m["off_surface_mm"] = round(m["off_surface_mm"] * s, 2)  # back to world metres
                m["width_mm"] = round(m["width_mm"] * s, 1)
                if best is None or m["off_surface_mm"] < best["off_surface_mm"]:
                    best = dict(m, object=name)
            if best is not None:
                rows.append(dict(best, round=r["index"], reason=a["reason"], success=bool(a["success"]),
                                 score=a["grasp"].get("score"), quality=a["grasp"].get("quality")))
    return rows


def tally(rows: list[dict], key, bins: dict) -> dict:
    """{bin: {"attempts", "slipped", "failed", "slip_rate"}} over the rows that ``bins[bin](row[key])`` takes."""
    out = {}
    for name, take in bins.items():
        sel = [r for r in rows if r[key] is not None and take(r[key])]
        slipped = sum(r["reason"] == "slipped" for r in sel)
        failed = sum(not r["success"] for r in sel)
        out[name] = {"attempts": len(sel), "slipped": slipped, "failed": failed,
                     "slip_rate": round(slipped / len(sel), 3) if sel else None}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, action="append", required=True,
                    help="an eval-clutter OUT folder (a bench_eval cell); repeat to pool")
    ap.add_argument("--labels", type=Path, required=True, help="the labels folder of the evaluated objects")
    ap.add_argument("--config", type=Path, default=None, help="for labels.torque_ratio (default: default.toml)")
    ap.add_argument("--rows", type=Path, default=None, help="also write every attempt's row to this JSON file")
    args = ap.parse_args()
    for out in args.out:
        if not (out / "rounds").is_dir():
            sys.exit(f"error: --out {out}: no rounds/ folder (an eval-clutter OUT folder?)")
    if not args.labels.is_dir():
        sys.exit(f"error: --labels {args.labels}: folder not found")
    torque = load_config(args.config).labels.torque_ratio
    rows = [row for out in args.out for row in attempt_rows(read_records(out / "rounds"), args.labels)]
    if not rows:
        sys.exit("error: no attempt holds objects_before (runs from before eval-clutter recorded them?)")
    for r in rows:
        r["passes"] = bool(r["in_cone"] and r["torque"] <= torque)
    surface = {"on (< 2 mm)": lambda v: v < 2, "off (>= 2 mm)": lambda v: v >= 2}
    cone = {"inside": lambda v: v, "outside": lambda v: not v}
    torques = {f"<= {torque}": lambda v: v <= torque, f"> {torque}": lambda v: v > torque}
    tests = {"pass": lambda v: v, "fail": lambda v: not v}
    narrow = [r for r in rows if r["width_mm"] < 20]
    doc = {
        "attempts": len(rows), "slipped": sum(r["reason"] == "slipped" for r in rows),
        "by_surface": tally(rows, "off_surface_mm", surface),
        "by_cone": tally(rows, "in_cone", cone),
        "by_torque": tally(rows, "torque", torques),
        "by_width": tally(rows, "width_mm", {"< 20 mm": lambda v: v < 20, ">= 20 mm": lambda v: v >= 20}),
        "by_labels_tests": tally(rows, "passes", tests),
        "by_quality": tally(rows, "quality", {"< 0.8": lambda v: v < 0.8, ">= 0.8": lambda v: v >= 0.8}),
        "narrow_by_labels_tests": tally(narrow, "passes", tests),
        "narrow_by_cone": tally(narrow, "in_cone", cone),
        "narrow_by_torque": tally(narrow, "torque", torques),
        "narrow_by_surface": tally(narrow, "off_surface_mm", surface),
        "median_off_surface_mm": float(np.median([r["off_surface_mm"] for r in rows])),
        "median_angle_deg": float(np.median([r["angle_deg"] for r in rows])),
    }
    if args.rows:
        args.rows.write_text(json.dumps(rows, indent=1))
    print(json.dumps(doc, indent=1))


if __name__ == "__main__":
    main()
