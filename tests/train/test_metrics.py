"""cpn_train/metrics.py: average precision, binary metrics, BCE, the logistic check, curves."""
import math

import numpy as np
import torch

from cpn_train.metrics import (average_precision, balanced_resample, bce_with_logits, binary_metrics, cross_fitted_ap,
                               json_safe, logistic_fit, natural_and_balanced, plot_curves)


def test_average_precision_known_answers():
    # ranks 1 and 3 positive: precisions 1 and 2/3 at recalls 0.5 and 1
    assert math.isclose(average_precision([0.9, 0.8, 0.7, 0.6], [1, 0, 1, 0]), (1 + 2 / 3) / 2)
    assert average_precision([0.9, 0.8, 0.7], [1, 1, 0]) == 1.0
    assert math.isclose(average_precision([0.1, 0.2, 0.9], [1, 1, 0]), (1 / 2 + 2 / 3) / 2)
    # a tie between a positive and a negative is one threshold: precision 1/2 at recall 1
    assert average_precision([0.5, 0.5], [1, 0]) == 0.5
    assert math.isnan(average_precision([0.5, 0.2], [0, 0]))


def test_average_precision_of_random_scores_is_the_positive_rate():
    rng = np.random.default_rng(0)
    labels = rng.random(20000) < 0.3
    assert abs(average_precision(rng.random(20000), labels) - labels.mean()) < 0.02


def test_binary_metrics_known_answer_and_bce_matches_torch():
    logits = np.array([2.0, -1.0, 0.5, -3.0, 1.0])
    labels = np.array([1, 1, 0, 0, 1])
    m = binary_metrics(logits, labels, pos_weight=2.0)
    assert m["accuracy"] == 3 / 5 and m["precision"] == 2 / 3 and m["recall"] == 2 / 3
    want = torch.nn.functional.binary_cross_entropy_with_logits(
        torch.tensor(logits), torch.tensor(labels, dtype=torch.float64), pos_weight=torch.tensor(2.0))
    assert math.isclose(m["loss"], want.item(), rel_tol=1e-12)
    assert math.isclose(m["ap"], (1 + 1 + 3 / 4) / 3)  # positives at ranks 1, 2 and 4
    assert np.all(np.isfinite(bce_with_logits(np.array([-800.0, 800.0]), np.array([1, 0]))))
    assert json_safe({"a": float("nan"), "b": 1.0}) == {"a": None, "b": 1.0}


def test_natural_and_balanced_metrics():
    # 2 positives among 10: at the natural balance the top-ranked negative costs more precision
    logits = np.array([5.0, 4.0, 3.0, -1, -2, -3, -4, -5, -6, -7])
    labels = np.array([1, 0, 1, 0, 0, 0, 0, 0, 0, 0])
    m = natural_and_balanced(logits, labels)
    assert math.isclose(m["ap"], (1 + 2 / 3) / 2) and math.isclose(m["positive_share"], 0.2)
    assert math.isclose(m["accuracy"], 0.9)
    idx = balanced_resample(labels)
    assert sorted(labels[idx]) == [0, 0, 1, 1] and len(set(idx)) == 4
    assert m["balanced_ap"] >= m["ap"] and m["balanced_accuracy"] in (0.75, 1.0)
    assert np.array_equal(balanced_resample(labels), idx)  # deterministic


def test_plot_curves_writes_a_png(tmp_path):
    rows = [{"epoch": e, "train_loss": 1 / e, "val_loss": 1.2 / e, "val_accuracy": 0.5, "val_precision": None,
             "val_recall": 0.4, "val_ap": 0.6} for e in (1, 2, 3)]
    plot_curves(rows, tmp_path / "curves.png")
    assert (tmp_path / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert list(tmp_path.iterdir()) == [tmp_path / "curves.png"]


def test_metric_rows_drop_a_line_cut_short(tmp_path):
    from cpn_train.train import _metric_rows

    p = tmp_path / "metrics.jsonl"
    p.write_text('{"epoch": 1, "val_ap": 0.5}\n{"epoch": 2, "val_ap": 0.6}\n{"epoch": 3, "va')
    assert [r["epoch"] for r in _metric_rows(p)] == [1, 2]


def test_logistic_fit_recovers_known_weights():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(200000, 2))
    labels = rng.random(200000) < 1 / (1 + np.exp(-(1.5 * x[:, 0] - 0.5 * x[:, 1] - 2.0)))
    w = logistic_fit(x, labels)
    assert np.allclose(w, [1.5, -0.5, -2.0], atol=0.05)
    # separable data stays finite, and a constant feature (the bias again) gets no weight: the ridge leaves it
    # to the unpenalised bias
    w = logistic_fit(np.c_[np.r_[-np.ones(50), np.ones(50)], np.ones(100)], np.r_[np.zeros(50), np.ones(50)])
    assert np.all(np.isfinite(w)) and w[0] > 5 and abs(w[1]) < 1e-6 and abs(w[2]) < 1e-6


def test_cross_fitted_ap_gains_only_from_an_informative_feature():
    rng = np.random.default_rng(1)
    n = 40000
    labels = rng.random(n) < 0.1
    weak = labels + rng.normal(scale=1.5, size=n)  # a noisy score
    extra = labels + rng.normal(scale=1.5, size=n)  # independent evidence of the same label
    noise = rng.normal(size=n)
    groups = np.arange(n) // 100
    alone = cross_fitted_ap(weak[:, None], labels, groups)
    assert alone == [round(average_precision(weak[groups % 2 == 1], labels[groups % 2 == 1]), 4),
                     round(average_precision(weak[groups % 2 == 0], labels[groups % 2 == 0]), 4)]
    both = cross_fitted_ap(np.c_[weak, extra], labels, groups)
    useless = cross_fitted_ap(np.c_[weak, noise], labels, groups)
    assert min(both) > max(alone) + 0.05
    assert max(abs(u - a) for u, a in zip(useless, alone)) < 0.01
