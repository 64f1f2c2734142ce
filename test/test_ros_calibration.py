"""calibration_node beyond the paper, and unattended: self-tuning, Filter Early, Match Late,
faults, restarts, lifecycle. In-process, real Gardens Point images (fixtures in conftest.py).
"""

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PoseStamped
from lifecycle_msgs.srv import ChangeState
from rclpy.parameter import Parameter
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import UInt8MultiArray
from std_srvs.srv import Trigger

from fmap_vpr.autotune import choose_calibration
from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.errors import StartupError
from fmap_vpr.extractor import FeatureExtractor
from fmap_vpr.feml import calibrate_early
from fmap_vpr.mask import FeatureMask
from fmap_vpr.methods import calibrate
from fmap_vpr.ros import calibration_node as calibration_module
from fmap_vpr.ros.calibration_node import CalibrationNode, ManagedCalibrationNode
from fmap_vpr.ros.images import rgb_to_image
from fmap_vpr.ros.mask_msg import msg_to_mask
from fmap_vpr.ros.qos import MASK_QOS
from fmap_vpr.ros.recognition_node import RecognitionNode

from node_testing import Collector, executor_with, header, spin_until, wait_for
from node_testing import calibration_feeder as _feeder

# In-process ROS graphs, node processes or real data: not in the fast tier.
pytestmark = pytest.mark.slow

CONV1, CONV2 = 'features.7.conv.0', 'features.11.conv.0'


def _params(**kwargs):
    return [Parameter(k, value=v) for k, v in kwargs.items()]


@pytest.fixture(scope='module')
def two_layers(gp, extractor, tmp_path_factory, databases):
    """The route DB of day_right 0..39 with conv1 as a second layer."""
    from node_testing import gardens_point_images
    route = ReferenceDatabase.load(databases['route'])
    conv1 = extractor.describe_layers(gardens_point_images(gp / 'day_right', range(40)),
                                      [CONV1])[CONV1]
    db = ReferenceDatabase(route.descriptors, route.metadata, other_layers={CONV1: conv1})
    path = tmp_path_factory.mktemp('calib') / 'two_layers.npz'
    db.save(path)
    return path


def _feed(ex, calib, image_pub, pose_pub, night, frames, start=100.0):
    """Publish frames with route poses x = frame index; wait until the node saw each."""
    seen = calib.status()['images_in']
    for k, i in enumerate(frames):
        stamp = start + k / 15.0
        pose = PoseStamped(header=header(stamp, 'route'))
        pose.pose.position.x = float(i)
        pose_pub.publish(pose)
        image_pub.publish(rgb_to_image(night[i], header(stamp)))
        spin_until(ex, lambda k=k: calib.status()['images_in'] > seen + k, what=f'frame {i}')


def _discovered(ex, image_pub, pose_pub):
    spin_until(ex, lambda: image_pub.get_subscription_count() > 0
               and pose_pub.get_subscription_count() > 0, what='discovery')


def test_self_tuning_in_the_node_equals_offline(context, two_layers, night, extractor):
    calib = CalibrationNode(context=context, parameter_overrides=_params(
        reference_db=str(two_layers), method='auto', num_pairs=10, stride=1, exclusion=5,
        seed=3, pair_tolerance=2.0, window=5))
    feeder, image_pub, pose_pub, masks = _feeder(context)
    with executor_with(context, calib, feeder) as ex:
        _discovered(ex, image_pub, pose_pub)
        _feed(ex, calib, image_pub, pose_pub, night, range(10))
        got = msg_to_mask(wait_for(ex, masks.future(1), timeout=120, what='the mask'))
    db = ReferenceDatabase.load(two_layers)
    queries = extractor.describe_layers([night[i] for i in range(10)], [CONV2, CONV1])
    truth = np.abs(np.arange(40)[None, :] - np.arange(10)[:, None]) <= 2
    offline = choose_calibration(queries, db, np.arange(10), truth, 5, seed=3, exclusion=5,
                                 num_negatives=1, pair_stamps=None)
    assert (got.layer, got.kept.tolist()) == (offline.mask.layer, offline.mask.kept.tolist())
    assert calib.mask.params['auto']['chosen_layer'] == offline.chosen.layer
    assert calib.mask.params['auto']['why'] == offline.why
    assert len(calib.mask.params['auto']['trials']) == len(offline.trials) == 2 * 6
    assert got.database_fingerprint == db.fingerprint


def test_filter_early_match_late_in_the_node(context, two_layers, night, extractor):
    calib = CalibrationNode(context=context, parameter_overrides=_params(
        reference_db=str(two_layers), method='feml', feml_layers=['conv1', 'conv2'],
        num_pairs=6, stride=1, exclusion=5, seed=3, delta=1.0, delta_mode='relative'))
    recog = RecognitionNode(context=context, parameter_overrides=_params(
        reference_db=str(two_layers)))
    feeder, image_pub, pose_pub, masks = _feeder(context)
    with executor_with(context, calib, recog, feeder) as ex:
        _discovered(ex, image_pub, pose_pub)
        _feed(ex, calib, image_pub, pose_pub, night, range(6))
        got = msg_to_mask(wait_for(ex, masks.future(1), timeout=120, what='the mask'))
        # this DB records no source to describe its references with the zeroed network
        spin_until(ex, lambda: recog.counts()['masks_rejected'] == 1, what='the refusal')
        assert 'records no source' in recog._masks.last_problem
    db = ReferenceDatabase.load(two_layers)
    pooled = extractor.describe_layers([night[i] for i in range(6)], [CONV1])[CONV1]
    offline = calibrate_early(pooled, np.arange(6), db.for_layer(CONV1), CONV2, seed=3,
                              exclusion=5, delta=1.0, delta_mode='relative')
    assert got.label == f'mobilenet_v2/{CONV1}->{CONV2}'
    assert got.kept.tolist() == offline.kept.tolist()
    assert calib.mask.params['vote_rule'] == 'fraction'
    with pytest.raises(StartupError, match='build-db --layers features.11.conv.0 '
                                           'features.7.conv.0 features.14.conv.0'):
        CalibrationNode('bad_node', context=context, parameter_overrides=_params(
            reference_db=str(two_layers), method='feml', feml_layers=['conv3', 'conv4']))


def test_method_feml_with_a_database_of_local_descriptors_calibrates_plainly(
        context, two_layers, tmp_path, night):
    """rerank auto (the default) leaves Filter Early, Match Late to plain matching: the
    node neither re-ranks nor makes the network's local output; method paper re-ranks."""
    db = ReferenceDatabase.load(two_layers)
    local = FeatureExtractor('mobilenet_v2', db.layer, local_layer=CONV2)
    path = tmp_path / 'local.npz'  # any frames: only what the nodes make of them counts
    db.with_local(local.describe_with_local([night[i % 30] for i in range(len(db))])[1],
                  local.local_layer).save(path)
    feml = CalibrationNode('feml_node', context=context, parameter_overrides=_params(
        reference_db=str(path), method='feml', feml_layers=['conv1', 'conv2']))
    paper = CalibrationNode('paper_node', context=context, parameter_overrides=_params(
        reference_db=str(path)))
    try:
        assert feml._rerank is None and not feml.extractor.local_layer
        assert paper._rerank is not None and paper._rerank.layer == local.local_layer
        assert paper.extractor.local_layer == local.local_layer
    finally:
        feml.destroy_node()
        paper.destroy_node()


@pytest.mark.parametrize('method, settings, first, second', [
    ('paper', {}, range(3), range(10, 13)),
    ('auto', {'pair_tolerance': 2.0, 'window': 5}, range(10), range(10, 20)),
    ('feml', {'feml_layers': ['conv1', 'conv2'], 'delta': 1.0, 'delta_mode': 'relative'},
     range(6), range(10, 16)),
])
def test_recalibrate_after_each_method(context, two_layers, night, method, settings, first,
                                       second):
    """A second collection after ~/recalibrate calibrates on its own pairs only."""
    calib = CalibrationNode(context=context, parameter_overrides=_params(
        reference_db=str(two_layers), method=method, num_pairs=len(first), stride=1,
        exclusion=5, **settings))
    feeder, image_pub, pose_pub, masks = _feeder(context)
    with executor_with(context, calib, feeder) as ex:
        _discovered(ex, image_pub, pose_pub)
        _feed(ex, calib, image_pub, pose_pub, night, first)
        wait_for(ex, masks.future(1), timeout=120, what='the first mask')
        client = feeder.create_client(Trigger, '/calibration_node/recalibrate')
        assert client.wait_for_service(timeout_sec=10)
        assert wait_for(ex, client.call_async(Trigger.Request()), what='recalibrate').success
        _feed(ex, calib, image_pub, pose_pub, night, second, start=300.0)
        got = msg_to_mask(wait_for(ex, masks.future(2), timeout=120, what='the second mask'))
        status = calib.status()
    assert (status['state'], status['calibrations'], status['failures']) == ('done', 2, 0)
    assert calib.mask.fingerprint == got.fingerprint
    assert calib.mask.pair_stamps == pytest.approx([300.0 + k / 15.0 for k in
                                                    range(len(second))])


def test_faults_are_errors_and_the_node_keeps_serving(context, databases, night,
                                                      monkeypatch):
    calib = CalibrationNode(context=context, parameter_overrides=_params(
        reference_db=str(databases['route']), num_pairs=3, stride=1, exclusion=5))
    describe = calib.extractor.describe_one
    calls = []

    def flaky(image):
        calls.append(1)
        if len(calls) == 1:
            raise RuntimeError('simulated fault in the network')
        return describe(image)

    monkeypatch.setattr(calib.extractor, 'describe_one', flaky)
    feeder, image_pub, pose_pub, masks = _feeder(context)
    with executor_with(context, calib, feeder) as ex:
        _discovered(ex, image_pub, pose_pub)
        _feed(ex, calib, image_pub, pose_pub, night, range(4))
        wait_for(ex, masks.future(1), timeout=60, what='the mask after the fault')
        level, message, values = calib.diagnostic_status()
        assert level == DiagnosticStatus.ERROR and values['failures'] == 1
        assert 'RuntimeError while describing a calibration frame' in message
        assert values['state'] == 'done' and calib.mask.params['true_indices'] == [1, 2, 3]

        # a fault in the calibration itself: state failed, ERROR, ~/recalibrate still works
        def broken(*args, **kwargs):
            raise ValueError('simulated fault in the calibration')
        monkeypatch.setattr(calibration_module, 'calibrate', broken)
        client = feeder.create_client(Trigger, '/calibration_node/recalibrate')
        assert client.wait_for_service(timeout_sec=10)
        assert wait_for(ex, client.call_async(Trigger.Request()), what='recalibrate').success
        _feed(ex, calib, image_pub, pose_pub, night, range(3), start=200.0)
        spin_until(ex, lambda: calib.status()['state'] == 'failed', what='the failure')
        level, message, values = calib.diagnostic_status()
        assert level == DiagnosticStatus.ERROR and 'ValueError while calibrating' in message
        monkeypatch.setattr(calibration_module, 'calibrate', calibrate)
        assert wait_for(ex, client.call_async(Trigger.Request()), what='recalibrate').success
        _feed(ex, calib, image_pub, pose_pub, night, range(3), start=300.0)
        wait_for(ex, masks.future(2), timeout=60, what='the mask after recalibrating')
        assert calib.status()['calibrations'] == 2


def test_restarted_nodes_pick_up_where_they_were(context, databases, night, night_pooled,
                                                 tmp_path):
    mask_file = tmp_path / 'mask.yaml'
    params = _params(reference_db=str(databases['route']), num_pairs=3, stride=1, exclusion=5,
                     mask_file=str(mask_file))
    first = CalibrationNode(context=context, parameter_overrides=params)
    feeder, image_pub, pose_pub, masks = _feeder(context)
    matches = Collector()
    feeder.create_subscription(PointCloud2, 'place_match', matches, 10)
    with executor_with(context, first, feeder) as ex:
        _discovered(ex, image_pub, pose_pub)
        _feed(ex, first, image_pub, pose_pub, night, range(3))
        calibrated = msg_to_mask(wait_for(ex, masks.future(1), timeout=60, what='the mask'))
        ex.remove_node(first)
        first.destroy_node()
        # restarted: it republishes the saved mask (latched), no new collection
        second = CalibrationNode(context=context, parameter_overrides=params)
        ex.add_node(second)
        assert second.status()['state'] == 'done' and second.status()['images_in'] == 0
        late = Collector()
        feeder.create_subscription(UInt8MultiArray, 'feature_mask', late, MASK_QOS)
        again = msg_to_mask(wait_for(ex, late.future(1), what='the republished mask'))
        assert again.kept.tolist() == calibrated.kept.tolist()
        assert again.database_fingerprint == ReferenceDatabase.load(
            databases['route']).fingerprint
        # a recognition node restarted mid-stream gets the latched mask and goes on
        for generation in range(2):
            recog = RecognitionNode(context=context, parameter_overrides=_params(
                reference_db=str(databases['route']), wait_for_mask=True))
            ex.add_node(recog)
            spin_until(ex, lambda r=recog: r.counts()['masks_received'] == 1,
                       what=f'the latched mask ({generation})')
            spin_until(ex, lambda: image_pub.get_subscription_count() >= 2, what='discovery')
            n = len(matches.messages)
            image_pub.publish(rgb_to_image(night[10 + generation], header(400.0 + generation)))
            wait_for(ex, matches.future(n + 1), what=f'place_match ({generation})')
            assert recog.recognizer.mask.kept.tolist() == calibrated.kept.tolist()
            ex.remove_node(recog)
            recog.destroy_node()
        # a mask file for another database is not reused: the node calibrates
        FeatureMask(calibrated.backbone, calibrated.layer, calibrated.num_maps,
                    calibrated.kept, database_fingerprint='0123456789abcdef').save(mask_file)
        third = CalibrationNode('third', context=context, parameter_overrides=params)
        assert third.status()['state'] == 'collecting'
        third.destroy_node()


def _transition(ex, client, label):
    change = client.create_client(ChangeState, '/calibration_node/change_state')
    assert change.wait_for_service(timeout_sec=10)
    request = ChangeState.Request()
    request.transition.label = label
    ok = wait_for(ex, change.call_async(request), timeout=60, what=label).success
    client.destroy_client(change)
    return ok


def test_managed_calibration_node(context, databases, night):
    calib = ManagedCalibrationNode(context=context, parameter_overrides=_params(
        reference_db=str(databases['route']), num_pairs=3, stride=1, exclusion=5))
    feeder, image_pub, pose_pub, masks = _feeder(context)
    with executor_with(context, calib, feeder) as ex:
        assert _transition(ex, feeder, 'configure')
        assert calib._image_sub is None  # inactive: not subscribed
        assert _transition(ex, feeder, 'activate')
        _discovered(ex, image_pub, pose_pub)
        _feed(ex, calib, image_pub, pose_pub, night, range(3))
        first = msg_to_mask(wait_for(ex, masks.future(1), timeout=60, what='the mask'))
        assert _transition(ex, feeder, 'deactivate')
        assert calib._image_sub is None and not calib._mask_pub.is_activated
        assert _transition(ex, feeder, 'activate')  # the mask is published again
        second = msg_to_mask(wait_for(ex, masks.future(2), what='the mask again'))
        assert second.kept.tolist() == first.kept.tolist()
        assert _transition(ex, feeder, 'deactivate') and _transition(ex, feeder, 'cleanup')
        assert not calib._configured


def _quick_calibration(context, db_path, num_pairs: int) -> CalibrationNode:
    """A calibration node of ``num_pairs`` consecutive pairs that reports stalls quickly."""
    return CalibrationNode(context=context, parameter_overrides=_params(
        reference_db=str(db_path), num_pairs=num_pairs, stride=1, exclusion=5,
        stall_timeout=0.5, diagnostics_period=0.1))


def test_duplicate_frames_are_skipped(context, databases, night):
    """A frame published twice in a row (same stamp) makes one pair, not two."""
    calib = _quick_calibration(context, databases['route'], 3)
    feeder, image_pub, pose_pub, masks = _feeder(context)
    with executor_with(context, calib, feeder) as ex:
        _discovered(ex, image_pub, pose_pub)
        for k, i in enumerate((4, 4, 5, 6, 6, 6)):  # frames 4 and 6 repeated by the driver
            stamp = 100.0 + (i - 4) / 15.0
            pose = PoseStamped(header=header(stamp, 'route'))
            pose.pose.position.x = float(i)
            if k == 0 or i != (4, 4, 5, 6, 6, 6)[k - 1]:
                pose_pub.publish(pose)
            image_pub.publish(rgb_to_image(night[i], header(stamp)))
            spin_until(ex, lambda s=k + 1: calib.status()['images_in'] >= s, what=f'frame {k}')
        pose = PoseStamped(header=header(101.0, 'route'))  # brackets the last image
        pose.pose.position.x = 7.0
        pose_pub.publish(pose)
        wait_for(ex, masks.future(1), timeout=60, what='the mask of 3 distinct frames')
        assert calib.mask.params['true_indices'] == [4, 5, 6]
        assert calib.status()['duplicate_frames'] == 3


def test_a_stream_that_ends_before_the_pairs_publishes_nothing_and_says_so(
        context, databases, night):
    calib = _quick_calibration(context, databases['route'], 5)
    feeder, image_pub, pose_pub, masks = _feeder(context)
    with executor_with(context, calib, feeder) as ex:
        _discovered(ex, image_pub, pose_pub)
        _feed(ex, calib, image_pub, pose_pub, night, range(10, 13))  # the bag ends here
        spin_until(ex, lambda: calib.diagnostic_status()[1].startswith('stalled at 3/5'),
                   timeout=30, what='the stall report')
        level, message, values = calib.diagnostic_status()
        assert level == DiagnosticStatus.WARN and values['state'] == 'collecting'
        assert 'no image for' in message and '/image' in message, message
        assert not masks.messages and calib.mask is None
