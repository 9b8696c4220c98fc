"""Binary classification metrics (numpy) and the training curves figure."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np


def bce_with_logits(logits: np.ndarray, labels: np.ndarray, pos_weight: float = 1.0) -> np.ndarray:
    """Per-pair binary cross-entropy of logits; positives weighted by ``pos_weight`` (as torch's pos_weight)."""
    x = np.asarray(logits, dtype=np.float64)
    y = np.asarray(labels, dtype=np.float64)
    softplus_neg = np.logaddexp(0.0, -x)  # -log sigmoid(x)
    softplus_pos = np.logaddexp(0.0, x)  # -log (1 - sigmoid(x))
    return pos_weight * y * softplus_neg + (1 - y) * softplus_pos


def average_precision(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the precision-recall curve as sum_n (R_n - R_{n-1}) P_n over score thresholds.

    scores, labels: (N,); labels 1 = positive. Tied scores form one threshold
    (as scikit-learn's average_precision_score). NaN without positives.
    """
    scores = np.asarray(scores, dtype=np.float64).ravel()
    labels = np.asarray(labels).ravel() > 0.5
    n_pos = int(labels.sum())
    if n_pos == 0:
        return float("nan")
    order = np.argsort(-scores, kind="mergesort")
    s, y = scores[order], labels[order]
    last = np.r_[np.flatnonzero(np.diff(s) != 0), len(s) - 1]  # last index of each distinct score
    tp = np.cumsum(y)[last]
    precision = tp / (last + 1)
    recall = tp / n_pos
    return float(np.sum(np.diff(np.r_[0.0, recall]) * precision))


def binary_metrics(logits: np.ndarray, labels: np.ndarray, pos_weight: float = 1.0) -> dict:
    """loss (weighted BCE), accuracy, precision, recall (at score 0.5) and average precision of (N,) logits."""
    logits = np.asarray(logits, dtype=np.float64).ravel()
    y = np.asarray(labels).ravel() > 0.5
    pred = logits > 0
    tp = int(np.sum(pred & y))
    return {
        "loss": float(np.mean(bce_with_logits(logits, y, pos_weight))) if len(y) else float("nan"),
        "accuracy": float(np.mean(pred == y)) if len(y) else float("nan"),
        "precision": tp / int(pred.sum()) if pred.any() else float("nan"),
        "recall": tp / int(y.sum()) if y.any() else float("nan"),
        "ap": average_precision(1 / (1 + np.exp(-logits)), y),
    }


def balanced_resample(labels: np.ndarray, seed: int = 0) -> np.ndarray:
    """Indices of a balanced resample of (N,) labels: min(#pos, #neg) of each class, drawn without replacement."""
    y = np.asarray(labels).ravel() > 0.5
    pos, neg = np.flatnonzero(y), np.flatnonzero(~y)
    k = min(len(pos), len(neg))
    rng = np.random.default_rng(seed)
    return np.concatenate([rng.choice(pos, k, replace=False), rng.choice(neg, k, replace=False)])


def natural_and_balanced(logits: np.ndarray, labels: np.ndarray, pos_weight: float = 1.0) -> dict:
    """:func:`binary_metrics` on all pairs (the data's own class balance) plus ``balanced_<key>`` on a
    balanced resample of them and ``positive_share``, the positives' share of all pairs."""
    logits, labels = np.asarray(logits).ravel(), np.asarray(labels).ravel()
    out = binary_metrics(logits, labels, pos_weight)
    idx = balanced_resample(labels)
    out.update({f"balanced_{k}": v for k, v in binary_metrics(logits[idx], labels[idx], pos_weight).items()})
    out["positive_share"] = float(np.mean(labels > 0.5)) if len(labels) else float("nan")
    return out


def json_safe(d: dict) -> dict:
    """NaN and infinity -> None, so the dict writes as standard JSON."""
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}


def plot_curves(rows: list[dict], path: Path) -> None:
    """Draw train/validation loss and validation accuracy, precision, recall, AP per epoch to ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def col(key):
        return [np.nan if r.get(key) is None else r[key] for r in rows]

    epochs = col("epoch")
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(10, 4))
    ax0.plot(epochs, col("train_loss"), "o-", label="train")
    ax0.plot(epochs, col("val_loss"), "o-", label="validation")
    ax0.set(xlabel="epoch", ylabel="BCE loss", title="loss")
    ax0.legend()
    for key in ("accuracy", "precision", "recall", "ap", "balanced_ap"):
        if any(r.get(f"val_{key}") is not None for r in rows):
            ax1.plot(epochs, col(f"val_{key}"), "o-", label=key.replace("_", " "))
    ax1.set(xlabel="epoch", ylim=(0, 1.02), title="validation")
    ax1.legend()
    fig.tight_layout()
    path = Path(path)
    tmp = path.with_name(path.stem + ".tmp" + path.suffix)
    fig.savefig(tmp, dpi=80)
    plt.close(fig)
    tmp.replace(path)
