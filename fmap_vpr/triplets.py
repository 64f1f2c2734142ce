"""Calibration triplet selection: the true reference of each query frame, random negatives.

:func:`find_true_references` is the one place that decides which reference a calibration
frame shows: the nearest frame number (frame-aligned traverses), the nearest position, or
the ground-truth file's choice. It also says how far that reference is, so callers can
reject pairs whose "true" reference is not within the ground-truth tolerance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from fmap_vpr.errors import FmapVprError


def nearest_references(query_positions: ArrayLike, reference_positions: ArrayLike) -> np.ndarray:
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


def references_from_ground_truth(gt_matrix: ArrayLike, query_indices: ArrayLike) -> np.ndarray:
    """Return a true reference per query from a ground-truth matrix (the middle one).

    Raises when a query has no true reference (it cannot be a calibration frame).
    """
    found = find_true_references('ground_truth', ground_truth=gt_matrix,
                                 query_indices=query_indices)
    missing = np.flatnonzero(~found.within(None))
    if missing.size:
        qi = int(np.asarray(query_indices)[missing[0]])
        raise FmapVprError(f'query {qi} has no true reference in the ground truth: '
                           'it cannot be a calibration frame')
    return found.indices


#: How a calibration frame finds its true reference: nearest frame index, nearest position,
#: or a ground-truth matrix.
TRUE_REFERENCE_MODES = ('index', 'position', 'ground_truth')
#: The modes of a stream of frames with positions (no ground-truth matrix online).
STREAM_TRUE_REFERENCE_MODES = tuple(m for m in TRUE_REFERENCE_MODES if m != 'ground_truth')


@dataclass(frozen=True)
class TrueReferences:
    """The true reference of each calibration frame and how far from the frame it is.

    ``distances`` are in frames (``index``), metres (``position``) or 0 (``ground_truth``);
    ``inf`` where a frame has no reference at all (no true reference in the ground truth).
    """

    indices: np.ndarray
    distances: np.ndarray
    mode: str

    def within(self, tolerance: float | None) -> np.ndarray:
        """Return (T,) True where the reference is within ``tolerance`` (None: found at all)."""
        limit = np.inf if tolerance is None else float(tolerance)
        found: np.ndarray = np.isfinite(self.distances) & (self.distances <= limit)
        return found


def find_true_references(mode: str, *, query_frames: ArrayLike | None = None,
                         reference_frames: ArrayLike | None = None,
                         num_references: int | None = None,
                         query_positions: ArrayLike | None = None,
                         reference_positions: ArrayLike | None = None,
                         ground_truth: ArrayLike | None = None,
                         query_indices: ArrayLike | None = None) -> TrueReferences:
    """Find the true reference of each calibration frame.

    - ``index`` (frame-aligned traverses): the reference whose frame number (``reference_frames``,
      default ``0..num_references-1``) is nearest ``query_frames``; ties go to the lower row.
    - ``position``: the reference nearest ``query_positions`` (T, d) among
      ``reference_positions`` (N, d).
    - ``ground_truth``: the middle true reference of each ``query_indices`` row of the
      (Q, N) boolean ``ground_truth`` matrix (distance inf where the row has none).
    """
    if mode == 'index':
        q: np.ndarray = np.asarray(query_frames, dtype=np.float64).reshape(-1)
        if reference_frames is None:
            if num_references is None:
                raise FmapVprError('index mode needs reference_frames or num_references')
            reference_frames = np.arange(num_references)
        r = np.asarray(reference_frames, dtype=np.float64)
        gaps = np.abs(q[:, None] - r[None, :])
        idx = gaps.argmin(axis=1)
        return TrueReferences(idx.astype(np.int64), gaps[np.arange(q.size), idx], mode)
    if mode == 'position':
        q = np.asarray(query_positions, dtype=np.float64)
        r = np.asarray(reference_positions, dtype=np.float64)
        if q.ndim == 1:
            q = q[None]
        if q.ndim == 2 and r.ndim == 2 and q.shape[1] == 2 and r.shape[1] == 3:
            q = np.column_stack([q, np.zeros(len(q))])
        idx = nearest_references(q, r)
        return TrueReferences(idx, np.linalg.norm(q - r[idx], axis=1), mode)
    if mode == 'ground_truth':
        gt = np.asarray(ground_truth, dtype=bool)
        rows = np.asarray(query_indices, dtype=np.int64)
        idx = np.zeros(rows.size, dtype=np.int64)
        dist = np.zeros(rows.size)
        for t, qi in enumerate(rows):
            refs = np.flatnonzero(gt[qi])
            if refs.size:
                idx[t] = refs[refs.size // 2]
            else:
                dist[t] = np.inf
        return TrueReferences(idx, dist, mode)
    raise FmapVprError(f'true-reference mode must be one of {TRUE_REFERENCE_MODES}, '
                       f'got {mode!r}')


def draw_negatives(true_indices: ArrayLike, num_references: int, exclusion: int,
                   seed: int = 0, num_negatives: int = 1, candidates: ArrayLike | None = None,
                   reference_positions: ArrayLike | None = None,
                   exclusion_m: float | None = None,
                   hard_offset: int | None = None) -> np.ndarray:
    """Draw random negative references, uniformly, outside each true neighbourhood.

    A reference is excluded when its index is within ``exclusion`` of the true reference
    (or, with positions, within ``exclusion_m`` metres of it). ``candidates`` optionally
    restricts the draw to a range/array of reference indices (the reference implementation
    draws from a fixed section). With ``hard_offset`` the first negative of each triplet is
    the reference ``hard_offset`` rows after the true one (before it near the end of the
    database): a hard negative, as Filter Early, Match Late uses (50), the others random.
    Returns (T,) for one negative, else (T, K). Seeded.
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
        if hard_offset is not None:
            hard = ti + hard_offset if ti + hard_offset < num_references else ti - hard_offset
            if not 0 <= hard < num_references:
                raise FmapVprError(f'no hard negative {hard_offset} rows from reference {ti} '
                                   f'in a database of {num_references}')
            out[t, 0] = hard
    return out[:, 0] if num_negatives == 1 else out
