"""The method assembled over a reference database: calibration and recognition.

These are the functions that the offline CLI and the ROS nodes share, so both produce the
same masks and the same matches for the same input.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import cast

import numpy as np
from numpy.typing import ArrayLike

from fmap_vpr.acceptance import RULE_SEQUENCE, Acceptance, choose_acceptance
from fmap_vpr.calibration import calibrate
from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.decisions import (
    BY_ON_TRACK,
    BY_SEQUENCE,
    BY_SINGLE,
    DecisionSettings,
    PlaceTrack,
)
from fmap_vpr.errors import DatabaseMismatchError, FmapVprError
from fmap_vpr.index import (
    APPROXIMATE,
    ApproximateIndex,
    IndexParams,
    MaskedRows,
    index_key,
    load_index,
    resolve_kind,
    save_index,
)
from fmap_vpr.mask import FeatureMask
from fmap_vpr.matching import Distinct, Matcher, PlaceMatch, StreamedRows
from fmap_vpr.pooling import flatten_descriptors
from fmap_vpr.positions import metric_positions
from fmap_vpr.rerank import (
    LocalRows,
    RerankingMatcher,
    RerankSettings,
    check_acceptance_scores,
)
from fmap_vpr.sequence import (
    RESET_TIME_BACKWARDS,
    SequenceMatcher,
    SequenceParams,
    SequenceResult,
)
from fmap_vpr.triplets import draw_negatives

MIN_CALIBRATION_PAIRS = 2
#: Accept a match when its quality is at most this (the recognition node's default when a
#: fixed threshold is asked for; see fmap_vpr.decisions for the calibrated one).
DEFAULT_THRESHOLD = 0.1
#: References the sequence rule's best may move beyond the velocity range from one frame to
#: the next and still count as the same place continued.
CONTINUITY_SLACK = 2
#: While a sequence warms up, frames are decided on the partial sequence (at the sequence
#: threshold, with the continuity check) once it holds this many frames; before, on their
#: own at the single-frame threshold. Chosen on the tuning protocols of docs/results.md.
WARM_UP_SEQUENCE_FRAMES = 3
#: Candidates of a database with metric positions lie more than this many metres apart
#: (and more than ``window`` references): a loop or a stop of the reference route is one
#: place, not several hypotheses.
DEFAULT_DISTINCT_M = 20.0


def negative_candidates(db: ReferenceDatabase,
                        frames: Sequence[int] | None) -> np.ndarray | None:
    """Return the DB rows whose frame index lies in ``[first, last]`` (None: every row).

    The reference implementation draws negatives from a fixed section of the reference
    traverse (e.g. Nordland frames 3700..5000).
    """
    if frames is None or len(frames) == 0:
        return None
    if len(frames) != 2 or frames[0] > frames[1]:
        raise FmapVprError(f'negative frames must be [first, last], got {list(frames)}')
    assert db.indices is not None  # filled when the database is made
    rows = np.flatnonzero((db.indices >= frames[0]) & (db.indices <= frames[1]))
    if rows.size == 0:
        raise FmapVprError(f'negative frames {list(frames)}: no DB frame in that range')
    return rows


def calibrate_against_database(query_pooled: ArrayLike, true_indices: ArrayLike,
                               db: ReferenceDatabase, *,
                               seed: int = 0, delta: float = 0.1,
                               delta_mode: str = 'absolute', exclusion: int | None = None,
                               exclusion_m: float | None = None, num_negatives: int = 1,
                               negative_candidates: ArrayLike | None = None,
                               stop_rule: str = 'reference',
                               vote_rule: str = 'max_remaining', vote_fraction: float = 0.66,
                               pair_stamps: Sequence[float] | None = None,
                               hard_negative_offset: int | None = None) -> FeatureMask:
    """Calibrate a mask from query frames (T, C, V) and their true DB references (T,).

    Negatives are drawn (seeded) from the DB outside each true reference's neighbourhood:
    ``exclusion`` reference indices (default: 10% of the DB, at least 1) and, when given and
    the DB has positions, ``exclusion_m`` metres; ``hard_negative_offset`` makes the first
    one a hard negative that many rows away (see :func:`fmap_vpr.triplets.draw_negatives`).
    """
    q = np.asarray(query_pooled, dtype=np.float32)
    true_indices = np.asarray(true_indices, dtype=np.int64)
    if q.ndim != 3 or q.shape[1:] != db.descriptors.shape[1:]:
        raise FmapVprError(f'calibration descriptors {q.shape} do not fit the database '
                           f'(N, {db.num_maps}, {db.values})')
    if q.shape[0] < MIN_CALIBRATION_PAIRS:
        raise FmapVprError(f'too few calibration frames: {q.shape[0]} '
                           f'(need at least {MIN_CALIBRATION_PAIRS})')
    if true_indices.shape != (q.shape[0],):
        raise FmapVprError('need one true reference index per calibration frame')
    if exclusion is None:
        exclusion = max(1, len(db) // 10)
    neg = draw_negatives(true_indices, len(db), exclusion, seed=seed,
                         num_negatives=num_negatives, candidates=negative_candidates,
                         reference_positions=db.positions if db.has_positions else None,
                         exclusion_m=exclusion_m, hard_offset=hard_negative_offset)
    result = calibrate(q, db.descriptors[true_indices], db.descriptors[neg], delta,
                       delta_mode=delta_mode, stop_rule=stop_rule, vote_rule=vote_rule,
                       vote_fraction=vote_fraction)
    params = dict(result.params, seed=int(seed), exclusion=int(exclusion),
                  exclusion_m=exclusion_m, hard_negative_offset=hard_negative_offset,
                  true_indices=[int(i) for i in true_indices],
                  negative_indices=np.asarray(neg).tolist())
    stamps = [] if pair_stamps is None else [float(s) for s in pair_stamps]
    return FeatureMask(db.backbone, db.layer, db.num_maps, result.kept,
                       result.removal_counts, params, stamps,
                       database_fingerprint=db.fingerprint, pooling=db.pooling)


def matching_database(db: ReferenceDatabase, mask: FeatureMask | None) -> ReferenceDatabase:
    """Return the view of ``db`` that ``mask`` matches with; raise if ``db`` cannot serve it.

    A plain mask matches at its own layer (``db`` or one of its other layers); a Filter
    Early, Match Late mask at its extraction layer, whose descriptors must come from the
    network with exactly the mask's maps zeroed (``fmap-vpr build-db --feml-mask``). A mask
    that names another database (fingerprint), or was calibrated on another pooling, is
    refused.
    """
    if mask is None:
        return db
    if mask.backbone != db.backbone:
        raise DatabaseMismatchError(f'mask {mask.label} is for backbone {mask.backbone!r}, the '
                                    f'reference database holds {db.backbone!r}')
    if mask.database_fingerprint and mask.database_fingerprint != db.fingerprint:
        raise DatabaseMismatchError(
            f'mask {mask.label} was calibrated against reference database '
            f'{mask.database_fingerprint}, this one is {db.fingerprint}: calibrate against '
            'this database (or use the database the mask was made for)')
    if mask.pooling != db.pooling:  # which maps change with appearance depends on it
        raise DatabaseMismatchError(
            f'mask {mask.label} was calibrated on {mask.pooling} pooling, the reference '
            f'database holds {db.pooling} descriptors: calibrate with this database')
    if not mask.extraction_layer:
        view = db.for_layer(mask.layer)
        if view.metadata.get('zeroed'):
            raise DatabaseMismatchError(
                f'the reference database was described with maps of '
                f'{view.metadata["zeroed"]["layer"]} zeroed (Filter Early, Match Late); '
                f'mask {mask.label} is a plain mask')
        mask.check_compatible(view.backbone, view.layer, view.num_maps)
        return view
    view = db.for_layer(mask.extraction_layer)
    layer, maps = mask.zeroed_maps()
    if view.metadata.get('zeroed') != {'layer': layer, 'maps': maps}:
        have = view.metadata.get('zeroed')
        have_text = ('the plain network' if not have else
                     f'{len(have["maps"])} maps of {have["layer"]} zeroed')
        raise DatabaseMismatchError(
            f'Filter Early, Match Late mask {mask.label} zeroes {len(maps)} maps of {layer}; '
            f'the references at {view.layer} were described by {have_text}: describe them '
            'with this mask (`fmap-vpr build-db --feml-mask MASK`)')
    return view


def build_matcher(db: ReferenceDatabase, kept: ArrayLike | None, window: int,
                  store: str = 'float32', index: str = 'auto',
                  index_dir: str | os.PathLike[str] | None = None,
                  mask_fingerprint: str | None = None, params: IndexParams | None = None,
                  segments: ArrayLike | None = None,
                  log: Callable[[str], None] | None = None) -> Matcher:
    """Return the matcher of ``db``'s maps ``kept`` (None: all) with the index ``index``.

    With ``index_dir`` an approximate index is loaded from there when one was stored for this
    database, layer and mask (``mask_fingerprint``), else built and stored: its unit
    references stay on disk as float16 rows (the re-rank reads a few per query), so ``store``
    applies to the exact scan only. Without ``index_dir`` it is built in memory.
    ``segments`` labels the references' sessions (:class:`~fmap_vpr.matching.Matcher`).
    """
    maps = db.num_maps if kept is None else int(np.asarray(kept).size)
    dim = maps * db.values
    kind = resolve_kind(index, len(db), dim)
    if kind not in APPROXIMATE or index_dir is None:
        return Matcher(flatten_descriptors(db.descriptors, kept, db.values), window, store=store,
                       segments=segments, index=kind, index_params=params)
    key = index_key(db.fingerprint, mask_fingerprint, db.layer, kind, db.metadata)
    loaded = None
    try:
        loaded = load_index(index_dir, key)
    except FmapVprError as exc:
        if log is not None:
            log(f'rebuilding the index: {exc}')
    if loaded is not None and (len(loaded[0]), loaded[0].dim) != (len(db), dim):
        loaded = None
    if loaded is None:
        if log is not None:
            log(f'building the {kind} index of {len(db)} references in {index_dir}')
        # Block by block: a memory-mapped database's masked references are never all in memory.
        masked = MaskedRows(db.descriptors, kept)
        try:
            loaded = save_index(index_dir, key, masked,
                                build=lambda rows: ApproximateIndex.build(rows, kind, params, log))
        except OSError as exc:  # e.g. a read-only folder: this run builds it in memory
            if log is not None:
                log(f'cannot store the index in {index_dir} ({exc}): building it in memory')
            return Matcher(flatten_descriptors(db.descriptors, kept, db.values), window,
                           store=store, segments=segments, index=kind, index_params=params)
    elif log is not None:
        log(f'{kind} index of {len(db)} references loaded from {Path(index_dir) / key}')
    rows, built = loaded
    return Matcher(rows, window, segments=segments, index=built, index_params=params)


def exact_matcher(db: ReferenceDatabase, kept: ArrayLike | None, window: int) -> Matcher:
    """Return the exact float32 matcher of ``db``'s maps ``kept`` for offline passes.

    The calibration's (acceptance thresholds, self-tuning): in memory as ever for a database
    in memory; for a memory-mapped one streamed block by block from the file
    (:class:`~fmap_vpr.matching.StreamedRows`), with the same similarities and no masked
    copy of the map in memory. Never an approximate index: these passes need every
    similarity.
    """
    if db.memory_mapped:
        return Matcher(StreamedRows(MaskedRows(db.descriptors, kept)), window, index='exact')
    return Matcher(flatten_descriptors(db.descriptors, kept, db.values), window, index='exact')


@dataclass
class Recognition:
    """What :meth:`PlaceRecognizer.recognise_frame` found for one frame.

    ``candidates``: the top-K places, best first; ``sequence``: the sequence matcher's
    result for the frame (warm-up, frames used, reset), None for single-frame matching;
    ``basis``: what the candidates (and their ``accepted``) rest on, ``sequence`` or
    ``single`` (a single frame, also the fallback while a sequence warms up);
    ``decided_by``: which threshold the best was held to under a decision rule
    (``single``, ``sequence`` or ``on_track``, :mod:`fmap_vpr.decisions`; '' without one).
    """

    candidates: list[PlaceMatch]
    sequence: SequenceResult | None = None
    basis: str = 'single'
    decided_by: str = ''


class PlaceRecognizer:
    """Matches pooled query descriptors against a DB, with a swappable feature mask.

    ``db`` may hold several layers: the mask picks the layer matched
    (:func:`matching_database`), and :attr:`layer` / :attr:`zeroed` say which descriptors
    the queries must have (the extractor to use). With ``sequence``, frames are matched as
    a sequence (:class:`~fmap_vpr.sequence.SequenceMatcher`; a new mask starts it again).
    """

    def __init__(self, db: ReferenceDatabase, window: int, mask: FeatureMask | None = None,
                 top_k: int = 5, threshold: float = DEFAULT_THRESHOLD, store: str = 'float32',
                 sequence: SequenceParams | None = None, index: str = 'auto',
                 index_dir: str | os.PathLike[str] | None = None,
                 log: Callable[[str], None] | None = None,
                 decision: DecisionSettings | None = None,
                 distinct_m: float = DEFAULT_DISTINCT_M,
                 rerank: RerankSettings | None = None) -> None:
        """Prepare the matcher for ``db`` with ``mask`` (None = all maps).

        ``store`` is the matcher's reference store (``float32`` or ``float16``); ``index``
        and ``index_dir`` the search of :func:`build_matcher` (``log`` its messages). With
        ``decision`` (:mod:`fmap_vpr.decisions`) :meth:`recognise_frame` accepts by its
        rule and thresholds (``threshold`` is then unused; the ``sequence`` rule needs
        ``sequence``); without it, by ``threshold`` on whatever the frame was matched with.
        ``distinct_m``: candidates also lie more than this many metres apart when the
        database has metric positions (0 = ``window`` references only; :attr:`distinct`).
        ``rerank``: re-rank every frame's single-frame similarities with the database's
        local descriptors (:class:`~fmap_vpr.rerank.RerankingMatcher`; the queries then come
        with theirs, ``local=``); sequences keep the plain similarities (re-ranking lifts
        only a row's shortlist, so a sequence's sum would mix lifted and plain entries).
        Single frames, their decisions and the single-frame fallback see the re-ranked
        similarities. Refused (:class:`DatabaseMismatchError`) when the database stores no
        local descriptors of ``rerank.layer``, with an approximate index, and for masks whose
        acceptance thresholds were calibrated on other scores.
        """
        if decision is not None and decision.rule == RULE_SEQUENCE and sequence is None:
            raise FmapVprError('the sequence decision rule needs sequence settings')
        self.decision = decision
        self.source_db = db
        self.db = db
        self.store = store
        self.index, self.index_dir, self._log = index, index_dir, log
        self.window = int(window)
        self.top_k = int(top_k)
        self.threshold = float(threshold)
        if not distinct_m >= 0:
            raise FmapVprError(f'distinct_m must be >= 0, got {distinct_m}')
        self.distinct_m = float(distinct_m)
        self.sequence_params = sequence
        self.rerank = rerank
        if rerank is not None:
            db.check_local(rerank.layer)
        self.mask: FeatureMask | None = None
        self._matcher: Matcher | RerankingMatcher  # set_mask sets it
        self._base: Matcher  # the plain matcher (sequences); set_mask sets it
        self._sequence: SequenceMatcher | None = None
        self.set_mask(mask)

    @property
    def kept(self) -> np.ndarray:
        """Return the indices of the maps in use (all maps for Filter Early, Match Late)."""
        if self.mask is None or self.mask.extraction_layer:
            return np.arange(self.db.num_maps)
        return self.mask.kept

    @property
    def layer(self) -> str:
        """Return the layer the queries must be described at."""
        return self.db.layer

    @property
    def zeroed(self) -> tuple[str, list[int]] | None:
        """Return ``(filter layer, maps)`` the query network must zero (None: plain)."""
        zeroed = self.db.metadata.get('zeroed')
        return None if not zeroed else (zeroed['layer'], list(zeroed['maps']))

    @property
    def distinct(self) -> Distinct:
        """Return how far apart the candidates lie: ``window`` rows and ``distinct_m`` m."""
        if self.distinct_m > 0 and metric_positions(self.db):
            return Distinct(self.window, self.db.positions, self.distinct_m)
        return Distinct(self.window)

    @property
    def matcher(self) -> Matcher | RerankingMatcher:
        """Return the matcher in use (its ``index_kind`` says how it searches)."""
        return self._matcher

    @property
    def sequence(self) -> SequenceMatcher | None:
        """Return the sequence matcher (None for single-frame matching)."""
        return self._sequence

    def set_mask(self, mask: FeatureMask | None) -> None:
        """Use ``mask`` from now on; if it does not fit, raise and keep the old one."""
        view = matching_database(self.source_db, mask)
        kept = (np.arange(view.num_maps) if mask is None or mask.extraction_layer
                else mask.kept)
        sessions = view.session_ids()
        base = build_matcher(
            view, kept, self.window, self.store, self.index, self.index_dir,
            None if mask is None else mask.fingerprint, segments=sessions, log=self._log)
        matcher: Matcher | RerankingMatcher = base
        problem = check_acceptance_scores(mask, self.rerank)
        if problem:
            raise DatabaseMismatchError(problem)
        if self.rerank is not None:
            if mask is not None and mask.extraction_layer:
                raise DatabaseMismatchError('re-ranking works with plain masks, not Filter '
                                            'Early, Match Late ones')
            assert view.local is not None  # checked when the recogniser was made
            matcher = RerankingMatcher(base, view.local, self.rerank, sessions)
        self.db, self.mask, self._matcher, self._base = view, mask, matcher, base
        # Per frame only a few rows are annotated: not a pass over a large map's references.
        self._sessions = sessions
        self._positions = view.positions if view.has_positions else None
        self._track = PlaceTrack()
        if self.sequence_params is not None:
            self._sequence = SequenceMatcher.from_matcher(base, self.sequence_params)

    def describe_query(self, pooled: ArrayLike, local: ArrayLike | None = None) -> np.ndarray:
        """Flatten one (C, V) pooled query with the current mask.

        Re-ranking: with its local descriptors (H, W, C) after it, one row
        (:meth:`fmap_vpr.rerank.RerankingMatcher.query_row`).
        """
        pooled = np.asarray(pooled)
        if pooled.shape != self.db.descriptors.shape[1:]:
            raise FmapVprError(f'query descriptor {pooled.shape} does not fit the DB '
                               f'({self.db.num_maps}, {self.db.values}) of layer '
                               f'{self.db.layer}')
        flat = flatten_descriptors(pooled, self.kept, self.db.values)
        if self.rerank is None:
            return flat
        assert self.db.local is not None  # checked when the recogniser was made
        if local is None or np.shape(local) != self.db.local.shape[1:]:
            raise FmapVprError(f're-ranking needs the query\'s local descriptors '
                               f'{self.db.local.shape[1:]} of {self.db.local_layer}, got '
                               f'{None if local is None else np.shape(local)}')
        return RerankingMatcher.query_row(flat, local)

    def match(self, pooled: ArrayLike, local: ArrayLike | None = None) -> tuple[int, float]:
        """Return ``(best_index, quality)`` for one pooled query (C, V), single frame."""
        return self._matcher.match(self.describe_query(pooled, local))

    def similarities(self, pooled: ArrayLike, local: ArrayLike | None = None) -> np.ndarray:
        """Return the cosine similarities (N,) of one pooled query (C, V) to every reference.

        With the current mask, re-ranked when re-ranking: what single frames are matched on.
        """
        return self._matcher.similarities(self.describe_query(pooled, local))

    def sequence_row(self, query: np.ndarray) -> np.ndarray:
        """Return the part of a :meth:`describe_query` row that sequence matching takes.

        The flattened global descriptor: sequences match the plain similarities, also when
        single frames are re-ranked (the local descriptors after it are dropped).
        """
        return query if self.rerank is None else query[:self._base.dim]

    def annotate(self, candidates: list[PlaceMatch]) -> list[PlaceMatch]:
        """Return ``candidates`` with their references' stamps, frames and positions.

        Positions only when the DB has them; stamps and frame indices always.
        """
        db, positions, sessions = self.db, self._positions, self._sessions
        assert db.stamps is not None and db.indices is not None  # filled when it is made
        return [replace(c, reference_stamp=float(db.stamps[c.reference_index]),
                        reference_frame=int(db.indices[c.reference_index]),
                        session=int(sessions[c.reference_index]),
                        position=(c.position if positions is None else
                                  cast('tuple[float, float, float]',  # positions are (N, 3)
                                       tuple(float(v) for v in positions[c.reference_index]))))
                for c in candidates]

    def recognise(self, pooled: ArrayLike, rows: ArrayLike | None = None,
                  threshold: float | None = None,
                  local: ArrayLike | None = None) -> list[PlaceMatch]:
        """Return the top-K candidate places of one frame on its own, best first.

        The candidates are distinct places: none lies within ``window`` references (or
        ``distinct_m`` metres, :attr:`distinct`) of a better one (neighbouring frames of
        one place are one hypothesis).

        Single-frame matching (also when a sequence matcher is configured: it is not fed).
        Candidates are annotated (:meth:`annotate`). ``rows`` (sorted reference indices,
        e.g. those near a position prior) restricts the search to them; the window then
        stays within each unbroken stretch of them. ``threshold``: instead of
        :attr:`threshold`. ``local``: the query's local descriptors (re-ranking).
        """
        query = self.describe_query(pooled, local)
        threshold = self.threshold if threshold is None else threshold
        if rows is None:
            return self.annotate(self._matcher.candidates(query, self.top_k, threshold,
                                                          self.distinct))
        rows = np.asarray(rows, dtype=np.int64)
        stretches = np.cumsum(np.concatenate([[0], np.diff(rows) != 1]))
        segments = stretches * (int(self._sessions[-1]) + 2) + self._sessions[rows]
        found = self._matcher.restricted(rows, segments).candidates(
            query, self.top_k, threshold, self.distinct.take(rows))
        return self.annotate([replace(c, reference_index=int(rows[c.reference_index]))
                              for c in found])

    def recognise_frame(self, pooled: ArrayLike, stamp: float,
                        rows: ArrayLike | None = None,
                        local: ArrayLike | None = None) -> Recognition:
        """Match the next frame of the stream, taken at ``stamp`` (seconds).

        Single-frame matching without sequence settings (restricted to ``rows`` if given,
        see :meth:`recognise`); otherwise the frame is added to the sequence and the
        candidates come from sequence matching (ends restricted to ``rows`` if given; every
        reference stays in the sequence). With ``decision`` settings the rule decides
        (:mod:`fmap_vpr.decisions`; ``rows`` restricts its single-frame and sequence
        decisions alike). ``local``: the frame's local descriptors (re-ranking).
        """
        if self.decision is not None:
            return self._decide(pooled, stamp, rows, local)
        if self._sequence is None:
            return Recognition(self.recognise(pooled, rows, local=local))
        result = self._sequence.match(self.sequence_row(self.describe_query(pooled, local)),
                                      stamp, self.top_k, self.threshold, self.distinct, rows)
        return Recognition(self.annotate(result.candidates), result)

    def restart(self) -> None:
        """Start the sequence again (a fresh stream); nothing to do for single frames."""
        self._track = PlaceTrack()
        if self.sequence_params is not None:
            self._sequence = SequenceMatcher.from_matcher(self._base, self.sequence_params)

    def _decide(self, pooled: ArrayLike, stamp: float,
                rows: ArrayLike | None = None, local: ArrayLike | None = None) -> Recognition:
        """One frame under the decision rule (see :mod:`fmap_vpr.decisions`)."""
        rule = self.decision
        assert rule is not None  # recognise_frame decides only with decision settings
        if rule.rule != RULE_SEQUENCE:
            return Recognition(self.recognise(pooled, rows, rule.single_threshold, local),
                               decided_by=BY_SINGLE)
        assert self._sequence is not None  # the sequence rule has sequence settings
        result = self._sequence.match(self.sequence_row(self.describe_query(pooled, local)),
                                      stamp, self.top_k, rule.sequence_threshold,
                                      self.distinct, rows)
        track = self._track
        if result.reset == RESET_TIME_BACKWARDS:  # a new stream: the old track says nothing
            track.place = None
        previous, track.previous = track.previous, (result.best, stamp)
        if result.warming_up and result.frames_used < WARM_UP_SEQUENCE_FRAMES:
            single = self.recognise(pooled, rows, rule.single_threshold, local)
            if single[0].accepted:  # it passed the single-frame threshold: no claim to hold
                track.accept(single[0].reference_index, stamp)
            return Recognition(single, result, 'single', BY_SINGLE)
        candidates = result.candidates
        best = result.best
        assert self.sequence_params is not None  # the sequence rule has sequence settings
        period = self._sequence.frame_period
        on_track = track.admits(best, stamp, period, self.sequence_params.v_max)
        decided_by = BY_SEQUENCE
        if on_track and track.place is not None and not result.warming_up:
            # a full sequence on the track of an accepted place: its own calibrated threshold
            loose = rule.on_track_threshold(track.frames_since(stamp, period))
            if loose > rule.sequence_threshold:
                decided_by = BY_ON_TRACK
                top = candidates[0]
                candidates = [replace(top, accepted=top.quality <= loose), *candidates[1:]]
        accepted = candidates[0].accepted and self._continues(previous, best, stamp)
        decided = track.decide(accepted, best, stamp, on_track,
                               lambda: self._single_agrees(pooled, rows, best, local))
        if not decided:
            candidates = [replace(c, accepted=False) for c in candidates]
        return Recognition(self.annotate(candidates), result, 'sequence', decided_by)

    def _single_agrees(self, pooled: ArrayLike, rows: ArrayLike | None, best: int,
                       local: ArrayLike | None = None) -> bool:
        """Return True when the frame on its own accepts a place within ``window`` of ``best``."""
        assert self.decision is not None
        top = self.recognise(pooled, rows, self.decision.single_threshold, local)[0]
        return top.accepted and abs(top.reference_index - best) <= self.window

    def _continues(self, previous: tuple[int, float] | None, best: int, stamp: float) -> bool:
        """Return True when ``best`` continues the previous frame's best along the route.

        The advance must lie in the velocity range over the frames between them, within
        :data:`CONTINUITY_SLACK` references: a sequence that just changed its mind (a jump)
        is not accepted until it holds for a frame.
        """
        if previous is None:
            return False
        # only the sequence rule asks, and it has sequence settings
        assert self.sequence_params is not None and self._sequence is not None
        params, period = self.sequence_params, self._sequence.frame_period
        frames = 1.0 if not period else max(1.0, round((stamp - previous[1]) / period))
        advance = best - previous[0]
        return (math.floor(params.v_min * frames) - CONTINUITY_SLACK <= advance
                <= math.ceil(params.v_max * frames) + CONTINUITY_SLACK)


def attach_acceptance(mask: FeatureMask, db: ReferenceDatabase, query_pooled: ArrayLike,
                      true_indices: ArrayLike, *, window: int, tolerance: int,
                      exclusion: int | None = None, target_precision: float = 0.99,
                      sequence: SequenceParams | None = SequenceParams(),
                      rerank: RerankSettings | None = None,
                      query_local: ArrayLike | None = None) -> Acceptance:
    """Choose the acceptance thresholds of ``mask`` and record them in its params.

    ``query_pooled`` (T, C, 5) are the calibration frames, ``true_indices`` (T,) their true
    DB rows; ``tolerance`` (rows): a match this close to the true row is right;
    ``exclusion``: an impostor's removed neighbourhood (default the window). See
    :mod:`fmap_vpr.acceptance`. With ``rerank`` the single-frame qualities are those of the
    re-ranked similarities (:class:`~fmap_vpr.rerank.RerankingMatcher`) and the sequence
    qualities those of the plain ones: what a recogniser with the same settings
    thresholds for each rule (:class:`PlaceRecognizer`). ``query_local`` (T, H, W, C) are
    the frames' local descriptors, the database's come from ``db``; the record names the
    settings.
    Returns the choice (also ``mask.params['acceptance']``).
    """
    view = matching_database(db, mask)
    kept = np.arange(view.num_maps) if mask.extraction_layer else mask.kept
    # Block by block: the references of a memory-mapped map are read as the passes need them.
    references: np.ndarray | MaskedRows = MaskedRows(view.descriptors, kept)
    base = exact_matcher(view, kept, window)
    matcher: Matcher | RerankingMatcher = base
    queries = flatten_descriptors(np.asarray(query_pooled, dtype=np.float32), kept,
                                  view.values)
    plain: tuple[Matcher, MaskedRows | np.ndarray, np.ndarray] | None = None
    if rerank is not None:
        plain = (base, references, queries)
        view.check_local(rerank.layer)
        assert view.local is not None  # just checked
        query_local = None if query_local is None else np.asarray(query_local)
        if query_local is None or len(query_local) != len(queries):
            raise FmapVprError('re-ranked acceptance needs the local descriptors of every '
                               'calibration frame')
        matcher = RerankingMatcher(base, view.local, rerank)
        references = cast(np.ndarray, LocalRows(references, view.local))
        queries = RerankingMatcher.reference_rows(queries, query_local)
    acceptance = choose_acceptance(cast(Matcher, matcher), references, queries, true_indices,
                                   tolerance=tolerance,
                                   exclusion=window if exclusion is None else exclusion,
                                   target_precision=target_precision, sequence=sequence,
                                   sequence_scores=plain)
    mask.params['acceptance'] = acceptance.to_dict()
    if rerank is not None:
        mask.params['acceptance']['rerank'] = rerank.as_dict()
    return acceptance


def mask_acceptance(mask: FeatureMask | None) -> Acceptance | None:
    """Return the acceptance record of ``mask`` (None: no mask, or calibrated without one)."""
    return None if mask is None else Acceptance.from_dict(mask.params.get('acceptance'))
