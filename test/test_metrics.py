import numpy as np
import pytest

from fmap_vpr.metrics import pr_curve, recall_at_k, reference_thresholds, summarise


def naive_counts(quality, correct, has_truth, th):
    tp = fp = fn = tn = 0
    for q, c, h in zip(quality, correct, has_truth):
        if q <= th:
            tp, fp = (tp + 1, fp) if c else (tp, fp + 1)
        elif h:
            fn += 1
        else:
            tn += 1
    return tp, fp, fn, tn


def test_reference_thresholds_are_the_63_values():
    th = reference_thresholds()
    assert th.size == 63
    assert th[:3].tolist() == [0.0001, 0.0005, 0.001]
    assert 0.01 in th and 0.011 in th and 0.02 in th and 0.025 in th and 0.1 in th
    assert 0.12 in th and 0.5 in th and 0.6 in th and th[-1] == 1.0
    assert np.all(np.diff(th) > 0)


def test_counts_equal_naive_loop():
    rng = np.random.default_rng(0)
    quality = rng.random(200)
    correct = rng.random(200) < 0.6
    has_truth = correct | (rng.random(200) < 0.5)
    curve = pr_curve(quality, correct, has_truth, reference_thresholds())
    for i, th in enumerate(curve.thresholds):
        assert (curve.tp[i], curve.fp[i], curve.fn[i], curve.tn[i]) == naive_counts(
            quality, correct, has_truth, th)


def test_hand_computed_curve():
    quality = np.array([0.01, 0.02, 0.03, 0.5])
    correct = np.array([True, False, True, False])
    has = np.array([True, True, True, False])
    curve = pr_curve(quality, correct, has)
    assert curve.thresholds.tolist() == [0.01, 0.02, 0.03, 0.5]
    # 0.01: TP1 FP0 FN2 | 0.02: TP1 FP1 FN1 | 0.03: TP2 FP1 FN0 | 0.5: TP2 FP2 FN0 TN0.
    # An accepted wrong match is an FP only (not also an FN), as in the reference code.
    assert curve.tn.tolist() == [1, 1, 1, 0]
    assert curve.precision.tolist() == pytest.approx([1.0, 0.5, 2 / 3, 0.5])
    assert curve.recall.tolist() == pytest.approx([1 / 3, 0.5, 1.0, 1.0])
    assert curve.max_f1 == pytest.approx(0.8)
    assert curve.recall_at_100p == pytest.approx(1 / 3)
    # Trapezoids over (0,1),(1/3,1),(1/2,1/2),(1,2/3),(1,1/2).
    assert curve.auc == pytest.approx(1 / 3 + (1 / 6) * 0.75 + 0.5 * (0.5 + 2 / 3) / 2)


def test_recall_at_k_and_summary():
    gt = np.zeros((3, 6), dtype=bool)
    gt[0, 1] = gt[1, 4] = True  # query 2 has no true reference
    topk = np.array([[1, 2, 3], [0, 2, 4], [5, 4, 3]])
    assert recall_at_k(topk[:, :1], gt) == 0.5
    assert recall_at_k(topk, gt) == 1.0
    s = summarise(np.array([0.1, 0.2, 0.3]), topk[:, 0], gt)
    assert s['recall_at_1'] == 0.5
    assert s['num_queries'] == 3
