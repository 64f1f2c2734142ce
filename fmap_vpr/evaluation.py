"""Offline evaluation: calibrate on some query frames, match the test frames, score both.

Shared by ``fmap-vpr evaluate`` and the replay experiment's offline comparison. With
``sequence`` (:class:`~fmap_vpr.sequence.SequenceParams`) the test frames are also matched
as a sequence (:func:`~fmap_vpr.sequence.match_sequence`, stamps = query frame numbers) and
scored with both metric families, baseline and filtered.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from fmap_vpr.acceptance import RULE_SEQUENCE, RULE_SINGLE, ground_truth_reach
from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.decisions import DecisionSettings, run_decisions
from fmap_vpr.errors import FmapVprError
from fmap_vpr.groundtruth import GroundTruth
from fmap_vpr.index import resolve_kind
from fmap_vpr.mask import FeatureMask
from fmap_vpr.matching import Matcher, normalise_distances, quality_at, topk_rows
from fmap_vpr.methods import CalibrationPairs, MethodSettings, calibrate_paper
from fmap_vpr.metrics import PRCurve, pr_curve, standard_figures, summarise
from fmap_vpr.pipeline import (
    DEFAULT_THRESHOLD,
    MIN_CALIBRATION_PAIRS,
    PlaceRecognizer,
    attach_acceptance,
    mask_acceptance,
)
from fmap_vpr.pooling import flatten_descriptors
from fmap_vpr.rerank import RerankingMatcher, RerankSettings
from fmap_vpr.sequence import (
    SequenceParams,
    SequenceRun,
    match_sequence,
    match_sequence_descriptors,
)
from fmap_vpr.triplets import TrueReferences

#: Figures of a run that go into the report.
REPORT_KEYS = ('max_f1', 'auc_pr', 'recall_at_1', 'recall_at_5', 'recall_at_10',
               'recall_at_100p', 'max_f1_reference_thresholds', 'standard')


def parse_slice(text: str) -> slice:
    """Parse ``A:B[:S]`` (Python slice syntax, parts optional) into a slice."""
    parts = str(text).split(':')
    if len(parts) not in (2, 3):
        raise FmapVprError(f'bad slice {text!r}: use A:B or A:B:S')
    try:
        values = [int(p) if p.strip() else None for p in parts]
    except ValueError:
        raise FmapVprError(f'bad slice {text!r}: parts must be integers') from None
    if len(values) == 3 and values[2] == 0:
        raise FmapVprError(f'bad slice {text!r}: step must not be 0')
    return slice(*values)


@dataclass
class RunScores:
    """Matches and figures of one configuration (baseline or filtered)."""

    best: np.ndarray
    quality: np.ndarray
    topk: np.ndarray
    figures: dict[str, Any]
    curve: PRCurve
    match_ms: float
    sequence: SequenceRun | None = None
    #: S, references x queries (higher = more similar): what the standard metrics score.
    similarity: np.ndarray | None = None


@dataclass
class EvaluationResult:
    """Everything ``evaluate_descriptors`` measured (``*_sequence`` with ``sequence``)."""

    report: dict[str, Any]
    mask: FeatureMask
    baseline: RunScores
    filtered: RunScores
    test_indices: np.ndarray
    extra: dict[str, Any] = field(default_factory=dict)
    baseline_sequence: RunScores | None = None
    filtered_sequence: RunScores | None = None
    reranked: RunScores | None = None
    reranked_sequence: RunScores | None = None


@dataclass(frozen=True)
class Reranking:
    """Re-ranking in an evaluation: the settings, the references' and queries' local ones.

    ``reference`` (N, H, W, C) and ``query`` (M, H, W, C) local descriptors, as
    :func:`score_queries` takes them (the queries it matches, in their order).
    """

    settings: RerankSettings
    reference: np.ndarray
    query: np.ndarray


def score_queries(ref_pooled: ArrayLike, query_pooled: ArrayLike, gt_rows: ArrayLike,
                  kept: ArrayLike | None, window: int,
                  soft_rows: ArrayLike | None = None, sequence: SequenceParams | None = None,
                  stamps: ArrayLike | None = None,
                  standard_rows: ArrayLike | None = None,
                  segments: ArrayLike | None = None, index: str = 'exact',
                  rerank: Reranking | None = None) -> RunScores:
    """Match every query with maps ``kept`` and return the matches and the figures.

    ``gt_rows`` (M, N) is the hard ground truth of the queries, ``soft_rows`` the soft one
    (default: the hard one). The figures are the paper's protocol, plus under ``standard``
    the field's metrics on the similarity matrix (:func:`fmap_vpr.metrics.standard_figures`),
    whose hard ground truth is ``standard_rows`` when given (e.g. the exact frame, as
    VPR_Tutorial, beside a tolerance for the paper's figures; one similarity matrix) and
    whose soft one is ``soft_rows``: R@K in VPR_Tutorial's convention (soft-only pairs set
    to min(S)), beside the strict R@1 (``recall_at_1_strict``).

    With ``sequence`` the queries are one sequence in this order, taken at ``stamps`` (M,;
    default 0, 1, 2, ...): best, quality and top-k come from sequence matching, and the
    standard metrics use S = -(sequence scores), references x queries (higher = more
    similar; ends without a valid line get the lowest finite value). ``match_ms`` then
    includes the single-frame similarities. ``segments`` labels the references' sessions
    (the window stays within one, as in the node).

    ``index`` is the matcher's search (:class:`~fmap_vpr.matching.Matcher`): with an
    approximate one the best references and qualities are the index's (single frames, or
    the sparse sequence matching of :mod:`fmap_vpr.sequence_index`); the standard metrics
    and the top-k still come from the exact similarity matrix (sequence scores).

    With ``rerank`` every similarity is the re-ranked one of
    :class:`~fmap_vpr.rerank.RerankingMatcher` (what a recogniser that re-ranks matches
    with), for single frames and sequences alike (exact search only).
    """
    values = np.shape(ref_pooled)[-1]  # V of the pooling (5: the paper's)
    base = Matcher(flatten_descriptors(ref_pooled, kept, values), window, segments=segments,
                   index=index)
    matcher: Matcher | RerankingMatcher = base
    queries = flatten_descriptors(query_pooled, kept, values)
    if rerank is not None:
        matcher = RerankingMatcher(base, rerank.reference, rerank.settings, segments)
        queries = RerankingMatcher.reference_rows(queries, rerank.query)
    run = None
    t0 = time.perf_counter()
    if sequence is None:
        if matcher.index is not None:
            best, quality = matcher.match_batch(queries)
            match_ms = (time.perf_counter() - t0) * 1e3 / max(1, len(queries))
            sims = matcher.batch_similarities(queries)[1]
        else:
            units, sims = matcher.batch_similarities(queries)
            best, quality = matcher.match_similarities(units, sims)
            match_ms = (time.perf_counter() - t0) * 1e3 / max(1, len(queries))
        topk = topk_rows(sims, 10)
        similarity = sims.T
    else:
        if isinstance(matcher, Matcher) and matcher.index is not None:  # the node's sparse one
            indexed = match_sequence_descriptors(matcher, queries, stamps, sequence)
            match_ms = (time.perf_counter() - t0) * 1e3 / max(1, len(queries))
        _, sims = matcher.batch_similarities(queries)
        distances = 1.0 - sims.astype(np.float64)
        run = match_sequence(distances, stamps, window, sequence, matcher.obs_threshold)
        if matcher.index is None:
            match_ms = (time.perf_counter() - t0) * 1e3 / max(1, len(queries))
        best, quality, topk = run.best, run.quality, run.topk(10)
        similarity = run.similarity_matrix()
        if matcher.index is not None:
            best, quality = indexed.best, indexed.quality
            run = replace(run, best=best, quality=quality, warming_up=indexed.warming_up,
                          resets=indexed.resets, frames_used=indexed.frames_used)
    gt_rows = np.asarray(gt_rows, dtype=bool)
    correct = gt_rows[np.arange(best.size), best]
    curve = pr_curve(quality, correct, gt_rows.any(axis=1))
    figures = summarise(quality, best, gt_rows, topk)
    soft = None if soft_rows is None else np.asarray(soft_rows, dtype=bool).T
    hard = gt_rows if standard_rows is None else np.asarray(standard_rows, dtype=bool)
    figures['standard'] = standard_figures(similarity, hard.T, soft)
    return RunScores(best, quality, topk, figures, curve, match_ms, run, similarity)


def score_similarities(similarities: ArrayLike, gt_rows: ArrayLike, window: int,
                       soft_rows: ArrayLike | None = None,
                       standard_rows: ArrayLike | None = None) -> RunScores:
    """:func:`score_queries` of a given (M, N) similarity matrix (e.g. re-ranked).

    Best = the highest similarity of each row, quality = the paper's ratio of the row's
    normalised scores (:func:`~fmap_vpr.matching.normalise_distances` of 1 - S); figures
    as :func:`score_queries`.
    """
    sims = np.asarray(similarities, dtype=np.float64)
    gt_rows = np.asarray(gt_rows, dtype=bool)
    if sims.shape != gt_rows.shape:
        raise FmapVprError(f'similarities {sims.shape} and ground truth {gt_rows.shape} '
                           'must have the same shape')
    best = np.argmax(sims, axis=1)
    quality = np.array([quality_at(normalise_distances(1.0 - row), int(b), window)
                        for row, b in zip(sims, best, strict=True)])
    correct = gt_rows[np.arange(best.size), best]
    curve = pr_curve(quality, correct, gt_rows.any(axis=1))
    topk = topk_rows(sims, 10)
    figures = summarise(quality, best, gt_rows, topk)
    soft = None if soft_rows is None else np.asarray(soft_rows, dtype=bool).T
    hard = gt_rows if standard_rows is None else np.asarray(standard_rows, dtype=bool)
    figures['standard'] = standard_figures(sims.T, hard.T, soft)
    return RunScores(best, quality, topk, figures, curve, 0.0, None, sims.T)


def sequence_report(params: SequenceParams, base: RunScores, filt: RunScores) -> dict[str, Any]:
    """Return the report block of sequence matching: settings, figures, warm-up, resets."""
    if base.sequence is None or filt.sequence is None:
        raise FmapVprError('a sequence report needs the sequence runs of both configurations')
    return {
        'params': params.as_dict(),
        'baseline': {k: base.figures[k] for k in REPORT_KEYS},
        'filtered': {k: filt.figures[k] for k in REPORT_KEYS},
        'warmup_queries': int(base.sequence.warming_up.sum()),
        'resets': {'baseline': base.sequence.reset_counts(),
                   'filtered': filt.sequence.reset_counts()},
        'timing_ms': {'match_per_query_baseline': base.match_ms,
                      'match_per_query_filtered': filt.match_ms},
    }


def select_calibration_pairs(calibration_indices: ArrayLike, found: TrueReferences,
                             tolerance: float | None
                             ) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Keep the calibration frames whose true reference is within ``tolerance``.

    A frame without a true reference, or whose nearest reference is farther than the
    ground-truth tolerance, would teach the calibration a wrong "same place": it is
    rejected and counted. Returns the kept frames, their references and the counts.
    """
    frames = np.asarray(calibration_indices, dtype=np.int64)
    found_any = found.within(None)
    ok = found.within(tolerance)
    counts = {'requested': int(frames.size), 'used': int(ok.sum()),
              'rejected_without_true_reference': int((~found_any).sum()),
              'rejected_beyond_tolerance': int((found_any & ~ok).sum())}
    if ok.sum() < MIN_CALIBRATION_PAIRS:
        raise FmapVprError(f'only {int(ok.sum())} of {frames.size} calibration frames have a '
                           f'true reference within the tolerance ({counts}); need at least '
                           f'{MIN_CALIBRATION_PAIRS}')
    return frames[ok], found.indices[ok], counts


def evaluate_descriptors(db: ReferenceDatabase, query_pooled: ArrayLike, gt: GroundTruth,
                         calibration_indices: ArrayLike, test_indices: ArrayLike,
                         calibration_references: ArrayLike | TrueReferences, *,
                         window: int, delta: float = 0.1, delta_mode: str = 'absolute',
                         seed: int = 0, exclusion: int | None = None,
                         exclusion_m: float | None = None, num_negatives: int = 1,
                         stop_rule: str = 'reference', vote_rule: str = 'max_remaining',
                         vote_fraction: float = 0.66, pair_tolerance: float | None = None,
                         soft_gt: GroundTruth | None = None, allow_overlap: bool = False,
                         mask: FeatureMask | None = None,
                         sequence: SequenceParams | None = None,
                         index: str = 'exact',
                         target_precision: float | None = None,
                         fixed_threshold: float | None = None,
                         rerank: RerankSettings | None = None,
                         query_local: ArrayLike | None = None) -> EvaluationResult:
    """Calibrate on ``calibration_indices`` queries, evaluate baseline vs filtered on the rest.

    ``query_pooled`` (Q, C, V); ``gt`` has shape (Q, len(db)); ``calibration_references``
    are the true DB rows of the calibration queries, or a
    :class:`~fmap_vpr.triplets.TrueReferences` whose pairs farther than ``pair_tolerance``
    are rejected (counted in the report). ``soft_gt`` is the soft ground truth of the
    standard metrics (default: ``gt``). Calibration and test frames must not overlap unless
    ``allow_overlap``. With ``mask`` (made from the same calibration frames, e.g. by
    :func:`fmap_vpr.autotune.choose_calibration`) no calibration runs here. With
    ``sequence``, the test frames are also matched as one sequence (stamps = their query
    frame numbers, so a strided test slice has a period of its stride) and the report gets
    a ``sequence`` block (docs/usage.md, "Sequence matching offline"). ``index``: the
    single-frame search (:func:`score_queries`; ``report['index']`` says which was used). With
    ``target_precision`` the calibration also chooses the acceptance thresholds
    (:mod:`fmap_vpr.acceptance`, recorded in the mask) and the report gets ``decisions``
    (:func:`decision_entries`); ``fixed_threshold`` adds entries at that fixed threshold.
    With ``rerank`` (``db`` stores the local descriptors, ``query_local`` (Q, H, W, C) are
    the queries') the filtered match is also scored re-ranked (``report['reranked']``, and
    ``report['sequence']['reranked']``), and the acceptance thresholds and the decisions
    are those of a recogniser that re-ranks (what a node with ``rerank`` does).
    """
    query_pooled = np.asarray(query_pooled, dtype=np.float32)
    calibration_indices = np.asarray(calibration_indices, dtype=np.int64)
    test_indices = np.asarray(test_indices, dtype=np.int64)
    if gt.shape != (query_pooled.shape[0], len(db)):
        raise FmapVprError(f'ground truth is {gt.shape}, expected '
                           f'({query_pooled.shape[0]}, {len(db)})')
    if soft_gt is not None and soft_gt.shape != gt.shape:
        raise FmapVprError(f'soft ground truth is {soft_gt.shape}, expected {gt.shape}')
    if test_indices.size == 0:
        raise FmapVprError('the test selection holds no query frame')
    overlap = np.intersect1d(calibration_indices, test_indices)
    if overlap.size and not allow_overlap:
        raise FmapVprError(f'{overlap.size} calibration frames are also test frames (first: '
                           f'{overlap[0]}): the figures would be measured on what the mask '
                           'was tuned on. Choose disjoint ranges, or allow the overlap '
                           '(--allow-overlap)')
    if isinstance(calibration_references, TrueReferences):
        calibration_indices, calibration_references, pairs = select_calibration_pairs(
            calibration_indices, calibration_references, pair_tolerance)
    else:
        calibration_references = np.asarray(calibration_references, dtype=np.int64)
        pairs = {'requested': int(calibration_indices.size),
                 'used': int(calibration_indices.size)}
    t0 = time.perf_counter()
    if mask is None:
        settings = MethodSettings('paper', delta, delta_mode, stop_rule, vote_rule,
                                  vote_fraction, seed, exclusion, exclusion_m, num_negatives)
        calibration = CalibrationPairs({db.layer: query_pooled[calibration_indices]},
                                       calibration_references)
        mask = calibrate_paper(calibration, db, settings).mask
    calib_ms = (time.perf_counter() - t0) * 1e3
    rows = gt.matrix[test_indices]
    soft = None if soft_gt is None else soft_gt.matrix[test_indices]
    base = score_queries(db.descriptors, query_pooled[test_indices], rows, None, window, soft,
                         index=index)
    filt = score_queries(db.descriptors, query_pooled[test_indices], rows, mask.kept, window,
                         soft, index=index)
    report = _report(db, mask, base, filt, test_indices, calibration_indices, pairs, calib_ms)
    report['index'] = resolve_kind(index, len(db), mask.kept.size * db.values)
    result = EvaluationResult(report, mask, base, filt, test_indices)
    local = None
    if rerank is not None:
        db.check_local(rerank.layer)
        assert db.local is not None  # just checked
        local = np.asarray(query_local)
        if local.shape[1:] != db.local.shape[1:] or len(local) != len(query_pooled):
            raise FmapVprError(f'query local descriptors {local.shape} for {len(query_pooled)} '
                               f'queries and references {db.local.shape}')
        t0 = time.perf_counter()
        result.reranked = score_queries(db.descriptors, query_pooled[test_indices], rows,
                                        mask.kept, window, soft,
                                        rerank=Reranking(rerank, db.local, local[test_indices]))
        report['reranked'] = dict(
            {k: result.reranked.figures[k] for k in REPORT_KEYS}, **rerank.as_dict(),
            ms_per_query=(time.perf_counter() - t0) * 1e3 / max(1, test_indices.size),
            bytes_per_place=int(db.local[0].nbytes))
    if target_precision is not None and not mask.extraction_layer:
        tolerance = ground_truth_reach(gt.matrix[calibration_indices],
                                       calibration_references)
        acceptance = attach_acceptance(
            mask, db, query_pooled[calibration_indices], calibration_references,
            window=window, tolerance=tolerance,
            exclusion=max(window, exclusion or 0, tolerance),
            target_precision=target_precision, rerank=rerank,
            query_local=None if local is None else local[calibration_indices])
        report['acceptance'] = mask.params['acceptance']
        report['acceptance_summary'] = acceptance.summary()
        report['decisions'] = decision_entries(db, mask, query_pooled, test_indices,
                                               gt.matrix, window, fixed_threshold,
                                               rerank=rerank, query_local=local)
    if sequence is not None:
        add_sequence_scores(result, db, query_pooled, db, query_pooled, mask.kept, rows,
                            window, soft, sequence)
        if rerank is not None:
            assert db.local is not None and local is not None  # checked above
            result.reranked_sequence = score_queries(
                db.descriptors, query_pooled[test_indices], rows, mask.kept, window, soft,
                sequence, test_indices, rerank=Reranking(rerank, db.local, local[test_indices]))
            report['sequence']['reranked'] = {k: result.reranked_sequence.figures[k]
                                              for k in REPORT_KEYS}
    return result


#: Decision entries of a report: name, rule, whether the nodes' defaults do it.
DECISION_RULES = (('sequence, calibrated', RULE_SEQUENCE, True),
                  ('single frame, calibrated', RULE_SINGLE, False))


def decision_entries(db: ReferenceDatabase, mask: FeatureMask, query_pooled: np.ndarray,
                     test_indices: np.ndarray, gt_matrix: np.ndarray, window: int,
                     fixed_threshold: float | None = None,
                     sequence: SequenceParams | None = None,
                     rerank: RerankSettings | None = None,
                     query_local: np.ndarray | None = None) -> list[dict[str, Any]]:
    """Return the report's ``decisions``: each rule run as the recognition node runs it.

    Every entry feeds the test queries in order (stamps = query frame numbers) through
    :meth:`fmap_vpr.pipeline.PlaceRecognizer.recognise_frame` with the node's decision
    settings; precision is judged on the hard ground truth. ``default: true`` marks what
    the nodes do with default parameters. With ``rerank`` the recogniser re-ranks
    (``query_local`` (Q, H, W, C): the queries' local descriptors).
    """
    sequence = SequenceParams() if sequence is None else sequence
    acceptance = mask_acceptance(mask)
    runs = [(name, DecisionSettings.resolve(rule, acceptance), default)
            for name, rule, default in DECISION_RULES]
    if acceptance is not None and acceptance.on_track is not None:
        # the default rule without its on-track thresholds: what they add
        plain = replace(runs[0][1], on_track=())
        runs.append((f'{runs[0][0]}, no on-track threshold', plain, False))
    # the fixed threshold the nodes used before the calibration chose one, and the user's
    fixed = [DEFAULT_THRESHOLD] + ([] if fixed_threshold is None else [fixed_threshold])
    for t in dict.fromkeys(fixed):
        runs.append((f'single frame, fixed {t:g}',
                     DecisionSettings.resolve(RULE_SINGLE, None, t), False))
        runs.append((f'sequence, fixed {t:g}',
                     DecisionSettings.resolve(RULE_SEQUENCE, None, t), False))
    queries = query_pooled[test_indices]
    assert db.indices is not None  # filled when the database is made
    entries = []
    for name, settings, default in runs:
        recognizer = PlaceRecognizer(db, window, mask=mask, top_k=1, sequence=sequence,
                                     decision=settings, rerank=rerank)
        run = run_decisions(recognizer, queries, test_indices.astype(np.float64),
                            None if query_local is None else query_local[test_indices])
        right = gt_matrix[test_indices, run.best]
        entries.append({'name': name, 'default': default, 'rule': settings.rule,
                        'threshold': settings.threshold,
                        'single_threshold': settings.single_threshold,
                        'on_track_thresholds': list(settings.on_track),
                        'threshold_source': settings.source, **run.summary(right),
                        'accepted_on_track': run.on_track_fraction(),
                        'per_query': {
                            'query_index': [int(i) for i in test_indices],
                            'best_reference': [int(db.indices[b]) for b in run.best],
                            'quality': [float(q) for q in run.quality],
                            'accepted': [bool(a) for a in run.accepted],
                            'basis': run.basis, 'decided_by': run.decided_by}})
    return entries


def add_sequence_scores(result: EvaluationResult, base_db: ReferenceDatabase,
                        base_queries: np.ndarray, filt_db: ReferenceDatabase,
                        filt_queries: np.ndarray,
                        filt_kept: np.ndarray | None, rows: np.ndarray, window: int,
                        soft: np.ndarray | None, sequence: SequenceParams) -> None:
    """Match the test frames of ``result`` as one sequence, baseline and filtered.

    The baseline uses every map of ``base_db``, the filtered run the maps ``filt_kept``
    (None: all) of ``filt_db``; the report gets a ``sequence`` block.
    """
    test = result.test_indices
    result.baseline_sequence = score_queries(base_db.descriptors, base_queries[test], rows,
                                             None, window, soft, sequence, test)
    result.filtered_sequence = score_queries(filt_db.descriptors, filt_queries[test], rows,
                                             filt_kept, window, soft, sequence, test)
    result.report['sequence'] = sequence_report(sequence, result.baseline_sequence,
                                                result.filtered_sequence)


def _report(db: ReferenceDatabase, mask: FeatureMask, base: RunScores, filt: RunScores,
            test_indices: np.ndarray, calibration_indices: np.ndarray, pairs: dict[str, Any],
            calib_ms: float) -> dict[str, Any]:
    """Return the JSON report of an evaluation (both runs, the mask, the timing)."""
    return {
        'backbone': db.backbone,
        'layer': db.layer,
        'maps_total': mask.num_maps,
        'maps_kept': int(mask.kept.size),
        'maps_kept_percent': 100.0 * mask.kept.size / mask.num_maps,
        'num_references': len(db),
        'num_test_queries': int(test_indices.size),
        'num_calibration_frames': int(calibration_indices.size),
        'calibration_pairs': pairs,
        'calibration': {k: v for k, v in mask.params.items()
                        if k not in ('true_indices', 'negative_indices')},
        'baseline': {k: base.figures[k] for k in REPORT_KEYS},
        'filtered': {k: filt.figures[k] for k in REPORT_KEYS},
        'timing_ms': {'calibration': calib_ms, 'match_per_query_baseline': base.match_ms,
                      'match_per_query_filtered': filt.match_ms},
    }


def evaluate_feml(plain_db: ReferenceDatabase, plain_queries: ArrayLike,
                  zeroed_db: ReferenceDatabase, zeroed_queries: ArrayLike, gt: GroundTruth,
                  calibration_indices: ArrayLike, test_indices: ArrayLike, mask: FeatureMask,
                  *, window: int, soft_gt: GroundTruth | None = None,
                  pairs: dict[str, Any] | None = None,
                  sequence: SequenceParams | None = None) -> EvaluationResult:
    """Score Filter Early, Match Late: the extraction layer without and with zeroed maps.

    ``plain_*`` are the extraction layer's descriptors of the unmodified network (the
    baseline), ``zeroed_*`` those of the network with the mask's filter-layer maps zeroed
    (:meth:`fmap_vpr.mask.FeatureMask.zeroed_maps`); ``mask`` came from the calibration
    frames. With ``sequence`` both are also matched as sequences (see
    :func:`evaluate_descriptors`).
    """
    test_indices = np.asarray(test_indices, dtype=np.int64)
    calibration_indices = np.asarray(calibration_indices, dtype=np.int64)
    if np.intersect1d(calibration_indices, test_indices).size:
        raise FmapVprError('calibration frames are also test frames')
    rows = gt.matrix[test_indices]
    soft = None if soft_gt is None else soft_gt.matrix[test_indices]
    base = score_queries(plain_db.descriptors, np.asarray(plain_queries)[test_indices], rows,
                         None, window, soft)
    filt = score_queries(zeroed_db.descriptors, np.asarray(zeroed_queries)[test_indices],
                         rows, None, window, soft)
    pairs = pairs or {'requested': int(calibration_indices.size),
                      'used': int(calibration_indices.size)}
    report = _report(plain_db, mask, base, filt, test_indices, calibration_indices, pairs,
                     0.0)
    report['extraction_layer'] = mask.extraction_layer
    report['filter_layer'] = mask.layer
    result = EvaluationResult(report, mask, base, filt, test_indices)
    if sequence is not None:
        add_sequence_scores(result, plain_db, np.asarray(plain_queries, dtype=np.float32),
                            zeroed_db, np.asarray(zeroed_queries, dtype=np.float32), None,
                            rows, window, soft, sequence)
    return result
