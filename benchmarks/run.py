"""`make bench`: speed and scale of fmap_vpr, with its targets -> bench.json + tables.

Sections (``--only`` picks some):

- ``calibration``: 50 triplets, C = 64..1280, efficient vs naive greedy;
- ``matching``: one query against 1442 / 10k / 100k references, full and masked, float32
  and float16 stores, beside the memory-bandwidth floor (plain numpy GEMV of the same
  matrix, memcpy); the float16 store's R@1 change on the shared sets;
- ``extraction``: per runtime (torch, openvino) and layer, 1 thread, on a 960x540 frame:
  preprocess / bare forward / graph / total ms and the ratio to the bare OpenVINO forward;
  batch-16 images/s and ``fmap-vpr build-db`` images/s per runtime (2 threads); extractor
  start-up with a cold and a warm model cache;
- ``ros``: a 960x540 bag -> ``recognition_node`` process at 30 / 60 / 90 Hz for 10 s each:
  answered, drops, latency, CPU per frame, memory, the highest drop-free rate, node start-up
  (cold / warm model cache), the torch runtime at 30 and 60 Hz (before), and the node with
  ``executor:=events`` at 30 / 60 / 90 Hz;
- ``ros-two-nodes``: two cameras (``/cam0``, ``/cam1``), a node each, at 30 Hz, with each
  executor;
- ``calibration-node``: 50th pair -> mask;
- ``sequence``: one frame of sequence matching at 1442 / 10k / 100k references, N = 5 and 10;
- ``scale``: the approximate index (``Matcher(index='ivf')``) against the exact scan at 100k /
  300k / 1M references of the default descriptor (real Nordland summer plus references made
  from them, 100 real winter queries): ms per query, agreement, index size and build time.
  Its references are written under ``--scale-dir`` (default: the system's temporary folder,
  6.7 GB at 1M) and removed afterwards.
- ``match-image``: the recognition node's ``~/match_image`` per frame, watched and unwatched.
- ``default-rule``: the node's default decision rule (sequences of 10 frames) at 60 Hz beside
  the single-frame rule (``sequence_length:=0``), each also with re-ranking (a DB built with
  ``--local _blocks.9``, ``rerank:=auto``), the default rule with one network thread and on
  a cold model cache: one node after the other, ``--default-rule-rounds`` rounds in turn,
  every node but the cold one on a warm model cache (benchmarks/default_rule.py).

Every timing is the median of repeated runs after warm-up, printed with min and max;
figures whose ratio is a target are timed round-robin in one run. The targets are reported
as MET / NOT MET and never asserted: on a shared or loaded machine the figures are noisy
(the load average before and after each section is recorded). "Before" figures: the torch
runtime in this run, and :data:`BEFORE` (the figures of the docs before the OpenVINO runtime).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
import traceback
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.core import (  # noqa: E402
    FLOOR_FACTOR,
    bench_calibration,
    bench_float16_recall,
    bench_matching,
)
from benchmarks.extraction import (  # noqa: E402
    FRAME_FOLDER,
    PACED_GAP_S,
    REAL_WEIGHT_BACKBONES,
    TARGET_PREPROCESS_MS,
    TARGET_RATIO,
    bench_extraction,
)
from benchmarks.ros_e2e import (  # noqa: E402
    DEFAULT_RATES,
    SEQUENCE_LENGTH,
    TARGET_ANSWERED_PERCENT,
    TARGET_HZ,
    TARGET_P95_MS,
    TWO_NODES_HZ,
    bench_calibration_e2e,
    bench_recognition_e2e,
    bench_two_nodes,
    prepare_inputs,
)
from benchmarks.scale import (  # noqa: E402
    QUICK_SIZES,
    TARGET_AGREEMENT,
    TARGET_MS,
    bench_scale,
)
from fmap_vpr.backbones import DEFAULT_BACKBONE  # noqa: E402
from fmap_vpr.images import list_images  # noqa: E402
from fmap_vpr.index import APPROXIMATE  # noqa: E402
from fmap_vpr.runtime import CACHE_DIR_ENV, resolve_runtime  # noqa: E402

SECTIONS = ('calibration', 'matching', 'extraction', 'ros', 'ros-two-nodes',
            'calibration-node', 'sequence', 'match-image', 'scale', 'default-rule')
#: Sequence matching's own share of a frame at 100k references, N = 10 (on top of matching).
SEQUENCE_TARGET_MS = 5.0
PAPER = {'match_1442_full_ms': 68.0, 'match_1442_filtered_ms': 43.9}
#: Figures before the OpenVINO runtime (torch eager): docs/benchmarks.md as of commit d63bd87
#: (2026-12-13: 640x360 night frames, torch 2 threads unless said) and earlier
#: measurements (960x540 frames, 1 thread).
BEFORE = {
    'describe_one_ms': (15.9, '960x540, 1 thread'),
    'preprocess_ms': (3.1, '960x540 resize + normalise'),
    'forward_ms': (11.6, 'torch eager, 224x224, 1 thread'),
    'batch16_images_per_s': (84.9, 'old docs: 11.785 ms/img, 640x360, 2 threads'),
    'node_60hz_answered_percent': (72.0, '960x540 at 60 Hz'),
    'node_60hz_p95_ms': (44.0, '960x540 at 60 Hz'),
    'node_30hz_p95_ms': (31.0, '960x540 (old docs, 640x360: 27.2)'),
    'node_max_drop_free_hz': (30.0, 'old docs: 640x360, rates 5..40 Hz'),
    'node_startup_s': (1.7, 'old docs: torch, 640x360'),
}
#: A node starts in under this many seconds with a warm model cache.
TARGET_STARTUP_S = 2.0
#: Pairings of the float16 R@1 table in --quick runs (Nordland's 7152 frames left out).
QUICK_RECALL = ('gardens_point day_right->night_right', 'gardens_point day_left->night_right',
                'corridor ref->query')


# ------------------------------------------------------------------------------ helpers
def machine_info() -> dict:
    """CPU model, cores, memory, library versions and torch threads."""
    model = platform.processor() or 'unknown'
    try:
        for line in Path('/proc/cpuinfo').read_text().splitlines():
            if line.startswith('model name'):
                model = line.split(':', 1)[1].strip()
                break
    except OSError:
        pass
    mem = float('nan')
    try:
        for line in Path('/proc/meminfo').read_text().splitlines():
            if line.startswith('MemTotal'):
                mem = int(line.split()[1]) / 2**20
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    try:
        import openvino
        ov_version = openvino.__version__
    except ImportError:
        ov_version = None
    return {'cpu_model': model, 'logical_cores': os.cpu_count(), 'usable_cores': usable,
            'memory_gib': mem, 'python': platform.python_version(), 'numpy': np.__version__,
            'torch': torch.__version__, 'openvino': ov_version,
            'torch_threads': torch.get_num_threads(), 'platform': platform.platform(),
            'load_average': list(os.getloadavg()),
            'env': {k: os.environ.get(k) for k in ('OMP_NUM_THREADS', 'OMP_WAIT_POLICY',
                                                   'OPENBLAS_NUM_THREADS', 'MKL_NUM_THREADS',
                                                   CACHE_DIR_ENV)}}


def cpu_snapshot() -> tuple[float, float, float]:
    """Return (monotonic s, busy CPU-s of the machine, CPU-s of this process + children)."""
    busy = float('nan')
    try:
        fields = [int(v) for v in Path('/proc/stat').read_text().split('\n', 1)[0].split()[1:]]
        # user nice system idle iowait irq softirq steal
        busy = (sum(fields[:3]) + sum(fields[5:8])) / os.sysconf('SC_CLK_TCK')
    except (OSError, ValueError):
        pass
    t = os.times()
    return time.monotonic(), busy, t.user + t.system + t.children_user + t.children_system


def other_cores(a: tuple, b: tuple) -> float:
    """Cores' worth of CPU that other processes used between two :func:`cpu_snapshot`.

    The node processes a section starts are its children: their CPU is this process's
    once they have exited (as they have at the end of a section).
    """
    dt = b[0] - a[0]
    return max(0.0, ((b[1] - a[1]) - (b[2] - a[2])) / dt) if dt > 0 else float('nan')


def clean(obj: object) -> object:
    """Make ``obj`` strict JSON: NaN/inf become None, numpy scalars plain numbers."""
    if isinstance(obj, dict):
        return {str(k): clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [clean(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return None if not math.isfinite(float(obj)) else float(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, Path):
        return str(obj)
    return obj


def target(name: str, goal: str, measured: object, met: bool | str | None,
           note: str = '') -> dict:
    """One target line: met None = not measured in this run, 'info' = reported only."""
    return {'target': name, 'goal': goal, 'measured': measured, 'met': met, 'note': note}


def verdict(met: bool | str | None) -> str:
    """Return MET / NOT MET / NOT MEASURED (REPORTED for figures without a target)."""
    if met == 'info':
        return 'REPORTED'
    return 'NOT MEASURED' if met is None else ('MET' if met else 'NOT MET')


def mmm(t: dict | None, key: str = 'median_ms') -> str:
    """Format 'median (min..max)' of a timing dict."""
    if not t:
        return '-'
    return f'{t[key]:.3f} ({t["min_ms"]:.3f}..{t["max_ms"]:.3f})'


def f2(value: float | None, digits: int = 2, suffix: str = '') -> str:
    """Format a number with ``digits`` decimals, '-' for None / NaN."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return '-'
    return f'{value:.{digits}f}{suffix}'


def table(title: str, header: list[str], rows: list[list], targets: list[dict] = ()) -> str:
    """Render a plain-text table followed by the section's target lines."""
    cells = [[str(c) for c in r] for r in rows]
    widths = [max([len(h)] + [len(r[i]) for r in cells]) for i, h in enumerate(header)]
    line = '  '.join(h.ljust(w) for h, w in zip(header, widths, strict=True))
    out = [f'\n== {title} ==', line, '-' * len(line)]
    out += ['  '.join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in cells]
    for t in targets:
        out.append(f'  target {t["target"]}: {t["goal"]} -> measured {t["measured"]}: '
                   f'{verdict(t["met"])}' + (f' ({t["note"]})' if t['note'] else ''))
    return '\n'.join(out)


def auto_runtime() -> str:
    """Return the runtime ``auto`` stands for on this machine's CPU."""
    return resolve_runtime('auto', torch.device('cpu'))


# ------------------------------------------------------------------------------ sections
def run_calibration(args: argparse.Namespace) -> dict:
    """Efficient vs naive calibration, 50 triplets."""
    maps = (64, 384) if args.quick else (64, 256, 384, 1280)
    rows = bench_calibration(maps=maps, triplets=50)
    at = next((r for r in rows if r['maps'] == 384 and r['rule'] == 'delta=0.1'), None)
    targets = [target('calibration 50 x 384, delta 0.1', '<= 20 ms',
                      f'{at["median_ms"]:.2f} ms' if at else None,
                      None if at is None else at['median_ms'] <= 20.0)]
    header = ['C', 'rule', 'ms median (min..max)', 'runs', 'kept', 'naive ms', 'speed-up']
    lines = [[r['maps'], r['rule'], mmm(r), r['runs'], r['kept'],
              f'{r["naive_median_ms"]:.0f}' if 'naive_median_ms' in r else '-',
              f'x{r["speedup_vs_naive"]:.0f}' if 'speedup_vs_naive' in r else '-']
             for r in rows]
    note = ('naive greedy form timed on 5 triplets and scaled to 50 (it is per-triplet), '
            'only where C <= 64; the efficient form processes all triplets as one batch')
    return {'rows': rows, 'targets': targets, 'note': note,
            'table': table('Calibration: 50 triplets (efficient vs naive greedy)', header,
                           lines, targets) + f'\n  {note}'}


def linear_fit(rows: list[dict]) -> dict:
    """Least-squares fit median_ms = a + b * N; b reported per 1000 references."""
    n = np.array([r['references'] for r in rows], dtype=float)
    t = np.array([r['median_ms'] for r in rows], dtype=float)
    if n.size < 2:
        return {'ms_per_1k_refs': None, 'intercept_ms': None, 'r2': None, 'points': int(n.size)}
    b, a = np.polyfit(n, t, 1)
    pred = a + b * n
    ss = float(((t - t.mean()) ** 2).sum())
    r2 = 1.0 - float(((t - pred) ** 2).sum()) / ss if ss > 0 else 1.0
    # Growth exponent from the two extreme sizes (1 = linear).
    k = math.log(t[-1] / t[0]) / math.log(n[-1] / n[0]) if t[0] > 0 and n[-1] > n[0] else None
    return {'ms_per_1k_refs': b * 1e3, 'intercept_ms': a, 'r2': r2, 'points': int(n.size),
            'growth_exponent': k}


def matching_targets(rows: list[dict], recall: list[dict], sizes: tuple[int, ...]
                     ) -> list[dict]:
    """Targets of the matching section from its rows and the float16 recall table."""
    by = {(r['references'], r['descriptor'], r['store']): r for r in rows}
    targets = []
    for d in ('full', 'masked'):
        r = by.get((1442, d, 'float32'))
        targets.append(target(f'match 1442 refs, {d}', '<= 0.5 ms (paper: 68 ms full, '
                              '43.9 ms filtered)', f'{r["median_ms"]:.3f} ms' if r else None,
                              None if r is None else r['median_ms'] <= 0.5))
    big = max(sizes)
    full = by.get((big, 'full', 'float32'))
    if big >= 100_000 and full:
        worst = max(by[(big, d, 'float32')]['median_ms'] for d in ('full', 'masked'))
        targets.append(target('match 100k refs', '<= 100 ms', f'{worst:.2f} ms (worst of '
                              'full/masked)', worst <= 100.0))
        targets.append(target('match 100k refs at the memory-bandwidth floor',
                              f'<= {FLOOR_FACTOR:g} x a plain numpy GEMV of the same matrix',
                              f'{full["median_ms"]:.2f} ms vs {full["floor_ms"]:.2f} ms = '
                              f'x{full["ratio_to_floor"]:.2f} (full, float32)',
                              full['ratio_to_floor'] <= FLOOR_FACTOR))
        targets.append(target('matcher memory at 100k refs', '<= 1 GiB',
                              f'{full["nbytes"] / 2**20:.0f} MiB (full, float32)',
                              full['nbytes'] <= 2**30))
    else:
        targets.append(target('match 100k refs', '<= 100 ms, at the bandwidth floor', None,
                              None, '--quick skips 100k'))
    halves = [(n, d) for (n, d, s) in by if s == 'float16' and (n, d, 'float32') in by]
    ok = all(2 * by[(n, d, 'float16')]['nbytes'] == by[(n, d, 'float32')]['nbytes']
             for n, d in halves)
    targets.append(target('float16 reference store', 'half the memory of float32',
                          f'{len(halves)} of {len(halves)} matchers at exactly half' if ok
                          else 'not half', bool(halves) and ok))
    done = [r for r in recall if 'skipped' not in r]
    if done:
        worst = max(abs(r[k]['float16']['delta_recall_at_1']) for r in done
                    for k in ('all_maps', 'filtered'))
        targets.append(target('float16 R@1 change on the shared sets', 'report (no target)',
                              f'largest absolute change {worst:.4f} over {len(done)} sets, '
                              'all maps and filtered', 'info'))
    return targets


def run_matching(args: argparse.Namespace) -> dict:
    """One query against growing DBs (full / masked, float32 / float16); float16 R@1."""
    sizes = (1442, 10_000) if args.quick else (1442, 10_000, 100_000)
    res = bench_matching(sizes=sizes)
    rows = res['rows']
    recall = bench_float16_recall(Path(args.out) / 'descriptors',
                                  names=QUICK_RECALL if args.quick else None)
    f32 = [r for r in rows if r['store'] == 'float32']
    fits = {d: linear_fit(sorted([r for r in f32 if r['descriptor'] == d],
                                 key=lambda r: r['references'])) for d in ('full', 'masked')}
    targets = matching_targets(rows, recall, sizes)
    header = ['N', 'D', 'descriptor', 'store', 'ms median (min..max)', 'runs', 'stored MiB',
              'floor ms', 'x floor', 'process RSS MiB', 'vs paper']
    lines = []
    for r in rows:
        paper = ''
        if r['references'] == 1442 and r['store'] == 'float32':
            p = PAPER['match_1442_full_ms' if r['descriptor'] == 'full'
                      else 'match_1442_filtered_ms']
            paper = f'{p} ms -> x{p / r["median_ms"]:.0f} faster'
        lines.append([r['references'], r['dim'], r['descriptor'], r['store'], mmm(r), r['runs'],
                      f'{r["nbytes"] / 2**20:.1f}', f2(r['floor_ms'], 3),
                      f2(r['ratio_to_floor'], 2), f'{r["resident_mib"]:.0f}', paper])
    text = table('Matching: one query, D = 5 x 384 (full) / 5 x 199 (masked)', header, lines,
                 targets)
    bw = res['bandwidth']
    gemv = max((r for r in f32 if r['descriptor'] == 'full'), key=lambda r: r['references'])
    text += (f'\n  floor = stored bytes / the read rate of a plain numpy GEMV (refs @ q) of '
             f'the float32 matrix, timed round-robin with the matcher; at N = '
             f'{gemv["references"]} full the GEMV reads {gemv["gemv_read_gbps"]:.1f} GB/s')
    if bw:
        text += (f'; memcpy of the same {bw["bytes"] / 2**20:.0f} MiB: '
                 f'{bw["memcpy"]["median_ms"]:.1f} ms = {bw["memcpy_gbps"]:.1f} GB/s read + '
                 'write')
    for d, f in fits.items():
        if f['ms_per_1k_refs'] is not None:
            text += (f'\n  growth ({d}, float32): {f["ms_per_1k_refs"]:.4f} ms per 1k '
                     f'references + {f["intercept_ms"]:.3f} ms (linear fit over {f["points"]} '
                     f'sizes, R^2 {f["r2"]:.3f}; exponent between the extreme sizes '
                     f'{f["growth_exponent"]:.2f}, 1 = linear)')
    by = {(r['references'], r['descriptor']): r for r in f32}
    ratios = [(n, by[(n, 'full')]['median_ms'] / by[(n, 'masked')]['median_ms'])
              for n in sizes if (n, 'full') in by and (n, 'masked') in by]
    text += '\n  full / masked time: ' + ', '.join(f'{n}: x{q:.2f}' for n, q in ratios) + \
        f' (paper at 1442: x{PAPER["match_1442_full_ms"] / PAPER["match_1442_filtered_ms"]:.2f})'
    header = ['dataset', 'refs', 'test', 'tolerance', 'maps kept', 'R@1 all f32', 'f16',
              'change', 'moved', 'R@1 filtered f32', 'f16', 'change', 'moved']
    lines = []
    for r in recall:
        if 'skipped' in r:
            lines.append([r['dataset'], 'skipped: ' + r['skipped']] + [''] * 11)
            continue
        a, f = r['all_maps'], r['filtered']
        lines.append([r['dataset'], r['references'], f'{r["test"]} ({r["test_queries"]})',
                      r['tolerance'], f'{r["maps_kept"]}/{r["maps_total"]}',
                      f'{a["float32"]["recall_at_1"]:.3f}', f'{a["float16"]["recall_at_1"]:.3f}',
                      f'{a["float16"]["delta_recall_at_1"]:+.4f}', a['float16']['changed'],
                      f'{f["float32"]["recall_at_1"]:.3f}', f'{f["float16"]["recall_at_1"]:.3f}',
                      f'{f["float16"]["delta_recall_at_1"]:+.4f}', f['float16']['changed']])
    layer = next((r['layer'] for r in recall if 'layer' in r), '?')
    text += table(f'float16 reference store: R@1 on the shared sets ({DEFAULT_BACKBONE}/'
                  f'{layer}, all maps and filtered with delta 0.1)', header, lines)
    text += ('\n  moved = test queries whose best reference differs from the float32 store\'s; '
             'calibration and test frames as `make results` (scripts/results.py); R@1 of '
             'the queries with a true match')
    return {'rows': rows, 'bandwidth': bw, 'fits': fits, 'full_over_masked': dict(ratios),
            'float16_recall': recall, 'targets': targets, 'paper': PAPER, 'table': text}


def _quick_build_db_folder(out: Path, count: int = 32) -> Path | None:
    """Return a folder of links to the first ``count`` benchmark frames (quick build-db)."""
    if not FRAME_FOLDER.is_dir():
        return None
    folder = out / f'build_db_images_{count}'
    folder.mkdir(parents=True, exist_ok=True)
    for p in list_images(FRAME_FOLDER)[:count]:
        link = folder / p.name
        if not link.exists():
            link.symlink_to(p)
    return folder


def extraction_targets(res: dict) -> list[dict]:
    """Targets of the extraction section."""
    auto = auto_runtime()
    row = next((r for r in res['rows'] if r['default'] and r['runtime'] == auto), None)
    ratio = row['ratio_to_bare_openvino'] if row else None
    prep = res.get('preprocessing')
    stream = prep['stream']['median_ms'] if prep else None
    pipeline = prep['pipeline']['median_ms'] if prep else None
    paced = prep['paced']['median_ms'] if prep else None
    targets = [target(f'describe_one of a {res["frame_shape"][1]}x{res["frame_shape"][0]} '
                      f'frame, default backbone, {res["threads"]} thread',
                      f'<= {TARGET_RATIO:g} x the bare OpenVINO forward',
                      f'{row["total"]["median_ms"]:.2f} ms / '
                      f'{row["bare_openvino_forward"]["median_ms"]:.2f} ms = x{ratio:.2f} '
                      f'(runtime {auto})' if ratio else None,
                      None if ratio is None else ratio <= TARGET_RATIO),
               target('preprocessing (crop + antialiased resize) per frame, a stream of '
                      'distinct 960x540 frames', f'< {TARGET_PREPROCESS_MS:g} ms',
                      f'{stream:.2f} ms' if stream is not None else None,
                      None if stream is None else stream < TARGET_PREPROCESS_MS),
               target('preprocessing per frame between the network calls (as in '
                      'describe_one)', 'report',
                      f'{pipeline:.2f} ms' if pipeline is not None else None, 'info'),
               target(f'preprocessing per frame, each after {PACED_GAP_S * 1e3:.0f} ms idle '
                      f'(a {1 / PACED_GAP_S:.0f} Hz camera)',
                      'report', f'{paced:.2f} ms' if paced is not None else None, 'info')]
    if res['build_db']:
        targets.append(target(f'build-db images/s at batch {res["batch"]} per runtime',
                              'report (no target)', ', '.join(
                                  f'{r["runtime"]} {r["images_per_s"]:.1f}'
                                  for r in res['build_db']), 'info'))
    return targets


def run_extraction(args: argparse.Namespace) -> dict:
    """Per runtime and layer, 1 thread, on a 960x540 frame; throughput; start-up."""
    out = Path(args.out) / 'extraction'
    out.mkdir(parents=True, exist_ok=True)
    if args.quick:
        res = bench_extraction(backbones=REAL_WEIGHT_BACKBONES, repeats=10, max_seconds=4.0,
                               random_weights=False, all_layers=False, out_dir=out,
                               build_db_folder=_quick_build_db_folder(out))
    else:
        res = bench_extraction(out_dir=out,
                               build_db_folder=FRAME_FOLDER if FRAME_FOLDER.is_dir() else None)
    targets = extraction_targets(res)
    header = ['runtime', 'backbone', 'layer (alias)', 'C', 'weights', 'prep ms', 'fwd ms',
              'graph ms', 'norm+pool ms', 'glue ms', 'total ms median (min..max)',
              'bare OV fwd ms', 'total / bare OV']
    lines = [[r['runtime'], r['backbone'], f'{r["layer"]} ({r["label"]})', r['maps'],
              'real' if r['weights'] == 'real' else 'random (timing only)',
              f2(r['preprocess']['median_ms']), f2(r['forward']['median_ms']),
              f2(r['graph']['median_ms']), f2(r['norm_pool_ms']), f2(r['glue_ms']),
              mmm(r['total']),
              f2(r['bare_openvino_forward']['median_ms']) if r['bare_openvino_forward']
              else '-', f2(r['ratio_to_bare_openvino'], 2, 'x')
              if r['ratio_to_bare_openvino'] else '-'] for r in res['rows']]
    same = [r.get('same_properties') for r in res['rows'] if 'same_properties' in r]
    note = (f'input: {res["frame"]} {res["frame_shape"]}; {res["threads"]} thread; '
            'prep = FeatureExtractor.prepare (crop + antialiased resize -> uint8 batch); fwd = '
            'the bare truncated network of that runtime on a ready normalised input (OpenVINO: '
            'the network-only graph compiled with the runtime\'s properties: '
            f'{"same properties in every row" if same and all(same) else "PROPERTIES DIFFER"}); '
            'graph = runtime call (normalise + network + pool5); total = describe_one; '
            'norm+pool = graph - fwd, glue = total - prep - graph (differences of medians: '
            'small negative values are noise); all functions of a layer timed round-robin')
    text = table('Feature extraction per runtime and layer (ms per frame)', header, lines,
                 targets) + f'\n  {note}'
    prep = res['preprocessing']
    header = ['measured as', 'prep ms median (min..max)', 'calls']
    lines = [[label, mmm(prep[mode]), prep[mode]['runs']] for mode, label in (
        ('stream', 'prepare() of each frame in turn'),
        ('pipeline', f'prepare(), then the {prep["runtime"]} graph on its batch'),
        ('paced', f'prepare() of each frame after {PACED_GAP_S * 1e3:.0f} ms asleep '
                  f'(a {1 / PACED_GAP_S:.0f} Hz camera)'))]
    text += table(f'Preprocessing ({prep["backbone"]} input {prep["input_size"][0]}x'
                  f'{prep["input_size"][1]}, {prep["threads"]} thread)', header, lines)
    text += (f'\n  frames: {prep["source"]}, cycled; the same function as the prep column '
             'above, where it is timed round-robin with every runtime\'s forward (torch\'s '
             'included) and so always after another network has run; paced: the same work '
             'right after the thread slept runs slower (cold caches, an idle core: what a '
             'node between 30 Hz frames sees, one at 60 Hz less)')
    build = {r['runtime']: r for r in res['build_db']}
    header = ['runtime', 'backbone', 'layer', 'threads', 'batch', 'ms/img', 'images/s',
              'build-db images/s']
    lines = [[r['runtime'], r['backbone'], r['layer'], r['threads'], r['batch'],
              f2(r['ms_per_image']), f2(r['images_per_s'], 1),
              f2(build[r['runtime']]['images_per_s'], 1)
              if r['backbone'] == DEFAULT_BACKBONE and r['runtime'] in build else '-']
             for r in res['throughput']]
    text += table(f'Batch {res["batch"]} throughput ({res["batch_threads"]} threads)', header,
                  lines)
    text += (f'\n  describe() of {res["batch_frames"]} in one batch; build-db = `fmap-vpr '
             f'build-db --images {res["build_db_folder"]} --batch-size {res["batch"]} '
             f'--threads {res["batch_threads"]}` (its printed images/s: reading + '
             'preprocessing + network, default backbone)')
    header = ['runtime', 'model cache', 'construct s', 'construct + warm-up frame s',
              'cache files before -> after']
    lines = [[r['runtime'], r['cache'], f2(r['construct_s']), f2(r['startup_s']),
              f'{r["cache_files_before"]} -> {r["cache_files_after"]}'] for r in res['startup']]
    text += table(f'Extractor start-up ({DEFAULT_BACKBONE}, what a node builds; in-process)',
                  header, lines)
    text += ''.join(f'\n  skipped {s}' for s in res['skipped'])
    return {**res, 'targets': targets, 'table': text}


def _inputs(args: argparse.Namespace) -> dict:
    if getattr(args, '_inputs', None) is None:
        args._inputs = prepare_inputs(Path(args.out) / 'ros')
    return args._inputs


def _rate_lines(rows: list[dict], runtime: str) -> list[list]:
    return [[runtime, f'{r["rate_hz"]:g}' + (' (probe)' if r.get('probe') else ''),
             r['published'], f2(r['publish_hz'], 1), r['answered'],
             f2(r['answered_percent'], 1), r['drops'], r['dds_lost'],
             r['node_counts']['dropped'], f2(r['latency']['p50_ms'], 1),
             f2(r['latency']['p95_ms'], 1), f2(r['latency']['max_ms'], 1),
             f2(r['node_cpu_percent'], 0), f2(r['cpu_ms_per_frame'], 1),
             f2(r['node_rss_mib'], 0), f2(r['node_hwm_mib'], 0)] for r in rows]


RATE_HEADER = ['runtime', 'rate Hz', 'published', 'pub Hz', 'answered', 'answered %', 'drops',
               'DDS lost', 'node dropped', 'p50 ms', 'p95 ms', 'max ms', 'node CPU %',
               'CPU ms/frame', 'RSS MiB', 'peak MiB']


def rate_targets(at: dict | None, what: str = '') -> list[dict]:
    """Answered, p95 latency and CPU per frame at :data:`TARGET_HZ` of row ``at``."""
    return [target(f'answered at {TARGET_HZ:g} Hz{what}', f'>= {TARGET_ANSWERED_PERCENT:g}%',
                   f'{at["answered_percent"]:.1f}% ({at["answered"]}/{at["published"]})'
                   if at else None,
                   None if at is None else at['answered_percent'] >= TARGET_ANSWERED_PERCENT),
            target(f'p95 latency at {TARGET_HZ:g} Hz{what}', f'<= {TARGET_P95_MS:g} ms',
                   f'{at["latency"]["p95_ms"]:.1f} ms' if at else None,
                   None if at is None else at['latency']['p95_ms'] <= TARGET_P95_MS),
            target(f'node CPU per frame at {TARGET_HZ:g} Hz{what}', 'report',
                   f'{at["cpu_ms_per_frame"]:.1f} ms ({at["node_cpu_percent"]:.0f}% of a '
                   'core)' if at else None, 'info' if at else None)]


def ros_targets(res: dict) -> list[dict]:
    """Targets of the single-node ROS section (default executor, then ``events``)."""
    tried = ', '.join(f'{r["rate_hz"]:g}' for r in res['rates'])
    targets = rate_targets(res['target_rate_row'], ' (960x540 rgb8, 10 s)')
    targets.append(target('highest rate with no drops', 'report',
                          f'{res["max_sustained_hz"]:g} Hz (rates tried: {tried}; with <= 1% '
                          f'drops: {res["max_rate_1pct_drops_hz"]:g} Hz)', 'info'))
    if 'startup_cold_s' in res:
        targets.append(target('node start-up, warm model cache', f'< {TARGET_STARTUP_S:g} s',
                              f'{res["startup_s"]:.2f} s (cold cache: '
                              f'{res["startup_cold_s"]:.2f} s)',
                              res['startup_s'] < TARGET_STARTUP_S))
    events = {r['rate_hz']: r for r in res.get('events_rates', [])}.get(TARGET_HZ)
    if events is not None:
        targets += rate_targets(events, ', executor events')
    return targets


def run_ros(args: argparse.Namespace) -> dict:
    """Recognition node end to end at 30 / 60 / 90 Hz (+ a probe), torch at 30 / 60 Hz."""
    res = bench_recognition_e2e(Path(args.out) / 'ros',
                                rates=(30, 60) if args.quick else DEFAULT_RATES,
                                seconds=3.0 if args.quick else 10.0, domain_id=args.domain_id,
                                probe_steps=0 if args.quick else 1,
                                torch_rates=() if args.quick else (30.0, TARGET_HZ),
                                sequence_rates=(30.0,) if args.quick else (30.0, TARGET_HZ),
                                events_rates=(TARGET_HZ,) if args.quick else DEFAULT_RATES,
                                inputs=_inputs(args))
    targets = ros_targets(res)
    seq = {r['rate_hz']: r for r in res['sequence_rates']}.get(30.0)
    targets.append(target(f'node with sequence matching (N = {SEQUENCE_LENGTH}) at 30 Hz: '
                          'p95 latency', f'<= {TARGET_P95_MS:g} ms (reported)',
                          f'{seq["latency"]["p95_ms"]:.1f} ms, {seq["answered_percent"]:.1f}% '
                          'answered' if seq else None, 'info' if seq else None))
    lines = (_rate_lines(res['rates'], auto_runtime())
             + _rate_lines(res['torch_rates'], 'torch')
             + _rate_lines(res['sequence_rates'], f'{auto_runtime()}, sequence {SEQUENCE_LENGTH}')
             + _rate_lines(res['events_rates'], f'{auto_runtime()}, executor events'))
    inp = res['inputs']
    w, h = inp['frame_size']
    note = (f'query bag {inp["bag"]} (gardens_point day_right, {inp["places"]} frames cycled '
            f'to {inp["bag_frames"]}, raw rgb8 {w}x{h}), DB {inp["references"]} x '
            f'{inp["maps"]} maps of {inp["backbone"]}/{inp["layer"]} (day_left); node: '
            f'{res["settings"]}, separate process, {res["seconds_per_rate"]:g} s per rate; '
            f'start-up (process start -> "ready:") {res["startup_s"]:.2f} s with a '
            f'{res["startup_cache"]} model cache'
            + (f' (torch loaded in the background {res["full_speed_s"]:.2f} s after the start: '
               'rates are measured from then)' if 'full_speed_s' in res else '')
            + (f', {res["startup_cold_s"]:.2f} s cold' if 'startup_cold_s' in res else '')
            + (f', torch runtime {res["torch_startup_s"]:.2f} s' if 'torch_startup_s' in res
               else '')
            + (f', with sequence matching {res["sequence_startup_s"]:.2f} s'
               if 'sequence_startup_s' in res else '')
            + (f', with executor events {res["events_startup_s"]:.2f} s'
               if 'events_startup_s' in res else '')
            + f'; idle RSS {res["node_idle"]["rss_mib"]:.0f} MiB; latency = place_match '
            'received - image handed to publish (same clock); answered + drops = published; '
            'CPU % of one core, CPU ms per answered frame')
    return {**res, 'targets': targets,
            'table': table('ROS end to end: bag player -> recognition_node -> place_match',
                           RATE_HEADER, lines, targets) + f'\n  {note}'}


def run_default_rule(args: argparse.Namespace) -> dict:
    """Time the default decision rule (sequences) and the single-frame rule at 60 Hz.

    Variants (benchmarks/default_rule.py) alternated ``--default-rule-rounds`` times, every
    node on a warm model cache: the ratios of their medians are the figures. Neither node
    has a mask (all maps, the larger descriptor).
    """
    from benchmarks.default_rule import (
        COLD,
        DEFAULT,
        ONE_THREAD,
        PLAIN,
        PLAIN_SINGLE,
        SINGLE,
        bench_default_rule,
        variants,
    )
    chosen = variants(plain=True, threads=not args.quick, cold=not args.quick)
    res = bench_default_rule(Path(args.out) / 'ros', _inputs(args), chosen, rate=TARGET_HZ,
                             seconds=3.0 if args.quick else 10.0,
                             rounds=1 if args.quick else args.default_rule_rounds,
                             domain_id=args.domain_id)
    got = {name: v['median'] for name, v in res['variants'].items()}
    targets = []
    for name in (DEFAULT, PLAIN):
        m = got.get(name)
        if m is None:
            continue
        what = f'{TARGET_HZ:g} Hz, {name} (sequence {SEQUENCE_LENGTH}), median of {m["rounds"]}'
        targets += [target(f'answered at {what}', f'>= {TARGET_ANSWERED_PERCENT:g}%',
                           f'{m["answered_percent"]:.1f}% (worst '
                           f'{m["min_answered_percent"]:.1f}%)',
                           m['answered_percent'] >= TARGET_ANSWERED_PERCENT),
                    target(f'p95 latency at {what}', f'<= {TARGET_P95_MS:g} ms',
                           f'{m["p95_ms"]:.1f} ms (worst {m["max_p95_ms"]:.1f} ms)',
                           m['p95_ms'] <= TARGET_P95_MS)]

    def ratio(a: str, b: str, key: str, unit: str) -> None:
        if a in got and b in got and got[b][key]:
            targets.append(target(f'{a} / {b}: {key}', 'report',
                                  f'x{got[a][key] / got[b][key]:.2f} ({got[a][key]:.1f} / '
                                  f'{got[b][key]:.1f} {unit})', 'info'))
    for a, b in ((DEFAULT, SINGLE), (PLAIN, PLAIN_SINGLE), (DEFAULT, PLAIN),
                 (ONE_THREAD, DEFAULT), (COLD, DEFAULT)):
        for key, unit in (('p95_ms', 'ms'), ('cpu_ms_per_frame', 'ms'), ('rss_mib', 'MiB')):
            ratio(a, b, key, unit)
    header = ['variant', 'round'] + RATE_HEADER[2:]
    lines = []
    for name, v in res['variants'].items():
        lines += [[name, r['round']] + line[2:]
                  for r, line in zip(v['rows'], _rate_lines(v['rows'], name))]
    medians = ['  medians over rounds: ' + '; '.join(
        f'{name} p95 {m["p95_ms"]:.1f} ms, CPU {m["cpu_ms_per_frame"]:.1f} ms/frame, '
        f'RSS {m["rss_mib"]:.0f} MiB' for name, m in got.items())]
    note = (f'recognition_node processes with config/default.yaml (decision rule: sequences '
            f'of {SEQUENCE_LENGTH} frames) and the overrides of each variant ('
            + '; '.join(f'{n}: {" ".join(v["params"]) or "none"}'
                        + (', DB built with --local none' if v['plain_db'] else '')
                        + (', empty model cache' if v['cold_cache'] else '')
                        for n, v in res['variants'].items())
            + f'), one after the other, {res["rounds"]} rounds in turn, '
            f'{res["seconds_per_run"]:g} s each, the ros section\'s bag and DB (build-db\'s '
            'defaults: local descriptors of _blocks.9, the nodes re-rank; and the same images '
            'built with --local none); every node but the cold one on a warm model cache; no '
            'mask; CPU ms per answered frame')
    return {**res, 'targets': targets,
            'table': table(f'The default decision rule at {TARGET_HZ:g} Hz', header, lines,
                           targets) + '\n' + '\n'.join(medians) + f'\n  {note}'}


def run_ros_two_nodes(args: argparse.Namespace) -> dict:
    """Two cameras, a recognition node each, at 30 Hz: default executor, then events."""
    runs = {executor: bench_two_nodes(Path(args.out) / 'ros', rate=TWO_NODES_HZ,
                                      seconds=3.0 if args.quick else 10.0,
                                      domain_id=args.domain_id, inputs=_inputs(args),
                                      params=[f'executor:={executor}'])
            for executor in ('single_threaded', 'events')}
    targets, lines = [], []
    for executor, res in runs.items():
        rows = res['streams']
        worst_answered = min(rows, key=lambda r: r['answered_percent'])
        worst_p95 = max(rows, key=lambda r: r['latency']['p95_ms'])
        what = '' if executor == 'single_threaded' else f', executor {executor}'
        targets += [target(f'two nodes at {TWO_NODES_HZ:g} Hz{what}: answered (each)',
                           f'>= {TARGET_ANSWERED_PERCENT:g}%',
                           f'{worst_answered["answered_percent"]:.1f}% (worst, '
                           f'{worst_answered["namespace"]})',
                           worst_answered['answered_percent'] >= TARGET_ANSWERED_PERCENT),
                    target(f'two nodes at {TWO_NODES_HZ:g} Hz{what}: p95 latency (each)',
                           f'<= {TARGET_P95_MS:g} ms',
                           f'{worst_p95["latency"]["p95_ms"]:.1f} ms (worst, '
                           f'{worst_p95["namespace"]})',
                           worst_p95['latency']['p95_ms'] <= TARGET_P95_MS)]
        lines += [[executor, r['namespace']] + line[1:]
                  for r, line in zip(rows, _rate_lines(rows, ''))]
    header = ['executor', 'namespace'] + RATE_HEADER[1:]
    first = runs['single_threaded']
    note = (f'two recognition_node processes (namespaces {", ".join(first["namespaces"])}, '
            'config/default.yaml, images on <ns>/image), two players in this process (BagPlayer '
            'remap /camera/image_raw -> <ns>/image) playing the same bag at once; start-up '
            + '; '.join(f'{executor} ' + ', '.join(f'{s:.1f} s' for s in res['startup_s'])
                        for executor, res in runs.items()) + ' (started together)')
    return {**first, 'events': runs['events'], 'targets': targets,
            'table': table(f'ROS end to end: two cameras at {TWO_NODES_HZ:g} Hz', header, lines,
                           targets) + f'\n  {note}'}


def run_calibration_node(args: argparse.Namespace) -> dict:
    """Calibration node: last (50th) pair published -> mask received."""
    res = bench_calibration_e2e(Path(args.out) / 'ros', runs=1 if args.quick else 3,
                                domain_id=args.domain_id, inputs=_inputs(args))
    t = res.get('last_pair_to_mask')
    targets = [target('50th pair -> mask published', 'report (no target)',
                      f'{t["median_ms"]:.1f} ms' if t else None, 'info' if t else None)]
    header = ['run', '50th pair -> mask ms', 'last frame described ms', 'calibrate+write ms',
              'kept', 'extra pairs']
    lines = [[r['run'], f'{r.get("last_pair_to_mask_ms", float("nan")):.1f}',
              f'{r.get("node_describe_last_ms", float("nan")):.1f}',
              f'{r.get("node_calibrate_ms", float("nan")):.1f}',
              f'{r.get("kept", "-")}/{r.get("num_maps", "-")}', r.get('extra_pairs', '-')]
             for r in res['runs']]
    note = (f'{res["num_pairs"]} pairs (image + PoseStamped, stride 1) played at '
            f'{res["rate_hz"]:g} Hz; median {mmm(t)} ms over the runs; the split comes from '
            'the node\'s log times (wall clock): describing the last frame, then calibration '
            'against the DB + mask publish + mask file write')
    return {**res, 'targets': targets,
            'table': table('Calibration node end to end', header, lines, targets)
            + f'\n  {note}'}


def run_sequence(args: argparse.Namespace) -> dict:
    """One steady-state frame of sequence matching (distances given) at growing DBs."""
    from benchmarks.sequence import bench_sequence
    sizes = (1442, 10_000) if args.quick else (1442, 10_000, 100_000)
    rows = bench_sequence(sizes=sizes, repeats=50 if args.quick else 200, descriptor_dim=995)
    at = next((r for r in rows if r['references'] == 100_000 and r['length'] == 10
               and r['num_velocities'] == 3 and 'descriptor_dim' not in r), None)
    targets = [target('sequence step 100k refs, N = 10, 3 velocities',
                      f'<= {SEQUENCE_TARGET_MS:.0f} ms (on top of single-frame matching)',
                      f'{at["median_ms"]:.2f} ms (CPU {at["cpu_median_ms"]:.2f} ms)'
                      if at else None,
                      None if at is None else at['median_ms'] <= SEQUENCE_TARGET_MS)]
    header = ['N_refs', 'N', 'velocities', 'V', 'ms median (min..max)', 'CPU ms median',
              'runs', 'contrast ms', 'buffer MiB', 'single frame ms']
    lines = [[r['references'], r['length'], r['velocities'], r['num_velocities'], mmm(r),
              f'{r["cpu_median_ms"]:.3f}', r['runs'],
              f'{r["contrast_median_ms"]:.3f}' if 'contrast_median_ms' in r else '-',
              f'{r["buffer_mib"]:.1f}' if 'buffer_mib' in r else '-',
              f'{r["single_frame_candidates_median_ms"]:.3f}'
              if 'single_frame_candidates_median_ms' in r else '-'] for r in rows]
    note = ('SequenceMatcher.update with the distances given, full buffer, top-5 candidates; '
            '"whole frame" rows: SequenceMatcher.match from a D = 995 descriptor (5 x 199 '
            'maps) next to the single-frame Matcher.candidates')
    return {'rows': rows, 'targets': targets, 'note': note,
            'table': table('Sequence matching: one frame', header, lines, targets)
            + f'\n  {note}'}


def run_scale(args: argparse.Namespace) -> dict:
    """Approximate index vs exact scan at growing sizes (see benchmarks/scale.py)."""
    import tempfile

    from benchmarks.scale import SIZES

    sizes = tuple(args.scale_sizes or (QUICK_SIZES if args.quick else SIZES))
    res = bench_scale(Path(args.scale_dir or tempfile.gettempdir()) / 'fmap_vpr_scale',
                      sizes=sizes, kinds=tuple(args.scale_kinds),
                      probe_fractions=(0.1, 0.2, 1 / 3), ef_values=(128, 256))
    rows = res['rows']
    header = ['N', 'search', 'ms median (min..max)', 'p95 ms', 'same best as exact',
              '|quality - exact| median / max', 'index MiB', 'rows on disk GiB', 'build s',
              'process RSS MiB', 'R@1 (+-10)']
    lines = []
    for k, r in enumerate(rows):
        if k == 0 or rows[k - 1]['references'] != r['references']:
            lines.append([r['references'], 'exact (float16 scan)', mmm(r['exact']), '',
                          '1.000', '0 / 0', '', f'{r["rows_file_bytes"] / 2**30:.2f} (in memory)',
                          '', '', f'{r["exact_correct"]:.2f}'])
        lines.append([r['references'], f'{r["search"]} + exact re-rank', mmm(r['approx']),
                      f2(r['p95_ms']), f'{r["agreement"]:.3f}',
                      f'{r["quality_abs_diff_median"]:.2g} / {r["quality_abs_diff_max"]:.2g}',
                      f'{r["index_bytes"] / 2**20:.0f}', f'{r["rows_file_bytes"] / 2**30:.2f}',
                      f'{r["build_s"]:.0f}', f'{r["resident_mib"]:.0f}',
                      f'{r["approx_correct"]:.2f}'])
    targets = []
    for r in rows:
        ok = r['approx']['median_ms'] <= TARGET_MS and r['agreement'] >= TARGET_AGREEMENT
        targets.append(target(f'index at {r["references"]} references, {r["search"]}',
                              f'median <= {TARGET_MS:g} ms, same best as exact >= '
                              f'{100 * TARGET_AGREEMENT:g}%',
                              f'{r["approx"]["median_ms"]:.2f} ms, {100 * r["agreement"]:.0f}%',
                              ok))
    p = rows[0]['params'] if rows else {}
    text = table(f'Scale: one query, D = 3360 (all maps), {res["queries"]} Nordland winter '
                 'queries', header, lines, targets)
    text += (f'\n  references: the 3576 Nordland summer descriptors, then blends of two random '
             f'summer places with log-normal noise; window {res["window"]}; index: projection '
             f'to {p.get("projection_dim")} dims, IVF searched in the lists shown, 8-bit '
             'codes, or an HNSW graph (M links, candidate list ef) of float32 rows; index '
             'built on all cores, searched on 1 FAISS thread; exact scan 1 torch thread; '
             'R@1: best within 10 frames of the query\'s place')
    return {**res, 'targets': targets, 'table': text}


def run_match_image(args: argparse.Namespace) -> dict:
    """~/match_image per frame: unwatched (the default) and watched."""
    from benchmarks.match_image import bench_match_image
    res = bench_match_image(repeats=30 if args.quick else 100, domain_id=args.domain_id)
    targets = [target('match_image unwatched', 'report (no target)',
                      f'{res["rows"]["unwatched"]["median_ms"]:.3f} ms', 'info')]
    lines = [[name, mmm(t), t['runs']] for name, t in res['rows'].items()]
    note = (f'MatchImagePublisher.publish as the node calls it after place_match, '
            f'{res["query_size"]} day_left queries, day_right references from the folder; '
            f'picture {res["picture"]}; {res["received"]} pictures reached the viewer')
    return {**res, 'targets': targets,
            'table': table('match_image per frame', ['case', 'ms median (min..max)', 'runs'],
                           lines, targets) + f'\n  {note}'}


RUNNERS: dict[str, Callable[[argparse.Namespace], dict]] = {
    'calibration': run_calibration, 'matching': run_matching, 'extraction': run_extraction,
    'ros': run_ros, 'ros-two-nodes': run_ros_two_nodes,
    'calibration-node': run_calibration_node, 'sequence': run_sequence,
    'match-image': run_match_image, 'scale': run_scale, 'default-rule': run_default_rule}


# ------------------------------------------------------------------------------ before/after
def before_after(sections: dict) -> dict:
    """Before (old docs; torch runtime in this run) vs after (auto runtime)."""
    auto = auto_runtime()
    rows: list[list] = []

    def add(name: str, key: str | None, torch_value: float | None, auto_value: float | None,
            digits: int = 2) -> None:
        old, where = BEFORE.get(key, (None, '')) if key else (None, '')
        rows.append([name, f'{f2(old, digits)}' + (f' ({where})' if where else ''),
                     f2(torch_value, digits), f2(auto_value, digits)])

    ext = sections.get('extraction', {})
    by = {r['runtime']: r for r in ext.get('rows', []) if r['default']}
    tr, ar = by.get('torch'), by.get(auto)
    if tr or ar:
        def med(r: dict | None, k: str) -> float | None:
            return r[k]['median_ms'] if r else None
        add('describe_one 960x540, default layer, 1 thread (ms)', 'describe_one_ms',
            med(tr, 'total'), med(ar, 'total'))
        stream = ext['preprocessing']['stream']['median_ms'] if 'preprocessing' in ext else None
        add('preprocessing 960x540 (ms; the same function for both runtimes)', 'preprocess_ms',
            stream, stream)
        add('bare network forward, default layer (ms)', 'forward_ms', med(tr, 'forward'),
            med(ar, 'forward'))
        add('describe_one / bare OpenVINO forward', None,
            tr['ratio_to_bare_openvino'] if tr else None,
            ar['ratio_to_bare_openvino'] if ar else None)
    thr = {r['runtime']: r for r in ext.get('throughput', [])
           if r['backbone'] == DEFAULT_BACKBONE}
    if thr:
        add('batch 16 images/s, 2 threads', 'batch16_images_per_s',
            thr.get('torch', {}).get('images_per_s'), thr.get(auto, {}).get('images_per_s'), 1)
    build = {r['runtime']: r['images_per_s'] for r in ext.get('build_db', [])}
    if build:
        add('build-db images/s (batch 16, 2 threads)', None, build.get('torch'),
            build.get(auto), 1)
    ros = sections.get('ros', {})
    if ros.get('rates'):
        at = {r['rate_hz']: r for r in ros['rates']}
        tt = {r['rate_hz']: r for r in ros.get('torch_rates', [])}
        r60, t60, r30 = at.get(TARGET_HZ), tt.get(TARGET_HZ), at.get(30.0)
        add('node at 60 Hz: answered %', 'node_60hz_answered_percent',
            t60['answered_percent'] if t60 else None, r60['answered_percent'] if r60 else None,
            1)
        add('node at 60 Hz: p95 latency (ms)', 'node_60hz_p95_ms',
            t60['latency']['p95_ms'] if t60 else None,
            r60['latency']['p95_ms'] if r60 else None, 1)
        add('node at 60 Hz: CPU ms per frame', None, t60['cpu_ms_per_frame'] if t60 else None,
            r60['cpu_ms_per_frame'] if r60 else None, 1)
        t30 = tt.get(30.0)
        add('node at 30 Hz: p95 latency (ms)', 'node_30hz_p95_ms',
            t30['latency']['p95_ms'] if t30 else None, r30['latency']['p95_ms'] if r30 else None,
            1)
        add('node: highest drop-free rate (Hz)', 'node_max_drop_free_hz', None,
            ros['max_sustained_hz'], 0)
        add('node start-up, warm model cache (s)', 'node_startup_s',
            ros.get('torch_startup_s'), ros.get('startup_s'), 2)
    header = ['figure', 'before (old docs)', 'before: torch, this run',
              f'after: auto ({auto}), this run']
    return {'rows': rows, 'before': BEFORE,
            'table': table('Before / after the OpenVINO runtime', header, rows) if rows else ''}


# ------------------------------------------------------------------------------ report
def md_row(cells: list) -> str:
    """Return one Markdown table row of ``cells`` ('|' inside a cell escaped)."""
    return '| ' + ' | '.join(str(c).replace('|', '\\|') for c in cells) + ' |'


def write_markdown(report: dict, path: Path, args: argparse.Namespace) -> None:
    """Write the benchmark tables and the targets as a Markdown page."""
    m = report['machine']
    loads = ', '.join(f'{name} {res["load_average"][0]:.1f}'
                      for name, res in report['sections'].items())
    lines = ['# Benchmarks: speed and scale', '',
             'Regenerate with `make bench` (this page: `benchmarks/run.py --report '
             'docs/benchmarks.md`). Every timing is the median of repeated runs after '
             'warm-up, with min/max; figures whose ratio is a target are timed round-robin '
             'in one run; no test asserts a timing.', '',
             f'Machine: {m["cpu_model"]}, {m["usable_cores"]} cores, '
             f'{m["memory_gib"]:.0f} GiB; torch {m["torch"]}, OpenVINO {m["openvino"]}, '
             f'numpy {m["numpy"]}; run {report["started"]} .. {report.get("finished", "")}'
             + (' (quick)' if report['quick'] else '') + '.', '',
             f'Load average (1 min) when the run started: {m["load_average"][0]:.2f}; at the '
             f'start of each section: {loads}. Other work on the machine makes the figures '
             'pessimistic and noisy (each table says how many cores other processes used).',
             '', '## Targets', '', '| result | target | goal | measured |', '|---|---|---|---|']
    for res in report['sections'].values():
        for t in res['targets']:
            measured = f'{t["measured"]}' + (f' ({t["note"]})' if t['note'] else '')
            lines.append(md_row([verdict(t['met']), t['target'], t['goal'], measured]))
    ba = report.get('before_after', {})
    if ba.get('rows'):
        lines += ['', '## Before / after', '',
                  md_row(['figure', 'before (old docs)',
                          'before: torch runtime, this run', 'after: auto runtime, this run']),
                  '|---|---|---|---|']
        lines += [md_row(row) for row in ba['rows']]
    lines += ['', '## Tables', '']
    for name, res in report['sections'].items():
        lines += [f'### {name}', '', '```', res['table'].strip('\n'),
                  f'[{res["seconds"]:.0f} s; load average {res["load_average"][0]:.2f} -> '
                  f'{res["load_average"][1]:.2f}; other processes used '
                  f'{res["other_processes_cores"]:.2f} cores]', '```', '']
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text('\n'.join(lines))


def main(argv: list[str] | None = None) -> int:
    """Run the selected sections; write OUT/bench.json; print the tables."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--out', default='out/bench', help='output folder (bench.json, bags)')
    parser.add_argument('--only', nargs='+', choices=SECTIONS, help='sections to run')
    parser.add_argument('--quick', action='store_true', help='fewer sizes, rates and repeats')
    parser.add_argument('--default-rule-rounds', type=int, default=2,
                        help='default-rule section: times each variant runs, in turn')
    parser.add_argument('--threads', type=int, default=2,
                        help='torch threads of the calibration / matching / DB sections')
    parser.add_argument('--domain-id', type=int,
                        default=int(os.environ.get('ROS_DOMAIN_ID', '44') or 44),
                        help='ROS domain of the end-to-end sections (default $ROS_DOMAIN_ID '
                             'or 44)')
    parser.add_argument('--scale-sizes', type=int, nargs='+',
                        help='reference counts of the scale section (default 100k 300k 1M)')
    parser.add_argument('--scale-kinds', nargs='+', default=['ivf'], choices=APPROXIMATE,
                        help='index kinds of the scale section (default ivf; hnsw builds '
                             'take minutes at 1M)')
    parser.add_argument('--scale-dir', help='folder of the scale section\'s references '
                        '(default: the system\'s temporary folder)')
    parser.add_argument('--report', default=None,
                        help='also write the tables and targets as Markdown (e.g. '
                             'docs/benchmarks.md)')
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    # Compiled models of this run (and of the nodes it starts) live under the output folder.
    os.environ.setdefault(CACHE_DIR_ENV, str((out / 'model_cache').resolve()))
    torch.set_num_threads(args.threads)
    report = {'machine': machine_info(), 'quick': args.quick,
              'started': time.strftime('%Y-%m-%d %H:%M:%S'), 'sections': {}}
    print(f'machine: {report["machine"]["cpu_model"]}, {report["machine"]["usable_cores"]} '
          f'cores, torch {report["machine"]["torch"]}, OpenVINO '
          f'{report["machine"]["openvino"]}, load {report["machine"]["load_average"][0]:.2f}',
          flush=True)
    failed = []
    for name in args.only or SECTIONS:
        print(f'\n--- {name} ---', flush=True)
        torch.set_num_threads(args.threads)
        t0, load0, cpu0 = time.perf_counter(), os.getloadavg()[0], cpu_snapshot()
        try:
            res = RUNNERS[name](args)
        except Exception as exc:  # noqa: BLE001 - report it, go on with the other sections
            traceback.print_exc()
            res = {'error': f'{type(exc).__name__}: {exc}', 'targets': [],
                   'table': f'\n== {name} ==\n  FAILED: {type(exc).__name__}: {exc}'}
            failed.append(name)
        res['seconds'] = time.perf_counter() - t0
        res['load_average'] = [load0, os.getloadavg()[0]]
        res['other_processes_cores'] = other_cores(cpu0, cpu_snapshot())
        if res['other_processes_cores'] > 0.3:
            res['table'] += (f'\n  WARNING: other processes used '
                             f'{res["other_processes_cores"]:.2f} of the '
                             f'{report["machine"]["usable_cores"]} cores during this section: '
                             'figures are pessimistic and noisy')
        report['sections'][name] = res
        (out / 'bench.json').write_text(json.dumps(clean(report), indent=1))
    report['finished'] = time.strftime('%Y-%m-%d %H:%M:%S')
    report['before_after'] = before_after(report['sections'])
    (out / 'bench.json').write_text(json.dumps(clean(report), indent=1))
    print('\n' + '=' * 30 + ' summary ' + '=' * 30)
    m = report['machine']
    print(f'{m["cpu_model"]}, {m["usable_cores"]} cores, {m["memory_gib"]:.0f} GiB, torch '
          f'{m["torch"]}, OpenVINO {m["openvino"]}, numpy {m["numpy"]}')
    for res in report['sections'].values():
        print(res['table'])
        print(f'  [{res["seconds"]:.0f} s, load average {res["load_average"][0]:.2f} -> '
              f'{res["load_average"][1]:.2f}, other processes '
              f'{res["other_processes_cores"]:.2f} cores]')
    print(report['before_after']['table'])
    print('\ntargets:')
    for res in report['sections'].values():
        for t in res['targets']:
            print(f'  {verdict(t["met"]):12s} {t["target"]}: {t["goal"]} (measured '
                  f'{t["measured"]})')
    if args.report:
        write_markdown(report, Path(args.report), args)
        print(f'wrote {args.report}')
    print(f'\nwrote {out / "bench.json"}' + (f'; FAILED sections: {", ".join(failed)}'
                                            if failed else ''))
    return 1 if failed else 0


if __name__ == '__main__':
    raise SystemExit(main())
