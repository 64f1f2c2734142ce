"""Sequence matching (SeqSLAM-style) on top of single-frame distances.

:class:`SequenceMatcher` scores the last ``length`` frames together, online and with
bounded memory: contrast-normalised distances in a ring buffer, summed along straight lines
ending at the current frame, then the single-frame quality ratio. :func:`match_sequence`
runs a whole query sequence offline through the same code, so its results equal feeding
:class:`SequenceMatcher` frame by frame; :func:`match_sequence_descriptors` does so from
descriptors through a ``Matcher``, whose approximate index (large maps) gives the sparse
matcher of :mod:`fmap_vpr.sequence_index`. The algorithm (velocities, dropped frames,
resets, warm-up) is in docs/method.md, section 6.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from fmap_vpr.errors import FmapVprError
from fmap_vpr.matching import (
    FLOOR,
    OBS_THRESHOLD,
    Distinct,
    Matcher,
    PlaceMatch,
    as_distinct,
    check_finite,
    distinct_top,
    normalise_distances,
    quality_at,
)

#: Stamp differences kept for the median frame period.
PERIOD_HISTORY = 64
#: Offset patterns cached per matcher (they depend only on the buffered frames' offsets).
PATTERN_CACHE = 64
#: Reset reasons.
RESET_GAP = 'gap'
RESET_TIME_BACKWARDS = 'time_backwards'
RESET_POOR_QUALITY = 'poor_quality'
RESET_EXTERNAL = 'external'
RESET_REASONS = (RESET_GAP, RESET_TIME_BACKWARDS, RESET_POOR_QUALITY, RESET_EXTERNAL)
#: Data type of the buffered contrast-normalised vectors and of the line sums.
BUFFER_DTYPE = np.float32
#: Rounding-error bound of the window variances, in units of the total sum of squares.
_FLAT_EPS = 16 * np.finfo(np.float64).eps
_ROUND_EPS = 1e-9


@dataclass(frozen=True)
class SequenceParams:
    """Settings of sequence matching (see the module docstring).

    ``length``: frames per sequence (1 = the contrast-normalised single frame);
    ``v_min``/``v_max``: velocity range in references per frame (``0 <= v_min <= v_max``);
    ``v_step``: velocity grid step, None = the distinct integer advances;
    ``contrast_window``: R of the local contrast normalisation (references ``j +- R//2``;
    0 = off: the lines sum the distances themselves);
    ``frame_period``: seconds per frame, None = the median of the stamp differences;
    ``max_gap_frames``: a longer stamp gap resets (None = ``length`` periods);
    ``reset_quality``: quality above which a frame counts as poor (None = never resets on
    quality); ``reset_frames``: consecutive poor frames that reset (None = ``length``).
    """

    length: int = 10
    v_min: float = 0.8
    v_max: float = 1.2
    v_step: float | None = None
    contrast_window: int = 10
    frame_period: float | None = None
    max_gap_frames: float | None = None
    reset_quality: float | None = None
    reset_frames: int | None = None

    def __post_init__(self) -> None:
        """Refuse settings that cannot describe a sequence."""
        if int(self.length) != self.length or self.length < 1:
            raise FmapVprError(f'sequence length must be an integer >= 1, got {self.length}')
        if not (0 <= self.v_min <= self.v_max) or not math.isfinite(self.v_max):
            raise FmapVprError(f'sequence velocities need 0 <= v_min <= v_max, got '
                               f'{self.v_min}..{self.v_max}')
        if self.v_step is not None and not self.v_step > 0:
            raise FmapVprError(f'the velocity step must be > 0, got {self.v_step}')
        window = self.contrast_window
        if int(window) != window or window < 0 or window == 1:
            raise FmapVprError(f'the contrast window must be 0 (off) or an integer >= 2, got '
                               f'{window}')
        for name in ('frame_period', 'max_gap_frames'):
            value = getattr(self, name)
            if value is not None and not value > 0:
                raise FmapVprError(f'{name} must be > 0, got {value}')
        if self.reset_frames is not None and self.reset_frames < 1:
            raise FmapVprError(f'reset_frames must be >= 1, got {self.reset_frames}')

    @classmethod
    def from_parameters(cls, values: Mapping[str, Any]) -> SequenceParams | None:
        """Return the settings the recognition node's ``sequence_*`` parameters describe.

        ``values`` maps parameter names to values (missing ones: the node's defaults,
        these class defaults); None for ``sequence_length`` 0 (the single-frame rule).
        0 means "unset" for the optional ones, as the node declares them.
        """
        d = cls()
        length = int(values.get('sequence_length', d.length))
        if length == 0:
            return None
        return cls(length=length, v_min=float(values.get('sequence_v_min', d.v_min)),
                   v_max=float(values.get('sequence_v_max', d.v_max)),
                   v_step=values.get('sequence_v_step') or None,
                   contrast_window=int(values.get('contrast_window', d.contrast_window)),
                   frame_period=values.get('sequence_frame_period') or None,
                   max_gap_frames=values.get('sequence_max_gap_frames') or None,
                   reset_quality=values.get('sequence_reset_quality') or None,
                   reset_frames=values.get('sequence_reset_frames') or None)

    @property
    def gap_frames(self) -> float:
        """Return the stamp gap, in frame periods, beyond which the sequence resets."""
        return float(self.length if self.max_gap_frames is None else self.max_gap_frames)

    @property
    def poor_frames(self) -> int:
        """Return how many consecutive poor frames reset the sequence."""
        return int(self.length if self.reset_frames is None else self.reset_frames)

    def as_dict(self) -> dict[str, Any]:
        """Return the settings as a plain dict (for reports)."""
        return asdict(self)


def parse_velocities(text: str) -> tuple[float, float, float | None]:
    """Parse ``VMIN,VMAX[,STEP]`` into ``(v_min, v_max, v_step or None)``."""
    parts = [p.strip() for p in str(text).split(',')]
    if len(parts) not in (2, 3):
        raise FmapVprError(f'bad velocities {text!r}: use VMIN,VMAX or VMIN,VMAX,STEP')
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise FmapVprError(f'bad velocities {text!r}: values must be numbers') from None
    return values[0], values[1], values[2] if len(values) == 3 else None


# ------------------------------------------------------------------------------------------
# Local contrast normalisation
# ------------------------------------------------------------------------------------------
class LocalContrast:
    """Local contrast normalisation of distance vectors over ``num_references`` references.

    Holds its scratch vectors, so a call allocates nothing of size N_refs when ``out`` is
    given (large temporaries cost more than the arithmetic at 100k references).
    """

    def __init__(self, num_references: int, window: int) -> None:
        """Prepare the window bounds ``j - window//2 .. j + window//2`` (clipped)."""
        n, half = int(num_references), int(window) // 2
        j = np.arange(n)
        self._n, self._half = n, half
        self._lo = np.maximum(j - half, 0)
        self._hi = np.minimum(j + half + 1, n)
        count = (self._hi - self._lo).astype(np.float64)
        self._inv_count = 1.0 / count
        self._inv_dof = np.where(count > 1, 1.0 / np.maximum(count - 1, 1), 0.0)
        self._single = count <= 1  # one-reference windows are flat
        self._x, self._mean, self._s1, self._s2 = (np.empty(n) for _ in range(4))
        self._cumulative = np.zeros(n + 1)
        self._flat = np.empty(n, dtype=bool)

    def _window_sums(self, cumulative: np.ndarray, out: np.ndarray) -> np.ndarray:
        """Write the sum over each reference's window, from a cumulative sum (n + 1,)."""
        n, h = self._n, self._half
        if n < 2 * h + 1:
            np.subtract(cumulative[self._hi], cumulative[self._lo], out=out)
            return out
        np.subtract(cumulative[2 * h + 1:], cumulative[:n - 2 * h], out=out[h:n - h])
        out[:h] = cumulative[h + 1:2 * h + 1]
        np.subtract(cumulative[n], cumulative[n - 2 * h:n - h], out=out[n - h:])
        return out

    def __call__(self, distances: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Return ``(d - local mean) / local std``; 0 where a window is flat.

        Computed in float64; written to ``out`` (any float dtype, N_refs) when given.
        """
        d = np.asarray(distances, dtype=np.float64)
        x, mean, s1, s2, cumulative = self._x, self._mean, self._s1, self._s2, self._cumulative
        np.subtract(d, d.mean(), out=x)  # centring keeps the cumulative sums small
        np.cumsum(x, out=cumulative[1:])
        self._window_sums(cumulative, s1)
        np.multiply(x, x, out=mean)
        np.cumsum(mean, out=cumulative[1:])
        self._window_sums(cumulative, s2)
        np.multiply(s1, self._inv_count, out=mean)
        np.multiply(s1, mean, out=s1)
        np.subtract(s2, s1, out=s2)  # (count - 1) x variance
        # Below the cumulative sums' rounding error a window is flat: z = 0 there.
        flat = np.less_equal(s2, _FLAT_EPS * cumulative[-1], out=self._flat)
        np.logical_or(flat, self._single, out=flat)
        flat = np.flatnonzero(flat)  # few: index them (a masked copy costs a full pass)
        np.multiply(s2, self._inv_dof, out=s2)
        s2[flat] = 1.0
        np.sqrt(s2, out=s2)
        np.subtract(x, mean, out=x)
        out = np.empty(self._n) if out is None else out
        np.divide(x, s2, out=out, casting='same_kind')
        out[flat] = 0.0
        return out


def contrast_normalise(distances: ArrayLike, window: int) -> np.ndarray:
    """Contrast-normalise one distance vector (N_refs,) over references ``j +- window//2``."""
    d = np.asarray(distances, dtype=np.float64).ravel()
    return LocalContrast(d.shape[0], window)(d)


# ------------------------------------------------------------------------------------------
# Trajectories
# ------------------------------------------------------------------------------------------
def frame_offsets(stamps: ArrayLike, period: float | None) -> np.ndarray:
    """Return each buffered frame's offset in frames behind the newest (oldest first).

    ``stamps`` are oldest first. ``round((t_newest - t_k) / period)``, made strictly
    increasing towards the oldest frame; without a period every frame is one frame apart.
    """
    stamps = np.asarray(stamps, dtype=np.float64)
    n = stamps.shape[0]
    nominal = np.arange(n - 1, -1, -1)
    if period is None or n < 2:
        return nominal
    raw = np.floor((stamps[-1] - stamps) / period + 0.5).astype(np.int64)
    excess = np.maximum.accumulate((raw - nominal)[::-1])[::-1]
    return nominal + excess


def velocity_patterns(offsets: ArrayLike, params: SequenceParams) -> np.ndarray:
    """Return the reference offsets (V, n) of every velocity for frame ``offsets`` (n,).

    Row ``i`` holds ``round(v_i * f_k)`` (half up) for the buffered frames, oldest first; the
    newest is always 0. Rows are distinct, lexicographically sorted.
    """
    f = np.asarray(offsets, dtype=np.int64)
    span = int(f[0])
    if span == 0:
        return np.zeros((1, f.shape[0]), dtype=np.int64)
    if params.v_step is None:
        lo = math.ceil(params.v_min * span - _ROUND_EPS)
        hi = math.floor(params.v_max * span + _ROUND_EPS)
        advances = np.arange(lo, hi + 1, dtype=np.int64)
        if advances.size == 0:
            advances = np.array([math.floor((params.v_min + params.v_max) / 2 * span + 0.5)])
        # round(m * f / span) half up, in exact integer arithmetic
        patterns = (2 * advances[:, None] * f[None, :] + span) // (2 * span)
    else:
        steps = math.floor((params.v_max - params.v_min) / params.v_step + _ROUND_EPS)
        v = params.v_min + params.v_step * np.arange(steps + 1)
        patterns = np.floor(v[:, None] * f[None, :] + 0.5 + _ROUND_EPS).astype(np.int64)
    return np.unique(patterns, axis=0)


def line_scores(buffer: np.ndarray, rows: Sequence[int] | np.ndarray,
                patterns: np.ndarray) -> np.ndarray:
    """Return the best line sum per end reference (N_refs,), +inf where no line fits.

    ``buffer`` (slots, N_refs) holds contrast-normalised frames, ``rows`` the slots of the
    frames in order (oldest first, newest last) and ``patterns`` (V, len(rows)) their
    reference offsets per velocity. The sum for end ``j`` is ``sum_k buffer[rows[k],
    j - pattern[k]]``; a line with ``j - pattern[0] < 0`` does not fit.
    """
    n = buffer.shape[1]
    rows = [int(r) for r in rows]
    best = np.full(n, np.inf, dtype=buffer.dtype)
    acc = np.empty(n, dtype=buffer.dtype)
    for pattern in patterns:
        start = int(pattern[0])
        if start >= n:
            continue
        line = acc[start:]
        np.copyto(line, buffer[rows[-1], start:])
        for row, off in zip(rows[:-1], pattern[:-1]):
            line += buffer[row, start - off:n - off]
        np.minimum(best[start:], line, out=best[start:])
    return best


def sequence_candidates(scores: np.ndarray, distances: np.ndarray, window: int,
                        obs_threshold: float = OBS_THRESHOLD, top_k: int = 5,
                        threshold: float | None = None,
                        distinct: int | Distinct | None = None) -> list[PlaceMatch]:
    """Return the ``top_k`` lowest-score references, best first, each with its quality.

    The finite scores are normalised as distances (``normalise_distances``), invalid
    (+inf) ends get the floor score, and each candidate's quality is ``quality_at`` of that
    normalised vector. ``similarity`` is ``1 - distances[j]`` of the current frame (the
    cosine similarity when the distances are cosine distances). Invalid ends are never
    candidates.
    """
    finite = np.isfinite(scores)
    first = int(np.argmax(finite))
    if not finite[first]:
        return []
    o = np.full(scores.shape, FLOOR)
    index = None
    if finite[first:].all():  # the usual shape: lines leave the references at the start
        valid = scores[first:]
        o[first:] = normalise_distances(valid, obs_threshold)
    else:
        index = np.flatnonzero(finite)
        valid = scores[index]
        o[index] = normalise_distances(valid, obs_threshold)
    k = max(1, min(int(top_k), valid.size))
    if distinct is not None:  # distinct places (see fmap_vpr.matching.distinct_top)
        spec = as_distinct(distinct)
        part = distinct_top(-valid, k, spec.take(np.arange(first, scores.shape[0])
                                                 if index is None else index))
        top = part + first if index is None else index[part]
    else:
        part = np.argpartition(valid, k - 1)[:k] if k < valid.size else np.arange(k)
        top = part + first if index is None else index[part]
        top = top[np.lexsort((top, scores[top]))]
    out = []
    for j in top:
        quality = quality_at(o, int(j), window)
        out.append(PlaceMatch(int(j), float(1.0 - distances[j]), quality,
                              threshold is not None and quality <= threshold))
    return out


# ------------------------------------------------------------------------------------------
# Online matcher
# ------------------------------------------------------------------------------------------
@dataclass
class SequenceResult:
    """What :meth:`SequenceMatcher.update` found for one frame.

    ``candidates``: top-K places, best first (``PlaceMatch``, quality as for single frames);
    ``scores`` (N_refs,): the sum of the centred, contrast-normalised distances along the
    best line ending at each reference, divided by ``length`` (lower = better, +inf = no
    line fits); ``frames_used``: frames the
    lines span (``length`` once warmed up); ``span_frames``: the oldest of them, in frames
    behind the current one; ``warming_up``: fewer than ``length`` frames were buffered;
    ``reset``: reason of a reset made while processing this frame, else None.
    """

    candidates: list[PlaceMatch]
    scores: np.ndarray
    frames_used: int
    span_frames: int
    warming_up: bool
    reset: str | None = None

    @property
    def best(self) -> int:
        """Return the best reference index."""
        return self.candidates[0].reference_index

    @property
    def quality(self) -> float:
        """Return the best candidate's quality (smaller = more confident)."""
        return self.candidates[0].quality


class SequenceMatcher:
    """Online sequence matching: one call per frame, bounded memory.

    Memory: a ``length x num_references`` buffer (float32) plus a few N_refs vectors of
    scratch per call, the last 64 stamp differences and at most 64 cached offset patterns.
    Per frame: contrast normalisation O(N_refs), lines O(V x length x N_refs), candidates
    O(N_refs + top_k x window).
    """

    def __init__(self, num_references: int, window: int,
                 params: SequenceParams | None = None,
                 obs_threshold: float = OBS_THRESHOLD, matcher: Matcher | None = None) -> None:
        """Prepare for ``num_references`` references and the quality ``window``.

        ``matcher`` (optional) lets :meth:`match` take descriptors instead of distances.
        """
        self.params = params if params is not None else SequenceParams()
        self.num_references = int(num_references)
        if self.num_references < 1:
            raise FmapVprError(f'need at least one reference, got {num_references}')
        self.window = int(window)
        if self.window < 0:
            raise FmapVprError(f'window must be >= 0, got {window}')
        self.obs_threshold = float(obs_threshold)
        if matcher is not None and len(matcher) != self.num_references:
            raise FmapVprError(f'the matcher has {len(matcher)} references, expected '
                               f'{self.num_references}')
        self._matcher = matcher
        self._contrast = (LocalContrast(self.num_references, self.params.contrast_window)
                          if self.params.contrast_window else None)
        length = self.params.length
        self._buffer = self._new_buffer()
        self._stamps = np.zeros(length)
        self._head = 0  # slot the next frame goes to
        self._count = 0  # frames buffered
        self._last_stamp: float | None = None
        self._diffs: deque[float] = deque(maxlen=PERIOD_HISTORY)
        self._median_diff: float | None = None  # of _diffs: asked several times a frame
        self._poor = 0
        self._patterns: dict[tuple[int, ...], np.ndarray] = {}
        self.resets = dict.fromkeys(RESET_REASONS, 0)

    def _new_buffer(self) -> np.ndarray:
        """Return the frame buffer (``length x N_refs``; subclasses keep other state)."""
        return np.zeros((self.params.length, self.num_references), dtype=BUFFER_DTYPE)

    @classmethod
    def from_matcher(cls, matcher: Matcher, params: SequenceParams | None = None
                     ) -> SequenceMatcher:
        """Wrap a prepared single-frame ``Matcher`` (same references, window, threshold).

        A matcher with an approximate index gets the sparse sequence matcher of
        :mod:`fmap_vpr.sequence_index` (the same API; it never scans every reference).
        """
        if matcher.index is not None and cls is SequenceMatcher:
            from fmap_vpr.sequence_index import IndexedSequenceMatcher

            return IndexedSequenceMatcher(matcher, params)
        return cls(len(matcher), matcher.window, params, matcher.obs_threshold, matcher)

    @property
    def buffered(self) -> int:
        """Return how many frames the buffer holds (at most ``params.length``)."""
        return self._count

    @property
    def reset_count(self) -> int:
        """Return the number of resets so far (all reasons)."""
        return sum(self.resets.values())

    @property
    def frame_period(self) -> float | None:
        """Return the frame period in use: given, else the median stamp difference."""
        if self.params.frame_period is not None:
            return float(self.params.frame_period)
        return self._median_diff

    @property
    def buffer_nbytes(self) -> int:
        """Return the bytes of the frame buffer (fixed at construction)."""
        return int(self._buffer.nbytes)

    def reset(self, reason: str = RESET_EXTERNAL) -> None:
        """Empty the buffer (e.g. after a new feature mask) and count the reset."""
        self._clear(reason, keep_newest=False)

    def match(self, query_descriptor: ArrayLike, stamp: float, top_k: int = 5,
              threshold: float | None = None, distinct: int | Distinct | None = None,
              rows: ArrayLike | None = None) -> SequenceResult:
        """Match one flattened query descriptor through the wrapped ``Matcher``."""
        if self._matcher is None:
            raise FmapVprError('this SequenceMatcher has no Matcher: call update() with '
                               'distances, or build it with SequenceMatcher.from_matcher')
        distances = 1.0 - self._matcher.similarities(query_descriptor).astype(np.float64)
        return self.update(distances, stamp, top_k, threshold, distinct, rows)

    def update(self, distances: ArrayLike, stamp: float, top_k: int = 5,
               threshold: float | None = None, distinct: int | Distinct | None = None,
               rows: ArrayLike | None = None) -> SequenceResult:
        """Add one frame's distances (N_refs,; lower = closer) taken at ``stamp``.

        Returns the frame's candidates (accepted where quality <= ``threshold``; with
        ``distinct``, distinct places: none within that many references of a better one).
        Pass similarities as ``1 - s``. With ``rows`` (reference indices, e.g. those a
        position prior allows) only those ends are candidates: the others count as invalid
        in the quality ratio too, as a restricted single-frame search ignores them. Every
        reference is still buffered, so the sequence is whole when the gate opens.
        """
        d = check_finite(np.asarray(distances, dtype=np.float64).ravel(), 'the distances')
        if d.shape[0] != self.num_references:
            raise FmapVprError(f'got {d.shape[0]} distances, expected {self.num_references}')
        stamp = float(stamp)
        if not math.isfinite(stamp):
            raise FmapVprError(f'the stamp must be finite, got {stamp}')
        reason = self._admit(stamp)
        self._push(d, stamp)
        scores, used, span = self._score()
        gated = scores
        if rows is not None:
            allowed = np.asarray(rows, dtype=np.int64)
            if allowed.size and np.isfinite(scores[allowed]).any():
                gated = np.full_like(scores, np.inf)
                gated[allowed] = scores[allowed]
        candidates = sequence_candidates(gated, d, self.window, self.obs_threshold, top_k,
                                         threshold, distinct)
        warming_up = self._count < self.params.length
        if not warming_up and self._poor_quality(candidates[0].quality):
            self._clear(RESET_POOR_QUALITY, keep_newest=True)
            reason = RESET_POOR_QUALITY
        return SequenceResult(candidates, scores, used, span, warming_up, reason)

    # -------------------------------------------------------------------- internals
    def _admit(self, stamp: float) -> str | None:
        """Check the new stamp against the last one; reset on a long gap or time reversal."""
        last, self._last_stamp = self._last_stamp, stamp
        if last is None:
            return None
        diff = stamp - last
        if diff < 0:
            self._clear(RESET_TIME_BACKWARDS, keep_newest=False)
            return RESET_TIME_BACKWARDS
        period = self.frame_period
        if period is not None and diff > self.params.gap_frames * period:
            self._clear(RESET_GAP, keep_newest=False)
            return RESET_GAP
        if diff > 0:
            self._diffs.append(diff)
            self._median_diff = float(np.median(self._diffs))
        return None

    def _push(self, distances: np.ndarray, stamp: float) -> None:
        """Contrast-normalise (if on) and centre ``distances`` into the next buffer slot."""
        length = self.params.length
        row = self._buffer[self._head]
        if self._contrast is None:
            np.subtract(distances, distances.mean(), out=row, casting='same_kind')
        else:
            self._contrast(distances, out=row)
            row -= row.mean(dtype=np.float64)
        self._stamps[self._head] = stamp
        self._head = (self._head + 1) % length
        self._count = min(self._count + 1, length)

    def _rows(self, count: int) -> np.ndarray:
        """Slots of the newest ``count`` frames, oldest first."""
        return (self._head - count + np.arange(count)) % self.params.length

    def _velocity_patterns(self, offsets: np.ndarray) -> np.ndarray:
        key = tuple(int(f) for f in offsets)
        patterns = self._patterns.get(key)
        if patterns is None:
            if len(self._patterns) >= PATTERN_CACHE:
                self._patterns.clear()
            patterns = self._patterns[key] = velocity_patterns(offsets, self.params)
        return patterns

    def _score(self) -> tuple[np.ndarray, int, int]:
        """Return (line sums / length, frames used, span) for the buffered frames.

        Uses the longest run of newest frames for which some line fits the references.
        """
        rows = self._rows(self._count)
        offsets = frame_offsets(self._stamps[rows], self.frame_period)
        for used in range(self._count, 0, -1):
            patterns = self._velocity_patterns(offsets[-used:])
            if patterns[:, 0].min() < self.num_references:
                sums = line_scores(self._buffer, rows[-used:], patterns)
                np.divide(sums, self.params.length, out=sums)
                return sums, used, int(offsets[-used])
        raise AssertionError('a single frame always fits')  # pragma: no cover

    def _poor_quality(self, quality: float) -> bool:
        """Count consecutive poor frames; True when they call for a reset."""
        limit = self.params.reset_quality
        if limit is None:
            return False
        self._poor = self._poor + 1 if quality > limit else 0
        return self._poor >= self.params.poor_frames

    def _clear(self, reason: str, keep_newest: bool) -> None:
        self._count = min(self._count, 1) if keep_newest else 0
        self._poor = 0
        self.resets[reason] += 1


# ------------------------------------------------------------------------------------------
# Offline
# ------------------------------------------------------------------------------------------
@dataclass
class SequenceRun:
    """A whole query sequence matched offline (one row per query, in order).

    ``scores`` (M, N_refs) as :attr:`SequenceResult.scores`; ``best``, ``quality``,
    ``frames_used`` (M,); ``warming_up`` (M,) bool; ``resets`` (M,) the reset reason of
    each frame ('' = none).
    """

    scores: np.ndarray
    best: np.ndarray
    quality: np.ndarray
    frames_used: np.ndarray
    warming_up: np.ndarray
    resets: np.ndarray

    def reset_counts(self) -> dict[str, Any]:
        """Return how many resets of each reason the run made."""
        return {r: int((self.resets == r).sum()) for r in RESET_REASONS}

    def similarity_matrix(self) -> np.ndarray:
        """Return S (N_refs x M) = -scores.T, higher = more similar (VPR_Tutorial layout).

        Ends without a valid line (+inf score) get the lowest finite value of S, so they
        are never more similar than a valid end (like the soft-only pairs of the standard
        metrics).
        """
        s = -self.scores.T.astype(np.float64)
        finite = np.isfinite(s)
        s[~finite] = s[finite].min() if finite.any() else 0.0
        return s

    def topk(self, k: int) -> np.ndarray:
        """Return (M, k) reference indices per query, lowest score first (ties: lower index)."""
        return np.argsort(self.scores, axis=1, kind='stable')[:, :int(k)]


def match_sequence(distances: ArrayLike, stamps: ArrayLike | None, window: int,
                   params: SequenceParams | None = None,
                   obs_threshold: float = OBS_THRESHOLD) -> SequenceRun:
    """Match a query sequence (M, N_refs distances, in order) as the online matcher would.

    ``stamps`` (M,) are the frames' times or frame numbers (None = 0, 1, 2, ...). Each frame
    goes through one :class:`SequenceMatcher`, so the results equal the online ones exactly.
    """
    d = np.asarray(distances, dtype=np.float64)
    if d.ndim != 2 or d.shape[0] < 1:
        raise FmapVprError(f'distances must be (M >= 1, N_refs), got {d.shape}')
    online = SequenceMatcher(d.shape[1], window, params, obs_threshold)
    return _run_sequence(lambda i, stamp: online.update(d[i], stamp, top_k=1), d.shape,
                         stamps)


def match_sequence_descriptors(matcher: Matcher, queries: ArrayLike,
                               stamps: ArrayLike | None = None,
                               params: SequenceParams | None = None) -> SequenceRun:
    """Match a query sequence of descriptors (M, D) through ``matcher``, as a node would.

    The online matcher of :meth:`SequenceMatcher.from_matcher`: with an approximate index
    the sparse one of :mod:`fmap_vpr.sequence_index` (its ``scores`` are +inf where no end
    was scored), else the exhaustive one (the same results as :func:`match_sequence` of
    the distances).
    """
    q = np.asarray(queries)
    if q.ndim != 2 or q.shape[0] < 1:
        raise FmapVprError(f'queries must be (M >= 1, D), got {q.shape}')
    online = SequenceMatcher.from_matcher(matcher, params)
    return _run_sequence(lambda i, stamp: online.match(q[i], stamp, top_k=1),
                         (q.shape[0], len(matcher)), stamps)


def _run_sequence(step: Callable[[int, float], SequenceResult], shape: tuple[int, int],
                  stamps: ArrayLike | None) -> SequenceRun:
    """Run ``step(i, stamp)`` over the M frames of ``shape`` (M, N_refs); collect a run."""
    m = shape[0]
    stamps = np.arange(m, dtype=np.float64) if stamps is None else np.asarray(stamps, float)
    if stamps.shape != (m,):
        raise FmapVprError(f'{stamps.shape[0]} stamps for {m} frames')
    scores = np.empty(shape, dtype=BUFFER_DTYPE)
    best, used = np.empty(m, dtype=np.int64), np.empty(m, dtype=np.int64)
    quality, warming = np.empty(m), np.empty(m, dtype=bool)
    resets = np.full(m, '', dtype=object)
    for i in range(m):
        res = step(i, stamps[i])
        scores[i], best[i], quality[i] = res.scores, res.best, res.quality
        used[i], warming[i], resets[i] = res.frames_used, res.warming_up, res.reset or ''
    return SequenceRun(scores, best, quality, used, warming, resets)
