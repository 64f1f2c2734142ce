"""Re-ranking a shortlist with local features of the same CNN, and PCA-whitening.

The global descriptor (pooled maps) finds each query's K most similar references; the
local descriptors, one per position of a conv layer (H x W x C, each position's C values
L2-normalised), then re-score those K: :func:`mutual_nn_count` counts the positions of the
query and of the reference that are each other's nearest neighbour (cosine),
:func:`spatial_score` counts only the mutual pairs whose displacement agrees with the
pairs' median displacement (a rigid shift of the view, as Patch-NetVLAD's rapid spatial
scoring). :func:`rerank_similarities` adds ``weight`` times that score to the global
similarity of the shortlisted references.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike

from fmap_vpr.errors import FmapVprError

#: Local scores :func:`local_scores` computes.
LOCAL_MODES = ('mnn', 'spatial')
#: Shortlist length and weight of the local score (chosen on the selection data,
#: docs/results.md).
RERANK_K = 10
RERANK_WEIGHT = 0.5
#: Displacement (in positions of the layer) within which a mutual pair agrees with the median.
SPATIAL_TOLERANCE = 1


def unit_positions(activations: ArrayLike) -> np.ndarray:
    """(..., C, H, W) activations -> (..., H, W, C) float32 local descriptors of unit norm."""
    a = np.moveaxis(np.asarray(activations, dtype=np.float32), -3, -1)
    unit: np.ndarray = a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-12)
    return unit


def _check(query: ArrayLike, references: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    q = np.asarray(query, dtype=np.float32)
    r = np.asarray(references, dtype=np.float32)
    if q.ndim != 3 or r.ndim != 4 or r.shape[1:] != q.shape:
        raise FmapVprError(f'local descriptors must be a query (H, W, C) and references '
                           f'(K, H, W, C) of the same shape, got {q.shape} and {r.shape}')
    return q, r


def mutual_neighbours(query: ArrayLike, references: ArrayLike
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Each query position's nearest reference position and whether the two are mutual.

    ``query`` (H, W, C), ``references`` (K, H, W, C), compared by their dot product (cosine
    for unit rows, :func:`unit_positions`). Returns ``nearest`` (K, H*W), the flat
    reference position nearest to each flat query position (the first on ties), and
    ``mutual`` (K, H*W) bool, True where that query position is also the reference
    position's nearest.
    """
    q, r = _check(query, references)
    k, h, w, c = r.shape
    # one matrix product for the K references: (K * P, C) @ (C, P)
    sims = (r.reshape(k * h * w, c) @ q.reshape(h * w, c).T).reshape(k, h * w, h * w)
    nearest = np.argmax(sims, axis=1)  # (K, Pq): the best reference position
    back = np.argmax(sims, axis=2)  # (K, Pr): the best query position
    mutual = np.take_along_axis(back, nearest, axis=1) == np.arange(h * w)
    return nearest, mutual


def mutual_nn_count(query: ArrayLike, references: ArrayLike) -> np.ndarray:
    """Mutual nearest neighbours between a query (H, W, C) and each of (K, H, W, C).

    Returns (K,) int counts (0..H*W); see :func:`mutual_neighbours`.
    """
    counts: np.ndarray = mutual_neighbours(query, references)[1].sum(axis=1)
    return counts


def spatial_score(query: ArrayLike, references: ArrayLike,
                  tolerance: int = SPATIAL_TOLERANCE) -> np.ndarray:
    """Mutual pairs whose displacement is within ``tolerance`` of their median, (K,) ints.

    The displacement of a pair is (rows, columns) from the query position to the
    reference position; the median is taken per reference over its mutual pairs.
    """
    nearest, mutual = mutual_neighbours(query, references)
    w = np.shape(query)[1]
    qy, qx = np.divmod(np.arange(nearest.shape[1]), w)
    ry, rx = np.divmod(nearest, w)
    dy = np.where(mutual, ry - qy, np.nan)
    dx = np.where(mutual, rx - qx, np.nan)
    out = np.zeros(nearest.shape[0], dtype=np.int64)
    some = mutual.any(axis=1)
    if some.any():
        my = np.nanmedian(dy[some], axis=1, keepdims=True)
        mx = np.nanmedian(dx[some], axis=1, keepdims=True)
        ok = (np.abs(dy[some] - my) <= tolerance) & (np.abs(dx[some] - mx) <= tolerance)
        out[some] = ok.sum(axis=1)  # NaN (not mutual) compares False
    return out


def local_scores(query: ArrayLike, references: ArrayLike, mode: str = 'spatial') -> np.ndarray:
    """Score (K,) in [0, 1] of each reference: ``mode``'s count over the query's positions."""
    if mode not in LOCAL_MODES:
        raise FmapVprError(f'local score must be one of {LOCAL_MODES}, got {mode!r}')
    q = np.asarray(query)
    count = mutual_nn_count(q, references) if mode == 'mnn' else spatial_score(q, references)
    return count / float(q.shape[0] * q.shape[1])


def rerank_similarities(similarities: ArrayLike, shortlist: ArrayLike, local: ArrayLike,
                        weight: float) -> np.ndarray:
    """Similarities (M, N) with ``weight * local`` (M, K) added at ``shortlist`` (M, K)."""
    s = np.array(similarities, dtype=np.float64)
    ids = np.asarray(shortlist, dtype=np.int64)
    add = float(weight) * np.asarray(local, dtype=np.float64)
    if ids.shape != add.shape or ids.ndim != 2 or ids.shape[0] != s.shape[0]:
        raise FmapVprError(f'shortlist {ids.shape} and local scores {add.shape} must both be '
                           f'(M={s.shape[0]}, K)')
    np.put_along_axis(s, ids, np.take_along_axis(s, ids, axis=1) + add, axis=1)
    return s


def whitening(references: ArrayLike, dims: int) -> Callable[[ArrayLike], np.ndarray]:
    """PCA-whitening learnt on ``references`` (N, D): a map (M, D) -> (M, dims).

    Centres on the references' mean, projects on their ``dims`` principal axes and divides
    by each axis' standard deviation. ``dims`` must be below N (the axes beyond carry no
    variance).
    """
    x = np.asarray(references, dtype=np.float64)
    if x.ndim != 2 or not 1 <= int(dims) < x.shape[0]:
        raise FmapVprError(f'whitening needs (N, D) references and 1 <= dims < N, got '
                           f'{x.shape} and {dims}')
    mean = x.mean(axis=0)
    _, sv, vt = np.linalg.svd(x - mean, full_matrices=False)
    scale = sv[:dims] / np.sqrt(x.shape[0] - 1)
    axes = vt[:dims].T / np.maximum(scale, 1e-12)

    def apply(values: ArrayLike) -> np.ndarray:
        out: np.ndarray = (np.asarray(values, dtype=np.float64) - mean) @ axes
        return out

    return apply


def rerank_shortlists(similarities: ArrayLike, query_local: ArrayLike,
                      reference_local: ArrayLike, k: int = 10, weight: float = 1.0,
                      mode: str = 'spatial') -> tuple[np.ndarray, np.ndarray]:
    """Re-rank each query's ``k`` most similar references with local descriptors.

    ``similarities`` (M, N) of the global match, ``query_local`` (M, H, W, C) and
    ``reference_local`` (N, H, W, C) (:func:`unit_positions`). Returns the re-ranked
    similarities (M, N) (:func:`rerank_similarities`) and the shortlists (M, k), best first
    by the global match.
    """
    from fmap_vpr.matching import topk_rows

    s = np.asarray(similarities)
    ql, rl = np.asarray(query_local), np.asarray(reference_local)
    if ql.shape[0] != s.shape[0] or rl.shape[0] != s.shape[1]:
        raise FmapVprError(f'local descriptors of {ql.shape[0]} queries and {rl.shape[0]} '
                           f'references for similarities {s.shape}')
    short = topk_rows(s, max(1, min(int(k), s.shape[1])))
    local = np.stack([local_scores(ql[i], rl[short[i]], mode) for i in range(s.shape[0])])
    return rerank_similarities(s, short, local, weight), short
