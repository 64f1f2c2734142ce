"""The nodes' state objects and the calibration methods' entry points, without rclpy."""

import os
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest

from fmap_vpr.autotune import choose_calibration
from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.describe import database_from_images
from fmap_vpr.errors import DatabaseMismatchError, FmapVprError
from fmap_vpr.feml import calibrate_early
from fmap_vpr.mapping import MapFrameRule
from fmap_vpr.mask import FeatureMask
from fmap_vpr.methods import (
    METHODS,
    CalibrationPairs,
    MethodResult,
    MethodSettings,
    calibrate,
)
from fmap_vpr.pipeline import PlaceRecognizer, calibrate_against_database
from fmap_vpr.positions import PositionFrame
from fmap_vpr.ros.collection import (
    CalibrationCollection,
    CollectionSettings,
    CollectionState,
    References,
    true_reference_by_index,
)
from fmap_vpr.ros.recognizers import (
    BoundedCache,
    FemlReferences,
    MaskRequest,
    RecognizerSlots,
    prune_files,
)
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
            'fmap_vpr.mapping, fmap_vpr.methods; print("rclpy" in sys.modules)')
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


def test_a_finished_calibration_reports_the_counters_at_its_end():
    c, db = _collection(num_pairs=2)
    c.start(0.0)
    c.reject_position('pose in frame odom')
    c.reject_image('truncated JPEG')
    assert c.beyond_tolerance(5.0)
    pairs = _collect(c, db, [4, 5])
    mask = FeatureMask('mobilenet_v2', 'a', 12, [0, 3, 7])
    done = c.finish(c.generation, MethodResult(mask, 'self-tuning chose a'), len(pairs))
    assert c.state is CollectionState.DONE and c.counts.calibrations == 1
    assert done.mask is mask and done.number == 1 and done.pairs == 2
    c.reject_position('later')  # after the end: the report keeps the counts it ended with
    assert done.summary(', written to mask.yaml') == (
        'calibrated mobilenet_v2/a: 3/12 maps kept from 2 pairs (self-tuning chose a), '
        'written to mask.yaml; rejected: 1 pairs beyond pair_tolerance, 0 frames in position '
        'gaps > 1 s, 0 frames before the first position, 1 positions (pose in frame odom), '
        '1 images')
    plain = c.finish(c.generation, MethodResult(mask), 2)  # a second calibration, no words
    assert plain.number == 2 and plain.summary().startswith(
        'calibrated mobilenet_v2/a: 3/12 maps kept from 2 pairs; rejected: ')
    c.start(1.0)
    abandoned = c.generation
    c.start(2.0)
    assert c.finish(abandoned, MethodResult(mask), 2) is None
    assert c.counts.calibrations == 2 and c.state is CollectionState.COLLECTING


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


# ----------------------------------------------------------------------- Filter Early, Match Late
class _BandDescriber:
    """A network stand-in without torch: map k of an image is (k + 1) x its five row bands'
    mean; the zeroed maps give 0 (as the zeroed network's later layer would differ)."""

    backbone = 'mobilenet_v2'
    num_maps = 6
    batch_size = 4

    def __init__(self, layer, zeroed=None):
        self._layer, self.zeroed = layer, zeroed

    @property
    def layer(self):
        return self._layer

    def describe(self, images):
        out = []
        for img in images:
            bands = np.array([b.mean() for b in np.array_split(img, 5, axis=0)])
            maps = np.arange(1, self.num_maps + 1, dtype=np.float32)[:, None] * bands
            if self.zeroed:
                maps[self.zeroed[1]] = 0.0
            out.append(maps)
        return np.stack(out).astype(np.float32)

    def describe_layers(self, images, layers):
        return {self.layer: self.describe(images)}

    def metadata(self):
        meta = {'backbone': self.backbone, 'layer': self.layer, 'num_maps': self.num_maps}
        if self.zeroed:
            meta['zeroed'] = {'layer': self.zeroed[0], 'maps': list(self.zeroed[1])}
        return meta


@pytest.fixture
def feml_refs(tmp_path):
    """A DB of an image folder at layer 'late', and a FEML mask: 'early' maps 1 and 3 zeroed."""
    folder = tmp_path / 'images'
    folder.mkdir()
    rng = np.random.default_rng(3)
    for i in range(8):
        cv2.imwrite(str(folder / f'{i:02d}.png'), rng.integers(0, 255, (20, 16, 3), np.uint8))
    db = database_from_images(_BandDescriber('late'), folder, progress=False)
    mask = FeatureMask('mobilenet_v2', 'early', 4, [0, 2], extraction_layer='late',
                       database_fingerprint=db.fingerprint)
    templates = []

    def describer(template):
        templates.append(template)
        zeroed = template.metadata['zeroed']
        return _BandDescriber(template.layer, (zeroed['layer'], zeroed['maps']))

    def references(**kwargs):
        return FemlReferences(db, describer, folder=tmp_path / 'cache', **kwargs)

    (tmp_path / 'cache').mkdir()
    return db, mask, folder, templates, references


def test_feml_references_are_needed_only_for_a_mask_the_db_cannot_serve(feml_refs):
    db, mask, _, _, references = feml_refs
    refs = references()
    assert refs.needed(mask)
    assert not refs.needed(FeatureMask('mobilenet_v2', 'late', 6, [0, 1]))  # a plain mask
    assert not references(redescribe=False).needed(mask)
    other = FeatureMask('mobilenet_v2', 'early', 4, [0, 2], extraction_layer='late',
                        database_fingerprint='0123456789abcdef')
    assert not refs.needed(other)  # another DB's mask: refused at once, nothing described
    served = FemlReferences(refs.database(mask), refs.describer)
    assert not served.needed(mask)  # references described with these maps zeroed already


def test_feml_references_are_described_once_and_cached(feml_refs):
    db, mask, folder, templates, references = feml_refs
    logs, warnings, progress = [], [], []
    refs = references(log=logs.append, warn=warnings.append, progress=progress.append,
                      memory=BoundedCache(1), max_files=2)
    recognizer = refs.recognizer(mask, lambda d: PlaceRecognizer(d, 2, mask=mask))
    # described by the network with the maps the mask does not keep zeroed, at 'late'
    assert len(templates) == 1 and templates[0].layer == 'late'
    assert templates[0].metadata['zeroed'] == {'layer': 'early', 'maps': [1, 3]}
    assert recognizer.zeroed == ('early', [1, 3])
    want = _BandDescriber('late', ('early', [1, 3])).describe(
        [cv2.cvtColor(cv2.imread(str(folder / f'{i:02d}.png')), cv2.COLOR_BGR2RGB)
         for i in range(8)])
    np.testing.assert_allclose(recognizer.db.descriptors, want, rtol=1e-6)
    assert recognizer.db.fingerprint == db.fingerprint  # the same references
    cached = refs.folder / f'feml-{db.fingerprint}-{mask.fingerprint}.npz'
    assert cached.is_file()
    assert progress == ['describing 8 references with 2 maps of early zeroed (mask '
                        'mobilenet_v2/early->late)']
    assert any(line.endswith(f'cached as {cached}') for line in logs) and warnings == []
    # kept in memory: not described again
    assert refs.database(mask) is recognizer.db and len(templates) == 1
    # another node (a restart) reads the file
    again = references(log=logs.append)
    np.testing.assert_array_equal(again.database(mask).descriptors, want)
    assert len(templates) == 1 and logs[-1] == f'Filter Early, Match Late references from {cached}'
    # a damaged file is described again, with a warning
    cached.write_bytes(b'not a database')
    damaged = references(warn=warnings.append)
    np.testing.assert_array_equal(damaged.database(mask).descriptors, want)
    assert len(templates) == 2 and warnings[0].startswith(f'ignoring cached {cached}')
    # at most max_files cache files (the oldest go); memory keeps the last one
    for kept in ([0, 1], [0, 3], [1, 2]):
        refs.database(FeatureMask('mobilenet_v2', 'early', 4, kept, extraction_layer='late'))
    assert len(list(refs.folder.glob('feml-*.npz'))) == 2 and len(refs.memory) == 1


def test_feml_references_refuse_what_they_cannot_describe(feml_refs):
    db, mask, _, templates, references = feml_refs

    def make(d):
        return PlaceRecognizer(d, 2, mask=mask)

    with pytest.raises(DatabaseMismatchError, match='describe them with this mask'):
        references(redescribe=False).recognizer(mask, make)
    plain = FeatureMask('efficientnet_lite0', 'late', 6, [0, 1])  # not this DB's network
    with pytest.raises(DatabaseMismatchError, match="is for backbone 'efficientnet_lite0'"):
        references().recognizer(plain, lambda d: PlaceRecognizer(d, 2, mask=plain))
    no_source = FemlReferences(ReferenceDatabase(db.descriptors, dict(
        db.metadata, source=None)), references().describer, folder=references().folder)
    with pytest.raises(FmapVprError, match='records no source'):
        no_source.recognizer(mask, make)
    assert [t.layer for t in templates] == ['late']  # only the last one tried to describe
    served = references().recognizer(None, lambda d: PlaceRecognizer(d, 2))
    assert served.db is db and len(templates) == 1  # all maps: the DB as it is


# ----------------------------------------------------------------------- the map's frame
def _map(frame=None):
    """A stored map: with positions in ``frame``, or (None) without positions."""
    positions = None if frame is None else np.zeros((3, 3))
    return ReferenceDatabase(np.ones((3, 4, 5), np.float32),
                             {'backbone': 'mobilenet_v2', 'layer': 'a', 'num_maps': 4},
                             positions=positions,
                             position_frame=frame or PositionFrame.route())


def test_the_map_frame_before_the_first_position():
    brisbane = PositionFrame.enu(-27.5, 153.0, 0.0)
    assert MapFrameRule('none', [-27.5, 153.0]).known(_map(brisbane)) is None
    for source in ('navsat', 'pose', 'odometry'):
        assert MapFrameRule(source).known(None) is None  # a new map: the first position's
    # an origin given: ENU there (altitude 0 unless given), also for a map without positions
    assert MapFrameRule('navsat', [-27.5, 153.0]).known(None) == brisbane
    assert MapFrameRule('navsat', [-27.5, 153.0, 12.0]).known(_map()) == \
        PositionFrame.enu(-27.5, 153.0, 12.0)
    assert MapFrameRule('navsat', [-27.5, 153.0]).known(_map(brisbane)) == brisbane
    # continued: the map's frame
    assert MapFrameRule('pose').known(_map(PositionFrame.metric('odom'))) == \
        PositionFrame.metric('odom')
    assert MapFrameRule('navsat').known(_map(brisbane)) == brisbane
    with pytest.raises(FmapVprError, match='map m.npz is in the ENU.*share one frame'):
        MapFrameRule('navsat', [-27.0, 153.0], 'm.npz').known(_map(brisbane))
    with pytest.raises(FmapVprError, match='output_db m.npz has no positions, position_source '
                                           'is pose: the sessions of one map share one kind'):
        MapFrameRule('pose', None, 'm.npz').known(_map())
    with pytest.raises(FmapVprError, match='the map m.npz is in the .*GPS fixes cannot be'):
        MapFrameRule('navsat', None, 'm.npz').known(_map(PositionFrame.metric('map')))


def test_a_new_map_takes_the_frame_of_its_first_position():
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import NavSatFix

    from fmap_vpr.position_messages import PositionMessageError
    fix = NavSatFix(latitude=-27.5, longitude=153.0, altitude=float('nan'))
    fix.status.status = 0
    navsat = MapFrameRule('navsat')
    assert navsat.first(fix) == PositionFrame.enu(-27.5, 153.0, 0.0)  # altitude unknown
    fix.altitude = 30.0
    assert navsat.first(fix) == PositionFrame.enu(-27.5, 153.0, 30.0)
    fix.status.status = -1
    with pytest.raises(PositionMessageError, match='without a fix'):
        navsat.first(fix)
    pose = PoseStamped()
    for frame_id, want in (('odom', PositionFrame.metric('odom')),
                           ('route', PositionFrame.route()), ('', PositionFrame.route())):
        pose.header.frame_id = frame_id
        assert MapFrameRule('pose').first(pose) == want
