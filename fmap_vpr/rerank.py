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
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike

from fmap_vpr.errors import DatabaseMismatchError, FmapVprError
from fmap_vpr.matching import (
    OBS_THRESHOLD,
    Distinct,
    Matcher,
    PlaceMatch,
    distinct_top,
    ratio_quality,
    segment_bounds,
    topk_rows,
)

if TYPE_CHECKING:
    from fmap_vpr.database import ReferenceDatabase

#: Local scores :func:`local_scores` computes.
LOCAL_MODES = ('mnn', 'spatial')
#: Shortlist length and weight of the local score (chosen on the selection data,
#: docs/results.md).
RERANK_K = 10
RERANK_WEIGHT = 0.5
#: The local layer chosen for the default network (efficientnet_lite0: 14 x 14 x 112).
DEFAULT_LOCAL_LAYER = '_blocks.9'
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
    dy, dx = ry - qy, rx - qx
    out = np.zeros(nearest.shape[0], dtype=np.int64)
    for i in range(nearest.shape[0]):  # a few references: faster than nanmedian of all
        m = mutual[i]
        if m.any():
            y, x = dy[i, m], dx[i, m]
            ok = (np.abs(y - np.median(y)) <= tolerance) & (np.abs(x - np.median(x)) <= tolerance)
            out[i] = int(ok.sum())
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
    s = np.asarray(similarities)
    ql, rl = np.asarray(query_local), np.asarray(reference_local)
    if ql.shape[0] != s.shape[0] or rl.shape[0] != s.shape[1]:
        raise FmapVprError(f'local descriptors of {ql.shape[0]} queries and {rl.shape[0]} '
                           f'references for similarities {s.shape}')
    short = topk_rows(s, max(1, min(int(k), s.shape[1])))
    local = np.stack([local_scores(ql[i], rl[short[i]], mode) for i in range(s.shape[0])])
    return rerank_similarities(s, short, local, weight), short


# ------------------------------------------------------------------ re-ranking in the product
@dataclass(frozen=True)
class RerankSettings:
    """How the product re-ranks: the local ``layer``, shortlist ``k``, ``weight``, ``mode``.

    The defaults are those chosen on the selection data (docs/results.md, "Re-ranking").
    """

    layer: str
    k: int = RERANK_K
    weight: float = RERANK_WEIGHT
    mode: str = 'spatial'

    def __post_init__(self) -> None:
        """Refuse settings that cannot re-rank."""
        if not self.layer:
            raise FmapVprError('re-ranking needs a local layer')
        if int(self.k) < 1:
            raise FmapVprError(f'the re-ranking shortlist must hold >= 1 reference, got {self.k}')
        if not (np.isfinite(self.weight) and self.weight >= 0):
            raise FmapVprError(f'the re-ranking weight must be finite and >= 0, got '
                               f'{self.weight}')
        if self.mode not in LOCAL_MODES:
            raise FmapVprError(f'local score must be one of {LOCAL_MODES}, got {self.mode!r}')

    def as_dict(self) -> dict[str, Any]:
        """Return the settings as plain values (recorded with an acceptance choice)."""
        return {'layer': self.layer, 'k': int(self.k), 'weight': float(self.weight),
                'mode': self.mode}

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> RerankSettings | None:
        """Return the settings of :meth:`as_dict` (None for None: no re-ranking)."""
        return None if not data else cls(str(data['layer']), int(data['k']),
                                         float(data['weight']), str(data['mode']))


def similarity_candidates(similarities: ArrayLike, window: int, top_k: int = 5,
                          threshold: float | None = None, distinct: int | Distinct | None = None,
                          bounds: tuple[np.ndarray, np.ndarray] | None = None,
                          obs_threshold: float = OBS_THRESHOLD) -> list[PlaceMatch]:
    """Return the ``top_k`` candidates of one query's similarities (N,), with qualities.

    What :meth:`fmap_vpr.matching.Matcher.candidates` does, on similarities given as they
    are (float64; e.g. re-ranked ones, which no stored row reproduces): the quality of a
    candidate is :func:`~fmap_vpr.matching.ratio_quality` of its similarity, the best
    outside its ``window`` (clipped to its run of ``bounds``,
    :func:`~fmap_vpr.matching.segment_bounds`), and the lowest and highest of all. Ties
    go to the lower index.
    """
    s = np.asarray(similarities, dtype=np.float64).ravel()
    n = s.shape[0]
    best = int(np.argmax(s))
    s_min, s_max = float(s.min()), float(s[best])
    if distinct is not None:
        top = distinct_top(s, top_k, distinct, first=best)
    else:
        top = topk_rows(s[None], max(1, min(int(top_k), n)))[0]
    out = []
    for i in (int(v) for v in top):
        first, end = (0, n) if bounds is None else (int(bounds[0][i]), int(bounds[1][i]))
        lo, hi = max(first, i - window), min(end, i + window + 1)
        rest = [part.max() for part in (s[:lo], s[hi:]) if part.size]
        quality = ratio_quality(float(s[i]), float(max(rest)) if rest else None, s_min, s_max,
                                obs_threshold)
        out.append(PlaceMatch(i, float(s[i]), quality,
                              threshold is not None and quality <= threshold))
    return out


class LocalRows:
    """Rows of :meth:`RerankingMatcher.reference_rows`, made when indexed (not all at once).

    ``flat`` (N, D) and ``local`` (N, H, W, C): ``rows[i]`` and ``rows[array]`` are what
    ``reference_rows(flat, local)[...]`` would be, without holding N rows of D + H*W*C
    values (20,000 places: 2 GB).
    """

    def __init__(self, flat: Any, local: np.ndarray) -> None:
        """Keep the two (one row each per reference); ``flat`` may be masked rows.

        ``flat``: an (N, D) array, or :class:`~fmap_vpr.index.MaskedRows` (rows read as
        taken).
        """
        if len(flat) != len(local):
            raise FmapVprError(f'{len(flat)} descriptors for {len(local)} local ones')
        self.flat, self.local = flat, local

    def __len__(self) -> int:
        """Return the number of references."""
        return len(self.flat)

    def _flat(self, ids: np.ndarray) -> np.ndarray:
        if isinstance(self.flat, np.ndarray):
            rows: np.ndarray = self.flat[ids]
            return rows
        return self.flat.take(ids) if ids.size else np.empty((0, self.flat.dim), np.float32)

    def __getitem__(self, index: Any) -> np.ndarray:
        """Return one row (an int) or rows (an index array)."""
        ids = np.atleast_1d(np.asarray(index, dtype=np.int64))
        rows = RerankingMatcher.reference_rows(self._flat(ids), self.local[ids])
        return rows[0] if np.ndim(index) == 0 else rows


class RerankingMatcher:
    """A :class:`~fmap_vpr.matching.Matcher` whose similarities are re-ranked locally.

    Each query is one row: its flattened (masked) global descriptor, then its local
    descriptors (H, W, C) flattened (:meth:`query_row`); the database's rows are the same
    (:meth:`reference_rows`), so everything that takes a matcher and descriptor rows
    (single-frame candidates, sequence matching, the acceptance calibration of
    :mod:`fmap_vpr.acceptance`) sees the re-ranked similarities the node thresholds:
    the global similarities, with ``settings.weight`` x the local score added to the
    ``settings.k`` most similar references (:func:`rerank_shortlists`).
    Exact search only: an approximate index never scans all references.
    """

    def __init__(self, matcher: Matcher, reference_local: ArrayLike, settings: RerankSettings,
                 segments: ArrayLike | None = None) -> None:
        """Wrap ``matcher`` (exact) and the references' local descriptors (N, H, W, C)."""
        if matcher.index is not None:
            raise FmapVprError(f're-ranking needs the exact search, not a {matcher.index_kind} '
                               'index (large maps: docs/large_maps.md)')
        local = np.asarray(reference_local)
        if local.ndim != 4 or local.shape[0] != len(matcher):
            raise FmapVprError(f'local descriptors {local.shape} for {len(matcher)} references: '
                               'expected (N, H, W, C)')
        self.inner, self.local, self.settings = matcher, local, settings
        self.local_shape = (int(local.shape[1]), int(local.shape[2]), int(local.shape[3]))
        self.window, self.obs_threshold = matcher.window, matcher.obs_threshold
        self._segments = None if segments is None else np.asarray(segments)
        self._bounds = segment_bounds(segments, len(matcher))
        self.index = None
        self.index_kind = 'exact'

    def __len__(self) -> int:
        """Return the number of references."""
        return len(self.inner)

    @property
    def dim(self) -> int:
        """Return the row length: global values, then local ones."""
        return self.inner.dim + int(np.prod(self.local_shape))

    @staticmethod
    def query_row(flat: ArrayLike, local: ArrayLike) -> np.ndarray:
        """Return one query's row: flattened global descriptor (D,), local (H, W, C).

        The local descriptors are rounded to float16 first, as the database stores them,
        so a query described now and one read back from a file re-rank alike.
        """
        loc = np.asarray(local, dtype=np.float16).astype(np.float32).ravel()
        return np.concatenate([np.asarray(flat, dtype=np.float32).ravel(), loc])

    @staticmethod
    def reference_rows(flat: ArrayLike, local: ArrayLike) -> np.ndarray:
        """Return rows (N, D + H*W*C) of flattened descriptors (N, D) and local (N, H, W, C)."""
        f = np.asarray(flat, dtype=np.float32)
        loc = np.asarray(local, dtype=np.float16).astype(np.float32)
        return np.concatenate([f.reshape(f.shape[0], -1), loc.reshape(loc.shape[0], -1)],
                              axis=1)

    def _split(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d = self.inner.dim
        if rows.shape[-1] != self.dim:
            raise FmapVprError(f'a re-ranked query row has {self.dim} values ({d} global, '
                               f'local {self.local_shape}), got {rows.shape[-1]}')
        return rows[..., :d], rows[..., d:].reshape(*rows.shape[:-1], *self.local_shape)

    def batch_similarities(self, query_rows: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """Return the query rows (M, dim) and their re-ranked similarities (M, N) float64."""
        rows = np.asarray(query_rows, dtype=np.float32)
        if rows.ndim != 2:
            raise FmapVprError(f'query rows must be (M, {self.dim}), got {rows.shape}')
        flat, local = self._split(rows)
        # one query at a time: the float32 products of a batch differ in their last bits
        # from one query's, and a node matches one frame at a time
        sims = np.stack([self.inner.similarities(f) for f in flat]) if len(flat) else \
            np.empty((0, len(self)), dtype=np.float32)
        s = self.settings
        reranked, _ = rerank_shortlists(sims, local, self.local, s.k, s.weight, s.mode)
        return rows, reranked

    def similarities(self, query_row: ArrayLike) -> np.ndarray:
        """Return the re-ranked similarities (N,) of one query row."""
        reranked: np.ndarray = self.batch_similarities(np.asarray(query_row)[None])[1]
        return np.asarray(reranked[0])

    def candidates(self, query_row: ArrayLike, top_k: int = 5, threshold: float | None = None,
                   distinct: int | Distinct | None = None) -> list[PlaceMatch]:
        """Return the ``top_k`` candidates of one query row (:func:`similarity_candidates`)."""
        return similarity_candidates(self.similarities(query_row), self.window, top_k,
                                     threshold, distinct, self._bounds, self.obs_threshold)

    def match(self, query_row: ArrayLike) -> tuple[int, float]:
        """Return ``(best_index, quality)`` of one query row."""
        top = self.candidates(query_row, 1)[0]
        return top.reference_index, top.quality

    def match_similarities(self, rows: np.ndarray, sims: np.ndarray
                           ) -> tuple[np.ndarray, np.ndarray]:
        """Best indices and qualities (M,) of re-ranked similarities (M, N)."""
        tops = [similarity_candidates(s, self.window, 1, bounds=self._bounds,
                                      obs_threshold=self.obs_threshold)[0] for s in sims]
        return (np.array([t.reference_index for t in tops], dtype=np.int64),
                np.array([t.quality for t in tops], dtype=np.float64))

    def match_batch(self, query_rows: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """Best indices and qualities (M,) of query rows (M, dim)."""
        return self.match_similarities(*self.batch_similarities(query_rows))

    def similarity_matrix(self, query_rows: ArrayLike) -> np.ndarray:
        """Return S (N references x M queries) of re-ranked similarities."""
        return self.batch_similarities(query_rows)[1].T

    def restricted(self, rows: ArrayLike, segments: ArrayLike | None = None
                   ) -> RerankingMatcher:
        """Return the re-ranking matcher over the references ``rows`` only (sorted)."""
        rows = np.asarray(rows, dtype=np.int64)
        return RerankingMatcher(self.inner.restricted(rows, segments), self.local[rows],
                                self.settings, segments)


def check_acceptance_scores(mask: Any, rerank: RerankSettings | None) -> str:
    """Return why ``mask``'s acceptance thresholds do not fit ``rerank`` ('' when they do).

    The thresholds a calibration chose hold for the qualities it computed: re-ranked with
    the settings its record names (``params['acceptance']['rerank']``), or plain. A mask
    without an acceptance record (or None) fits either.
    """
    record = None if mask is None else mask.params.get('acceptance')
    if not record:
        return ''
    have = RerankSettings.from_dict(record.get('rerank'))
    if have == rerank:
        return ''
    def what(s: RerankSettings | None) -> str:
        return ('plain similarities' if s is None else
                f'similarities re-ranked with {s.layer} (k {s.k}, weight {s.weight:g}, {s.mode})')
    return (f'mask {mask.label}: its acceptance thresholds were calibrated on {what(have)}, '
            f'this recogniser matches with {what(rerank)}: calibrate with the same rerank '
            'setting (`fmap-vpr calibrate --rerank`, the calibration node\'s rerank '
            'parameter) or set it as the calibration did')


#: Values of the nodes' ``rerank`` parameter: ``auto`` re-ranks when the database stores
#: local descriptors (else plain matching, said once in the log), ``always`` needs them (a
#: clear start-up error otherwise), ``never`` does not re-rank. (Not on/off: YAML reads
#: those as booleans.)
RERANK_MODES = ('auto', 'always', 'never')
#: The nodes' default (``rerank`` parameter): re-rank when the database stores local
#: descriptors (``fmap-vpr build-db --local auto``, the default, stores them for a map of
#: the exact search).
DEFAULT_RERANK_MODE = 'auto'


def resolve_rerank(mode: str, db: ReferenceDatabase, approximate: bool = False
                   ) -> tuple[RerankSettings | None, str]:
    """Return the re-ranking ``mode`` gives with ``db`` and a line saying what was chosen.

    Raises :class:`~fmap_vpr.errors.DatabaseMismatchError` for ``always`` when ``db`` stores
    no local descriptors, or when the search is ``approximate`` (an index: re-ranking needs
    the exact one); ``auto`` then matches without. The settings are the chosen defaults at
    the database's layer.
    """
    if mode not in RERANK_MODES:
        raise FmapVprError(f'rerank must be one of {", ".join(RERANK_MODES)}, got {mode!r}')
    if mode == 'never':
        return None, 're-ranking: never (rerank never)'
    if approximate:
        if mode == 'always':
            raise DatabaseMismatchError('re-ranking needs the exact search, this map is '
                                        'searched with an approximate index (large maps: '
                                        'docs/large_maps.md)')
        return None, ('re-ranking: the map is searched with an approximate index, matching '
                      'without (docs/large_maps.md)')
    if db.local is None:
        if mode == 'always':
            db.check_local(None)  # raises, saying how to build a database that re-ranks
        return None, ('re-ranking: the reference database stores no local descriptors, '
                      'matching without (build it with `fmap-vpr build-db --local '
                      f'{DEFAULT_LOCAL_LAYER}` to re-rank)')
    settings = RerankSettings(db.local_layer)
    return settings, (f're-ranking the {settings.k} best of every frame with the local '
                      f'descriptors of {settings.layer} (weight {settings.weight:g}, '
                      f'{settings.mode})')


#: The line a node with ``rerank: auto`` logs when it matches a Filter Early, Match Late
#: mask plainly (:func:`mask_rerank`).
FEML_PLAIN = 're-ranking: off with Filter Early, Match Late masks (rerank auto)'


def mask_rerank(mode: str, settings: RerankSettings | None, feml: bool
                ) -> tuple[RerankSettings | None, str]:
    """Return the re-ranking a node with ``rerank`` = ``mode`` matches a mask with.

    ``settings``: what the node re-ranks with for plain masks (:func:`node_rerank`);
    ``feml``: the mask is a Filter Early, Match Late one (``mask.extraction_layer``; a
    calibration node with ``method: feml`` makes only those). Such a mask matches the
    references described again with its maps zeroed, which no stored local descriptors
    fit, so ``auto`` matches it plainly; ``always`` keeps ``settings`` (the recogniser then
    refuses the mask, saying why). The line is :data:`FEML_PLAIN` when re-ranking was
    turned off here, else ''.
    """
    if feml and settings is not None and mode == 'auto':
        return None, FEML_PLAIN
    return settings, ''


def node_rerank(mode: str, db: ReferenceDatabase, index: str = 'auto', feml: bool = False
                ) -> tuple[RerankSettings | None, str]:
    """Return what a node with parameters ``rerank`` = ``mode`` and ``index`` does with ``db``.

    :func:`resolve_rerank` with the search the node's ``index`` gives for ``db``
    (:func:`fmap_vpr.index.resolve_kind`: a large map is searched approximately, and then
    ``auto`` does not re-rank), then :func:`mask_rerank` for masks of the kind ``feml``
    says. Every tool that decides as a node does (both nodes, ``fmap-vpr calibrate``, the
    replay experiment) asks here.
    """
    from fmap_vpr.index import APPROXIMATE, resolve_kind

    kind = resolve_kind(index, len(db), db.num_maps * db.values)
    settings, said = resolve_rerank(mode, db, approximate=kind in APPROXIMATE)
    settings, off = mask_rerank(mode, settings, feml)
    return settings, off or said
