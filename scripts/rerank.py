"""Re-rank the global shortlist with local features of the same CNN; PCA-whitening; two layers.

Prototype of the levers beyond pooling, on the selection protocol of ``scripts/selection.py``
(the same data sets, calibration, ground truths and figures). Local descriptors are the
H x W positions of one conv layer of the extractor's network (L2-normalised per position),
cached under ``--cache`` (/tmp). Each query's top-K references of the filtered global match
are re-scored by :func:`fmap_vpr.rerank.local_scores` and ranked by
``global + weight * local`` (the references outside the shortlist keep their global
similarity).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import selection
from results import SHARED, cached_local, folder_images
from selection import (
    DataSet,
    _figures,
    calibrated_mask,
    describe,
    ground_truths,
    needed_rows,
    score,
)

from fmap_vpr.backbones import get_spec
from fmap_vpr.evaluation import score_similarities
from fmap_vpr.extractor import FeatureExtractor
from fmap_vpr.images import read_image
from fmap_vpr.pooling import Pooling, flatten_descriptors, pool_tensor
from fmap_vpr.rerank import (
    local_scores,
    rerank_shortlists,
    rerank_similarities,
    unit_positions,
    whitening,
)


def describe_local(backbone: str, layer: str, cache: Path, roles: tuple[str, ...],
                   log=print) -> dict[str, np.ndarray]:
    """(N, H, W, C) float16 unit local descriptors of each folder (unused rows: 0), cached."""
    folders = sorted({f for d in selection.DATASETS if d.role in roles
                      for f in (d.reference, d.query)})
    return {folder: cached_local(backbone, folder, layer, cache, log,
                                 np.flatnonzero(needed_rows(folder, len(folder_images(folder)),
                                                            roles)))
            for folder in folders}


def figures_from(d: DataSet, sims: np.ndarray, test: np.ndarray, nq: int, nr: int) -> dict:
    """Both families' figures of a (M_test, N) similarity matrix."""
    paper, hard, soft = ground_truths(d, nq, nr)
    run = score_similarities(sims, paper.matrix[test], d.window, soft.matrix[test],
                             hard.matrix[test])
    return _figures(run.figures)


def unit(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)


def run(backbone: str, layer: str, pooling: str, local_layers: list[str], cache: Path,
        roles: tuple[str, ...], ks: list[int], weights: list[float], modes: list[str],
        extra_layer: str | None, log=print) -> list[dict]:
    from selection import LAYERS

    layers = next(ls for b, ls in LAYERS if b == backbone)
    desc = describe(backbone, layers, cache, log)
    meta = dict(FeatureExtractor(backbone, runtime='torch').metadata(), layer=layer,
                pooling=Pooling.parse(pooling).name, num_maps=get_spec(backbone).layers[layer])
    locs = {ll: describe_local(backbone, ll, cache, roles, log) for ll in local_layers}
    rows = []
    for d in selection.DATASETS:
        if d.role not in roles:
            continue
        ref, qry = desc[(d.reference, layer, pooling)], desc[(d.query, layer, pooling)]
        kept = calibrated_mask(d, ref, qry, meta).kept
        v = ref.shape[-1]
        test = np.arange(len(qry))[d.test]
        gr, gq = unit(flatten_descriptors(ref, kept, v)), unit(flatten_descriptors(qry[test],
                                                                                   kept, v))
        g = gq @ gr.T
        base = figures_from(d, g, test, len(qry), len(ref))
        rows.append({'data': d.name, 'role': d.role, 'variant': 'global filtered',
                     'figures': base, 'score': score({'filtered': base})})
        log(f'{d.name}: global {rows[-1]["score"]:.3f} {base}')
        # PCA-whitening of the filtered descriptor, learnt on the references only
        for dims in (64, 128, 256) if 'selection' in roles else ():
            if dims >= min(gr.shape[1], len(ref)):
                continue
            w = whitening(flatten_descriptors(ref, kept, v), dims)
            s = unit(w(flatten_descriptors(qry[test], kept, v))) @ unit(
                w(flatten_descriptors(ref, kept, v))).T
            f = figures_from(d, s, test, len(qry), len(ref))
            rows.append({'data': d.name, 'role': d.role, 'variant': f'whitened {dims}',
                         'figures': f, 'score': score({'filtered': f})})
            log(f'  whitened {dims}: {rows[-1]["score"]:.3f} {f}')
        if extra_layer:
            r2, q2 = desc[(d.reference, extra_layer, pooling)], desc[(d.query, extra_layer,
                                                                      pooling)]
            kept2 = calibrated_mask(d, r2, q2, meta | {'layer': extra_layer}).kept
            cr = np.hstack([gr, unit(flatten_descriptors(r2, kept2, v))])
            cq = np.hstack([gq, unit(flatten_descriptors(q2[test], kept2, v))])
            s = unit(cq) @ unit(cr).T
            f = figures_from(d, s, test, len(qry), len(ref))
            rows.append({'data': d.name, 'role': d.role, 'variant': f'concat {extra_layer}',
                         'figures': f, 'score': score({'filtered': f})})
            log(f'  concat {extra_layer}: {rows[-1]["score"]:.3f} {f}')
        for ll in local_layers:
            lr, lq = locs[ll][d.reference], locs[ll][d.query]
            for k in ks:
                for mode in modes:
                    t0 = time.perf_counter()
                    qs, rs = np.asarray(lq[test], np.float32), np.asarray(lr, np.float32)
                    once, short = rerank_shortlists(g, qs, rs, k, 1.0, mode)
                    ms = (time.perf_counter() - t0) * 1e3 / test.size
                    local = np.take_along_axis(once - g, short, axis=1)
                    for wt in weights:
                        s = rerank_similarities(g, short, local, wt)
                        f = figures_from(d, s, test, len(qry), len(ref))
                        name = f'rerank {ll} K={k} {mode} w={wt:g}'
                        rows.append({'data': d.name, 'role': d.role, 'variant': name,
                                     'figures': f, 'score': score({'filtered': f}),
                                     'ms_per_query': ms})
                        log(f'  {name}: {rows[-1]["score"]:.3f} ({ms:.1f} ms/q) {f}')
    return rows


def cost(backbone: str, layer: str, local_layer: str, k: int, mode: str,
         repeats: int = 40) -> dict:
    """Median ms at 1 thread (torch) of describe_one alone and with the local layer, and of
    re-ranking one query's shortlist, timed in turn in this run (ratios, not runs)."""
    from selection import DEFAULT_DESCRIBE_ONE_MS

    frame = read_image(folder_images('gardens_point/day_right')[0])
    ext = FeatureExtractor(backbone, layer, runtime='torch', num_threads=1, batch_size=1)
    torch.set_num_threads(1)
    name = ext.spec.resolve_layer(local_layer)
    refs = np.stack([ext.local_descriptors([frame], name)[0]] * k).astype(np.float32)

    def both() -> None:
        with torch.inference_mode():
            x = ext.net.normalise(torch.from_numpy(ext.prepare([frame])))
            acts = ext.model.forward_layers(x, [ext.layer, name])
            pool_tensor(acts[ext.layer], ext.pooling)
            unit_positions(acts[name].numpy())

    def rerank() -> None:
        local_scores(refs[0], refs, mode)

    product = FeatureExtractor(backbone, layer, num_threads=1, batch_size=1)  # OpenVINO
    runs = {'describe_one': lambda: product.describe_one(frame),
            'torch_describe_one': lambda: ext.describe_one(frame),
            'torch_with_local': both, 'rerank': rerank}
    times: dict[str, list[float]] = {key: [] for key in runs}
    for fn in runs.values():
        fn()
    for _ in range(repeats):
        for key, fn in runs.items():
            t0 = time.perf_counter()
            fn()
            times[key].append((time.perf_counter() - t0) * 1e3)
    med = {key: float(np.median(v)) for key, v in times.items()}
    # quiet-host estimates: ratios to the default's make-bench figure, each within a runtime
    scale = DEFAULT_DESCRIBE_ONE_MS / med['describe_one']
    return {'runtime': product.runtime.name, 'median_ms': med, 'estimated_ms': {
        'describe_one': DEFAULT_DESCRIBE_ONE_MS,
        'with_local': DEFAULT_DESCRIBE_ONE_MS * med['torch_with_local']
        / med['torch_describe_one'],
        'rerank_per_query': med['rerank'] * scale},
        'local_bytes_per_place': int(refs[0].size * 2)}


#: The earlier default's variant (the reference of the before/after table).
BEFORE = ('efficientnet_lite0 `_blocks.9._act1` pool5', 'global filtered')


def _config(meta: dict) -> str:
    return f'{meta["backbone"]} `{meta["layer"]}` {meta["pooling"]}'


def aggregate(runs: list[dict], role: str) -> dict[tuple[str, str], dict[str, dict]]:
    """{(config, variant): {data set: row}} of the runs' rows with ``role``."""
    out: dict[tuple[str, str], dict[str, dict]] = {}
    for run_ in runs:
        for row in run_['rows']:
            if row['role'] == role:
                out.setdefault((_config(run_['meta']), row['variant']), {})[row['data']] = row
    return out


def choose_variant(runs: list[dict]) -> tuple[str, str] | None:
    """The best mean score over the selection data sets (complete variants only)."""
    sel = aggregate(runs, 'selection')
    names = [d.name for d in selection.DATASETS if d.role == 'selection']
    full = {k: v for k, v in sel.items() if all(n in v for n in names)}
    if not full:
        return None
    return max(full, key=lambda k: float(np.mean([full[k][n]['score'] for n in names])))


def _f(x: float) -> str:
    return f'{x:.3f}'


def section_lines(data: dict) -> list[str]:
    """The re-ranking part of the selection section of docs/results.md."""
    runs, costs = data['runs'], data.get('costs', {})
    sel_sets = [d.name for d in selection.DATASETS if d.role == 'selection']
    held_sets = [d.name for d in selection.DATASETS if d.role == 'held-back']
    sel, held = aggregate(runs, 'selection'), aggregate(runs, 'held-back')
    chosen = choose_variant(runs)
    if chosen is None:
        return ['### Beyond pooling: re-ranking with local features', '',
                'Not every selection data set has been run (scripts/rerank.py).', '']

    def mean(rows: dict, names: list[str]) -> float:
        return float(np.mean([rows[n]['score'] for n in names]))

    lines = ['### Beyond pooling: re-ranking with local features, whitening, two layers', '',
             'Regenerate with `python scripts/rerank.py` (selection data; `--held-back` for '
             'the chosen variant only; `--cost`), then `scripts/selection.py --write`. On top '
             'of a global candidate (filtered, scale-free rule): PCA-whitening of the filtered '
             'descriptor learnt on the references only (`whitened D`); the filtered pyramids '
             'of two layers concatenated (`concat`); and re-ranking of each query\'s top-K '
             'references of the filtered match with the local descriptors of a layer of the '
             'same network (every position of its maps, L2-normalised; `fmap_vpr.rerank`): '
             'the similarity becomes global + w x local, local = the fraction of query '
             'positions whose nearest reference position is mutual (`mnn`), or mutual and '
             'displaced like the median of the mutual pairs, +-1 position (`spatial`, a rigid '
             'shift of the view). Score as above; the candidates are ranked by the selection '
             'data only.', '',
             '| rank | global candidate | variant | selection | ' + ' | '.join(sel_sets)
             + ' | held-back: ' + ' | '.join(held_sets) + ' |',
             '|---' * (4 + len(sel_sets) + len(held_sets)) + '|']
    complete = {k: v for k, v in sel.items() if all(n in v for n in sel_sets)}
    for rank, key in enumerate(sorted(complete, key=lambda k: -mean(complete[k], sel_sets)),
                               start=1):
        mark = ' **(chosen)**' if key == chosen else ''
        mark += ' (earlier default)' if key == BEFORE else ''
        hb = held.get(key, {})
        lines.append(f'| {rank} | {key[0]} | {key[1]}{mark} | '
                     f'{_f(mean(complete[key], sel_sets))} | '
                     + ' | '.join(_f(complete[key][n]['score']) for n in sel_sets) + ' | '
                     + ' | '.join(_f(hb[n]['score']) if n in hb else 'not run'
                                  for n in held_sets) + ' |')
    partial = {k: v for k, v in sel.items() if k not in complete}
    if partial:
        lines += ['', 'Not run on every selection data set (whitening needs more references '
                  'than dimensions; the two-layer concatenation was tried on Gardens Point and '
                  'the corridor only): ' + '; '.join(
                      f'{k[0]} {k[1]}: ' + ', '.join(f'{n} {_f(v[n]["score"])}' for n in sel_sets
                                                     if n in v) for k, v in partial.items())
                  + '.']
    lines += ['', f'**Chosen on the selection data: {chosen[0]}, {chosen[1]}.** The held-back '
              'data sets were run for the chosen variant and the earlier default only.', '']
    if costs:
        e = costs['estimated_ms']
        lines += [f'Cost (Lite0, `{costs["local_layer"]}`, K = {costs["k"]}, '
                  f'{costs["mode"]}; 1 thread, quiet-host estimates from ratios timed in one '
                  f'run, raw medians in brackets): `describe_one` with the local layer '
                  f'{e["with_local"]:.1f} ms against the default\'s 7.14 ms ('
                  f'{costs["median_ms"]["torch_with_local"]:.0f} / '
                  f'{costs["median_ms"]["torch_describe_one"]:.0f} ms in torch); re-ranking '
                  f'one query\'s shortlist {e["rerank_per_query"]:.1f} ms ('
                  f'{costs["median_ms"]["rerank"]:.1f} ms beside the default\'s '
                  f'{costs["median_ms"]["describe_one"]:.0f} ms OpenVINO `describe_one`); '
                  f'the local descriptors add {costs["local_bytes_per_place"] / 1024:.0f} KB '
                  'per place (float16) to the global descriptor\'s 13 KB.', '']
    lines += ['Before (the earlier default, single frame, filtered) and after (the chosen '
              'variant) on every shared pairing: paper max F1 / R@1 (tolerance), '
              'VPR_Tutorial multi-match AUC / std R@1 as VPR_Tutorial\'s `recallAtK(S, GThard, '
              'GTsoft)` computes it (the pairs true only in the soft ground truth set to min(S) '
              'first, so a neighbour of the exact frame within the soft tolerance does not '
              'count as a miss) / the strict R@1 of the exact frame (it must beat every other '
              'reference, its soft neighbours included; the score\'s).', '',
              '| data set | role | paper max F1 | paper R@1 | std AUC multi | std R@1 | '
              'strict R@1 exact |', '|---' * 7 + '|']
    worse = []
    for d in selection.DATASETS:
        rows = sel if d.role == 'selection' else held
        b, a = rows.get(BEFORE, {}).get(d.name), rows.get(chosen, {}).get(d.name)
        if b is None or a is None:
            lines.append(f'| {d.name} | {d.role} | not run | | | |')
            continue
        fb, fa = b['figures'], a['figures']
        lines.append(f'| {d.name} | {d.role} | '
                     + ' | '.join(f'{_f(fb[k])} -> {_f(fa[k])}' if k in fb and k in fa
                                  else 'n/a' for k in
                                  ('max_f1', 'recall_at_1', 'auc_multi', 'recall_at_1_std',
                                   'recall_at_1_exact_strict'))
                     + ' |')
        worse += [f'{d.name}: {k} {_f(fb[k])} -> {_f(fa[k])}'
                  for k in ('max_f1', 'recall_at_1', 'recall_at_1_std',
                            'recall_at_1_exact_strict')
                  if fa[k] < fb[k] - 1e-9]
    lines += ['', 'Pairings where the chosen variant is below the earlier default (max F1, '
              'R@1): ' + ('; '.join(worse) if worse else 'none') + '.', '']
    gp = held.get(chosen, {}).get('gardens_point day_right->night_right')
    if gp:
        f = gp['figures']
        lines += [f'Targets on Gardens Point day_right -> night_right (held back), single '
                  f'frame: multi-match AUC >= 0.74: {_f(f["auc_multi"])}; R@1 >= 0.85 '
                  '(VPR_Tutorial\'s `recallAtK` with its soft ground truth, the convention of '
                  f'HDC-DELF\'s 0.85): {_f(f["recall_at_1_std"])}; strict, the exact frame '
                  f'against every other reference: {_f(f["recall_at_1_exact_strict"])}. '
                  'This re-ranking is the default (`build-db --local auto`, the nodes\' '
                  '`rerank: auto`, `evaluate` / `calibrate --rerank auto`): see "Re-ranking '
                  'in the nodes" for the figures with every default.', '']
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument('--cache', default='/tmp/fmap_vpr_selection')
    parser.add_argument('--backbone', default='efficientnet_lite0')
    parser.add_argument('--layer', default='_blocks.9._act1')
    parser.add_argument('--pooling', default='pool5')
    parser.add_argument('--local', nargs='*', default=['_blocks.9'])
    parser.add_argument('--extra-layer', default=None)
    parser.add_argument('--k', nargs='*', type=int, default=[10, 20])
    parser.add_argument('--weights', nargs='*', type=float, default=[0.5, 1.0, 100.0])
    parser.add_argument('--modes', nargs='*', default=['mnn', 'spatial'])
    parser.add_argument('--held-back', action='store_true',
                        help='the held-back data sets (the final report of a chosen one)')
    parser.add_argument('--only', nargs='*', default=None,
                        help='data sets whose name starts with one of these')
    parser.add_argument('--json', default=None,
                        help='rows (default: CACHE/rerank/run_BACKBONE_ROLE[_ONLY].json, '
                             'which scripts/selection.py --write reads)')
    parser.add_argument('--describe-only', action='store_true',
                        help='only cache the local descriptors of the data sets (no figures)')
    parser.add_argument('--cost', action='store_true',
                        help='time describe_one with the first --local layer and re-ranking')
    args = parser.parse_args(argv)
    out = Path(args.cache) / 'rerank'
    out.mkdir(parents=True, exist_ok=True)
    if args.cost:
        c = cost(args.backbone, args.layer, args.local[0], args.k[0], args.modes[-1])
        c.update(local_layer=args.local[0], k=args.k[0], mode=args.modes[-1])
        (out / 'cost.json').write_text(json.dumps(c, indent=1))
        print(json.dumps(c, indent=1))
        return 0
    if not SHARED.is_dir():
        print(f'{SHARED} not found', file=sys.stderr)
        return 1
    torch.set_num_threads(1)
    roles = ('held-back',) if args.held_back else ('selection',)
    if args.only:
        selection.DATASETS = tuple(d for d in selection.DATASETS
                                   if d.name.startswith(tuple(args.only)))
    if args.describe_only:
        for layer in args.local:
            describe_local(args.backbone, layer, Path(args.cache), roles)
        return 0
    rows = run(args.backbone, args.layer, args.pooling, args.local, Path(args.cache), roles,
               args.k, args.weights, args.modes, args.extra_layer)
    meta = {'backbone': args.backbone, 'layer': args.layer, 'pooling': args.pooling}
    name = f'run_{args.backbone}_{roles[0]}' + ('_' + '_'.join(args.only) if args.only else '')
    Path(args.json or out / f'{name}.json').write_text(json.dumps({'meta': meta, 'rows': rows},
                                                                  indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(main())
