"""Binary classification metrics (numpy), a logistic fit for what extra inputs could add, and the training
curves figure."""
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


def logistic_fit(features: np.ndarray, labels: np.ndarray, iterations: int = 30, ridge: float = 1e-6) -> np.ndarray:
    """(F + 1,) weights, bias last, of a logistic regression of (N,) 0/1 labels on (N, F) features.

    Newton's method on the mean log-loss with a small ridge on the weights (not the bias), so separable or
    constant features stay finite. For a handful of features over millions of pairs: F <= 10 or so.
    """
    x = np.c_[np.asarray(features, dtype=np.float64).reshape(len(labels), -1), np.ones(len(labels))]
    y = np.asarray(labels, dtype=np.float64).ravel()
    penalty = np.full(x.shape[1], ridge)
    penalty[-1] = 0.0
    w = np.zeros(x.shape[1])
    for _ in range(iterations):
        p = 1 / (1 + np.exp(-np.clip(x @ w, -50, 50)))
        grad = x.T @ (p - y) / len(y) + penalty * w
        hess = (x * (p * (1 - p))[:, None]).T @ x / len(y) + np.diag(penalty + 1e-12)
        step = np.linalg.solve(hess, grad)
        w -= step
        if np.max(np.abs(step)) < 1e-9:
            break
    return w


def cross_fitted_ap(features: np.ndarray, labels: np.ndarray, groups: np.ndarray) -> list[float]:
    """AP of a :func:`logistic_fit` scored on pairs it was not fitted on: [fitted on the even groups and scored
    on the odd ones, the other way round]. features: (N, F); labels, groups: (N,), groups integer (say, scene
    indices, so that the views of one scene stay on one side)."""
    x = np.asarray(features, dtype=np.float64).reshape(len(labels), -1)
    labels = np.asarray(labels).ravel() > 0.5
    even = np.asarray(groups).ravel() % 2 == 0
    out = []
    for fit, score in ((even, ~even), (~even, even)):
        w = logistic_fit(x[fit], labels[fit])
        out.append(round(average_precision(x[score] @ w[:-1], labels[score]), 4))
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
