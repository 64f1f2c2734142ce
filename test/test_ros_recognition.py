"""recognition_node on a robot: live parameters, lifecycle, namespaces, masks, sequences.

In-process with real Gardens Point images (fixtures in conftest.py); each expectation is
computed offline with the core library.
"""

import os
import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseArray
from lifecycle_msgs.srv import ChangeState, GetState
from rcl_interfaces.srv import SetParameters
from rclpy.executors import SingleThreadedExecutor
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import Image, PointCloud2

from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.decisions import DecisionSettings
from fmap_vpr.describe import database_from_images
from fmap_vpr.extractor import FeatureExtractor
from fmap_vpr.images import list_images, read_image
from fmap_vpr.mask import FeatureMask
from fmap_vpr.pipeline import PlaceRecognizer
from fmap_vpr.ros.images import rgb_to_image
from fmap_vpr.ros.mask_msg import mask_to_msg, msg_to_mask
from fmap_vpr.ros.place_match import decode_place_match, place_match_points
from fmap_vpr.ros.recognition_node import ManagedRecognitionNode, RecognitionNode
from fmap_vpr.sequence import SequenceParams

from node_testing import (
    Collector,
    executor_with,
    header,
    recognition_client,
    spin_until,
    wait_for,
)

# In-process ROS graphs, node processes or real data: not in the fast tier.
pytestmark = pytest.mark.slow

LAYER = 'features.11.conv.0'
#: The single-frame rule at a fixed threshold, for the tests of matching (not of the
#: decision rule, test_acceptance.py), so that PlaceRecognizer.recognise is the expectation.
SINGLE = dict(sequence_length=0, threshold=0.1)


def _params(**kwargs):
    return [Parameter(k, value=v) for k, v in kwargs.items()]


def _publish_and_get(ex, pub, matches, image, stamp, what='place_match'):
    n = len(matches.messages)
    pub.publish(rgb_to_image(image, header(stamp)))
    return wait_for(ex, matches.future(n + 1), what=what)


def _same(got, want):
    assert [c.reference_index for c in got] == [c.reference_index for c in want]
    for g, w in zip(got, want):
        assert g.quality == pytest.approx(w.quality, rel=1e-4, abs=1e-6)
        assert g.accepted == w.accepted


def test_live_parameters_change_matching_and_bad_values_are_refused(context, databases, night,
                                                                    night_pooled):
    db = ReferenceDatabase.load(databases['map'])
    node = RecognitionNode(context=context, parameter_overrides=_params(
        reference_db=str(databases['map']), threshold=0.0, position_sigma=30, window=5,
        sequence_length=0))
    assert node.params['position_sigma'] == 30.0  # an int for a double is accepted
    client = Node('client', context=context)
    pub = client.create_publisher(Image, 'image', qos_profile_sensor_data)
    matches = Collector()
    client.create_subscription(PointCloud2, 'place_match', matches, 10)
    service = client.create_client(SetParameters, '/recognition_node/set_parameters')
    with executor_with(context, node, client) as ex:
        spin_until(ex, lambda: pub.get_subscription_count() > 0, what='discovery')
        got = decode_place_match(_publish_and_get(ex, pub, matches, night[12], 1.0))
        _same(got, PlaceRecognizer(db, 5, top_k=5, threshold=0.0).recognise(night_pooled[12]))
        # distinct places of 80 m of references 2.06 m apart: more than distinct_m (20 m,
        # 10 rows) apart, so at most 4
        assert len(got) == 4
        # ros2 param set: through the service, like the CLI
        assert service.wait_for_service(timeout_sec=10)
        request = SetParameters.Request(parameters=[
            Parameter('top_k', value=2).to_parameter_msg(),
            Parameter('threshold', value=1).to_parameter_msg(),  # int for a double
            Parameter('window', value=2).to_parameter_msg()])
        results = wait_for(ex, service.call_async(request), what='set_parameters').results
        assert [r.successful for r in results] == [True, True, True], results
        assert node.params['threshold'] == 1.0
        spin_until(ex, lambda: node.prepared, what='the matcher with the new window')
        got = decode_place_match(_publish_and_get(ex, pub, matches, night[12], 2.0))
        assert node.recognizer.window == 2 and node.counts()['masks_received'] == 0
        _same(got, PlaceRecognizer(db, 2, top_k=2, threshold=1.0).recognise(night_pooled[12]))
        # distinct places: the second is never surer than the best (quality >= 1)
        assert len(got) == 2 and got[0].accepted and got[1].quality >= 1.0
        # refused, each with its reason; nothing changes
        for name, value, reason in (('threshold', -0.5, 'out of range'),
                                    ('top_k', 0, 'out of range'),
                                    ('threshold', 'high', 'must be a float'),
                                    ('reference_db', '/elsewhere.npz', 'read-only'),
                                    ('sequence_length', 5, 'read-only'),
                                    ('position_sigma', 0.0, 'must be > 0')):
            (result,) = node.set_parameters([Parameter(name, value=value)])
            assert not result.successful and reason in result.reason, (name, result.reason)
        assert (node.params['threshold'], node.params['top_k']) == (1.0, 2)


def _lifecycle(ex, client, node_name, label):
    change = client.create_client(ChangeState, f'/{node_name}/change_state')
    assert change.wait_for_service(timeout_sec=10)
    request = ChangeState.Request()
    request.transition.label = label  # by label: rclpy 7.1 raises on an invalid id
    ok = wait_for(ex, change.call_async(request), timeout=120, what=label).success
    get = client.create_client(GetState, f'/{node_name}/get_state')
    state = wait_for(ex, get.call_async(GetState.Request()), what='state').current_state.label
    client.destroy_client(change)
    client.destroy_client(get)
    return ok, state


@pytest.mark.parametrize('executor_type', [SingleThreadedExecutor, EventsExecutor],
                         ids=['single_threaded', 'events'])
def test_managed_node_transitions(executor_type, context, databases, night, tmp_path):
    # Both executors a node process may spin with (parameter executor): the lifecycle
    # services, and subscriptions destroyed and made again by deactivate / activate.
    node = ManagedRecognitionNode(context=context, parameter_overrides=_params(
        reference_db=str(databases['route'])))
    bad = ManagedRecognitionNode('bad_node', context=context, parameter_overrides=_params(
        reference_db=str(tmp_path / 'missing.npz')))
    client = Node('client', context=context)
    pub = client.create_publisher(Image, 'image', qos_profile_sensor_data)
    matches = Collector()
    client.create_subscription(PointCloud2, 'place_match', matches, 10)
    with executor_with(context, node, bad, client, executor_type=executor_type) as ex:
        assert _lifecycle(ex, client, 'bad_node', 'configure') == (False, 'unconfigured')
        assert _lifecycle(ex, client, 'recognition_node', 'configure') == (True, 'inactive')
        assert len(node.db) == 40 and node._image_sub is None  # inactive: not subscribed
        assert _lifecycle(ex, client, 'recognition_node', 'activate') == (True, 'active')
        spin_until(ex, lambda: pub.get_subscription_count() >= 1, what='subscription')
        first = _publish_and_get(ex, pub, matches, night[3], 3.0)
        assert decode_place_match(first)
        assert _lifecycle(ex, client, 'recognition_node', 'deactivate') == (True, 'inactive')
        assert node._image_sub is None and not node._match_pub.is_activated
        assert _lifecycle(ex, client, 'recognition_node', 'activate') == (True, 'active')
        spin_until(ex, lambda: pub.get_subscription_count() >= 1, what='subscription')
        again = _publish_and_get(ex, pub, matches, night[3], 4.0)
        assert decode_place_match(again) == decode_place_match(first)
        assert _lifecycle(ex, client, 'recognition_node', 'deactivate') == (True, 'inactive')
        assert _lifecycle(ex, client, 'recognition_node', 'cleanup') == (True, 'unconfigured')
        assert node.counts()['processed'] == 2
        assert _lifecycle(ex, client, 'recognition_node', 'configure') == (True, 'inactive')
        # an invalid transition (cleanup while active would be; activate twice here) fails
        assert _lifecycle(ex, client, 'recognition_node', 'activate') == (True, 'active')
        assert _lifecycle(ex, client, 'recognition_node', 'activate') == (False, 'active')


def test_two_cameras_in_one_process(context, databases, night, night_pooled):
    nodes = [RecognitionNode(context=context, namespace=ns, parameter_overrides=_params(
        reference_db=str(databases['route']), diagnostics_period=0.2, **SINGLE))
        for ns in ('/cam1', '/cam2')]
    client = Node('client', context=context)
    pubs = {ns: client.create_publisher(Image, f'{ns}/image', qos_profile_sensor_data)
            for ns in ('/cam1', '/cam2')}
    matches = {ns: Collector() for ns in pubs}
    for ns, collector in matches.items():
        client.create_subscription(PointCloud2, f'{ns}/place_match', collector, 10)
    candidates = Collector()
    client.create_subscription(PoseArray, '/cam1/recognition_node/candidates', candidates, 10)
    diags = Collector()
    client.create_subscription(DiagnosticArray, '/diagnostics', diags, 50)
    db = ReferenceDatabase.load(databases['route'])
    offline = PlaceRecognizer(db, 20)
    with executor_with(context, *nodes, client) as ex:
        spin_until(ex, lambda: all(p.get_subscription_count() == 1 for p in pubs.values()),
                   what='discovery')
        for ns, frame, image in (('/cam1', 'cam1_optical', 4), ('/cam2', 'cam2_optical', 25)):
            pubs[ns].publish(rgb_to_image(night[image], header(10.0, frame)))
        got = {ns: decode_place_match(wait_for(ex, m.future(1), what=f'{ns} place_match'))
               for ns, m in matches.items()}
        _same(got['/cam1'], offline.recognise(night_pooled[4]))
        _same(got['/cam2'], offline.recognise(night_pooled[25]))
        poses = wait_for(ex, candidates.future(1), what='candidates').poses
        assert [p.position.x for p in poses] == [float(c.reference_index)
                                                 for c in got['/cam1']]

        def named():
            return {s.name: s.hardware_id for d in diags.messages for s in d.status}
        spin_until(ex, lambda: {'/cam1/recognition_node: place recognition',
                                '/cam2/recognition_node: place recognition'} <= set(named())
                   and {'cam1_optical', 'cam2_optical'} <= set(named().values()),
                   what='diagnostics of both cameras after their first frame')
        assert named()['/cam1/recognition_node: place recognition'] == 'cam1_optical'
        assert named()['/cam2/recognition_node: place recognition'] == 'cam2_optical'


def test_masks_for_another_database_or_layer(context, databases, night, night_pooled,
                                             extractor, gp, tmp_path):
    route = ReferenceDatabase.load(databases['route'])
    # a database of two layers: its own and conv1, described in one forward pass
    from node_testing import gardens_point_images
    refs = gardens_point_images(gp / 'day_right', range(40))
    layers = extractor.describe_layers(refs, [LAYER, 'features.7.conv.0'])
    two = ReferenceDatabase(layers[LAYER], extractor.metadata(),
                            other_layers={'features.7.conv.0': layers['features.7.conv.0']})
    two.save(tmp_path / 'two.npz')
    node = RecognitionNode(context=context, parameter_overrides=_params(
        reference_db=str(tmp_path / 'two.npz'), window=5, **SINGLE))
    client, pub, mask_pub, matches = recognition_client(context)
    foreign = FeatureMask('mobilenet_v2', LAYER, 384, np.arange(0, 384, 2),
                          database_fingerprint=route.fingerprint)
    assert route.fingerprint != two.fingerprint
    conv1 = FeatureMask('mobilenet_v2', 'features.7.conv.0', 192, np.arange(0, 192, 3),
                        database_fingerprint=two.fingerprint)
    with executor_with(context, node, client) as ex:
        spin_until(ex, lambda: pub.get_subscription_count() > 0
                   and mask_pub.get_subscription_count() > 0, what='discovery')
        mask_pub.publish(mask_to_msg(foreign))
        spin_until(ex, lambda: node.counts()['masks_rejected'] == 1, what='refusal')
        assert 'calibrated against reference database' in node._masks.last_problem
        assert node.recognizer.mask is None
        decoded = msg_to_mask(mask_to_msg(conv1))
        assert decoded.database_fingerprint == two.fingerprint
        mask_pub.publish(mask_to_msg(conv1))
        spin_until(ex, lambda: node.counts()['masks_received'] == 1, what='the conv1 mask')
        msg = _publish_and_get(ex, pub, matches, night[7], 7.0)
        assert node.recognizer.layer == 'features.7.conv.0'
        query = FeatureExtractor('mobilenet_v2', 'features.7.conv.0').describe_one(night[7])
        _same(decode_place_match(msg), PlaceRecognizer(two, 5, mask=conv1).recognise(query))
        assert set(place_match_points(msg)['mask_id']) == {int(conv1.fingerprint[:8], 16)}
        level, _, values = node.diagnostic_status()
        assert values['layer'] == 'features.7.conv.0'
        assert values['mask_fingerprint'] == conv1.fingerprint


def test_sequence_matching_in_the_node(context, databases, night, night_pooled):
    db = ReferenceDatabase.load(databases['route'])
    node = RecognitionNode(context=context, parameter_overrides=_params(
        reference_db=str(databases['route']), window=5, sequence_length=3,
        contrast_window=0, sequence_frame_period=1.0))
    # the node's default rule: the sequence, single frames while it warms up; no threshold
    # given and no calibrated one: nothing accepted
    offline = PlaceRecognizer(db, 5, sequence=SequenceParams(length=3, contrast_window=0,
                                                             frame_period=1.0),
                              decision=DecisionSettings.resolve('sequence', None))
    client = Node('client', context=context)
    pub = client.create_publisher(Image, 'image', qos_profile_sensor_data)
    matches = Collector()
    client.create_subscription(PointCloud2, 'place_match', matches, 20)
    stamps = [10, 11, 12, 13, 14, 30, 31]  # a gap of 16 periods restarts the sequence
    with executor_with(context, node, client) as ex:
        spin_until(ex, lambda: pub.get_subscription_count() > 0, what='discovery')
        for k, stamp in enumerate(stamps):
            i = 10 + k
            got = decode_place_match(_publish_and_get(ex, pub, matches, night[i], stamp))
            want = offline.recognise_frame(night_pooled[i], stamp)
            _same(got, want.candidates)
        _, _, values = node.diagnostic_status()
    assert offline.sequence.resets['gap'] == 1
    assert values['sequence_resets_gap'] == 1 and values['sequence_length'] == 3
    assert values['sequence_frames_used'] == 2  # two frames since the restart


@pytest.fixture(scope='module')
def feml(gp, tmp_path_factory):
    """A DB that records its image folder, a FEML mask for it, the zeroed references."""
    tmp_path = tmp_path_factory.mktemp('feml')
    folder = tmp_path / 'references'
    folder.mkdir()
    for i in range(40):
        shutil.copy(gp / 'day_right' / f'Image{i:03d}.jpg', folder)
    plain = FeatureExtractor('mobilenet_v2', LAYER)
    db = database_from_images(plain, folder, progress=False)
    db.save(tmp_path / 'db.npz')
    mask = FeatureMask('mobilenet_v2', 'features.7.conv.0', 192, np.arange(0, 192, 2),
                       extraction_layer=LAYER, database_fingerprint=db.fingerprint)
    zeroed = FeatureExtractor('mobilenet_v2', LAYER, zeroed=mask.zeroed_maps())
    feml_db = database_from_images(zeroed, folder, progress=False)
    return tmp_path / 'db.npz', db, mask, zeroed, feml_db


@pytest.mark.parametrize('stores_local', [False, True], ids=['plain-db', 'db-with-local'])
def test_filter_early_match_late_mask_redescribes_the_references(context, feml, night,
                                                                 tmp_path, stores_local):
    """With a database that stores local descriptors the default rerank (auto) re-ranks
    with all maps and leaves the Filter Early, Match Late mask to plain matching."""
    db_path, db, mask, zeroed, feml_db = feml
    if stores_local:
        frames = [read_image(p) for p in list_images(db_path.parent / 'references')]
        local = FeatureExtractor('mobilenet_v2', LAYER,
                                 local_layer=LAYER).describe_with_local(frames)[1]
        db_path = tmp_path / 'local.npz'
        db.with_local(local, LAYER).save(db_path)
    offline = PlaceRecognizer(ReferenceDatabase(feml_db.descriptors, feml_db.metadata), 5,
                              mask=None)
    node = RecognitionNode(context=context, parameter_overrides=_params(
        reference_db=str(db_path), window=5, **SINGLE))
    assert (node.recognizer.rerank is not None) == stores_local  # all maps
    client, pub, mask_pub, matches = recognition_client(context)
    with executor_with(context, node, client) as ex:
        spin_until(ex, lambda: pub.get_subscription_count() > 0
                   and mask_pub.get_subscription_count() > 0, what='discovery')
        mask_pub.publish(mask_to_msg(mask))
        spin_until(ex, lambda: node.counts()['masks_received'] == 1, timeout=180,
                   what='the references described with the zeroed network')
        msg = _publish_and_get(ex, pub, matches, night[9], 9.0)
        assert node.recognizer.zeroed == mask.zeroed_maps()
        assert node.recognizer.rerank is None
    _same(decode_place_match(msg), offline.recognise(zeroed.describe_one(night[9])))
    cached = list(Path(os.environ['FMAP_VPR_CACHE_DIR']).glob('feml-*.npz'))
    assert any(db.fingerprint in p.name and mask.fingerprint in p.name for p in cached)


def test_feml_mask_file_is_prepared_in_the_background(context, feml, night, tmp_path,
                                                      monkeypatch):
    """Configure returns while the references are described; diagnostics say so."""
    from fmap_vpr.bags import describe as bags_describe
    db_path, db, mask, zeroed, feml_db = feml
    mask.save(tmp_path / 'feml_mask.yaml')
    monkeypatch.setenv('FMAP_VPR_CACHE_DIR', str(tmp_path / 'cache'))
    release, started = threading.Event(), threading.Event()

    def slow_redescribe(database, extractor, progress=False):
        started.set()
        assert release.wait(60), 'the test never released the description'
        return feml_db

    monkeypatch.setattr(bags_describe, 'redescribe_database', slow_redescribe)
    node = RecognitionNode(context=context, parameter_overrides=_params(
        reference_db=str(db_path), window=5, mask_file=str(tmp_path / 'feml_mask.yaml'),
        **SINGLE))
    client, pub, mask_pub, matches = recognition_client(context)
    with executor_with(context, node, client) as ex:
        assert started.wait(30)  # the node is up while its worker describes the references
        level, message, values = node.diagnostic_status()
        assert 'preparing describing 40 references with 96 maps of features.7.conv.0 ' \
            'zeroed' in message
        assert values['mask'] == f'all 384 maps of {LAYER}'  # wait_for_mask false meanwhile
        release.set()
        spin_until(ex, lambda: node.next_recognizer.zeroed == mask.zeroed_maps(),
                   what='the FEML recognizer')
        spin_until(ex, lambda: pub.get_subscription_count() > 0, what='discovery')
        msg = _publish_and_get(ex, pub, matches, night[9], 9.0)
        assert node.diagnostic_status()[2]['mask_source'] == \
            f'file {tmp_path / "feml_mask.yaml"}'
    offline = PlaceRecognizer(ReferenceDatabase(feml_db.descriptors, feml_db.metadata), 5)
    _same(decode_place_match(msg), offline.recognise(zeroed.describe_one(night[9])))


def test_a_mask_arriving_during_a_live_change_is_the_one_used(context, databases,
                                                              night_pooled, monkeypatch):
    from fmap_vpr.pipeline import calibrate_against_database
    db = ReferenceDatabase.load(databases['route'])
    mask = calibrate_against_database(night_pooled[:5], np.arange(5), db, exclusion=5)
    node = RecognitionNode(context=context, parameter_overrides=_params(
        reference_db=str(databases['route']), wait_for_mask=False, window=5))
    build, release = node._build_recognizer, threading.Event()

    def held(m):  # the new mask is still being prepared while the parameter changes
        assert release.wait(30)
        return build(m)

    monkeypatch.setattr(node, '_build_recognizer', held)
    node._on_mask(mask_to_msg(mask))
    (result,) = node.set_parameters([Parameter('window', value=7)])
    assert result.successful
    release.set()
    deadline = time.monotonic() + 30
    while not node.prepared and time.monotonic() < deadline:
        time.sleep(0.01)
    assert node.prepared
    recognizer = node.next_recognizer
    assert recognizer.mask is not None and recognizer.mask.fingerprint == mask.fingerprint
    assert recognizer.window == 7
    node.destroy_node()


def test_nothing_is_written_after_cleanup(context, databases, night_pooled, monkeypatch):
    from fmap_vpr.pipeline import calibrate_against_database
    from fmap_vpr.ros import recognition_node
    db = ReferenceDatabase.load(databases['route'])
    mask = calibrate_against_database(night_pooled[:5], np.arange(5), db, exclusion=5)
    node = ManagedRecognitionNode(context=context, parameter_overrides=_params(
        reference_db=str(databases['route'])))
    node.trigger_configure()
    build, release, entered = node._build_recognizer, threading.Event(), threading.Event()

    def held(m):
        entered.set()
        assert release.wait(30)
        return build(m)

    monkeypatch.setattr(node, '_build_recognizer', held)
    monkeypatch.setattr(recognition_node, 'WORKER_STOP_TIMEOUT_S', 0.1)
    node._on_mask(mask_to_msg(mask))
    assert entered.wait(30)
    node.trigger_cleanup()  # the mask worker is still busy: cleanup gives up waiting
    worker = node._masks._thread
    release.set()
    worker.join(30)
    assert not worker.is_alive()
    assert node._slots.pending is None and node._slots.active is None
    assert node.counts()['masks_received'] == 0
    node.destroy_node()


def test_configure_cleanup_cycles_leave_nothing_behind(context, databases):
    """20 configure/cleanup cycles: the same publishers, timers, services and threads."""
    from fmap_vpr.ros.calibration_node import ManagedCalibrationNode
    nodes = [ManagedRecognitionNode(context=context, parameter_overrides=_params(
                 reference_db=str(databases['route']))),
             ManagedCalibrationNode(context=context, parameter_overrides=_params(
                 reference_db=str(databases['route'])))]

    def handles():
        return [(len(list(n.publishers)), len(list(n.timers)), len(list(n.services)))
                for n in nodes] + [threading.active_count()]

    for node in nodes:
        node.trigger_configure()
        node.trigger_cleanup()
    before = handles()
    for _ in range(20):
        for node in nodes:
            node.trigger_configure()
            node.trigger_cleanup()
    assert handles() == before
    for node in nodes:
        node.destroy_node()
