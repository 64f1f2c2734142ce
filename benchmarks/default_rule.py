"""The node's default decision rule at 60 Hz beside the single-frame rule, in one run.

Every variant is a ``recognition_node`` process with ``config/default.yaml`` fed the ros
section's 960x540 bag (:func:`benchmarks.ros_e2e.prepare_inputs`); they run one after the
other, ``rounds`` times in turn (A B C .. A B C ..), so that the host's drift between
runs falls on every variant alike and the figures are compared as ratios of medians.
Each measured node starts on a warm model cache (filled by a start before the rounds):
a node that converts the network itself on its first start keeps torch's conversion
memory and runs slower for its life, which is the start-up's cost, not the rule's; the
``cold model cache`` variant (run once, first) shows that cost.

Variants (:func:`variants`): the default rule (sequences of 10 frames) and the
single-frame rule (``sequence_length:=0``), both with every default (the ros section's DB
as ``build-db`` writes it by default, with the local descriptors of ``_blocks.9``: the
nodes re-rank), both again on a plain DB of the same images (``build-db --local none``:
no re-ranking), the default rule with one network thread (``num_threads:=1``: the 2-core
budget shared by the network and the executor), and the default rule on a cold model
cache.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from benchmarks.ros_e2e import (
    Client,
    Stream,
    _frames,
    _log_row,
    _warm_up,
    add_node_counts,
    play_rate,
    proc_sample,
    start_recognition_node,
    wait_full_speed,
    wait_ready,
)
from fmap_vpr import cli
from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.rerank import DEFAULT_LOCAL_LAYER

#: Names of the variants whose ratios are the section's figures.
DEFAULT, SINGLE = 'default rule', 'single-frame rule'
#: ... on a DB built with ``--local none`` (plain matching).
PLAIN = 'default rule, plain (--local none)'
PLAIN_SINGLE = 'single-frame rule, plain (--local none)'
ONE_THREAD, COLD = 'default rule, num_threads 1', 'default rule, cold model cache'


@dataclass(frozen=True)
class Variant:
    """One node configuration: ``params`` (``name:=value``) over config/default.yaml.

    ``plain``: on the DB built with ``--local none`` (no local descriptors: no re-ranking),
    else on the default one; ``cold``: a fresh model cache every start (the node converts
    the network itself); ``once``: measured in the first round only.
    """

    name: str
    params: tuple[str, ...] = ()
    plain: bool = False
    cold: bool = False
    once: bool = False
    rows: list[dict] = field(default_factory=list, compare=False)


def variants(plain: bool = True, threads: bool = True, cold: bool = True) -> list[Variant]:
    """Return the section's variants (see the module docstring)."""
    out = [Variant(DEFAULT), Variant(SINGLE, ('sequence_length:=0',))]
    if plain:
        out += [Variant(PLAIN, plain=True),
                Variant(PLAIN_SINGLE, ('sequence_length:=0',), plain=True)]
    if threads:
        out.append(Variant(ONE_THREAD, ('num_threads:=1',)))
    if cold:
        out.insert(0, Variant(COLD, cold=True, once=True))
    return out


def default_db(inputs: dict) -> Path:
    """Return the ros section's DB, checked to be what ``build-db`` writes by default."""
    db = Path(inputs['db'])
    local = ReferenceDatabase.load(db, mmap=True).local_layer
    if local != DEFAULT_LOCAL_LAYER:
        raise RuntimeError(f'{db} stores local descriptors of {local or "no layer"}, '
                           f'build-db\'s default stores {DEFAULT_LOCAL_LAYER}: remove it '
                           '(built by an older build-db) and run again')
    return db


def plain_db(out_dir: Path, inputs: dict, log: Callable = print) -> Path:
    """Build (once) the ros section's reference DB without local descriptors (no re-ranking)."""
    db = out_dir / f'{Path(inputs["db"]).stem}_plain.npz'
    if not db.is_file():
        t0 = time.perf_counter()
        rc = cli.main(['build-db', '--images', inputs['reference'], '--out', str(db),
                       '--quiet', '--threads', '2', '--local', 'none'])
        if rc != 0:
            raise RuntimeError(f'fmap-vpr build-db --local none failed ({rc})')
        log(f'wrote {db} (no local descriptors) in {time.perf_counter() - t0:.1f} s')
    return db


def median_row(rows: Sequence[dict]) -> dict:
    """Median over rounds of a variant's figures (answered, p50/p95, CPU, RSS)."""
    def med(get: Callable[[dict], float]) -> float:
        return float(np.median([get(r) for r in rows])) if rows else float('nan')
    return {'rounds': len(rows),
            'answered_percent': med(lambda r: r['answered_percent']),
            'min_answered_percent': min((r['answered_percent'] for r in rows),
                                        default=float('nan')),
            'p50_ms': med(lambda r: r['latency']['p50_ms']),
            'p95_ms': med(lambda r: r['latency']['p95_ms']),
            'max_p95_ms': max((r['latency']['p95_ms'] for r in rows), default=float('nan')),
            'cpu_ms_per_frame': med(lambda r: r['cpu_ms_per_frame']),
            'rss_mib': med(lambda r: r['node_rss_mib'])}


def bench_default_rule(out_dir: str | Path, inputs: dict, chosen: Sequence[Variant],
                       rate: float = 60.0, seconds: float = 10.0, rounds: int = 2,
                       warmup_frames: int = 20, domain_id: int = 44,
                       log: Callable = print) -> dict:
    """Play the bag at ``rate`` into each variant's node, ``rounds`` times in turn.

    Returns ``{'variants': {name: {'params', 'rows': [...], 'median': {...}}}, ...}`` with
    one row per round (:func:`benchmarks.ros_e2e.play_rate`'s figures).
    """
    out_dir = Path(out_dir).resolve()
    bag, frames = Path(inputs['bag']), _frames(rate, seconds, 30, int(inputs['bag_frames']))
    dbs = {False: default_db(inputs)}
    if any(v.plain for v in chosen):
        dbs[True] = plain_db(out_dir, inputs, log)
    cache = out_dir / 'node_model_cache'
    cold_cache = out_dir / 'node_model_cache_cold'
    client = Client(domain_id)
    client.watch_diagnostics()
    stream: Stream | None = None
    exit_codes: list[int | None] = []
    try:
        # Fill the shared cache for both graphs (with the local output and without).
        for plain in sorted({v.plain for v in chosen if not v.cold}):
            t0 = time.monotonic()
            node = start_recognition_node(out_dir, dbs[plain], domain_id, cache_dir=cache,
                                          name='recognition_cache_fill')
            try:
                wait_ready(node, t0)
            finally:
                exit_codes.append(node.stop())
        for k in range(int(rounds)):
            for v in chosen:
                if v.once and k:
                    continue
                if v.cold:
                    shutil.rmtree(cold_cache, ignore_errors=True)
                # a ROS name: letters, digits and single underscores
                name = '_'.join(['recognition', *''.join(c if c.isalnum() else ' '
                                                         for c in v.name).split()])
                t0 = time.monotonic()
                node = start_recognition_node(out_dir, dbs[v.plain], domain_id,
                                              params=list(v.params), name=name,
                                              cache_dir=cold_cache if v.cold else cache)
                try:
                    wait_ready(node, t0)
                    wait_full_speed(node, t0)
                    idle = proc_sample(node.pid)
                    if stream is None:
                        stream = Stream(client, node)
                        if not client.wait_publisher(stream.match_topic):
                            raise RuntimeError('recognition_node publishes no place_match')
                    stream.node, stream.name = node, name
                    _warm_up(client, bag, [stream], rate, warmup_frames, log)
                    got, drained = play_rate(client, bag, [stream], rate, frames, 5.0)
                    add_node_counts(client, [stream], got, drained)
                    row = {**got[0], 'round': k, 'idle_rss_mib': idle['rss_mib'],
                           'startup_s': time.monotonic() - t0}
                    _log_row(log, row, f'{v.name} (round {k})')
                    v.rows.append(row)
                finally:
                    exit_codes.append(node.stop())
    finally:
        client.close()
        shutil.rmtree(cold_cache, ignore_errors=True)
    return {'rate_hz': float(rate), 'seconds_per_run': float(seconds), 'rounds': int(rounds),
            'frames_per_run': frames, 'default_db': str(dbs[False]),
            'plain_db': str(dbs.get(True, '')), 'node_exit_codes': exit_codes,
            'variants': {v.name: {'params': list(v.params), 'plain_db': v.plain,
                                  'cold_cache': v.cold, 'rows': v.rows,
                                  'median': median_row(v.rows)} for v in chosen}}
