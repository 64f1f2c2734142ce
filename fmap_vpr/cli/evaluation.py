"""``fmap-vpr evaluate`` and ``fmap-vpr calibrate``: the method on image folders, offline."""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from typing import Any

import numpy as np

from fmap_vpr.acceptance import TARGET_PRECISION
from fmap_vpr.backbones import DEFAULT_BACKBONE, get_spec
from fmap_vpr.cli.common import (
    add_backbone_args,
    add_calibration_args,
    calibration_kwargs,
    describe_folder,
    make_extractor,
    method_settings,
)
from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.describe import describe_paths, describe_stream_layers
from fmap_vpr.errors import FmapVprError
from fmap_vpr.evaluation import (
    evaluate_descriptors,
    evaluate_feml,
    parse_slice,
    select_calibration_pairs,
)
from fmap_vpr.extractor import FeatureExtractor
from fmap_vpr.fileio import write_text_atomic
from fmap_vpr.groundtruth import GroundTruth
from fmap_vpr.images import list_images, read_image
from fmap_vpr.index import APPROXIMATE, KINDS, resolve_kind
from fmap_vpr.methods import (
    CalibrationPairs,
    MethodSettings,
    add_acceptance,
    calibrate_auto,
    calibrate_feml,
    calibrate_paper,
)
from fmap_vpr.pipeline import DEFAULT_THRESHOLD
from fmap_vpr.positions import load_positions_csv, load_positions_with_frame
from fmap_vpr.rerank import (
    DEFAULT_LOCAL_LAYER,
    FEML_PLAIN,
    LOCAL_MODES,
    RERANK_K,
    RERANK_WEIGHT,
    RerankSettings,
    node_rerank,
)
from fmap_vpr.sequence import SequenceParams, parse_velocities
from fmap_vpr.triplets import (
    TrueReferences,
    find_true_references,
    references_from_ground_truth,
)

#: Candidate layers of --auto when none are given.
AUTO_LAYERS = ('conv1', 'conv2', 'conv3', 'conv4', 'conv5')
#: Default soft tolerance of the standard metrics, in multiples of the hard one: +-2 frames
#: on Gardens Point gives VPR_Tutorial's +-8.
SOFT_FACTOR = 4


def add_parsers(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``evaluate`` and ``calibrate``."""
    p = sub.add_parser('evaluate', help='calibrate and evaluate on two image folders')
    p.add_argument('--reference', required=True, help='reference image folder')
    p.add_argument('--query', required=True, help='query image folder')
    add_backbone_args(p)
    add_calibration_args(p)
    p.add_argument('--tolerance-frames', type=int, default=None,
                   help='ground truth: references within this many frames are correct')
    p.add_argument('--tolerance-meters', type=float, default=None,
                   help='ground truth: references within this many metres are correct')
    p.add_argument('--soft-tolerance-frames', type=int, default=None,
                   help='soft ground truth of the standard metrics: pairs within this many '
                        f'frames are ignored, not counted wrong (default {SOFT_FACTOR}x the '
                        'tolerance)')
    p.add_argument('--soft-tolerance-m', type=float, default=None,
                   help=f'the same in metres (default {SOFT_FACTOR}x --tolerance-meters)')
    p.add_argument('--allow-overlap', action='store_true',
                   help='allow calibration frames among the test frames')
    p.add_argument('--auto', action='store_true',
                   help='self-tuning: choose the layer and the cut-off from the calibration '
                        'pairs alone (cross-validation; see fmap_vpr.autotune)')
    p.add_argument('--layers', nargs='+', default=None, metavar='LAYER',
                   help='candidate layers of --auto (default conv1..conv5)')
    p.add_argument('--feml', default=None, metavar='FILTER:EXTRACT',
                   help='Filter Early, Match Late: calibrate layer FILTER (e.g. conv2), zero '
                        'its removed maps in the network, match layer EXTRACT (e.g. conv4)')
    p.add_argument('--reference-positions', default=None, help='CSV x,y[,z] or lat,lon')
    p.add_argument('--query-positions', default=None, help='CSV x,y[,z] or lat,lon')
    p.add_argument('--ground-truth', default=None, help='.csv/.npy/.npz/.mat[:VAR] file')
    p.add_argument('--calibration', default='0:50', help='query slice A:B[:S]')
    p.add_argument('--test', default='50:', help='query slice A:B[:S]')
    p.add_argument('--window', type=int, default=10, help='quality window Rwindow')
    p.add_argument('--index', default='exact', choices=KINDS,
                   help='search: exact (default), ivf or hnsw (approximate indexes, '
                        'shortlist re-ranked exactly; sequences scored where the '
                        'shortlists point) or auto (docs/large_maps.md)')
    add_sequence_args(p)
    add_acceptance_args(p)
    add_rerank_args(p)
    p.add_argument('--json', default=None, help='write the report as JSON')
    p.add_argument('--plot', default=None,
                   help='write the PR curves as PNG, and beside it PLOT_similarity.png (the '
                        'similarity matrices, decisions marked) and PLOT_matches.png (correct '
                        'and wrong matches: query | matched | true reference)')
    p.add_argument('--threshold', type=float, default=DEFAULT_THRESHOLD,
                   help='a fixed threshold: the figures\' decisions (accepted when quality '
                        '<= this) and the report\'s fixed-threshold decisions (default '
                        '%(default)s; the nodes\' default is the calibrated one)')
    p.set_defaults(func=run_evaluate)

    p = sub.add_parser('calibrate', help='calibrate a feature-map mask against a database')
    p.add_argument('--db', required=True, help='reference database (.npz)')
    p.add_argument('--query', required=True, help='query image folder')
    p.add_argument('--calibration', default='0:50', help='query slice A:B[:S]')
    p.add_argument('--query-positions', default=None, help='CSV: true reference = nearest')
    p.add_argument('--ground-truth', default=None, help='ground-truth file')
    p.add_argument('--window', type=int, default=10)
    p.add_argument('--out', required=True, help='mask file (.yaml or .json)')
    add_acceptance_args(p)
    add_rerank_args(p, calibrate=True)
    add_backbone_args(p)
    add_calibration_args(p)
    p.set_defaults(func=run_calibrate)


def add_sequence_args(p: argparse.ArgumentParser) -> None:
    """Register the sequence-matching options of ``evaluate``."""
    defaults = SequenceParams()
    p.add_argument('--sequence-length', type=int, default=None, metavar='N',
                   help='also match the test frames as sequences of N frames (SeqSLAM-style)')
    p.add_argument('--sequence-velocities', default=f'{defaults.v_min},{defaults.v_max}',
                   metavar='VMIN,VMAX[,STEP]',
                   help='velocity range in references per query frame (default '
                        '%(default)s; without STEP: the distinct integer advances)')
    p.add_argument('--contrast-window', type=int, default=defaults.contrast_window,
                   help='local contrast normalisation over references j +- R/2, 0 = off '
                        '(default %(default)s)')
    p.add_argument('--sequence-reset-quality', type=float, default=None, metavar='Q',
                   help='restart the sequence when the quality stays above Q (default: '
                        'never)')
    p.add_argument('--sequence-reset-frames', type=int, default=None, metavar='M',
                   help='... for M consecutive frames (default N)')


#: evaluate's and calibrate's ``--rerank`` default (what the nodes do with default
#: parameters and a database of the default ``build-db --local auto``).
EVALUATE_RERANK = 'auto'


def add_rerank_args(p: argparse.ArgumentParser, calibrate: bool = False) -> None:
    """Re-ranking of the filtered single-frame shortlist with local features."""
    if calibrate:
        what = ('choose the single-frame acceptance threshold on the qualities re-ranked with '
                'the local descriptors of this layer, which the database must store, as a '
                'calibration node with `rerank` does (the mask records it, and a '
                'recognition node that re-ranks otherwise refuses the mask); auto = when '
                'the database stores local descriptors and a node searches it exactly; off '
                '= plain qualities')
    else:
        what = ('re-rank each query\'s shortlist of the filtered match with the local '
                'descriptors (every position) of this layer of the same network, as a '
                'recognition node with `rerank` does: the report\'s `reranked` figures '
                '(and sequences), and its acceptance thresholds and decisions '
                f'(docs/results.md: "Re-ranking"); auto = {DEFAULT_LOCAL_LAYER} for '
                f'{DEFAULT_BACKBONE} on a map of the exact search, off for other networks, '
                '--feml and an approximate index; off = plain matching')
    p.add_argument('--rerank', default=EVALUATE_RERANK, metavar='LAYER|auto|off',
                   help=what + ' (default %(default)s)')
    # the nodes re-rank with the defaults: a mask calibrated otherwise, they refuse
    node = ' (the nodes\' is the default)' if calibrate else ''
    p.add_argument('--rerank-k', type=int, default=RERANK_K, help='shortlist length' + node)
    p.add_argument('--rerank-weight', type=float, default=RERANK_WEIGHT,
                   help='weight of the local score added to the global similarity' + node)
    p.add_argument('--rerank-score', default='spatial', choices=LOCAL_MODES,
                   help='local score: spatially consistent (default) or all mutual nearest '
                        'neighbours' + node)


def add_acceptance_args(p: argparse.ArgumentParser) -> None:
    """Register ``--target-precision`` (the calibration's choice of acceptance thresholds)."""
    p.add_argument('--target-precision', type=float, default=TARGET_PRECISION,
                   help='choose the acceptance thresholds for this precision of the accepted '
                        'matches (recorded in the mask; 0 = choose none; default '
                        '%(default)s)')


def sequence_params(args: argparse.Namespace) -> SequenceParams | None:
    """Return the sequence settings of ``evaluate`` (None without --sequence-length)."""
    if args.sequence_length is None:
        return None
    v_min, v_max, v_step = parse_velocities(args.sequence_velocities)
    return SequenceParams(length=args.sequence_length, v_min=v_min, v_max=v_max,
                          v_step=v_step, contrast_window=args.contrast_window,
                          reset_quality=args.sequence_reset_quality,
                          reset_frames=args.sequence_reset_frames)


@dataclass
class Protocol:
    """Ground truth and calibration settings of an evaluation (from the options)."""

    gt: GroundTruth
    soft: GroundTruth
    calibration_references: TrueReferences
    tolerance: float | None
    exclusion: int
    exclusion_m: float | None
    reference_positions: np.ndarray | None


def _protocol(args: argparse.Namespace, nq: int, nr: int, calib_idx: np.ndarray) -> Protocol:
    """Return the ground truth (frames, metres or file) and the calibration references."""
    if args.tolerance_frames is not None:
        return Protocol(
            GroundTruth.from_frames(nq, nr, args.tolerance_frames),
            GroundTruth.from_frames(nq, nr, _soft(args.soft_tolerance_frames,
                                                  args.tolerance_frames)),
            find_true_references('index', query_frames=calib_idx, num_references=nr),
            args.tolerance_frames,
            args.exclusion if args.exclusion is not None else max(args.window,
                                                                  args.tolerance_frames),
            None, None)
    if args.tolerance_meters is not None:
        if not (args.reference_positions and args.query_positions):
            raise FmapVprError('--tolerance-meters needs --reference-positions and '
                               '--query-positions')
        ref_pos, origin = load_positions_csv(args.reference_positions)
        query_pos, query_origin = load_positions_csv(args.query_positions, origin)
        if (origin is None) != (query_origin is None):
            def kind(o: object) -> str:
                return 'metric x,y[,z]' if o is None else 'lat,lon'
            raise FmapVprError(
                f'--reference-positions {args.reference_positions} has {kind(origin)} '
                f'columns and --query-positions {args.query_positions} {kind(query_origin)}: '
                'give both in the same kind')
        if len(ref_pos) != nr or len(query_pos) != nq:
            raise FmapVprError(f'positions files have {len(ref_pos)} and {len(query_pos)} '
                               f'rows, folders have {nr} and {nq} images')
        return Protocol(
            GroundTruth.from_positions(query_pos, ref_pos, args.tolerance_meters),
            GroundTruth.from_positions(query_pos, ref_pos, _soft(args.soft_tolerance_m,
                                                                 args.tolerance_meters)),
            find_true_references('position', query_positions=query_pos[calib_idx],
                                 reference_positions=ref_pos),
            args.tolerance_meters,
            args.exclusion if args.exclusion is not None else args.window,
            args.tolerance_meters, ref_pos)
    gt = GroundTruth.from_file(args.ground_truth, nq, nr)
    return Protocol(gt, gt, find_true_references('ground_truth', ground_truth=gt.matrix,
                                                 query_indices=calib_idx),
                    None, args.exclusion if args.exclusion is not None else args.window,
                    None, None)


def _describe(extractor: FeatureExtractor, folder: str, args: argparse.Namespace,
              desc: str, layers: list[str] | None) -> dict[str, np.ndarray]:
    """Pooled descriptors of a folder's images, per layer."""
    if not layers:
        return {extractor.layer: describe_folder(extractor, folder, args, desc)[1]}
    paths = list_images(folder)
    return describe_stream_layers(extractor, (read_image(p) for p in paths), layers,
                                  len(paths), desc, not args.quiet)


def run_evaluate(args: argparse.Namespace) -> int:
    """Run calibration and baseline-vs-filtered evaluation on two image folders."""
    modes = [args.tolerance_frames is not None, args.tolerance_meters is not None,
             args.ground_truth is not None]
    if sum(modes) != 1:
        raise FmapVprError('give exactly one of --tolerance-frames, --tolerance-meters, '
                           '--ground-truth')
    if args.feml and args.auto:
        raise FmapVprError('--feml and --auto are exclusive')
    calib_slice, test_slice = parse_slice(args.calibration), parse_slice(args.test)
    sequence = sequence_params(args)
    layers = _auto_layers(args) if args.auto else _feml_layers(args) if args.feml else None
    if layers:
        args.layer = layers[0]
    extractor = make_extractor(args)
    # every check that needs only the file lists runs before the (long) description
    nq, nr = len(list_images(args.query)), len(list_images(args.reference))
    all_q = np.arange(nq)
    calib_idx, test_idx = all_q[calib_slice], all_q[test_slice]
    if calib_idx.size < 2:
        raise FmapVprError(f'too few calibration frames: --calibration {args.calibration} '
                           f'selects {calib_idx.size} of {nq} query images')
    if test_idx.size == 0:
        raise FmapVprError(f'--test {args.test} selects no query image (of {nq})')
    proto = _protocol(args, nq, nr, calib_idx)
    ref = _describe(extractor, args.reference, args, 'reference', layers)
    query = _describe(extractor, args.query, args, 'query', layers)
    others = {k: v for k, v in ref.items() if k != extractor.layer}
    db = ReferenceDatabase(ref[extractor.layer], extractor.metadata(),
                           positions=proto.reference_positions, other_layers=others)
    kwargs = dict(window=args.window, exclusion=proto.exclusion,
                  exclusion_m=proto.exclusion_m, pair_tolerance=proto.tolerance,
                  soft_gt=proto.soft, allow_overlap=args.allow_overlap)
    mask = None
    if args.feml:
        assert layers is not None  # --feml chose them
        if args.rerank not in ('auto', 'off'):
            raise FmapVprError('--rerank works with plain masks, not Filter Early, Match Late '
                               'ones (--feml): leave it at auto or off')
        if args.rerank == 'auto':
            print(FEML_PLAIN)  # as the nodes
        return _run_feml(args, extractor, layers, ref, query, proto, calib_idx, test_idx,
                         sequence)
    if args.auto:
        assert layers is not None  # --auto chose them
        frames, refs, _ = select_calibration_pairs(calib_idx, proto.calibration_references,
                                                   proto.tolerance)
        pairs = CalibrationPairs({k: v[frames] for k, v in query.items()}, refs,
                                 truth=proto.gt.matrix[frames])
        settings = MethodSettings('auto', seed=args.seed, num_negatives=args.num_negatives,
                                  exclusion=proto.exclusion, exclusion_m=proto.exclusion_m,
                                  window=args.window, layers=layers)
        choice = calibrate_auto(pairs, db, settings)
        print(choice.why)
        mask, db = choice.mask, db.for_layer(choice.mask.params['auto']['chosen_layer'])
    query_local = None
    rerank = _evaluate_rerank(args, extractor, db)
    if rerank is not None:
        local = _local_descriptors(args, rerank.layer)
        db, query_local = db.with_local(local['reference'], rerank.layer), local['query']
    result = evaluate_descriptors(db, query[db.layer], proto.gt, calib_idx, test_idx,
                                  proto.calibration_references, mask=mask,
                                  sequence=sequence, index=args.index, **kwargs,
                                  target_precision=args.target_precision or None,
                                  fixed_threshold=args.threshold,
                                  rerank=rerank, query_local=query_local,
                                  **calibration_kwargs(args))
    report = result.report
    report['timing_ms']['extract_per_image'] = extractor.last_ms_per_image
    report['reference'] = str(args.reference)
    report['query'] = str(args.query)
    report['kept'] = [int(i) for i in result.mask.kept]
    if args.auto:
        report['auto'] = result.mask.params['auto']
    print(format_report(report))
    print(format_decisions(report))
    if args.json:
        write_text_atomic(args.json, json.dumps(report, indent=1))
        print(f'report: {args.json}')
    if args.plot:
        curves = {'baseline': result.baseline.curve, 'filtered': result.filtered.curve}
        if sequence is not None:
            # evaluate_descriptors scores both sequences when it is given settings
            assert result.baseline_sequence is not None and result.filtered_sequence is not None
            curves[f'baseline, sequence {sequence.length}'] = result.baseline_sequence.curve
            curves[f'filtered, sequence {sequence.length}'] = result.filtered_sequence.curve
        title = (f'{report["backbone"]} {report["layer"]}: '
                 f'{report["maps_kept"]}/{report["maps_total"]} maps kept')
        from fmap_vpr.plots import plot_pr_curves, write_match_figures  # matplotlib: 0.5 s

        plot_pr_curves(curves, args.plot, title)
        print(f'plot: {args.plot}')
        runs = [('baseline', result.baseline), ('filtered', result.filtered)]
        if sequence is not None:
            assert result.baseline_sequence is not None and result.filtered_sequence is not None
            runs = [(f'{k}, sequence {sequence.length}', v) for k, v in
                    (('baseline', result.baseline_sequence),
                     ('filtered', result.filtered_sequence))]
        q_paths, r_paths = list_images(args.query), list_images(args.reference)
        test = result.test_indices
        written = write_match_figures(
            {k: (r.similarity, r.best, r.quality) for k, r in runs if r.similarity is not None},
            proto.gt.matrix[test], args.threshold, args.plot,
            lambda row: read_image(q_paths[test[row]]), lambda j: read_image(r_paths[j]),
            test, title)
        print('figures: ' + ', '.join(str(p) for p in written.values()))
    return 0


def _rerank_settings(args: argparse.Namespace, layer: str) -> RerankSettings:
    """Return the re-ranking at ``layer`` with the ``--rerank-*`` options."""
    return RerankSettings(layer, args.rerank_k, args.rerank_weight, args.rerank_score)


def _evaluate_rerank(args: argparse.Namespace, extractor: FeatureExtractor,
                     db: ReferenceDatabase) -> RerankSettings | None:
    """Return how ``evaluate`` re-ranks (None: plain matching); ``auto`` says so in one line.

    ``auto`` re-ranks as a node with a database built with the default ``build-db --local
    auto`` does: at the default network's local layer, on a map of the exact search.
    """
    if args.rerank == 'off':
        return None
    if args.rerank != 'auto':
        return _rerank_settings(args, extractor.spec.resolve_layer(args.rerank))
    if args.backbone != DEFAULT_BACKBONE:
        print(f're-ranking: off (--rerank auto re-ranks {DEFAULT_BACKBONE}; name a local '
              f'layer of {args.backbone} to re-rank it)')
        return None
    if resolve_kind(args.index, len(db), db.num_maps * db.values) in APPROXIMATE:
        print('re-ranking: off, the map is searched with an approximate index (as the nodes; '
              'docs/large_maps.md)')
        return None
    return _rerank_settings(args, DEFAULT_LOCAL_LAYER)


def _calibrate_rerank(args: argparse.Namespace, db: ReferenceDatabase
                      ) -> RerankSettings | None:
    """Return how ``calibrate`` re-ranks (None: plain); ``auto`` as a node with ``db``.

    ``auto`` is :func:`fmap_vpr.rerank.node_rerank` with the nodes' defaults (``rerank:
    auto``, ``index: auto``): re-ranked when ``db`` stores local descriptors and is searched
    exactly (one line says what was chosen). A layer needs ``db`` to store its local
    descriptors.
    """
    if args.rerank == 'off':
        return None
    if args.rerank == 'auto':
        settings, said = node_rerank('auto', db)
        print(said)
        return None if settings is None else _rerank_settings(args, settings.layer)
    layer = get_spec(db.backbone).resolve_layer(args.rerank)
    db.check_local(layer)
    return _rerank_settings(args, layer)


def _local_descriptors(args: argparse.Namespace, layer: str) -> dict[str, np.ndarray]:
    """Local descriptors (N, H, W, C) float16 of ``layer``: the references' and queries'.

    The network's second output in the runtime of the options (what `build-db` stores and
    a node computes; OpenVINO when installed), one batch at a time.
    """
    extractor = make_extractor(argparse.Namespace(**{**vars(args), 'local': layer}))
    local = {}
    for name, folder in (('reference', args.reference), ('query', args.query)):
        paths = list_images(folder)
        local[name] = np.concatenate([extractor.describe_with_local(
            [read_image(p) for p in paths[b:b + 64]])[1] for b in range(0, len(paths), 64)])
    return local


def _feml_layers(args: argparse.Namespace) -> list[str]:
    """Return the (filter, extraction) layers of ``--feml FILTER:EXTRACT``."""
    spec = get_spec(args.backbone)
    names = args.feml.split(':')
    if len(names) != 2:
        raise FmapVprError(f'--feml expects FILTER:EXTRACT layers, got {args.feml!r}')
    return [spec.resolve_layer(name) for name in names]


def _run_feml(args: argparse.Namespace, extractor: FeatureExtractor, layers: list[str],
              ref: dict[str, np.ndarray], query: dict[str, np.ndarray], proto: Protocol,
              calib_idx: np.ndarray, test_idx: np.ndarray,
              sequence: SequenceParams | None) -> int:
    """Filter Early, Match Late: calibrate the filter layer, describe again zeroed, score."""
    filter_layer, extraction_layer = layers
    frames, refs, pairs = select_calibration_pairs(calib_idx, proto.calibration_references,
                                                   proto.tolerance)
    filter_db = ReferenceDatabase(ref[filter_layer], {**extractor.metadata(),
                                                      'layer': filter_layer})
    settings = method_settings(args, 'feml', exclusion=proto.exclusion,
                               exclusion_m=proto.exclusion_m, layers=layers)
    mask = calibrate_feml(CalibrationPairs({filter_layer: query[filter_layer][frames]}, refs),
                          filter_db, settings).mask
    zeroed = make_extractor(args, extraction_layer, mask.zeroed_maps())
    zeroed_ref = describe_folder(zeroed, args.reference, args, 'reference, zeroed')[1]
    zeroed_query = describe_folder(zeroed, args.query, args, 'query, zeroed')[1]
    meta = {**extractor.metadata(), 'layer': extraction_layer,
            'num_maps': int(ref[extraction_layer].shape[1])}
    result = evaluate_feml(
        ReferenceDatabase(ref[extraction_layer], meta), query[extraction_layer],
        ReferenceDatabase(zeroed_ref, zeroed.metadata()), zeroed_query, proto.gt, frames,
        test_idx, mask, window=args.window, soft_gt=proto.soft, pairs=pairs, sequence=sequence)
    report = result.report
    report.update(reference=str(args.reference), query=str(args.query),
                  kept=[int(i) for i in mask.kept])
    print(f'Filter Early, Match Late: {mask.kept.size}/{mask.num_maps} maps of {filter_layer} '
          f'kept, matching at {extraction_layer}')
    print(format_report(report))
    if args.json:
        write_text_atomic(args.json, json.dumps(report, indent=1))
        print(f'report: {args.json}')
    return 0


def _auto_layers(args: argparse.Namespace) -> list[str]:
    """Return the candidate layers of ``--auto`` (canonical names; default conv1..5)."""
    spec = get_spec(args.backbone)
    names = args.layers or [a for a in AUTO_LAYERS if a in spec.aliases] or [spec.default_layer]
    return list(dict.fromkeys(spec.resolve_layer(name) for name in names))


def _soft(soft: float | None, hard: float) -> float:
    """Return the soft tolerance: as given (at least the hard one), else SOFT_FACTOR x hard."""
    if soft is None:
        return SOFT_FACTOR * hard
    if soft < hard:
        raise FmapVprError(f'the soft tolerance {soft} is smaller than the tolerance {hard}')
    return soft


def report_rows(report: dict[str, Any]) -> list[tuple[str, dict[str, Any]]]:
    """Return the (label, figures) rows of a report: single frame, then sequence if any."""
    rows = [(name, report[name]) for name in ('baseline', 'filtered')]
    seq = report.get('sequence')
    if seq:
        n = seq['params']['length']
        rows += [(f'{name[:4]}+seq{n}', seq[name]) for name in ('baseline', 'filtered')]
    if report.get('reranked'):
        rows.append(('filt+rerank', report['reranked']))
    if seq and seq.get('reranked'):
        rows.append((f'rr+seq{seq["params"]["length"]}', seq['reranked']))
    return rows


def format_report(report: dict[str, Any]) -> str:
    """Format an evaluation report as a small table."""
    rows = report_rows(report)
    lines = [f'{report["backbone"]} {report["layer"]}: {report["maps_kept"]}/'
             f'{report["maps_total"]} maps kept ({report["maps_kept_percent"]:.0f}%), '
             f'{report["num_test_queries"]} test queries, {report["num_references"]} '
             'references',
             f'{"":12s} {"max F1":>7s} {"AUC-PR":>7s} {"R@1":>6s} {"R@5":>6s} {"R@10":>6s} '
             f'{"R@100%P":>8s}']
    for name, f in rows:
        lines.append(f'{name:12s} {f["max_f1"]:7.3f} {f["auc_pr"]:7.3f} '
                     f'{f["recall_at_1"]:6.3f} {f.get("recall_at_5", float("nan")):6.3f} '
                     f'{f.get("recall_at_10", float("nan")):6.3f} {f["recall_at_100p"]:8.3f}')
    lines.append('standard metrics (VPR_Tutorial conventions, soft ground truth; R@1s = '
                 'strict R@1: the hard match must also beat its soft-only neighbours):')
    lines.append(f'{"":12s} {"AUC-m":>7s} {"AUC-s":>7s} {"R@1":>6s} {"R@1s":>6s} {"R@5":>6s} '
                 f'{"R@10":>6s} {"R@100%P":>8s}')
    for name, figures in rows:
        f = figures['standard']
        lines.append(f'{name:12s} {f["auc_pr_multi"]:7.3f} {f["auc_pr_single"]:7.3f} '
                     f'{f["recall_at_1"]:6.3f} {f["recall_at_1_strict"]:6.3f} '
                     f'{f["recall_at_5"]:6.3f} '
                     f'{f["recall_at_10"]:6.3f} {f["recall_at_100p_single"]:8.3f}')
    seq = report.get('sequence')
    if seq:
        p = seq['params']
        velocities = f'{p["v_min"]}..{p["v_max"]}' + (f' step {p["v_step"]}' if p['v_step']
                                                       else ' (integer advances)')
        resets = {k: v for k, v in seq['resets']['filtered'].items() if v}
        lines.append(f'sequence: {p["length"]} frames, velocities {velocities}, contrast '
                     f'window {p["contrast_window"]}; {seq["warmup_queries"]} warm-up queries'
                     + (f', resets (filtered) {resets}' if resets else ''))
    pairs = report.get('calibration_pairs', {})
    rejected = {k: v for k, v in pairs.items() if k.startswith('rejected') and v}
    if rejected:
        lines.append(f'calibration pairs: {pairs["used"]} of {pairs["requested"]} used, '
                     + ', '.join(f'{v} {k.replace("_", " ")}' for k, v in rejected.items()))
    return '\n'.join(lines)


def format_decisions(report: dict[str, Any]) -> str:
    """Format the report's decisions (precision of what the node would accept)."""
    if not report.get('decisions'):
        return ''
    lines = [report['acceptance_summary'],
             f'{"decisions":30s} {"threshold":>10s} {"precision":>9s} {"accepted":>8s} '
             f'{"FA/1000":>7s}']
    for e in report['decisions']:
        name = e['name'] + (' (default)' if e['default'] else '')
        precision = '-' if e['precision'] is None else f'{e["precision"]:.3f}'
        lines.append(f'{name:30s} {e["threshold"]:10.4g} {precision:>9s} '
                     f'{e["accepted_fraction"]:8.3f} {e["false_accepts_per_1000"]:7.1f}')
    return '\n'.join(lines)


def run_calibrate(args: argparse.Namespace) -> int:
    """Calibrate a feature-map mask from query images against a reference database."""
    # Memory-mapped: the calibration reads its pairs' rows, the thresholds stream the rest.
    db = ReferenceDatabase.load(args.db, mmap=True)
    args.backbone = db.backbone
    args.layer = db.layer
    if args.crop == (0, 0):  # no --crop given: describe the queries as the DB was built
        args.crop = tuple(db.metadata.get('crop', (0, 0)))
    if args.pooling is None:  # likewise the pooling
        args.pooling = db.pooling
    rerank = _calibrate_rerank(args, db)
    args.local = None if rerank is None else rerank.layer
    extractor = make_extractor(args)
    db.check_extractor(extractor.metadata())
    paths = list_images(args.query)
    idx = np.arange(len(paths))[parse_slice(args.calibration)]
    if idx.size < 2:
        raise FmapVprError(f'too few calibration frames: {idx.size}')
    local = None
    if rerank is None:
        pooled = describe_paths(extractor, [paths[i] for i in idx], desc='calibrate',
                                progress=not args.quiet, cache_dir=args.cache)
    else:  # one frame at a time through the network's two outputs, as a calibration node
        pooled, local = (np.stack(v) for v in zip(
            *[extractor.describe_frame(read_image(paths[i])) for i in idx], strict=True))
    if args.query_positions:
        if not db.has_positions:
            raise FmapVprError(f'--query-positions: the database {args.db} has no positions')
        # lat/lon through the database's own frame (origin / UTM zone), not the file's
        pos, _, _ = load_positions_with_frame(args.query_positions, db.position_frame)
        true_refs = find_true_references('position', query_positions=pos[idx],
                                         reference_positions=db.positions).indices
    elif args.ground_truth:
        gt = GroundTruth.from_file(args.ground_truth)
        true_refs = references_from_ground_truth(gt.matrix, idx)
    else:  # frame-aligned traverses: query frame i shows reference frame i
        found = find_true_references('index', query_frames=idx, reference_frames=db.indices)
        if not found.within(0).all():
            raise FmapVprError('frame-aligned calibration needs query frames that are '
                               'reference frames of the database')
        true_refs = found.indices
    settings = method_settings(
        args, exclusion=args.exclusion if args.exclusion is not None else args.window,
        window=args.window, target_precision=args.target_precision or None, rerank=rerank)
    truth = gt.matrix[idx] if args.ground_truth else None
    pairs = CalibrationPairs({db.layer: pooled}, true_refs, truth=truth, local=local)
    result = add_acceptance(calibrate_paper(pairs, db, settings), pairs, db, settings)
    mask = result.mask
    if result.why:
        print(result.why)
    mask.save(args.out)
    print(f'wrote {args.out}: {mask.kept.size}/{mask.num_maps} maps kept ({mask.label})')
    return 0
