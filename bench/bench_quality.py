"""Pair-classification quality of a checkpoint on the validation scenes it never saw.

Every labelled pair of every ``tsdf/<n>`` volume of the validation split (the
split `cpn train` uses, by scene) is scored twice: by the CPN and by the
normal-based antipodal baseline (the quality of the smoothed TSDF's gradient
normals against the contact line, as ``cpn_eval.scorers.AntipodalScorer``).
Reports average precision and accuracy (threshold 0.5 for the CPN; for the
baseline, the friction-cone threshold of the labels, quality >= 1 - atan(mu) / 90 deg)
on all pairs, at the data's own class balance, and on a balanced resample.

Usage: python bench/bench_quality.py --data OUT [--data OUT2 ...] --checkpoint RUN/checkpoints/best.pt
       [--split val|all] [--hand-fit A] [--symmetries K] [--clearances C1,C2,...] [--markdown]
Prints one JSON object: all pairs, and per view count (tsdf/<n>), per object
count and per height of the pair's midpoint over the table (``by_height``, in
mm: low objects, where the arm's last-object slips are; with the share of
each kind among its negatives), and ``by_negative_kind``: which negatives
the scorers mistake for positives. That needs the kind of each negative, which a scene file records
only as counts for the labels of all its views (``label_stats``: collisions,
then pairs labelled 0 on their object, then mismatched, then hard mismatched), so it covers the
volumes that hold exactly those pairs (the volume of all the views); ``--split all`` scores every scene (scenes of held-out objects, say
procedural-test), ``--symmetries K`` averages the CPN's scores over K of
the grid's 8 turns and mirrors (:mod:`cpn_train.symmetry`; ``by_symmetry``
then gives the AP under each one alone), ``--split val`` the validation scenes of ``cpn train``'s split
(give the same ``--data`` folders as the training run), ``--markdown`` also
prints the table to stderr. With ``--hand-fit A``, or a model that reads the
hand-fit numbers (:mod:`cpn_train.hand_fit`), or ``--clearances`` (then 8
approaches unless a model or ``--hand-fit`` gives A), ``hand_fit`` gives the AP of the
share of free approaches alone and of the CPN's scores kept only where an
approach is free, and ``by_negative_kind`` the share of each kind that has a
free approach.

``--clearances C1,C2,...`` (metres) asks what the clear shares of
``model.hand_fit_clearances`` would add before any training with them
(README, "Hand clearance"): ``clearances`` gives, per clearance, the share of
the positives and of each negative kind with a clear approach and the AP of
the clear share alone, and ``cross_fitted_ap`` the AP of a logistic fit of
the CPN's logit alone, with each share and with all of them
(:func:`cpn_train.metrics.cross_fitted_ap`: fitted on the even scenes and
scored on the odd ones, then the other way round).

``ranking`` says how well each ranking orders the pairs by how antipodal they
truly are: the rank correlation (Spearman) with the pair's quality on the
scene's ``tsdf_clean`` (:func:`cpn_train.pair_quality.clean_pair_quality`,
the graded targets' quality) among the positives, and over each volume's 40
best-ranked pairs (``detect.max_top_pairs``) their mean clean quality and
their share of positives. The rankings: the CPN's score, the TSDF normals'
quality (the antipodal baseline), their product (the ``cpn`` scorer's
default ranking, ``detect.quality_weight = 1``), and for a model with a
quality head its estimate and the score times it (``detect.quality_source =
"network"``).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from cpn_data.config import load_config  # noqa: E402
from cpn_data.grid import Grid  # noqa: E402
from cpn_data.scene_labels import NEGATIVE_KINDS, negative_kinds  # noqa: E402
from cpn_data.store import (read_clean_tsdf, read_scene_volume, scene_object_names, scene_stats,  # noqa: E402
                             scene_volume_keys)
from cpn_data.tsdf import gaussian_smooth  # noqa: E402
from cpn_eval.detect import DEFAULT_CHECKPOINT  # noqa: E402
from cpn_eval.volume import Sampler  # noqa: E402
from cpn_train.checkpoint import load_model  # noqa: E402
from cpn_train.dataset import scene_files, split_scenes  # noqa: E402
from cpn_train.hand_fit import HandFit  # noqa: E402
from cpn_train.metrics import average_precision, balanced_resample, cross_fitted_ap  # noqa: E402
from cpn_train.pair_quality import clean_pair_quality  # noqa: E402
from cpn_train.symmetry import COUNTS, symmetric_scores  # noqa: E402

CHUNK = 4096  # pairs per network call
TOP = 40  # best-ranked pairs per volume in the ranking report (detect.max_top_pairs)
HEIGHTS = (0.0, 0.015, 0.03, 0.06)  # m: lower edges of the by_height groups (the table top is z = 0)


def antipodal_scores(tsdf: np.ndarray, pairs: np.ndarray, cfg) -> np.ndarray:
    """(P,) quality 1 - max(a1, a2) / (pi/2) of the smoothed TSDF's normals at the contacts."""
    smooth = Sampler(torch.from_numpy(gaussian_smooth(tsdf, cfg.tsdf.smooth_kernel, cfg.tsdf.smooth_sigma2)))
    u = torch.from_numpy(pairs.astype(np.float32))
    n1 = torch.nn.functional.normalize(smooth.gradient(u[:, 0]), dim=-1)
    n2 = torch.nn.functional.normalize(smooth.gradient(u[:, 1]), dim=-1)
    g = torch.nn.functional.normalize(u[:, 1] - u[:, 0], dim=-1)
    worst = torch.arccos(torch.minimum(-(n1 * g).sum(-1), (n2 * g).sum(-1)).clamp(-1, 1))
    return (1 - worst / (math.pi / 2)).clamp(0, 1).numpy()


def cpn_scores(model, tsdf: np.ndarray, pairs: np.ndarray, fit: torch.Tensor | None = None,
               symmetries: int = 1) -> tuple[np.ndarray, np.ndarray | None]:
    """(symmetries, P) CPN scores under each of the first ``symmetries`` of the grid's symmetries
    (:mod:`cpn_train.symmetry`; their mean is the symmetry-averaged score), and the (P,) mean estimated
    quality of a model with a quality head (else None); fit: the pairs' (P, 3) hand-fit numbers, for a
    model with that input."""
    out = symmetric_scores(model, torch.from_numpy(tsdf), torch.from_numpy(pairs.astype(np.float32)),
                           fit if model.cfg.hand_fit else None, symmetries, chunk=CHUNK, each=True,
                           quality=model.cfg.quality_head)
    return (out[0].numpy(), out[1].numpy().mean(0)) if model.cfg.quality_head else (out.numpy(), None)


def ranking_report(rankings: dict, clean: np.ndarray, labels: np.ndarray, volume: np.ndarray) -> dict:
    """Per ranking (name -> (pairs,) values): Spearman correlation with the clean quality among the
    positives, and the mean clean quality and positive share of each volume's TOP best-ranked pairs."""
    from scipy.stats import spearmanr

    pos = labels > 0
    starts = np.flatnonzero(np.r_[True, volume[1:] != volume[:-1]])
    bounds = list(zip(starts, np.r_[starts[1:], len(volume)]))  # each volume's pairs lie together
    out = {}
    for name, values in rankings.items():
        top = np.concatenate([a + np.argsort(-values[a:b], kind="stable")[:TOP] for a, b in bounds])
        out[name] = {"spearman_positives": round(float(spearmanr(values[pos], clean[pos])[0]), 4),
                     f"top{TOP}_clean_quality": round(float(clean[top].mean()), 4),
                     f"top{TOP}_positive_share": round(float(pos[top].mean()), 4)}
    return out


def summary(scores: np.ndarray, labels: np.ndarray, threshold: float) -> dict:
    return {"ap": round(average_precision(scores, labels), 4),
            "accuracy": round(float(np.mean((scores >= threshold) == labels.astype(bool))), 4)}


def report(cpn: np.ndarray, anti: np.ndarray, labels: np.ndarray, anti_threshold: float) -> dict:
    """AP and accuracy of both scorers on all pairs (natural balance) and on a balanced resample."""
    idx = balanced_resample(labels)
    return {"pairs": int(len(labels)), "positive_share": round(float(labels.mean()), 4),
            "natural": {"cpn": summary(cpn, labels, 0.5), "antipodal": summary(anti, labels, anti_threshold)},
            "balanced": {"cpn": summary(cpn[idx], labels[idx], 0.5),
                         "antipodal": summary(anti[idx], labels[idx], anti_threshold)}}


def kind_report(cpn: np.ndarray, anti: np.ndarray, kinds: np.ndarray, free: np.ndarray | None = None) -> dict:
    """Per negative kind: its share of the negatives and of the CPN's false positives (score >= 0.5), and
    the AP of positives against that kind alone and against all negatives but it; with ``free`` (which
    pairs have an approach the hand fits, by the hand-fit numbers), the share of each kind that has one."""
    pos = kinds == 0
    fp = (kinds > 0) & (cpn >= 0.5)
    out = {"pairs": int(len(kinds)), "cpn_false_positives": int(fp.sum())}
    if free is not None:
        out["positives_with_free_approach"] = round(float(free[pos].mean()), 4) if pos.any() else None
    for i, name in enumerate(NEGATIVE_KINDS, start=1):
        if not (kinds == i).any():  # say, hard mismatched negatives in scenes made before them
            out[name] = {"negatives": 0}
            continue
        alone, without = pos | (kinds == i), (kinds != i)
        out[name] = {"negatives": int((kinds == i).sum()),
                     "share_of_negatives": round(float((kinds == i).sum() / max(1, (kinds > 0).sum())), 4),
                     "share_of_cpn_false_positives": round(float((fp & (kinds == i)).sum() / max(1, fp.sum())), 4),
                     "cpn_ap_alone": round(average_precision(cpn[alone], pos[alone]), 4),
                     "antipodal_ap_alone": round(average_precision(anti[alone], pos[alone]), 4),
                     "cpn_ap_without": round(average_precision(cpn[without], pos[without]), 4)}
        if free is not None:
            out[name]["with_free_approach"] = round(float(free[kinds == i].mean()), 4) if (kinds == i).any() else None
    return out


def _clearances(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"want metres separated by commas, got {text!r}") from None
    if not values or any(not 0 < v < 0.1 for v in values):
        raise argparse.ArgumentTypeError(f"clearances must lie in (0, 0.1) m, got {text!r}")
    return values


def clearance_report(clearances, cpn: np.ndarray, labels: np.ndarray, kinds: np.ndarray, clear: np.ndarray,
                     scene: np.ndarray) -> dict:
    """What the (P, C) clear shares at the C clearances tell: alone, per negative kind, and beside the CPN's
    (P,) scores in a logistic fit scored on other scenes (``scene``, (P,) scene indices)."""
    pos, has = labels > 0, clear > 0
    p = np.clip(cpn, 1e-6, 1 - 1e-6)
    logit = (np.log(p) - np.log1p(-p))[:, None]
    names = [f"{1000 * c:g}_mm" for c in clearances]
    out = {"clearances": list(clearances),
           "positives_with_clear_approach": dict(zip(names, np.round(has[pos].mean(0), 4).tolist())),
           "with_clear_approach": {name: dict(zip(names, np.round(has[kinds == i].mean(0), 4).tolist()))
                                   for i, name in enumerate(NEGATIVE_KINDS, start=1) if (kinds == i).any()},
           "share_ap": {n: round(average_precision(clear[:, k], labels), 4) for k, n in enumerate(names)},
           "cross_fitted_ap": {"cpn_logit": cross_fitted_ap(logit, labels, scene)}}
    for k, name in enumerate(names):
        out["cross_fitted_ap"][f"with_{name}"] = cross_fitted_ap(np.c_[logit, clear[:, k]], labels, scene)
    if len(names) > 1:
        out["cross_fitted_ap"]["with_all"] = cross_fitted_ap(np.c_[logit, clear], labels, scene)
    return out


def height_groups(z: np.ndarray) -> np.ndarray:
    """(N,) world heights (m) of pairs' midpoints -> (N,) int64 index of their ``HEIGHTS`` group (-1: below
    the table top)."""
    return np.searchsorted(HEIGHTS, z, side="right") - 1


def kind_shares(kinds: np.ndarray) -> dict:
    """{"negative_kinds": share of each of NEGATIVE_KINDS among the negatives whose kind is known} (``kinds`` as
    in :func:`kind_report`, -1 where unknown), or {} when none is known."""
    known = kinds[kinds > 0]
    if not len(known):
        return {}
    return {"negative_kinds": {name: round(float((known == i).mean()), 4)
                               for i, name in enumerate(NEGATIVE_KINDS, start=1)}}


def _height_name(i: int) -> str:
    """The by_height key of group i: "15-30" (mm), the last one "60+"."""
    lo = f"{1000 * HEIGHTS[i]:.0f}"
    return f"{lo}-{1000 * HEIGHTS[i + 1]:.0f}" if i + 1 < len(HEIGHTS) else f"{lo}+"


def markdown(result: dict) -> str:
    """The AP table: one row per group (all, per view count, per object count, per height)."""
    rows = ["| volumes | pairs | positives | CPN AP (natural) | antipodal AP (natural) | CPN accuracy (natural) "
            "| CPN AP (balanced) | antipodal AP (balanced) |", "|---|---|---|---|---|---|---|---|"]
    groups = [("all", result["all"])] + [(f"{n} views", r) for n, r in result["by_views"].items()] + \
        [(f"{k} objects", r) for k, r in result["by_objects"].items()] + \
        [(f"{h} mm high", r) for h, r in result.get("by_height", {}).items()]
    for name, r in groups:
        rows.append(f"| {name} | {r['pairs']} | {100 * r['positive_share']:.1f} % | {r['natural']['cpn']['ap']:.3f} "
                    f"| {r['natural']['antipodal']['ap']:.3f} | {r['natural']['cpn']['accuracy']:.3f} "
                    f"| {r['balanced']['cpn']['ap']:.3f} | {r['balanced']['antipodal']['ap']:.3f} |")
    return "\n".join(rows)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", type=Path, action="append",
                    help="scene folder (make-scenes' OUT); repeat to join several (default: out/demo, make demo's)")
    ap.add_argument("--checkpoint", type=Path, default=DEFAULT_CHECKPOINT)
    ap.add_argument("--config", type=Path, default=None)
    ap.add_argument("--split", choices=("val", "all"), default="val",
                    help="val: the validation scenes of `cpn train`'s split; all: every scene (held-out objects)")
    ap.add_argument("--max-scenes", type=int, default=None)
    ap.add_argument("--hand-fit", type=int, default=0, metavar="A",
                    help="also report what the hand-fit numbers of A approaches alone tell (default: the model's "
                         "A when it reads them)")
    ap.add_argument("--symmetries", type=int, choices=COUNTS, default=None,
                    help="average the CPN's scores over this many of the grid's symmetries (default: the "
                         "config's detect.symmetries)")
    ap.add_argument("--clearances", type=_clearances, default=(), metavar="C1,C2,...",
                    help="also report what the clear shares at these clearances (m) tell, alone and beside the "
                         "CPN's logit (module docstring)")
    ap.add_argument("--markdown", action="store_true", help="also print the table to stderr")
    args = ap.parse_args()
    args.data = args.data or [Path(__file__).resolve().parent.parent / "out" / "demo"]
    cfg = load_config(args.config)
    torch.set_num_threads(2)
    symmetries = args.symmetries or cfg.detect.symmetries
    model, meta = load_model(args.checkpoint)
    approaches = model.cfg.hand_fit or args.hand_fit or (8 if args.clearances else 0)
    # one hand fit for the model's numbers and the asked-for clear shares: the model's clearances, then the others
    own = tuple(model.cfg.hand_fit_clearances)
    fit_clearances = own + tuple(c for c in args.clearances if c not in own)
    model_columns = 3 + len(own)  # what the model reads
    report_columns = [3 + fit_clearances.index(c) for c in args.clearances]
    hand_fit = HandFit(approaches, cfg, fit_clearances) if approaches else None
    files = scene_files(args.data)
    scenes = split_scenes(files, cfg.train.val_fraction)[1] if args.split == "val" else files
    scenes = scenes[:args.max_scenes] if args.max_scenes else scenes
    cpn, anti, labels, views, objects, kinds, free, learned, clean, volume = [], [], [], [], [], [], [], [], [], []
    clear, scene_id, heights = [], [], []
    for s_index, path in enumerate(scenes):
        num_objects = len(scene_object_names(path))
        label_stats = scene_stats(path).get("label_stats", {})
        scene_pairs = []  # of all the scene's volumes, for one smoothing of its tsdf_clean
        for n in scene_volume_keys(path):
            tsdf, pos, neg, g = read_scene_volume(path, n)
            grid = Grid(tuple(float(v) for v in g["origin"]), tuple(tsdf.shape), g["voxel_size"])
            pairs = np.concatenate([pos, neg])
            k = negative_kinds(len(pos), len(neg), label_stats)
            kinds.append(np.full(len(pairs), -1, np.int8) if k is None else k)
            labels.append(np.r_[np.ones(len(pos)), np.zeros(len(neg))].astype(np.uint8))
            fit = hand_fit(torch.from_numpy(tsdf), grid, torch.from_numpy(pairs.astype(np.float32))) \
                if hand_fit is not None else None
            scores, quality = cpn_scores(model, tsdf, pairs, None if fit is None else fit[:, :model_columns],
                                         symmetries)
            cpn.append(scores)
            if quality is not None:
                learned.append(quality)
            scene_pairs.append(pairs)
            volume.append(np.full(len(pairs), len(volume)))
            free.append(fit[:, 0].numpy() if fit is not None else np.zeros(0))
            clear.append(fit[:, report_columns].numpy() if args.clearances else np.zeros(0))
            scene_id.append(np.full(len(pairs), s_index))
            anti.append(antipodal_scores(tsdf, pairs, cfg))
            views.append(np.full(len(pairs), int(n)))
            heights.append(grid.voxel_to_world(pairs.mean(axis=1))[:, 2])
            objects.append(np.full(len(pairs), num_objects))
        clean.append(clean_pair_quality(read_clean_tsdf(path), np.concatenate(scene_pairs), cfg.tsdf.smooth_kernel,
                                        cfg.tsdf.smooth_sigma2))
    each = np.concatenate(cpn, axis=1)  # (symmetries, pairs)
    cpn, anti, labels = each.mean(0), np.concatenate(anti), np.concatenate(labels)
    views, objects, kinds = np.concatenate(views), np.concatenate(objects), np.concatenate(kinds)
    height_group = height_groups(np.concatenate(heights))
    free = np.concatenate(free) if hand_fit is not None else None  # (pairs,) share of free approaches
    anti_threshold = 1 - math.atan(cfg.labels.friction) / (math.pi / 2)
    rankings = {"cpn": cpn, "antipodal": anti, "cpn_times_antipodal": cpn * anti}
    if model.cfg.quality_head:
        learned = np.concatenate(learned)
        rankings |= {"quality_head": learned, "cpn_times_quality_head": cpn * learned}

    def group(mask):
        return report(cpn[mask], anti[mask], labels[mask], anti_threshold)

    result = {"checkpoint": str(args.checkpoint), "epoch": meta["epoch"], "data": [str(d) for d in args.data],
              "split": args.split, "symmetries": symmetries, "scenes": len(scenes),
              "volumes": int(sum(len(scene_volume_keys(p)) for p in scenes)),
              "all": group(np.ones(len(labels), bool)),
              "by_views": {int(n): group(views == n) for n in np.unique(views)},
              "by_objects": {int(k): group(objects == k) for k in np.unique(objects)},
              "by_height": {_height_name(i): group(height_group == i) | kind_shares(kinds[height_group == i])
                            for i in range(len(HEIGHTS)) if (height_group == i).any()},
              "by_negative_kind": kind_report(cpn[kinds >= 0], anti[kinds >= 0], kinds[kinds >= 0],
                                              None if free is None else free[kinds >= 0] > 0),
              "ranking": ranking_report(rankings, np.concatenate(clean), labels, np.concatenate(volume))}
    if symmetries > 1:  # natural-balance AP of the scores under each symmetry alone, in SYMMETRIES' order
        result["by_symmetry"] = [round(average_precision(e, labels), 4) for e in each]
    if free is not None:  # the hand-fit numbers alone, and as a filter on the CPN's scores
        result["hand_fit"] = {"approaches": approaches, "model_reads_them": bool(model.cfg.hand_fit),
                              "free_share_ap": round(average_precision(free, labels), 4),
                              "cpn_ap_where_free": round(average_precision(cpn * (free > 0), labels), 4)}
    if args.clearances:
        result["clearances"] = clearance_report(args.clearances, cpn, labels, kinds, np.concatenate(clear),
                                                np.concatenate(scene_id))
    print(json.dumps(result, indent=1))
    if args.markdown:
        print(markdown(json.loads(json.dumps(result))), file=sys.stderr)


if __name__ == "__main__":
    main()
