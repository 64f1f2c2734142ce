"""recognition_node's navigation outputs in-process: place_pose, place_fix, ~/relocalize.

Real Gardens Point frames against the node tests' database, given a rig and recorded yaws;
the poses are checked against the geometry worked by hand (see test_rig.py).
"""

import math
import time

import numpy as np
import pytest
from geometry_msgs.msg import PoseWithCovarianceStamped
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import Image, NavSatFix, PointCloud2
from std_srvs.srv import Trigger

from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.errors import StartupError
from fmap_vpr.ros.images import rgb_to_image
from fmap_vpr.ros.nav_outputs import INITIALPOSE_QOS
from fmap_vpr.ros.place_match import decode_place_match
from fmap_vpr.ros.recognition_node import RecognitionNode

from node_testing import UTM_FRAME, Collector, executor_with, header, spin_until, wait_for

# In-process ROS graphs with real data: not in the fast tier.
pytestmark = pytest.mark.slow


def _params(**kwargs):
    return [Parameter(k, value=v) for k, v in kwargs.items()]


@pytest.fixture(scope='module')
def rig_db(databases, tmp_path_factory):
    """The UTM node-test database recorded by odometry facing north, camera 1 m ahead."""
    from fmap_vpr.rig import rig_of_source
    db = ReferenceDatabase.load(databases['utm'])
    assert db.position_frame == UTM_FRAME
    db.yaws = np.full(len(db), math.pi / 2)
    db.rig = rig_of_source('odometry', 'base_link', camera_offset=(1.0, 0.0, 0.0))
    path = tmp_path_factory.mktemp('nav') / 'rig_db.npz'
    db.save(path)
    return path


def _call(ex, client):
    return wait_for(ex, client.call_async(Trigger.Request()), what='relocalize')


def test_accepted_poses_fixes_and_relocalize(context, rig_db, night):
    db = ReferenceDatabase.load(rig_db)
    # the query robot's camera sits on base_link, looking forward: the reference camera was
    # 1 m ahead (north) of the reference base, so the query base is 1 m north of it
    node = RecognitionNode(context=context, parameter_overrides=_params(
        reference_db=str(rig_db), threshold=1.0, sequence_length=0, window=5,
        camera_offset=[0.0, 0.0, 0.0], relocalize_max_age=1.0))
    client = Node('client', context=context)
    image_pub = client.create_publisher(Image, 'image', qos_profile_sensor_data)
    matches, poses, fixes, initial = Collector(), Collector(), Collector(), Collector()
    client.create_subscription(PointCloud2, 'place_match', matches, 10)
    client.create_subscription(PoseWithCovarianceStamped, 'place_pose', poses, 10)
    client.create_subscription(NavSatFix, 'place_fix', fixes, 10)
    client.create_subscription(PoseWithCovarianceStamped, 'initialpose', initial,
                               INITIALPOSE_QOS)
    relocalize = client.create_client(Trigger, '/recognition_node/relocalize')
    with executor_with(context, node, client) as ex:
        assert relocalize.wait_for_service(timeout_sec=10)
        first = _call(ex, relocalize)
        assert not first.success and first.message == 'no accepted place yet'
        spin_until(ex, lambda: image_pub.get_subscription_count() > 0, what='discovery')
        for k, i in enumerate((12, 20, 28)):
            image_pub.publish(rgb_to_image(night[i], header(100.0 + i)))
            wait_for(ex, matches.future(k + 1), what=f'place_match {i}')
        spin_until(ex, lambda: len(poses.messages) == 3 and len(fixes.messages) == 3,
                   what='place_pose and place_fix')
        for match, pose, fix in zip(matches.messages, poses.messages, fixes.messages):
            best = decode_place_match(match)[0]
            assert best.accepted  # threshold 1 accepts every best
            x, y, _ = db.positions[best.reference_index]
            p = pose.pose.pose
            assert pose.header.stamp == match.header.stamp
            assert (p.position.x, p.position.y) == pytest.approx((x, y + 1.0))
            assert 2 * math.atan2(p.orientation.z, p.orientation.w) == \
                pytest.approx(math.pi / 2)
            # the fix is the same place: back through the frame's forward conversion
            assert fix.header.stamp == match.header.stamp and fix.header.frame_id == \
                'base_link'
            assert fix.status.status == 0
            back = UTM_FRAME.from_latlon(fix.latitude, fix.longitude, fix.altitude)[0]
            assert back[:2] == pytest.approx((x, y + 1.0), abs=1e-4)
            assert fix.position_covariance[0] == pytest.approx(pose.pose.covariance[0])
        answer = _call(ex, relocalize)
        assert answer.success, answer.message
        spin_until(ex, lambda: len(initial.messages) == 1, what='initialpose')
        got = initial.messages[0]
        assert got.header.frame_id == 'vpr_map'
        assert got.header.stamp == poses.messages[-1].header.stamp
        assert list(got.pose.covariance) == list(poses.messages[-1].pose.covariance)
        assert got.pose.pose.position.x == poses.messages[-1].pose.pose.position.x
        # no frame since: after relocalize_max_age the estimate is stale
        deadline = time.monotonic() + 1.2
        spin_until(ex, lambda: time.monotonic() > deadline, timeout=5.0,
                   what='the estimate to age')
        stale = _call(ex, relocalize)
        assert not stale.success and 'old' in stale.message
        assert len(initial.messages) == 1


def test_rejected_decisions_publish_no_pose(context, rig_db, night):
    node = RecognitionNode(context=context, parameter_overrides=_params(
        reference_db=str(rig_db), threshold=1e-9, sequence_length=0))
    client = Node('client', context=context)
    image_pub = client.create_publisher(Image, 'image', qos_profile_sensor_data)
    matches, poses = Collector(), Collector()
    client.create_subscription(PointCloud2, 'place_match', matches, 10)
    client.create_subscription(PoseWithCovarianceStamped, 'place_pose', poses, 10)
    relocalize = client.create_client(Trigger, '/recognition_node/relocalize')
    with executor_with(context, node, client) as ex:
        spin_until(ex, lambda: image_pub.get_subscription_count() > 0, what='discovery')
        for k, i in enumerate((12, 20)):
            image_pub.publish(rgb_to_image(night[i], header(100.0 + i)))
            wait_for(ex, matches.future(k + 1), what=f'place_match {i}')
        assert not any(decode_place_match(msg)[0].accepted for msg in matches.messages)
        answer = _call(ex, relocalize)
        assert not answer.success and answer.message == 'no accepted place yet'
        assert poses.messages == []


@pytest.mark.parametrize('overrides, match', [
    ({'camera_offset': [250.0, 0.0, 0.0]}, 'camera_offset .* over 50 m'),
    ({'camera_offset': [0.2, 0.0, 90.0]}, 'radians'),
    ({'reference_camera_offset': [0.0, float('nan'), 0.0]}, 'finite'),
    ({'map_frame': '/vpr map'}, 'map_frame'),
    ({'relocalize_max_age': 0.0}, 'relocalize_max_age'),
])
def test_geometry_parameters_are_checked_at_start_up(context, rig_db, overrides, match):
    with pytest.raises(StartupError, match=match):
        RecognitionNode(context=context, parameter_overrides=_params(
            reference_db=str(rig_db), **overrides)).destroy_node()
