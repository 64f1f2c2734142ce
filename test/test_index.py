"""The approximate index: agreement with the exact scan on real Nordland descriptors.

The map is small (400 real summer places, then blends of them: 4000 references) so the
suite stays fast; the figures at 100k .. 1M references come from ``make bench`` (scale).
The exact scan (``index='exact'``) and the plain per-call ``match`` are the independent
references.
"""

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.errors import FmapVprError
from fmap_vpr.index import (
    AUTO_EXACT_MAX_VALUES,
    ApproximateIndex,
    ArrayRows,
    FileRows,
    IndexParams,
    index_key,
    load_index,
    resolve_kind,
    save_index,
)
from fmap_vpr.mask import FeatureMask
from fmap_vpr.matching import Matcher, match
from fmap_vpr.pipeline import PlaceRecognizer, build_matcher
from fmap_vpr.pooling import flatten_descriptors

from node_testing import nordland_map

# the real Nordland map is described once per module (about 9 s): not in the fast tier
pytestmark = pytest.mark.slow

REAL = 400
REFERENCES = 4000
WINDOW = 10
#: Every list searched, for the least similar references too, with long shortlists: they
#: then hold the exact best, the best outside its window and the least similar reference
#: (the approximate scores rank them near the top), and the re-rank must give the exact result.
ALL_LISTS = IndexParams(projection_dim=64, probes=10_000, far_probes=10_000, far=512,
                        shortlist=512)
#: The graph's search with a candidate list as long as the map: it then reaches every
#: reference, and the re-rank must give the exact result.
WHOLE_GRAPH = IndexParams(projection_dim=64, ef_search=REFERENCES, far=REFERENCES // 4,
                          shortlist=512)


@pytest.fixture(scope='module')
def nordland(shared_datasets, extractor, tmp_path_factory):
    """(references (4000, D) unit float16 with 400 real summer first, winter queries (40, D)."""
    return nordland_map(shared_datasets, extractor, REAL, slice(0, REAL, 10), REFERENCES,
                        tmp_path_factory.mktemp('nordland_index'))


@pytest.fixture(scope='module')
def exact(nordland):
    refs, queries = nordland
    return Matcher(refs, WINDOW, index='exact')


@pytest.fixture(scope='module')
def full_probe(nordland):
    refs, _ = nordland
    return Matcher(refs, WINDOW, index='ivf', index_params=ALL_LISTS)


def test_hnsw_searched_through_the_whole_graph_gives_the_exact_result(nordland, exact):
    refs, queries = nordland
    m = Matcher(refs, WINDOW, index='hnsw', index_params=WHOLE_GRAPH)
    assert m.index_kind == 'hnsw' and m.index.index.hnsw.efSearch == REFERENCES
    best_exact, quality_exact = exact.match_batch(queries)
    best, quality = m.match_batch(queries)
    np.testing.assert_array_equal(best, best_exact)
    np.testing.assert_allclose(quality, quality_exact, rtol=0, atol=1e-9)


def test_hnsw_settings_are_checked():
    with pytest.raises(FmapVprError, match='hnsw_m'):
        IndexParams(hnsw_m=0)
    with pytest.raises(FmapVprError, match='ef_search'):
        IndexParams(ef_search=-1)
    assert IndexParams().ef_for(128) == 512 and IndexParams(ef_search=64).ef_for(128) == 128


def test_auto_picks_exact_for_small_maps_and_ivf_above():
    assert resolve_kind('auto', 20_000, 3360) == 'exact'
    assert resolve_kind('auto', AUTO_EXACT_MAX_VALUES // 3360 + 1, 3360) == 'ivf'
    assert resolve_kind('ivf', 10, 10) == 'ivf' and resolve_kind('hnsw', 10, 10) == 'hnsw'
    with pytest.raises(FmapVprError, match='index must be one of'):
        resolve_kind('lsh', 10, 10)


def test_small_map_auto_is_the_exact_scan(nordland):
    refs, queries = nordland
    m = Matcher(refs, WINDOW)
    assert m.index_kind == 'exact' and m.index is None


def test_all_lists_searched_gives_the_exact_result(nordland, exact, full_probe):
    _, queries = nordland
    assert full_probe.index_kind == 'ivf'
    for q in queries:
        b_exact, q_exact = exact.match(q)
        b_index, q_index = full_probe.match(q)
        assert b_index == b_exact
        assert q_index == pytest.approx(q_exact, abs=1e-9)


def test_matchers_sharing_an_index_keep_their_own_search(nordland, exact, full_probe):
    # A second matcher over the same FAISS index, searching a single list, must not change
    # what the first one searches (FAISS keeps one nprobe per index).
    refs, queries = nordland
    narrow = Matcher(refs, WINDOW, index=full_probe.index,
                     index_params=replace(ALL_LISTS, probes=1, far_probes=1))
    assert full_probe.index is not narrow.index
    best_exact, _ = exact.match_batch(queries)
    assert (full_probe.match_batch(queries)[0] == best_exact).all()
    assert (narrow.match_batch(queries)[0] != best_exact).any()
    assert (full_probe.match_batch(queries)[0] == best_exact).all()


def test_candidates_are_the_exact_top_k(nordland, exact, full_probe):
    _, queries = nordland
    for q in queries[:10]:
        a = exact.candidates(q, 5, threshold=0.5)
        b = full_probe.candidates(q, 5, threshold=0.5)
        assert [c.reference_index for c in b] == [c.reference_index for c in a]
        assert [c.similarity for c in b] == pytest.approx([c.similarity for c in a], abs=1e-6)
        assert [c.quality for c in b] == pytest.approx([c.quality for c in a], abs=1e-9)
        assert [c.accepted for c in b] == [c.accepted for c in a]


def test_distinct_candidates_of_the_index_are_the_exact_ones(nordland, exact, full_probe):
    # The shortlist holds the exact ranking (every list searched), so suppressing places
    # within the window must give the exact scan's distinct places, each a window apart.
    _, queries = nordland
    for q in queries[:10]:
        a = exact.candidates(q, 5, distinct=WINDOW)
        b = full_probe.candidates(q, 5, distinct=WINDOW)
        ids = [c.reference_index for c in b]
        assert ids == [c.reference_index for c in a]
        assert all(abs(i - j) > WINDOW for n, i in enumerate(ids) for j in ids[:n])
        assert [c.quality for c in b] == pytest.approx([c.quality for c in a], abs=1e-9)


@pytest.mark.parametrize('kind', ['ivf', 'hnsw'])
def test_default_index_agrees_with_exact_on_most_queries(nordland, exact, kind):
    refs, queries = nordland
    m = Matcher(refs, WINDOW, index=kind)
    assert m.index_kind == kind
    best_exact, _ = exact.match_batch(queries)
    best, quality = m.match_batch(queries)
    assert (best == best_exact).mean() >= 0.95
    # The batch path is the single-query path.
    for q, b, quality_b in zip(queries[:5], best, quality, strict=False):
        assert m.match(q) == (b, pytest.approx(quality_b, abs=1e-9))


def test_restricted_search_composes_with_the_index(nordland, exact, full_probe, tmp_path):
    refs, queries = nordland
    lo, hi = 100, 900
    rows, index = save_index(tmp_path, 'k', refs, full_probe.index)
    on_disk = Matcher(rows, WINDOW, index=index)
    half = Matcher(refs, WINDOW, index='exact', store='float16')
    for q in queries[:8]:
        best, quality = match(q, refs[lo:hi].astype(np.float64), WINDOW)
        for m in (exact, full_probe):
            view = m.restricted(np.arange(lo, hi))
            assert view.index_kind == 'exact' and len(view) == hi - lo
            assert view.match(q)[0] == best
            # The matcher's references are float32: ~4 digits of the log ratio.
            assert view.match(q)[1] == pytest.approx(quality, rel=2e-3)
        # A stored index's rows are float16: as a float16 matcher restricted alike.
        assert on_disk.restricted(np.arange(lo, hi)).match(q) == pytest.approx(
            half.restricted(np.arange(lo, hi)).match(q), abs=1e-9)


def test_sessions_bound_the_window_of_the_re_rank(nordland):
    refs, queries = nordland
    sessions = np.repeat([0, 1], [REAL, REFERENCES - REAL])
    a = Matcher(refs, WINDOW, index='exact', segments=sessions)
    b = Matcher(refs, WINDOW, index='ivf', index_params=ALL_LISTS, segments=sessions)
    for q in queries:  # the last ones are at the end of the first session
        assert b.match(q) == pytest.approx(a.match(q), abs=1e-9)


def test_similarities_stay_exact_with_an_index(nordland, exact, full_probe):
    _, queries = nordland
    np.testing.assert_allclose(full_probe.similarities(queries[0]),
                               exact.similarities(queries[0]), atol=1e-6)


def test_file_rows_read_the_rows_in_any_order(tmp_path, nordland):
    refs, _ = nordland
    np.save(tmp_path / 'rows.npy', refs)
    rows = FileRows(tmp_path / 'rows.npy')
    ids = np.array([5, 3, 4, 3999, 0, 1, 2, 5])
    np.testing.assert_array_equal(rows.take(ids), refs[ids])
    assert (len(rows), rows.dim, rows.nbytes) == (refs.shape[0], refs.shape[1], 0)
    assert len(FileRows(tmp_path / 'rows.npy', limit=10)) == 10
    (tmp_path / 'bad.npy').write_bytes(b'not an array')
    with pytest.raises(FmapVprError, match='not a reference rows file'):
        FileRows(tmp_path / 'bad.npy')


def test_default_lists_probes_and_training_rows_follow_the_map_size():
    p = IndexParams()
    # about 2 sqrt(N) lists, k-means on 39 rows per list (at least 40,000)
    assert [p.lists_for(n) for n in (100_000, 300_000, 1_000_000)] == [632, 1095, 2000]
    assert [p.training_rows(n) for n in (4000, 100_000, 1_000_000)] == [4000, 40000, 78000]
    assert p.lists_for(4000) == 4000 // 39
    # a set training size still caps the lists (FAISS's 39 rows per list)
    assert IndexParams(train_size=4000).lists_for(1_000_000) == 4000 // 39
    assert IndexParams(train_size=4000).training_rows(1_000_000) == 4000
    # every list up to 200,000 references, two thirds at 300,000, a fifth from a million
    assert p.probes_for(632, 100_000) == 632
    assert p.probes_for(1095, 300_000) == math.ceil(1095 * 2 / 3)
    assert p.probes_for(2000, 1_000_000) == 400 and p.probes_for(6000, 9_000_000) == 1200
    assert p.probes_for(40, 10_000_000) == 32  # at least 32 lists
    assert IndexParams(probes=50).probes_for(2000, 1_000_000) == 50
    assert IndexParams(probes=50).probes_for(20, 1_000_000) == 20
    # coarser lists (about sqrt(N), the earlier default) keep a third from 600,000 on
    assert p.probes_for(1000, 1_000_000) == 334 and p.probes_for(548, 300_000) == 366


def test_an_index_stored_with_the_earlier_defaults_loads_with_its_search(tmp_path, nordland):
    """Built before the defaults changed (about sqrt(N) lists, 40,000 training rows)."""
    refs, queries = nordland
    earlier = IndexParams(lists=round(math.sqrt(len(refs))), train_size=40000)
    built = Matcher(refs, WINDOW, index='ivf', index_params=earlier).index
    save_index(tmp_path, 'k', refs, built)
    meta_path = tmp_path / 'k' / 'meta.json'
    meta = json.loads(meta_path.read_text())
    meta['params'].update(lists=0, train_size=40000)  # what such a folder records
    meta_path.write_text(json.dumps(meta))
    rows, old = load_index(tmp_path, 'k')
    assert old.index.nlist == 63 and old._near.nprobe == 63  # a small map: every list
    m = Matcher(rows, WINDOW, index=old)
    best, _ = m.match_batch(queries)
    np.testing.assert_array_equal(best, Matcher(refs, WINDOW, index='exact').match_batch(
        queries)[0])


def test_stored_index_loads_with_the_same_results(tmp_path, nordland, full_probe):
    refs, queries = nordland
    rows, index = save_index(tmp_path, 'k', refs, full_probe.index)
    loaded = load_index(tmp_path, 'k')
    assert loaded is not None
    m = Matcher(loaded[0], WINDOW, index=loaded[1])
    assert m.nbytes == 0  # the rows stay in the file
    # Stored as float16 rows: what a float16 matcher over the same index gives.
    same = Matcher(refs, WINDOW, store='float16', index=full_probe.index)
    for q in queries[:10]:
        assert m.match(q) == pytest.approx(same.match(q), abs=1e-9)
    assert load_index(tmp_path, 'other') is None
    meta = json.loads((tmp_path / 'k' / 'meta.json').read_text())
    assert meta['num_references'] == len(refs) and meta['kind'] == 'ivf'


def test_a_failed_build_leaves_nothing(tmp_path, nordland):
    refs, _ = nordland

    def fail(rows):
        raise RuntimeError('worker died')

    with pytest.raises(RuntimeError):
        save_index(tmp_path, 'k', refs, build=fail)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize('kind', ['ivf', 'hnsw'])
def test_recognizer_stores_the_index_once_per_mask(tmp_path, nordland, monkeypatch, kind):
    refs, queries = nordland
    pooled = refs.astype(np.float32).reshape(len(refs), -1, 5)
    db = ReferenceDatabase(pooled, {'backbone': 'b', 'layer': 'l'})
    mask = FeatureMask('b', 'l', pooled.shape[1], np.arange(0, pooled.shape[1], 2))
    folder = tmp_path / 'db.npz.index'
    first = PlaceRecognizer(db, WINDOW, index=kind, index_dir=folder)
    assert first.matcher.index_kind == kind
    key = index_key(db.fingerprint, None, 'l', kind, db.metadata)
    assert (folder / key / 'meta.json').is_file()
    built = []
    real_build = ApproximateIndex.build
    monkeypatch.setattr(ApproximateIndex, 'build', classmethod(
        lambda cls, *a, **k: built.append(1) or real_build(*a, **k)))
    again = PlaceRecognizer(db, WINDOW, index=kind, index_dir=folder)
    assert built == []  # loaded, not rebuilt
    q = queries[0].astype(np.float32).reshape(-1, 5)
    assert again.match(q) == first.match(q)
    again.set_mask(mask)  # a new mask: a new index, stored under its fingerprint
    assert built == [1]
    assert (folder / index_key(db.fingerprint, mask.fingerprint, 'l', kind, db.metadata)).is_dir()
    assert (again.matcher.index_kind, len(again.matcher), again.matcher.dim) == (
        kind, len(db), mask.kept.size * 5)
    exact = build_matcher(db, mask.kept, WINDOW, index='exact')
    assert exact.index_kind == 'exact'
    best, _ = again.match(q)
    assert best in [c.reference_index for c in exact.candidates(
        flatten_descriptors(q, mask.kept), 20)]


def test_index_over_rows_in_memory_matches_rows_on_disk(tmp_path, nordland):
    refs, queries = nordland
    params = IndexParams(projection_dim=32)
    a = ApproximateIndex.build(ArrayRows(refs), 'ivf', params)
    np.save(tmp_path / 'rows.npy', refs)
    b = ApproximateIndex.build(FileRows(tmp_path / 'rows.npy'), 'ivf', params)
    unit = queries[:5] / np.linalg.norm(queries[:5], axis=1, keepdims=True)
    np.testing.assert_array_equal(a.search(unit, 10), b.search(unit, 10))


def test_index_built_before_the_node_starts_is_loaded_not_rebuilt(tmp_path, nordland,
                                                                  monkeypatch):
    """The large-map benchmark's offline build stores the index a recognizer then loads."""
    from benchmarks.large_map import build_index

    refs, queries = nordland
    pooled = refs.astype(np.float32).reshape(len(refs), -1, 5)
    path = tmp_path / 'db.npz'
    ReferenceDatabase(pooled, {'backbone': 'b', 'layer': 'l'}).save(path)
    folder = tmp_path / 'index'
    assert build_index(path, folder, log=lambda _: None)['kind'] == 'ivf'
    built = []
    real_build = ApproximateIndex.build
    monkeypatch.setattr(ApproximateIndex, 'build', classmethod(
        lambda cls, *a, **k: built.append(1) or real_build(*a, **k)))
    db = ReferenceDatabase.load(path, mmap=True)
    recognizer = PlaceRecognizer(db, WINDOW, index='ivf', index_dir=folder)
    assert built == [] and recognizer.matcher.index_kind == 'ivf'
    q = queries[0].astype(np.float32).reshape(-1, 5)
    best, _ = recognizer.match(q)
    exact = Matcher(refs, WINDOW, index='exact')
    assert best in [c.reference_index for c in exact.candidates(queries[0], 20)]


def test_stored_hnsw_loads_memory_mapped_with_the_same_results(tmp_path, nordland):
    refs, queries = nordland
    built = ApproximateIndex.build(ArrayRows(refs), 'hnsw', WHOLE_GRAPH)
    save_index(tmp_path, 'k', refs, built)
    loaded = load_index(tmp_path, 'k')
    assert loaded is not None and loaded[1].kind == 'hnsw'
    assert loaded[1].params == WHOLE_GRAPH  # the search settings come back with it
    m = Matcher(loaded[0], WINDOW, index=loaded[1])
    same = Matcher(refs, WINDOW, store='float16', index=built)
    for q in queries[:10]:
        assert m.match(q) == pytest.approx(same.match(q), abs=1e-9)
