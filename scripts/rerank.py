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
from results import SCALE_FREE_DELTA, SHARED, folder_images
from selection import DataSet, _figures, describe, ground_truths, score

from fmap_vpr.backbones import get_spec
from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.evaluation import score_similarities, select_calibration_pairs
from fmap_vpr.extractor import FeatureExtractor
from fmap_vpr.images import read_image
from fmap_vpr.pipeline import calibrate_against_database
from fmap_vpr.pooling import Pooling, flatten_descriptors
from fmap_vpr.rerank import rerank_shortlists, rerank_similarities, whitening
from fmap_vpr.triplets import find_true_references


def needed(folder: str, count: int, roles: tuple[str, ...]) -> np.ndarray:
    rows = np.zeros(count, dtype=bool)
    for d in selection.DATASETS:
        if d.role not in roles:
            continue
        if folder == d.reference:
            rows[:] = True
        if folder == d.query:
            idx = np.arange(count)
            rows[idx[d.calibration]] = True
            rows[idx[d.test]] = True
    return rows


def describe_local(backbone: str, layer: str, cache: Path, roles: tuple[str, ...],
                   log=print) -> dict[str, np.ndarray]:
    """(N, H, W, C) float16 unit local descriptors of each folder (unused rows: 0), cached."""
    folders = sorted({f for d in selection.DATASETS if d.role in roles
                      for f in (d.reference, d.query)})
    out = {}
    ext = None
    for folder in folders:
        path = cache / 'local' / backbone / f'{folder.replace("/", "_")}@{layer}.npy'
        files = folder_images(folder)
        rows = np.flatnonzero(needed(folder, len(files), roles))
        full = None
        if path.is_file():
            full = np.load(path, mmap_mode='r')
            done = np.flatnonzero(np.abs(full[:, 0, 0, :]).sum(axis=1) > 0)
            if np.isin(rows, done).all():
                out[folder] = full
                continue
            full, rows = np.array(full), rows[~np.isin(rows, done)]
        if ext is None:
            ext = FeatureExtractor(backbone, runtime='torch', batch_size=16)
        t0 = time.time()
        values = np.concatenate([ext.local_descriptors([read_image(files[i]) for i in
                                                        rows[b:b + 64]], layer)
                                 for b in range(0, rows.size, 64)])
        if full is None:
            full = np.zeros((len(files), *values.shape[1:]), dtype=np.float16)
        full[rows] = values
        path.parent.mkdir(parents=True, exist_ok=True)
        np.save(path, full)
        out[folder] = full
        log(f'  local {backbone} {layer}: {rows.size} images of {folder} in '
            f'{time.time() - t0:.0f} s, {values.shape[1:]}')
    return out


def figures_from(d: DataSet, sims: np.ndarray, test: np.ndarray, nq: int, nr: int) -> dict:
    """Both families' figures of a (M_test, N) similarity matrix."""
    paper, hard, soft = ground_truths(d, nq, nr)
    run = score_similarities(sims, paper.matrix[test], d.window, soft.matrix[test],
                             hard.matrix[test])
    return _figures(run.figures)


def calibrated(d: DataSet, ref: np.ndarray, qry: np.ndarray, meta: dict) -> np.ndarray:
    idx = np.arange(len(qry))
    calib = idx[d.calibration]
    paper = ground_truths(d, len(qry), len(ref))[0]
    if d.ground_truth:
        found = find_true_references('ground_truth', ground_truth=paper.matrix,
                                     query_indices=calib)
    else:
        found = find_true_references('index', query_frames=calib, num_references=len(ref))
    frames, refs, _ = select_calibration_pairs(calib, found, d.tolerance)
    mask = calibrate_against_database(qry[frames], refs, ReferenceDatabase(ref, meta),
                                      delta=SCALE_FREE_DELTA, delta_mode='relative',
                                      exclusion=max(d.window, d.tolerance or 0))
    return mask.kept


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
        kept = calibrated(d, ref, qry, meta)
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
        for dims in (64, 128, 256):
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
            kept2 = calibrated(d, r2, q2, meta | {'layer': extra_layer})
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
    parser.add_argument('--json', default=None)
    args = parser.parse_args(argv)
    if not SHARED.is_dir():
        print(f'{SHARED} not found', file=sys.stderr)
        return 1
    torch.set_num_threads(1)
    roles = ('held-back',) if args.held_back else ('selection',)
    if args.only:
        selection.DATASETS = tuple(d for d in selection.DATASETS
                                   if d.name.startswith(tuple(args.only)))
    rows = run(args.backbone, args.layer, args.pooling, args.local, Path(args.cache), roles,
               args.k, args.weights, args.modes, args.extra_layer)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(main())
