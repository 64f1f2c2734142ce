import json

import numpy as np
import pytest

from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.errors import DatabaseMismatchError, FmapVprError
from fmap_vpr.mask import FeatureMask
from fmap_vpr.positions import PositionFrame


def make_db(n=6, c=8, positions=True):
    rng = np.random.default_rng(0)
    return ReferenceDatabase(rng.random((n, c, 5)), {'backbone': 'mobilenet_v2',
                                                     'layer': 'features.7'},
                             stamps=np.arange(n) * 0.1, indices=np.arange(n) + 100,
                             positions=rng.random((n, 3)) if positions else None)


def test_database_round_trip(tmp_path):
    db = make_db()
    db.save(tmp_path / 'db.npz')
    back = ReferenceDatabase.load(tmp_path / 'db.npz', 'mobilenet_v2', 'features.7')
    np.testing.assert_array_equal(back.descriptors, db.descriptors)
    np.testing.assert_array_equal(back.indices, db.indices)
    np.testing.assert_allclose(back.positions, db.positions)
    assert back.has_positions and back.num_maps == 8 and back.frame_id == 'route'
    assert not list(tmp_path.glob('.*tmp'))  # no temp file left behind


def test_database_keeps_its_position_frame(tmp_path):
    frame = PositionFrame.utm(30, False, 620000.0, 5735000.0)
    db = make_db()
    db.position_frame = frame
    db.save(tmp_path / 'db.npz')
    back = ReferenceDatabase.load(tmp_path / 'db.npz')
    assert back.position_frame == frame and back.frame_id == 'map'
    assert 'position_frame' not in back.metadata


def test_version_1_database_without_a_frame_loads_as_before(tmp_path):
    """Databases written before frames were recorded: route, or ENU at a recorded origin."""
    for meta, want in (({'frame_id': 'route'}, PositionFrame.route()),
                       ({'frame_id': 'map'}, PositionFrame.metric('map')),
                       ({'frame_id': 'map', 'origin': [-27.5, 153.0]},
                        PositionFrame.enu(-27.5, 153.0))):
        path = tmp_path / 'v1.npz'
        np.savez(path, descriptors=np.zeros((2, 3, 5), np.float32), stamps=np.zeros(2),
                 indices=np.arange(2), positions=np.zeros((2, 3)),
                 metadata=np.array(json.dumps({'format_version': 1, 'extra': {},
                                               'backbone': 'b', 'layer': 'l', **meta})))
        assert ReferenceDatabase.load(path).position_frame == want


def test_database_checks(tmp_path):
    make_db(positions=False).save(tmp_path / 'db.npz')
    with pytest.raises(DatabaseMismatchError, match='layer'):
        ReferenceDatabase.load(tmp_path / 'db.npz', layer='features.11.conv.0')
    with pytest.raises(DatabaseMismatchError, match='backbone'):
        ReferenceDatabase.load(tmp_path / 'db.npz', backbone='alexnet')
    with pytest.raises(FmapVprError, match='does not exist'):
        ReferenceDatabase.load(tmp_path / 'nope.npz')
    (tmp_path / 'junk.npz').write_bytes(b'not a zip')
    with pytest.raises(FmapVprError, match='not a reference database'):
        ReferenceDatabase.load(tmp_path / 'junk.npz')
    assert not ReferenceDatabase.load(tmp_path / 'db.npz').has_positions


def test_failed_save_keeps_old_file(tmp_path, monkeypatch):
    db = make_db()
    path = db.save(tmp_path / 'db.npz')
    before = path.read_bytes()

    def boom(*args, **kwargs):
        raise OSError('disk full')
    monkeypatch.setattr(np, 'savez', boom)
    with pytest.raises(OSError):
        db.save(path)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ['db.npz']


@pytest.mark.parametrize('suffix', ['.yaml', '.json'])
def test_mask_round_trip(tmp_path, suffix):
    mask = FeatureMask('mobilenet_v2', 'features.7', 10, [7, 1, 3],
                       removal_counts=np.arange(10), params={'delta': 0.1},
                       pair_stamps=[1.5, 2.5])
    mask.save(tmp_path / f'mask{suffix}')
    back = FeatureMask.load(tmp_path / f'mask{suffix}')
    assert back.kept.tolist() == [1, 3, 7]
    assert back.as_bool().tolist() == [i in (1, 3, 7) for i in range(10)]
    assert back.label == 'mobilenet_v2/features.7'
    assert back.removal_counts.tolist() == list(range(10))
    assert back.params == {'delta': 0.1} and back.pair_stamps == [1.5, 2.5]
    if suffix == '.json':
        assert json.loads((tmp_path / 'mask.json').read_text())['kept'] == [1, 3, 7]


def test_mask_errors(tmp_path):
    with pytest.raises(FmapVprError):
        FeatureMask('b', 'l', 4, [4])
    with pytest.raises(FmapVprError):
        FeatureMask('b', 'l', 4, [])
    m = FeatureMask.from_flags('b', 'l', [0, 1, 1, 0])
    assert m.kept.tolist() == [1, 2]
    with pytest.raises(FmapVprError, match='has 5 maps'):
        m.check_compatible('b', 'l', 5)
    (tmp_path / 'bad.yaml').write_text('just: text\n')
    with pytest.raises(FmapVprError, match='not a feature-mask'):
        FeatureMask.load(tmp_path / 'bad.yaml')


def test_negative_candidates_by_frame_range():
    from fmap_vpr.pipeline import negative_candidates
    db = make_db(n=6)  # frame indices 100..105
    assert negative_candidates(db, None) is None
    assert negative_candidates(db, [102, 104]).tolist() == [2, 3, 4]
    with pytest.raises(FmapVprError, match='no DB frame'):
        negative_candidates(db, [0, 50])
    with pytest.raises(FmapVprError, match='first, last'):
        negative_candidates(db, [5, 1])


def test_database_refuses_an_extractor_that_describes_otherwise():
    meta = {'backbone': 'mobilenet_v2', 'layer': 'features.7', 'num_maps': 8,
            'input_size': [224, 224], 'crop': [0, 0], 'resize': 'bicubic-antialiased',
            'normalisation': {'scale': 1.0}, 'overlap': True,
            'weights': {'file': 'w.pth', 'sha256': 'abc'}}
    db = ReferenceDatabase(np.zeros((3, 8, 5)), dict(meta))
    db.check_extractor(meta)  # the same extractor: fine
    db.check_extractor({**meta, 'weights': None})  # unknown weights hash: not checked
    for change, word in (({'resize': 'lanczos'}, 'resize'), ({'crop': [20, 60]}, 'crop'),
                         ({'overlap': False}, 'overlap'),
                         ({'weights': {'sha256': 'def'}}, 'weights sha256'),
                         ({'num_maps': 9}, 'maps per image'), ({'layer': 'conv3'}, 'layer')):
        with pytest.raises(DatabaseMismatchError, match=word):
            db.check_extractor({**meta, **change})
    old = ReferenceDatabase(np.zeros((3, 8, 5)), {**meta, 'resize': 'lanczos'})
    with pytest.raises(DatabaseMismatchError, match='rebuild it with `fmap-vpr build-db`'):
        old.check_extractor(meta)


def test_database_refuses_nan_descriptors_and_positions():
    good = np.zeros((4, 3, 5))
    bad = good.copy()
    bad[2, 1, 4] = np.nan
    with pytest.raises(FmapVprError, match='1 reference descriptors hold NaN/inf.*row 2'):
        ReferenceDatabase(bad, {})
    pos = np.zeros((4, 3))
    pos[3, 0] = np.inf
    with pytest.raises(FmapVprError, match='reference positions are NaN/inf.*row 3'):
        ReferenceDatabase(good, {}, positions=pos)


def test_several_layers_round_trip_and_switch(tmp_path):
    rng = np.random.default_rng(1)
    meta = {'backbone': 'mobilenet_v2', 'layer': 'features.7', 'num_maps': 8}
    db = ReferenceDatabase(rng.random((5, 8, 5)), meta, indices=np.arange(5) + 10,
                           other_layers={'features.11': rng.random((5, 3, 5))})
    db.save(tmp_path / 'db.npz')
    back = ReferenceDatabase.load(tmp_path / 'db.npz')
    assert back.layers == ['features.7', 'features.11']
    other = back.for_layer('features.11')
    assert (other.layer, other.num_maps, other.layers) == ('features.11', 3, ['features.11',
                                                                             'features.7'])
    np.testing.assert_array_equal(other.descriptors, db.other_layers['features.11'])
    np.testing.assert_array_equal(other.indices, db.indices)
    np.testing.assert_array_equal(other.for_layer('features.7').descriptors, db.descriptors)
    assert back.for_layer('features.7') is back
    with pytest.raises(DatabaseMismatchError, match='build-db --layers'):
        back.for_layer('features.14')
    with pytest.raises(FmapVprError, match='layer features.11: descriptors must be'):
        ReferenceDatabase(rng.random((5, 8, 5)), meta,
                          other_layers={'features.11': rng.random((4, 3, 5))})


def test_fingerprint_names_the_references_not_the_network(tmp_path):
    rng = np.random.default_rng(2)
    meta = {'backbone': 'mobilenet_v2', 'layer': 'features.7', 'num_maps': 8,
            'source': {'kind': 'images', 'path': '/data/a', 'names_sha256': 'abc'}}
    stamps = np.arange(5) * 0.5
    a = ReferenceDatabase(rng.random((5, 8, 5)), dict(meta), stamps=stamps,
                          other_layers={'features.11': rng.random((5, 3, 5))})
    # the same references described by another network, copied elsewhere: same fingerprint
    moved = dict(meta, source=dict(meta['source'], path='/mnt/copy/a'))
    b = ReferenceDatabase(rng.random((5, 8, 5)), moved, stamps=stamps)
    assert a.fingerprint == b.fingerprint and len(a.fingerprint) == 16
    assert a.for_layer('features.11').fingerprint == a.fingerprint
    # other images, other stamps, or no recorded source (descriptors stand in): different
    other = dict(meta, source=dict(meta['source'], names_sha256='abd'))
    assert ReferenceDatabase(b.descriptors, other, stamps=stamps).fingerprint != a.fingerprint
    assert ReferenceDatabase(b.descriptors, dict(meta), stamps=stamps + 1).fingerprint != \
        a.fingerprint
    bare = {k: v for k, v in meta.items() if k != 'source'}
    assert (ReferenceDatabase(a.descriptors, dict(bare)).fingerprint
            != ReferenceDatabase(b.descriptors, dict(bare)).fingerprint)
    a.save(tmp_path / 'a.npz')
    assert ReferenceDatabase.load(tmp_path / 'a.npz').fingerprint == a.fingerprint


def test_matching_database_refuses_what_it_cannot_serve():
    from fmap_vpr.pipeline import matching_database
    rng = np.random.default_rng(3)
    meta = {'backbone': 'mobilenet_v2', 'layer': 'features.11', 'num_maps': 8}
    db = ReferenceDatabase(rng.random((6, 8, 5)), meta,
                           other_layers={'features.7': rng.random((6, 4, 5))})
    assert matching_database(db, None) is db
    view = matching_database(db, FeatureMask('mobilenet_v2', 'features.7', 4, [0, 2]))
    assert (view.layer, view.num_maps) == ('features.7', 4)
    for mask, match in (
            (FeatureMask('alexnet', 'features.11', 8, [1]), 'backbone'),
            (FeatureMask('mobilenet_v2', 'features.11', 8, [1],
                         database_fingerprint='0' * 16), 'calibrated against'),
            (FeatureMask('mobilenet_v2', 'features.14', 8, [1]), 'build-db --layers'),
            (FeatureMask('mobilenet_v2', 'features.11', 9, [1]), '9 maps'),
            (FeatureMask('mobilenet_v2', 'features.7', 4, [1], extraction_layer='features.11'),
             'described by the plain network')):
        with pytest.raises(DatabaseMismatchError if match != '9 maps' else FmapVprError,
                           match=match):
            matching_database(db, mask)
    feml = FeatureMask('mobilenet_v2', 'features.7', 4, [1, 3], extraction_layer='features.11',
                       database_fingerprint=db.fingerprint)
    zeroed = ReferenceDatabase(db.descriptors, dict(meta, fingerprint=db.fingerprint,
                                                    zeroed={'layer': 'features.7',
                                                            'maps': [0, 2]}))
    assert matching_database(zeroed, feml) is zeroed
    with pytest.raises(DatabaseMismatchError, match='2 maps of features.7 zeroed'):
        matching_database(zeroed, FeatureMask('mobilenet_v2', 'features.7', 4, [1],
                                              extraction_layer='features.11'))
    with pytest.raises(DatabaseMismatchError, match='plain mask'):
        matching_database(zeroed, FeatureMask('mobilenet_v2', 'features.11', 8, [1]))


def test_truncated_foreign_and_future_files_are_refused_with_the_reason(tmp_path, monkeypatch):
    import fmap_vpr.database as database_module
    path = make_db().save(tmp_path / 'db.npz')
    whole = path.read_bytes()
    for cut in (len(whole) // 2, len(whole) - 10, 100):
        (tmp_path / 'cut.npz').write_bytes(whole[:cut])  # a copy cut short
        with pytest.raises(FmapVprError, match='cut.npz is not a reference database'):
            ReferenceDatabase.load(tmp_path / 'cut.npz')
    np.savez(tmp_path / 'foreign.npz', weights=np.ones(3))  # someone else's .npz
    with pytest.raises(FmapVprError, match='foreign.npz is not a reference database'):
        ReferenceDatabase.load(tmp_path / 'foreign.npz')
    monkeypatch.setattr(database_module, 'FORMAT_VERSION', 7)  # written by a newer fmap_vpr
    make_db().save(tmp_path / 'future.npz')
    monkeypatch.undo()
    with pytest.raises(FmapVprError, match='future.npz: unsupported database format 7'):
        ReferenceDatabase.load(tmp_path / 'future.npz')

    mask = FeatureMask.from_flags('b', 'l', [0, 1, 1, 0])
    text = mask.save(tmp_path / 'mask.json').read_text()
    assert json.loads(text)['format_version'] == 1
    (tmp_path / 'cut.json').write_text(text[:len(text) // 2])
    with pytest.raises(FmapVprError, match='cut.json is not a feature-mask file'):
        FeatureMask.load(tmp_path / 'cut.json')
    (tmp_path / 'binary.json').write_bytes(whole[:200])  # a database given as the mask
    with pytest.raises(FmapVprError, match='binary.json is not a feature-mask file'):
        FeatureMask.load(tmp_path / 'binary.json')
    (tmp_path / 'list.yaml').write_text('- 1\n- 2\n')
    with pytest.raises(FmapVprError, match='list.yaml is not a feature-mask file'):
        FeatureMask.load(tmp_path / 'list.yaml')
    (tmp_path / 'future.json').write_text(text.replace('"format_version": 1',
                                                       '"format_version": 2'))
    with pytest.raises(FmapVprError, match='unsupported feature-mask format 2'):
        FeatureMask.load(tmp_path / 'future.json')
    old = json.loads(text)
    del old['format_version']  # written before masks had a version: read as version 1
    (tmp_path / 'old.json').write_text(json.dumps(old))
    assert FeatureMask.load(tmp_path / 'old.json').kept.tolist() == [1, 2]


def test_mask_fingerprint_is_the_hash_of_what_it_names_also_after_a_change():
    import hashlib
    mask = FeatureMask('mobilenet_v2', 'features.11', 8, [1, 3, 4])
    assert mask.fingerprint == hashlib.sha256(
        b'mobilenet_v2/features.11:8:1,3,4').hexdigest()[:16]
    assert mask.fingerprint == mask.fingerprint  # asked again (once per message)
    mask.kept = np.array([1, 3, 5])  # changed after the first ask: named anew
    assert mask.fingerprint == FeatureMask('mobilenet_v2', 'features.11', 8,
                                           [1, 3, 5]).fingerprint
    mask.pooling = 'pool5'
    assert mask.fingerprint == FeatureMask('mobilenet_v2', 'features.11', 8, [1, 3, 5],
                                           pooling='pool5').fingerprint
