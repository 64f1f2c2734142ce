"""The sequence-index benchmark's two sides on a small memory-mapped map.

The exhaustive side streams the map (so that 1M references fit in memory): its
similarities and sequence decisions must be those of the in-memory exact matcher. The
indexed side must decide as a recogniser (the recognition node's core) over the same
database and stored index does.
"""

import numpy as np
import pytest

from benchmarks.sequence_index import SHARES, WINDOW, compare, cost_sides
from fmap_vpr import matching
from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.decisions import RULE_SEQUENCE, DecisionSettings
from fmap_vpr.index import IndexParams
from fmap_vpr.matching import StreamedRows
from fmap_vpr.pipeline import PlaceRecognizer, exact_matcher
from fmap_vpr.sequence import SequenceMatcher, SequenceParams

N, C, V = 1500, 12, 5
STARTS, FRAMES = (200, 900), 30


def route_map(tmp_path):
    """Save a float16 route map (neighbours alike) and return it mapped and whole, queries."""
    rng = np.random.default_rng(3)
    # A smooth walk through descriptor space: places near on the route look alike.
    walk = np.cumsum(rng.standard_normal((N, C * V)), axis=0) * 0.05
    pooled = (np.exp(walk) * rng.uniform(0.9, 1.1, (N, C * V))).astype(np.float32)
    ReferenceDatabase(pooled.reshape(N, C, V), {'backbone': 'b', 'layer': 'l'},
                      stamps=np.arange(N) * 0.1).save(tmp_path / 'db.npz',
                                                      descriptor_dtype='float16')
    truth = np.concatenate([np.arange(s, s + FRAMES) for s in STARTS])
    # Another season: every value scaled, and noise.
    queries = pooled[truth] * rng.uniform(0.6, 1.4, (truth.size, C * V)) ** 2
    stamps = (truth + np.repeat(np.arange(len(STARTS)) * 10 * N, FRAMES)).astype(float)
    return (ReferenceDatabase.load(tmp_path / 'db.npz', mmap=True),
            ReferenceDatabase.load(tmp_path / 'db.npz'), queries, truth, stamps)


@pytest.fixture
def small_blocks(monkeypatch):
    monkeypatch.setattr(matching, 'STREAM_BLOCK', 128)  # several blocks per scan


def frames(path):
    with np.load(path) as f:
        return {k: f[k] for k in f.files}


def test_streamed_exhaustive_side_equals_the_in_memory_matcher(tmp_path, small_blocks):
    mapped, whole, queries, truth, stamps = route_map(tmp_path)
    streamed, indexed = cost_sides(mapped, tmp_path / 'index', IndexParams(lists=16))
    in_memory = exact_matcher(whole, None, WINDOW)
    assert isinstance(streamed.rows, StreamedRows) and streamed.nbytes == 0
    assert in_memory.nbytes == N * C * V * 4 and indexed.index_kind == 'ivf'
    # The benchmark's one streamed pass over all frames: the in-memory products, bit for bit.
    sims = streamed.batch_similarities(queries)[1]
    np.testing.assert_array_equal(sims, in_memory.batch_similarities(queries)[1])
    for q in queries[:3]:
        np.testing.assert_array_equal(streamed.similarities(q), in_memory.similarities(q))

    def run(exact, name, similarities=None):
        report = compare(SequenceMatcher.from_matcher(exact, SequenceParams()),
                         SequenceMatcher.from_matcher(indexed, SequenceParams()), queries,
                         stamps, truth=truth, tolerance=10, dump=tmp_path / name,
                         similarities=similarities)
        return report, frames(tmp_path / name)

    fed, fed_frames = run(streamed, 'fed.npz', sims)
    pass_memory, pass_frames = run(in_memory, 'memory_pass.npz',
                                   in_memory.batch_similarities(queries)[1])
    own, own_frames = run(in_memory, 'own.npz')  # the in-memory matcher scans each frame
    assert fed_frames['warm'].sum() < fed_frames['warm'].size  # full sequences are scored
    for key in ('best_a', 'q_a', 'best_b', 'q_b', 'warm'):
        np.testing.assert_array_equal(fed_frames[key], pass_frames[key])
    drop = ('exhaustive_ms', 'indexed_ms')
    assert ({k: v for k, v in fed.items() if k not in drop}
            == {k: v for k, v in pass_memory.items() if k not in drop})
    # A one-query product (gemv) differs from a batch's (gemm) in the last bit of some
    # similarities; the contrast normalisation divides by the spread of nearly equal
    # neighbours, which magnifies it (here up to 0.6% of a quality): the same best ends
    # and decisions.
    np.testing.assert_array_equal(fed_frames['best_a'], own_frames['best_a'])
    np.testing.assert_allclose(fed_frames['q_a'], own_frames['q_a'], rtol=1e-2)
    for share in SHARES:
        a, b = fed[f'accept_{share:g}'], own[f'accept_{share:g}']
        assert a['accepted_exhaustive'] == b['accepted_exhaustive']
        assert a['precision_exhaustive'] == b['precision_exhaustive']


@pytest.mark.parametrize('rule', [None, RULE_SEQUENCE])
def test_recogniser_over_the_stored_index_decides_as_the_indexed_side(tmp_path, rule):
    mapped, _, queries, truth, stamps = route_map(tmp_path)
    _, indexed = cost_sides(mapped, tmp_path / 'index', IndexParams(lists=16))
    compare(SequenceMatcher.from_matcher(indexed, SequenceParams()),
            SequenceMatcher.from_matcher(indexed, SequenceParams()), queries, stamps,
            dump=tmp_path / 'bench.npz')
    bench = frames(tmp_path / 'bench.npz')
    logs = []
    decision = None if rule is None else DecisionSettings(rule, 0.5, 0.5, 'fixed')
    recogniser = PlaceRecognizer(mapped, WINDOW, sequence=SequenceParams(), index='ivf',
                                 index_dir=tmp_path / 'index', log=logs.append,
                                 decision=decision)
    assert any('loaded' in line for line in logs) and not any('build' in line for line in logs)
    for i, q in enumerate(queries):
        result = recogniser.recognise_frame(q.reshape(C, V), stamps[i]).sequence
        assert result is not None
        assert (result.best, result.quality, result.warming_up) == (
            bench['best_b'][i], bench['q_b'][i], bench['warm'][i])
