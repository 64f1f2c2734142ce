"""Feature-map filtering calibration: greedy backward elimination per triplet, then a vote.

Implements section 2 of the method (Hausler et al., ACRA 2018, and the authors' reference
implementation). ``calibrate`` is the efficient batched form; ``calibrate_naive`` is the
literal per-map recomputation kept as the executable specification for tests.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from fmap_vpr.errors import FmapVprError

STOP_RULES = ('reference', 'local_max', 'exhaustive')
DELTA_MODES = ('absolute', 'relative')
VOTE_RULES = ('max_remaining', 'fraction')
_PREV_START = -1e6


@dataclass
class CalibrationResult:
    """Outcome of a calibration: the kept maps and the per-triplet record behind the vote."""

    kept: np.ndarray
    removal_counts: np.ndarray
    remaining_counts: np.ndarray
    removed: np.ndarray
    delta: float
    params: dict[str, Any] = field(default_factory=dict)

    @property
    def num_maps(self) -> int:
        """Return the number of maps C of the layer."""
        return int(self.removal_counts.size)


def _check_inputs(query: ArrayLike, reference: ArrayLike, negative: ArrayLike,
                  stop_rule: str, vote_rule: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if stop_rule not in STOP_RULES:
        raise FmapVprError(f'stop_rule must be one of {STOP_RULES}, got {stop_rule!r}')
    if vote_rule not in VOTE_RULES:
        raise FmapVprError(f'vote rule must be one of {VOTE_RULES}, got {vote_rule!r}')
    q = np.asarray(query, dtype=np.float64)
    r = np.asarray(reference, dtype=np.float64)
    n = np.asarray(negative, dtype=np.float64)
    if q.ndim != 3 or q.shape != r.shape or q.shape[-1] < 1:
        raise FmapVprError(f'query and reference must both be (T, C, V), got {q.shape}, '
                           f'{r.shape}')
    if n.ndim == 3:
        n = n[:, None]
    if n.ndim != 4 or n.shape[0] != q.shape[0] or n.shape[2:] != q.shape[1:]:
        raise FmapVprError(f'negative must be (T, C, V) or (T, K, C, V), got {n.shape}')
    if q.shape[0] < 1:
        raise FmapVprError('calibration needs at least one triplet')
    if q.shape[1] < 2:
        raise FmapVprError(f'calibration needs a layer of at least 2 maps, got {q.shape[1]}: '
                           'with one map there is nothing to filter')
    for name, values in (('query', q), ('reference', r), ('negative', n)):
        if not np.isfinite(values).all():
            raise FmapVprError(f'the {name} descriptors hold NaN/inf values (a broken '
                               'network, weights or input): refusing to calibrate on them')
    return q, r, n


def resolve_delta(reference: ArrayLike, negative: ArrayLike, delta: float,
                  delta_mode: str) -> float:
    """Return the absolute stop threshold for ``delta`` under ``delta_mode``.

    ``absolute``: ``delta`` as is, in the layer's activation units (the paper: 0.1).
    ``relative`` (scale-free rule): ``delta`` times the mean per-map share of the
    reference-to-negative distance, ``mean_t ||r_t - n_t|| / C``. Removing one map changes
    the gain by about that much, so the rule reads "stop when the last removal improved the
    gain by less than ``delta`` average maps' worth" and is unchanged when all activations
    are scaled by any factor.
    """
    if delta_mode not in DELTA_MODES:
        raise FmapVprError(f'delta_mode must be one of {DELTA_MODES}, got {delta_mode!r}')
    if delta_mode == 'absolute':
        return float(delta)
    r = np.asarray(reference, dtype=np.float64)
    n = np.asarray(negative, dtype=np.float64)
    if n.ndim == 3:
        n = n[:, None]
    dist = np.sqrt(((r[:, None] - n) ** 2).sum(axis=(-2, -1))).mean()
    return float(delta) * float(dist) / int(r.shape[1])


def _params(delta: float, delta_mode: str, abs_delta: float, stop_rule: str, vote_rule: str,
            vote_fraction: float, n: np.ndarray) -> dict[str, Any]:
    return {'delta': float(delta), 'delta_mode': delta_mode, 'delta_absolute': abs_delta,
            'stop_rule': stop_rule, 'vote_rule': vote_rule, 'vote_fraction': vote_fraction,
            'num_triplets': int(n.shape[0]), 'num_negatives': int(n.shape[1])}


def _stop(maxval: float, prev: float, delta: float, stop_rule: str) -> bool:
    if stop_rule == 'exhaustive':
        return False
    if stop_rule == 'local_max':
        return not maxval > prev
    return not maxval > prev + delta


def vote(removed: np.ndarray, remaining_counts: np.ndarray, rule: str = 'max_remaining',
         fraction: float = 0.66) -> tuple[np.ndarray, np.ndarray]:
    """Combine per-triplet removals (T, C) into the kept map indices and the removal counts.

    ``max_remaining`` (paper): keep the K = max(remaining_counts) maps removed least often,
    ties broken by lower index. ``fraction`` (Filter Early, Match Late): keep the maps
    removed in at most ``fraction`` of the triplets.
    """
    removed = np.asarray(removed, dtype=bool)
    counts = removed.sum(axis=0).astype(np.int64)
    if rule == 'max_remaining':
        k = int(np.max(remaining_counts))
        kept = np.sort(np.argsort(counts, kind='stable')[:k])
    elif rule == 'fraction':
        kept = np.flatnonzero(counts <= fraction * removed.shape[0])
        if kept.size == 0:  # every map removed too often: keep the least removed ones
            kept = np.flatnonzero(counts == counts.min())
    else:
        raise FmapVprError(f'vote rule must be one of {VOTE_RULES}, got {rule!r}')
    return kept.astype(np.int64), counts


def calibrate(query: ArrayLike, reference: ArrayLike, negative: ArrayLike, delta: float = 0.1, *,
              delta_mode: str = 'absolute', stop_rule: str = 'reference',
              vote_rule: str = 'max_remaining', vote_fraction: float = 0.66
              ) -> CalibrationResult:
    """Calibrate a feature-map mask from T triplets of pooled descriptors.

    ``query``, ``reference``: (T, C, V) (V values per map: the paper's 5, or any pooling's;
    a map's V values are removed together); ``negative``: (T, C, V), or (T, K, C, V) for K
    negatives per triplet (their distances are averaged). Per triplet, maps are removed
    greedily: the map whose removal maximises gain = D(r, n) - D(q, r) (L2 distances) goes
    first (lowest index on ties). ``stop_rule``:

    - ``reference``: continue while gain > previous gain + delta (previous starts at -1e6);
      the removal made in the failing iteration is kept, as in the reference code.
    - ``local_max``: the paper's wording: stop when the gain stops rising and undo the
      failing removal, so the remaining set is the one at the local maximum.
    - ``exhaustive``: never stop (run to exhaustion, for timing and analysis).

    At least one map always remains. Then ``vote`` combines the triplets.
    """
    q, r, n = _check_inputs(query, reference, negative, stop_rule, vote_rule)
    abs_delta = resolve_delta(r, n, delta, delta_mode)
    t_count, c_count = q.shape[:2]
    same = ((q - r) ** 2).sum(axis=-1)                 # (T, C) per-map squared terms
    diff = ((r[:, None] - n) ** 2).sum(axis=-1)        # (T, K, C)
    same_total = same.sum(axis=1)                      # (T,)
    diff_total = diff.sum(axis=2)                      # (T, K)
    removed = np.zeros((t_count, c_count), dtype=bool)
    prev = np.full(t_count, _PREV_START)
    active = np.ones(t_count, dtype=bool)
    rows = np.arange(t_count)
    for _ in range(c_count - 1):
        idx = rows[active]
        if idx.size == 0:
            break
        # D without map j = sqrt(D^2 - d_j^2); clip tiny negative rounding residues.
        d_same = np.sqrt(np.maximum(same_total[idx, None] - same[idx], 0.0))
        d_diff = np.sqrt(np.maximum(diff_total[idx, :, None] - diff[idx], 0.0)).mean(axis=1)
        gain = d_diff - d_same
        gain[removed[idx]] = -np.inf
        worst = np.argmax(gain, axis=1)
        maxval = gain[np.arange(idx.size), worst]
        if stop_rule == 'exhaustive':
            failing = np.zeros(idx.size, dtype=bool)
        elif stop_rule == 'local_max':
            failing = ~(maxval > prev[idx])
        else:
            failing = ~(maxval > prev[idx] + abs_delta)
        take = idx if stop_rule != 'local_max' else idx[~failing]
        wt = worst if stop_rule != 'local_max' else worst[~failing]
        removed[take, wt] = True
        same_total[take] -= same[take, wt]
        diff_total[take] -= diff[take, :, wt]
        prev[idx] = np.where(failing, prev[idx], maxval)
        active[idx[failing]] = False
    remaining = c_count - removed.sum(axis=1)
    kept, counts = vote(removed, remaining, vote_rule, vote_fraction)
    params = _params(delta, delta_mode, abs_delta, stop_rule, vote_rule, vote_fraction, n)
    return CalibrationResult(kept, counts, remaining.astype(np.int64), removed, abs_delta,
                             params)


def calibrate_naive(query: ArrayLike, reference: ArrayLike, negative: ArrayLike,
                    delta: float = 0.1, *,
                    delta_mode: str = 'absolute', stop_rule: str = 'reference',
                    vote_rule: str = 'max_remaining', vote_fraction: float = 0.66
                    ) -> CalibrationResult:
    """Literal form of :func:`calibrate`: recompute every distance for every candidate map.

    O(C^3) per triplet; used by tests as the executable specification.
    """
    q, r, n = _check_inputs(query, reference, negative, stop_rule, vote_rule)
    abs_delta = resolve_delta(r, n, delta, delta_mode)
    t_count, c_count = q.shape[:2]
    removed = np.zeros((t_count, c_count), dtype=bool)
    for t in range(t_count):
        remaining = list(range(c_count))
        prev = _PREV_START
        while len(remaining) > 1:
            gains = []
            for j in remaining:
                keep = [m for m in remaining if m != j]
                d_same = np.linalg.norm((q[t, keep] - r[t, keep]).ravel())
                d_diff = np.mean([np.linalg.norm((r[t, keep] - n[t, k, keep]).ravel())
                                  for k in range(n.shape[1])])
                gains.append(d_diff - d_same)
            best = int(np.argmax(gains))
            maxval = gains[best]
            failing = _stop(maxval, prev, abs_delta, stop_rule)
            if failing and stop_rule == 'local_max':
                break
            removed[t, remaining.pop(best)] = True
            if failing:
                break
            prev = maxval
    remaining_counts = c_count - removed.sum(axis=1)
    kept, counts = vote(removed, remaining_counts, vote_rule, vote_fraction)
    params = _params(delta, delta_mode, abs_delta, stop_rule, vote_rule, vote_fraction, n)
    return CalibrationResult(kept, counts, remaining_counts.astype(np.int64), removed,
                             abs_delta, params)
