"""Metrics: the paper's protocol (quality thresholds, max F1) and the field's standard ones.

:func:`pr_curve` and :func:`summarise` follow the paper and its reference code (method.md
section 4): accept a match when its quality is at most a threshold, TP / FP / FN / TN per
threshold. :func:`standard_pr`, :func:`standard_recall_at_k` and :func:`standard_figures`
follow the conventions of VPR_Tutorial (Schubert et al., IEEE RA-M 2024) on the similarity
matrix, so the figures compare with the rest of the VPR literature.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from fmap_vpr.errors import FmapVprError

#: The reference implementation's quality thresholds, literally (MATLAB ``thresh``): note the
#: gaps (no 0.006, no 0.016) and 0.0175.
REFERENCE_THRESHOLDS = (
    0.0001, 0.0005, 0.001, 0.0015, 0.002, 0.0025, 0.003, 0.0035, 0.004, 0.0045, 0.005,
    0.0055, 0.0065, 0.007, 0.0075, 0.008, 0.0085, 0.009, 0.0095, 0.01, 0.011, 0.012, 0.013,
    0.014, 0.015, 0.0175, 0.02, 0.025, 0.03, 0.035, 0.04, 0.045, 0.05, 0.06, 0.07, 0.08, 0.09,
    0.1, 0.12, 0.14, 0.16, 0.18, 0.2, 0.22, 0.24, 0.26, 0.28, 0.3, 0.32, 0.34, 0.36, 0.38, 0.4,
    0.42, 0.44, 0.46, 0.48, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)


def reference_thresholds() -> np.ndarray:
    """Return the reference implementation's 63 fixed quality thresholds."""
    return np.array(REFERENCE_THRESHOLDS, dtype=np.float64)


@dataclass
class PRCurve:
    """Precision and recall at each threshold (accept when quality <= threshold)."""

    thresholds: np.ndarray
    precision: np.ndarray
    recall: np.ndarray
    tp: np.ndarray
    fp: np.ndarray
    fn: np.ndarray
    tn: np.ndarray

    @property
    def f1(self) -> np.ndarray:
        """Return F1 at each threshold (0 where precision + recall is 0)."""
        s = self.precision + self.recall
        return np.where(s > 0, 2 * self.precision * self.recall / np.where(s > 0, s, 1), 0.0)

    @property
    def max_f1(self) -> float:
        """Return the best F1 over thresholds."""
        return float(self.f1.max(initial=0.0))

    @property
    def auc(self) -> float:
        """Return the area under the PR curve (trapezoids over recall, from (0, 1))."""
        order = np.lexsort((-self.precision, self.recall))
        r = np.concatenate([[0.0], self.recall[order]])
        p = np.concatenate([[1.0], self.precision[order]])
        return float(np.sum(np.diff(r) * (p[1:] + p[:-1]) / 2))

    @property
    def recall_at_100p(self) -> float:
        """Return the highest recall reached at 100% precision (0 if none)."""
        ok = (self.precision >= 1.0) & (self.tp > 0)
        return float(self.recall[ok].max(initial=0.0))


def pr_curve(quality: ArrayLike, correct: ArrayLike, has_truth: ArrayLike,
             thresholds: ArrayLike | None = None) -> PRCurve:
    """Count TP/FP/FN/TN per threshold and return the PR curve.

    ``quality`` (M,): match quality per query (smaller = more confident); ``correct`` (M,):
    whether the best match lies within the tolerance; ``has_truth`` (M,): whether the query
    has any true reference. Accepted & correct -> TP, accepted & wrong -> FP, rejected with
    a true reference -> FN, rejected without -> TN. ``thresholds=None`` sweeps every
    distinct quality value (the exact curve). Precision is 1 where nothing is accepted.
    """
    quality = np.asarray(quality, dtype=np.float64)
    correct = np.asarray(correct, dtype=bool)
    has_truth = np.asarray(has_truth, dtype=bool)
    th = np.unique(quality) if thresholds is None else np.asarray(thresholds, dtype=np.float64)
    # Sort once; accepted at threshold t = quality <= t, i.e. a prefix of the sorted order.
    order = np.argsort(quality, kind='stable')
    q_sorted = quality[order]
    cum_tp = np.concatenate([[0], np.cumsum(correct[order])])
    cum_fp = np.concatenate([[0], np.cumsum(~correct[order])])
    cum_truth = np.concatenate([[0], np.cumsum(has_truth[order])])
    n_accept = np.searchsorted(q_sorted, th, side='right')
    tp, fp = cum_tp[n_accept], cum_fp[n_accept]
    fn = has_truth.sum() - cum_truth[n_accept]
    tn = quality.size - tp - fp - fn
    with np.errstate(invalid='ignore', divide='ignore'):
        precision = np.where(tp + fp > 0, tp / np.maximum(tp + fp, 1), 1.0)
        recall = np.where(tp + fn > 0, tp / np.maximum(tp + fn, 1), 0.0)
    return PRCurve(th, precision, recall, tp, fp, fn, tn)


def recall_at_k(topk_indices: ArrayLike, gt_rows: ArrayLike) -> float:
    """Fraction of queries with a true reference whose top-k list holds one.

    ``topk_indices`` (M, k); ``gt_rows`` (M, R) boolean ground truth of those queries.
    """
    topk = np.asarray(topk_indices)
    gt_rows = np.asarray(gt_rows, dtype=bool)
    has = gt_rows.any(axis=1)
    if not has.any():
        return 0.0
    hit = np.asarray(np.take_along_axis(gt_rows, topk, axis=1).any(axis=1))
    return float(hit[has].mean())


def summarise(quality: ArrayLike, best: ArrayLike, gt_rows: ArrayLike,
              topk: ArrayLike | None = None) -> dict[str, Any]:
    """Return the standard figures for one run.

    ``quality``, ``best`` (M,), ``gt_rows`` (M, R) boolean, ``topk`` (M, >=10) optional.
    Keys: max_f1, auc_pr, recall_at_1/5/10, recall_at_100p, max_f1_reference_thresholds,
    num_queries.
    """
    gt_rows = np.asarray(gt_rows, dtype=bool)
    best = np.asarray(best)
    correct = gt_rows[np.arange(best.size), best]
    has = gt_rows.any(axis=1)
    exact = pr_curve(quality, correct, has)
    fixed = pr_curve(quality, correct, has, reference_thresholds())
    out = {
        'max_f1': exact.max_f1,
        'auc_pr': exact.auc,
        'recall_at_1': float(correct[has].mean()) if has.any() else 0.0,
        'recall_at_100p': exact.recall_at_100p,
        'max_f1_reference_thresholds': fixed.max_f1,
        'num_queries': int(best.size),
    }
    if topk is not None:
        for k in (5, 10):
            out[f'recall_at_{k}'] = recall_at_k(np.asarray(topk)[:, :k], gt_rows)
    return out


# ------------------------------------------------------------------------------------------
# The VPR field's standard metrics (conventions of VPR_Tutorial, Schubert et al. 2024)
# ------------------------------------------------------------------------------------------
#: Thresholds of a standard PR curve: evenly spaced from the highest to the lowest value.
STANDARD_THRESHOLDS = 100
MATCHING_MODES = ('multi', 'single')


@dataclass
class StandardPR:
    """A PR curve in the field's convention: points from (R=0, P=1), high to low threshold."""

    precision: np.ndarray
    recall: np.ndarray

    @property
    def auc(self) -> float:
        """Return the area under the curve (trapezoids over recall, from (0, 1))."""
        return float(np.trapezoid(self.precision, self.recall))

    @property
    def recall_at_100p(self) -> float:
        """Return the highest recall at exactly 100% precision (0 via the start point)."""
        return float(self.recall[self.precision == 1.0].max(initial=0.0))


def _soft_only(gt_hard: np.ndarray, gt_soft: ArrayLike | None) -> np.ndarray:
    if gt_soft is None:
        return np.zeros_like(gt_hard)
    gt_soft = np.asarray(gt_soft, dtype=bool)
    if gt_soft.shape != gt_hard.shape:
        raise FmapVprError(f'soft ground truth {gt_soft.shape} and hard {gt_hard.shape} differ')
    soft: np.ndarray = gt_soft & ~gt_hard
    return soft


def standard_pr(similarity: ArrayLike, gt_hard: ArrayLike, gt_soft: ArrayLike | None = None,
                matching: str = 'multi', num_thresholds: int = STANDARD_THRESHOLDS
                ) -> StandardPR:
    """Precision and recall over similarity thresholds, as VPR_Tutorial's ``createPR``.

    ``similarity`` is S (references x queries, higher = more similar); ``gt_hard`` the true
    pairs (same shape) and ``gt_soft`` a wider tolerance whose extra pairs are ignored.
    Thresholds run evenly from the highest to the lowest candidate score; a candidate is
    retrieved when its score is ``>= t``.

    - ``multi``: every entry of S is a candidate; recall = retrieved true pairs / all true
      pairs. Soft-only entries are set to min(S) (VPR_Tutorial), so they only count at the
      last threshold.
    - ``single``: each query's best reference is its one candidate, scored by its
      similarity; recall = correct matches / queries that have a true reference (a query
      without one is a false positive when retrieved). A query whose best reference is a
      soft-only pair is left out of both counts (VPR_Tutorial refuses soft GT here).

    Precision is 1 where nothing is retrieved.
    """
    s = np.asarray(similarity, dtype=np.float64)
    gt = np.asarray(gt_hard, dtype=bool)
    if s.ndim != 2 or s.shape != gt.shape or s.size == 0:
        raise FmapVprError(f'similarity {s.shape} and ground truth {gt.shape} must be equal, '
                           'non-empty (references x queries) matrices')
    soft = _soft_only(gt, gt_soft)
    if matching == 'multi':
        s = s.copy()
        s[soft] = s.min()
        scores, truth, positives = s.ravel(), gt.ravel(), int(gt.sum())
    elif matching == 'single':
        best = s.argmax(axis=0)
        cols = np.arange(s.shape[1])
        keep = ~soft[best, cols]
        scores, truth = s[best, cols][keep], gt[best, cols][keep]
        positives = int(np.asarray(gt.any(axis=0))[keep].sum())
    else:
        raise FmapVprError(f'matching must be one of {MATCHING_MODES}, got {matching!r}')
    if scores.size == 0:
        return StandardPR(np.ones(1), np.zeros(1))
    thresholds = np.linspace(scores.max(), scores.min(), int(num_thresholds))
    order = np.argsort(-scores, kind='stable')
    sorted_scores = scores[order]
    cum_tp = np.concatenate([[0], np.cumsum(truth[order])])
    cum_all = np.arange(scores.size + 1)
    retrieved = np.searchsorted(-sorted_scores, -thresholds, side='right')
    tp = cum_tp[retrieved]
    fp = cum_all[retrieved] - tp
    with np.errstate(invalid='ignore', divide='ignore'):
        precision = np.where(tp + fp > 0, tp / np.maximum(tp + fp, 1), 1.0)
        recall = tp / positives if positives else np.zeros_like(tp, dtype=np.float64)
    return StandardPR(np.concatenate([[1.0], precision]), np.concatenate([[0.0], recall]))


def standard_recall_at_k(similarity: ArrayLike, gt_hard: ArrayLike, k: int) -> float:
    """Fraction of queries with a true reference that have one among their ``k`` most similar.

    Queries without a true reference are left out (VPR_Tutorial's ``recallAtK``); ties are
    broken towards the lower reference index.
    """
    s = np.asarray(similarity, dtype=np.float64)
    gt = np.asarray(gt_hard, dtype=bool)
    has = gt.any(axis=0)
    if not has.any():
        return 0.0
    top = np.argsort(-s, axis=0, kind='stable')[:int(k)]
    hit = np.asarray(np.take_along_axis(gt, top, axis=0).any(axis=0))
    return float(hit[has].mean())


def standard_figures(similarity: ArrayLike, gt_hard: ArrayLike,
                     gt_soft: ArrayLike | None = None) -> dict[str, Any]:
    """Return the standard block of a report: AUC (multi, single), R@1/5/10, R@100%P."""
    multi = standard_pr(similarity, gt_hard, gt_soft, 'multi')
    single = standard_pr(similarity, gt_hard, gt_soft, 'single')
    return {'auc_pr_multi': multi.auc, 'auc_pr_single': single.auc,
            **{f'recall_at_{k}': standard_recall_at_k(similarity, gt_hard, k)
               for k in (1, 5, 10)},
            'recall_at_100p_single': single.recall_at_100p}
