"""The nodes' state objects and the calibration methods' entry points, without rclpy."""

import os
import subprocess
import sys
import time

import numpy as np
import pytest

from fmap_vpr.autotune import choose_calibration
from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.errors import FmapVprError
from fmap_vpr.feml import calibrate_early
from fmap_vpr.methods import (
    METHODS,
    CalibrationPairs,
    MethodSettings,
    calibrate,
)
from fmap_vpr.pipeline import calibrate_against_database
from fmap_vpr.ros.collection import (
    CalibrationCollection,
    CollectionSettings,
    CollectionState,
    References,
    true_reference_by_index,
)
from fmap_vpr.ros.recognizers import BoundedCache, MaskRequest, RecognizerSlots, prune_files
from fmap_vpr.triplets import STREAM_TRUE_REFERENCE_MODES, TRUE_REFERENCE_MODES


def _db(n=30, maps=12, layers=('a', 'b'), seed=0):
    rng = np.random.default_rng(seed)
    first, *others = layers
    meta = {'backbone': 'mobilenet_v2', 'layer': first, 'num_maps': maps}
    return ReferenceDatabase(rng.random((n, maps, 5), dtype=np.float32), meta,
                             other_layers={k: rng.random((n, maps + 4, 5), dtype=np.float32)
                                           for k in others})


def _noisy(db, layer, rows, seed=1):
    rng = np.random.default_rng(seed)
    view = db.for_layer(layer)
    return view.descriptors[rows] + 0.05 * rng.random(view.descriptors[rows].shape)


def test_state_modules_need_no_rclpy():
    code = ('import sys; import fmap_vpr.ros.collection, fmap_vpr.ros.recognizers, '
            'fmap_vpr.methods; print("rclpy" in sys.modules)')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         env=dict(os.environ), check=True).stdout
    assert out.strip() == 'False'


def test_one_definition_of_the_true_reference_modes():
    from fmap_vpr.ros.node_parameters import TRUE_REFERENCE_CHOICES
    assert set(STREAM_TRUE_REFERENCE_MODES) < set(TRUE_REFERENCE_MODES)
    assert TRUE_REFERENCE_CHOICES == ('auto', 'index', 'position')


# ----------------------------------------------------------------------- methods
def test_each_method_entry_equals_its_primitive():
    db = _db()
    rows = np.arange(0, 30, 3)
    queries = {k: _noisy(db, k, rows) for k in db.layers}
    pairs = CalibrationPairs(queries, rows, stamps=list(rows * 0.1))
    negatives = dict(seed=2, exclusion=3)
    paper = calibrate(pairs, db, MethodSettings('paper', delta=0.5, delta_mode='relative',
                                                **negatives)).mask
    want = calibrate_against_database(queries['a'], rows, db, delta=0.5,
                                      delta_mode='relative', **negatives)
    assert paper.kept.tolist() == want.kept.tolist()
    assert paper.pair_stamps == list(rows * 0.1)

    auto = calibrate(pairs, db, MethodSettings('auto', window=2, layers=('a', 'b'),
                                               **negatives))
    truth = np.zeros((10, 30), dtype=bool)
    truth[np.arange(10), rows] = True
    want_auto = choose_calibration(queries, db, rows, truth, 2, **negatives)
    assert auto.mask.kept.tolist() == want_auto.mask.kept.tolist()
    assert auto.why == f'self-tuning chose {want_auto.why}'
    assert auto.mask.database_fingerprint == db.fingerprint

    feml = calibrate(pairs, db, MethodSettings('feml', layers=('a', 'b'), **negatives))
    want_feml = calibrate_early(queries['a'], rows, db, 'b', **negatives)
    assert feml.mask.kept.tolist() == want_feml.kept.tolist()
    assert feml.mask.extraction_layer == 'b'


def test_method_settings_and_pairs_refuse_what_cannot_work():
    with pytest.raises(FmapVprError, match='method must be one of paper, auto, feml'):
        MethodSettings('fast')
    with pytest.raises(FmapVprError, match='layer a: 3 calibration descriptors for 4'):
        CalibrationPairs({'a': np.zeros((3, 12, 5))}, np.arange(4))
    with pytest.raises(FmapVprError, match=r'\[filter, extraction\]'):
        calibrate(CalibrationPairs({'a': np.zeros((4, 12, 5))}, np.arange(4)), _db(),
                  MethodSettings('feml', layers=('a',)))
    assert METHODS == ('paper', 'auto', 'feml')


# ----------------------------------------------------------------------- collection
def _collection(num_pairs=3, tolerance=2.0, stride=1, skip=0):
    db = _db(layers=('a',))
    return CalibrationCollection(CollectionSettings(num_pairs, stride, skip, tolerance),
                                 References(db, by_index=True)), db


def _collect(c, db, frames, t0=0.0):
    """Feed frames with route poses x = frame index; return the pairs once complete."""
    out = None
    for k, i in enumerate(frames):
        stamp = t0 + k
        assert c.add_position(stamp, np.array([float(i), 0.0, 0.0])) == []
        for pair in c.add_image(stamp, f'image {i}', now=time.monotonic()):
            index, distance = c.references.nearest(pair.position)
            out = c.add_pair(c.generation, {'a': db.descriptors[index]}, index,
                             pair.position, pair.stamp, time.monotonic()) or out
    return out


def test_a_new_collection_forgets_every_pair_of_the_last():
    """~/recalibrate after a full collection: pairs, positions and stamps start empty."""
    c, db = _collection()
    c.start(time.monotonic())
    first = _collect(c, db, [1, 2, 3])
    assert c.state is CollectionState.CALIBRATING and first.truth.shape == (3, 30)
    assert c.calibrated(c.generation) and c.counts.calibrations == 1
    c.start(time.monotonic())
    assert (c.pooled, c.true_indices, c.positions, c.stamps) == ([], [], [], [])
    second = _collect(c, db, [10, 11, 12], t0=100.0)
    assert second.truth.shape == (3, 30) and second.true_indices.tolist() == [10, 11, 12]
    # within pair_tolerance 2 frames of each true reference
    assert second.truth.sum(axis=1).tolist() == [5, 5, 5]
    assert list(second.stamps) == [100.0, 101.0, 102.0]


def test_work_of_an_abandoned_collection_is_ignored():
    c, db = _collection(num_pairs=2)
    c.start(time.monotonic())
    old = c.generation
    c.start(time.monotonic())
    assert c.add_pair(old, {'a': db.descriptors[0]}, 0, np.zeros(3), 0.0, 0.0) is None
    c.stop()
    assert not c.calibrated(old) and c.counts.calibrations == 0
    c.failed(old, 'late')
    assert c.state is CollectionState.COLLECTING and c.last_error == 'late'


def test_selection_skips_strides_and_duplicates():
    c, _ = _collection(stride=2, skip=1)
    c.start(0.0)
    selected = [c.add_image(s, None, 0.0) for s in (0.0, 1.0, 1.0, 2.0, 3.0, 4.0)]
    assert c.selected == 2 and c.counts.duplicate_frames == 1 and c.frame_count == 5
    assert c.counts.images_in == 6 and all(p == [] for p in selected)  # no positions yet
    assert c.sync.pending == 2


def test_stall_reasons_name_the_cause():
    c, _ = _collection()
    c.start(0.0)
    assert c.stall_reason(5.0, '/image', '/position', 'x') == ''
    assert c.stall_reason(20.0, '/image', '/position', 'x') == \
        'no pair for 20.0 s: no images on /image'
    c.add_image(1.0, None, 19.0)  # the first frame after skipping restarts the stall clock
    assert c.stall_reason(25.0, '/image', '/position', 'x') == ''
    assert c.stall_reason(30.0, '/image', '/position', 'x') == \
        'no pair for 11.0 s: no positions (x) on /position'
    assert c.beyond_tolerance(7.5) and not c.beyond_tolerance(1.0)
    c.add_position(0.5, np.zeros(3))
    assert '1 frames have no reference within pair_tolerance 2 frames (nearest 7.5 frames)' \
        in c.stall_reason(30.0, '/image', '/position', 'x')
    c.counts.dropped_frames = 4
    assert '4 selected frames dropped: describing them lags behind the camera' \
        in c.stall_reason(30.0, '/image', '/position', 'x')


def test_true_reference_mode():
    db = _db(layers=('a',))  # no positions
    assert true_reference_by_index('auto', True, db)
    assert not true_reference_by_index('auto', False, db)
    with pytest.raises(FmapVprError, match='has no positions'):
        true_reference_by_index('position', True, db)
    with pytest.raises(FmapVprError, match='needs a pose position_source'):
        true_reference_by_index('index', False, db)
    with pytest.raises(FmapVprError, match='true_reference must be auto or one of'):
        true_reference_by_index('ground_truth', True, db)


# ----------------------------------------------------------------------- recognizers
class _Prepared:
    def __init__(self, request):
        self.request = request
        self.mask = request.mask


def test_slots_keep_the_newest_request_and_refuse_offers_after_close():
    slots = RecognizerSlots()
    all_maps = MaskRequest('all maps', None)
    slots.set_active(_Prepared(all_maps))
    assert slots.requested is all_maps
    new = MaskRequest('topic', object())
    slots.request(new)
    assert slots.requested is new  # a live change now prepares this one, not the active
    slots.refused(new)  # it did not fit: the one in use is the newest again
    assert slots.requested is all_maps
    slots.request(new)
    assert slots.offer(_Prepared(new)) and slots.take().request is new
    assert slots.active.request is new and slots.pending is None
    slots.close()
    assert not slots.offer(_Prepared(all_maps))
    assert (slots.active, slots.pending, slots.requested) == (None, None, None)


def test_slots_drop_all_maps_when_waiting_for_a_mask():
    slots = RecognizerSlots()
    slots.set_active(_Prepared(MaskRequest('all maps', None)))
    slots.drop_all_maps()
    assert slots.active is None and slots.requested is None


def test_bounded_cache_keeps_the_last_used(tmp_path):
    cache = BoundedCache(2)
    made = []
    for key in ('a', 'b', 'a', 'c', 'a', 'b'):
        cache.get(key, lambda key=key: made.append(key) or key.upper())
    assert made == ['a', 'b', 'c', 'b'] and len(cache) == 2
    for i in range(5):
        path = tmp_path / f'feml-{i}.npz'
        path.write_bytes(b'x')
        os.utime(path, (1000 + i, 1000 + i))
    (tmp_path / 'other.npz').write_bytes(b'y')
    deleted = prune_files(tmp_path, 'feml-*.npz', 2)
    assert sorted(p.name for p in deleted) == ['feml-0.npz', 'feml-1.npz', 'feml-2.npz']
    assert sorted(p.name for p in tmp_path.iterdir()) == ['feml-3.npz', 'feml-4.npz',
                                                         'other.npz']
