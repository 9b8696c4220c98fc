"""Physics trials of scene labels: do the pairs the labels call positive hold when the hand grasps them?

For each scene file, the settled world is rebuilt from the file (table, tray,
the objects at their stored poses, their cached collision shapes) and the
object labels are moved into it as ``cpn make-scenes`` does
(:mod:`cpn_data.scene_labels`): pairs visible in ``tsdf_clean`` and labelled 1
on their object. Each is put in one of three kinds by the hand check:

- ``free``: an approach is free with the hand at the closing line (a positive
  with or without ``scene.depth_rule``);
- ``pulled``: free only with the hand moved back from the table by the
  detector's grasp depth (a positive only with the rule);
- ``colliding``: no approach is free either way (a collision negative);
- ``rejected``: pairs labelled 0 on their object (the friction cone or the
  torque test turned them down, an approach being free on the object) whose
  hand is free in the scene with the rule: what the object labels leave out.

Up to ``--per-kind`` pairs of each kind per scene are grasped with the floating
Panda hand of ``eval-clutter --robot hand`` (:func:`cpn_eval.grasping.execute_hand`),
each in a freshly rebuilt world, at the most top-down free approach (for
``colliding``: the most top-down approach that clears the table) and the
grasp depth of the rule. A success is what that protocol counts as one: the
hand stops at its first contact, closes, and lifts an object. Prints one JSON
object: per kind, trials, successes, the success rate and the failure reasons;
and the ``free`` trials by the pair's torque ratio (:func:`cpn_data.antipodal.torque_ratios`,
the centre of mass's distance from the contact line over the width) and by width;
and the ``free`` and ``rejected`` trials by the height of the pair's midpoint
over the table (``by_height``; low objects), the rejected ones also by why
their object turned them down (``rejected_by_test``: ``cone``, the labels'
antipodal quality under the friction cone's, else ``torque``).
Scenes made from labels with ``labels.torque_ratio = 0`` show what the torque
test takes out; ``--config configs/stress.toml`` grasps under the harder physics.

Usage: python bench/bench_label_trials.py --data OUT [--data OUT2 ...] --labels LABELS_DIR
       [--scenes N] [--per-kind K] [--kinds free,pulled,colliding,rejected] [--by-height] [--seed S]
       [--config TOML]
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from cpn_data import gripper  # noqa: E402
from cpn_data.antipodal import torque_ratios  # noqa: E402
from cpn_data.config import load_config  # noqa: E402
from cpn_data.errors import CpnError  # noqa: E402
from cpn_data.geometry import matrix_to_quat, normalize  # noqa: E402
from cpn_data.grid import Grid  # noqa: E402
from cpn_data.scene_labels import (APPROACH_MAX_Z, PullBack, SceneObject, approach_z, scene_free,  # noqa: E402
                                   scene_pairs, surface_mask, table_collisions)
from cpn_data.scenes import load_object, object_shape, scene_tray  # noqa: E402
from cpn_data.simulation import World  # noqa: E402
from cpn_data.store import read_scene  # noqa: E402
from cpn_eval.detector import Grasp  # noqa: E402
from cpn_eval.grasping import execute_hand  # noqa: E402
from cpn_train.dataset import scene_files  # noqa: E402

KINDS = ("free", "pulled", "colliding", "rejected")
TORQUE_BINS = (0.0, 1.0, 2.0, 3.0, 5.0, np.inf)  # torque ratio bins of the free trials
WIDTH_BINS = (0.0, 0.01, 0.02, 0.03, 0.05, gripper.MAX_WIDTH)  # m
HEIGHT_BINS = (0.0, 0.015, 0.03, 0.06, np.inf)  # m: the pair's midpoint over the table top (z = 0)


def binned(values, successes, edges) -> list[dict]:
    """Trials and success rate of the values (N,) in each bin [edges[i], edges[i+1])."""
    values, successes = np.asarray(values, dtype=float), np.asarray(successes, dtype=bool)
    out = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (values >= lo) & (values < hi)
        out.append({"from": lo, "to": None if np.isinf(hi) else hi, "trials": int(m.sum()),
                    "successes": int(successes[m].sum()),
                    "success_rate": round(float(successes[m].mean()), 3) if m.any() else None})
    return out


def pair_kinds(cfg, sc, objects, grid, tray):
    """Visible pairs with an approach free on their object: world pairs (dict of (M, 3) p1, p2, e1, e2 and (M,)
    owner, the object index, quality, the labels' antipodal quality, and height, the midpoint's z), kind (M,)
    index into KINDS (-1: labelled 0 and no approach free in the scene), the approach bits free with the rule
    (M, K), those clear of the table (M, K) and the rule's depths (M, K) m."""
    cat, owner = scene_pairs(objects)
    quality = np.concatenate([np.asarray(o.labels.quality, dtype=np.float64) for o in objects])
    visible = (surface_mask(sc.tsdf_clean, grid, cat["p1"], cfg.scene.surface_threshold)
               & surface_mask(sc.tsdf_clean, grid, cat["p2"], cfg.scene.surface_threshold))
    idx = np.flatnonzero(visible & cat["free"].any(axis=1))
    K = cat["free"].shape[1]
    rule = PullBack.from_config(cfg)
    margin = cfg.gripper.width_margin
    at_line = scene_free(objects, cat, owner, idx, tray, cfg.scene, margin, K, None)
    pulled = scene_free(objects, cat, owner, idx, tray, cfg.scene, margin, K, rule)
    kind = np.where(at_line.any(axis=1), 0, np.where(pulled.any(axis=1), 1, 2))
    kind = np.where(cat["label"][idx], kind, np.where(pulled.any(axis=1), KINDS.index("rejected"), -1))
    p1, p2 = cat["p1"][idx], cat["p2"][idx]
    e1, e2 = cat["e1"][idx], cat["e2"][idx]
    openings = np.minimum(np.linalg.norm(p2 - p1, axis=1) + margin, gripper.MAX_WIDTH)
    centres, g = 0.5 * (p1 + p2), normalize(p2 - p1)
    depth = rule.depths(centres, g, e1, e2, openings, K)
    clear = ~table_collisions(centres, g, e1, e2, openings, K, depth=depth) & (approach_z(e1, e2, K) <= APPROACH_MAX_Z)
    return (dict(p1=p1, p2=p2, e1=e1, e2=e2, owner=owner[idx], quality=quality[idx], height=centres[:, 2]), kind,
            pulled, clear, depth)


def grasp_of(pairs, m, angles, depth) -> Grasp | None:
    """The grasp of pair m at its most top-down approach among ``angles`` (K,) bool, moved back by its depth."""
    K = len(angles)
    if not angles.any():
        return None
    t = 2 * np.pi * np.arange(K) / K
    z = np.cos(t)[:, None] * pairs["e1"][m] + np.sin(t)[:, None] * pairs["e2"][m]
    k = int(np.flatnonzero(angles)[np.argmin(z[angles, 2])])
    y = normalize(pairs["p2"][m] - pairs["p1"][m])
    R = np.stack([np.cross(y, z[k]), y, z[k]], axis=1)
    centre = 0.5 * (pairs["p1"][m] + pairs["p2"][m]) - depth[m, k] * z[k]
    width = float(np.linalg.norm(pairs["p2"][m] - pairs["p1"][m]))
    return Grasp(centre, matrix_to_quat(R), width, 1.0, contacts=np.stack([pairs["p1"][m], pairs["p2"][m]]))


def trial(cfg, shapes, poses, tray, grasp) -> str:
    """Grasp in a freshly built world of the scene; returns the outcome's reason ('success', 'slipped', ...)."""
    world = World(time_step=cfg.scene.time_step)
    try:
        world.add_table(cfg.scene.friction)
        world.add_tray(tray, cfg.scene.friction)
        for shape, T in zip(shapes, poses):
            shape.add_to(world, T, cfg.scene.friction)
        world.step(int(round(0.1 / cfg.scene.time_step)))  # let the contacts of the stored poses settle
        return execute_hand(world, grasp, cfg).reason
    finally:
        world.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, action="append", required=True, help="make-scenes OUT (repeatable)")
    ap.add_argument("--labels", type=Path, required=True, help="the labels folder the scenes were made from")
    ap.add_argument("--config", type=Path, default=None)
    ap.add_argument("--scenes", type=int, default=8, help="scenes used, spread evenly over the files")
    ap.add_argument("--per-kind", type=int, default=8, help="pairs of each kind grasped per scene")
    ap.add_argument("--kinds", default=",".join(KINDS), help="the kinds grasped, comma-separated")
    ap.add_argument("--by-height", action="store_true",
                    help="--per-kind pairs of each kind from each height group (by_height) instead of from all")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    kinds = args.kinds.split(",")
    if not set(kinds) <= set(KINDS):
        raise CpnError(f"--kinds: expected some of {','.join(KINDS)}, got '{args.kinds}'")
    cfg = load_config(args.config)
    tray = scene_tray(cfg)
    files = scene_files(args.data)
    files = [files[i] for i in np.unique(np.linspace(0, len(files) - 1, min(args.scenes, len(files))).astype(int))]
    rng = np.random.default_rng(args.seed)
    reasons = {k: Counter() for k in KINDS}
    counts = {k: 0 for k in KINDS}
    free_trials = []  # (torque ratio, width, success) of each free trial
    heights = {"free": [], "rejected": []}  # (midpoint z, success) of each trial of these kinds
    by_test = {"cone": Counter(), "torque": Counter()}  # the rejected trials' outcomes by the test that failed
    cone = 1 - math.atan(cfg.labels.friction) / (math.pi / 2)  # the labels' friction-cone quality
    for path in files:
        sc = read_scene(path)
        grid = Grid(tuple(sc.origin), sc.shape, sc.voxel_size)
        labels = [load_object(args.labels, n) for n in sc.names]
        objects = [SceneObject(lab, np.asarray(T, dtype=np.float64), float(s))
                   for lab, T, s in zip(labels, sc.poses, sc.scales)]
        if any(abs(o.scale - 1.0) > 1e-9 for o in objects):
            raise CpnError(f"{path}: scaled objects are not supported here")
        shapes = [object_shape(cfg, lab, [args.labels], (0.6, 0.6, 0.6, 1.0)) for lab in labels]
        pairs, kind, pulled, clear, depth = pair_kinds(cfg, sc, objects, grid, tray)
        for k, name in enumerate(KINDS):
            rows = np.flatnonzero(kind == k)
            counts[name] += len(rows)
            if name not in kinds:
                continue
            groups = [rows]
            if args.by_height:  # as many of each height group (HEIGHT_BINS) as --per-kind asks
                z = pairs["height"][rows]
                groups = [rows[(z >= lo) & (z < hi)] for lo, hi in zip(HEIGHT_BINS[:-1], HEIGHT_BINS[1:])]
            picked = [rng.choice(g, size=min(args.per_kind, len(g)), replace=False) for g in groups]
            for m in np.concatenate(picked).astype(int):
                grasp = grasp_of(pairs, m, pulled[m] if name != "colliding" else clear[m], depth)
                reason = ("no approach clears the table" if grasp is None else
                          trial(cfg, shapes, [o.T_world_obj for o in objects], tray, grasp))
                reasons[name][reason] += 1
                if name in heights and grasp is not None:
                    heights[name].append((float(pairs["height"][m]), reason == "success"))
                if name == "rejected" and grasp is not None:
                    by_test["cone" if pairs["quality"][m] < cone else "torque"][reason] += 1
                if name == "free" and grasp is not None:
                    o = pairs["owner"][m]
                    T = objects[o].T_world_obj
                    com = T[:3, :3] @ shapes[o].centre_of_mass + T[:3, 3]
                    p1, p2 = pairs["p1"][m:m + 1], pairs["p2"][m:m + 1]
                    free_trials.append((float(torque_ratios(p1, p2, com)[0]), float(np.linalg.norm(p2 - p1)),
                                        reason == "success"))
        print(f"{path.name}: " + ", ".join(f"{n} {dict(reasons[n])}" for n in KINDS), file=sys.stderr, flush=True)
    out = {"scenes": len(files), "per_kind": args.per_kind, "pairs_by_kind": counts}
    for name in KINDS:
        n = sum(reasons[name].values())
        out[name] = {"trials": n, "successes": reasons[name]["success"],
                     "success_rate": round(reasons[name]["success"] / n, 3) if n else None,
                     "reasons": dict(reasons[name])}
    ratio, width, ok = (np.array(c) for c in zip(*free_trials)) if free_trials else ([], [], [])
    out["free_by_torque_ratio"] = binned(ratio, ok, TORQUE_BINS)
    out["free_by_width"] = binned(width, ok, WIDTH_BINS)
    out["by_height"] = {name: binned(*zip(*rows), HEIGHT_BINS) if rows else [] for name, rows in heights.items()}
    out["rejected_by_test"] = {test: {"trials": sum(c.values()), "successes": c["success"], "reasons": dict(c)}
                               for test, c in by_test.items()}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    try:
        main()
    except CpnError as exc:
        sys.exit(f"error: {exc}")
