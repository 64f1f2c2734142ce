"""The replay experiment: real nodes on real topics, driven by a query bag, then scored.

1. Build (or reuse) the reference database from the reference bag.
2. Replay the query bag through the nodes (:mod:`fmap_vpr.ros.replay`): a calibration
   phase until the mask is published, then a recognition phase with a baseline and a
   filtered recognition node (single frames, scored by the standard metrics) and a
   decision node (the config's recognition parameters as they are: with every default,
   the node's default decision rule, the sequence rule).
3. Score against the positions of the query bag, and compute the same figures offline
   (descriptors of the same frames, the same calibration pairs) to show that they agree;
   the decision node's accept decisions beside the same rule run offline.

Nodes run in this process or as separate processes (``processes=True``).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from fmap_vpr.acceptance import RULE_SEQUENCE, RULE_SINGLE
from fmap_vpr.backbones import DEFAULT_BACKBONE
from fmap_vpr.bags.describe import describe_bag
from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.decisions import DecisionRun, DecisionSettings, run_decisions
from fmap_vpr.errors import FmapVprError
from fmap_vpr.evaluation import Reranking, score_queries
from fmap_vpr.extractor import FeatureExtractor
from fmap_vpr.fileio import write_text_atomic
from fmap_vpr.groundtruth import GroundTruth
from fmap_vpr.mapping import map_local_layer
from fmap_vpr.mask import FeatureMask
from fmap_vpr.match_view import ReferenceImages
from fmap_vpr.methods import CalibrationPairs, MethodSettings, calibrate_paper
from fmap_vpr.metrics import summarise
from fmap_vpr.pipeline import (
    DEFAULT_THRESHOLD,
    PlaceRecognizer,
    mask_acceptance,
    negative_candidates,
)
from fmap_vpr.rerank import DEFAULT_RERANK_MODE, RerankSettings, node_rerank
from fmap_vpr.ros.replay import QueryBag, Replay
from fmap_vpr.sequence import SequenceParams

EXPERIMENT_KEY = 'fmap_vpr_experiment'


@dataclass
class ExperimentConfig:
    """Parameters of a replay experiment (from a ``config/*.yaml`` params file)."""

    calibration: dict[str, Any] = field(default_factory=dict)
    recognition: dict[str, Any] = field(default_factory=dict)
    tolerance: float = 10.0
    test_start: int | None = None
    test_stop: int | None = None
    calibration_rate: float = 30.0
    answer_timeout: float = 60.0

    @classmethod
    def from_yaml(cls, path: str | Path, overrides: dict[str, Any] | None = None,
                  node_params: dict[str, Any] | None = None) -> ExperimentConfig:
        """Read the node sections and the ``fmap_vpr_experiment`` section of a params file.

        ``overrides`` replace experiment settings, ``node_params`` node parameters.
        """
        path = Path(path)
        if not path.is_file():
            raise FmapVprError(f'config file {path} does not exist')
        try:
            data = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as exc:
            raise FmapVprError(f'{path} is not valid YAML: {exc}') from None

        def section(name: str) -> dict[str, Any]:
            for key in (name, f'/{name}', '/**', '**'):
                if (isinstance(data.get(key), dict) and 'ros__parameters' in data[key]
                        and key in (name, f'/{name}')):
                    return dict(data[key]['ros__parameters'])
            return dict(data.get('/**', {}).get('ros__parameters', {}))

        common = dict(data.get('/**', {}).get('ros__parameters', {}))
        exp = section(EXPERIMENT_KEY)
        cfg = cls(calibration={**common, **section('calibration_node')},
                  recognition={**common, **section('recognition_node')})
        for key in ('tolerance', 'test_start', 'test_stop', 'calibration_rate',
                    'answer_timeout'):
            if key in exp:
                setattr(cfg, key, exp[key])
        for key, value in (overrides or {}).items():
            if value is not None:
                setattr(cfg, key, value)
        for key, value in (node_params or {}).items():
            cfg.calibration[key] = value
            cfg.recognition[key] = value
        return cfg


# --------------------------------------------------------------------------- database
def build_or_load_db(reference_bag: str | Path, out_dir: Path, backbone: str | None,
                     layer: str | None, weights: str | None = None,
                     crop: Sequence[int] | None = (0, 0), progress: bool = True,
                     local_layer: str = '') -> Path:
    """Build the reference DB from a bag, or reuse ``out_dir/reference_db.npz`` if current.

    ``local_layer``: store the references' local descriptors of that layer too (re-ranking).
    """
    extractor = FeatureExtractor(backbone or DEFAULT_BACKBONE, layer or None, weights=weights,
                                 crop=tuple(crop or (0, 0)), local_layer=local_layer or None)
    bag = Path(reference_bag)
    stat = [(str(p), p.stat().st_size, p.stat().st_mtime_ns)
            for p in sorted(bag.rglob('*') if bag.is_dir() else [bag]) if p.is_file()]
    key = {'bag': stat, 'extractor': extractor.metadata(), 'local': extractor.local_layer}
    db_path = out_dir / 'reference_db.npz'
    key_path = out_dir / 'reference_db.key.json'
    if (db_path.is_file() and key_path.is_file()
            and json.loads(key_path.read_text()) == json.loads(json.dumps(key, default=str))):
        return db_path
    describe_bag(extractor, bag, progress=progress).save(db_path)
    key_path.write_text(json.dumps(key, default=str))
    return db_path


# --------------------------------------------------------------------------- replay
@dataclass
class ReplayRecord:
    """What the nodes published during a replay."""

    mask_path: Path
    test_stamps: list[int]
    baseline: dict[int, Any]
    filtered: dict[int, Any]
    calibration_s: float
    recognition_s: float
    decision: dict[int, Any] = field(default_factory=dict)


def run_replay(query_bag: str | Path, db_path: Path, cfg: ExperimentConfig, out_dir: Path,
               processes: bool = False, log: Callable[[str], object] = print) -> ReplayRecord:
    """Play the query bag through the calibration and recognition nodes; record outputs."""
    query = QueryBag.read(query_bag)
    if not query.positions:
        raise FmapVprError(f'the query bag {query_bag} has no position topic (pose, odometry '
                           'or GPS): positions are needed for calibration and scoring')
    mask_path = out_dir / 'mask.yaml'
    if mask_path.exists():
        mask_path.unlink()
    # The config's own position source and topic: the replay publishes every position
    # topic of the bag as recorded.
    calib_params = {**cfg.calibration, 'reference_db': str(db_path),
                    'mask_file': str(mask_path)}
    # The standard metrics score single frames: the baseline and filtered nodes run the
    # single-frame rule; the decision node runs what the config says (the node's default
    # rule unless it names one).
    decision_params = {**cfg.recognition, 'reference_db': str(db_path), 'mask_file': ''}
    rec_params = {**decision_params, 'sequence_length': 0,
                  'top_k': max(10, int(cfg.recognition.get('top_k', 10)))}
    num_pairs = int(calib_params.get('num_pairs', 50))
    stride = int(calib_params.get('stride', 10))
    skip = int(calib_params.get('skip_frames', 0))
    calib_end = skip + num_pairs * stride
    test_start = calib_end if cfg.test_start is None else int(cfg.test_start)
    test_frames = query.frames[test_start:cfg.test_stop]
    if len(query.frames) < calib_end or not test_frames:
        raise FmapVprError(f'the query bag has {len(query.frames)} images: the calibration '
                           f'needs {calib_end} and the test section starts at {test_start}')
    with Replay(query, processes, log_dir=out_dir / 'logs') as replay:
        calibration_s = replay.calibrate(calib_params, cfg.calibration_rate,
                                         cfg.answer_timeout, mask_path, log)
        log(f'calibration: mask received after {calibration_s:.1f} s')
        record = replay.recognise(rec_params, test_frames, cfg.answer_timeout,
                                  decision_params)
    log(f'recognition: {len(record.stamps)} test frames in {record.seconds:.1f} s '
        f'({record.republished} republished after 1 s without an answer)')
    return ReplayRecord(mask_path, record.stamps, record.baseline, record.filtered,
                        calibration_s, record.seconds, record.decision)


# --------------------------------------------------------------------------- scoring
def _figures_from_hypotheses(results: dict[int, Any], stamps: list[int],
                             gt_rows: np.ndarray) -> dict[str, Any]:
    best = np.array([results[s][0].reference_index for s in stamps])
    quality = np.array([results[s][0].quality for s in stamps])
    k = min(len(results[s]) for s in stamps)
    topk = np.array([[h.reference_index for h in results[s][:k]] for s in stamps])
    return summarise(quality, best, gt_rows, topk if k >= 10 else None)


def reference_local_layer(params: dict[str, Any]) -> str:
    """Return the local layer the experiment's database stores for nodes with ``params``.

    As ``build-db --local auto``: the default network's local layer ('' for another
    network, or when the nodes never re-rank).
    """
    never = params.get('rerank', DEFAULT_RERANK_MODE) == 'never'
    return map_local_layer('none' if never else 'auto',
                           params.get('backbone') or DEFAULT_BACKBONE)[0]


def node_reranking(params: dict[str, Any], db: ReferenceDatabase, mask: FeatureMask
                   ) -> RerankSettings | None:
    """Return how a recognition node with ``params`` matches ``mask`` (None: plainly)."""
    return node_rerank(str(params.get('rerank', DEFAULT_RERANK_MODE)), db,
                       str(params.get('index', 'auto')), bool(mask.extraction_layer))[0]


def replay_decisions(db: ReferenceDatabase, mask: FeatureMask, cfg: ExperimentConfig,
                     pooled: np.ndarray, stamps: np.ndarray, hypotheses: dict[int, Any],
                     test_stamps: list[int], gt_rows: np.ndarray, window: int,
                     local: np.ndarray | None = None) -> dict[str, Any]:
    """Return the decision node's accept decisions beside the same rule run offline.

    ``hypotheses``: what the decision node published per stamp (the config's recognition
    parameters: the node's default rule unless they name one). Offline:
    :func:`fmap_vpr.decisions.run_decisions` with the node's mask (its acceptance record)
    and the same rule and sequence settings (:meth:`SequenceParams.from_parameters`);
    precision on ``gt_rows`` (hard ground truth of the test frames). The re-ranking is the
    node's (its ``rerank`` parameter with ``db``); ``local``: the frames' local descriptors.
    """
    rec = cfg.recognition
    rerank = node_reranking(rec, db, mask)
    sequence = SequenceParams.from_parameters(rec)
    settings = DecisionSettings.resolve(RULE_SEQUENCE if sequence else RULE_SINGLE,
                                        mask_acceptance(mask),
                                        float(rec.get('threshold', 0.0)) or None)
    recognizer = PlaceRecognizer(db, window, mask=mask, top_k=1, sequence=sequence,
                                 decision=settings, rerank=rerank)
    offline = run_decisions(recognizer, pooled, stamps, local if rerank else None)
    ros_best = np.array([hypotheses[s][0].reference_index for s in test_stamps])
    ros = DecisionRun(ros_best, np.array([hypotheses[s][0].quality for s in test_stamps]),
                      np.array([bool(hypotheses[s][0].accepted) for s in test_stamps]), [])
    idx = np.arange(len(test_stamps))
    return {**settings.as_dict(),
            'ros': ros.summary(gt_rows[idx, ros.best]),
            'offline': offline.summary(gt_rows[idx, offline.best]),
            'same_decision_fraction': float(np.mean((ros.accepted == offline.accepted)
                                                    & (ros.best == offline.best)))}


def run_experiment(reference_bag: str | Path | None, query_bag: str | Path,
                   config: str | Path, out_dir: str | Path, processes: bool = False,
                   overrides: dict[str, Any] | None = None,
                   node_params: dict[str, Any] | None = None,
                   plot: bool = True, log: Callable[[str], object] = print,
                   reference_db: str | Path | None = None) -> dict[str, Any]:
    """Run the whole replay experiment; returns (and writes) the JSON report.

    ``reference_db`` (a database built otherwise, e.g. by mapping_node) is used instead of
    one built from ``reference_bag``.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cfg = ExperimentConfig.from_yaml(config, overrides, node_params)
    rec = cfg.recognition
    t0 = time.monotonic()
    if (reference_bag is None) == (reference_db is None):
        raise FmapVprError('give a reference bag or a reference database, not both')
    if reference_db is not None:
        db_path = Path(reference_db)
    else:
        assert reference_bag is not None  # exactly one of the two was given
        db_path = build_or_load_db(
            reference_bag, out_dir, rec.get('backbone') or None, rec.get('layer') or None,
            rec.get('weights') or None, rec.get('crop') or (0, 0),
            local_layer=reference_local_layer(rec))
    db = ReferenceDatabase.load(db_path)
    if not db.has_positions or db.positions is None:
        raise FmapVprError('the reference bag has no positions (/ground_truth/pose or GPS)')
    log(f'reference database: {len(db)} places x {db.num_maps} maps ({db.backbone} '
        f'{db.layer}), {time.monotonic() - t0:.1f} s')
    record = run_replay(query_bag, db_path, cfg, out_dir, processes=processes, log=log)
    mask = FeatureMask.load(record.mask_path)

    # Ground truth and figures of the ROS run.
    extractor = FeatureExtractor(db.backbone, db.layer, weights=rec.get('weights') or None,
                                 crop=tuple(db.metadata.get('crop', (0, 0))),
                                 pooling=db.pooling, local_layer=db.local_layer or None)
    # The query's positions in the database's frame (its GPS through the DB's geodesy when
    # its poses are in another frame).
    query = describe_bag(extractor, query_bag, progress=False, into=db.position_frame)
    q_pooled, q_stamps, q_pos = query.descriptors, query.stamps, query.positions
    assert q_stamps is not None  # filled when the database is made
    if q_pos is None:
        raise FmapVprError(f'the query bag {query_bag} has no positions to score against '
                           '(/ground_truth/pose or GPS)')
    stamp_ns = np.round(q_stamps * 1e9).astype(np.int64)
    index_of = {int(s): i for i, s in enumerate(stamp_ns)}
    test_idx = np.array([index_of[s] for s in record.test_stamps])
    gt = GroundTruth.from_positions(q_pos, db.positions, float(cfg.tolerance))
    rows = gt.matrix[test_idx]
    ros = {'baseline': _figures_from_hypotheses(record.baseline, record.test_stamps, rows),
           'filtered': _figures_from_hypotheses(record.filtered, record.test_stamps, rows)}

    # The same frames offline: same calibration pairs (by stamp), same negatives' seed.
    pair_idx = np.array([index_of[int(round(s * 1e9))] for s in mask.pair_stamps])
    p = cfg.calibration
    settings = MethodSettings(
        seed=int(p.get('seed', 0)), delta=float(p.get('delta', 0.1)),
        delta_mode=str(p.get('delta_mode', 'absolute')),
        exclusion=int(mask.params['exclusion']), exclusion_m=mask.params.get('exclusion_m'),
        num_negatives=int(p.get('num_negatives', 1)),
        negative_candidates=negative_candidates(db, p.get('negative_frames') or None))
    pairs = CalibrationPairs({db.layer: q_pooled[pair_idx]}, mask.params['true_indices'])
    offline_mask = calibrate_paper(pairs, db, settings).mask
    window = int(rec.get('window', 20))
    sessions = db.session_ids()
    # the single-frame nodes re-rank as their parameters say: so does the offline run
    rerank = node_reranking(rec, db, mask)
    reranking = (None if rerank is None or db.local is None or query.local is None else
                 Reranking(rerank, db.local, query.local[test_idx]))
    off_base = score_queries(db.descriptors, q_pooled[test_idx], rows, None, window,
                             segments=sessions, rerank=reranking)
    off_filt = score_queries(db.descriptors, q_pooled[test_idx], rows, offline_mask.kept,
                             window, segments=sessions, rerank=reranking)
    same_best = {
        'baseline': float(np.mean(off_base.best == [record.baseline[s][0].reference_index
                                                    for s in record.test_stamps])),
        'filtered': float(np.mean(off_filt.best == [record.filtered[s][0].reference_index
                                                    for s in record.test_stamps])),
    }
    decisions = replay_decisions(db, mask, cfg, q_pooled[test_idx], q_stamps[test_idx],
                                 record.decision, record.test_stamps, rows, window,
                                 None if query.local is None else query.local[test_idx])
    report = {
        'reference_bag': str(reference_bag), 'reference_db': str(db_path),
        'query_bag': str(query_bag),
        'config': str(config), 'mode': 'processes' if processes else 'in-process',
        'backbone': db.backbone, 'layer': db.layer, 'maps_total': db.num_maps,
        'maps_kept': int(mask.kept.size), 'num_references': len(db),
        'num_test_queries': len(record.test_stamps), 'tolerance': cfg.tolerance,
        'window': window, 'rerank': None if rerank is None else rerank.as_dict(),
        'mask_equals_offline': bool(np.array_equal(mask.kept,
                                                                      offline_mask.kept)),
        'baseline': ros['baseline'], 'filtered': ros['filtered'],
        'offline': {'baseline': off_base.figures, 'filtered': off_filt.figures,
                    'same_best_match_fraction': same_best},
        'decisions': decisions,
        'timing_s': {'calibration_phase': record.calibration_s,
                     'recognition_phase': record.recognition_s},
    }
    write_text_atomic(out_dir / 'experiment.json', json.dumps(report, indent=1))
    if plot:
        from fmap_vpr.plots import plot_pr_curves, write_match_figures  # matplotlib: 0.5 s

        title = f'{db.backbone} {db.layer}: {mask.kept.size}/{db.num_maps} maps'
        plot_pr_curves({'baseline': off_base.curve, 'filtered': off_filt.curve},
                       out_dir / 'experiment_pr.png', title)
        queries, references = ReferenceImages(query), ReferenceImages(db)
        report['figures'] = {k: str(v) for k, v in write_match_figures(
            {k: (r.similarity, r.best, r.quality) for k, r in
             (('baseline', off_base), ('filtered', off_filt)) if r.similarity is not None},
            rows, float(rec.get('threshold') or DEFAULT_THRESHOLD), out_dir / 'experiment_pr.png',
            lambda row: queries.get(int(test_idx[row]), wait=True),
            lambda j: references.get(j, wait=True), test_idx, title).items()}
        write_text_atomic(out_dir / 'experiment.json', json.dumps(report, indent=1))
    return report


def _precision(summary: dict[str, Any]) -> str:
    """Return a decisions summary's precision for the table (none when nothing is accepted)."""
    return 'none' if summary['precision'] is None else f'{summary["precision"]:.3f}'


def format_experiment(report: dict[str, Any]) -> str:
    """Format the experiment report as a table (ROS replay vs offline)."""
    lines = [f'{report["backbone"]} {report["layer"]}: {report["maps_kept"]}/'
             f'{report["maps_total"]} maps kept, {report["num_test_queries"]} test queries, '
             f'{report["num_references"]} references ({report["mode"]}); mask equals '
             f'offline calibration: {report["mask_equals_offline"]}',
             f'{"":22s} {"max F1":>7s} {"AUC-PR":>7s} {"R@1":>6s} {"R@100%P":>8s}']
    for name in ('baseline', 'filtered'):
        for src, f in (('ROS replay', report[name]), ('offline', report['offline'][name])):
            lines.append(f'{name + " " + src:22s} {f["max_f1"]:7.3f} {f["auc_pr"]:7.3f} '
                         f'{f["recall_at_1"]:6.3f} {f["recall_at_100p"]:8.3f}')
    same = report['offline']['same_best_match_fraction']
    lines.append(f'same best match as offline: baseline {same["baseline"]:.3f}, '
                 f'filtered {same["filtered"]:.3f}')
    dec = report.get('decisions')
    if dec:
        ros, off = dec['ros'], dec['offline']
        lines.append(f'decisions ({dec["rule"]} rule, threshold {dec["threshold"]:.4g} '
                     f'{dec["source"]}): precision ROS {_precision(ros)} / offline '
                     f'{_precision(off)}, accepted {ros["accepted_fraction"]:.3f} / '
                     f'{off["accepted_fraction"]:.3f}, same decision '
                     f'{dec["same_decision_fraction"]:.3f}')
    return '\n'.join(lines)
