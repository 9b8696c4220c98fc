"""Pair-classification quality of a checkpoint on the validation scenes it never saw.

Every labelled pair of every ``tsdf/<n>`` volume of the validation split (the
split `cpn train` uses, by scene) is scored twice: by the CPN and by the
normal-based antipodal baseline (the quality of the smoothed TSDF's gradient
normals against the contact line, as ``cpn_eval.scorers.AntipodalScorer``).
Reports average precision and accuracy (threshold 0.5 for the CPN; for the
baseline, the friction-cone threshold of the labels, quality >= 1 - atan(mu) / 90 deg)
on all pairs, at the data's own class balance, and on a balanced resample.

Usage: python bench/bench_quality.py --data OUT --checkpoint RUN/checkpoints/best.pt
Prints one JSON object.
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
from cpn_data.store import read_scene_volume, scene_volume_keys  # noqa: E402
from cpn_data.tsdf import gaussian_smooth  # noqa: E402
from cpn_eval.volume import Sampler  # noqa: E402
from cpn_train.checkpoint import load_model  # noqa: E402
from cpn_train.dataset import scene_files, split_scenes  # noqa: E402
from cpn_train.metrics import average_precision  # noqa: E402

CHUNK = 4096  # pairs per network call


def antipodal_scores(tsdf: np.ndarray, pairs: np.ndarray, cfg) -> np.ndarray:
    """(P,) quality 1 - max(a1, a2) / (pi/2) of the smoothed TSDF's normals at the contacts."""
    smooth = Sampler(torch.from_numpy(gaussian_smooth(tsdf, cfg.tsdf.smooth_kernel, cfg.tsdf.smooth_sigma2)))
    u = torch.from_numpy(pairs.astype(np.float32))
    n1 = torch.nn.functional.normalize(smooth.gradient(u[:, 0]), dim=-1)
    n2 = torch.nn.functional.normalize(smooth.gradient(u[:, 1]), dim=-1)
    g = torch.nn.functional.normalize(u[:, 1] - u[:, 0], dim=-1)
    worst = torch.arccos(torch.minimum(-(n1 * g).sum(-1), (n2 * g).sum(-1)).clamp(-1, 1))
    return (1 - worst / (math.pi / 2)).clamp(0, 1).numpy()


@torch.no_grad()
def cpn_scores(model, tsdf: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    feats = model.encode(torch.from_numpy(tsdf)[None, None])
    out = [torch.sigmoid(model.classify(feats, torch.from_numpy(pairs[i:i + CHUNK].astype(np.float32))[None]))[0]
           for i in range(0, len(pairs), CHUNK)]
    return torch.cat(out).numpy()


def summary(scores: np.ndarray, labels: np.ndarray, threshold: float) -> dict:
    return {"ap": round(average_precision(scores, labels), 4),
            "accuracy": round(float(np.mean((scores >= threshold) == labels.astype(bool))), 4)}


def balanced(scores: np.ndarray, labels: np.ndarray, rng) -> tuple[np.ndarray, np.ndarray]:
    pos, neg = np.flatnonzero(labels == 1), np.flatnonzero(labels == 0)
    k = min(len(pos), len(neg))
    idx = np.concatenate([rng.choice(pos, k, replace=False), rng.choice(neg, k, replace=False)])
    return scores[idx], labels[idx]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", required=True, type=Path)
    ap.add_argument("--checkpoint", required=True, type=Path)
    ap.add_argument("--config", type=Path, default=None)
    ap.add_argument("--max-scenes", type=int, default=None)
    args = ap.parse_args()
    cfg = load_config(args.config)
    torch.set_num_threads(2)
    model, meta = load_model(args.checkpoint)
    _, val = split_scenes(scene_files(args.data), cfg.train.val_fraction)
    val = val[:args.max_scenes] if args.max_scenes else val
    cpn, anti, labels, volumes = [], [], [], 0
    for path in val:
        for n in scene_volume_keys(path):
            tsdf, pos, neg, _ = read_scene_volume(path, n)
            pairs = np.concatenate([pos, neg])
            labels.append(np.r_[np.ones(len(pos)), np.zeros(len(neg))].astype(np.uint8))
            cpn.append(cpn_scores(model, tsdf, pairs))
            anti.append(antipodal_scores(tsdf, pairs, cfg))
            volumes += 1
    cpn, anti, labels = np.concatenate(cpn), np.concatenate(anti), np.concatenate(labels)
    anti_threshold = 1 - math.atan(cfg.labels.friction) / (math.pi / 2)
    rng = np.random.default_rng(0)
    cb, lb = balanced(cpn, labels, rng)
    rng = np.random.default_rng(0)
    ab, _ = balanced(anti, labels, rng)
    print(json.dumps({
        "checkpoint": str(args.checkpoint), "epoch": meta["epoch"], "val_scenes": len(val), "volumes": volumes,
        "pairs": int(len(labels)), "positive_share": round(float(labels.mean()), 4),
        "all_pairs": {"cpn": summary(cpn, labels, 0.5), "antipodal": summary(anti, labels, anti_threshold)},
        "balanced": {"cpn": summary(cb, lb, 0.5), "antipodal": summary(ab, lb, anti_threshold)},
    }, indent=1))


if __name__ == "__main__":
    main()
