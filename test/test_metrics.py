import numpy as np
import pytest

from fmap_vpr.errors import FmapVprError
from fmap_vpr.metrics import (
    pr_curve,
    recall_at_k,
    reference_thresholds,
    standard_figures,
    standard_pr,
    standard_recall_at_k,
    summarise,
)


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
    # Typed from the MATLAB `thresh` list (method.md section 3): no 0.006, no 0.016, 0.0175.
    matlab = ('0.0001 0.0005 0.001 0.0015 0.002 0.0025 0.003 0.0035 0.004 0.0045 0.005 0.0055 '
              '0.0065 0.007 0.0075 0.008 0.0085 0.009 0.0095 0.01 0.011 0.012 0.013 0.014 '
              '0.015 0.0175 0.02 0.025 0.03 0.035 0.04 0.045 0.05 0.06 0.07 0.08 0.09 0.1 '
              '0.12 0.14 0.16 0.18 0.2 0.22 0.24 0.26 0.28 0.3 0.32 0.34 0.36 0.38 0.4 0.42 '
              '0.44 0.46 0.48 0.5 0.6 0.7 0.8 0.9 1.0')
    expected = [float(v) for v in matlab.split()]
    assert len(expected) == 63
    assert reference_thresholds().tolist() == expected
    assert 0.006 not in expected and 0.016 not in expected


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
    assert recall_at_k(topk[:, :2], gt) == 0.5
    assert recall_at_k(topk, gt) == 1.0
    s = summarise(np.array([0.1, 0.2, 0.3]), topk[:, 0], gt, topk)
    # best = [1, 0, 5]: right, wrong, wrong (no truth). Thresholds 0.1 / 0.2 / 0.3:
    # TP1 FN1 (P 1, R 1/2) | TP1 FP1 (P 1/2, R 1) | TP1 FP2 (P 1/3, R 1).
    assert s['recall_at_1'] == 0.5 and s['num_queries'] == 3
    assert s['max_f1'] == pytest.approx(2 / 3)
    assert s['max_f1_reference_thresholds'] == pytest.approx(2 / 3)
    # (0,1) -> (1/2,1) -> (1,1/2) -> (1,1/3): 1/2 * 1 + 1/2 * 3/4 + 0.
    assert s['auc_pr'] == pytest.approx(0.875)
    assert s['recall_at_100p'] == pytest.approx(0.5)
    assert s['recall_at_5'] == 1.0 and s['recall_at_10'] == 1.0


# --- the field's standard metrics (VPR_Tutorial conventions), hand-computed --------------
# S: 4 references x 3 queries. Query 0's true reference is 0, query 1's is 2, query 2 has
# none. Reference 1 is a soft (nearby) match of query 1.
S = np.array([[0.9, 0.1, 0.5],
              [0.2, 0.8, 0.5],
              [0.3, 0.7, 0.4],
              [0.1, 0.2, 0.3]])
HARD = np.zeros((4, 3), dtype=bool)
HARD[0, 0] = HARD[2, 1] = True
SOFT = HARD.copy()
SOFT[1, 1] = True


def test_single_best_match_pr_hand_computed():
    # Best matches: q0 -> 0 (0.9, right), q1 -> 1 (0.8, wrong), q2 -> 0 (0.5 tie, lower
    # index; no true reference: a false positive). Recall over the 2 queries with truth.
    pr = standard_pr(S, HARD, matching='single')
    assert pr.precision[0] == 1.0 and pr.recall[0] == 0.0  # the prepended start point
    assert sorted(set(np.round(pr.precision, 6))) == pytest.approx([1 / 3, 0.5, 1.0])
    assert set(pr.recall[1:]) == {0.5}
    assert pr.auc == pytest.approx(0.5) and pr.recall_at_100p == 0.5
    # With the soft pair, q1's best match is ambiguous: left out of both counts, so the
    # one positive is found at precision 1 before q2's false positive.
    soft = standard_pr(S, HARD, SOFT, matching='single')
    assert soft.recall[1:].tolist() == [1.0] * 100
    assert soft.auc == pytest.approx(1.0) and soft.recall_at_100p == 1.0
    assert soft.precision[-1] == pytest.approx(0.5)


def test_multi_match_pr_hand_computed():
    # Every entry: 0.9 T, 0.8 F, 0.7 T, then only falses. (0,1) -> (1/2,1) -> drop to
    # (1/2,1/2) -> (1,2/3) -> ... -> (1,1/6): AUC = 1/2 + 1/2 * (1/2 + 2/3) / 2.
    pr = standard_pr(S, HARD)
    assert pr.auc == pytest.approx(0.5 + 7 / 24)
    assert pr.precision[-1] == pytest.approx(2 / 12) and pr.recall[-1] == 1.0
    # The soft entry (0.8) is pushed to min(S): both trues come first, AUC 1.
    assert standard_pr(S, HARD, SOFT).auc == pytest.approx(1.0)
    assert len(pr.precision) == 101  # 100 thresholds plus the start point


def test_standard_recall_at_k_hand_computed():
    # q0: 0 first (hit at 1); q1: 1 then 2 (hit at 2); q2 has no truth and is left out.
    assert standard_recall_at_k(S, HARD, 1) == 0.5
    assert standard_recall_at_k(S, HARD, 2) == 1.0
    # Ties go to the lower reference index.
    tie, truth = np.array([[0.5], [0.5]]), np.array([[False], [True]])
    assert standard_recall_at_k(tie, truth, 1) == 0.0
    assert standard_recall_at_k(tie, truth, 2) == 1.0
    assert standard_recall_at_k(S, np.zeros_like(HARD), 1) == 0.0
    # With the soft ground truth, q1's soft-only reference 1 (0.8) drops to min(S) and the
    # hard match 2 (0.7) comes first (VPR_Tutorial); the strict figure keeps it a miss.
    assert standard_recall_at_k(S, HARD, 1, SOFT) == 1.0
    figures = standard_figures(S, HARD, SOFT)
    assert figures == pytest.approx({'auc_pr_multi': 1.0, 'auc_pr_single': 1.0,
                                     'recall_at_1': 1.0, 'recall_at_5': 1.0,
                                     'recall_at_10': 1.0, 'recall_at_1_strict': 0.5,
                                     'recall_at_100p_single': 1.0})
    assert standard_figures(S, HARD)['recall_at_1'] == 0.5
    with pytest.raises(FmapVprError, match='must be equal'):
        standard_pr(S, HARD[:, :2])
    with pytest.raises(FmapVprError, match='matching must be one of'):
        standard_pr(S, HARD, matching='both')


def naive_recall_at_k(s, hard, soft, k):
    """One query at a time: soft-only pairs at min(S), ranked by (-score, reference)."""
    low = min(min(col) for col in s.tolist())
    hits, counted = 0, 0
    for j in range(s.shape[1]):
        if not any(hard[i][j] for i in range(s.shape[0])):
            continue
        counted += 1
        scores = [low if soft is not None and soft[i][j] and not hard[i][j] else s[i][j]
                  for i in range(s.shape[0])]
        ranked = sorted(range(s.shape[0]), key=lambda i: (-scores[i], i))
        hits += any(hard[i][j] for i in ranked[:k])
    return hits / counted if counted else 0.0


def test_standard_recall_at_k_with_soft_pairs_on_hand_built_matrices():
    # References x queries. q0: a soft-only neighbour (0.9) outranks the hard match (0.8);
    # q1: the hard match (0.6) ties with a non-soft reference of lower index (a miss at 1,
    # a hit at 2); q2: no hard match, only a soft one (left out); q3: a soft neighbour and
    # a wrong reference outrank the hard match (a hit at 2 with soft, at 3 without; q0
    # and q1 are hits at 2 either way).
    s = np.array([[0.9, 0.6, 0.9, 0.95],
                  [0.8, 0.6, 0.1, 0.90],
                  [0.1, 0.2, 0.2, 0.85],
                  [0.3, 0.1, 0.3, 0.20]])
    hard = np.zeros((4, 4), dtype=bool)
    hard[1, 0] = hard[1, 1] = hard[2, 3] = True
    soft = hard.copy()
    soft[0, 0] = soft[0, 2] = soft[1, 3] = True
    want = {(1, True): 1 / 3, (2, True): 1.0, (1, False): 0.0, (2, False): 2 / 3,
            (3, False): 1.0}
    for (k, with_soft), value in want.items():
        gt_soft = soft if with_soft else None
        assert naive_recall_at_k(s, hard, gt_soft, k) == pytest.approx(value)
        assert standard_recall_at_k(s, hard, k, gt_soft) == pytest.approx(value), (k, with_soft)
    figures = standard_figures(s, hard, soft)
    assert figures['recall_at_1'] == pytest.approx(1 / 3)
    assert figures['recall_at_1_strict'] == 0.0
    with pytest.raises(FmapVprError, match='differ'):
        standard_recall_at_k(s, hard, 1, soft[:, :2])
    with pytest.raises(FmapVprError, match='at least 1'):
        standard_recall_at_k(s, hard, 0, soft)


def test_standard_recall_at_k_equals_a_naive_loop_on_random_matrices():
    rng = np.random.default_rng(3)
    for trial in range(40):
        n, m = rng.integers(3, 12, size=2)
        s = np.round(rng.random((n, m)), 1)  # coarse values: many ties
        offset = np.subtract.outer(np.arange(n), rng.integers(0, n, size=m))
        hard = offset == 0
        hard[:, rng.random(m) < 0.2] = False  # queries without a hard match
        soft = np.abs(offset) <= 2
        for k in (1, 2, 5):
            for gt_soft in (soft, None):
                assert standard_recall_at_k(s, hard, k, gt_soft) == pytest.approx(
                    naive_recall_at_k(s, hard, gt_soft, k)), (trial, k)
