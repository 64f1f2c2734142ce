"""Choosing the acceptance thresholds on a large map: time and resident memory.

The map is the large-map benchmark's (:func:`benchmarks.large_map.write_database`: the 3576
real Nordland summer descriptors of the default network, then blends of them; float16,
under the work folder). The calibration pairs are 50 real winter frames (1500..1549, their
summer places the true rows, +-10 references right), the mask keeps every second map, and
:func:`fmap_vpr.pipeline.attach_acceptance` chooses the single-frame and sequence thresholds
(the default sequence settings) as the calibration node does.

``--load mapped`` loads the database memory-mapped (what the nodes do: the exact matcher
streams the masked references block by block), ``--load whole`` reads it into memory (the
matcher then holds the masked unit references, as every calibration did before). Run each
in its own process: the figures are the peak resident memory (``VmHWM``, reset after the
map is written and the winter frames read) of loading the database and choosing the
thresholds, and their wall times.

    flock /tmp/fmap-heavy.lock python -m benchmarks.calibration_scale --work /tmp/x --load mapped
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.large_map import write_database
from benchmarks.scale import nordland
from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.extractor import FeatureExtractor
from fmap_vpr.mask import FeatureMask
from fmap_vpr.pipeline import attach_acceptance

FIRST, PAIRS, TOLERANCE, WINDOW = 1500, 50, 10, 10


def status_mib(key: str) -> float:
    """Return ``VmHWM``/``VmRSS`` of this process in MiB (Linux)."""
    with open('/proc/self/status') as f:
        for line in f:
            if line.startswith(key + ':'):
                return int(line.split()[1]) / 1024
    return float('nan')


def reset_peak() -> None:
    """Reset this process's ``VmHWM`` to its current resident memory (Linux >= 4.0)."""
    with open('/proc/self/clear_refs', 'w') as f:
        f.write('5')


def bench_calibration(work: Path, places: int, load: str, cache: Path | None = None) -> dict:
    """Choose the thresholds on the ``places`` map loaded as ``load``; return the figures."""
    path = write_database(work, places, cache,
                          log=lambda line: print(line, file=sys.stderr, flush=True))
    _, winter = nordland(cache or work / 'descriptors')
    maps = FeatureExtractor().num_maps
    queries = winter[FIRST:FIRST + PAIRS].reshape(PAIRS, maps, -1)
    rows = np.arange(FIRST, FIRST + PAIRS)
    reset_peak()
    before = status_mib('VmRSS')
    t0 = time.perf_counter()
    db = ReferenceDatabase.load(path, mmap=load == 'mapped')
    loaded_s = time.perf_counter() - t0
    mask = FeatureMask(db.backbone, db.layer, db.num_maps, np.arange(0, db.num_maps, 2),
                       database_fingerprint=db.fingerprint)
    t0 = time.perf_counter()
    acceptance = attach_acceptance(mask, db, queries, rows, window=WINDOW,
                                   tolerance=TOLERANCE)
    return {'places': places, 'load': load, 'memory_mapped': db.memory_mapped,
            'load_s': loaded_s, 'choose_s': time.perf_counter() - t0,
            'rss_mib_before_load': before, 'peak_rss_mib': status_mib('VmHWM'),
            'rss_mib_end': status_mib('VmRSS'), 'acceptance': acceptance.to_dict(),
            'summary': acceptance.summary()}


def main(argv: list[str] | None = None) -> int:
    """Run one load mode; print JSON."""
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--work', required=True, help='folder for the database (kept)')
    parser.add_argument('--places', type=int, default=100_000)
    parser.add_argument('--load', choices=('mapped', 'whole'), default='mapped')
    parser.add_argument('--cache', default=None, help='described Nordland frames')
    args = parser.parse_args(argv)
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    result = bench_calibration(work, args.places, args.load,
                               Path(args.cache) if args.cache else None)
    json.dump(result, sys.stdout, indent=1)
    print()
    return 0


if __name__ == '__main__':
    sys.exit(main())
