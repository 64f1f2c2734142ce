"""The recognition node with a map of a million places, fed at camera rate.

The map: the 3576 real Nordland summer descriptors of the default network (672 maps x 5
values) first, then blends of them (:func:`benchmarks.scale.write_references`), saved as a
reference database with float16 descriptors (6.7 GB for a million places) under the work
folder, never the repository. The queries: Nordland winter frames in a bag (MCAP, cycled),
played at ``rate`` by a :class:`~fmap_vpr.ros.player.BagPlayer` in this process;
``recognition_node`` runs as its own process with ``config/default.yaml``, the database
(loaded memory-mapped), ``index:=ivf`` (``--index hnsw``: the graph) and the single-frame
rule (``sequence_length:=0``).

The index is built once, before the node starts, by the code the node runs
(:func:`fmap_vpr.pipeline.build_matcher`, in this process: its time is reported, and the
process's peak resident memory, which counts the map's writing too) and stored in
``index_dir``; the node is then started once, loads it, is fed at ``rate`` and reports its
start-up time, the answered fraction, the latency (image published -> place_match
received) and its resident memory (``VmRSS`` / ``VmHWM`` of ``/proc/<pid>``).
``--build-in-node`` lets a first node start build it instead. Everything written is
removed at the end unless ``--keep``.

    flock /tmp/fmap-heavy.lock python -m benchmarks.large_map --work /tmp/fmap_vpr_large
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from benchmarks.ros_e2e import (
    Client,
    CycledFolder,
    Stream,
    _log_row,
    add_node_counts,
    play_rate,
    proc_sample,
    start_recognition_node,
    wait_full_speed,
    wait_ready,
)
from benchmarks.scale import NORDLAND, nordland, write_references
from fmap_vpr.backbones import DEFAULT_BACKBONE
from fmap_vpr.bags import ConvertOptions, convert
from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.describe import source_metadata
from fmap_vpr.extractor import FeatureExtractor
from fmap_vpr.images import list_images, read_image
from fmap_vpr.index import APPROXIMATE
from fmap_vpr.pipeline import build_matcher
from scripts.results import SHARED

PLACES = 1_000_000
RATE_HZ = 30.0
SECONDS = 10.0
#: Targets (reported, never asserted).
TARGET_RSS_GIB = 4.0


def write_database(work: Path, places: int, cache: Path | None = None,
                   log: Callable = print) -> Path:
    """Write the float16 database of ``places`` references under ``work``; return its path.

    ``cache``: the folder of the described Nordland frames (default ``work/descriptors``).
    """
    path = work / f'db_{places}.npz'
    if path.is_file():
        return path
    summer, _ = nordland(cache or work / 'descriptors')
    extractor = FeatureExtractor(DEFAULT_BACKBONE)
    maps = extractor.num_maps
    values = summer.shape[1] // maps
    rows = work / 'references.npy'
    t0 = time.perf_counter()
    write_references(summer, places, rows)
    # The rows as (N, C, V), memory-mapped: saved (streamed) without a copy in memory.
    with open(rows, 'rb') as f:
        version = np.lib.format.read_magic(f)
        (np.lib.format.read_array_header_1_0 if version == (1, 0)
         else np.lib.format.read_array_header_2_0)(f)
        offset = f.tell()
    pooled = np.memmap(rows, dtype=np.float16, mode='r', offset=offset,
                       shape=(places, maps, values))
    first = read_image(list_images(SHARED / NORDLAND / 'summer')[0])
    meta = source_metadata(extractor, {'kind': 'synthetic', 'real': 'nordland summer',
                                       'places': places, 'seed': 0},
                           first.shape[1], first.shape[0])
    ReferenceDatabase(pooled, meta, stamps=np.arange(places) * 0.1).save(
        path, descriptor_dtype='float16')
    del pooled
    rows.unlink()
    log(f'large map: wrote {places} places ({path.stat().st_size / 2**30:.1f} GiB) in '
        f'{time.perf_counter() - t0:.0f} s')
    return path


def write_bag(work: Path, frames: int) -> Path:
    """Write the Nordland winter query bag (``frames`` frames, 1 frame per bag second)."""
    folder = SHARED / NORDLAND / 'winter'
    bag = work / f'bag_winter_{frames}'
    if not bag.is_dir():
        source = CycledFolder('nordland', folder, files=list_images(folder), fps=1.0,
                              length=int(frames), custom={'fps': '1.0', 'cycled': 'yes'})
        convert(source, bag, ConvertOptions(overwrite=True, progress=False))
    return bag


def build_index(db_path: Path, index_dir: Path, log: Callable = print, kind: str = 'ivf'
                ) -> dict:
    """Build and store the node's index of all maps of ``db_path`` as the node would."""
    import resource

    t0 = time.perf_counter()
    db = ReferenceDatabase.load(db_path, mmap=True)
    matcher = build_matcher(db, np.arange(db.num_maps), 1, index=kind, index_dir=index_dir,
                            log=log)
    out = {'build_s': time.perf_counter() - t0, 'kind': matcher.index_kind,
           'bench_peak_rss_mib': resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
    log(f'large map: index built and stored in {out["build_s"]:.0f} s')
    return out


def bench_large_map(work: str | Path, places: int = PLACES, rate: float = RATE_HZ,
                    seconds: float = SECONDS, domain_id: int = 65, keep: bool = False,
                    cache: str | Path | None = None, build_in_node: bool = False,
                    log: Callable = print, kind: str = 'ivf',
                    sequence_length: int | None = None) -> dict:
    """Build the map and its index, start the node (loading the index), feed it at ``rate``.

    ``sequence_length``: None keeps config/default.yaml's decision rule (the sequence rule);
    0 is the single-frame rule.
    """
    work = Path(work).resolve()
    work.mkdir(parents=True, exist_ok=True)
    frames = int(round(rate * seconds))
    result: dict = {'places': places, 'rate_hz': rate, 'seconds': seconds, 'index': kind,
                    'sequence_length': sequence_length}
    try:
        db = write_database(work, places, None if cache is None else Path(cache), log)
        bag = write_bag(work, frames + 40)
        result['db_file_gib'] = db.stat().st_size / 2**30
        params = [f'index:={kind}', f'index_dir:={work / "index"}']
        if sequence_length is not None:
            params.append(f'sequence_length:={sequence_length}')
        client = Client(domain_id)
        client.watch_diagnostics()
        nodes = []
        if not build_in_node:
            result['offline_build'] = build_index(db, work / 'index', log, kind)
        try:
            for start in (('build', 'load') if build_in_node else ('load',)):
                t0 = time.monotonic()
                node = start_recognition_node(work, db, domain_id, params=params,
                                              cache_dir=work / 'model_cache',
                                              name=f'recognition_{start}')
                nodes.append(node)
                ready = wait_ready(node, t0, timeout=1800.0)
                wait_full_speed(node, t0)
                result[f'{start}_startup_s'] = ready
                result[f'{start}_ready'] = proc_sample(node.pid)
                log(f'large map: node start ({start} the index) {ready:.0f} s, RSS '
                    f'{result[f"{start}_ready"]["rss_mib"]:.0f} MiB, peak '
                    f'{result[f"{start}_ready"]["hwm_mib"]:.0f} MiB')
                if start == 'build':
                    node.stop()
                    nodes.remove(node)
            index = next((work / 'index').iterdir())
            result['index_meta'] = json.loads((index / 'meta.json').read_text())
            result['index_files_mib'] = {p.name: p.stat().st_size / 2**20
                                         for p in index.iterdir()}
            stream = Stream(client, node, name='recognition_load')
            if not client.wait_publisher(stream.match_topic):
                raise RuntimeError('recognition_node publishes no place_match')
            warm, drained = play_rate(client, bag, [stream], rate, 20, 20.0)
            stream.diag_before = client.diagnostics_after(drained, stream.diag_name)
            rows, drained = play_rate(client, bag, [stream], rate, frames, 5.0)
            add_node_counts(client, [stream], rows, drained)
            row = rows[0]
            row['diagnostics'] = client.diagnostics_after(drained, stream.diag_name)
            _log_row(log, row, 'large map')
            result['run'] = row
        finally:
            result['exit_codes'] = [n.stop() for n in nodes]
            client.close()
    finally:
        if not keep:
            for p in work.glob('db_*.npz'):
                p.unlink()
            shutil.rmtree(work / 'index', ignore_errors=True)
            (work / 'references.npy').unlink(missing_ok=True)
    return result


def _rule(sequence_length: int | None) -> str:
    if sequence_length is None:
        return "config/default.yaml's (sequence rule)"
    return 'single-frame rule' if sequence_length == 0 else f'sequences of {sequence_length}'


def summary_lines(res: dict) -> list[str]:
    """Return the printed figures."""
    run, meta = res['run'], res['index_meta']
    lat = run['latency']
    peak = max(res['load_ready']['hwm_mib'], run['node_hwm_mib'])
    if 'build_startup_s' in res:
        built = (f'start-up: {res["build_startup_s"]:.0f} s building the index (peak RSS '
                 f'{res["build_ready"]["hwm_mib"]:.0f} MiB), ')
    else:
        off = res['offline_build']
        built = (f'index built once before the node started: {off["build_s"]:.0f} s (peak RSS '
                 f'of the benchmark process, writing the map included: '
                 f'{off["bench_peak_rss_mib"]:.0f} MiB); start-up: ')
    return [
        f'decision rule: {_rule(res.get("sequence_length"))}',
        f'map: {res["places"]} places, database {res["db_file_gib"]:.1f} GiB (float16), index '
        f'{meta["kind"]} {meta["params"]}, built in {meta["build_seconds"]:.0f} s, files '
        + ', '.join(f'{k} {v:.0f} MiB' for k, v in res['index_files_mib'].items()),
        f'{built}{res["load_startup_s"]:.0f} s loading it (RSS '
        f'{res["load_ready"]["rss_mib"]:.0f} MiB)',
        f'{run["rate_hz"]:g} Hz for {res["seconds"]:g} s: published {run["published"]} (at '
        f'{run["publish_hz"]:.1f} Hz), answered {run["answered"]} '
        f'({run["answered_percent"]:.1f}%), node drops {run["node_counts"]["dropped"]}, DDS '
        f'lost {run["dds_lost"]}',
        f'latency image -> place_match: p50 {lat["p50_ms"]:.1f} ms, p95 {lat["p95_ms"]:.1f} ms, '
        f'max {lat["max_ms"]:.1f} ms; node CPU {run["node_cpu_percent"]:.0f}% '
        f'({run["cpu_ms_per_frame"]:.1f} ms per frame)',
        f'node memory: RSS {run["node_rss_mib"]:.0f} MiB, peak {peak:.0f} MiB (target <= '
        f'{TARGET_RSS_GIB * 1024:.0f}: {"met" if peak <= TARGET_RSS_GIB * 1024 else "NOT met"})',
    ]


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print its figures (``--json``: also write them)."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--work', default='/tmp/fmap_vpr_large_map',
                        help='folder of the map, the index and the bag (needs ~14 GB free)')
    parser.add_argument('--places', type=int, default=PLACES)
    parser.add_argument('--rate', type=float, default=RATE_HZ)
    parser.add_argument('--seconds', type=float, default=SECONDS)
    parser.add_argument('--domain-id', type=int, default=65)
    parser.add_argument('--keep', action='store_true', help='keep the map and its index')
    parser.add_argument('--cache', help='folder of the described Nordland frames (reused)')
    parser.add_argument('--build-in-node', action='store_true',
                        help='let a first node start build the index (else built beforehand)')
    parser.add_argument('--index', default='ivf', choices=APPROXIMATE,
                        help="the node's index kind (default ivf)")
    parser.add_argument('--sequence-length', type=int, default=None,
                        help="the node's sequence_length (default: config/default.yaml's "
                             'decision rule; 0 = the single-frame rule)')
    parser.add_argument('--json', help='write the figures to this file')
    args = parser.parse_args(argv)
    res = bench_large_map(args.work, args.places, args.rate, args.seconds, args.domain_id,
                          args.keep, args.cache, args.build_in_node, kind=args.index,
                          sequence_length=args.sequence_length)
    for line in summary_lines(res):
        print(line)
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1, default=str))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
