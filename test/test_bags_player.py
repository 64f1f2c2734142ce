"""In-process playback into subscribers on a private rclpy Context."""

import time

import numpy as np
import pytest
import rclpy
from geometry_msgs.msg import PoseStamped
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import HistoryPolicy, QoSProfile
from rosbags.rosbag2 import StoragePlugin, Writer
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Image

from fmap_vpr.bags import BagError, ConvertOptions, convert
from fmap_vpr.bags import messages as m
from fmap_vpr.bags.sources import FrameAlignedFolder, SourceFrame
from fmap_vpr.bags.writer import BagWriter
from fmap_vpr.ros.player import BagPlayer

# In-process ROS graphs, node processes or real data: not in the fast tier.
pytestmark = pytest.mark.slow

N = 20
T0 = 10**9
LOSSLESS = QoSProfile(history=HistoryPolicy.KEEP_ALL)


class _Tiny(FrameAlignedFolder):
    def __len__(self):
        return N

    def frames(self, selection):
        for i in range(N):
            if selection.keep(i):
                yield SourceFrame(i, T0 + i * 10**8,
                                  lambda i=i: np.full((4, 6, 3), i, np.uint8), position=(i, 0, 0))


@pytest.fixture(scope='module')
def ros():
    context = Context()
    rclpy.init(context=context)
    node = rclpy.create_node('bag_player_test', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    yield node, executor
    executor.shutdown()
    node.destroy_node()
    context.try_shutdown()


@pytest.fixture(scope='module', params=['mcap', 'sqlite3'])
def bag(request, tmp_path_factory):
    out = tmp_path_factory.mktemp('play') / f'tiny_{request.param}'
    convert(_Tiny('folder', out.parent), out, ConvertOptions(storage=request.param,
                                                             progress=False))
    return out


class _Recorder:
    def __init__(self, node, topics):
        self.node = node
        self.got = {t: [] for t in topics}
        self.subs = [node.create_subscription(cls, t, self._cb(t), LOSSLESS)
                     for t, cls in topics.items()]

    def _cb(self, topic):
        return lambda msg: self.got[topic].append((time.monotonic(), msg))

    def close(self):
        for sub in self.subs:
            self.node.destroy_subscription(sub)


def _play(executor, player, until, timeout=10.0):
    player.start()
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not (player.done and until()):
        executor.spin_once(timeout_sec=0.01)
    assert player.wait_done(1.0)


def test_play_in_order_with_timing(ros, bag):
    node, executor = ros
    rec = _Recorder(node, {m.IMAGE_TOPIC: Image, m.POSE_TOPIC: PoseStamped})
    player = BagPlayer(bag, node, rate=4.0, wait_for_subscribers=5.0, qos_depth=0)
    # When the player publishes each image (its own thread): a busy receiving executor
    # takes messages in bursts, so receive times say nothing about the player's timing.
    published_at = []
    publish = player._publish

    def timed_publish(topic, stamp, data):
        if topic == m.IMAGE_TOPIC:
            published_at.append(time.monotonic())
        publish(topic, stamp, data)
    player._publish = timed_publish
    try:
        _play(executor, player, lambda: len(rec.got[m.IMAGE_TOPIC]) == N
              and len(rec.got[m.POSE_TOPIC]) == N)
    finally:
        player.close()
        rec.close()
    images = rec.got[m.IMAGE_TOPIC]
    assert [msg.data[0] for _, msg in images] == list(range(N))
    assert [m.stamp_ns_of(msg) for _, msg in images] == [T0 + i * 10**8 for i in range(N)]
    assert (images[3][1].width, images[3][1].height, images[3][1].encoding) == (6, 4, 'rgb8')
    assert [msg.pose.position.x for _, msg in rec.got[m.POSE_TOPIC]] == list(range(N))
    # The recorded timing at rate 4: 19 gaps of 0.1 s take at least 1.9 / 4 s (a loaded
    # machine can only make it longer; max speed would take ~0.01 s).
    assert len(published_at) == N
    span = published_at[-1] - published_at[0]
    assert 1.9 / 4.0 - 0.005 <= span < 10.0
    assert player.published == 2 * N


def test_max_speed_topic_filter_clock_and_window(ros, bag):
    node, executor = ros
    rec = _Recorder(node, {m.IMAGE_TOPIC: Image, '/clock': Clock})
    player = BagPlayer(bag, node, rate=0, start=0.5, duration=0.5, topics=[m.IMAGE_TOPIC],
                       clock=True, wait_for_subscribers=5.0, qos_depth=0)
    try:
        assert set(player.publishers) == {m.IMAGE_TOPIC}
        _play(executor, player, lambda: len(rec.got[m.IMAGE_TOPIC]) == 5
              and len(rec.got['/clock']) == 5)
    finally:
        player.close()
        rec.close()
    assert [msg.data[0] for _, msg in rec.got[m.IMAGE_TOPIC]] == [5, 6, 7, 8, 9]
    clocks = [msg.clock.sec * 10**9 + msg.clock.nanosec for _, msg in rec.got['/clock']]
    assert clocks == [T0 + i * 10**8 for i in range(5, 10)]


def test_remap_publishes_a_bag_topic_under_another_name(ros, bag):
    node, executor = ros
    rec = _Recorder(node, {'/cam0/image_raw': Image})
    player = BagPlayer(bag, node, rate=0, topics=[m.IMAGE_TOPIC], wait_for_subscribers=5.0,
                       qos_depth=0, remap={m.IMAGE_TOPIC: '/cam0/image_raw'})
    try:
        assert player.publishers[m.IMAGE_TOPIC].topic_name == '/cam0/image_raw'
        _play(executor, player, lambda: len(rec.got['/cam0/image_raw']) == N)
    finally:
        player.close()
        rec.close()
    assert [msg.data[0] for _, msg in rec.got['/cam0/image_raw']] == list(range(N))
    with pytest.raises(BagError, match='cannot remap topics the bag does not play'):
        BagPlayer(bag, node, topics=[m.IMAGE_TOPIC], remap={m.POSE_TOPIC: '/x'})


def test_step_and_loop(ros, bag):
    node, _ = ros
    player = BagPlayer(bag, node, rate=0)
    assert sum(1 for _ in iter(player.step, False)) == 2 * N
    assert player.step()  # a finished pass restarts on the next call
    player.close()
    looping = BagPlayer(bag, node, rate=0, loop=True).start()
    deadline = time.monotonic() + 5
    while looping.published < 5 * N and time.monotonic() < deadline:
        time.sleep(0.01)
    looping.stop()
    assert looping.done and looping.published >= 5 * N
    looping.close()


def test_bad_bags_error_fast(ros, bag, tmp_path):
    node, _ = ros
    t0 = time.monotonic()
    with BagWriter(tmp_path / 'empty') as w:
        w.add_topic(m.IMAGE_TOPIC, m.IMAGE)
    with pytest.raises(BagError, match='no messages'):
        BagPlayer(tmp_path / 'empty', node)
    path = tmp_path / 'unknown'
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conn = writer.add_connection('/weird', 'my_pkg/msg/Weird', msgdef='int32 x',
                                     rihs01='RIHS01_' + '0' * 64)
        writer.write(conn, 1, b'\x00\x01\x00\x00\x07\x00\x00\x00')
    with pytest.raises(BagError, match='unknown message type'):
        BagPlayer(path, node)
    truncated = tmp_path / 'truncated'
    truncated.mkdir()
    for f in bag.iterdir():
        data = f.read_bytes()
        (truncated / f.name).write_bytes(data if f.suffix == '.yaml' else data[:len(data) // 2])
    with pytest.raises(BagError):
        BagPlayer(truncated, node)
    with pytest.raises(BagError, match='not in the bag'):
        BagPlayer(bag, node, topics=['/nope'])
    with pytest.raises(BagError, match='past the end'):
        BagPlayer(bag, node, start=100.0)
    assert time.monotonic() - t0 < 3.0


def test_play_a_ros1_bag(ros, tmp_path):
    """A ROS 1 .bag plays like a rosbag2 one: the ROS 1 bytes are converted to CDR."""
    from nav_msgs.msg import Odometry
    from sensor_msgs.msg import NavSatFix

    from scripts.dataset_layouts import ros1_fix, ros1_image, ros1_odometry, write_ros1_bag
    node, executor = ros
    msgs = []
    for k in range(6):
        t = T0 + k * 10**8
        msgs += [('/cam', t, ros1_image(np.full((4, 6, 3), k, np.uint8), t, k)),
                 ('/fix', t, ros1_fix(-27.5 + k * 1e-5, 153.0, float('nan'), t, k)),
                 ('/odom', t, ros1_odometry((k, 2.0 * k, 0.0), t, 'map', k))]
    bag = write_ros1_bag(tmp_path / 'tiny.bag', msgs)
    rec = _Recorder(node, {'/cam': Image, '/fix': NavSatFix, '/odom': Odometry})
    player = BagPlayer(bag, node, rate=0, wait_for_subscribers=5.0, qos_depth=0)
    try:
        _play(executor, player, lambda: all(len(v) == 6 for v in rec.got.values()))
    finally:
        player.close()
        rec.close()
    assert [msg.data[0] for _, msg in rec.got['/cam']] == list(range(6))
    assert rec.got['/cam'][2][1].header.frame_id == 'camera'
    assert [msg.latitude for _, msg in rec.got['/fix']] == pytest.approx(
        [-27.5 + k * 1e-5 for k in range(6)])
    assert [msg.pose.pose.position.y for _, msg in rec.got['/odom']] == [0, 2, 4, 6, 8, 10]
    assert m.stamp_ns_of(rec.got['/odom'][5][1]) == T0 + 5 * 10**8


def test_min_subscribers_waits_for_every_camera_node(ros, bag):
    # Two nodes on one camera topic: playing once the first matched cost the second its
    # first 22 frames in a suite run.
    node, executor = ros
    first = _Recorder(node, {'/two/image_raw': Image})
    player = BagPlayer(bag, node, rate=0, topics=[m.IMAGE_TOPIC], wait_for_subscribers=30.0,
                       qos_depth=0, remap={m.IMAGE_TOPIC: '/two/image_raw'},
                       min_subscribers=2)
    second = None
    try:
        player.start()
        deadline = time.monotonic() + 1.5  # one subscriber: nothing may go out
        while time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.01)
        assert player.published == 0 and not first.got['/two/image_raw']
        second = _Recorder(node, {'/two/image_raw': Image})
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and not (
                player.done and len(second.got['/two/image_raw']) == N):
            executor.spin_once(timeout_sec=0.01)
        assert player.wait_done(1.0)
    finally:
        player.close()
        first.close()
        if second is not None:
            second.close()
    assert [msg.data[0] for _, msg in second.got['/two/image_raw']] == list(range(N))
    assert [msg.data[0] for _, msg in first.got['/two/image_raw']] == list(range(N))
    with pytest.raises(BagError, match='min_subscribers'):
        BagPlayer(bag, node, min_subscribers=0)
