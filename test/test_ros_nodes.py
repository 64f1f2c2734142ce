"""In-process tests of calibration_node and recognition_node with real Gardens Point images.

Each test has its own private Context on the test session's domain id (loopback only, see
conftest.py); nodes spin in a SingleThreadedExecutor and the tests wait on futures.
"""

import re

import cv2
import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import CompressedImage, Image, PointCloud2
from std_msgs.msg import UInt8MultiArray
from std_srvs.srv import Trigger

from fmap_vpr import cli
from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.errors import StartupError
from fmap_vpr.mask import FeatureMask
from fmap_vpr.matching import Matcher
from fmap_vpr.pipeline import PlaceRecognizer
from fmap_vpr.pooling import flatten_descriptors
from fmap_vpr.ros.calibration_node import CalibrationNode
from fmap_vpr.ros.images import rgb_to_compressed, rgb_to_image
from fmap_vpr.ros.mask_msg import mask_to_msg, msg_to_mask
from fmap_vpr.ros.place_match import decode_place_match
from fmap_vpr.ros.qos import MASK_QOS
from fmap_vpr.ros.recognition_node import RecognitionNode

from node_testing import (
    UTM_FRAME,
    Collector,
    executor_with,
    header,
    recognition_client,
    spin_until,
    wait_for,
)

# In-process ROS graphs, node processes or real data: not in the fast tier.
pytestmark = pytest.mark.slow


def _params(**kwargs):
    return [Parameter(k, value=v) for k, v in kwargs.items()]


def _mask(flags) -> FeatureMask:
    return FeatureMask.from_flags('mobilenet_v2', 'features.11.conv.0', flags)


def test_calibration_node_equals_offline_and_late_node_gets_latched_mask(
        context, databases, night, gp, tmp_path):
    mask_file = tmp_path / 'mask.yaml'
    calib = CalibrationNode(context=context, parameter_overrides=_params(
        reference_db=str(databases['route']), position_source='pose', num_pairs=6, stride=2,
        exclusion=5, seed=3, mask_file=str(mask_file)))
    feeder = Node('feeder', context=context)
    image_pub = feeder.create_publisher(Image, 'image', qos_profile_sensor_data)
    pose_pub = feeder.create_publisher(PoseStamped, 'position', 10)
    masks = Collector()
    feeder.create_subscription(UInt8MultiArray, 'feature_mask', masks, MASK_QOS)
    with executor_with(context, calib, feeder) as ex:
        spin_until(ex, lambda: image_pub.get_subscription_count() > 0
                   and pose_pub.get_subscription_count() > 0, what='discovery')
        for i in range(12):  # frames 0, 2, ..., 10 are used
            h = header(100.0 + i / 15.0)
            pose = PoseStamped(header=header(100.0 + i / 15.0, 'route'))
            pose.pose.position.x = float(i)
            pose_pub.publish(pose)
            image_pub.publish(rgb_to_image(night[i], h))
            # Wait until the node has seen this frame: no frame is lost to best effort.
            spin_until(ex, lambda i=i: calib.status()['images_in'] > i, what=f'frame {i}')
        got = msg_to_mask(wait_for(ex, masks.future(1), timeout=60, what='the mask'))
        status = calib.status()
        assert status['state'] == 'done' and status['pairs'] == 6

        # Offline: `fmap-vpr calibrate` on the same frames (aligned: true reference = index).
        offline_file = tmp_path / 'offline.yaml'
        assert cli.main(['calibrate', '--db', str(databases['route']), '--query',
                         str(gp / 'night_right'), '--calibration', '0:12:2', '--exclusion', '5',
                         '--seed', '3', '--out', str(offline_file), '--quiet']) == 0
        offline = FeatureMask.load(offline_file)
        np.testing.assert_array_equal(got.kept, offline.kept)
        assert got.num_maps == offline.num_maps == 384
        assert 0 < got.kept.size < 384
        written = FeatureMask.load(mask_file)
        np.testing.assert_array_equal(written.kept, offline.kept)
        np.testing.assert_array_equal(written.removal_counts, offline.removal_counts)
        assert written.params['true_indices'] == [0, 2, 4, 6, 8, 10]
        assert written.pair_stamps == pytest.approx([100.0 + i / 15.0 for i in range(0, 12, 2)])

        # A recognition node started after the calibration still gets the latched mask.
        late = RecognitionNode(context=context, parameter_overrides=_params(
            reference_db=str(databases['route']), wait_for_mask=True))
        ex.add_node(late)
        spin_until(ex, lambda: late.counts()['masks_received'] == 1, what='the latched mask')
        matches = Collector()
        feeder.create_subscription(PointCloud2, 'place_match', matches, 10)
        spin_until(ex, lambda: image_pub.get_subscription_count() > 1, what='discovery')
        image_pub.publish(rgb_to_image(night[20], header(200.0)))
        wait_for(ex, matches.future(1), what='place_match')
        np.testing.assert_array_equal(late.recognizer.mask.kept, offline.kept)

        # ~/recalibrate starts a new collection.
        client = feeder.create_client(Trigger, '/calibration_node/recalibrate')
        assert client.wait_for_service(timeout_sec=10)
        response = wait_for(ex, client.call_async(Trigger.Request()), what='recalibrate')
        assert response.success and '6 pairs' in response.message
        assert calib.status()['state'] == 'collecting' and calib.status()['pairs'] == 0
        ex.remove_node(late)
        late.destroy_node()


def test_recognition_node_equals_offline_matcher(context, databases, night, night_pooled,
                                                 tmp_path):
    mask = _mask(np.arange(384) % 4 != 1)
    mask.save(tmp_path / 'mask.json')
    node = RecognitionNode(context=context, parameter_overrides=_params(
        reference_db=str(databases['map']), mask_file=str(tmp_path / 'mask.json'), window=5,
        top_k=4, threshold=0.05, position_sigma=2.0, sequence_length=0))  # single frames
    client = Node('client', context=context)
    image_pub = client.create_publisher(Image, 'image', qos_profile_sensor_data)
    matches, poses = Collector(), Collector()
    client.create_subscription(PointCloud2, 'place_match', matches, 10)
    client.create_subscription(PoseWithCovarianceStamped, 'place_pose', poses, 10)
    db = ReferenceDatabase.load(databases['map'])
    offline = PlaceRecognizer(db, 5, mask=mask, top_k=4, threshold=0.05)
    matcher = Matcher(flatten_descriptors(db.descriptors, mask.kept), 5)
    accepted = 0
    with executor_with(context, node, client) as ex:
        spin_until(ex, lambda: image_pub.get_subscription_count() > 0, what='discovery')
        for i in range(10, 20):
            image_pub.publish(rgb_to_image(night[i], header(50.0 + i)))
            msg = wait_for(ex, matches.future(i - 9), what=f'place_match {i}')
            assert (msg.header.stamp.sec, msg.header.frame_id) == (50 + i, 'vpr_map')
            got = decode_place_match(msg)
            want = offline.recognise(night_pooled[i])
            assert [h.reference_index for h in got] == [c.reference_index for c in want]
            assert len(got) == 4
            for h, c in zip(got, want):
                assert h.similarity == pytest.approx(c.similarity, rel=1e-5, abs=1e-6)
                assert h.quality == pytest.approx(c.quality, rel=1e-4, abs=1e-6)
                assert h.accepted == c.accepted
                assert h.position == pytest.approx(tuple(db.positions[c.reference_index]))
                assert h.reference_stamp == db.stamps[c.reference_index]
                assert h.reference_frame == db.indices[c.reference_index]
            best, quality = matcher.match(flatten_descriptors(night_pooled[i], mask.kept))
            assert got[0].reference_index == best
            assert got[0].quality == pytest.approx(quality, rel=1e-4, abs=1e-6)
            accepted += got[0].accepted
        if accepted:
            spin_until(ex, lambda: len(poses.messages) == accepted, what='place_pose')
    counts = node.counts()
    assert counts['processed'] == counts['frames_in'] == 10 and counts['dropped'] == 0
    for pose in poses.messages:
        assert pose.header.frame_id == 'vpr_map'
        assert pose.pose.covariance[0] >= 2.0 ** 2


def test_overload_processes_newest_and_counts_add_up(context, databases, night):
    node = RecognitionNode(context=context, parameter_overrides=_params(
        reference_db=str(databases['route']), diagnostics_period=0.2))
    client = Node('client', context=context)
    image_pub = client.create_publisher(Image, 'image', qos_profile_sensor_data)
    matches = Collector()
    client.create_subscription(PointCloud2, 'place_match', matches, 50)
    from diagnostic_msgs.msg import DiagnosticArray

    from fmap_vpr.ros.diagnostics import status_values
    diags = Collector()
    client.create_subscription(DiagnosticArray, '/diagnostics', diags, 10)
    burst = 15
    with executor_with(context, node, client) as ex:
        spin_until(ex, lambda: image_pub.get_subscription_count() > 0, what='discovery')
        for i in range(burst):  # faster than the CNN: each frame is in before the next
            image_pub.publish(rgb_to_image(night[i], header(10.0 + i)))
            spin_until(ex, lambda i=i: node.counts()['frames_in'] == i + 1, what=f'frame {i}')

        def settled():
            c = node.counts()
            return c['processed'] + c['dropped'] == burst and len(matches.messages) == \
                c['processed']
        spin_until(ex, settled, timeout=60, what='the backlog')
        counts = node.counts()
        assert counts['dropped'] > 0 and counts['processed'] >= 1
        assert counts['rejected'] == counts['waiting_for_mask'] == 0
        # The newest frame is always processed, last.
        assert matches.messages[-1].header.stamp.sec == 10 + burst - 1
        n = len(diags.messages)
        spin_until(ex, lambda: len(diags.messages) > n, what='diagnostics')
        values = status_values(diags.messages[-1].status[0])
        assert int(values['frames_in']) == burst
        assert int(values['processed']) + int(values['dropped']) == burst
        assert float(values['latency_p95_ms']) >= float(values['latency_mean_ms']) * 0.5
        assert values['mask'] == 'all 384 maps of features.11.conv.0'


def test_bad_inputs_are_logged_and_node_keeps_running(context, databases, night):
    # the single-frame rule: each answer is then the offline match of that very frame
    node = RecognitionNode(context=context, parameter_overrides=_params(
        reference_db=str(databases['route']), sequence_length=0))
    client, image_pub, mask_pub, matches = recognition_client(context, 10)
    bad_images = [
        Image(height=2, width=2, encoding='32FC1', step=8, data=bytes(16)),
        Image(height=0, width=0, encoding='rgb8', step=0, data=b''),
        Image(height=4, width=4, encoding='rgb8', step=12, data=b''),
        Image(height=4, width=4, encoding='rgb8', step=12, data=bytes(20)),
    ]
    with executor_with(context, node, client) as ex:
        spin_until(ex, lambda: image_pub.get_subscription_count() > 0
                   and mask_pub.get_subscription_count() > 0, what='discovery')
        for k, msg in enumerate(bad_images, 1):
            image_pub.publish(msg)
            spin_until(ex, lambda k=k: node.counts()['rejected'] == k, what=f'rejection {k}')
        good = _mask(np.arange(384) % 2 == 0)
        wrong_size = FeatureMask.from_flags('mobilenet_v2', 'features.11.conv.0',
                                            np.ones(100, bool))
        wrong_layer = FeatureMask.from_flags('mobilenet_v2', 'features.3', np.ones(384, bool))
        for k, m in enumerate((wrong_size, wrong_layer), 1):
            mask_pub.publish(mask_to_msg(m))
            spin_until(ex, lambda k=k: node.counts()['masks_rejected'] == k,
                       what=f'mask rejection {k}')
        assert node.recognizer.mask is None  # still all maps
        mask_pub.publish(mask_to_msg(good))
        spin_until(ex, lambda: node.counts()['masks_received'] == 1, what='the good mask')
        image_pub.publish(rgb_to_image(night[3], header(3.0)))
        wait_for(ex, matches.future(1), what='place_match after bad input')
        np.testing.assert_array_equal(node.recognizer.mask.kept, good.kept)
        # The camera changes resolution mid-run (640x360 -> 1280x720 -> 320x240): each frame
        # is matched as the offline pipeline matches that very frame.
        db = ReferenceDatabase.load(databases['route'])
        offline = PlaceRecognizer(db, node.recognizer.window, mask=good)
        for k, size in enumerate(((1280, 720), (320, 240)), 2):
            frame = cv2.resize(night[4 + k], size, interpolation=cv2.INTER_AREA)
            image_pub.publish(rgb_to_image(frame, header(3.0 + k)))
            got = decode_place_match(wait_for(ex, matches.future(k), what=f'{size} frame'))
            want = offline.recognise(node.extractor.describe([frame])[0])
            assert got[0].reference_index == want[0].reference_index
            assert got[0].quality == pytest.approx(want[0].quality, rel=1e-4, abs=1e-6)
        assert node.counts()['processed'] == 3 and node.counts()['rejected'] == 4


def test_compressed_images(context, databases, night):
    """image_transport convention: -r image:=/cam/image_raw subscribes .../compressed."""
    node = RecognitionNode(context=context, parameter_overrides=_params(
        reference_db=str(databases['route']), image_type='compressed'),
        cli_args=['--ros-args', '-r', 'image:=/cam/image_raw'])
    assert node._image_sub.topic_name == '/cam/image_raw/compressed'
    client = Node('client', context=context)
    pub = client.create_publisher(CompressedImage, '/cam/image_raw/compressed', 10)
    matches = Collector()
    client.create_subscription(PointCloud2, 'place_match', matches, 10)
    with executor_with(context, node, client) as ex:
        spin_until(ex, lambda: pub.get_subscription_count() > 0, what='discovery')
        jpeg = rgb_to_compressed(night[5], header(5.0))
        pub.publish(CompressedImage(header=jpeg.header, format='jpeg',
                                    data=bytes(jpeg.data[:100])))
        spin_until(ex, lambda: node.counts()['rejected'] == 1, what='the corrupt JPEG')
        pub.publish(jpeg)
        assert decode_place_match(wait_for(ex, matches.future(1), what='place_match'))


@pytest.mark.parametrize('overrides, message', [
    ({'reference_db': '/nonexistent/db.npz'}, 'does not exist'),
    ({'reference_db': ''}, 'reference_db is not set'),
    ({'backbone': 'alexnet'}, 'backbone'),
    ({'layer': 'features.3'}, 'layer'),
    ({'crop': [20, 60]}, 'crop'),
])
def test_missing_or_incompatible_database_fails_at_startup(context, databases, overrides,
                                                           message):
    params = {'reference_db': str(databases['route']), **overrides}
    with pytest.raises(StartupError, match=message):
        RecognitionNode(context=context, parameter_overrides=_params(**params))
    with pytest.raises(StartupError, match=message):
        CalibrationNode(context=context, parameter_overrides=_params(**params))


@pytest.mark.parametrize('node_class, name, value, reason', [
    (RecognitionNode, 'window', -1, 'window must be >= 0, got -1'),
    (RecognitionNode, 'top_k', 0, 'top_k must be >= 1, got 0'),
    (RecognitionNode, 'threshold', -0.5, 'threshold must be >= 0'),
    (RecognitionNode, 'runtime', 'cuda', 'runtime'),
    (CalibrationNode, 'num_pairs', 0, 'num_pairs must be >= '),
    (CalibrationNode, 'stride', 0, 'stride must be >= 1, got 0'),
    (CalibrationNode, 'method', 'magic', 'method'),
    (RecognitionNode, 'position_sigma', 0.0, 'position_sigma must be > 0, got 0.0'),
    (RecognitionNode, 'yaw_sigma', 0, 'yaw_sigma must be > 0, got 0.0'),
    # the static_transform_publisher habit: x y z yaw pitch roll
    (RecognitionNode, 'camera_offset', [0.5, 0.0, 1.2, 0.0, 0.0, 0.0],
     'parameter camera_offset must hold 3 values, got 6: [0.5, 0.0, 1.2, 0.0, 0.0, 0.0]'),
    (RecognitionNode, 'camera_offset', ['a', 'b', 'c'],
     "parameter camera_offset must be a list of numbers, got ['a', 'b', 'c']"),
    (RecognitionNode, 'crop', [10], 'parameter crop must hold 2 values, got 1: [10]'),
    (RecognitionNode, 'crop', [1.5, 2.0], 'parameter crop must be a list of integers'),
    (CalibrationNode, 'navsat_origin', [-27.0], 'navsat_origin must hold 2 or 3 values'),
    (CalibrationNode, 'negative_frames', [1, 2, 3], 'negative_frames must hold 2 values'),
    (CalibrationNode, 'feml_layers', ['conv2'], 'feml_layers must hold 2 values'),
    (CalibrationNode, 'auto_layers', [1, 2], 'auto_layers must be a list of strings'),
])
def test_out_of_range_parameters_are_refused_at_startup(context, databases, node_class, name,
                                                       value, reason):
    with pytest.raises(StartupError, match=re.escape(reason)):
        node_class(context=context, parameter_overrides=_params(
            reference_db=str(databases['route']), **{name: value}))


def test_incompatible_mask_file_fails_at_startup(context, databases, tmp_path):
    FeatureMask.all_maps('mobilenet_v2', 'features.3', 24).save(tmp_path / 'm.yaml')
    with pytest.raises(StartupError, match='mask'):
        RecognitionNode(context=context, parameter_overrides=_params(
            reference_db=str(databases['route']), mask_file=str(tmp_path / 'm.yaml')))


def _fix(position, t, status=0):
    """A NavSatFix at a position of the UTM test frame."""
    from sensor_msgs.msg import NavSatFix
    lat, lon = UTM_FRAME.to_latlon([position])
    fix = NavSatFix(header=header(t, 'gps'))
    fix.latitude, fix.longitude, fix.altitude = float(lat[0]), float(lon[0]), float('nan')
    fix.status.status = status
    return fix


def test_calibration_node_navsat_interpolated_into_the_database_frame(
        context, databases, night, night_pooled):
    """1 Hz fixes, images between them: positions interpolated in the DB's UTM frame.

    Image k is stamped T_k = 10 + 2k; its fixes 0.5 s before and after lie 0.5 m either side
    of the true position (0.4 m east of reference 2q). Image 1's later fix has no fix: its
    bracket is then 2 s wide (> max_position_gap 1 s) and it is refused; image 2 is 100 m
    north of the route, beyond pair_tolerance 30 m, and rejected.
    """
    from diagnostic_msgs.msg import DiagnosticArray

    from fmap_vpr.pipeline import calibrate_against_database
    from fmap_vpr.ros.diagnostics import status_values
    calib = CalibrationNode(context=context, parameter_overrides=_params(
        reference_db=str(databases['utm']), position_source='navsat', position_topic='fix',
        max_position_gap=1.0, pair_tolerance=30.0, num_pairs=3, stride=1, exclusion=4,
        seed=1, diagnostics_period=0.1))
    feeder = Node('feeder', context=context)
    image_pub = feeder.create_publisher(Image, 'image', qos_profile_sensor_data)
    from sensor_msgs.msg import NavSatFix
    fix_pub = feeder.create_publisher(NavSatFix, 'fix', 10)
    masks, diags = Collector(), Collector()
    feeder.create_subscription(UInt8MultiArray, 'feature_mask', masks, MASK_QOS)
    feeder.create_subscription(DiagnosticArray, '/diagnostics', diags, 10)
    db = ReferenceDatabase.load(databases['utm'])
    assert db.position_frame == UTM_FRAME
    plan = [(0, 0.0), (1, 0.0), (4, 100.0), (3, 0.0), (5, 0.0)]  # (query frame, offset north)
    with executor_with(context, calib, feeder) as ex:
        spin_until(ex, lambda: image_pub.get_subscription_count() > 0
                   and fix_pub.get_subscription_count() > 0, what='discovery')
        for k, (q, north) in enumerate(plan):
            t = 10.0 + 2 * k
            true = db.positions[2 * q] + (0.4, north, 0.0)
            fix_pub.publish(_fix(true - (0.5, 0, 0), t - 0.5))
            image_pub.publish(rgb_to_image(night[q], header(t)))
            spin_until(ex, lambda k=k: calib.status()['images_in'] > k, what=f'frame {q}')
            fix_pub.publish(_fix(true + (0.5, 0, 0), t + 0.5, status=-1 if k == 1 else 0))
            spin_until(ex, lambda k=k: calib.status()['positions_in']
                       + calib.status()['rejected_positions'] == 2 * k + 2, what=f'fix {k}')
        got = msg_to_mask(wait_for(ex, masks.future(1), timeout=60, what='the mask'))
        status = calib.status()
        assert status['rejected_positions'] == 1 and status['unpaired_gap'] == 1
        assert status['rejected_pairs'] == 1 and status['pairs'] == 3
        spin_until(ex, lambda: diags.messages
                   and status_values(diags.messages[-1].status[0])['state'] == 'done',
                   what='diagnostics')
        values = status_values(diags.messages[-1].status[0])
        assert (values['pairs'], values['num_pairs']) == ('3', '3')
        assert 'STATUS_NO_FIX' in values['last_position_error']
    offline = calibrate_against_database(night_pooled[[0, 3, 5]], np.array([0, 6, 10]), db,
                                         seed=1, exclusion=4)
    np.testing.assert_array_equal(got.kept, offline.kept)
    assert calib.mask.params['true_indices'] == [0, 6, 10]
    assert calib.mask.pair_stamps == pytest.approx([10.0, 16.0, 18.0])


@pytest.mark.parametrize('source, message_type', [('odometry', 'Odometry'),
                                                  ('pose_cov', 'PoseWithCovarianceStamped'),
                                                  ('pose', 'PoseStamped')])
def test_pose_sources_must_be_in_the_database_frame(context, databases, night, source,
                                                    message_type):
    from nav_msgs.msg import Odometry
    classes = {'Odometry': Odometry, 'PoseWithCovarianceStamped': PoseWithCovarianceStamped,
               'PoseStamped': PoseStamped}
    calib = CalibrationNode(context=context, parameter_overrides=_params(
        reference_db=str(databases['map']), position_source=source, num_pairs=2, stride=1,
        exclusion=4, pair_tolerance=5.0))
    feeder = Node('feeder', context=context)
    image_pub = feeder.create_publisher(Image, 'image', qos_profile_sensor_data)
    pose_pub = feeder.create_publisher(classes[message_type], 'position', 10)
    masks = Collector()
    feeder.create_subscription(UInt8MultiArray, 'feature_mask', masks, MASK_QOS)
    db = ReferenceDatabase.load(databases['map'])

    def pose(q, t, frame_id):
        msg = classes[message_type](header=header(t, frame_id))
        target = msg.pose.pose if hasattr(msg.pose, 'pose') else msg.pose
        target.position.x, target.position.y = (float(v) for v in db.positions[2 * q, :2])
        return msg

    with executor_with(context, calib, feeder) as ex:
        spin_until(ex, lambda: image_pub.get_subscription_count() > 0
                   and pose_pub.get_subscription_count() > 0, what='discovery')
        pose_pub.publish(pose(0, 1.0, 'odom'))  # another frame: refused, never transformed
        spin_until(ex, lambda: calib.status()['rejected_positions'] == 1, what='refusal')
        for k, q in enumerate((2, 7)):
            t = 5.0 + k
            pose_pub.publish(pose(q, t, 'map'))
            image_pub.publish(rgb_to_image(night[q], header(t)))
            spin_until(ex, lambda k=k: calib.status()['images_in'] > k, what=f'frame {q}')
        wait_for(ex, masks.future(1), timeout=60, what='the mask')
    assert calib.mask.params['true_indices'] == [4, 14]
    assert "pose in frame 'odom'" in calib.collection.last_position_error


def test_stalled_collection_says_why(context, databases, night):
    """No positions, then positions nowhere near the DB: WARN with the reason, not OK."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus

    from fmap_vpr.ros.diagnostics import status_values
    calib = CalibrationNode(context=context, parameter_overrides=_params(
        reference_db=str(databases['utm']), position_source='navsat', position_topic='fix',
        num_pairs=3, stride=1, stall_timeout=0.3, diagnostics_period=0.1))
    feeder = Node('feeder', context=context)
    image_pub = feeder.create_publisher(Image, 'image', qos_profile_sensor_data)
    from sensor_msgs.msg import NavSatFix
    fix_pub = feeder.create_publisher(NavSatFix, 'fix', 10)
    diags = Collector()
    feeder.create_subscription(DiagnosticArray, '/diagnostics', diags, 10)

    def last():
        return diags.messages[-1].status[0] if diags.messages else None

    with executor_with(context, calib, feeder) as ex:
        spin_until(ex, lambda: last() is not None and last().level == DiagnosticStatus.WARN
                   and 'no images' in last().message, what='the "no images" warning')
        spin_until(ex, lambda: image_pub.get_subscription_count() > 0
                   and fix_pub.get_subscription_count() > 0, what='discovery')
        for k in range(3):
            image_pub.publish(rgb_to_image(night[k], header(20.0 + k)))
            spin_until(ex, lambda k=k: calib.status()['images_in'] > k, what=f'frame {k}')
        spin_until(ex, lambda: 'no positions' in last().message, what='"no positions"')
        assert last().level == DiagnosticStatus.WARN and '/fix' in last().message
        for k in range(2):  # fixes without a fix: refused, and said so
            fix_pub.publish(_fix((0.0, 0.0, 0.0), 19.5 + k, status=-1))
        spin_until(ex, lambda: 'every position on /fix is refused' in last().message,
                   what='"every position refused"')
        assert 'STATUS_NO_FIX' in last().message
        far = ReferenceDatabase.load(databases['utm']).positions[0] + (0, 500.0, 0)
        for k in range(4):  # 500 m north of the route start, every image bracketed
            fix_pub.publish(_fix(far + (k, 0, 0), 19.5 + k))
        spin_until(ex, lambda: calib.status()['rejected_pairs'] == 3, what='3 rejected pairs')
        spin_until(ex, lambda: 'pair_tolerance' in last().message, what='the tolerance warning')
        message = last().message
        assert last().level == DiagnosticStatus.WARN and message.startswith('stalled at 0/3')
        # the nearest reference is the route's end (78, 19.5) m: 486 m away
        assert re.search(r'nearest 48\d\.\d m', message) and 'does not cover' in message
        assert status_values(last())['rejected_pairs'] == '3'


def test_navsat_needs_a_geodetic_database_frame(context, databases):
    with pytest.raises(StartupError, match='metric frame .map. without geodetic anchor'):
        CalibrationNode(context=context, parameter_overrides=_params(
            reference_db=str(databases['map']), position_source='navsat'))
    node = CalibrationNode(context=context, parameter_overrides=_params(
        reference_db=str(databases['map']), position_source='navsat',
        navsat_origin=[-27, 153],  # an origin given by hand, integers as YAML gives them
        pair_tolerance=50, max_position_gap=2))  # integers, as `-p name:=50` gives them
    assert node._converter.frame.kind == 'enu'
    assert node.params['navsat_origin'] == [-27.0, 153.0]
    assert (node.params['pair_tolerance'], node.params['max_position_gap']) == (50.0, 2.0)
    assert isinstance(node.params['pair_tolerance'], float)
    node.destroy_node()


def test_wait_for_mask_skips_frames_until_a_mask_arrives(context, databases, night):
    node = RecognitionNode(context=context, parameter_overrides=_params(
        reference_db=str(databases['route']), wait_for_mask=True))
    client, image_pub, mask_pub, matches = recognition_client(context, 10)
    with executor_with(context, node, client) as ex:
        spin_until(ex, lambda: image_pub.get_subscription_count() > 0
                   and mask_pub.get_subscription_count() > 0, what='discovery')
        image_pub.publish(rgb_to_image(night[1], header(1.0)))
        spin_until(ex, lambda: node.counts()['waiting_for_mask'] == 1, what='a skipped frame')
        mask_pub.publish(mask_to_msg(_mask(np.arange(384) < 200)))
        spin_until(ex, lambda: node.counts()['masks_received'] == 1, what='the mask')
        image_pub.publish(rgb_to_image(night[2], header(2.0)))
        assert wait_for(ex, matches.future(1), what='place_match').header.stamp.sec == 2
        assert node.recognizer.mask.kept.size == 200
