"""The acceptance threshold, chosen by the calibration for a target precision.

From the calibration pairs (genuine matches, single frames and composed sequences) and
matches wrong by construction (impostors) it estimates the precision of each threshold and
chooses the largest one that reaches ``target_precision``; the choice, its inputs and its
estimates go into the mask (``params['acceptance']``). How, and why the estimate is on the
safe side: docs/method.md, section 8.
"""

from __future__ import annotations

import math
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
#: References a best may lie behind the newest accepted place and still be on its track
#: (the robot stopped, or the reference frames are dense); see :func:`track_span`.
TRACK_SLACK = 2


def track_span(v_max: float, frames: float) -> tuple[int, int]:
    """Return the offsets (behind, ahead) from the newest accepted place on its track.

    ``frames``: frame periods since that place was accepted (at least 1); ``v_max``: the
    sequence's highest velocity (references per frame). The span the relocalisation check
    (:class:`fmap_vpr.decisions.PlaceTrack`) lets a best lie in, and the region whose
    width the on-track threshold (:func:`choose_on_track`) is derived from.
    """
    return -TRACK_SLACK, math.ceil(v_max * max(1.0, frames)) + TRACK_SLACK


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
class OnTrackChoice:
    """The sequence threshold for a best on the track of the accepted decisions.

    ``thresholds[k - 1]``: for a frame ``k`` frame periods after the newest accepted place
    (beyond the list: the ordinary sequence threshold); ``estimated_precision`` and
    ``estimated_recall`` at each, conditional on the track being right; ``region``: the
    track's width in references at each ``k`` (:func:`track_span`); ``wrong_on_track``:
    wrong calibration sequences whose best still lay in that region; ``references``: the
    database size the chance of landing there by accident is taken from.
    """

    thresholds: tuple[float, ...]
    estimated_precision: tuple[float, ...]
    estimated_recall: tuple[float, ...]
    region: tuple[int, ...]
    wrong_on_track: tuple[int, ...]
    references: int
    target_precision: float
    method: str = ('a best on the track of a right accepted place: each wrong match counted '
                   'with the chance that it lands in the region (region / references; wrong '
                   'calibration sequences that land there in full)')

    def as_dict(self) -> dict[str, Any]:
        """Return the choice as a plain dict (lists for the tuples)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> OnTrackChoice:
        """Read :meth:`as_dict`'s output."""
        return cls(tuple(map(float, data['thresholds'])),
                   tuple(map(float, data['estimated_precision'])),
                   tuple(map(float, data['estimated_recall'])), tuple(map(int, data['region'])),
                   tuple(map(int, data['wrong_on_track'])), int(data['references']),
                   float(data['target_precision']), str(data.get('method', cls.method)))


@dataclass(frozen=True)
class Acceptance:
    """The thresholds the calibration chose (``params['acceptance']`` of a mask).

    ``window``: the quality window the qualities were computed with; ``sequence_params``:
    the sequence settings of the ``sequence`` choice (None without one); ``on_track``: the
    looser sequence thresholds for a best on the track of the accepted decisions
    (:func:`choose_on_track`; None without a sequence choice).
    """

    target_precision: float
    window: int
    single: ThresholdChoice
    sequence: ThresholdChoice | None = None
    sequence_params: dict[str, Any] | None = None
    method: str = 'calibration pairs + impostors (references and queries, own window removed)'
    on_track: OnTrackChoice | None = None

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
                'sequence_params': self.sequence_params,
                'on_track': None if self.on_track is None else self.on_track.as_dict()}

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> Acceptance | None:
        """Read :meth:`to_dict`'s output (None when the mask has none)."""
        if not data:
            return None
        try:
            seq, track = data.get('sequence'), data.get('on_track')
            return cls(float(data['target_precision']), int(data['window']),
                       ThresholdChoice(**data['single']),
                       None if not seq else ThresholdChoice(**seq),
                       data.get('sequence_params'), data.get('method', cls.method),
                       None if not track else OnTrackChoice.from_dict(track))
        except (KeyError, TypeError, ValueError) as exc:
            raise FmapVprError(f'bad acceptance record in the mask: {exc}') from None

    def summary(self) -> str:
        """Return one line for logs and the mask's report."""
        parts = [f'{c.rule} <= {c.threshold:.4g} (est. precision {c.estimated_precision:.3f}, '
                 f'recall {c.estimated_recall:.2f})' for c in (self.single, self.sequence)
                 if c is not None]
        if self.on_track is not None and self.on_track.thresholds:
            t = self.on_track
            parts.append(f'on the track <= {t.thresholds[0]:.4g} one frame after an accept '
                         f'(est. precision {t.estimated_precision[0]:.3f} if the track is '
                         f'right, recall {t.estimated_recall[0]:.2f})')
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
    q, right = _genuine(genuine_quality, genuine_right)
    wrong_q = np.concatenate([np.asarray(impostor_quality, float).ravel(), q[~right]])
    return _loosest(q, right, wrong_q, np.ones(wrong_q.size), _check_target(target_precision),
                    rule, confidence_z)


def _genuine(genuine_quality: ArrayLike, genuine_right: ArrayLike
             ) -> tuple[np.ndarray, np.ndarray]:
    """Return the genuine qualities and right flags as arrays (refuse a mismatch)."""
    q = np.asarray(genuine_quality, dtype=np.float64).ravel()
    right = np.asarray(genuine_right, dtype=bool).ravel()
    if q.shape != right.shape or q.size == 0:
        raise FmapVprError('need one right/wrong flag per genuine quality (at least one)')
    return q, right


def _loosest(q: np.ndarray, right: np.ndarray, wrong_q: np.ndarray, wrong_weight: np.ndarray,
             target: float, rule: str, confidence_z: float, beyond: bool = False
             ) -> ThresholdChoice:
    """Return the largest right genuine quality whose estimated precision reaches ``target``.

    ``wrong_q`` (W,): the wrong matches' qualities, each counted with ``wrong_weight`` (W,)
    in [0, 1], the chance that it would be accepted at all at its quality (1: always; the
    on-track rule, :func:`choose_on_track`, weighs the chance that it lands on the track).
    ``beyond``: the wrong qualities are candidates too, so the threshold may lie beyond the
    right genuine ones while the estimate holds there.
    """
    order = np.argsort(wrong_q, kind='stable')
    wrong_q = wrong_q[order]
    wrong_cum = np.concatenate([[0.0], np.cumsum(wrong_weight[order])])
    right_q = np.sort(q[right])
    n, n_right = q.size, int(right.sum())
    c = (n_right + 1) / (n + 2)  # Laplace: 0 of 50 wrong is not "never wrong"
    w = 1.0 - c
    highest = 0.0
    candidates = np.unique(np.concatenate([right_q, wrong_q])) if beyond else right_q
    for t in candidates[::-1]:
        g = np.searchsorted(right_q, t, side='right') / right_q.size
        i = wrong_cum[np.searchsorted(wrong_q, t, side='right')] / max(1, wrong_q.size)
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


def choose_on_track(genuine_quality: ArrayLike, genuine_right: ArrayLike,
                    genuine_offset: ArrayLike, impostor_quality: ArrayLike, references: int,
                    v_max: float, frames: int, strict: float,
                    target_precision: float = TARGET_PRECISION, confidence_z: float = 1.0
                    ) -> OnTrackChoice:
    """Return the sequence thresholds for a best on the track of the accepted decisions.

    A frame whose best lies on the track of a right accepted place (within
    :func:`track_span` of it) is wrong only when a wrong best lands in that narrow region:
    a wrong calibration sequence (``genuine_right`` False) whose best lies there relative
    to its true row (``genuine_offset`` (G,): best - true row; the accepted place taken
    ``k`` references behind the true row, a velocity-1 drive) counts in full; any other
    wrong match, and every impostor (``impostor_quality``), counts with the chance that it
    lands there, region width / ``references``. The precision is then estimated as in
    :func:`choose_threshold` and the loosest threshold reaching ``target_precision`` taken
    for each ``k`` = 1 .. ``frames`` frame periods after the accept, never stricter than
    the ordinary sequence threshold ``strict``. Every quality seen (right or wrong) is a
    candidate: with so few wrong matches able to land on the track, the estimate can hold
    beyond the calibration's right sequences (composed ones, cleaner than a real drive's).
    The estimate assumes the track is right: a wrong one is the relocalisation check's to
    catch (docs/method.md, section 8).
    """
    target = _check_target(target_precision)
    q, right = _genuine(genuine_quality, genuine_right)
    offset = np.asarray(genuine_offset, dtype=np.int64).ravel()
    if offset.shape != q.shape:
        raise FmapVprError('need one offset per genuine quality')
    impostors = np.asarray(impostor_quality, float).ravel()
    wrong_q = np.concatenate([impostors, q[~right]])
    out: dict[str, list[Any]] = {'thresholds': [], 'estimated_precision': [],
                                 'estimated_recall': [], 'region': [], 'wrong_on_track': []}
    for k in range(1, int(frames) + 1):
        lo, hi = track_span(v_max, k)
        chance = min(1.0, (hi - lo + 1) / max(1, int(references)))
        lands = (offset[~right] + k >= lo) & (offset[~right] + k <= hi)
        weight = np.concatenate([np.full(impostors.size, chance), np.where(lands, 1.0, chance)])
        choice = _loosest(q, right, wrong_q, weight, target, RULE_SEQUENCE, confidence_z,
                          beyond=True)
        out['thresholds'].append(max(choice.threshold, float(strict)))
        out['estimated_precision'].append(choice.estimated_precision)
        out['estimated_recall'].append(choice.estimated_recall)
        out['region'].append(hi - lo + 1)
        out['wrong_on_track'].append(int(lands.sum()))
    return OnTrackChoice(tuple(out['thresholds']), tuple(out['estimated_precision']),
                         tuple(out['estimated_recall']), tuple(out['region']),
                         tuple(out['wrong_on_track']), int(references), target)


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
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return the qualities, right flags and offsets of composed sequences ending at each pair.

    Each calibration pair ends ``draws`` composed sequences whose earlier frames are drawn
    (seeded) from the other pairs; right = the best lies within ``tolerance`` of the pair's
    true row; offset = best - true row. Pairs whose line would start before reference 0
    are skipped.
    """
    rng = np.random.default_rng(seed)
    t = distances.shape[0]
    length = params.length
    qualities, offsets = [], []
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
            offsets.append(best - int(rows[end]))
    offset = np.asarray(offsets, dtype=np.int64)
    return np.asarray(qualities), np.abs(offset) <= tolerance, offset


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
                      limit: int = MAX_IMPOSTORS,
                      sequence_scores: tuple[Matcher, References, np.ndarray] | None = None
                      ) -> Acceptance:
    """Choose the single-frame (and, with ``sequence``, the sequence) thresholds.

    ``matcher`` holds the masked references (``references`` (N, D), the same rows,
    flattened with the mask: an array or :class:`~fmap_vpr.index.MaskedRows`; the exact
    matcher of a memory-mapped map streams them, :func:`fmap_vpr.pipeline.exact_matcher`),
    ``queries`` (T, D) the masked calibration queries and
    ``true_rows`` (T,) their true references. ``tolerance`` (rows): a best match within it
    of the true row is right; ``exclusion`` (rows, >= the window): the neighbourhood an
    impostor's own place removes. ``sequence_scores``: the matcher, references and
    queries (the same places, in the same order) the sequence rule is matched with, when
    they are not those of single frames (a recogniser that re-ranks single frames matches
    sequences on the plain similarities).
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
    seq_choice, on_track = None, None
    if sequence is not None:
        seq_matcher, seq_references = matcher, references
        if sequence_scores is not None:
            seq_matcher, seq_references, seq_queries = sequence_scores
            if len(seq_matcher) != len(matcher) or len(seq_queries) != len(queries):
                raise FmapVprError('the sequence scores must cover the same references and '
                                   'calibration queries')
            sims = seq_matcher.batch_similarities(np.asarray(seq_queries))[1]
        distances = 1.0 - sims.astype(np.float64)
        g_q, g_right, g_offset = sequence_genuine(distances, true_rows, seq_matcher.window,
                                                  sequence, int(tolerance), seed=seed)
        seq_imp = sequence_impostors(seq_matcher, seq_references, sequence, exclusion, limit)
        if g_q.size:
            seq_choice = choose_threshold(g_q, g_right, seq_imp, target, RULE_SEQUENCE)
            on_track = choose_on_track(g_q, g_right, g_offset, seq_imp, len(seq_matcher),
                                       sequence.v_max, sequence.length, seq_choice.threshold,
                                       target)
    return Acceptance(target, matcher.window, single, seq_choice,
                      None if sequence is None else sequence.as_dict(), on_track=on_track)
