"""The acceptance threshold, chosen by the calibration for a target precision.

From the calibration pairs (genuine matches, single frames and composed sequences) and
matches wrong by construction (impostors) it estimates the precision of each threshold and
chooses the largest one that reaches ``target_precision``; the choice, its inputs and its
estimates go into the mask (``params['acceptance']``). How, and why the estimate is on the
safe side: docs/method.md, section 8.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from fmap_vpr.errors import FmapVprError
from fmap_vpr.index import MaskedRows
from fmap_vpr.matching import Matcher, normalise_distances, quality_at
from fmap_vpr.sequence import SequenceMatcher, SequenceParams

#: Default precision the accepted decisions must reach.
TARGET_PRECISION = 0.99
#: Impostors drawn per kind (evenly spaced references): bounds the calibration's cost.
MAX_IMPOSTORS = 300
#: Similarities (float32) computed at a time for the impostors: the queries of one pass
#: over the references (a memory-mapped map is read once per pass).
SIMILARITY_BLOCK_BYTES = 256 * 2**20
#: Rules a threshold is chosen for.
RULE_SINGLE = 'single'
RULE_SEQUENCE = 'sequence'


@dataclass(frozen=True)
class ThresholdChoice:
    """The threshold of one rule and how it was chosen (see the module docstring).

    ``threshold``: accept when quality <= it (0 when no threshold reaches the target:
    nothing is accepted, and ``estimated_precision`` is the highest any threshold
    reached); ``estimated_precision`` and ``estimated_recall`` at it;
    ``genuine``, ``genuine_right``: matches of the calibration pairs and how many were
    right; ``impostors``: wrong-by-construction qualities behind ``I(t)``.
    """

    rule: str
    threshold: float
    target_precision: float
    estimated_precision: float
    estimated_recall: float
    genuine: int
    genuine_right: int
    impostors: int

    def as_dict(self) -> dict[str, Any]:
        """Return the choice as a plain dict (mask file, reports)."""
        return asdict(self)


@dataclass(frozen=True)
class Acceptance:
    """The thresholds the calibration chose (``params['acceptance']`` of a mask).

    ``window``: the quality window the qualities were computed with; ``sequence_params``:
    the sequence settings of the ``sequence`` choice (None without one).
    """

    target_precision: float
    window: int
    single: ThresholdChoice
    sequence: ThresholdChoice | None = None
    sequence_params: dict[str, Any] | None = None
    method: str = 'calibration pairs + impostors (references and queries, own window removed)'

    def threshold(self, rule: str) -> float:
        """Return the threshold of ``rule`` (``single`` or ``sequence``)."""
        if rule == RULE_SEQUENCE:
            if self.sequence is None:
                raise FmapVprError('the calibration chose no sequence threshold')
            return self.sequence.threshold
        return self.single.threshold

    def to_dict(self) -> dict[str, Any]:
        """Return a YAML/JSON-serialisable dict."""
        return {'target_precision': self.target_precision, 'window': self.window,
                'method': self.method, 'single': self.single.as_dict(),
                'sequence': None if self.sequence is None else self.sequence.as_dict(),
                'sequence_params': self.sequence_params}

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> Acceptance | None:
        """Read :meth:`to_dict`'s output (None when the mask has none)."""
        if not data:
            return None
        try:
            seq = data.get('sequence')
            return cls(float(data['target_precision']), int(data['window']),
                       ThresholdChoice(**data['single']),
                       None if not seq else ThresholdChoice(**seq),
                       data.get('sequence_params'), data.get('method', cls.method))
        except (KeyError, TypeError, ValueError) as exc:
            raise FmapVprError(f'bad acceptance record in the mask: {exc}') from None

    def summary(self) -> str:
        """Return one line for logs and the mask's report."""
        parts = [f'{c.rule} <= {c.threshold:.4g} (est. precision {c.estimated_precision:.3f}, '
                 f'recall {c.estimated_recall:.2f})' for c in (self.single, self.sequence)
                 if c is not None]
        return f'accept for precision {self.target_precision}: ' + ', '.join(parts)


def _check_target(target_precision: float) -> float:
    target = float(target_precision)
    if not 0.0 < target < 1.0:
        raise FmapVprError(f'target_precision must lie in (0, 1), got {target_precision}')
    return target


def choose_threshold(genuine_quality: ArrayLike, genuine_right: ArrayLike,
                     impostor_quality: ArrayLike, target_precision: float = TARGET_PRECISION,
                     rule: str = RULE_SINGLE, confidence_z: float = 1.0) -> ThresholdChoice:
    """Return the largest threshold whose estimated precision reaches the target.

    ``genuine_quality`` (G,) and ``genuine_right`` (G,) bool: the calibration matches;
    ``impostor_quality`` (I,): qualities of matches wrong by construction. The genuine
    matches' wrong bests join the impostors. Candidate thresholds are the right genuine
    qualities (the estimate only rises at those). The fractions enter as Wilson bounds
    ``confidence_z`` standard errors to the safe side.
    """
    target = _check_target(target_precision)
    q = np.asarray(genuine_quality, dtype=np.float64).ravel()
    right = np.asarray(genuine_right, dtype=bool).ravel()
    if q.shape != right.shape or q.size == 0:
        raise FmapVprError('need one right/wrong flag per genuine quality (at least one)')
    wrong_q = np.sort(np.concatenate([np.asarray(impostor_quality, float).ravel(), q[~right]]))
    right_q = np.sort(q[right])
    n, n_right = q.size, int(right.sum())
    c = (n_right + 1) / (n + 2)  # Laplace: 0 of 50 wrong is not "never wrong"
    w = 1.0 - c
    highest = 0.0
    for t in right_q[::-1]:
        g = np.searchsorted(right_q, t, side='right') / right_q.size
        i = np.searchsorted(wrong_q, t, side='right') / max(1, wrong_q.size)
        # one-sigma bounds: the genuine side low, the impostor side high (a few dozen
        # genuine and a few hundred impostor samples decide a 1% error rate)
        g_low = wilson_bound(g, right_q.size, -confidence_z)
        i_high = wilson_bound(i, wrong_q.size, confidence_z)
        precision = c * g_low / (c * g_low + w * i_high)
        if precision >= target:
            return ThresholdChoice(rule, float(t), target, float(precision), float(g), n,
                                   n_right, wrong_q.size)
        highest = max(highest, float(precision))
    # none reaches the target: accept nothing, and say how far the best one got
    return ThresholdChoice(rule, 0.0, target, highest, 0.0, n, n_right, wrong_q.size)


def ground_truth_reach(truth: ArrayLike, true_rows: ArrayLike) -> int:
    """Return how far (rows, >= 1) the ground truth ``truth`` (T, N) reaches around ``true_rows``.

    A calibration match counts as right when it lies this close to its true row: the
    tolerance the ground truth itself grants.
    """
    reach = 1
    for row, r in zip(np.asarray(truth, dtype=bool), np.asarray(true_rows)):
        right = np.flatnonzero(row)
        if right.size:
            reach = max(reach, int(np.abs(right - int(r)).max()))
    return reach


def wilson_bound(p: float, n: int, z: float) -> float:
    """Return the Wilson score bound of a fraction ``p`` of ``n`` (upper for z > 0)."""
    if n <= 0:
        return 1.0 if z > 0 else 0.0
    z2 = z * z
    centre = p + z2 / (2 * n)
    half = abs(z) * np.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
    return float(np.clip((centre + np.sign(z) * half) / (1 + z2 / n), 0.0, 1.0))


# ------------------------------------------------------------------------------ qualities
def _spaced(count: int, limit: int) -> np.ndarray:
    """Return at most ``limit`` evenly spaced indices of ``range(count)``."""
    if count <= limit:
        return np.arange(count)
    return np.unique(np.linspace(0, count - 1, limit).round().astype(np.int64))


References = np.ndarray | MaskedRows


def _take(references: References, ids: np.ndarray) -> np.ndarray:
    """Return the flattened rows ``ids`` of ``references`` (an array or masked rows)."""
    if isinstance(references, MaskedRows):
        if not ids.size:
            return np.empty((0, references.dim), dtype=np.float32)
        return references.take(ids)
    return np.asarray(references[ids])


def _query_chunk(matcher: Matcher) -> int:
    """Return how many queries' similarities fit :data:`SIMILARITY_BLOCK_BYTES`."""
    return max(1, SIMILARITY_BLOCK_BYTES // (4 * len(matcher)))


def excluded_quality(similarities: np.ndarray, centre: int, exclusion: int,
                     window: int) -> float | None:
    """Return the single-frame quality of the best reference outside ``centre +- exclusion``.

    The references in the block are removed (not masked), so the rest is matched as a
    database without that place. None when fewer than two references remain.
    """
    lo, hi = max(0, centre - exclusion), min(similarities.size, centre + exclusion + 1)
    rest = np.concatenate([similarities[:lo], similarities[hi:]])
    if rest.size < 2:
        return None
    o = normalise_distances(1.0 - rest.astype(np.float64))
    return quality_at(o, int(np.argmax(o)), window)


def single_impostors(ref_matcher: Matcher, references: References, queries: np.ndarray,
                     true_rows: np.ndarray, exclusion: int,
                     limit: int = MAX_IMPOSTORS) -> np.ndarray:
    """Return impostor qualities: references and queries against the DB without their place.

    ``references`` (N, D) are the database's own (flattened, masked) descriptors, an array
    or :class:`~fmap_vpr.index.MaskedRows` (only the rows used are read); ``queries``
    (T, D) the calibration queries and ``true_rows`` (T,) their true rows. Similarities are
    computed for a block of them at a time (:data:`SIMILARITY_BLOCK_BYTES`).
    """
    rows = _spaced(len(ref_matcher), limit)
    centres = np.concatenate([rows, np.asarray(true_rows, dtype=np.int64)])
    step = _query_chunk(ref_matcher)
    out = []
    for start in range(0, centres.size, step):
        part = np.arange(start, min(centres.size, start + step))
        own, given = part[part < rows.size], part[part >= rows.size] - rows.size
        probes = np.concatenate([_take(references, rows[own]).astype(np.float32),
                                 np.asarray(queries, dtype=np.float32)[given]])
        sims = ref_matcher.batch_similarities(probes)[1]
        out += [excluded_quality(row, int(c), exclusion, ref_matcher.window)
                for row, c in zip(sims, centres[part], strict=True)]
    return np.asarray([q for q in out if q is not None])


def _line_frames(end: int, length: int) -> np.ndarray:
    """Rows of a velocity-1 line of ``length`` frames ending at ``end`` (oldest first)."""
    return end - length + 1 + np.arange(length)


def _sequence_quality(distances: np.ndarray, window: int, params: SequenceParams
                      ) -> tuple[float, int]:
    """Feed (L, N) distances as one sequence; return the last frame's quality and best."""
    sm = SequenceMatcher(distances.shape[1], window, params)
    for k, d in enumerate(distances[:-1]):
        sm.update(d, float(k), top_k=1)
    result = sm.update(distances[-1], float(len(distances) - 1), top_k=1)
    return result.quality, result.best


def composed_sequence_distances(distances: np.ndarray, rows: np.ndarray, end: int,
                                order: np.ndarray, length: int) -> np.ndarray:
    """Compose a sequence of ``length`` frames ending at pair ``end`` (see module docstring).

    ``distances`` (T, N): the calibration pairs' distance vectors, ``rows`` (T,) their true
    rows. Frame ``k`` behind the newest uses pair ``order[k]`` (``order[0] == end``),
    shifted so that its true row lands at ``rows[end] - k``; references shifted in from
    beyond the ends take that vector's mean distance (no evidence).
    """
    n = distances.shape[1]
    out = np.empty((length, n))
    target = rows[end]
    for k in range(length):
        i = int(order[k])
        shift = int(rows[i]) - (int(target) - k)  # out[j] = d_i[j + shift]
        src = np.arange(n) + shift
        ok = (src >= 0) & (src < n)
        out[length - 1 - k] = distances[i].mean()
        out[length - 1 - k, ok] = distances[i, src[ok]]
    return out


def sequence_genuine(distances: np.ndarray, rows: np.ndarray, window: int,
                     params: SequenceParams, tolerance: int, draws: int = 2, seed: int = 0
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Return the qualities and right flags of composed sequences ending at each pair.

    Each calibration pair ends ``draws`` composed sequences whose earlier frames are drawn
    (seeded) from the other pairs; right = the best lies within ``tolerance`` of the pair's
    true row. Pairs whose line would start before reference 0 are skipped.
    """
    rng = np.random.default_rng(seed)
    t = distances.shape[0]
    length = params.length
    qualities, right = [], []
    for end in range(t):
        if rows[end] - length + 1 < 0 or t < 2:
            continue
        others = np.delete(np.arange(t), end)
        for _ in range(draws):
            order = np.concatenate([[end], rng.choice(others, length - 1,
                                                      replace=t - 1 < length - 1)])
            seq = composed_sequence_distances(distances, rows, end, order, length)
            quality, best = _sequence_quality(seq, window, params)
            qualities.append(quality)
            right.append(abs(best - int(rows[end])) <= tolerance)
    return np.asarray(qualities), np.asarray(right, dtype=bool)


def sequence_impostors(ref_matcher: Matcher, references: References, params: SequenceParams,
                       exclusion: int, limit: int = MAX_IMPOSTORS) -> np.ndarray:
    """Return impostor qualities of reference sequences matched without their own stretch.

    Each impostor is ``length`` consecutive references (a velocity-1 drive along the route)
    matched against the database with the references within ``exclusion`` of any of them
    removed. The frames of several impostors share a pass over the references
    (:data:`SIMILARITY_BLOCK_BYTES`).
    """
    length = params.length
    n = len(ref_matcher)
    ends = _spaced(n, limit)
    ends = ends[ends >= length - 1]
    removed = (np.minimum(n, ends + exclusion + 1) - np.maximum(0, ends - length + 1 - exclusion))
    ends = ends[n - removed >= max(2, length)]
    per_pass = max(1, _query_chunk(ref_matcher) // length)
    out = []
    for start in range(0, ends.size, per_pass):
        group = ends[start:start + per_pass]
        frames = np.concatenate([_line_frames(int(end), length) for end in group])
        sims = ref_matcher.batch_similarities(_take(references, frames))[1]
        for k, end in enumerate(group):
            lo = max(0, int(end) - length + 1 - exclusion)
            hi = min(n, int(end) + exclusion + 1)
            keep = np.concatenate([np.arange(lo), np.arange(hi, n)])
            d = 1.0 - sims[k * length:(k + 1) * length][:, keep]
            out.append(_sequence_quality(d.astype(np.float64), ref_matcher.window, params)[0])
    return np.asarray(out)


def choose_acceptance(matcher: Matcher, references: References, queries: np.ndarray,
                      true_rows: ArrayLike, *, tolerance: int, exclusion: int,
                      target_precision: float = TARGET_PRECISION,
                      sequence: SequenceParams | None = None, seed: int = 0,
                      limit: int = MAX_IMPOSTORS) -> Acceptance:
    """Choose the single-frame (and, with ``sequence``, the sequence) thresholds.

    ``matcher`` holds the masked references (``references`` (N, D), the same rows,
    flattened with the mask: an array or :class:`~fmap_vpr.index.MaskedRows`; the exact
    matcher of a memory-mapped map streams them, :func:`fmap_vpr.pipeline.exact_matcher`),
    ``queries`` (T, D) the masked calibration queries and
    ``true_rows`` (T,) their true references. ``tolerance`` (rows): a best match within it
    of the true row is right; ``exclusion`` (rows, >= the window): the neighbourhood an
    impostor's own place removes.
    """
    target = _check_target(target_precision)
    true_rows = np.asarray(true_rows, dtype=np.int64)
    queries = np.asarray(queries)
    if queries.ndim != 2 or queries.shape[0] != true_rows.size or true_rows.size < 2:
        raise FmapVprError('need (T >= 2, D) calibration queries and T true rows')
    exclusion = max(int(exclusion), matcher.window, int(tolerance))
    units, sims = matcher.batch_similarities(queries)
    best, quality = matcher.match_similarities(units, sims)
    right = np.abs(best - true_rows) <= tolerance
    impostors = single_impostors(matcher, references, queries, true_rows, exclusion, limit)
    single = choose_threshold(quality, right, impostors, target, RULE_SINGLE)
    seq_choice = None
    if sequence is not None:
        distances = 1.0 - sims.astype(np.float64)
        g_q, g_right = sequence_genuine(distances, true_rows, matcher.window, sequence,
                                        int(tolerance), seed=seed)
        seq_imp = sequence_impostors(matcher, references, sequence, exclusion, limit)
        if g_q.size:
            seq_choice = choose_threshold(g_q, g_right, seq_imp, target, RULE_SEQUENCE)
    return Acceptance(target, matcher.window, single, seq_choice,
                      None if sequence is None else sequence.as_dict())
