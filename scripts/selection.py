"""Choose the default backbone, layer and pooling on selection data; report on held-back data.

The protocol (written into docs/results.md by ``--write``):

- **Selection data** (the choice is made here): Gardens Point day_left -> night_right
  (calibration 0:50, test 50:), the corridor (calibration 0:50, test 50:) and a separate
  section of Nordland summer -> winter (calibration 0:100:2, test 100:600), disjoint from
  the reported Nordland section.
- **Held-back data** (reported, never used to choose): Gardens Point day_right ->
  night_right (calibration 0:50, test 50:) and Nordland 1400:1500:2 / 1500:2500, the
  sections ``make results`` reports.
- **Candidates**: a few layers of EfficientNet-Lite0/1/2 (real ImageNet weights) x the
  paper's ``pool5`` and grid pyramids (``max:1,2,3,4``, ``gem3:1,2,3,4``, ``gem3:4``),
  calibrated with the scale-free rule (relative delta 1) on the calibration frames.
  Candidates whose ``describe_one`` costs 15 ms or more at 1 thread are excluded before any
  accuracy is looked at (their cost is measured, not their accuracy).
- **Score** of a candidate on one data set: the mean of VPR_Tutorial's multi-match AUC-PR
  (hard ground truth the exact frame, soft +-8 frames, +-10 on Nordland; the ground-truth
  file on the corridor), R@1 of the exact frame, and the paper's max F1 (tolerance 2 / 10
  frames / the file), all filtered. The default is the best mean score over the selection
  data.
- **Second check, leave one pairing out**: over the four shared pairings (Gardens Point
  day_left and day_right -> night_right, the corridor, Nordland), each in turn is left
  out; the candidate with the best mean score over the other three (Nordland's selection
  section when Nordland is among them, so its reported section never chooses) is scored
  on the one left out (Nordland: the reported section 1500:2500). It tells how far a
  choice made without a pairing carries over to it.

Descriptors are cached under ``--cache`` (default /tmp/fmap_vpr_selection; never in the
repository) per backbone, folder, layer and pooling, and reused.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from results import (
    SCALE_FREE_DELTA,
    SHARED,
    folder_images,
)
from results import SELECTION_BEGIN as BEGIN
from results import SELECTION_END as END

from fmap_vpr.backbones import get_spec
from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.evaluation import score_queries, select_calibration_pairs
from fmap_vpr.extractor import FeatureExtractor
from fmap_vpr.groundtruth import GroundTruth
from fmap_vpr.images import read_image
from fmap_vpr.mask import FeatureMask
from fmap_vpr.pipeline import calibrate_against_database
from fmap_vpr.pooling import Pooling, pool_tensor
from fmap_vpr.sequence import SequenceParams
from fmap_vpr.triplets import find_true_references


@dataclass(frozen=True)
class DataSet:
    """One pairing's section: folders, frames, tolerances, window, role."""

    name: str
    reference: str
    query: str
    calibration: slice
    test: slice
    tolerance: int | None  # the paper's figures, frames (None: ground-truth file)
    soft: int | None  # VPR_Tutorial's soft ground truth, frames
    window: int
    role: str  # 'selection' or 'held-back'
    ground_truth: str | None = None


DATASETS = (
    DataSet('gardens_point day_left->night_right', 'gardens_point/day_left',
            'gardens_point/night_right', slice(0, 50), slice(50, 200), 2, 8, 10, 'selection'),
    DataSet('corridor ref->query', 'corridor/ref', 'corridor/query', slice(0, 50),
            slice(50, 111), None, None, 5, 'selection', 'corridor/ground_truth.csv'),
    DataSet('nordland_tiny summer->winter, selection section', 'nordland_tiny/summer',
            'nordland_tiny/winter', slice(0, 100, 2), slice(100, 600), 10, 10, 10,
            'selection'),
    DataSet('gardens_point day_right->night_right', 'gardens_point/day_right',
            'gardens_point/night_right', slice(0, 50), slice(50, 200), 2, 8, 10, 'held-back'),
    DataSet('nordland_tiny summer->winter', 'nordland_tiny/summer', 'nordland_tiny/winter',
            slice(1400, 1500, 2), slice(1500, 2500), 10, 10, 10, 'held-back'),
)
#: (backbone, layers): the current default's layer and its neighbours in each network.
LAYERS = (
    ('efficientnet_lite0', ('_blocks.9._act1', '_blocks.10._act1', '_blocks.11._act0')),
    ('efficientnet_lite1', ('_blocks.12._act1', '_blocks.13._act1', '_blocks.15._act0')),
    # _blocks.13._act1 and _blocks.15._act0 of Lite2 are over the cost limit (1 thread:
    # 2.15x and 2.44x the earlier default, about 15.3 and 17.4 ms): not candidates.
    ('efficientnet_lite2', ('_blocks.12._act1',)),
)
POOLINGS = ('pool5', 'max:1,2,3,4', 'gem3:1,2,3,4', 'gem3:4')
BASELINE = ('efficientnet_lite0', '_blocks.9._act1', 'pool5')  # the default before
COST_LIMIT_MS = 15.0
#: describe_one of the earlier default, 960x540 frame, OpenVINO, 1 thread (make bench).
DEFAULT_DESCRIBE_ONE_MS = 7.14
#: Sequence matching of the before/after table: as docs/results.md's "seq10".
SEQ10 = SequenceParams(length=10, contrast_window=0)


def needed_rows(folder: str, count: int, roles: tuple[str, ...] | None = None) -> np.ndarray:
    """Rows of ``folder`` some data set (of ``roles``) uses (the others are not described)."""
    rows = np.zeros(count, dtype=bool)
    for d in DATASETS:
        if roles is not None and d.role not in roles:
            continue
        if folder == d.reference:
            rows[:] = True
        if folder == d.query:
            idx = np.arange(count)
            rows[idx[d.calibration]] = True
            rows[idx[d.test]] = True
    return rows


class _Pooled(torch.nn.Module):
    """uint8 batch -> every (layer, pooling) of the sweep in one pass (one OpenVINO graph)."""

    def __init__(self, extractor: FeatureExtractor, layers: tuple[str, ...]) -> None:
        super().__init__()
        from fmap_vpr.descriptor_net import DescriptorNet

        self.net = DescriptorNet(extractor.model, extractor.layer, extractor.normalisation)
        self.layers = layers

    def forward(self, batch: torch.Tensor) -> tuple[torch.Tensor, ...]:
        acts = self.net.model.forward_layers(self.net.normalise(batch), list(self.layers))
        return tuple(pool_tensor(acts[layer], name) for layer in self.layers
                     for name in POOLINGS)


def _compiled(extractor: FeatureExtractor, layers: tuple[str, ...]):
    """The sweep's graph compiled by OpenVINO (f32, 1 thread), as the product's runtime."""
    import openvino as ov
    import openvino.properties as props
    import openvino.properties.hint as hints

    h, w = extractor.input_size
    with torch.no_grad():
        model = ov.convert_model(_Pooled(extractor, layers).eval(),
                                 example_input=torch.zeros((1, h, w, 3), dtype=torch.uint8),
                                 input=[(ov.PartialShape([-1, h, w, 3]), ov.Type.u8)])
    return ov.Core().compile_model(model, 'CPU', {
        hints.inference_precision: ov.Type.f32, props.num_streams: 1,
        props.inference_num_threads: torch.get_num_threads()})


def describe(backbone: str, layers: tuple[str, ...], cache: Path, log=print
             ) -> dict[tuple[str, str, str], np.ndarray]:
    """Pooled descriptors of every folder, layer and pooling (cached .npy; rows not used: 0).

    One OpenVINO graph per backbone gives every layer and pooling in one pass (the product's
    runtime; it equals torch to 1e-4, ``test_runtime``).
    """
    folders = sorted({f for d in DATASETS for f in (d.reference, d.query)})
    out = {}
    compiled = None
    keys = [(layer, name) for layer in layers for name in POOLINGS]
    for folder in folders:
        root = cache / backbone / folder.replace('/', '_')
        paths = {k: root / f'{k[0]}@{k[1].replace(":", "_")}.npy' for k in keys}
        if all(p.is_file() for p in paths.values()):
            out.update({(folder, *k): np.load(p) for k, p in paths.items()})
            continue
        extractor = FeatureExtractor(backbone, runtime='torch', batch_size=16)
        if compiled is None:
            compiled = _compiled(extractor, layers)
        files = folder_images(folder)
        rows = np.flatnonzero(needed_rows(folder, len(files)))
        parts: dict[tuple[str, str], list[np.ndarray]] = {k: [] for k in keys}
        t0 = time.time()
        for b in range(0, rows.size, 16):
            batch = extractor.prepare([read_image(files[i]) for i in rows[b:b + 16]])
            result = compiled({0: batch})
            for k, output in zip(keys, compiled.outputs, strict=True):
                parts[k].append(np.array(result[output], dtype=np.float32))
        root.mkdir(parents=True, exist_ok=True)
        for k, p in paths.items():
            values = np.concatenate(parts[k])
            full = np.zeros((len(files), *values.shape[1:]), dtype=np.float32)
            full[rows] = values
            np.save(p, full)
            out[(folder, *k)] = full
        log(f'  {backbone}: {rows.size} images of {folder} in {time.time() - t0:.0f} s')
    return out


def ground_truths(d: DataSet, nq: int, nr: int) -> tuple[GroundTruth, GroundTruth, GroundTruth]:
    """The paper's (tolerance), VPR_Tutorial's hard (exact frame) and soft ground truths."""
    if d.ground_truth:
        gt = GroundTruth.from_file(SHARED / d.ground_truth, nq, nr)
        return gt, gt, gt
    return (GroundTruth.from_frames(nq, nr, d.tolerance), GroundTruth.from_frames(nq, nr, 0),
            GroundTruth.from_frames(nq, nr, d.soft))


def evaluate(d: DataSet, ref: np.ndarray, qry: np.ndarray, meta: dict,
             sequence: SequenceParams | None = None) -> dict:
    """Baseline and filtered figures of one candidate on one data set, both families.

    With ``sequence`` the test frames are also matched as one sequence (``*_seq``).
    """
    paper, hard, soft = ground_truths(d, len(qry), len(ref))
    test = np.arange(len(qry))[d.test]
    mask = calibrated_mask(d, ref, qry, meta)
    row = {'maps_kept': int(mask.kept.size), 'maps_total': int(ref.shape[1])}
    for label, kept in (('baseline', None), ('filtered', mask.kept)):
        run = score_queries(ref, qry[test], paper.matrix[test], kept, d.window,
                            soft.matrix[test], standard_rows=hard.matrix[test])
        row[label] = _figures(run.figures)
        if sequence is not None:
            seq = score_queries(ref, qry[test], paper.matrix[test], kept, d.window,
                                soft.matrix[test], sequence, test,
                                standard_rows=hard.matrix[test])
            row[f'{label}_seq'] = _figures(seq.figures)
    return row


def calibrated_mask(d: DataSet, ref: np.ndarray, qry: np.ndarray, meta: dict) -> FeatureMask:
    """The scale-free calibration on the data set's calibration frames."""
    idx = np.arange(len(qry))
    calib = idx[d.calibration]
    paper = ground_truths(d, len(qry), len(ref))[0]
    if d.ground_truth:
        found = find_true_references('ground_truth', ground_truth=paper.matrix,
                                     query_indices=calib)
    else:
        found = find_true_references('index', query_frames=calib, num_references=len(ref))
    frames, refs, _ = select_calibration_pairs(calib, found, d.tolerance)
    return calibrate_against_database(qry[frames], refs, ReferenceDatabase(ref, meta),
                                      delta=SCALE_FREE_DELTA, delta_mode='relative',
                                      exclusion=max(d.window, d.tolerance or 0))


def _figures(f: dict) -> dict:
    return {'max_f1': f['max_f1'], 'recall_at_1': f['recall_at_1'],
            'auc_multi': f['standard']['auc_pr_multi'],
            'auc_single': f['standard']['auc_pr_single'],
            'recall_at_1_exact': f['standard']['recall_at_1']}


def score(row: dict) -> float:
    """The protocol's figure: mean of multi-match AUC, exact R@1 and max F1, filtered."""
    f = row['filtered']
    return float(np.mean([f['auc_multi'], f['recall_at_1_exact'], f['max_f1']]))


def describe_one_ms(backbone: str, layer: str, pooling: str, repeats: int = 60) -> dict:
    """``describe_one`` at 1 thread (OpenVINO when installed), median ms, beside the default's.

    Both are timed interleaved in this run (the host's speed drifts: ratios, not runs).
    """
    frame = read_image(folder_images('gardens_point/day_right')[0])
    a = FeatureExtractor(backbone, layer, pooling=pooling, num_threads=1, batch_size=1)
    b = FeatureExtractor(*BASELINE[:2], pooling=BASELINE[2], num_threads=1, batch_size=1)
    times: dict[str, list[float]] = {'candidate': [], 'default': []}
    for ext in (a, b):
        for _ in range(5):
            ext.describe_one(frame)
    for _ in range(repeats):
        for key, ext in (('candidate', a), ('default', b)):
            t0 = time.perf_counter()
            ext.describe_one(frame)
            times[key].append((time.perf_counter() - t0) * 1e3)
    return {'runtime': a.runtime.name, 'ms': float(np.median(times['candidate'])),
            'default_ms': float(np.median(times['default'])),
            'bytes_per_place': int(a.num_maps * a.values * 4)}


def sweep(cache: Path, backbones: list[str] | None = None, log=print) -> list[dict]:
    """Every candidate on every data set (each row cached as JSON beside the descriptors)."""
    out = []
    for backbone, layers in LAYERS:
        if backbones and backbone not in backbones:
            continue
        files = {(layer, name): cache / 'rows' / f'{backbone}@{layer}@{name.replace(":", "_")}'
                 '.json' for layer in layers for name in POOLINGS}
        if all(f.is_file() for f in files.values()):
            out += [json.loads(f.read_text()) for f in files.values()]
            continue
        desc = describe(backbone, layers, cache, log)
        meta = FeatureExtractor(backbone, runtime='torch').metadata()
        for layer in layers:
            for name in POOLINGS:
                if files[(layer, name)].is_file():
                    out.append(json.loads(files[(layer, name)].read_text()))
                    continue
                m = dict(meta, layer=layer, pooling=Pooling.parse(name).name,
                         num_maps=get_spec(backbone).layers[layer])
                row = {'backbone': backbone, 'layer': layer, 'pooling': name, 'data': {}}
                for d in DATASETS:
                    r = evaluate(d, desc[(d.reference, layer, name)],
                                 desc[(d.query, layer, name)], m)
                    r['score'] = score(r)
                    row['data'][d.name] = r
                row['selection'] = float(np.mean([row['data'][d.name]['score']
                                                  for d in DATASETS if d.role == 'selection']))
                log(f'  {backbone} {layer} {name}: selection {row["selection"]:.3f} '
                    + ' '.join(f'{row["data"][d.name]["score"]:.3f}' for d in DATASETS))
                files[(layer, name)].parent.mkdir(parents=True, exist_ok=True)
                files[(layer, name)].write_text(json.dumps(row))
                out.append(row)
    return out


def estimated_ms(cost: dict) -> float:
    """The candidate's ``describe_one`` on a quiet host: its ratio to the earlier default
    (timed interleaved) times that default's ``make bench`` figure (docs/benchmarks.md).

    Two cores shared by several users make absolute timings swing several-fold; the ratio
    of two extractors timed in turn holds.
    """
    return cost['ms'] / cost['default_ms'] * DEFAULT_DESCRIBE_ONE_MS


def choose(rows: list[dict], costs: dict) -> dict:
    """The best selection score among the candidates whose cost is within the limit."""
    ok = [r for r in rows if estimated_ms(costs[_cost_key(r)]) < COST_LIMIT_MS]
    return max(ok, key=lambda r: r['selection'])


#: (pairing, its data set when it is left out, its data set when it helps to choose)
PAIRINGS = (
    ('gardens_point day_left->night_right',) * 3,
    ('corridor ref->query',) * 3,
    ('gardens_point day_right->night_right',) * 3,
    ('nordland_tiny', 'nordland_tiny summer->winter',
     'nordland_tiny summer->winter, selection section'),
)


def leave_one_out(rows: list[dict], costs: dict) -> list[dict]:
    """Each shared pairing left out in turn: the choice on the others, scored on it."""
    ok = [r for r in rows if estimated_ms(costs[_cost_key(r)]) < COST_LIMIT_MS]
    protocol = choose(rows, costs)
    baseline = next(r for r in rows if (r['backbone'], r['layer'], r['pooling']) == BASELINE)
    folds = []
    for name, out_set, _ in PAIRINGS:
        others = [choosing for n, _, choosing in PAIRINGS if n != name]
        pick = max(ok, key=lambda r: float(np.mean([r['data'][d]['score'] for d in others])))
        on_left_out = sorted((r['data'][out_set]['score'] for r in ok), reverse=True)
        folds.append({'left_out': name, 'data': out_set, 'chosen': _name(pick),
                      'score': pick['data'][out_set]['score'],
                      'rank': on_left_out.index(pick['data'][out_set]['score']) + 1,
                      'candidates': len(ok),
                      'protocol_score': protocol['data'][out_set]['score'],
                      'baseline_score': baseline['data'][out_set]['score']})
    return folds


def leave_one_out_lines(folds: list[dict], chosen: dict) -> list[str]:
    """The second check's table for docs/results.md."""
    lines = ['### Second check: leave one pairing out', '',
             'Each shared pairing left out in turn; the candidate chosen on the other three '
             '(same score, same cost limit) is scored on it (rank among the candidates on '
             f'that pairing). The protocol\'s choice is {_name(chosen)}.', '',
             '| left out (scored on) | chosen on the other three | its score (rank) | '
             'protocol\'s choice | earlier default |', '|---' * 5 + '|']
    for f in folds:
        lines.append(f'| {f["data"]} | {f["chosen"]} | {_f(f["score"])} ({f["rank"]}/'
                     f'{f["candidates"]}) | {_f(f["protocol_score"])} | '
                     f'{_f(f["baseline_score"])} |')
    same = sum(f['chosen'] == _name(chosen) for f in folds)
    mean = float(np.mean([f['score'] for f in folds]))
    base = float(np.mean([f['baseline_score'] for f in folds]))
    below = [f'{f["data"]} ({_f(f["score"])} < {_f(f["baseline_score"])})' for f in folds
             if f['score'] < f['baseline_score']]
    lines += ['', f'{same} of {len(folds)} folds pick the protocol\'s choice; mean score on '
              f'the pairing left out {_f(mean)} (earlier default {_f(base)}). Folds whose '
              'choice scores below the earlier default on the pairing left out: '
              + ('; '.join(below) if below else 'none') + '.', '']
    return lines


def _cost_key(row: dict) -> str:
    # describe_one is timed per backbone and layer with the dearest pooling (GeM pyramid)
    return f'{row["backbone"]} {row["layer"]}'


def measure_costs(log=print) -> dict:
    """``describe_one`` of every candidate backbone/layer (GeM 1+2x2+3x3+4x4), 1 thread."""
    costs = {}
    for backbone, layers in LAYERS:
        for layer in layers:
            key = f'{backbone} {layer}'
            costs[key] = describe_one_ms(backbone, layer, 'gem3:1,2,3,4')
            log(f'  cost {key}: {costs[key]}')
    return costs


def before_after(chosen: dict, cache: Path, log=print) -> dict:
    """The earlier default and the chosen one on every data set, single frame and seq10."""
    out = {}
    for label, (backbone, layer, name) in (('before', BASELINE),
                                           ('after', (chosen['backbone'], chosen['layer'],
                                                      chosen['pooling']))):
        layers = next(ls for b, ls in LAYERS if b == backbone)
        desc = describe(backbone, layers, cache, log)
        meta = dict(FeatureExtractor(backbone, runtime='torch').metadata(), layer=layer,
                    pooling=Pooling.parse(name).name, num_maps=get_spec(backbone).layers[layer])
        out[label] = {d.name: evaluate(d, desc[(d.reference, layer, name)],
                                       desc[(d.query, layer, name)], meta, SEQ10)
                      for d in DATASETS}
    return out


def _f(x: float) -> str:
    return f'{x:.3f}'


def _name(row: dict) -> str:
    return f'{row["backbone"]} `{row["layer"]}` {row["pooling"]}'


def report_lines(data: dict) -> list[str]:
    """The docs/results.md section: protocol, candidate table, choice, before/after."""
    rows, costs, chosen = data['rows'], data['costs'], data['chosen']
    sel = [d for d in DATASETS if d.role == 'selection']
    held = [d for d in DATASETS if d.role == 'held-back']
    doc = (__doc__ or '').split('The protocol')[1].split('Descriptors are cached')[0]
    lines = [BEGIN, '## Choosing the default on selection data, reporting on held-back data',
             '', 'Regenerate with `python scripts/selection.py --sweep --costs --write '
             'docs/results.md` (about an hour on this 2-core machine; descriptors cached in '
             '/tmp). The protocol' + doc.rstrip(), '',
             '### Candidates (backbone x layer x pooling)', '',
             'Score per data set = mean of multi-match AUC-PR (exact frame, soft), R@1 of the '
             'exact frame and the paper\'s max F1, filtered (scale-free rule). Sorted by the '
             'selection score; the held-back columns were not used to choose. Cost = '
             '`describe_one` of a 960x540 frame at 1 thread (OpenVINO, GeM pyramid, median of '
             '60, timed in turn with the earlier default in the same run): its ratio to the '
             f'earlier default x that default\'s {DEFAULT_DESCRIBE_ONE_MS} ms of `make bench` '
             '(the shared host\'s absolute timings swing several-fold; the raw medians are in '
             'brackets, candidate / earlier default); KB = one place in the database (C x V '
             'float32).', '',
             '| rank | backbone | layer | pooling | V | selection | '
             + ' | '.join(d.name for d in sel) + ' | held-back: '
             + ' | '.join(d.name for d in held) + ' | est. ms (raw) | KB/place |',
             '|---' * (7 + len(sel) + len(held)) + '|']
    for rank, r in enumerate(sorted(rows, key=lambda r: -r['selection']), start=1):
        c = costs.get(_cost_key(r), {})
        mark = ' **(chosen)**' if _name(r) == _name(chosen) else ''
        mark += ' (earlier default)' if (r['backbone'], r['layer'], r['pooling']) == BASELINE \
            else ''
        v = Pooling.parse(r['pooling']).values
        kb = get_spec(r['backbone']).layers[r['layer']] * v * 4 / 1024
        cost = (f'{estimated_ms(c):.1f} ({c["ms"]:.0f} / {c["default_ms"]:.0f})' if c
                else 'n/a')
        lines.append(f'| {rank} | {r["backbone"]} | `{r["layer"]}` | {r["pooling"]}{mark} | '
                     f'{v} | {_f(r["selection"])} | '
                     + ' | '.join(_f(r['data'][d.name]['score']) for d in sel) + ' | '
                     + ' | '.join(_f(r['data'][d.name]['score']) for d in held)
                     + f' | {cost} | {kb:.0f} |')
    lines += ['', 'Not candidates (over the cost limit, timed before any Lite2 accuracy was '
              'computed): efficientnet_lite2 `_blocks.13._act1` (2.15x the earlier default, '
              'about 15.3 ms) and `_blocks.15._act0` (2.44x, about 17.4 ms).']
    lines += ['', f'**Chosen on the selection data: {_name(chosen)}** (selection score '
              f'{_f(chosen["selection"])}).', '']
    lines += leave_one_out_lines(leave_one_out(rows, costs), chosen)
    lines += ['### Before and after on every shared pairing', '',
              f'Before: {BASELINE[0]} `{BASELINE[1]}` {BASELINE[2]}; after: {_name(chosen)}. '
              'Each cell: all maps / filtered (scale-free rule). Paper family: max F1 and R@1 '
              'within the pairing\'s tolerance (2 frames, 10 on Nordland, the corridor\'s '
              'file); VPR_Tutorial family: multi-match AUC-PR (hard = exact frame, soft +-8, '
              '+-10 on Nordland) and R@1 of the exact frame. seq10 = 10-frame sequences '
              '(velocities 0.8..1.2, no contrast normalisation), filtered.', '',
              '| data set | role | | paper max F1 | paper R@1 | std AUC multi | std R@1 exact '
              '| seq10 std AUC multi | seq10 std R@1 exact |', '|---' * 9 + '|']
    for d in DATASETS:
        for label in ('before', 'after'):
            e = data['before_after'][label][d.name]
            b, f, q = e['baseline'], e['filtered'], e['filtered_seq']
            lines.append(
                f'| {d.name} | {d.role} | {label} | {_f(b["max_f1"])} / {_f(f["max_f1"])} | '
                f'{_f(b["recall_at_1"])} / {_f(f["recall_at_1"])} | '
                f'{_f(b["auc_multi"])} / {_f(f["auc_multi"])} | '
                f'{_f(b["recall_at_1_exact"])} / {_f(f["recall_at_1_exact"])} | '
                f'{_f(q["auc_multi"])} | {_f(q["recall_at_1_exact"])} |')
    worse = [f'{d.name}: {label} {_f(before[key])} -> {_f(after[key])}'
             for d in DATASETS
             for before, after in [(data['before_after']['before'][d.name]['filtered'],
                                    data['before_after']['after'][d.name]['filtered'])]
             for key, label in (('max_f1', 'paper max F1'), ('recall_at_1', 'paper R@1'),
                                ('recall_at_1_exact', 'R@1 of the exact frame'))
             if after[key] < before[key] - 1e-9]
    lines += ['', 'Filtered figures where the chosen candidate is below the earlier default: '
              + ('; '.join(worse) if worse else 'none') + '.']
    if worse:
        lines += ['', 'The default must leave no shared pairing worse than the earlier one on '
                  'the paper\'s max F1 and on R@1: the chosen candidate does not, so the shipped '
                  f'default stays {BASELINE[0]} `{BASELINE[1]}` {BASELINE[2]}; the chosen one '
                  f'is an option (`--backbone {chosen["backbone"]} --layer {chosen["layer"]} '
                  f'--pooling {chosen["pooling"]}`).']
    gp = data['before_after']['after']['gardens_point day_right->night_right']
    lines += ['', 'Targets on Gardens Point day_right -> night_right (held back), single frame, '
              f'filtered: AUC >= 0.74 (reached: {_f(gp["filtered"]["auc_multi"])}), R@1 of the '
              f'exact frame >= 0.85 (reached: {_f(gp["filtered"]["recall_at_1_exact"])}); '
              'HDC-DELF in VPR_Tutorial\'s README: AUC 0.74, R@1 0.85. With 10-frame '
              f'sequences: AUC {_f(gp["filtered_seq"]["auc_multi"])}, R@1 '
              f'{_f(gp["filtered_seq"]["recall_at_1_exact"])}.', '']
    if data.get('rerank'):
        from rerank import section_lines

        lines += section_lines(data['rerank'])
    return lines + [END]


def write_section(path: Path, lines: list[str]) -> None:
    """Put the section into ``path`` (replacing an earlier one, else after the intro)."""
    text = path.read_text()
    block = '\n'.join(lines)
    if BEGIN in text:
        head, rest = text.split(BEGIN, 1)
        text = head + block + rest.split(END, 1)[1]
    else:
        marker = '\n## '
        at = text.index(marker)
        text = text[:at + 1] + block + '\n' + text[at:]
    path.write_text(text)


def rerank_runs(folder: Path) -> dict | None:
    """The runs of scripts/rerank.py (``run_*.json``) and its cost (``cost.json``), if any."""
    runs = [json.loads(p.read_text()) for p in sorted(folder.glob('run_*.json'))]
    if not runs:
        return None
    cost = folder / 'cost.json'
    return {'runs': runs, 'costs': json.loads(cost.read_text()) if cost.is_file() else {}}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--cache', default='/tmp/fmap_vpr_selection')
    parser.add_argument('--json', default='/tmp/fmap_vpr_selection/selection.json')
    parser.add_argument('--threads', type=int, default=1, help='torch/OpenVINO threads')
    parser.add_argument('--sweep', action='store_true', help='describe and score candidates')
    parser.add_argument('--backbones', nargs='*', default=None,
                        help='sweep only these backbones (the others from the row cache)')
    parser.add_argument('--costs', action='store_true',
                        help='time describe_one of every backbone/layer (1 thread)')
    parser.add_argument('--write', default=None, metavar='RESULTS_MD',
                        help='choose, score the before/after and write the section')
    args = parser.parse_args(argv)
    if not SHARED.is_dir():
        print(f'{SHARED} not found', file=sys.stderr)
        return 1
    torch.set_num_threads(args.threads)
    t0 = time.time()
    path = Path(args.json)
    data = json.loads(path.read_text()) if path.is_file() else {'rows': [], 'costs': {}}
    if args.sweep:
        data['rows'] = sweep(Path(args.cache), args.backbones)
    costs_path = path.with_name('costs.json')  # apart: a sweep and the timing may overlap
    if args.costs:
        costs_path.write_text(json.dumps(measure_costs(), indent=1))
    if costs_path.is_file():
        data['costs'] = json.loads(costs_path.read_text())
    if args.sweep:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(data, indent=1))
    if args.write:
        chosen = choose(data['rows'], data['costs'])
        if data.get('chosen') != chosen or 'before_after' not in data:
            data['before_after'] = before_after(chosen, Path(args.cache))
        data['chosen'] = chosen
        path.write_text(json.dumps(data, indent=1))
        data['rerank'] = rerank_runs(Path(args.cache) / 'rerank')
        write_section(Path(args.write), report_lines(data))
        print(f'chosen on the selection data: {_name(data["chosen"])} '
              f'({data["chosen"]["selection"]:.3f}); wrote {args.write}')
    print(f'{time.time() - t0:.0f} s')
    return 0


if __name__ == '__main__':
    sys.exit(main())
