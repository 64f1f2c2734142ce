"""Calibration triplet selection: true reference per query frame and random negatives."""

from __future__ import annotations

import numpy as np

from fmap_vpr.errors import FmapVprError


def nearest_references(query_positions, reference_positions) -> np.ndarray:
    """Return, per query position (T, d), the index of the nearest reference position."""
    q = np.asarray(query_positions, dtype=np.float64)
    r = np.asarray(reference_positions, dtype=np.float64)
    if q.ndim != 2 or r.ndim != 2 or q.shape[1] != r.shape[1]:
        raise FmapVprError(f'positions must be (N, d) alike, got {q.shape} and {r.shape}')
    if not np.isfinite(r).all():
        raise FmapVprError('reference positions contain NaN/inf')
    out = np.empty(q.shape[0], dtype=np.int64)
    for start in range(0, q.shape[0], 1024):
        d2 = ((q[start:start + 1024, None] - r[None]) ** 2).sum(axis=2)
        out[start:start + 1024] = d2.argmin(axis=1)
    return out


def references_from_ground_truth(gt_matrix, query_indices) -> np.ndarray:
    """Return a true reference per query from a ground-truth matrix (the middle one)."""
    gt = np.asarray(gt_matrix, dtype=bool)
    out = []
    for qi in np.asarray(query_indices):
        refs = np.flatnonzero(gt[qi])
        if refs.size == 0:
            raise FmapVprError(f'query {qi} has no true reference in the ground truth: '
                               'it cannot be a calibration frame')
        out.append(refs[refs.size // 2])
    return np.asarray(out, dtype=np.int64)


def draw_negatives(true_indices, num_references: int, exclusion: int, seed: int = 0,
                   num_negatives: int = 1, candidates=None,
                   reference_positions=None, exclusion_m: float | None = None) -> np.ndarray:
    """Draw random negative references, uniformly, outside each true neighbourhood.

    A reference is excluded when its index is within ``exclusion`` of the true reference
    (or, with positions, within ``exclusion_m`` metres of it). ``candidates`` optionally
    restricts the draw to a range/array of reference indices (the reference implementation
    draws from a fixed section). Returns (T,) for one negative, else (T, K). Seeded.
    """
    rng = np.random.default_rng(seed)
    true_indices = np.asarray(true_indices, dtype=np.int64)
    pool = (np.arange(num_references) if candidates is None
            else np.asarray(candidates, dtype=np.int64))
    pos = None if reference_positions is None else np.asarray(reference_positions, float)
    out = np.empty((true_indices.size, num_negatives), dtype=np.int64)
    for t, ti in enumerate(true_indices):
        allowed = np.abs(pool - ti) > exclusion
        if pos is not None and exclusion_m is not None:
            allowed &= ((pos[pool] - pos[ti]) ** 2).sum(axis=1) > exclusion_m ** 2
        choices = pool[allowed]
        if choices.size == 0:
            raise FmapVprError(
                f'no negative reference outside the neighbourhood of reference {ti}: '
                'the reference database is too small for this exclusion radius')
        out[t] = rng.choice(choices, size=num_negatives, replace=choices.size < num_negatives)
    return out[:, 0] if num_negatives == 1 else out
