"""Memory-mapped reference databases: the same matches as in memory, rows read as needed.

A node loads its database memory-mapped (a million places of the default descriptor are
13.4 GB of float32); the in-memory load and the plain flattening are the references here.
"""

import json

import numpy as np
import pytest

from fmap_vpr import pipeline
from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.errors import FmapVprError
from fmap_vpr.index import FileRows, IndexParams, MaskedRows, is_file_backed, unit_rows
from fmap_vpr.mask import FeatureMask
from fmap_vpr.pipeline import PlaceRecognizer
from fmap_vpr.pooling import flatten_descriptors

N, C = 600, 24


def make_db(other_layer=False):
    rng = np.random.default_rng(1)
    base = rng.random((40, C, 5), dtype=np.float32)
    # Places repeat with noise, so matching has a clear best and neighbours to skip.
    pooled = base[np.arange(N) % 40] * rng.uniform(0.7, 1.3, (N, C, 5)).astype(np.float32)
    others = {'l2': rng.random((N, 6, 5))} if other_layer else {}
    return ReferenceDatabase(pooled, {'backbone': 'b', 'layer': 'l'}, stamps=np.arange(N) * .1,
                             other_layers=others), base


def test_mapped_load_has_the_same_values_and_reads_from_the_file(tmp_path):
    db, _ = make_db(other_layer=True)
    db.save(tmp_path / 'db.npz')
    mapped = ReferenceDatabase.load(tmp_path / 'db.npz', mmap=True)
    assert mapped.memory_mapped and not ReferenceDatabase.load(tmp_path / 'db.npz').memory_mapped
    assert isinstance(mapped.descriptors, np.memmap)
    assert str(mapped.descriptors.filename) == str((tmp_path / 'db.npz').resolve())
    np.testing.assert_array_equal(mapped.descriptors, db.descriptors)
    np.testing.assert_array_equal(mapped.other_layers['l2'], db.other_layers['l2'])
    view = mapped.for_layer('l2')  # views share the maps, no copy
    assert view.memory_mapped and view.other_layers['l'] is mapped.descriptors
    assert mapped.fingerprint == db.fingerprint


def test_old_and_compressed_files_load_mapped_or_whole(tmp_path):
    meta = json.dumps({'format_version': 1, 'extra': {}, 'backbone': 'b', 'layer': 'l'})
    values = np.arange(2 * 3 * 5, dtype=np.float32).reshape(2, 3, 5)
    for write, mapped in ((np.savez, True), (np.savez_compressed, False)):
        path = tmp_path / f'{write.__name__}.npz'
        write(path, descriptors=values, stamps=np.zeros(2), indices=np.arange(2),
              metadata=np.array(meta))
        db = ReferenceDatabase.load(path, mmap=True)
        assert db.memory_mapped == mapped
        np.testing.assert_array_equal(db.descriptors, values)


def test_float16_file_loads_as_float32_or_mapped_as_float16(tmp_path):
    db, _ = make_db()
    db.save(tmp_path / 'half.npz', descriptor_dtype='float16')
    whole = ReferenceDatabase.load(tmp_path / 'half.npz')
    mapped = ReferenceDatabase.load(tmp_path / 'half.npz', mmap=True)
    rounded = db.descriptors.astype(np.float16)
    assert whole.descriptors.dtype == np.float32 and mapped.descriptors.dtype == np.float16
    np.testing.assert_array_equal(whole.descriptors, rounded.astype(np.float32))
    np.testing.assert_array_equal(mapped.descriptors, rounded)
    assert (tmp_path / 'half.npz').stat().st_size < 0.6 * N * C * 5 * 4
    with pytest.raises(FmapVprError, match='float16'):
        ReferenceDatabase(db.descriptors * 1e5, db.metadata).save(tmp_path / 'big.npz',
                                                                   descriptor_dtype='float16')
    with pytest.raises(FmapVprError, match='descriptor_dtype'):
        db.save(tmp_path / 'x.npz', descriptor_dtype='int8')


def test_nan_in_a_mapped_file_is_refused_with_its_row(tmp_path):
    values = np.ones((5, 3, 5), dtype=np.float32)
    values[3, 1, 2] = np.nan
    np.savez(tmp_path / 'nan.npz', descriptors=values, stamps=np.zeros(5),
             indices=np.arange(5), metadata=np.array(json.dumps(
                 {'format_version': 1, 'extra': {}, 'backbone': 'b', 'layer': 'l'})))
    with pytest.raises(FmapVprError, match='row 3'):
        ReferenceDatabase.load(tmp_path / 'nan.npz', mmap=True)


def test_masked_rows_of_a_mapped_file_are_the_flattened_descriptors(tmp_path):
    db, _ = make_db()
    db.save(tmp_path / 'db.npz')
    mapped = ReferenceDatabase.load(tmp_path / 'db.npz', mmap=True)
    kept = np.arange(0, C, 3)
    masked = MaskedRows(mapped.descriptors, kept)
    assert isinstance(masked._source, FileRows)  # read with pread, not through the map
    want = flatten_descriptors(db.descriptors, kept)
    assert masked.shape == want.shape
    got = np.concatenate([b for _, b in masked.blocks(size=128)])
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(masked.take(np.array([5, 2, 599])), want[[5, 2, 599]])
    # Written block by block, the unit rows are those of the whole array.
    on_disk = unit_rows(masked, 'float16', tmp_path / 'rows.npy')
    np.testing.assert_array_equal(np.load(tmp_path / 'rows.npy'), unit_rows(want, 'float16').units)
    assert len(on_disk) == N


def test_recognizer_over_a_mapped_database_matches_as_in_memory(tmp_path, monkeypatch):
    db, base = make_db()
    db.save(tmp_path / 'db.npz')
    mapped = ReferenceDatabase.load(tmp_path / 'db.npz', mmap=True)
    mask = FeatureMask('b', 'l', C, np.arange(0, C, 2))
    real_flatten = pipeline.flatten_descriptors

    def no_masked_copy(pooled, kept=None, values=5):
        if np.ndim(pooled) == 3 and len(pooled) == N:
            raise AssertionError('the masked references were materialised')
        return real_flatten(pooled, kept, values)

    params = IndexParams(projection_dim=16, probes=10_000, far_probes=10_000, far=N,
                         shortlist=N)  # every reference re-ranked: the exact answer
    queries = base[:12] * 1.05
    for m in (None, mask):
        # The index's rows are float16: the exact scan of float16 rows is the reference.
        want = PlaceRecognizer(db, 5, mask=m, index='exact', store='float16')
        with monkeypatch.context() as patch:
            patch.setattr(pipeline, 'flatten_descriptors', no_masked_copy)
            got = PlaceRecognizer(mapped, 5, mask=m, index='ivf',
                                  index_dir=tmp_path / 'db.npz.index')
            # The index was built from the file: its rows are file-backed too.
            assert got.matcher.nbytes == 0 and is_file_backed(mapped.descriptors)
            got._matcher = pipeline.Matcher(got.matcher._rows, 5, index=got.matcher.index,
                                            index_params=params)
            for q in queries:
                a, b = want.recognise(q), got.recognise(q)
                # The best and its quality; the other candidates are near ties here (each
                # place repeats 15 times): only their similarities (a float16 product).
                assert a[0].reference_index == b[0].reference_index
                assert a[0].quality == pytest.approx(b[0].quality, rel=1e-6)
                sims = want.similarities(q)
                for c in b:
                    assert c.similarity == pytest.approx(sims[c.reference_index], abs=2e-3)



def test_streamed_exact_matcher_of_a_mapped_file_equals_the_in_memory_one(tmp_path):
    from fmap_vpr import matching
    from fmap_vpr.matching import StreamedRows

    db, base = make_db()
    db.save(tmp_path / 'db.npz', descriptor_dtype='float16')
    mapped = ReferenceDatabase.load(tmp_path / 'db.npz', mmap=True)
    whole = ReferenceDatabase.load(tmp_path / 'db.npz')  # the same float16 values, in memory
    kept = np.arange(1, C, 2)
    streamed = pipeline.exact_matcher(mapped, kept, 5)
    in_memory = pipeline.exact_matcher(whole, kept, 5)
    assert isinstance(streamed.rows, StreamedRows) and streamed.nbytes == 0
    assert in_memory.nbytes == N * kept.size * 5 * 4
    queries = flatten_descriptors(base[:9] * 1.05, kept)
    blocks = matching.STREAM_BLOCK
    try:
        matching.STREAM_BLOCK = 128  # several blocks per scan
        # float32 products over other block shapes differ in their last bit at most
        np.testing.assert_allclose(streamed.batch_similarities(queries)[1],
                                   in_memory.batch_similarities(queries)[1], rtol=2e-6)
        for q in queries:
            np.testing.assert_allclose(streamed.similarities(q), in_memory.similarities(q),
                                       rtol=2e-6)
            assert streamed.match(q) == in_memory.match(q)  # the exact (float64) quality
        assert (streamed.match_batch(queries)[0] == in_memory.match_batch(queries)[0]).all()
        np.testing.assert_array_equal(streamed.rows.take(np.array([599, 3])),
                                      in_memory.rows.take(np.array([599, 3])))
    finally:
        matching.STREAM_BLOCK = blocks
    with pytest.raises(FmapVprError, match='exactly'):  # an index needs stored unit rows
        matching.Matcher(StreamedRows(MaskedRows(mapped.descriptors, kept)), 5, index='ivf')
