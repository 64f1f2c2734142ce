"""`make results`: accuracy of Feature Map Filtering on ../shared/datasets -> docs/results.md.

For each dataset, backbone and layer: calibrate on 50 query frames before the evaluated
section, then baseline vs filtered max F1, AUC-PR, R@1 and maps kept, with the paper's
absolute delta (0.1) and the scale-free rule. Writes tables, bar charts, PR curves and a
strip of example frames where filtering fixes a wrong match.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get('FMAP_VPR_SHARED', REPO.parent / 'shared')) / 'datasets'

# name: (reference folder, query folder, calibration slice, test slice, tolerance, window)
DATASETS = {
    'gardens_point day_right->night_right': ('gardens_point/day_right',
                                             'gardens_point/night_right',
                                             '0:50', '50:', 2, 10, None),
    'gardens_point day_left->night_right': ('gardens_point/day_left',
                                            'gardens_point/night_right',
                                            '0:50', '50:', 2, 10, None),
    'nordland_tiny summer->winter': ('nordland_tiny/summer', 'nordland_tiny/winter',
                                     '1400:1500:2', '1500:2500', 10, 10, None),
    'corridor ref->query': ('corridor/ref', 'corridor/query', '0:50', '50:', None, 5,
                            'corridor/ground_truth.csv'),
}
LAYERS = {
    'mobilenet_v2': None,
    'efficientnet_lite0': None,
}
SCALE_FREE_DELTA = 1.0


def layers_for(backbone: str) -> list[str]:
    from fmap_vpr.backbones import get_spec
    if LAYERS.get(backbone):
        return LAYERS[backbone]
    spec = get_spec(backbone)
    # conv2..conv5, as the paper's layers.
    aliases = [a for a in ('conv2', 'conv3', 'conv4', 'conv5') if a in spec.aliases]
    return [spec.aliases[a] for a in aliases]


def run(out: Path, backbones, datasets, cache: Path, log=print) -> list[dict]:
    from fmap_vpr.database import ReferenceDatabase
    from fmap_vpr.describe import describe_paths
    from fmap_vpr.evaluation import evaluate_descriptors, parse_slice
    from fmap_vpr.extractor import FeatureExtractor
    from fmap_vpr.groundtruth import GroundTruth
    from fmap_vpr.images import list_images
    from fmap_vpr.triplets import references_from_ground_truth

    rows = []
    for backbone in backbones:
        for layer in layers_for(backbone):
            extractor = FeatureExtractor(backbone, layer)
            for name in datasets:
                ref_dir, q_dir, calib, test, tol, window, gt_file = DATASETS[name]
                ref_paths = list_images(SHARED / ref_dir)
                q_paths = list_images(SHARED / q_dir)
                t0 = time.time()
                ref = describe_paths(extractor, ref_paths, desc=f'{name} ref', cache_dir=cache,
                                     progress=sys.stderr.isatty())
                qry = describe_paths(extractor, q_paths, desc=f'{name} query', cache_dir=cache,
                                     progress=sys.stderr.isatty())
                extract_s = time.time() - t0
                idx = np.arange(len(q_paths))
                c_idx, t_idx = idx[parse_slice(calib)], idx[parse_slice(test)]
                if gt_file:
                    gt = GroundTruth.from_file(SHARED / gt_file, len(q_paths), len(ref_paths))
                    c_refs = references_from_ground_truth(gt.matrix, c_idx)
                else:
                    gt = GroundTruth.from_frames(len(q_paths), len(ref_paths), tol)
                    c_refs = c_idx
                db = ReferenceDatabase(ref, extractor.metadata())
                for mode, delta in (('absolute', 0.1), ('relative', SCALE_FREE_DELTA)):
                    res = evaluate_descriptors(db, qry, gt, c_idx, t_idx, c_refs,
                                               window=window, delta=delta, delta_mode=mode,
                                               exclusion=max(window, tol or 0))
                    r = res.report
                    row = {'dataset': name, 'backbone': backbone, 'layer': layer,
                           'delta_mode': mode, 'delta': delta, 'maps_total': r['maps_total'],
                           'maps_kept': r['maps_kept'], 'baseline': r['baseline'],
                           'filtered': r['filtered'], 'extract_s': extract_s,
                           'curves': {k: (getattr(res, k).curve.recall.tolist(),
                                          getattr(res, k).curve.precision.tolist())
                                      for k in ('baseline', 'filtered')},
                           'fixed': fixed_examples(res, gt, t_idx)}
                    rows.append(row)
                    log(f'{name:40s} {backbone:18s} {layer:20s} {mode:8s} '
                        f'kept {r["maps_kept"]:4d}/{r["maps_total"]:4d}  max F1 '
                        f'{r["baseline"]["max_f1"]:.3f} -> {r["filtered"]["max_f1"]:.3f}  '
                        f'R@1 {r["baseline"]["recall_at_1"]:.3f} -> '
                        f'{r["filtered"]["recall_at_1"]:.3f}')
    return rows


def fixed_examples(res, gt, test_idx, limit: int = 3) -> list[tuple[int, int, int]]:
    """(query, wrong baseline match, right filtered match) triples."""
    out = []
    for i, qi in enumerate(test_idx):
        b, f = int(res.baseline.best[i]), int(res.filtered.best[i])
        if not gt.matrix[qi, b] and gt.matrix[qi, f]:
            out.append((int(qi), b, f))
            if len(out) >= limit:
                break
    return out


def cpu_model() -> str:
    """Return the CPU model name (Linux), else the architecture."""
    try:
        for line in Path('/proc/cpuinfo').read_text().splitlines():
            if line.startswith('model name'):
                return line.split(':', 1)[1].strip()
    except OSError:
        pass
    return platform.machine()


def write_report(rows: list[dict], out: Path) -> None:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    from fmap_vpr.images import list_images, read_image

    out.mkdir(parents=True, exist_ok=True)
    fig_dir = out / 'results'
    fig_dir.mkdir(exist_ok=True)
    lines = ['# Results: Feature Map Filtering on the shared datasets', '',
             'Regenerate with `make results` (writes this file and the figures in '
             '`docs/results/`).',
             f'Machine: {cpu_model()}, {os.cpu_count()} CPU cores, '
             f'{platform.python_implementation()} {platform.python_version()}; '
             f'generated {time.strftime("%Y-%m-%d")}.', '',
             'Protocol: calibration on 50 query frames before the evaluated section '
             '(random negatives outside the window, seed 0), then single-frame matching '
             'of every test query against all references (cosine distance, quality ratio, '
             'window as listed). "abs" = the paper\'s absolute delta 0.1; "rel" = the '
             f'scale-free rule with delta {SCALE_FREE_DELTA} (see README). Max F1 and '
             'AUC-PR over the exact threshold sweep.', '']
    datasets = list(dict.fromkeys(r['dataset'] for r in rows))
    lines += ['## Summary', '',
              '| dataset | delta | configurations | mean max F1 change | improved | '
              'best filtered max F1 |', '|---|---|---|---|---|---|']
    for ds in datasets:
        for mode in ('absolute', 'relative'):
            sel = [r for r in rows if r['dataset'] == ds and r['delta_mode'] == mode]
            if not sel:
                continue
            gains = [r['filtered']['max_f1'] - r['baseline']['max_f1'] for r in sel]
            best = max(sel, key=lambda r: r['filtered']['max_f1'])
            lines.append(f'| {ds} | {mode} | {len(sel)} | {np.mean(gains):+.3f} | '
                         f'{sum(g > 0 for g in gains)}/{len(sel)} | '
                         f'{best["filtered"]["max_f1"]:.3f} ({best["backbone"]} '
                         f'`{best["layer"]}`) |')
    lines.append('')
    for ds in datasets:
        sel = [r for r in rows if r['dataset'] == ds]
        ref_dir, q_dir, calib, test, tol, window, gt_file = DATASETS[ds]
        lines += [f'## {ds}', '',
                  f'Reference `{ref_dir}`, query `{q_dir}`, calibration `{calib}`, test '
                  f'`{test}`, tolerance {"file " + gt_file if gt_file else f"{tol} frames"}, '
                  f'window {window}.', '',
                  '| backbone | layer | delta | maps kept | max F1 base | max F1 filt | '
                  'AUC base | AUC filt | R@1 base | R@1 filt | R@100%P base | R@100%P filt |',
                  '|---|---|---|---|---|---|---|---|---|---|---|---|']
        for r in sel:
            b, f = r['baseline'], r['filtered']
            lines.append(
                f'| {r["backbone"]} | `{r["layer"]}` | {r["delta_mode"][:3]} | '
                f'{r["maps_kept"]}/{r["maps_total"]} '
                f'({100 * r["maps_kept"] / r["maps_total"]:.0f}%) | {b["max_f1"]:.3f} | '
                f'{f["max_f1"]:.3f} | {b["auc_pr"]:.3f} | {f["auc_pr"]:.3f} | '
                f'{b["recall_at_1"]:.3f} | {f["recall_at_1"]:.3f} | '
                f'{b["recall_at_100p"]:.3f} | {f["recall_at_100p"]:.3f} |')
        slug = ds.split()[0] + '_' + ds.split()[1].replace('->', '_to_')
        # Bar chart of max F1 per layer.
        fig, axes = plt.subplots(1, 2, figsize=(11, 3.6), dpi=100, sharey=True)
        for ax, mode in zip(axes, ('absolute', 'relative')):
            part = [r for r in sel if r['delta_mode'] == mode]
            x = np.arange(len(part))
            ax.bar(x - 0.2, [r['baseline']['max_f1'] for r in part], 0.4, label='baseline')
            ax.bar(x + 0.2, [r['filtered']['max_f1'] for r in part], 0.4, label='filtered')
            ax.set_xticks(x, [f'{r["backbone"][:9]}\n{r["layer"]}' for r in part],
                          fontsize=6)
            ax.set_title(f'{ds}: delta {mode}', fontsize=8)
            ax.set_ylim(0, 1)
        axes[0].set_ylabel('max F1')
        axes[0].legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(fig_dir / f'{slug}_maxf1.png')
        plt.close(fig)
        # PR curves of the best filtered configuration.
        best = max(sel, key=lambda r: r['filtered']['max_f1'])
        fig, ax = plt.subplots(figsize=(4.5, 3.6), dpi=100)
        for k in ('baseline', 'filtered'):
            rec, prec = best['curves'][k]
            order = np.argsort(rec, kind='stable')
            ax.plot(np.asarray(rec)[order], np.asarray(prec)[order],
                    label=f'{k} (max F1 {best[k]["max_f1"]:.2f})')
        ax.set_xlabel('recall')
        ax.set_ylabel('precision')
        ax.set_title(f'{best["backbone"]} {best["layer"]} ({best["delta_mode"]})', fontsize=8)
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(fig_dir / f'{slug}_pr.png')
        plt.close(fig)
        lines += ['', f'![max F1 per layer](results/{slug}_maxf1.png)',
                  f'![PR curves](results/{slug}_pr.png)']
        # Example strip: query, wrong baseline match, right filtered match.
        ex = next((r for r in sel if r['fixed']), None)
        if ex is not None:
            refs, qs = list_images(SHARED / ref_dir), list_images(SHARED / q_dir)
            trip = ex['fixed'][:3]
            fig, axes = plt.subplots(len(trip), 3, figsize=(7.5, 1.9 * len(trip)), dpi=100,
                                     squeeze=False)
            for row_axes, (qi, b, f) in zip(axes, trip):
                for ax, (img, title) in zip(row_axes, (
                        (read_image(qs[qi]), f'query {qi}'),
                        (read_image(refs[b]), f'baseline: ref {b} (wrong)'),
                        (read_image(refs[f]), f'filtered: ref {f} (right)'))):
                    ax.imshow(img)
                    ax.set_title(title, fontsize=7)
                    ax.axis('off')
            fig.suptitle(f'{ex["backbone"]} {ex["layer"]} ({ex["delta_mode"]})', fontsize=8)
            fig.tight_layout()
            fig.savefig(fig_dir / f'{slug}_examples.jpg', pil_kwargs={'quality': 70})
            plt.close(fig)
            lines.append(f'![filtering fixes these matches](results/{slug}_examples.jpg)')
        lines.append('')
    lines += ['## What differs from the paper', '',
              '- Networks: ImageNet MobileNetV2 and EfficientNet-Lite0 (real weights from '
              'their PyPI packages), not HybridNet/AlexNet-Caffe, whose weights are not on '
              'this machine; no figure here is a HybridNet or AlexNet figure.',
              '- Datasets: Gardens Point (day/night), Nordland at 64x32 px (upscaled to the '
              'network input) and an indoor corridor, instead of St Lucia, full-resolution '
              'Nordland and Oxford RobotCar.',
              '- Image sizes: 224x224 network input; the shared sets are small (200, 3576, '
              '111 frames), so max-F1 differences of a few hundredths are within noise.',
              '']
    (out / 'results.md').write_text('\n'.join(lines))
    slim = [{k: v for k, v in r.items() if k != 'curves'} for r in rows]
    (fig_dir / 'results.json').write_text(json.dumps(slim, indent=1))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument('--out', default='docs')
    parser.add_argument('--backbones', nargs='+', default=['mobilenet_v2',
                                                            'efficientnet_lite0'])
    parser.add_argument('--datasets', nargs='+', default=list(DATASETS))
    parser.add_argument('--cache', default='out/cache')
    args = parser.parse_args(argv)
    if not SHARED.is_dir():
        print(f'{SHARED} not found', file=sys.stderr)
        return 1
    rows = run(Path(args.out), args.backbones, args.datasets, Path(args.cache))
    write_report(rows, Path(args.out))
    print(f'wrote {args.out}/results.md')
    return 0


if __name__ == '__main__':
    sys.exit(main())
