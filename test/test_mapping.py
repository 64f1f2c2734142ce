"""Mapping: keyframes, incremental maps of several sessions, and the mapping node."""

from pathlib import Path

import cv2
import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.lifecycle import TransitionCallbackReturn
from rclpy.parameter import Parameter

from fmap_vpr.bags import messages as m
from fmap_vpr.bags.describe import describe_bag
from fmap_vpr.bags.metadata import FRAME_INDICES_KEY, encode_frame_indices
from fmap_vpr.bags.writer import BagWriter
from fmap_vpr.database import ReferenceDatabase, append_session
from fmap_vpr.errors import DatabaseMismatchError
from fmap_vpr.extractor import FeatureExtractor
from fmap_vpr.mapping import KeyframeRule, KeyframeSelector, MapBuilder
from fmap_vpr.positions import PositionFrame
from fmap_vpr.rig import ReferenceRig
from fmap_vpr.ros.mapping_node import ManagedMappingNode, MappingNode
from fmap_vpr.ros.player import BagPlayer

from node_testing import TEST_BACKBONE, TEST_LAYER, gardens_point_images, spin_until

# In-process ROS graphs and node processes: not in the fast tier.
pytestmark = pytest.mark.slow

N = 24
T0 = 100 * 10**9
DT = 10**8           # 10 Hz camera
STEP = 1.0           # metres per frame


# --------------------------------------------------------------------------- core
def test_keyframes_every_spacing_metres_of_path():
    sel = KeyframeSelector(KeyframeRule(spacing=2.5))
    picked = [i for i in range(12) if not sel.offer(i * 0.1, np.array([i * 1.0, 0, 0]))]
    assert picked == [0, 3, 6, 9]
    assert sel.skipped['spacing'] == 8
    assert sel.distance == pytest.approx(9.0)
    # A stationary robot adds nothing; frames at or before the last keyframe are skipped.
    assert sel.offer(1.2, np.array([11.0, 0, 0])) == 'spacing'
    assert sel.offer(0.5, np.array([20.0, 0, 0])) == 'mapped_already'


def test_keyframes_by_time_or_count_without_positions():
    by_time = KeyframeSelector(KeyframeRule(period=0.25))
    assert [i for i in range(10) if not by_time.offer(i * 0.1, None)] == [0, 3, 6, 9]
    by_count = KeyframeSelector(KeyframeRule(every=4))
    assert [i for i in range(10) if not by_count.offer(i * 0.1, None)] == [0, 4, 8]


def _db(n, x0=0.0, frame=None, meta=None, session=''):
    rng = np.random.default_rng(n)
    pos = np.column_stack([x0 + np.arange(n), np.zeros(n), np.zeros(n)])
    return ReferenceDatabase(rng.random((n, 4, 5), dtype=np.float32),
                             meta or {'backbone': 'b', 'layer': 'l', 'num_maps': 4},
                             np.arange(n) * 1.0, np.arange(n), pos,
                             frame or PositionFrame.metric('map'),
                             sessions=np.full(n, session))


def test_append_session_keeps_each_reference_and_refuses_another_frame(tmp_path):
    teach = _db(5)
    both = append_session(teach, _db(3, 100.0), 'evening')
    assert both.session_names == ['session0', 'evening']
    assert both.session_ids().tolist() == [0] * 5 + [1] * 3
    both.save(tmp_path / 'db.npz')
    back = ReferenceDatabase.load(tmp_path / 'db.npz')
    assert back.sessions.tolist() == ['session0'] * 5 + ['evening'] * 3
    assert back.positions[5:, 0].tolist() == [100.0, 101.0, 102.0]
    assert back.fingerprint == both.fingerprint != teach.fingerprint
    with pytest.raises(DatabaseMismatchError, match="metric frame 'odom'"):
        append_session(teach, _db(3, frame=PositionFrame.metric('odom')), 'night')
    with pytest.raises(DatabaseMismatchError, match='ENU'):
        append_session(_db(2, frame=PositionFrame.enu(-27.5, 153.0)),
                       _db(2, frame=PositionFrame.enu(-27.6, 153.0)), 'night')
    with pytest.raises(DatabaseMismatchError, match='already'):
        append_session(both, _db(1), 'evening')
    # A database of one unnamed session keeps the fingerprint it had before sessions.
    plain = _db(5)
    plain.sessions = None
    plain.__post_init__()
    assert plain.fingerprint == teach.fingerprint


def test_builder_continues_the_last_session_and_appends_a_new_one(tmp_path):
    meta = {'backbone': 'b', 'layer': 'l', 'num_maps': 4}
    frame = PositionFrame.metric('map')
    path = tmp_path / 'map.npz'
    first = MapBuilder(meta, frame, 'day')
    rows = np.random.default_rng(0).random((6, 4, 5), dtype=np.float32)
    for i in range(3):
        first.add(rows[i], i * 1.0, i, np.array([i, 0.0, 0.0]))
    first.save(path)
    assert first.save(path) is None            # nothing new: not written again
    again = MapBuilder(meta, frame, 'day', ReferenceDatabase.load(path))
    assert again.last_keyframe[0] == 2.0 and again.stored_distance == 2.0
    for i in range(3, 6):
        again.add(rows[i], i * 1.0, i, np.array([i, 0.0, 0.0]))
    again.save(path)
    night = MapBuilder(meta, frame, 'night', ReferenceDatabase.load(path))
    night.add(rows[0], 50.0, 0, np.array([0.0, 1.0, 0.0]))
    db = night.save(path)
    assert db.sessions.tolist() == ['day'] * 6 + ['night']
    np.testing.assert_array_equal(db.descriptors[:6], rows)
    with pytest.raises(DatabaseMismatchError, match='share one frame'):
        MapBuilder(meta, PositionFrame.metric('odom'), 'rain', ReferenceDatabase.load(path))
    with pytest.raises(DatabaseMismatchError, match='only the last session'):
        MapBuilder(meta, frame, 'day', ReferenceDatabase.load(path))


def test_builder_keeps_each_keyframes_local_descriptors_across_sessions(tmp_path):
    """Continued (one session), appended, continued after another session: every row keeps
    the local descriptors it was added with; a keyframe without them is refused."""
    from fmap_vpr.errors import FmapVprError
    from fmap_vpr.mapping import map_local_layer
    from fmap_vpr.rerank import DEFAULT_LOCAL_LAYER

    meta = {'backbone': 'b', 'layer': 'l', 'num_maps': 4}
    frame = PositionFrame.metric('map')
    path = tmp_path / 'map.npz'
    rng = np.random.default_rng(1)
    rows = rng.random((9, 4, 5), dtype=np.float32)
    local = rng.random((9, 2, 3, 4)).astype(np.float16)
    plan = [('day', range(0, 3)), ('day', range(3, 5)), ('night', range(5, 7)),
            ('night', range(7, 9))]
    for session, idx in plan:
        existing = ReferenceDatabase.load(path) if path.exists() else None
        builder = MapBuilder(meta, frame, session, existing, local_layer='x')
        for i in idx:
            builder.add(rows[i], 10.0 * i, i, np.array([i, 0.0, 0.0]), local=local[i])
        builder.save(path)
    db = ReferenceDatabase.load(path)
    assert db.sessions.tolist() == ['day'] * 5 + ['night'] * 4 and db.local_layer == 'x'
    np.testing.assert_array_equal(db.local, local)
    np.testing.assert_array_equal(db.descriptors, rows)
    with pytest.raises(FmapVprError, match='must have local descriptors of x'):
        MapBuilder(meta, frame, 'night', db, local_layer='x').add(
            rows[0], 100.0, 9, np.array([9.0, 0.0, 0.0]))
    with pytest.raises(DatabaseMismatchError, match='of x, the new session of no layer'):
        MapBuilder(meta, frame, 'rain', db)
    # auto: the map's own layer, else the default network's; a layer named is checked
    assert map_local_layer('auto', 'efficientnet_lite0') == (DEFAULT_LOCAL_LAYER, '')
    assert map_local_layer('auto', 'mobilenet_v2') == (
        '', 'no local descriptors stored with mobilenet_v2 (auto stores those of '
        'efficientnet_lite0)')
    assert map_local_layer('auto', 'efficientnet_lite0', db) == ('x', '')
    assert map_local_layer('auto', 'mobilenet_v2', db) == ('x', '')  # whatever the network
    assert map_local_layer('none', 'efficientnet_lite0') == ('', '')
    assert map_local_layer('conv2', 'mobilenet_v2') == ('features.11.conv.0', '')
    with pytest.raises(DatabaseMismatchError, match='of x, the new session of _blocks.9'):
        map_local_layer(DEFAULT_LOCAL_LAYER, 'efficientnet_lite0', db)


# --------------------------------------------------------------------------- node
@pytest.fixture(scope='module')
def teach_bag(gp, tmp_path_factory):
    """Real frames (Gardens Point day, 320x180) with poses 1 m apart in 'map', 10 Hz.

    The poses carry a yaw (:func:`_yaw`), which the map records.
    """
    out = tmp_path_factory.mktemp('mapping') / 'teach'
    frames = [cv2.resize(f, (320, 180), interpolation=cv2.INTER_AREA)
              for f in gardens_point_images(gp / 'day_right', range(N))]
    with BagWriter(out) as writer:
        writer.add_topic('/camera/image_raw', m.IMAGE)
        writer.add_topic('/pose', m.POSE_STAMPED)
        for i, rgb in enumerate(frames):
            writer.write('/camera/image_raw', T0 + i * DT, m.image_msg(rgb, T0 + i * DT))
            writer.write('/pose', T0 + i * DT + 1, m.pose_msg(
                (i * STEP, 0.5 * i, 0.0), T0 + i * DT, 'map', m.quaternion_from_rpy(
                    0.0, 0.0, _yaw(i))))
    return out, frames


def _yaw(i):
    return 0.46 + 0.01 * i


def _map(context, bag, output, stop_after=None, node_class=MappingNode, **params):
    """Play ``bag`` into a mapping node, stop the node; return its status at the end."""
    overrides = {'output_db': str(output), 'backbone': TEST_BACKBONE, 'layer': TEST_LAYER,
                 'position_topic': '/pose', 'keyframe_spacing': 2.5, 'save_period': 60.0,
                 'num_threads': 1, **params}
    node = node_class(context=context, parameter_overrides=[
        Parameter(k, value=v) for k, v in overrides.items()])
    if node_class is ManagedMappingNode:
        assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
        assert node._image_sub is None and node.builder is None   # inactive, no frame yet
        assert node.trigger_activate() == TransitionCallbackReturn.SUCCESS
    player_node = rclpy.create_node('mapping_test_player', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    executor.add_node(player_node)
    try:
        topics = ['/camera/image_raw'] if params.get('position_source') == 'none' else None
        player = BagPlayer(bag, player_node, rate=0.0, qos_depth=0, duration=stop_after,
                           topics=topics, remap={'/camera/image_raw': '/image'},
                           wait_for_subscribers=20.0)
        player.start()
        spin_until(executor, lambda: player.done, timeout=60)

        def received():
            s = node.status()
            return s['images_in'] + s['positions_in'] + s['rejected_positions'] == \
                player.published
        spin_until(executor, received, timeout=60)
        if node_class is ManagedMappingNode:
            assert node.trigger_deactivate() == TransitionCallbackReturn.SUCCESS
            assert node._image_sub is None
            assert node.trigger_cleanup() == TransitionCallbackReturn.SUCCESS  # writes it
            assert output.is_file() and not node._configured
    finally:
        executor.shutdown()
        node.destroy_node()          # describes what is in hand and writes output_db
        player_node.destroy_node()
    return node.status()


def _keyframe_bag(out, frames, picked):
    """A bag of the frames ``picked`` (their indices recorded) and the whole pose track."""
    with BagWriter(out) as writer:
        writer.add_topic('/camera/image_raw', m.IMAGE)
        writer.add_topic('/pose', m.POSE_STAMPED)
        writer.set_custom_data(FRAME_INDICES_KEY, encode_frame_indices(picked))
        for i in range(N):
            if i in picked:
                writer.write('/camera/image_raw', T0 + i * DT,
                             m.image_msg(frames[i], T0 + i * DT))
            writer.write('/pose', T0 + i * DT + 1, m.pose_msg(
                (i * STEP, 0.5 * i, 0.0), T0 + i * DT, 'map', m.quaternion_from_rpy(
                    0.0, 0.0, _yaw(i))))
    return out


def test_node_map_equals_build_db_of_the_same_keyframes(context, teach_bag, tmp_path):
    bag, frames = teach_bag
    status = _map(context, bag, tmp_path / 'live.npz')
    live = ReferenceDatabase.load(tmp_path / 'live.npz')
    picked = [int(i) for i in live.indices]
    assert picked == list(range(0, N, 3))       # 1.118 m of path per frame, 2.5 m spacing
    assert status['skipped_spacing'] == N - len(picked)
    assert status['distance_mapped'] == pytest.approx(np.hypot(21, 10.5), abs=1e-3)
    # A bag of exactly those keyframes (and the whole pose track) through build-db --bag.
    kept = _keyframe_bag(tmp_path / 'keyframes', frames, picked)
    describe_bag(FeatureExtractor(TEST_BACKBONE, TEST_LAYER), kept,
                 progress=False).save(tmp_path / 'built.npz')
    built = ReferenceDatabase.load(tmp_path / 'built.npz')
    np.testing.assert_array_equal(live.stamps, built.stamps)
    np.testing.assert_array_equal(live.indices, built.indices)
    np.testing.assert_allclose(live.positions, built.positions, rtol=0, atol=1e-9)
    assert live.position_frame == built.position_frame == PositionFrame.metric('map')
    # both record the poses' yaws and that the positions are base_link's
    np.testing.assert_allclose(live.yaws, [_yaw(i) for i in picked], rtol=0, atol=1e-12)
    np.testing.assert_allclose(built.yaws, live.yaws, rtol=0, atol=1e-12)
    assert live.rig == built.rig == ReferenceRig('base_link', 'pose')
    np.testing.assert_allclose(live.descriptors, built.descriptors, rtol=1e-5, atol=1e-6)
    strip = ('source', 'fingerprint')
    assert {k: v for k, v in live.metadata.items() if k not in strip} == \
        {k: v for k, v in built.metadata.items() if k not in strip}


def test_node_restarted_on_its_map_continues_it(context, teach_bag, tmp_path):
    bag, _ = teach_bag
    whole = tmp_path / 'whole.npz'
    _map(context, bag, whole)
    parts = tmp_path / 'parts.npz'
    _map(context, bag, parts, stop_after=1.15)  # frames 0..11, then the node stops
    first = ReferenceDatabase.load(parts)
    assert first.indices.tolist() == [0, 3, 6, 9]
    status = _map(context, bag, parts)          # the whole bag again, from its start
    assert status['skipped_mapped_already'] == 10   # frames 0..9 were mapped already
    a, b = ReferenceDatabase.load(whole), ReferenceDatabase.load(parts)
    np.testing.assert_array_equal(a.indices, b.indices)
    np.testing.assert_array_equal(a.stamps, b.stamps)
    np.testing.assert_allclose(a.descriptors, b.descriptors, rtol=1e-6, atol=1e-7)
    # Another session appends; a session in another pose frame is refused at its first pose.
    status = _map(context, bag, parts, session='second')
    c = ReferenceDatabase.load(parts)
    assert c.session_names == ['session0', 'second'] and len(c) == 2 * len(a)


def test_build_db_append_adds_a_session_and_refuses_another_frame(teach_bag, tmp_path,
                                                                  capsys):
    from fmap_vpr.cli import main
    bag, frames = teach_bag
    out = str(tmp_path / 'db.npz')
    common = ['--backbone', TEST_BACKBONE, '--layer', TEST_LAYER, '--quiet']
    assert main(['build-db', '--bag', str(bag), '--out', out, '--session', 'day', *common]) == 0
    assert main(['build-db', '--bag', str(bag), '--out', out, '--append', '--session',
                 'dusk', '--quiet']) == 0
    db = ReferenceDatabase.load(out)
    assert db.sessions.tolist() == ['day'] * N + ['dusk'] * N
    np.testing.assert_array_equal(db.descriptors[:N], db.descriptors[N:])
    assert 'sessions: day 24, dusk 24' in capsys.readouterr().out
    odom = tmp_path / 'odom'
    with BagWriter(odom) as writer:
        writer.add_topic('/camera/image_raw', m.IMAGE)
        writer.add_topic('/pose', m.POSE_STAMPED)
        for i in range(3):
            writer.write('/camera/image_raw', T0 + i * DT, m.image_msg(frames[i], T0 + i * DT))
            writer.write('/pose', T0 + i * DT, m.pose_msg((i, 0.0, 0.0), T0 + i * DT, 'odom'))
    assert main(['build-db', '--bag', str(odom), '--out', out, '--append', '--session',
                 'night', '--quiet']) == 1
    assert "metric frame 'odom'" in capsys.readouterr().err
    assert len(ReferenceDatabase.load(out)) == 2 * N      # nothing lost


def test_build_db_append_keeps_the_stored_descriptor_dtype(teach_bag, tmp_path, capsys):
    from fmap_vpr.cli import main
    from fmap_vpr.database import stored_descriptor_dtype
    bag, _ = teach_bag
    out = str(tmp_path / 'half.npz')
    common = ['--backbone', TEST_BACKBONE, '--layer', TEST_LAYER, '--quiet']
    assert main(['build-db', '--bag', str(bag), '--out', out, '--session', 'day',
                 '--descriptor-dtype', 'float16', *common]) == 0
    assert stored_descriptor_dtype(out) == 'float16'
    assert main(['build-db', '--bag', str(bag), '--out', out, '--append', '--session',
                 'dusk', '--quiet']) == 0
    assert stored_descriptor_dtype(out) == 'float16'
    mapped = ReferenceDatabase.load(out, mmap=True)
    assert mapped.descriptors.dtype == np.float16 and len(mapped) == 2 * N
    np.testing.assert_array_equal(mapped.descriptors[:N], mapped.descriptors[N:])
    assert main(['build-db', '--bag', str(bag), '--out', out, '--append', '--session',
                 'night', '--descriptor-dtype', 'float32', '--quiet']) == 0
    assert stored_descriptor_dtype(out) == 'float32'
    assert 'maps, float32 (' in capsys.readouterr().out


def test_managed_node_maps_between_activate_and_cleanup(context, teach_bag, tmp_path):
    out = tmp_path / 'managed.npz'
    _map(context, teach_bag[0], out, node_class=ManagedMappingNode)
    assert ReferenceDatabase.load(out).indices.tolist() == list(range(0, N, 3))


def test_node_process_killed_and_restarted_completes_the_map(teach_bag, tmp_path):
    """mapping_node with the shipped St Lucia config, fed by `fmap-vpr play` processes."""
    import os
    import signal
    import subprocess
    import sys

    from fmap_vpr.ros.launcher import NodeProcess
    _, frames = teach_bag
    bag = tmp_path / 'gps_teach'
    with BagWriter(bag) as writer:
        writer.add_topic('/camera/image_raw', m.IMAGE)
        writer.add_topic('/gps/fix', m.NAVSAT_FIX)
        for i, rgb in enumerate(frames):
            t = T0 + i * DT
            writer.write('/camera/image_raw', t, m.image_msg(rgb, t))
            writer.write('/gps/fix', t + 1, m.navsat_msg(-27.5 + i / 111_320, 153.0, 0.0, t))
    out = tmp_path / 'map.npz'
    config = Path(__file__).resolve().parents[1] / 'config' / 'st_lucia.yaml'
    args = ['--params-file', str(config), '-p', f'output_db:={out}',
            '-p', f'backbone:={TEST_BACKBONE}', '-p', f'layer:={TEST_LAYER}',
            '-p', 'keyframe_spacing:=2.5', '-p', 'save_period:=0.2', '-p', 'num_threads:=1',
            '-r', 'image:=/camera/image_raw']
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')

    def play(rate):
        return subprocess.Popen(
            [sys.executable, '-m', 'fmap_vpr.cli', 'play', str(bag), '--rate', str(rate),
             '--topics', '/camera/image_raw', '/gps/fix', '--wait-for-subscribers', '60'],
            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    first = NodeProcess('mapping_node', args)
    try:
        first.wait_for_line('ready: mapping')
        player = play(0.5)
        first.wait_for_line(f'saved {out} (period)')
        first.proc.send_signal(signal.SIGKILL)
        first.wait(30)
        player.wait(120)
    finally:
        first.stop()
    kept = ReferenceDatabase.load(out)           # the file on disk always loads
    assert 1 <= len(kept) <= N // 3 + 1
    second = NodeProcess('mapping_node', args)
    try:
        second.wait_for_line('continuing session (unnamed) after')
        assert play(2.0).wait(120) == 0
        second.wait_for_line(f'saved {out} (period): {N // 3} references')
    finally:
        assert second.stop() == 0
    final = ReferenceDatabase.load(out)
    assert final.indices.tolist() == list(range(0, N, 3))
    np.testing.assert_array_equal(final.descriptors[:len(kept)], kept.descriptors)
    assert final.position_frame == PositionFrame.enu(-27.5, 153.0, 0.0)
    np.testing.assert_allclose(final.positions[:, 1], final.indices, rtol=0.01)  # ~1 m north


def test_node_without_positions_takes_every_nth_frame(context, teach_bag, tmp_path):
    out = tmp_path / 'route.npz'
    status = _map(context, teach_bag[0], out, position_source='none', keyframe_every=5)
    db = ReferenceDatabase.load(out)
    assert db.indices.tolist() == [0, 5, 10, 15, 20] and db.positions is None
    assert status['skipped_every'] == N - 5 and status['positions_in'] == 0


def test_configure_cleanup_cycles_leave_nothing_behind(context, tmp_path):
    """Configure/cleanup cycles of a managed mapping node: the same publishers, timers,
    services and threads each time."""
    import threading
    node = ManagedMappingNode(context=context, parameter_overrides=[
        Parameter(k, value=v) for k, v in {
            'output_db': str(tmp_path / 'map.npz'), 'backbone': TEST_BACKBONE,
            'layer': TEST_LAYER, 'position_source': 'none', 'num_threads': 1}.items()])

    def handles():
        return (len(list(node.publishers)), len(list(node.timers)), len(list(node.services)),
                threading.active_count())
    try:
        assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
        assert node.trigger_cleanup() == TransitionCallbackReturn.SUCCESS
        before = handles()
        for _ in range(5):
            assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
            assert node.trigger_cleanup() == TransitionCallbackReturn.SUCCESS
        assert handles() == before
    finally:
        node.destroy_node()


@pytest.mark.parametrize('params, match', [
    ({'position_source': 'pose', 'antenna_offset': [0.0, 0.0, 1.5]}, 'antenna offset needs GNSS'),
    ({'position_source': 'navsat', 'antenna_offset': [0.0, 0.0, 1500.0]}, 'over 50 m'),
    ({'position_source': 'odometry', 'camera_offset': [0.3, 0.0, 180.0]}, 'radians'),
    ({'position_source': 'none', 'camera_offset': [0.3, 0.0, 0.0]}, 'metric positions'),
])
def test_node_checks_the_rig_geometry_at_start_up(context, tmp_path, params, match):
    from fmap_vpr.errors import StartupError
    with pytest.raises(StartupError, match=f'rig geometry: .*{match}'):
        MappingNode(context=context, parameter_overrides=[Parameter(k, value=v) for k, v in {
            'output_db': str(tmp_path / 'map.npz'), **params}.items()]).destroy_node()


def test_node_stores_the_local_descriptors_build_db_stores(context, gp, teach_bag, tmp_path,
                                                           capsys):
    """The default network with ``local`` at its default (auto): the map stores the local
    descriptors of each keyframe, those build-db --local stores for the same frames, and a
    recogniser re-ranks with them; sessions appended keep storing them."""
    from fmap_vpr.cli import main
    from fmap_vpr.errors import StartupError
    from fmap_vpr.pipeline import PlaceRecognizer
    from fmap_vpr.rerank import DEFAULT_LOCAL_LAYER, RerankSettings, local_scores

    bag, frames = teach_bag
    live_path = tmp_path / 'live.npz'
    _map(context, bag, live_path, backbone='', layer='')
    live = ReferenceDatabase.load(live_path)
    picked = [int(i) for i in live.indices]
    assert picked == list(range(0, N, 3)) and live.backbone == 'efficientnet_lite0'
    assert live.local_layer == DEFAULT_LOCAL_LAYER
    assert live.local.shape == (len(picked), 14, 14, 112) and live.local.dtype == np.float16
    kept = _keyframe_bag(tmp_path / 'keyframes', frames, picked)
    assert main(['build-db', '--bag', str(kept), '--out', str(tmp_path / 'built.npz'),
                 '--local', DEFAULT_LOCAL_LAYER, '--quiet']) == 0
    built = ReferenceDatabase.load(tmp_path / 'built.npz')
    assert built.local_layer == live.local_layer
    np.testing.assert_allclose(live.descriptors, built.descriptors, rtol=1e-4, atol=1e-4)
    # unit vectors in float16 (steps of 2**-11 near 1), batch-1 graph vs batched graph
    assert np.abs(live.local.astype(np.float32) - built.local.astype(np.float32)).max() < 2e-3
    strip = ('source', 'fingerprint')
    assert {k: v for k, v in live.metadata.items() if k not in strip} == \
        {k: v for k, v in built.metadata.items() if k not in strip}
    # Re-ranking over the node's map: the global similarities with 0.5 x the local score
    # added to each frame's 10 most similar references.
    night = [cv2.resize(f, (320, 180), interpolation=cv2.INTER_AREA)
             for f in gardens_point_images(gp / 'night_right', picked)]
    query = FeatureExtractor(local_layer=DEFAULT_LOCAL_LAYER, batch_size=1)
    settings = RerankSettings(DEFAULT_LOCAL_LAYER, k=3)
    reranked = PlaceRecognizer(live, 1, rerank=settings)
    plain = PlaceRecognizer(live, 1)
    lifted = 0
    for f in night:
        pooled, local = query.describe_frame(f)
        base = plain.similarities(pooled)
        short = np.argsort(-base, kind='stable')[:3]
        want = base.astype(np.float64).copy()
        want[short] += 0.5 * local_scores(local, live.local[short])
        got = reranked.similarities(pooled, local)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-5)
        lifted += int((got - base > 1e-3).sum())
    assert lifted >= len(night)
    # A second session appended to the map stores them too; one that would not is refused.
    _map(context, bag, live_path, backbone='', layer='', session='second')
    both = ReferenceDatabase.load(live_path)
    assert both.session_names == ['session0', 'second'] and both.local.shape[0] == 2 * len(picked)
    np.testing.assert_array_equal(both.local[:len(picked)], live.local)
    with pytest.raises(StartupError, match='stores local descriptors of _blocks.9, the new '
                                           'session of no layer'):
        MappingNode(context=context, parameter_overrides=[Parameter(k, value=v) for k, v in {
            'output_db': str(live_path), 'session': 'third', 'local': 'none',
            'position_topic': '/pose'}.items()]).destroy_node()
    # A map without local descriptors (another backbone: auto stores none) keeps none, and
    # asking for them is refused the same way.
    plain_path = tmp_path / 'plain.npz'
    _map(context, bag, plain_path, stop_after=0.5)
    assert ReferenceDatabase.load(plain_path).local is None
    _map(context, bag, plain_path, session='second', local='auto')
    assert ReferenceDatabase.load(plain_path).local is None
    with pytest.raises(StartupError, match='no layer, the new session of features.11.conv.0'):
        MappingNode(context=context, parameter_overrides=[Parameter(k, value=v) for k, v in {
            'output_db': str(plain_path), 'session': 'third', 'local': 'conv2',
            'position_topic': '/pose'}.items()]).destroy_node()
