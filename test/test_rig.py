"""Rig geometry: what positions are of, the query robot's pose, recorded yaws, validation.

Expectations are worked by hand on the drawing of each rig (REP-103: x forward, y left).
"""

import math

import numpy as np
import pytest

from fmap_vpr.bags import messages as m
from fmap_vpr.bags.reader import read_bag_frames
from fmap_vpr.bags.writer import BagWriter
from fmap_vpr.database import ReferenceDatabase, append_session
from fmap_vpr.errors import DatabaseMismatchError, FmapVprError
from fmap_vpr.geo import enu_from_latlon, latlon_from_enu
from fmap_vpr.matching import PlaceMatch
from fmap_vpr.place_pose import (
    UNKNOWN_VARIANCE,
    AcceptedEstimate,
    estimate_pose,
    reference_yaws,
)
from fmap_vpr.position_messages import yaw_of
from fmap_vpr.positions import PositionFrame
from fmap_vpr.rig import (
    Pose2D,
    ReferenceRig,
    declare_offsets,
    resolve_geometry,
    rig_of_source,
    yaw_of_quaternion,
)


def _best(x, y, z=0.0):
    return [PlaceMatch(0, 0.9, 0.0, True, (float(x), float(y), float(z)))]


def _pose(rig, x, y, heading, camera=None, reference=None, z=0.0):
    geometry, notes = resolve_geometry(rig, camera, reference)
    est = estimate_pose(_best(x, y, z), sigma=1.0, threshold=0.1, heading=heading,
                        geometry=geometry)
    return est, geometry, notes


def test_one_rig_the_camera_offset_cancels():
    rig = rig_of_source('odometry', 'base_link', camera_offset=(1.2, 0.3, 0.4))
    est, geometry, notes = _pose(rig, 10.0, 20.0, 0.7, camera=(1.2, 0.3, 0.4))
    assert est.position == pytest.approx((10.0, 20.0, 0.0)) and est.yaw == pytest.approx(0.7)
    assert geometry.difference.is_identity and geometry.frame == 'base_link'
    # the database records no reference camera: the query rig is taken as the reference's
    est, geometry, notes = _pose(rig_of_source('pose'), 10.0, 20.0, 0.7, camera=(2.0, 1.0, 0.5))
    assert est.position == pytest.approx((10.0, 20.0, 0.0)) and est.yaw == pytest.approx(0.7)
    assert any('cancels' in n for n in notes)


def test_a_side_camera_on_the_query_robot_gives_its_base_pose():
    # reference robot at (10, 20) facing east, its camera 1 m ahead looking forward: the
    # camera was at (11, 20) facing east. The query robot's camera sits 0.5 m to its left
    # and looks left (yaw +90 deg); at the same view it is at (11, 20) facing east, so the
    # query robot faces south, its left is east, and its base is 0.5 m west of the camera:
    # (10.5, 20).
    rig = rig_of_source('odometry', 'base_link', camera_offset=(1.0, 0.0, 0.0))
    est, geometry, notes = _pose(rig, 10.0, 20.0, 0.0, camera=(0.0, 0.5, math.pi / 2))
    assert est.position == pytest.approx((10.5, 20.0, 0.0))
    assert est.yaw == pytest.approx(-math.pi / 2)
    assert any('differs' in n for n in notes)
    # the same with the reference camera declared on the node instead of recorded
    est2, _, notes = _pose(rig_of_source('odometry'), 10.0, 20.0, 0.0,
                           camera=(0.0, 0.5, math.pi / 2), reference=(1.0, 0.0, 0.0))
    assert est2.position == pytest.approx(est.position) and est2.yaw == pytest.approx(est.yaw)
    # a declared reference camera overrides the recorded one, and says so
    _, _, notes = _pose(rig, 0.0, 0.0, 0.0, reference=(0.5, 0.0, 0.0))
    assert any('overrides' in n for n in notes)


def test_gnss_antenna_offset_gives_base_link():
    # antenna 0.5 m behind base_link and 1.5 m up; the robot drives west (yaw pi): the
    # antenna is east of the base, so the base is 0.5 m west of it and 1.5 m lower
    rig = rig_of_source('navsat', 'gps', antenna_offset=(-0.5, 0.0, 1.5))
    est, geometry, _ = _pose(rig, 100.0, 50.0, math.pi, z=2.0)
    assert geometry.frame == 'base_link'
    assert est.position == pytest.approx((99.5, 50.0, 0.5))
    assert est.yaw == pytest.approx(math.pi)
    # no antenna offset: the antenna's own pose, said so
    est, geometry, notes = _pose(rig_of_source('navsat', 'gps'), 100.0, 50.0, math.pi)
    assert geometry.frame == 'gps' and est.position == pytest.approx((100.0, 50.0, 0.0))
    assert any('antenna' in n for n in notes)
    # unknown yaw: the 0.5 m lever's direction is unknown: its square adds to the variance
    est, _, _ = _pose(rig, 100.0, 50.0, None)
    assert est.position[:2] == pytest.approx((100.0, 50.0)) and est.yaw is None
    assert est.covariance[0, 0] == pytest.approx(1.0 + 0.25)
    assert est.covariance[5, 5] == UNKNOWN_VARIANCE


def test_old_database_applies_the_camera_offset_as_before():
    # positions taken as the camera's: camera 1 m ahead and 0.5 m left of base_link,
    # heading north: the base is 1 m south and 0.5 m east of the camera
    est, geometry, notes = _pose(None, 10.0, 20.0, math.pi / 2, camera=(1.0, 0.5, 0.0))
    assert est.position[:2] == pytest.approx((10.5, 19.0))
    assert est.yaw == pytest.approx(math.pi / 2)
    assert any('no rig geometry' in n for n in notes)


def test_pose2d_compose_and_inverse():
    a, b = Pose2D(1.0, 2.0, 0.5), Pose2D(-3.0, 0.25, -2.0)
    assert a.compose(a.inverse()).is_identity and a.inverse().compose(a).is_identity
    # (1, 2, 90 deg) then 1 m forward: (1, 3)
    c = Pose2D(1.0, 2.0, math.pi / 2).compose(Pose2D(1.0, 0.0, 0.0))
    assert (c.x, c.y, c.yaw) == pytest.approx((1.0, 3.0, math.pi / 2))
    ab = a.compose(b)
    back = ab.compose(b.inverse())
    assert (back.x, back.y, back.yaw) == pytest.approx((a.x, a.y, a.yaw))


@pytest.mark.parametrize('camera, reference, match', [
    ((0.5, 0.0), None, 'must hold 3 values'),
    ((0.5, 0.0, float('nan')), None, 'finite'),
    ((200.0, 0.0, 0.0), None, 'over 50 m'),
    ((0.1, 0.0, 90.0), None, 'radians'),
    (None, (0.0, 1500.0, 0.0), 'reference_camera_offset'),
])
def test_offsets_are_checked(camera, reference, match):
    with pytest.raises(FmapVprError, match=match):
        resolve_geometry(rig_of_source('pose'), camera, reference)


def test_rig_records_are_checked_and_round_trip():
    with pytest.raises(FmapVprError, match='antenna offset needs GNSS'):
        rig_of_source('odometry', antenna_offset=(0.0, 0.0, 1.0))
    with pytest.raises(FmapVprError, match='metric positions'):
        declare_offsets(None, camera_offset=(1.0, 0.0, 0.0))
    rig = declare_offsets(rig_of_source('navsat', 'gps'), (0.1, 0.2, 1.0), (1.0, 0.0, 0.1))
    assert rig == ReferenceRig('gps', 'navsat', (0.1, 0.2, 1.0), (1.0, 0.0, 0.1))
    assert ReferenceRig.from_dict(rig.to_dict()) == rig
    assert rig_of_source('pose').frame == 'base_link'
    assert rig_of_source('navsat').frame == 'gps'


def test_quaternion_yaw():
    for yaw in (0.3, -2.0, math.pi / 2):
        assert yaw_of_quaternion(0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)) \
            == pytest.approx(yaw)
    # roll 180 deg about x then yaw: a quaternion with x, y parts (upside-down robot)
    assert math.isnan(yaw_of_quaternion(0.0, 0.0, 0.0, 0.0))

    class Msg:
        class pose:
            class orientation:
                x = y = z = 0.0
                w = 1.0
    assert math.isnan(yaw_of(Msg))  # identity: what a source without orientation writes


def test_reference_yaws_prefer_the_recorded_ones():
    positions = np.column_stack([np.arange(6.0) * 3, np.zeros(6), np.zeros(6)])  # east
    recorded = np.array([0.5, np.nan, 0.5, np.nan, 0.5, np.nan])
    yaws = reference_yaws(positions, recorded)
    assert yaws == pytest.approx([0.5, 0.0, 0.5, 0.0, 0.5, 0.0])
    assert reference_yaws(positions) == pytest.approx(np.zeros(6))


def test_accepted_estimate_freshness():
    latest = AcceptedEstimate(max_age=2.0)
    assert latest.current(0.0) == (None, 'no accepted place yet')
    latest.update('pose', 10.0)
    assert latest.current(11.5) == ('pose', '')
    value, why = latest.current(12.6)
    assert value is None and '2.6 s old' in why
    with pytest.raises(FmapVprError):
        AcceptedEstimate(max_age=0.0)


def test_enu_inverse():
    origin = (-27.47, 153.03, 20.0)
    # 1 m east at the equator is 1 / a radians of longitude
    lat, lon, alt = latlon_from_enu(np.array([[1.0, 0.0, 0.0]]), (0.0, 0.0, 0.0))
    assert lon[0] == pytest.approx(math.degrees(1.0 / 6378137.0), rel=1e-6)
    assert lat[0] == pytest.approx(0.0, abs=1e-12) and alt[0] == pytest.approx(0.0, abs=1e-6)
    pts = np.array([[0.0, 0.0, 0.0], [1500.0, -800.0, 12.0], [-20000.0, 35000.0, -3.0]])
    lat, lon, alt = latlon_from_enu(pts, origin)
    assert enu_from_latlon(lat, lon, alt, origin) == pytest.approx(pts, abs=1e-6)
    frame = PositionFrame.enu(*origin)
    lat2, lon2, alt2 = frame.to_fix(pts)
    assert lat2 == pytest.approx(lat) and alt2 == pytest.approx(alt)
    with pytest.raises(FmapVprError, match='geodetic'):
        PositionFrame.metric().to_fix(pts)


def _db(n, rig, yaws=None, session=''):
    desc = np.random.default_rng(0).random((n, 4, 5)).astype(np.float32)
    positions = np.column_stack([np.arange(n) * 2.0, np.zeros(n), np.zeros(n)])
    return ReferenceDatabase(desc, {'backbone': 'b', 'layer': 'l'},
                             positions=positions, position_frame=PositionFrame.metric('odom'),
                             yaws=yaws, rig=rig, sessions=np.full(n, session) if session
                             else None)


def test_database_records_rig_and_yaws(tmp_path):
    rig = rig_of_source('odometry', 'base_footprint', camera_offset=(0.3, 0.0, 0.0))
    db = _db(4, rig, [0.1, np.nan, 0.3, 0.4])
    db.save(tmp_path / 'db.npz')
    back = ReferenceDatabase.load(tmp_path / 'db.npz')
    assert back.rig == rig
    np.testing.assert_array_equal(back.yaws, db.yaws)
    assert back.fingerprint == _db(4, None).fingerprint  # the references are the same
    # an old database (no rig, no yaws) loads as before
    _db(4, None).save(tmp_path / 'old.npz')
    old = ReferenceDatabase.load(tmp_path / 'old.npz')
    assert old.rig is None and old.yaws is None
    # sessions: yaws concatenate (NaN where a part has none); rigs must agree
    both = append_session(_db(4, rig, [0.1] * 4, 's1'), _db(2, rig), 's2')
    np.testing.assert_array_equal(both.yaws, [0.1] * 4 + [np.nan] * 2)
    assert both.rig == rig
    with pytest.raises(DatabaseMismatchError, match='rig'):
        append_session(_db(4, rig, None, 's1'), _db(2, rig_of_source('pose')), 's2')
    with pytest.raises(FmapVprError, match='yaws'):
        _db(4, rig, [0.0, 0.0])


def _bag(path, topic, msgtype, message, count=6, image_delay_ns=0):
    """A 10 Hz bag of ``count`` images and position messages ``message(i, stamp_ns)``."""
    with BagWriter(path) as writer:
        writer.add_topic('/camera/image_raw', m.IMAGE)
        writer.add_topic(topic, msgtype)
        for i in range(count):
            t = 10**9 + i * 10**8
            writer.write(topic, t, message(i, t))
            writer.write('/camera/image_raw', t + image_delay_ns, m.image_msg(
                np.full((32, 48, 3), 40 * i, np.uint8), t + image_delay_ns))
    return path


def test_bag_odometry_records_child_frame_and_yaws(tmp_path):
    t = m.typestore().types

    def odometry(i, stamp):
        yaw = 3.0 + 0.1 * i       # crosses +pi between samples 1 and 2
        header = t['std_msgs/msg/Header'](
            stamp=t['builtin_interfaces/msg/Time'](sec=stamp // 10**9, nanosec=stamp % 10**9),
            frame_id='odom')
        pose = t['geometry_msgs/msg/Pose'](
            position=t['geometry_msgs/msg/Point'](x=float(i), y=0.0, z=0.0),
            orientation=t['geometry_msgs/msg/Quaternion'](
                x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)))
        zero = t['geometry_msgs/msg/Vector3'](x=0.0, y=0.0, z=0.0)
        return m.serialize(t[m.ODOMETRY](
            header=header, child_frame_id='base_footprint',
            pose=t['geometry_msgs/msg/PoseWithCovariance'](pose=pose, covariance=np.zeros(36)),
            twist=t['geometry_msgs/msg/TwistWithCovariance'](
                twist=t['geometry_msgs/msg/Twist'](linear=zero, angular=zero),
                covariance=np.zeros(36))))

    # images half-way between the samples
    path = _bag(tmp_path / 'odom_bag', '/odom', m.ODOMETRY, odometry, image_delay_ns=5 * 10**7)
    frames = list(read_bag_frames(path))
    assert len(frames) == 6
    # half-way between 3.0 + 0.1 i and 3.0 + 0.1 (i + 1) on the circle, wrapped
    for i, f in enumerate(frames[:5]):
        want = math.atan2(math.sin(3.05 + 0.1 * i), math.cos(3.05 + 0.1 * i))
        assert f.yaw == pytest.approx(want, abs=1e-9)
        assert f.position[0] == pytest.approx(i + 0.5)
    assert frames[5].yaw is None  # after the last sample: never extrapolated
    from fmap_vpr.bags.reader import open_bag, position_track
    with open_bag(path) as reader:
        track = position_track(reader)
    assert track.tracked_frame == 'base_footprint'


@pytest.mark.slow  # describes images with a network
def test_build_db_records_the_antenna_and_camera_offsets(tmp_path, capsys):
    from fmap_vpr.cli import main

    from node_testing import TEST_BACKBONE, TEST_LAYER
    bag = _bag(tmp_path / 'gps_bag', '/gps/fix', m.NAVSAT_FIX, lambda i, t: m.navsat_msg(
        -27.5 + i * 1e-5, 153.0, 10.0, t, frame_id='gnss'))
    common = ['--backbone', TEST_BACKBONE, '--layer', TEST_LAYER, '--quiet']
    out = tmp_path / 'db.npz'
    assert main(['build-db', '--bag', str(bag), '--out', str(out), '--antenna-offset', '-0.5',
                 '0', '1.5', '--camera-offset', '1.0', '0', '0', *common]) == 0
    assert "rig: positions of 'gnss' (navsat), antenna at [-0.5, 0.0, 1.5]" in \
        capsys.readouterr().out
    db = ReferenceDatabase.load(out)
    assert db.rig == ReferenceRig('gnss', 'navsat', (-0.5, 0.0, 1.5), (1.0, 0.0, 0.0))
    assert db.yaws is None and db.position_frame.is_geodetic
    # an antenna offset of poses is refused, with the reason, and nothing is written
    poses = _bag(tmp_path / 'pose_bag', '/ground_truth/pose', m.POSE_STAMPED,
                 lambda i, t: m.pose_msg((i, 0.0, 0.0), t, 'map'), count=3)
    assert main(['build-db', '--bag', str(poses), '--out', str(tmp_path / 'x.npz'),
                 '--antenna-offset', '0', '0', '1', *common]) != 0
    assert 'antenna offset needs GNSS' in capsys.readouterr().err
    assert not (tmp_path / 'x.npz').exists()


# ------------------------------------------------------------------- positions CSV yaw
def test_positions_csv_yaw_column_reads_writes_and_old_files_load_as_before(tmp_path):
    from fmap_vpr.positions import (
        load_positions_with_frame,
        read_positions_csv,
        write_positions_csv,
    )
    path = write_positions_csv(tmp_path / 'p.csv', [[0, 0, 0], [2.5, -1, 0.25], [5, -2, 0]],
                               [0.5, np.nan, -3.0])
    # written by hand: millimetres, radians, an unknown yaw as an empty cell
    assert path.read_text() == ('index,x,y,z,yaw\n0,0.000,0.000,0.000,0.500000000\n'
                                '1,2.500,-1.000,0.250,\n2,5.000,-2.000,0.000,-3.000000000\n')
    positions, frame, yaws = load_positions_with_frame(path)
    np.testing.assert_allclose(positions, [[0, 0, 0], [2.5, -1, 0.25], [5, -2, 0]])
    np.testing.assert_array_equal(yaws, [0.5, np.nan, -3.0])
    assert frame.kind == 'metric'
    # a file without the column (every file written before it): the same positions, no yaw
    (tmp_path / 'old.csv').write_text('index,x,y\n0,0,0\n1,2.5,-1\n')
    old = read_positions_csv(tmp_path / 'old.csv')
    assert old.yaw is None and old.xyz.tolist() == [[0, 0, 0], [2.5, -1, 0]]
    assert write_positions_csv(tmp_path / 'xy.csv', [[1, 2]]).read_text() == \
        'index,x,y\n0,1.000,2.000\n'
    # lat/lon files: the yaw is ENU's (counter-clockwise from east), kept as given
    (tmp_path / 'll.csv').write_text('lat,lon,yaw\n-27.5,153.0,1.5708\n-27.5,153.00001,\n')
    _, frame, yaws = load_positions_with_frame(tmp_path / 'll.csv')
    assert frame.is_geodetic and yaws[0] == pytest.approx(1.5708) and math.isnan(yaws[1])
    # degrees by mistake, and a non-number, name the line
    (tmp_path / 'deg.csv').write_text('x,y,yaw\n0,0,0\n1,0,90\n')
    with pytest.raises(FmapVprError, match=r'deg.csv:3: yaw 90.0 is out of range .*radians'):
        read_positions_csv(tmp_path / 'deg.csv')
    (tmp_path / 'nan.csv').write_text('x,y,yaw\n0,0,east\n')
    with pytest.raises(FmapVprError, match=r"nan.csv:2: non-numeric value 'east' in column"):
        read_positions_csv(tmp_path / 'nan.csv')
    with pytest.raises(FmapVprError, match='2 yaws for 1 positions'):
        write_positions_csv(tmp_path / 'bad.csv', [[0, 0]], [0.0, 1.0])


@pytest.mark.slow  # describes images with a network
def test_a_positions_csv_yaw_is_the_reference_yaw_of_place_pose(extractor, tmp_path):
    import cv2

    from fmap_vpr.describe import database_from_images
    from fmap_vpr.positions import write_positions_csv
    folder = tmp_path / 'refs'
    folder.mkdir()
    for i in range(3):
        cv2.imwrite(str(folder / f'{i:03d}.png'), np.full((32, 32, 3), 60 * i, np.uint8))
    # driving east along x, the camera looking north (yaw recorded pi/2), one unknown
    csv = write_positions_csv(tmp_path / 'p.csv', [[0, 0], [1, 0], [2, 0]],
                              [math.pi / 2, np.nan, math.pi / 2])
    db = database_from_images(extractor, folder, csv, progress=False)
    np.testing.assert_allclose(db.yaws, [math.pi / 2, np.nan, math.pi / 2], atol=1e-9)
    # recorded where given, the track heading (east) where not
    assert reference_yaws(db.positions, db.yaws) == pytest.approx([math.pi / 2, 0.0,
                                                                   math.pi / 2])
    # without the column: nothing recorded, as before
    plain = database_from_images(extractor, folder,
                                 write_positions_csv(tmp_path / 'q.csv', [[0, 0], [1, 0],
                                                                         [2, 0]]),
                                 progress=False)
    assert plain.yaws is None


def test_candidate_poses_are_the_poses_place_pose_would_publish():
    from std_msgs.msg import Header

    from fmap_vpr.ros.place_messages import candidates_pose_array
    # the side camera of test_a_side_camera_on_the_query_robot_gives_its_base_pose:
    # reference camera 1 m ahead, query camera 0.5 m left looking left. difference =
    # (1, 0, 0) o inverse(0, 0.5, pi/2) = (1, 0, 0) o (-0.5, 0, -pi/2) = (0.5, 0, -pi/2).
    rig = rig_of_source('odometry', 'base_link', camera_offset=(1.0, 0.0, 0.0))
    geometry, _ = resolve_geometry(rig, (0.0, 0.5, math.pi / 2))
    candidates = [PlaceMatch(0, 0.9, 0.0, True, (10.0, 20.0, 0.0)),   # facing east
                  PlaceMatch(1, 0.8, 0.5, False, (0.0, 0.0, 0.0)),    # facing north
                  PlaceMatch(2, 0.7, 0.9, False, (5.0, 5.0, 0.0))]    # yaw unknown
    headings = np.array([0.0, math.pi / 2, np.nan])
    msg = candidates_pose_array(Header(), candidates, 'map', headings, geometry)

    def planar(pose):
        return (pose.position.x, pose.position.y,
                2 * math.atan2(pose.orientation.z, pose.orientation.w))
    # east: base 0.5 m ahead of the tracked point, facing south; north: 0.5 m north,
    # facing east; unknown yaw: the position as it is, no orientation
    assert planar(msg.poses[0]) == pytest.approx((10.5, 20.0, -math.pi / 2))
    assert planar(msg.poses[1]) == pytest.approx((0.0, 0.5, 0.0), abs=1e-12)
    assert planar(msg.poses[2]) == pytest.approx((5.0, 5.0, 0.0))
    assert msg.poses[2].orientation.w == 1.0
    # the best's pose is place_pose's
    est = estimate_pose(candidates[:1], sigma=1.0, threshold=0.1, heading=0.0,
                        geometry=geometry)
    assert planar(msg.poses[0]) == pytest.approx((*est.position[:2], est.yaw))
    # one rig: the tracked poses as they are
    same = candidates_pose_array(Header(), candidates, 'map', headings,
                                 resolve_geometry(rig, (1.0, 0.0, 0.0))[0])
    assert planar(same.poses[1]) == pytest.approx((0.0, 0.0, math.pi / 2))
