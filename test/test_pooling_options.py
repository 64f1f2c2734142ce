"""Pooling options beyond the paper's 5 regions: grid pyramids with max or GeM, end to end."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from fmap_vpr import flatten_descriptors, pool5
from fmap_vpr.calibration import calibrate, calibrate_naive
from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.errors import DatabaseMismatchError, FmapVprError
from fmap_vpr.mask import FeatureMask
from fmap_vpr.pipeline import PlaceRecognizer, calibrate_against_database, matching_database
from fmap_vpr.pooling import Pooling, pool, pool_tensor
from fmap_vpr.runtime import compiled_model_key


def naive_grid(fmap: np.ndarray, g: int, op: str, p: float = 3.0) -> list[float]:
    """Region (i, j) of a g x g grid: rows floor(iH/g)..ceil((i+1)H/g), in Python loops."""
    h, w = fmap.shape
    out = []
    for i in range(g):
        for j in range(g):
            r0, r1 = (i * h) // g, -((-(i + 1) * h) // g)
            c0, c1 = (j * w) // g, -((-(j + 1) * w) // g)
            vals = [float(fmap[r, c]) for r in range(r0, r1) for c in range(c0, c1)]
            if op == 'max':
                out.append(max(vals))
            else:
                vals = [max(v, 1e-6) ** p for v in vals]
                out.append((sum(vals) / len(vals)) ** (1 / p))
    return out


def test_names_parse_and_round_trip():
    assert Pooling.parse(None) == Pooling.parse('') == Pooling.parse('pool5') == Pooling()
    ref = Pooling()
    assert ref.is_reference and ref.values == 5 and ref.name == 'pool5'
    spm = Pooling.parse('gem3:1,2,3,4')
    assert (spm.grids, spm.op, spm.p, spm.values) == ((1, 2, 3, 4), 'gem', 3.0, 30)
    assert Pooling.parse('GEM2.5:4').name == 'gem2.5:4' and Pooling.parse('gem:2').p == 3.0
    assert Pooling.parse('max:1,2').values == 5 and Pooling.parse('max:1,2').name == 'max:1,2'
    for name in ('pool5', 'max:1,2,3,4', 'gem3:1,2,3,4', 'gem3:4'):
        assert Pooling.parse(Pooling.parse(name).name).name == name
    for bad in ('avg:2', 'gem3', 'max:', 'max:0', 'max:2,2', 'gem0:2', 'pool6', 'max:1;2'):
        with pytest.raises(FmapVprError):
            Pooling.parse(bad)


def test_hand_computed_pyramid():
    fmap = np.arange(16, dtype=np.float32).reshape(1, 4, 4)
    # level 1: the max; level 2: the maxima of the 2x2 quadrants (row-major)
    assert pool(fmap, 'max:1,2').tolist() == [[15, 5, 7, 13, 15]]
    gem = pool(np.full((1, 3, 3), 2.0, np.float32), 'gem3:1,3')
    np.testing.assert_allclose(gem, 2.0, rtol=1e-6)  # GeM of a constant is the constant
    x = np.array([[[1.0, 3.0]]], np.float32)
    np.testing.assert_allclose(pool(x, 'gem3:1'), [[((1 + 27) / 2) ** (1 / 3)]], rtol=1e-6)


def test_reference_is_pool5_bit_for_bit():
    x = np.random.default_rng(0).normal(size=(2, 7, 9, 11)).astype(np.float32)
    for overlap in (True, False):
        np.testing.assert_array_equal(pool(x, 'pool5', overlap), pool5(x, overlap))
        np.testing.assert_array_equal(
            pool_tensor(torch.from_numpy(x), None, overlap).numpy(), pool5(x, overlap))


@settings(max_examples=40, deadline=None)
@given(h=st.integers(1, 9), w=st.integers(1, 9), grids=st.sets(st.integers(1, 5), min_size=1,
                                                                max_size=3),
       op=st.sampled_from(['max', 'gem']), seed=st.integers(0, 2**31 - 1))
def test_numpy_and_torch_match_naive_loops(h, w, grids, op, seed):
    grids = sorted(grids)
    name = f'{op if op == "max" else "gem3"}:{",".join(map(str, grids))}'
    x = np.random.default_rng(seed).normal(size=(3, h, w)).astype(np.float32)
    want = np.array([sum((naive_grid(x[c], g, op) for g in grids), []) for c in range(3)])
    got = pool(x, name)
    assert got.shape == (3, Pooling.parse(name).values) and got.dtype == np.float32
    torch_got = pool_tensor(torch.from_numpy(x)[None], name)[0].numpy()
    if op == 'max':
        np.testing.assert_array_equal(got, want.astype(np.float32))
        np.testing.assert_array_equal(torch_got, got)
    else:
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(torch_got, got, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(pool(torch.from_numpy(x), name), torch_got)


def test_flatten_any_number_of_values():
    pooled = np.arange(3 * 30, dtype=np.float32).reshape(3, 30)
    assert flatten_descriptors(pooled, [0, 2], 30).tolist() == \
        list(range(30)) + list(range(60, 90))
    with pytest.raises(ValueError):
        flatten_descriptors(pooled)  # the paper's 5 values are expected by default
    assert flatten_descriptors(pooled, None, None).shape == (90,)


def test_calibration_per_map_with_30_values_matches_the_naive_form():
    rng = np.random.default_rng(4)
    q, r, n = (rng.random((6, 12, 30)) for _ in range(3))
    q[:, :3] += 2.0  # maps 0..2 change with "appearance"
    for stop_rule in ('reference', 'local_max'):
        fast = calibrate(q, r, n, 0.5, delta_mode='relative', stop_rule=stop_rule)
        slow = calibrate_naive(q, r, n, 0.5, delta_mode='relative', stop_rule=stop_rule)
        np.testing.assert_array_equal(fast.removed, slow.removed)
        assert fast.kept.tolist() == slow.kept.tolist()
    assert not set(fast.kept) & {0, 1, 2}
    with pytest.raises(FmapVprError, match='negative'):
        calibrate(q, r, n[..., :5])


def _db(values=30, pooling='gem3:1,2,3,4', n=40, c=10, seed=0):
    rng = np.random.default_rng(seed)
    meta = {'backbone': 'efficientnet_lite0', 'layer': '_blocks.9._act1', 'num_maps': c}
    if pooling is not None:
        meta['pooling'] = pooling
    return ReferenceDatabase(rng.random((n, c, values)).astype(np.float32), meta)


def test_database_records_and_checks_the_pooling(tmp_path):
    db = _db()
    assert (db.values, db.pooling) == (30, 'gem3:1,2,3,4')
    db.save(tmp_path / 'db.npz')
    back = ReferenceDatabase.load(tmp_path / 'db.npz')
    assert (back.values, back.pooling) == (30, 'gem3:1,2,3,4')
    np.testing.assert_array_equal(back.descriptors, db.descriptors)
    assert _db(5, None).pooling == 'pool5'  # written before poolings were recorded
    with pytest.raises(FmapVprError, match=r'\(N, C, 5\)'):
        _db(30, None)
    with pytest.raises(FmapVprError, match='30'):
        _db(5, 'gem3:1,2,3,4')
    meta = dict(db.metadata)
    db.check_extractor(meta)
    for other in ('pool5', 'max:1,2,3,4', None):
        with pytest.raises(DatabaseMismatchError, match='pooling'):
            db.check_extractor(dict(meta, pooling=other))


def test_mask_records_the_pooling_and_is_refused_on_another(tmp_path):
    db = _db()
    q = db.descriptors[:12] + np.float32(0.01)
    mask = calibrate_against_database(q, np.arange(12), db, delta=1.0, delta_mode='relative',
                                      exclusion=5)
    assert mask.pooling == 'gem3:1,2,3,4'
    mask.save(tmp_path / 'mask.yaml')
    back = FeatureMask.load(tmp_path / 'mask.yaml')
    assert back.pooling == 'gem3:1,2,3,4' and back.fingerprint == mask.fingerprint
    plain = FeatureMask(mask.backbone, mask.layer, mask.num_maps, mask.kept)
    assert plain.pooling == 'pool5' and plain.fingerprint != mask.fingerprint
    # pool5's fingerprint is what it was before poolings were recorded
    text = f'{plain.label}:{plain.num_maps}:' + ','.join(str(int(i)) for i in plain.kept)
    import hashlib
    assert plain.fingerprint == hashlib.sha256(text.encode()).hexdigest()[:16]
    data = back.to_dict()
    del data['pooling']  # a file written before poolings were recorded
    (tmp_path / 'old.yaml').write_text(__import__('yaml').safe_dump(data))
    assert FeatureMask.load(tmp_path / 'old.yaml').pooling == 'pool5'
    assert matching_database(db, back) is db
    with pytest.raises(DatabaseMismatchError, match='pool5 pooling'):
        matching_database(db, plain)
    # the same references described with the paper's pooling: same fingerprint, refused
    pool5_db = _db(5, 'pool5')
    pool5_db.metadata['fingerprint'] = db.fingerprint
    with pytest.raises(DatabaseMismatchError, match='gem3:1,2,3,4 pooling'):
        matching_database(pool5_db, back)
    with pytest.raises(FmapVprError, match='calibrated on gem3'):
        back.check_compatible(back.backbone, back.layer, back.num_maps, 'pool5')


def test_recognizer_matches_with_any_values_per_map():
    db = _db(n=30, c=8)
    rec = PlaceRecognizer(db, window=5)
    for i in (3, 17, 29):
        best, _ = rec.match(db.descriptors[i] * np.float32(1.01))
        assert best == i
    with pytest.raises(FmapVprError, match=r'\(8, 30\)'):
        rec.match(np.zeros((8, 5), np.float32))


def test_compiled_model_key_names_the_pooling():
    from fmap_vpr.backbones import get_spec
    norm = get_spec('efficientnet_lite0').normalisation
    keys = [compiled_model_key('efficientnet_lite0', '_blocks.9._act1', True, (224, 224), 'w',
                               norm, pooling=p) for p in ('pool5', 'gem3:1,2,3,4')]
    assert keys[0]['pooling'] == 'pool5' and keys[0] != keys[1]
