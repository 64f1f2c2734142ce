"""Smoke test of the benchmark suite: every benchmark runs at minimal sizes.

No timing thresholds: each check is one the figures must satisfy whatever the machine does
(derived figures equal what the reported ones give, answered + drops = published, the
float16 store takes exactly half the memory, the bare network computes what torch does).
"""

import importlib.util
import json
import math
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from benchmarks.core import (
    activations_like,
    bench_calibration,
    bench_matching,
    store_recall,
)
from benchmarks.extraction import RANDOM_LABEL, bench_extraction
from benchmarks.ros_e2e import CycledFolder, next_probe, summarise_rates
from benchmarks.sequence import bench_sequence
from fmap_vpr.bags.sources import Selection
from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.runtime import openvino_available
from scripts.results import Pairing, pairing_inputs

# In-process ROS graphs, node processes or real data: not in the fast tier.
pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
TIMING_KEYS = {'median_ms', 'min_ms', 'max_ms', 'runs'}


def quiet(*_):
    pass


def _bench_script():
    spec = importlib.util.spec_from_file_location('bench_script', REPO / 'benchmarks' / 'run.py')
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _timing_ok(t):
    return set(t) >= TIMING_KEYS and t['min_ms'] <= t['median_ms'] <= t['max_ms'] and t['runs']


def test_calibration_smoke():
    rows = bench_calibration(maps=(16,), triplets=3, naive_maps=16, log=quiet)
    assert [r['rule'] for r in rows] == ['delta=0.1', 'exhaustive']
    for r in rows:
        assert _timing_ok(r) and r['maps'] == 16 and 1 <= r['kept'] <= 16
        assert math.isclose(r['speedup_vs_naive'], r['naive_median_ms'] / r['median_ms'])


def test_sequence_benchmark_smoke():
    rows = bench_sequence(sizes=(50,), lengths=(5,), repeats=3, log=lambda *_: None)
    assert [(r['references'], r['length']) for r in rows] == [(50, 5), (50, 5)]
    # span 4: the integer advance 4 only; the 0.1 grid rounds to 3 distinct patterns
    assert [r['num_velocities'] for r in rows] == [1, 3]
    for r in rows:
        assert set(r) >= TIMING_KEYS and r['cpu_median_ms'] >= 0
        assert r['buffer_mib'] == pytest.approx(5 * 50 * 4 / 2**20)


def test_matching_smoke():
    res = bench_matching(sizes=(60, 90), maps=16, kept=8, window=2, repeats=20,
                         log=quiet)
    rows = res['rows']
    assert [(r['references'], r['descriptor'], r['store']) for r in rows] == [
        (n, d, s) for n in (60, 90) for d in ('full', 'masked') for s in ('float32', 'float16')]
    by = {(r['references'], r['descriptor'], r['store']): r for r in rows}
    for r in rows:
        assert _timing_ok(r)
        assert r['dim'] == (80 if r['descriptor'] == 'full' else 40)
        width = 4 if r['store'] == 'float32' else 2
        assert r['nbytes'] == r['references'] * r['dim'] * width
        assert math.isclose(r['ratio_to_floor'], r['median_ms'] / r['floor_ms'])
    for n in (60, 90):
        for d in ('full', 'masked'):
            f32, f16 = by[(n, d, 'float32')], by[(n, d, 'float16')]
            assert 2 * f16['nbytes'] == f32['nbytes']
            # The floor is the stored bytes at the float32 GEMV's read rate.
            assert math.isclose(f32['floor_ms'], f32['gemv']['median_ms'])
            assert math.isclose(f32['gemv_read_gbps'],
                                f32['nbytes'] / f32['gemv']['median_ms'] / 1e6)
            assert math.isclose(f16['floor_ms'], f32['floor_ms'] / 2)
    bw = res['bandwidth']
    assert bw['bytes'] == 90 * 80 * 4
    assert math.isclose(bw['memcpy_gbps'], 2 * bw['bytes'] / bw['memcpy']['median_ms'] / 1e6)
    bench = _bench_script()
    [half] = [t for t in bench.matching_targets(rows, [], (60, 90)) if 'float16' in t['target']]
    assert half['met'] is True
    tampered = [dict(r, nbytes=r['nbytes'] + 2) if r['store'] == 'float16' else r for r in rows]
    [half] = [t for t in bench.matching_targets(tampered, [], (60, 90))
              if 'float16' in t['target']]
    assert half['met'] is False


def test_float16_recall_smoke():
    rng = np.random.default_rng(3)
    ref = activations_like(rng, (40, 12, 5))
    qry = ref + rng.normal(0, 0.6, size=ref.shape).astype(np.float32)
    p = Pairing('r', 'q', slice(0, 12), slice(12, None), 1, 2)
    gt, soft, tolerance, calib, test, found = pairing_inputs(p, 40, 40)
    assert list(calib) == list(range(12)) and list(test) == list(range(12, 40))
    db = ReferenceDatabase(ref, {'backbone': 'synthetic', 'layer': 'x', 'num_maps': 12})
    res = store_recall(db, qry, gt, calib, test, found, window=2, pair_tolerance=tolerance,
                       soft_gt=soft, exclusion=2)
    assert res['test_queries'] == 28 and 1 <= res['maps_kept'] <= 12
    for part in ('all_maps', 'filtered'):
        f32, f16 = res[part]['float32'], res[part]['float16']
        # Our float32 R@1 equals the one evaluate_descriptors computes on its own path.
        assert f32['recall_at_1'] == pytest.approx(res['report_recall_at_1'][part])
        assert f32['changed'] == 0 and 0 <= f16['changed'] <= 28
        assert f16['delta_recall_at_1'] == pytest.approx(f16['recall_at_1']
                                                         - f32['recall_at_1'])
        assert 2 * f16['nbytes'] == f32['nbytes']
    assert res['all_maps']['float32']['nbytes'] == 40 * 12 * 5 * 4


def _write_frames(folder: Path, count: int, size: tuple[int, int], seed: int) -> None:
    folder.mkdir(parents=True)
    rng = np.random.default_rng(seed)
    w, h = size
    for i in range(count):
        base = rng.integers(0, 256, size=(h // 20, w // 20, 3), dtype=np.uint8)
        img = cv2.resize(base, (w, h), interpolation=cv2.INTER_NEAREST)
        cv2.imwrite(str(folder / f'Image{i:03d}.jpg'), img)


def test_extraction_smoke(tmp_path):
    import torch
    before = torch.get_num_threads()
    _write_frames(tmp_path / 'db_images', 3, (320, 180), 5)
    try:
        res = bench_extraction(backbones=['efficientnet_lite0', 'alexnet'], repeats=2,
                               max_seconds=0.1, all_layers=False, batch=2,
                               frame_path=tmp_path / 'no.jpg', out_dir=tmp_path,
                               build_db_folder=tmp_path / 'db_images',
                               preprocess_calls=5, log=quiet)
    finally:
        torch.set_num_threads(before)
    assert torch.get_num_threads() == before
    assert res['frame'].startswith('synthetic 960x540') and res['frame_shape'] == [540, 960, 3]
    runtimes = ['torch', 'openvino'] if openvino_available() else ['torch']
    assert res['runtimes'] == runtimes and res['threads'] == 1
    rows = {(r['backbone'], r['runtime']): r for r in res['rows']}
    assert set(rows) == {('efficientnet_lite0', rt) for rt in runtimes} | {('alexnet', 'torch')}
    for r in res['rows']:
        for key in ('preprocess', 'forward', 'graph', 'total'):
            assert _timing_ok(r[key]), key
        med = {k: r[k]['median_ms'] for k in ('preprocess', 'forward', 'graph', 'total')}
        assert math.isclose(r['norm_pool_ms'], med['graph'] - med['forward'])
        assert math.isclose(r['glue_ms'], med['total'] - med['preprocess'] - med['graph'])
        assert math.isclose(r['ratio_to_own_forward'], med['total'] / med['forward'])
        bare = r['bare_openvino_forward']
        if bare is None:
            assert r['ratio_to_bare_openvino'] is None
        else:
            assert math.isclose(r['ratio_to_bare_openvino'], med['total'] / bare['median_ms'])
    mob = rows[('efficientnet_lite0', 'torch')]  # the default backbone
    assert mob['default'] and mob['weights'] == 'real' and mob['label'] == 'default'
    alex = rows[('alexnet', 'torch')]
    assert alex['weights'] == RANDOM_LABEL and alex['bare_openvino_forward'] is None
    if openvino_available():
        ov = rows[('efficientnet_lite0', 'openvino')]
        # One round-robin run: both rows share the preprocessing and the bare OV figures.
        assert ov['forward'] == ov['bare_openvino_forward'] == mob['bare_openvino_forward']
        assert ov['preprocess'] == mob['preprocess']
        # The bare network is the runtime's network, compiled with the runtime's properties.
        assert ov['same_properties'] and ov['bare_max_rel_diff'] < 1e-3
        props = ov['bare_properties']
        assert props['PERFORMANCE_HINT'] == 'LATENCY' and props['NUM_STREAMS'] == '1'
        assert props['INFERENCE_NUM_THREADS'] == '1'
        assert any(f in props['INFERENCE_PRECISION_HINT'] for f in ('float32', 'f32'))
    assert [(r['backbone'], r['runtime']) for r in res['throughput']] == [
        ('efficientnet_lite0', rt) for rt in runtimes]
    for r in res['throughput']:
        assert r['batch'] == 2 and r['threads'] == 2 and _timing_ok(r['batch_ms'])
        assert math.isclose(r['ms_per_image'], r['batch_ms']['median_ms'] / 2)
        assert math.isclose(r['images_per_s'], 1000.0 / r['ms_per_image'])
    assert [r['runtime'] for r in res['build_db']] == runtimes
    for r in res['build_db']:
        n, s = r['images'], r['seconds']
        assert n == 3 and s > 0
        # The printed images/s is the printed count over the (rounded) printed seconds.
        assert n / (s + 0.005) - 0.05 <= r['images_per_s'] <= n / max(s - 0.005, 1e-9) + 0.05
        db = ReferenceDatabase.load(tmp_path / f'build_db_{r["runtime"]}.npz')
        assert len(db) == 3 and db.metadata['runtime'] == r['runtime']
    startup = {(r['runtime'], r['cache']): r for r in res['startup']}
    assert startup[('torch', 'no cache')]['cache_files_after'] == 0
    if openvino_available():
        cold, warm = startup[('openvino', 'cold')], startup[('openvino', 'warm')]
        assert cold['cache_files_before'] == 0 and cold['cache_files_after'] > 0
        assert warm['cache_files_before'] == cold['cache_files_after']
    for r in res['startup']:
        assert 0 < r['construct_s'] <= r['startup_s']
    # The report's targets follow from the reported figures.
    bench = _bench_script()
    ratio_t, prep_t, pipeline_t, paced_t, build_t = bench.extraction_targets(res)
    auto = rows[('efficientnet_lite0', bench.auto_runtime())]
    assert ratio_t['met'] == (auto['ratio_to_bare_openvino'] <= 1.5)
    prep = res['preprocessing']
    assert prep['runtime'] == bench.auto_runtime() and prep['backbone'] == 'efficientnet_lite0'
    for mode in ('stream', 'pipeline', 'paced'):
        assert _timing_ok(prep[mode]) and prep[mode]['runs'] == 5
    assert prep_t['met'] == (prep['stream']['median_ms'] < 1.0)
    assert prep_t['measured'] == f'{prep["stream"]["median_ms"]:.2f} ms'
    assert pipeline_t['met'] == 'info'
    assert pipeline_t['measured'] == f'{prep["pipeline"]["median_ms"]:.2f} ms'
    assert paced_t['met'] == 'info'
    assert paced_t['measured'] == f'{prep["paced"]["median_ms"]:.2f} ms'
    assert build_t['met'] == 'info'
    ba = {row[0]: row for row in bench.before_after({'extraction': res})['rows']}
    describe = ba['describe_one 960x540, default layer, 1 thread (ms)']
    assert describe[2] == f'{mob["total"]["median_ms"]:.2f}'
    assert describe[3] == f'{auto["total"]["median_ms"]:.2f}'


def test_report_helpers():
    bench = _bench_script()
    fit = bench.linear_fit([{'references': n, 'median_ms': 1.0 + 0.002 * n}
                            for n in (1000, 10_000, 100_000)])
    assert math.isclose(fit['ms_per_1k_refs'], 2.0, rel_tol=1e-6)
    assert math.isclose(fit['intercept_ms'], 1.0, rel_tol=1e-6)
    assert fit['r2'] > 0.999 and fit['points'] == 3
    text = json.dumps(bench.clean({'a': float('nan'), 'b': np.float32(1.5), 'c': [np.int64(2)],
                                   'd': Path('/x'), 'e': np.bool_(True)}), allow_nan=False)
    assert json.loads(text) == {'a': None, 'b': 1.5, 'c': [2], 'd': '/x', 'e': True}
    assert bench.verdict(True) == 'MET' and bench.verdict(False) == 'NOT MET'
    assert bench.verdict(None) == 'NOT MEASURED' and bench.verdict('info') == 'REPORTED'
    info = bench.machine_info()
    assert info['logical_cores'] >= 1 and info['cpu_model']


def _rate_rows(spec):
    return [{'rate_hz': r, 'published': 200, 'drops': d, 'latency': {'p95_ms': r}}
            for r, d in spec]


def test_summarise_rates_and_probe():
    rows = _rate_rows(((5, 0), (10, 0), (20, 2), (30, 0), (40, 9)))
    s = summarise_rates(rows, target_hz=20)
    # The highest drop-free rate counts only when every lower rate was drop-free too.
    assert s['max_sustained_hz'] == 10 and s['sustained_latency'] == {'p95_ms': 10}
    assert s['max_rate_1pct_drops_hz'] == 30
    assert s['target_rate_drops'] == 2 and s['target_rate_latency'] == {'p95_ms': 20}
    assert summarise_rates([])['max_sustained_hz'] == 0.0
    assert next_probe(_rate_rows(((30, 0), (60, 0), (90, 5)))) == 75.0
    assert next_probe(_rate_rows(((30, 0), (60, 3), (90, 50)))) == 45.0
    assert next_probe(_rate_rows(((30, 2), (60, 9)))) is None
    assert next_probe(_rate_rows(((30, 0), (35, 1)))) is None
    assert next_probe(_rate_rows(((30, 0), (60, 0)))) is None


def test_cycled_bag_source(tmp_path):
    files = [tmp_path / f'Image{i:03d}.jpg' for i in range(4)]
    source = CycledFolder('gardens-point', tmp_path, files=files, fps=1.0, length=10)
    frames = list(source.frames(Selection()))
    assert len(source) == 10 and [f.index for f in frames] == list(range(10))
    assert [f.position[0] for f in frames] == [i % 4 for i in range(10)]
    assert len({f.stamp_ns for f in frames}) == 10
    assert [f.index for f in source.frames(Selection(start=2, end=8, skip=3))] == [2, 5]


@pytest.fixture(scope='module')
def ros_inputs(tmp_path_factory):
    from benchmarks.ros_e2e import prepare_inputs
    root = tmp_path_factory.mktemp('bench_ros')
    _write_frames(root / 'query', 6, (640, 360), 1)
    _write_frames(root / 'reference', 30, (320, 180), 2)
    inputs = prepare_inputs(root / 'out', frames=12, query=root / 'query',
                            reference=root / 'reference', log=quiet)
    assert inputs['bag_frames'] == 12 and inputs['places'] == 6
    assert inputs['references'] == 30 and inputs['frame_size'] == [640, 360]
    # A second call reuses the bag and the DB.
    again = prepare_inputs(root / 'out', frames=12, query=root / 'query',
                           reference=root / 'reference', log=quiet)
    assert again['bag'] == inputs['bag'] and again['prepare_s'] < inputs['prepare_s']
    return root / 'out', inputs


@pytest.fixture
def shm_env(monkeypatch):
    """Let the bench set the Fast DDS profile variables, and undo that afterwards."""
    from fmap_vpr.ros.dds import PROFILE_VARIABLES
    for name in PROFILE_VARIABLES:
        monkeypatch.setenv(name, os.environ.get(name, ''))


def _check_rate_row(row, published):
    assert row['published'] == published
    assert row['answered'] + row['drops'] == row['published']
    assert row['answered_percent'] == pytest.approx(100.0 * row['answered'] / published)
    assert row['latency']['n'] == row['answered'] >= 1
    assert row['cpu_ms_per_frame'] == pytest.approx(1000.0 * row['node_cpu_s']
                                                    / row['answered'])
    counts = row['node_counts']
    assert set(counts) == {'frames_in', 'processed', 'dropped', 'rejected'}
    assert row['dds_lost'] == row['published'] - counts['frames_in'] >= 0
    assert row['node_rss_mib'] > 50


def test_ros_e2e_smoke(ros_inputs, shm_env):
    from benchmarks.ros_e2e import bench_recognition_e2e
    out, inputs = ros_inputs
    res = bench_recognition_e2e(out, rates=(20,), seconds=0.25, min_frames=5, warmup_frames=2,
                                domain_id=int(os.environ['ROS_DOMAIN_ID']), probe_steps=1,
                                torch_rates=(20,), sequence_rates=(20,), inputs=inputs,
                                log=quiet)
    assert res['node_exit_codes'] == [0]
    [row] = res['rates']
    _check_rate_row(row, 5)
    [torch_row] = res['torch_rates']
    _check_rate_row(torch_row, 5)
    [sequence_row] = res['sequence_rates']
    _check_rate_row(sequence_row, 5)
    assert res['sequence_startup_s'] > 0
    assert res['startup_cache'] == 'warm' and res['startup_cold_s'] > 0
    assert res['startup_s'] > 0 and res['torch_startup_s'] > 0
    assert any((out / 'node_model_cache').rglob('*.xml')) == openvino_available()
    assert res['max_sustained_hz'] == (20 if row['drops'] == 0 else 0)
    assert res['target_rate_row'] is None  # 60 Hz was not played


def test_two_nodes_smoke(ros_inputs, shm_env):
    from benchmarks.ros_e2e import bench_two_nodes
    out, inputs = ros_inputs
    res = bench_two_nodes(out, rate=20, seconds=0.25, min_frames=5, warmup_frames=2,
                          domain_id=int(os.environ['ROS_DOMAIN_ID']), inputs=inputs, log=quiet,
                          params=['executor:=events'])
    assert res['node_exit_codes'] == [0, 0]
    assert res['params'] == ['executor:=events']
    assert [r['namespace'] for r in res['streams']] == ['/cam0', '/cam1']
    for row in res['streams']:
        _check_rate_row(row, 5)
    assert len(res['startup_s']) == 2


def test_calibration_e2e_smoke(ros_inputs, shm_env):
    from benchmarks.ros_e2e import bench_calibration_e2e
    out, inputs = ros_inputs
    res = bench_calibration_e2e(out, runs=1, num_pairs=3, rate=20.0,
                                domain_id=int(os.environ['ROS_DOMAIN_ID']), inputs=inputs,
                                log=quiet)
    assert res['node_exit_code'] == 0
    [run] = res['runs']
    assert run['num_maps'] == inputs['maps'] and 1 <= run['kept'] <= run['num_maps']
    assert run['last_pair_to_mask_ms'] > 0
    assert res['last_pair_to_mask']['runs'] == 1


def test_the_blend_sources_replay_the_written_references(tmp_path):
    """Each written blend is rebuilt from its replayed components, weight and noise row."""
    from benchmarks.scale import write_references
    from benchmarks.sequence_index import NO_PLACE, blend_sources, reference_places

    rng = np.random.default_rng(5)
    real = (rng.random((30, 12)) + 0.1).astype(np.float32)
    written = np.load(write_references(real, 300, tmp_path / 'r.npy', block=128)
                      ).astype(np.float64)
    i, j, w, e = blend_sources(30, 300, 12, block=128)
    noise_rng = np.random.default_rng(0)
    noise = np.exp(0.25 * noise_rng.standard_normal((8192, 12), dtype=np.float32))
    rebuilt = (w[:, None] * real[i] + (1 - w[:, None]) * real[j]) * noise[e]
    rebuilt /= np.linalg.norm(rebuilt, axis=1, keepdims=True)
    assert i.size == 270
    np.testing.assert_allclose(written[30:], rebuilt, atol=2e-3)  # float16 rows
    np.testing.assert_allclose(written[:30], real / np.linalg.norm(real, axis=1, keepdims=True),
                               atol=2e-3)
    i, j, _, _ = blend_sources(30, 300, 12)  # what reference_places replays (one block)
    written = np.load(write_references(real, 300, tmp_path / 'one.npy')).astype(np.float64)
    places = reference_places(30, 300, 12)
    assert (places['strict'][:30] == np.arange(30)).all()
    assert (places['strict'][30:] == NO_PLACE).all()
    dominant, other = places['dominant'][30:], np.where(places['dominant'][30:] == i, j, i)
    unit = real / np.linalg.norm(real, axis=1, keepdims=True)
    closer = (np.einsum('ij,ij->i', written[30:], unit[dominant])
              >= np.einsum('ij,ij->i', written[30:], unit[other]))
    assert closer.mean() > 0.8  # the heavier component is what a blend mostly shows


def test_default_rule_variants_and_their_medians(tmp_path):
    from benchmarks.default_rule import (
        COLD,
        DEFAULT,
        PLAIN,
        PLAIN_SINGLE,
        SINGLE,
        median_row,
        variants,
    )

    chosen = {v.name: v for v in variants()}
    assert len(chosen) == len(variants())  # each row names one configuration
    assert chosen[SINGLE].params == ('sequence_length:=0',) and not chosen[DEFAULT].params
    # every default (the DB build-db writes by default) beside a DB built with --local none
    assert not chosen[DEFAULT].plain and not chosen[SINGLE].plain
    assert chosen[PLAIN].plain and not chosen[PLAIN].params
    assert chosen[PLAIN_SINGLE].plain and chosen[PLAIN_SINGLE].params == chosen[SINGLE].params
    configs = [(v.params, v.plain, v.cold) for v in chosen.values()]
    assert len(set(configs)) == len(configs)
    assert chosen[COLD].cold and chosen[COLD].once
    assert [v.name for v in variants(plain=False, threads=False, cold=False)] == \
        [DEFAULT, SINGLE]
    # the default rows run on the DB build-db writes by default: one without is refused
    from benchmarks.default_rule import default_db
    from fmap_vpr.database import ReferenceDatabase
    from fmap_vpr.rerank import DEFAULT_LOCAL_LAYER

    plain = ReferenceDatabase(np.zeros((3, 4, 5), np.float32), {'backbone': 'b', 'layer': 'l'})
    plain.save(tmp_path / 'plain.npz')
    plain.with_local(np.zeros((3, 2, 2, 3), np.float16), DEFAULT_LOCAL_LAYER).save(
        tmp_path / 'default.npz')
    assert default_db({'db': str(tmp_path / 'default.npz')}) == tmp_path / 'default.npz'
    with pytest.raises(RuntimeError, match='stores local descriptors of no layer'):
        default_db({'db': str(tmp_path / 'plain.npz')})
    rows = [{'answered_percent': a, 'latency': {'p50_ms': p, 'p95_ms': 2 * p},
             'cpu_ms_per_frame': c, 'node_rss_mib': 400.0}
            for a, p, c in ((100.0, 10.0, 15.0), (98.0, 14.0, 19.0), (99.0, 12.0, 17.0))]
    m = median_row(rows)
    assert (m['rounds'], m['answered_percent'], m['min_answered_percent']) == (3, 99.0, 98.0)
    assert (m['p50_ms'], m['p95_ms'], m['max_p95_ms'], m['cpu_ms_per_frame']) == \
        (12.0, 24.0, 28.0, 17.0)
