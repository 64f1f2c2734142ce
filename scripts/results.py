"""`make results`: accuracy of Feature Map Filtering on ../shared/datasets -> docs/results.md.

Sections:

- ``sweep``: every layer `fmap-vpr layers` offers, for each backbone with real weights, on
  all four pairings: baseline (all maps) and filtered (the paper's absolute delta 0.1 and the
  scale-free rule), in both metric families. The default backbone and layer are chosen
  from it by the protocol written in the report.
- ``paper``: the paper's layers (conv2..conv5 aliases) and the default layer per pairing,
  with PR curves and example frames, and the paper's published figures beside ours.
- ``resize``: Gardens Point before/after the antialiased resize.
- ``decisions``: what the recognition node accepts with every default (the threshold the
  calibration chose for precision 0.99, the sequence rule) on the four pairings and two
  protocols the defaults were not chosen on, beside the single-frame rule and the fixed
  threshold 0.1 the nodes used before; ``--only decisions`` runs just this section and
  rewrites its block of results.md.
- ``beyond``: the default backbone on all four pairings: the paper's method (absolute
  delta), the scale-free rule, self-tuning (``evaluate --auto``), Filter Early, Match Late
  (``evaluate --feml``), each single-frame and with sequence matching (``--sequence-length``),
  in both metric families; the recommendation is the best by the same protocol.

``--only tables`` rewrites just the per-pairing sections and "Beyond the paper" (the rows of
the layers they show, the default layer as the sweep chose it; the figures are kept): the
full run describes every layer of both backbones on every folder, this one 5 + 4 layers.

Descriptors are cached per backbone, dataset and layer under ``--cache`` (float32 .npy).
``--ray local|ADDRESS`` runs the sweep on Ray (docs/cluster.md): the images described on the
workers, one task per (layer, pairing), the same rows; ``--only sweep`` runs it alone.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import os
import platform
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get('FMAP_VPR_SHARED', REPO.parent / 'shared')) / 'datasets'
sys.path.insert(0, str(REPO))

from fmap_vpr.backbones import DEFAULT_BACKBONE, get_spec  # noqa: E402
from fmap_vpr.database import ReferenceDatabase  # noqa: E402
from fmap_vpr.evaluation import (  # noqa: E402
    evaluate_descriptors,
    evaluate_feml,
    select_calibration_pairs,
)
from fmap_vpr.extractor import FeatureExtractor  # noqa: E402
from fmap_vpr.groundtruth import GroundTruth  # noqa: E402
from fmap_vpr.images import list_images, read_image  # noqa: E402
from fmap_vpr.methods import (  # noqa: E402
    CalibrationPairs,
    MethodSettings,
    calibrate_auto,
    calibrate_feml,
)
from fmap_vpr.rerank import DEFAULT_LOCAL_LAYER, RerankSettings  # noqa: E402
from fmap_vpr.sequence import SequenceParams  # noqa: E402
from fmap_vpr.triplets import TrueReferences, find_true_references  # noqa: E402

BACKBONES = ('mobilenet_v2', 'efficientnet_lite0')  # the ones with real weights here
SCALE_FREE_DELTA = 1.0
SOFT_FACTOR = 4  # soft ground truth of the standard metrics: 4x the hard tolerance
LAYER_GROUP = 8  # layers described per pass over the images (bounds memory)


@dataclass(frozen=True)
class Pairing:
    """One evaluation: reference and query folders, frames, ground truth, window."""

    reference: str
    query: str
    calibration: slice
    test: slice
    tolerance: int | None  # frames; None: ground-truth file
    window: int
    ground_truth: str | None = None


PAIRINGS = {
    'gardens_point day_right->night_right': Pairing(
        'gardens_point/day_right', 'gardens_point/night_right', slice(0, 50), slice(50, None),
        2, 10),
    'gardens_point day_left->night_right': Pairing(
        'gardens_point/day_left', 'gardens_point/night_right', slice(0, 50), slice(50, None),
        2, 10),
    'nordland_tiny summer->winter': Pairing(
        'nordland_tiny/summer', 'nordland_tiny/winter', slice(1400, 1500, 2),
        slice(1500, 2500), 10, 10),
    'corridor ref->query': Pairing(
        'corridor/ref', 'corridor/query', slice(0, 50), slice(50, None), None, 5,
        'corridor/ground_truth.csv'),
}
#: The filtered configurations: (label, delta mode, delta).
RULES = (('abs', 'absolute', 0.1), ('rel', 'relative', SCALE_FREE_DELTA))
#: The paper's own figures (Hausler et al. 2018): Oxford RobotCar night vs day.
#: Sequence settings compared: N frames, contrast normalisation window.
SEQUENCES = {'seq10': SequenceParams(length=10, contrast_window=0),
             'seq10-lcn': SequenceParams(length=10, contrast_window=10)}
#: Candidate layers of self-tuning, as `evaluate --auto`.
AUTO_ALIASES = ('conv1', 'conv2', 'conv3', 'conv4', 'conv5')
#: Filter Early, Match Late layers (aliases): filter, extraction.
FEML_ALIASES = ('conv2', 'conv4')
#: The section scripts/selection.py writes (the default's selection): kept when regenerating.
SELECTION_BEGIN, SELECTION_END = '<!-- selection: scripts/selection.py -->', '<!-- /selection -->'
PAPER_FIGURES = (
    ('Oxford RobotCar night vs day', 'HybridNet', 'conv3', 0.56, 0.81, '199/384 (St Lucia)'),
    ('Oxford RobotCar night vs day', 'AlexNet (BVLC)', 'conv2', 0.41, 0.69, '62/256'),
)


# ------------------------------------------------------------------------------ descriptors
def folder_images(folder: str) -> list[Path]:
    """The image files of a shared dataset folder."""
    return list_images(SHARED / folder)


def cached_descriptors(backbone: str, folder: str, layers: list[str], cache: Path,
                       transform: str = '', log=print, ray: str | None = None,
                       ray_workers: int | None = None) -> dict[str, np.ndarray]:
    """Pooled descriptors of every image of ``folder`` for ``layers``, cached per layer.

    ``transform='lanczos4'`` shrinks the images to the network input with OpenCV's
    (aliasing) Lanczos first: the preprocessing before the antialiasing fix. With ``ray``
    (``local`` or a cluster address) the batches are described on Ray workers
    (:class:`fmap_vpr.cluster.RayDescriber`, one thread each): the same descriptors.
    """
    tag = f'{folder.replace("/", "_")}{"-" + transform if transform else ""}'
    root = cache / backbone / tag
    root.mkdir(parents=True, exist_ok=True)
    out = {}
    todo = []
    for layer in layers:
        path = root / f'{layer}.npy'
        if path.is_file():
            out[layer] = np.load(path)
        else:
            todo.append(layer)
    if not todo:
        return out
    paths = folder_images(folder)
    with contextlib.ExitStack() as stack:
        if ray:
            from fmap_vpr.cluster import RayDescriber

            factory = functools.partial(FeatureExtractor, backbone, batch_size=16,
                                        num_threads=1)
            extractor = stack.enter_context(RayDescriber(factory, ray, ray_workers, log=log))
        else:
            extractor = FeatureExtractor(backbone, batch_size=16)
        h, w = FeatureExtractor(backbone).input_size if transform else (0, 0)

        def batches():
            for b in range(0, len(paths), 64):
                images = [read_image(p) for p in paths[b:b + 64]]
                if transform == 'lanczos4':
                    images = [cv2.resize(im, (w, h), interpolation=cv2.INTER_LANCZOS4)
                              for im in images]
                yield images

        for start in range(0, len(todo), LAYER_GROUP):
            group = todo[start:start + LAYER_GROUP]
            t0 = time.time()
            parts: dict[str, list[np.ndarray]] = {layer: [] for layer in group}
            described = (extractor.map_batches(batches(), group) if ray else
                         (extractor.describe_layers(images, group) for images in batches()))
            for result in described:
                for layer, pooled in result.items():
                    parts[layer].append(pooled)
            for layer in group:
                out[layer] = np.concatenate(parts[layer])
                np.save(root / f'{layer}.npy', out[layer])
            log(f'  described {len(paths)} images of {folder} at {len(group)} {backbone} '
                f'layers in {time.time() - t0:.0f} s{" on Ray" if ray else ""}')
    return out


# ------------------------------------------------------------------------------ evaluation
def ground_truths(p: Pairing, num_queries: int, num_refs: int
                  ) -> tuple[GroundTruth, GroundTruth, float | None]:
    """Hard and soft ground truth of a pairing and the calibration-pair tolerance."""
    if p.ground_truth:
        gt = GroundTruth.from_file(SHARED / p.ground_truth, num_queries, num_refs)
        return gt, gt, None
    return (GroundTruth.from_frames(num_queries, num_refs, p.tolerance),
            GroundTruth.from_frames(num_queries, num_refs, SOFT_FACTOR * p.tolerance),
            p.tolerance)


def pairing_inputs(p: Pairing, num_queries: int, num_references: int
                   ) -> tuple[GroundTruth, GroundTruth, float | None, np.ndarray, np.ndarray,
                              TrueReferences]:
    """Ground truths, pair tolerance, calibration and test frames, true references.

    The protocol of every row of the report (and of the benchmarks' float16 table).
    """
    gt, soft, tolerance = ground_truths(p, num_queries, num_references)
    idx = np.arange(num_queries)
    calib, test = idx[p.calibration], idx[p.test]
    if p.ground_truth:
        found = find_true_references('ground_truth', ground_truth=gt.matrix,
                                     query_indices=calib)
    else:
        found = find_true_references('index', query_frames=calib,
                                     num_references=num_references)
    return gt, soft, tolerance, calib, test, found


def evaluate(name: str, backbone: str, layer: str, ref: np.ndarray, qry: np.ndarray,
             meta: dict, rules=RULES, pairing: Pairing | None = None) -> dict:
    """Baseline and filtered figures (both families) of one layer on one pairing.

    ``pairing``: instead of ``PAIRINGS[name]`` (a Ray worker gets it with the task).
    """
    p = PAIRINGS[name] if pairing is None else pairing
    gt, soft, tolerance, calib, test, found = pairing_inputs(p, len(qry), len(ref))
    db = ReferenceDatabase(ref, meta)
    row: dict = {'dataset': name, 'backbone': backbone, 'layer': layer,
                 'maps_total': int(ref.shape[1])}
    for label, mode, delta in rules:
        res = evaluate_descriptors(db, qry, gt, calib, test, found, window=p.window,
                                   delta=delta, delta_mode=mode, pair_tolerance=tolerance,
                                   soft_gt=soft, exclusion=max(p.window, p.tolerance or 0))
        row.setdefault('baseline', res.report['baseline'])
        row[label] = {**res.report['filtered'], 'maps_kept': res.report['maps_kept']}
        row.setdefault('curves', {})['baseline'] = _curve(res.baseline.curve)
        row['curves'][label] = _curve(res.filtered.curve)
        row.setdefault('fixed', {})[label] = fixed_examples(res, gt, test)
    return row


def _curve(curve) -> tuple[list[float], list[float]]:
    return curve.recall.tolist(), curve.precision.tolist()


def fixed_examples(res, gt: GroundTruth, test_idx, limit: int = 3) -> list[tuple[int, int, int]]:
    """(query, wrong baseline match, right filtered match) triples."""
    out = []
    for i, qi in enumerate(test_idx):
        b, f = int(res.baseline.best[i]), int(res.filtered.best[i])
        if not gt.matrix[qi, b] and gt.matrix[qi, f]:
            out.append((int(qi), b, f))
            if len(out) >= limit:
                break
    return out


def layer_score(row: dict) -> float:
    """The protocol's figure of one (layer, pairing): mean of six figures in [0, 1].

    Paper max F1, standard single-match AUC-PR and the strict standard R@1 (the hard match
    must beat its soft neighbours too, as when this ranking chose), for the baseline (all
    maps) and for the filtered descriptor (scale-free rule): both metric families, filtered
    and not, weighted alike.
    """
    parts = []
    for part in (row['baseline'], row['rel']):
        parts += [part['max_f1'], part['standard']['auc_pr_single'],
                  part['standard']['recall_at_1_strict']]
    return float(np.mean(parts))


def sweep(backbones, cache: Path, log=print, ray: str | None = None,
          ray_workers: int | None = None, pairings: dict[str, Pairing] | None = None,
          layers: dict[str, list[str]] | None = None) -> list[dict]:
    """Every layer of every backbone on every pairing.

    With ``ray`` (``local`` or a cluster address) the images are described on Ray workers
    and each (layer, pairing) evaluation is a Ray task (:func:`fmap_vpr.cluster.map_tasks`):
    the same rows, in the same order. ``pairings`` and ``layers`` (per backbone) restrict
    the sweep to a section.
    """
    pairings = PAIRINGS if pairings is None else pairings
    rows = []
    with contextlib.ExitStack() as stack:
        if ray:
            from fmap_vpr.cluster import map_tasks, session

            stack.enter_context(session(ray, ray_workers))
        for backbone in backbones:
            names = list(get_spec(backbone).layers) if layers is None else layers[backbone]
            meta = FeatureExtractor(backbone).metadata()
            folders = sorted({f for p in pairings.values() for f in (p.reference, p.query)})
            log(f'{backbone}: {len(names)} layers x {len(folders)} image folders')
            desc = {f: cached_descriptors(backbone, f, names, cache, log=log, ray=ray,
                                          ray_workers=ray_workers) for f in folders}
            tasks = []
            for layer in names:
                m = {**meta, 'layer': layer,
                     'num_maps': int(desc[folders[0]][layer].shape[1])}
                tasks += [(name, backbone, layer, desc[p.reference][layer],
                           desc[p.query][layer], m, RULES, p) for name, p in pairings.items()]
            if ray:
                done = map_tasks(evaluate, tasks, ray, ray_workers, log=log,
                                 label='evaluation', ship_module=True)
            else:
                done = [evaluate(*task) for task in tasks]
            for k, layer in enumerate(names):
                part = done[k * len(pairings):(k + 1) * len(pairings)]
                rows += part
                scores = [layer_score(r) for r in part]
                log(f'  {layer:22s} score {np.mean(scores):.3f} ('
                    + ', '.join(f'{s:.2f}' for s in scores) + ')')
    return rows


def ranking(rows: list[dict]) -> list[dict]:
    """(backbone, layer) by the protocol's score, best first, with the per-pairing parts."""
    table: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        table.setdefault((r['backbone'], r['layer']), []).append(r)
    out = []
    for (backbone, layer), rs in table.items():
        depth = list(get_spec(backbone).layers).index(layer)
        out.append({'backbone': backbone, 'layer': layer, 'depth': depth,
                    'maps': rs[0]['maps_total'],
                    'score': float(np.mean([layer_score(r) for r in rs])),
                    'per_pairing': {r['dataset']: layer_score(r) for r in rs}})
    return sorted(out, key=lambda e: -e['score'])


def choose_default(ranked: list[dict], margin: float = 0.01) -> dict:
    """The best-scoring layer, or an earlier (cheaper) one within ``margin`` of it."""
    best = ranked[0]
    near = [e for e in ranked if e['score'] >= best['score'] - margin
            and e['backbone'] == best['backbone']]
    return min(near, key=lambda e: e['depth'])


def resize_before_after(cache: Path, log=print) -> list[dict]:
    """Gardens Point day_right -> night_right with the old (aliasing) and the new resize."""
    name = 'gardens_point day_right->night_right'
    p = PAIRINGS[name]
    rows = []
    for backbone in BACKBONES:
        spec = get_spec(backbone)
        meta = FeatureExtractor(backbone).metadata()
        for layer in dict.fromkeys([spec.default_layer, spec.aliases['conv2'],
                                    spec.aliases['conv3']]):
            for transform in ('lanczos4', ''):
                ref = cached_descriptors(backbone, p.reference, [layer], cache, transform,
                                         log)[layer]
                qry = cached_descriptors(backbone, p.query, [layer], cache, transform,
                                         log)[layer]
                row = evaluate(name, backbone, layer, ref, qry,
                               {**meta, 'layer': layer, 'num_maps': int(ref.shape[1])},
                               rules=RULES[1:])
                row['resize'] = 'cv2 Lanczos4 (before)' if transform else 'antialiased (now)'
                rows.append(row)
                log(f'resize {row["resize"]:22s} {backbone} {layer}: R@1 '
                    f'{row["baseline"]["recall_at_1"]:.3f} -> {row["rel"]["recall_at_1"]:.3f}')
    return rows


# ------------------------------------------------------------------------------ decisions
#: Protocols the acceptance design and its defaults were not chosen on (the reverse
#: directions of two pairings); the defaults were chosen on Gardens Point day_left <->
#: day_right and Nordland sections 400:1500 and 2600:3500.
UNTUNED = {
    'gardens_point night_right->day_right': Pairing(
        'gardens_point/night_right', 'gardens_point/day_right', slice(0, 50),
        slice(50, None), 2, 10),
    'nordland_tiny winter->summer': Pairing(
        'nordland_tiny/winter', 'nordland_tiny/summer', slice(1400, 1500, 2),
        slice(1500, 2500), 10, 10),
}
DECISIONS_START = '## Decisions: what a navigation stack can act on'


def cached_local(backbone: str, folder: str, layer: str, cache: Path, log=print,
                 rows: np.ndarray | None = None) -> np.ndarray:
    """Local descriptors (N, H, W, C) float16 of the images of ``folder``, cached.

    ``rows`` (default: all) are described where the cached file does not hold them yet
    (its other rows stay zero: unit vectors never are); torch's (the OpenVINO graph's
    second output agrees, test_rerank_product.py).
    """
    path = cache / 'local' / backbone / f'{folder.replace("/", "_")}@{layer}.npy'
    files = folder_images(folder)
    full = np.load(path) if path.is_file() else None
    todo = np.arange(len(files)) if rows is None else np.asarray(rows, dtype=np.int64)
    if full is not None:
        todo = todo[~np.abs(full[todo, 0, 0, :].astype(np.float32)).any(axis=1)]
    if todo.size:
        extractor = FeatureExtractor(backbone, runtime='torch', batch_size=16)
        t0 = time.time()
        values = np.concatenate([extractor.local_descriptors(
            [read_image(files[i]) for i in todo[b:b + 64]], layer)
            for b in range(0, todo.size, 64)])
        if full is None:
            full = np.zeros((len(files), *values.shape[1:]), dtype=np.float16)
        full[todo] = values
        path.parent.mkdir(parents=True, exist_ok=True)
        np.save(path, full)
        log(f'  local {backbone} {layer}: {todo.size} images of {folder} in '
            f'{time.time() - t0:.0f} s')
    return full


def calibrated_decisions(p: Pairing, cache: Path, backbone: str = DEFAULT_BACKBONE, log=print,
                         rerank: RerankSettings | None = None) -> tuple:
    """Evaluate ``p`` with every default at the default layer, choosing the acceptance.

    ``rerank``: as ``evaluate --rerank`` (the acceptance thresholds and the decisions of a
    recognition node that re-ranks). Returns the evaluation (its report's ``decisions``),
    the database, the query descriptors, the hard ground truth and the test frames.
    """
    layer = get_spec(backbone).default_layer
    meta = FeatureExtractor(backbone, layer).metadata()
    ref = cached_descriptors(backbone, p.reference, [layer], cache, log=log)[layer]
    qry = cached_descriptors(backbone, p.query, [layer], cache, log=log)[layer]
    gt, soft, tolerance, calib, test, found = pairing_inputs(p, len(qry), len(ref))
    db = ReferenceDatabase(ref, {**meta, 'layer': layer, 'num_maps': int(ref.shape[1])})
    query_local = None
    if rerank is not None:
        db = db.with_local(cached_local(backbone, p.reference, rerank.layer, cache, log),
                           rerank.layer)
        query_local = cached_local(backbone, p.query, rerank.layer, cache, log)
    res = evaluate_descriptors(db, qry, gt, calib, test, found, window=p.window,
                               pair_tolerance=tolerance, soft_gt=soft,
                               exclusion=max(p.window, p.tolerance or 0),
                               target_precision=0.99, rerank=rerank, query_local=query_local)
    return res, db, qry, gt, test


def decisions(cache: Path, log=print, rerank: bool = False) -> dict:
    """The report's ``decisions`` per pairing, as ``evaluate --json`` writes them.

    ``rerank``: with the default network's local layer (see :func:`calibrated_decisions`).
    """
    backbone = DEFAULT_BACKBONE
    settings = RerankSettings(DEFAULT_LOCAL_LAYER) if rerank else None
    out = {}
    for name, p in {**PAIRINGS, **UNTUNED}.items():
        t0 = time.time()
        res, *_ = calibrated_decisions(p, cache, backbone, log, settings)
        entries = [{k: v for k, v in e.items() if k != 'per_query'}
                   for e in res.report['decisions']]
        out[name] = {'untuned': name in UNTUNED, 'acceptance': res.report['acceptance'],
                     'entries': entries, 'seconds': time.time() - t0,
                     'recall_at_1': res.report['filtered']['recall_at_1'],
                     'rerank': None if settings is None else settings.as_dict()}
        log(f'decisions {name}: ' + '; '.join(
            f'{e["name"]} precision {_nan0(e["precision"]):.3f} accepted '
            f'{e["accepted_fraction"]:.2f}' for e in entries))
    return out


RERANK_DECISIONS_START = '## Decisions with re-ranking (the nodes\' `rerank`)'
#: The rules compared with and without re-ranking.
RERANK_RULES = ('sequence, calibrated', 'single frame, calibrated')


def rerank_decisions_lines(off: dict, on: dict) -> list[str]:
    """The section comparing the decisions without and with re-ranking, per pairing."""
    layer = next(iter(on.values()))['rerank']['layer']
    lines = [RERANK_DECISIONS_START, '',
             'The same runs as "Decisions" (every default; thresholds chosen by the '
             'calibration for precision 0.99), once as a node with `rerank: never` and once '
             f'with re-ranking (a database built with `build-db --local {layer}`, the nodes\' '
             '`rerank: auto`): the 10 most similar references of each frame get 0.5 x the '
             'spatially consistent mutual-nearest-neighbour score of the local descriptors, '
             'the single-frame rule (and the sequence rule\'s single-frame warm-up) decides '
             'on those re-ranked qualities, the sequence rule on the plain similarities (a '
             'sequence\'s sum would mix lifted shortlists with plain entries), and the '
             'calibration chooses each rule\'s threshold on the qualities that rule '
             'thresholds. `scripts/results.py --only '
             'decisions --rerank` (`fmap_vpr.rerank`; the decisions are '
             '`evaluate --rerank`\'s).', '',
             '| pairing | rule | precision off -> on | accepted off -> on | FA/1000 off -> on |',
             '|---|---|---|---|---|']
    for name, d in on.items():
        label = f'{name} *(untuned)*' if d['untuned'] else name
        before = {e['name']: e for e in off[name]['entries']}
        for e in d['entries']:
            if e['name'] not in RERANK_RULES:
                continue
            b = before[e['name']]
            which = '**default**: ' if e['default'] else ''
            lines.append(
                f'| {label} | {which}{e["name"]} | {_p(b["precision"])} -> '
                f'{_p(e["precision"])} | {b["accepted_fraction"]:.3f} -> '
                f'{e["accepted_fraction"]:.3f} | {b["false_accepts_per_1000"]:.1f} -> '
                f'{e["false_accepts_per_1000"]:.1f} |')
    lines.append('')
    return lines


def _p(v: float | None) -> str:
    return 'none accepted' if v is None else f'{v:.3f}'


#: The rows of the "Decisions" table: two befores, the default, the single-frame rule.
DECISION_ROWS = ('single frame, fixed 0.1', 'sequence, calibrated, no on-track threshold',
                 'sequence, calibrated', 'single frame, calibrated')


def decisions_lines(dec: dict) -> list[str]:
    """The "Decisions" section: before (fixed 0.1, single frame) and after (defaults)."""
    lines = [DECISIONS_START, '',
             'The recognition node accepts a frame\'s best place when its quality is at '
             'most a threshold; a navigation stack relocalises on it. Before: the single-'
             'frame rule at the fixed threshold 0.1. Now (every default, no threshold '
             'given): the sequence rule (10 frames; while it warms up, the first two '
             'frames on their own, the next ones on the partial sequence) at the threshold '
             'the calibration chose for precision 0.99 from its own '
             'pairs and impostors (`fmap_vpr.acceptance`; no test frame). Each figure comes '
             'from `evaluate --json`\'s `decisions` (the node\'s own `recognise_frame`, '
             'frame by frame); precision on the hard ground truth; FA/1000 = false '
             'accepts per 1000 test frames. The design and its constants were chosen on '
             'Gardens Point day_left <-> day_right and Nordland sections 400:1500 and '
             '2600:3500; the rows marked *untuned* were not used to choose it. One '
             'exception: the continuity check of the sequence rule (the best must continue '
             'the previous frame\'s) was added after a first run of this table, and checked '
             'for harm on the tuning sets only; without it the default\'s precision was '
             '0.979 (GP day_right->night_right), 0.990 (Nordland summer->winter) and 0.965 '
             '(Nordland winter->summer). The warm-up on partial sequences was chosen on '
             'Gardens Point day_left <-> day_right (accepted 0.673 -> 0.687 and 0.647 -> '
             '0.680, no false accept; on the Nordland tuning sections it changed nothing: '
             '0.755 and 0.000 accepted; `fmap_vpr.pipeline.WARM_UP_SEQUENCE_FRAMES`). The '
             'per-frame decisions of GP day_right->night_right were looked at to locate its '
             'two false accepts then (frames 192 and 193 matched to references 150 and 151: '
             'a sequence that continues along a wrong stretch at the route\'s end); the '
             'relocalisation check that answers that failure mode in general (an accepted '
             'place off the track of the accepted decisions must hold for 5 frames or pass '
             'the single-frame threshold; `fmap_vpr.decisions.PlaceTrack`) was chosen on '
             'the tuning protocols alone (those above, and Nordland winter->summer on the '
             'same sections), by running every variant with its thresholds scaled x1 to x5 '
             'to get false accepts to count: at the calibrated thresholds it changed no '
             'decision there; at x1.5 to x5 it removed 64 of 66 false accepts for 0 to 5.3 '
             '(median 0.7) points fewer accepted frames (`scripts/decision_tuning.py`). '
             'The on-track threshold (a full sequence whose best lies on the track of the '
             'newest accepted place, at most one sequence length after it, is held to a '
             'looser threshold the calibration derives: such a best is wrong only when a '
             'wrong match lands in that narrow region, so each wrong-by-construction quality '
             'counts with region width / database size, a wrong calibration sequence that '
             'lands there in full; `fmap_vpr.acceptance.choose_on_track`, docs/method.md '
             'section 8) was designed and checked on the tuning protocols alone '
             '(`scripts/decision_tuning.py --on-track`): with the right calibration '
             'sequences as the only candidate thresholds (as for the ordinary threshold) it '
             'left Nordland unchanged (its composed calibration sequences all lie below the '
             'ordinary threshold), so every quality seen became a candidate; then accepted '
             '0.687 -> 0.867 and 0.680 -> 0.873 (GP day_left->day_right, day_right->'
             'day_left), 0.755 -> 0.830 and 0.754 -> 0.832 (Nordland 400:1500 summer->winter, '
             'winter->summer), 0 -> 0 on 2600:3500 (no sequence threshold reaches the target '
             'there, so no track forms), with no false accept with or without it. "before: '
             'sequence, calibrated, no on-track threshold" is the previous default, run here '
             'in the same run.',
             '',
             '| pairing | rule | threshold (source) | precision | accepted | FA/1000 |',
             '|---|---|---|---|---|---|']
    for name, d in dec.items():
        label = f'{name} *(untuned)*' if d['untuned'] else name
        for e in d['entries']:
            if e['name'] not in DECISION_ROWS:
                continue
            which = ('**default**: ' if e['default'] else
                     'before: ' if e['name'] in DECISION_ROWS[:2] else '') + e['name']
            thr = (f'{e["threshold"]:.4g} / single {e["single_threshold"]:.4g}'
                   if e['rule'] == 'sequence' else f'{e["threshold"]:.4g}')
            if e['rule'] == 'sequence' and e.get('on_track_thresholds'):
                track = e['on_track_thresholds']
                thr += f' / on track {track[0]:.4g} .. {track[-1]:.4g}'
            on = e.get('accepted_on_track', 0.0)
            lines.append(f'| {label} | {which} | {thr} ({e["threshold_source"]}) | '
                         f'{"-" if e["precision"] is None else _f(e["precision"])} | '
                         f'{e["accepted_fraction"]:.3f}' + (f' ({on:.3f} on track)' if on
                                                            else '') + ' | '
                         f'{e["false_accepts_per_1000"]:.1f} |')
    tuned = [d for d in dec.values() if not d['untuned']]
    defaults = [next(e for e in d['entries'] if e['default']) for d in tuned]
    lines += ['', f'Defaults on the four pairings: precision of accepted >= 0.99 on '
              f'{sum(_nan0(e["precision"]) >= 0.99 for e in defaults)}'
              f' of 4 (min {min(_nan0(e["precision"]) for e in defaults):.3f}), mean '
              f'accepted fraction {np.mean([e["accepted_fraction"] for e in defaults]):.3f} '
              '(target 0.75).', '']
    return lines


def _nan0(v: float | None) -> float:
    """A precision, 1 when nothing was accepted (no false accept)."""
    return 1.0 if v is None else v


# ------------------------------------------------------------------------------ beyond
def _methods_row(label: str, res, sequence_label: str, kept: str) -> list[dict]:
    """Single-frame and sequence rows of one evaluation (filtered side) and its baseline."""
    rep = res.report
    rows = [{'method': label, 'matching': 'single frame', 'maps': kept,
             **_figures(rep['filtered'])}]
    if 'sequence' in rep:
        rows.append({'method': label, 'matching': sequence_label, 'maps': kept,
                     **_figures(rep['sequence']['filtered'])})
    return rows


def _figures(f: dict) -> dict:
    return {'max_f1': f['max_f1'], 'recall_at_1': f['recall_at_1'],
            'auc_single': f['standard']['auc_pr_single'],
            'std_recall_at_1': f['standard']['recall_at_1'],
            'std_recall_at_1_strict': f['standard']['recall_at_1_strict'],
            'recall_at_100p': f['standard']['recall_at_100p_single']}


def beyond_paper(default: dict, cache: Path, log=print) -> dict:
    """Paper vs scale-free vs self-tuning vs FEML, single frame vs sequence, per pairing."""
    backbone, layer = default['backbone'], default['layer']
    spec = get_spec(backbone)
    auto_layers = list(dict.fromkeys(spec.aliases[a] for a in AUTO_ALIASES
                                     if a in spec.aliases))
    filter_layer, extraction_layer = (spec.aliases[a] for a in FEML_ALIASES)
    layers = list(dict.fromkeys([layer, *auto_layers, filter_layer, extraction_layer]))
    meta = FeatureExtractor(backbone, layer).metadata()
    out: dict = {'backbone': backbone, 'layer': layer, 'auto_layers': auto_layers,
                 'feml': [filter_layer, extraction_layer],
                 'sequences': {k: v.as_dict() for k, v in SEQUENCES.items()}, 'pairings': {}}
    for name, p in PAIRINGS.items():
        ref = cached_descriptors(backbone, p.reference, layers, cache, log=log)
        qry = cached_descriptors(backbone, p.query, layers, cache, log=log)
        gt, soft, tolerance, calib, test, found = pairing_inputs(p, len(qry[layer]),
                                                                 len(ref[layer]))
        common = dict(window=p.window, pair_tolerance=tolerance, soft_gt=soft,
                      exclusion=max(p.window, p.tolerance or 0))
        rows: list[dict] = []
        db = ReferenceDatabase(ref[layer], {**meta, 'layer': layer,
                                            'num_maps': int(ref[layer].shape[1])})
        total = int(ref[layer].shape[1])
        for seq_label, seq in SEQUENCES.items():
            paper = evaluate_descriptors(db, qry[layer], gt, calib, test, found, delta=0.1,
                                         delta_mode='absolute', sequence=seq, **common)
            rel = evaluate_descriptors(db, qry[layer], gt, calib, test, found,
                                       delta=SCALE_FREE_DELTA, delta_mode='relative',
                                       sequence=seq, **common)
            if seq_label == 'seq10':
                rows.append({'method': 'all maps (no filtering)', 'matching': 'single frame',
                             'maps': f'{total}/{total}',
                             **_figures(paper.report['baseline'])})
            rows.append({'method': 'all maps (no filtering)', 'matching': seq_label,
                         'maps': f'{total}/{total}',
                         **_figures(paper.report['sequence']['baseline'])})
            for label, res in (('paper (absolute delta 0.1)', paper),
                               (f'scale-free (relative delta {SCALE_FREE_DELTA:g})', rel)):
                kept = f'{res.report["maps_kept"]}/{total}'
                part = _methods_row(label, res, seq_label, kept)
                rows += part if seq_label == 'seq10' else part[1:]
        # self-tuning: layer and rule from the calibration pairs alone
        multi = ReferenceDatabase(ref[auto_layers[0]], {**meta, 'layer': auto_layers[0]},
                                  other_layers={k: ref[k] for k in auto_layers[1:]})
        frames, refs, pairs = select_calibration_pairs(calib, found, tolerance)
        pairs = CalibrationPairs({k: qry[k][frames] for k in auto_layers}, refs,
                                 truth=gt.matrix[frames])
        auto = calibrate_auto(pairs, multi, MethodSettings(
            'auto', seed=0, exclusion=common['exclusion'], window=p.window,
            layers=auto_layers))
        choice = auto.auto
        chosen = choice.chosen.layer
        for seq_label, seq in SEQUENCES.items():
            res = evaluate_descriptors(multi.for_layer(chosen), qry[chosen], gt, calib, test,
                                       found, mask=choice.mask, sequence=seq, **common)
            # one method label on every pairing (the ranking averages over pairings); the
            # choice it made goes with the maps
            kept = (f'{choice.mask.kept.size}/{choice.mask.num_maps} of {chosen}, '
                    f'{choice.chosen.rule.label}')
            part = _methods_row('self-tuning', res, seq_label, kept)
            rows += part if seq_label == 'seq10' else part[1:]
        # Filter Early, Match Late
        filter_db = ReferenceDatabase(ref[filter_layer], {**meta, 'layer': filter_layer})
        mask = calibrate_feml(CalibrationPairs({filter_layer: qry[filter_layer][frames]}, refs),
                              filter_db, MethodSettings(
                                  'feml', delta=SCALE_FREE_DELTA, delta_mode='relative', seed=0,
                                  exclusion=common['exclusion'],
                                  layers=(filter_layer, extraction_layer))).mask
        zeroed = zeroed_descriptors(backbone, mask, [p.reference, p.query], cache, log)
        plain_meta = {**meta, 'layer': extraction_layer,
                      'num_maps': int(ref[extraction_layer].shape[1])}
        for seq_label, seq in SEQUENCES.items():
            res = evaluate_feml(ReferenceDatabase(ref[extraction_layer], plain_meta),
                                qry[extraction_layer],
                                ReferenceDatabase(zeroed[p.reference], plain_meta),
                                zeroed[p.query], gt, frames, test, mask, window=p.window,
                                soft_gt=soft, pairs=pairs, sequence=seq)
            kept = (f'{mask.kept.size}/{mask.num_maps} of {filter_layer} kept, '
                    f'{extraction_layer} matched')
            plain = f'all maps at {extraction_layer} (FEML baseline)'
            if seq_label == 'seq10':
                rows.append({'method': plain, 'matching': 'single frame', 'maps': 'all',
                             **_figures(res.report['baseline'])})
            rows.append({'method': plain, 'matching': seq_label, 'maps': 'all',
                         **_figures(res.report['sequence']['baseline'])})
            part = _methods_row('Filter Early, Match Late', res, seq_label, kept)
            rows += part if seq_label == 'seq10' else part[1:]
        out['pairings'][name] = {'rows': rows, 'auto_why': choice.why,
                                 'auto_layer': chosen, 'auto_rule': choice.chosen.rule.label}
        log(f'beyond {name}: ' + '; '.join(f'{r["method"]} {r["matching"]} max F1 '
                                            f'{r["max_f1"]:.3f}' for r in rows))
    out['ranking'] = beyond_ranking(out['pairings'])
    return out


def beyond_score(row: dict) -> float:
    """The protocol's figure of one method: mean of paper max F1, std AUC single, strict R@1.

    The strict standard R@1, as when the recommendation was first made.
    """
    return float(np.mean([row['max_f1'], row['auc_single'], row['std_recall_at_1_strict']]))


def beyond_ranking(pairings: dict) -> list[dict]:
    """(method, matching) by the mean score over the pairings, best first; wins counted."""
    table: dict[tuple[str, str], dict[str, float]] = {}
    for name, entry in pairings.items():
        for r in entry['rows']:
            table.setdefault((r['method'], r['matching']), {})[name] = beyond_score(r)
    best_of = {name: max(v[name] for v in table.values()) for name in pairings}
    out = [{'method': m, 'matching': k, 'score': float(np.mean(list(v.values()))),
            'per_pairing': v, 'best_on': [n for n in pairings if v[n] >= best_of[n] - 1e-12]}
           for (m, k), v in table.items()]
    return sorted(out, key=lambda e: -e['score'])


def zeroed_descriptors(backbone: str, mask, folders: list[str], cache: Path,
                       log=print) -> dict[str, np.ndarray]:
    """Descriptors at the mask's extraction layer by the network with its maps zeroed."""
    extractor = FeatureExtractor(backbone, mask.extraction_layer, batch_size=16,
                                 zeroed=mask.zeroed_maps())
    out = {}
    for folder in folders:
        path = cache / backbone / 'feml' / f'{folder.replace("/", "_")}-{mask.fingerprint}.npy'
        if path.is_file():
            out[folder] = np.load(path)
            continue
        t0 = time.time()
        paths = folder_images(folder)
        parts = [extractor.describe([read_image(x) for x in paths[b:b + 64]])
                 for b in range(0, len(paths), 64)]
        out[folder] = np.concatenate(parts)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.save(path, out[folder])
        log(f'  described {len(paths)} images of {folder} with {mask.label} zeroed in '
            f'{time.time() - t0:.0f} s')
    return out


def beyond_lines(beyond: dict) -> list[str]:
    """The report section of :func:`beyond_paper`."""
    seq = beyond['sequences']
    lines = ['## Beyond the paper: sequences, self-tuning, Filter Early, Match Late', '',
             f'Default backbone {beyond["backbone"]} `{beyond["layer"]}` on every pairing, the '
             'same calibration frames and test frames as above. Methods: the paper\'s '
             'absolute delta 0.1; the scale-free rule; self-tuning (layer among '
             + ', '.join(f'`{x}`' for x in beyond['auto_layers']) + ' and stop rule chosen '
             'by 5-fold cross-validation over the calibration pairs alone, `evaluate --auto`); '
             f'Filter Early, Match Late (filter `{beyond["feml"][0]}`, extraction '
             f'`{beyond["feml"][1]}`, maps removed in > 66% of the triplets zeroed, one hard '
             'and four random negatives, scale-free rule; `evaluate --feml`). Matching: '
             'single frame, or sequences ("seq10": 10 frames, velocities 0.8..1.2 references '
             'per frame, no contrast normalisation; "seq10-lcn": the same with local contrast '
             f'normalisation over {seq["seq10-lcn"]["contrast_window"]} references; '
             '`evaluate --sequence-length 10 [--contrast-window R]`). Score = mean of paper '
             'max F1, standard single-match AUC-PR and the strict standard R@1.', '']
    ranking = beyond['ranking']
    best = ranking[0]
    everywhere = len(best['best_on']) == len(PAIRINGS)
    lines += [f'**Recommendation: {best["method"]}, {best["matching"]}** (mean score '
              f'{best["score"]:.3f}; best on {len(best["best_on"])} of {len(PAIRINGS)} '
              f'pairings{"" if everywhere else ": " + ", ".join(best["best_on"])}).', '',
              '| rank | method | matching | score | ' + ' | '.join(PAIRINGS) + ' |',
              '|---|---|---|---|' + '---|' * len(PAIRINGS)]
    for i, e in enumerate(ranking, 1):
        lines.append(f'| {i} | {e["method"]} | {e["matching"]} | {e["score"]:.3f} | '
                     + ' | '.join(f'{e["per_pairing"][n]:.3f}' for n in PAIRINGS) + ' |')
    lines.append('')
    for name, entry in beyond['pairings'].items():
        lines += [f'### {name}', '', f'Self-tuning chose {entry["auto_why"]}.', '',
                  '| method | matching | maps | max F1 | R@1 | std AUC single | std R@1 | '
                  'strict R@1 | std R@100%P |', '|---|---|---|---|---|---|---|---|---|']
        for r in entry['rows']:
            lines.append(f'| {r["method"]} | {r["matching"]} | {r["maps"]} | '
                         f'{_f(r["max_f1"])} | {_f(r["recall_at_1"])} | {_f(r["auc_single"])} '
                         f'| {_f(r["std_recall_at_1"])} | {_f(r["std_recall_at_1_strict"])} | '
                         f'{_f(r["recall_at_100p"])} |')
        lines.append('')
    return lines


# ------------------------------------------------------------------------------ report
def cpu_model() -> str:
    """Return the CPU model name (Linux), else the architecture."""
    try:
        for line in Path('/proc/cpuinfo').read_text().splitlines():
            if line.startswith('model name'):
                return line.split(':', 1)[1].strip()
    except OSError:
        pass
    return platform.machine()


def _f(x: float) -> str:
    return f'{x:.3f}'


def figure_table(rows: list[dict], default: tuple[str, str]) -> list[str]:
    """Rows of baseline / abs / rel in both families for one pairing."""
    lines = ['| backbone | layer | maps kept abs / rel | max F1 base / abs / rel | '
             'R@1 base / abs / rel | AUC-PR(paper) base / rel | std AUC multi base / rel | '
             'std AUC single base / rel | std R@1 base / rel | strict R@1 base / rel | '
             'std R@5 base / rel | std R@100%P base / rel |', '|' + '---|' * 12]
    for r in rows:
        b, a, s = r['baseline'], r['abs'], r['rel']
        mark = ' **(default)**' if (r['backbone'], r['layer']) == default else ''
        lines.append(
            f'| {r["backbone"]} | `{r["layer"]}`{mark} | {a["maps_kept"]}/{r["maps_total"]} / '
            f'{s["maps_kept"]}/{r["maps_total"]} | {_f(b["max_f1"])} / {_f(a["max_f1"])} / '
            f'{_f(s["max_f1"])} | {_f(b["recall_at_1"])} / {_f(a["recall_at_1"])} / '
            f'{_f(s["recall_at_1"])} | {_f(b["auc_pr"])} / {_f(s["auc_pr"])} | '
            f'{_f(b["standard"]["auc_pr_multi"])} / {_f(s["standard"]["auc_pr_multi"])} | '
            f'{_f(b["standard"]["auc_pr_single"])} / {_f(s["standard"]["auc_pr_single"])} | '
            f'{_f(b["standard"]["recall_at_1"])} / {_f(s["standard"]["recall_at_1"])} | '
            f'{_f(b["standard"]["recall_at_1_strict"])} / '
            f'{_f(s["standard"]["recall_at_1_strict"])} | '
            f'{_f(b["standard"]["recall_at_5"])} / {_f(s["standard"]["recall_at_5"])} | '
            f'{_f(b["standard"]["recall_at_100p_single"])} / '
            f'{_f(s["standard"]["recall_at_100p_single"])} |')
    return lines


def _intro_lines() -> list[str]:
    """Title, machine and the protocol of every row."""
    return ['# Results: Feature Map Filtering on the shared datasets', '',
            'Regenerate with `make results` (`scripts/results.py`: this file, the figures in '
            '`docs/results/`; the raw figures go to `docs/results/results.json`, not tracked); '
            'some sections alone with `scripts/results.py --only decisions|tables`.',
            f'Machine: {cpu_model()}, {os.cpu_count()} CPU cores, '
            f'{platform.python_implementation()} {platform.python_version()}, torch '
            f'{torch.__version__}; generated {time.strftime("%Y-%m-%d")}. Only networks '
            'whose real ImageNet weights are installed here (MobileNetV2, '
            'EfficientNet-Lite0) are measured; no figure here is a HybridNet or AlexNet one.',
            '', 'Protocol of every row: calibration on the query frames listed per pairing '
            '(before the evaluated section; true reference = same frame, or the '
            'ground-truth file; pairs without a true reference within the tolerance are '
            'rejected; one random negative outside the window, seed 0), then single-frame '
            'matching of every test query against all references. Two metric families:',
            '', '- **paper** (Hausler et al.): accept when quality <= threshold; TP/FP/FN/TN '
            'as the reference code, so recall always reaches 1; max F1 and AUC over the '
            'exact threshold sweep, R@1 of the best match.',
            '- **standard** (VPR_Tutorial conventions): the cosine-similarity matrix; hard '
            f'ground truth = the tolerance, soft = {SOFT_FACTOR}x it (pairs in between are '
            'ignored); AUC-PR of multi-match (every entry) and single-best-match curves, '
            'R@K as VPR_Tutorial\'s `recallAtK` (the pairs true only in the soft ground truth '
            'set to min(S) first), the strict R@1 (the hard match must beat those too; the '
            'scores below use it), recall at 100% precision (single).', '',
            '"abs" = the paper\'s absolute delta 0.1; "rel" = the scale-free rule, delta '
            f'{SCALE_FREE_DELTA}; "base" = all maps.', '']


def _default_lines(ranked: list[dict], default: dict) -> list[str]:
    """The protocol of the default choice and the top of the ranking."""
    chosen = (default['backbone'], default['layer'])
    lines = ['## Every layer on the four pairings (the earlier choice of the default)', '',
             'This ranking chose on the same pairings it reports, and its score includes the '
             'single-match AUC that soft ground truth inflates: it is kept as a sweep of the '
             'layers, not as a protocol (the default is chosen on selection data, section '
             'above). For every layer `fmap-vpr layers` lists, of both backbones, on all '
             'four pairings, the mean of six figures in [0, 1]: paper max F1, standard '
             'single-match AUC-PR and standard R@1, each for the baseline and for the '
             'filtered descriptor (scale-free rule). The layers are ranked by the mean over '
             'the four pairings; the top one (or an earlier layer of the same backbone '
             'within 0.01 of it) is shown as the default.', '',
             f'**Default: {default["backbone"]} `{default["layer"]}` '
             f'({default["maps"]} maps), score {default["score"]:.3f}.**', '',
             '| rank | backbone | layer | maps | score | ' + ' | '.join(PAIRINGS) + ' |',
             '|---|---|---|---|---|' + '---|' * len(PAIRINGS)]
    for i, e in enumerate(ranked[:12], 1):
        mark = ' **(default)**' if (e['backbone'], e['layer']) == chosen else ''
        lines.append(f'| {i} | {e["backbone"]} | `{e["layer"]}`{mark} | {e["maps"]} | '
                     f'{e["score"]:.3f} | '
                     + ' | '.join(f'{e["per_pairing"][n]:.3f}' for n in PAIRINGS) + ' |')
    for backbone in BACKBONES:
        mine = [e for e in ranked if e['backbone'] == backbone]
        lines += ['', f'Best {backbone} layer: `{mine[0]["layer"]}` ({mine[0]["score"]:.3f}); '
                  f'its {len(mine)} layers range {min(e["score"] for e in mine):.3f} to '
                  f'{mine[0]["score"]:.3f}.']
    return [*lines, '']


def _resize_lines(resize: list[dict]) -> list[str]:
    """Gardens Point before and after the antialiased resize."""
    lines = ['## Before and after the antialiased resize (Gardens Point day_right -> '
             'night_right)', '',
             'The same frames shrunk from 960x540 to 224x224 with OpenCV\'s Lanczos4 (no '
             'low-pass: aliasing) and with the antialiased resize now used everywhere.', '',
             '| backbone | layer | resize | max F1 base / rel | R@1 base / rel | '
             'std AUC single base / rel |', '|---|---|---|---|---|---|']
    for r in resize:
        b, s = r['baseline'], r['rel']
        lines.append(f'| {r["backbone"]} | `{r["layer"]}` | {r["resize"]} | '
                     f'{_f(b["max_f1"])} / {_f(s["max_f1"])} | {_f(b["recall_at_1"])} / '
                     f'{_f(s["recall_at_1"])} | {_f(b["standard"]["auc_pr_single"])} / '
                     f'{_f(s["standard"]["auc_pr_single"])} |')
    return [*lines, '']


def _paper_lines(rows: list[dict], chosen: tuple[str, str]) -> list[str]:
    """The paper's published figures beside the default's."""
    lines = ['## The paper\'s figures beside ours', '',
             'The paper evaluated HybridNet and BVLC AlexNet (Caffe weights, not available '
             'here) on St Lucia, Nordland and Oxford RobotCar; only the shared datasets are '
             'on this machine. Max F1 base -> filtered:', '',
             '| source | dataset | network | layer | max F1 base -> filtered | maps kept |',
             '|---|---|---|---|---|---|']
    for ds, net, layer, base, filt, kept in PAPER_FIGURES:
        lines.append(f'| paper | {ds} | {net} | {layer} | {base:.2f} -> {filt:.2f} | {kept} |')
    for name in PAIRINGS:
        r = next(x for x in rows if x['dataset'] == name and (x['backbone'], x['layer'])
                 == chosen)
        lines.append(f'| ours (default) | {name} | {r["backbone"]} | `{r["layer"]}` | '
                     f'{r["baseline"]["max_f1"]:.2f} -> {r["rel"]["max_f1"]:.2f} (rel), '
                     f'{r["abs"]["max_f1"]:.2f} (abs) | {r["rel"]["maps_kept"]}/'
                     f'{r["maps_total"]} (rel) |')
    return [*lines, '']


def _pr_figure(plt, d: dict, name: str, path: Path) -> None:
    """PR curves (paper protocol) of one row: all maps and both filtering rules."""
    fig, ax = plt.subplots(figsize=(4.5, 3.6), dpi=100)
    labels = {'baseline': 'all maps', 'abs': 'filtered, abs', 'rel': 'filtered, rel'}
    for k, label in labels.items():
        rec, prec = d['curves'][k]
        order = np.argsort(rec, kind='stable')
        ax.plot(np.asarray(rec)[order], np.asarray(prec)[order],
                label=f'{label} (max F1 {d[k]["max_f1"]:.2f})')
    ax.set_xlabel('recall')
    ax.set_ylabel('precision')
    ax.set_ylim(0, 1.02)
    ax.set_title(f'{name}: {d["backbone"]} {d["layer"]} (paper protocol)', fontsize=7)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _examples_figure(plt, ex: dict, p: Pairing, path: Path) -> None:
    """Queries that filtering matches right and all maps wrong, with both references."""
    refs, qs = folder_images(p.reference), folder_images(p.query)
    trip = ex['fixed']['rel'][:3]
    fig, axes = plt.subplots(len(trip), 3, figsize=(7.5, 1.9 * len(trip)), dpi=100,
                             squeeze=False)
    for row_axes, (qi, b, f) in zip(axes, trip):
        for ax, (img, title) in zip(row_axes, (
                (read_image(qs[qi]), f'query {qi}'),
                (read_image(refs[b]), f'all maps: ref {b} (wrong)'),
                (read_image(refs[f]), f'filtered: ref {f} (right)'))):
            ax.imshow(img)
            ax.set_title(title, fontsize=7)
            ax.axis('off')
    fig.suptitle(f'{ex["backbone"]} {ex["layer"]} (scale-free rule)', fontsize=8)
    fig.tight_layout()
    fig.savefig(path, pil_kwargs={'quality': 70})
    plt.close(fig)


def _pairing_lines(plt, name: str, p: Pairing, rows: list[dict], chosen: tuple[str, str],
                   fig_dir: Path) -> list[str]:
    """One pairing: the paper's layers and the default, PR curves, fixed examples."""
    keep = {chosen}
    for backbone in BACKBONES:
        spec = get_spec(backbone)
        keep |= {(backbone, spec.aliases[a]) for a in ('conv2', 'conv3', 'conv4', 'conv5')}
    sel = [r for r in rows if r['dataset'] == name and (r['backbone'], r['layer']) in keep]
    tol = f'file {p.ground_truth}' if p.ground_truth else f'{p.tolerance} frames'
    lines = [f'## {name}', '',
             f'Reference `{p.reference}`, query `{p.query}`, calibration '
             f'`{p.calibration.start}:{p.calibration.stop}'
             f'{":" + str(p.calibration.step) if p.calibration.step else ""}`, test '
             f'`{p.test.start}:{p.test.stop or ""}`, tolerance {tol}, window {p.window}. '
             'Layers: conv2..conv5 of each backbone and the default.', '']
    lines += figure_table(sel, chosen)
    slug = name.split()[0] + '_' + name.split()[1].replace('->', '_to_')
    if plt is not None:
        _pr_figure(plt, next(r for r in sel if (r['backbone'], r['layer']) == chosen), name,
                   fig_dir / f'{slug}_pr.png')
    lines += ['', f'![PR curves of the default](results/{slug}_pr.png)']
    ex = next((r for r in sel if r['fixed'].get('rel')), None)
    if ex is not None:
        if plt is not None:
            _examples_figure(plt, ex, p, fig_dir / f'{slug}_examples.jpg')
        lines.append(f'![filtering fixes these matches](results/{slug}_examples.jpg)')
    return [*lines, '']


def table_layers(default: tuple[str, str]) -> dict[str, list[str]]:
    """The layers of the per-pairing tables: conv2..conv5 of each backbone and the default."""
    out = {}
    for backbone in BACKBONES:
        spec = get_spec(backbone)
        names = [spec.aliases[a] for a in ('conv2', 'conv3', 'conv4', 'conv5')]
        if backbone == default[0]:
            names.append(default[1])
        out[backbone] = [n for n in spec.layers if n in names]  # the sweep's order
    return out


def rewrite_tables(cache: Path, out: Path, log=print) -> None:
    """``--only tables``: the per-pairing and "Beyond the paper" sections of results.md.

    The rows of only the layers those tables show, with the default of the products
    (the sweep's choice, see "Every layer"); the figures in ``docs/results/`` are kept.
    """
    default = {'backbone': DEFAULT_BACKBONE, 'layer': get_spec(DEFAULT_BACKBONE).default_layer}
    chosen = (default['backbone'], default['layer'])
    rows = sweep(BACKBONES, cache, log=log, layers=table_layers(chosen))
    path = out / 'results.md'
    for name, p in PAIRINGS.items():
        replace_section(path, _pairing_lines(None, name, p, rows, chosen, out / 'results'))
    replace_section(path, beyond_lines(beyond_paper(default, cache, log=log)))


def _selection_lines(path: Path) -> list[str]:
    """The section scripts/selection.py wrote into ``path`` earlier, if any (kept as is)."""
    text = path.read_text() if path.is_file() else ''
    if SELECTION_BEGIN not in text or SELECTION_END not in text:
        return []
    block = text.split(SELECTION_BEGIN, 1)[1].split(SELECTION_END, 1)[0]
    return [SELECTION_BEGIN + block + SELECTION_END, '']


def write_report(rows: list[dict], ranked: list[dict], default: dict, resize: list[dict],
                 out: Path, beyond: dict | None = None, dec: dict | None = None) -> None:
    """docs/results.md, the figures and results.json."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig_dir = out / 'results'
    fig_dir.mkdir(parents=True, exist_ok=True)
    chosen = (default['backbone'], default['layer'])
    lines = [*_intro_lines(), *_selection_lines(out / 'results.md'),
             *_default_lines(ranked, default), *_resize_lines(resize),
             *_paper_lines(rows, chosen)]
    for name, p in PAIRINGS.items():
        lines += _pairing_lines(plt, name, p, rows, chosen, fig_dir)
    if beyond:
        lines += beyond_lines(beyond)
    if dec:
        lines += decisions_lines(dec)
    lines += ['## What differs from the paper', '',
              '- Networks: ImageNet MobileNetV2 and EfficientNet-Lite0, not HybridNet / '
              'AlexNet-Caffe, whose weights are not on this machine.',
              '- Datasets: Gardens Point (day/night), Nordland at 64x32 px (upscaled to the '
              'network input) and an indoor corridor, instead of St Lucia, full-resolution '
              'Nordland and Oxford RobotCar. The sets are small (150, 1000 and 61 test '
              'queries): differences of a few hundredths are within noise.', '']
    (out / 'results.md').write_text('\n'.join(lines))
    slim = {'sweep': [{k: v for k, v in r.items() if k != 'curves'} for r in rows],
            'ranking': ranked, 'default': default,
            'resize': [{k: v for k, v in r.items() if k != 'curves'} for r in resize],
            'beyond': beyond, 'decisions': dec}
    (fig_dir / 'results.json').write_text(json.dumps(slim, separators=(',', ':')))


def replace_section(path: Path, section: list[str]) -> None:
    """Put ``section`` (its first line a heading) in place of that heading's block."""
    text = path.read_text() if path.is_file() else ''
    lines = text.split('\n')
    head = section[0]
    if head in lines:
        start = lines.index(head)
        end = next((i for i in range(start + 1, len(lines)) if lines[i].startswith('## ')),
                   len(lines))
        lines[start:end] = section
    else:
        tail = next((i for i, line in enumerate(lines)
                     if line.startswith('## What differs from the paper')), len(lines))
        lines[tail:tail] = section
    path.write_text('\n'.join(lines))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--out', default='docs')
    parser.add_argument('--cache', default='out/cache')
    parser.add_argument('--threads', type=int, default=0, help='torch threads (0: all)')
    parser.add_argument('--only', choices=('decisions', 'sweep', 'tables'), default=None,
                        help='run one section: decisions (rewrites its block of results.md), '
                             'sweep (the layer sweep alone: prints its wall time, writes '
                             '--json) or tables (rewrites the per-pairing and "Beyond the '
                             'paper" sections, with the default layer; keeps the figures)')
    parser.add_argument('--ray', default=None, metavar='local|ADDRESS',
                        help='run the layer sweep on Ray: a local cluster for the run, or '
                             'join the cluster at ADDRESS (docs/cluster.md)')
    parser.add_argument('--ray-workers', type=int, default=None, metavar='N',
                        help='Ray workers (default: the cluster\'s CPUs)')
    parser.add_argument('--pairings', nargs='+', default=None, metavar='TEXT',
                        help='--only sweep: the pairings whose name contains TEXT')
    parser.add_argument('--layers', type=int, default=None, metavar='K',
                        help='--only sweep: the first K layers of each backbone')
    parser.add_argument('--backbones', nargs='+', default=list(BACKBONES),
                        choices=BACKBONES, help='--only sweep: these backbones')
    parser.add_argument('--json', default=None,
                        help='--only sweep: write the rows here; --only decisions: the '
                             'decisions per pairing')
    parser.add_argument('--rerank', action='store_true',
                        help='--only decisions: also as a recognition node that re-ranks '
                             f'with the local descriptors of {DEFAULT_LOCAL_LAYER}; writes '
                             'the section comparing both')
    args = parser.parse_args(argv)
    if not SHARED.is_dir():
        print(f'{SHARED} not found', file=sys.stderr)
        return 1
    if args.threads:
        torch.set_num_threads(args.threads)
    t0 = time.time()
    cache = Path(args.cache)
    if args.only == 'decisions':
        dec = decisions(cache)
        section = decisions_lines(dec)
        if args.rerank:  # both, side by side in their own section
            dec = {'off': dec, 'on': decisions(cache, rerank=True)}
            section = rerank_decisions_lines(dec['off'], dec['on'])
        if args.json:
            Path(args.json).write_text(json.dumps(dec, indent=1), encoding='utf-8')
        replace_section(Path(args.out) / 'results.md', section)
        print(f'rewrote the decisions section of {args.out}/results.md in '
              f'{time.time() - t0:.0f} s')
        return 0
    if args.only == 'tables':
        rewrite_tables(cache, Path(args.out))
        print(f'rewrote the per-pairing and "Beyond the paper" sections of {args.out}/'
              f'results.md in {time.time() - t0:.0f} s')
        return 0
    if args.only == 'sweep':
        pairings = {k: p for k, p in PAIRINGS.items()
                    if args.pairings is None or any(t in k for t in args.pairings)}
        layers = (None if args.layers is None else
                  {b: list(get_spec(b).layers)[:args.layers] for b in args.backbones})
        rows = sweep(args.backbones, cache, ray=args.ray, ray_workers=args.ray_workers,
                     pairings=pairings, layers=layers)
        if args.json:
            Path(args.json).write_text(json.dumps(rows, indent=1), encoding='utf-8')
        print(f'sweep: {len(rows)} rows ({len(pairings)} pairings) in '
              f'{time.time() - t0:.1f} s{" on Ray " + args.ray if args.ray else ""}')
        return 0
    rows = sweep(BACKBONES, cache, ray=args.ray, ray_workers=args.ray_workers)
    ranked = ranking(rows)
    default = choose_default(ranked)
    print(f'default by the protocol: {default["backbone"]} {default["layer"]} '
          f'(score {default["score"]:.3f}; current default {DEFAULT_BACKBONE} '
          f'{get_spec(DEFAULT_BACKBONE).default_layer})')
    resize = resize_before_after(cache)
    beyond = beyond_paper(default, cache)
    dec = decisions(cache)
    write_report(rows, ranked, default, resize, Path(args.out), beyond, dec)
    print(f'wrote {args.out}/results.md in {time.time() - t0:.0f} s')
    return 0


if __name__ == '__main__':
    sys.exit(main())
