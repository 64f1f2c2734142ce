"""fmap-vpr record: a separate publisher process played into a separate recorder process."""

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
from rclpy.serialization import serialize_message

from fmap_vpr.bags import messages as m
from fmap_vpr.bags.reader import bag_info, iter_raw, open_bag
from fmap_vpr.bags.recording import RecordingWriter, recover_recording
from fmap_vpr.bags.writer import BagWriter
from fmap_vpr.errors import BagError
from fmap_vpr.ros.place_match import PlaceMatch, encode_place_match
from fmap_vpr.ros.recorder import offered_qos, subscription_qos

from node_testing import header

# In-process ROS graphs and node processes: not in the fast tier.
pytestmark = pytest.mark.slow

N = 12
T0 = 1_700_000_000 * 10**9
TOPICS = {'/camera/image_raw': m.IMAGE, '/camera/image_raw/compressed': m.COMPRESSED_IMAGE,
          '/gps/fix': m.NAVSAT_FIX, '/odom': m.ODOMETRY, '/pose': m.POSE_STAMPED,
          '/pose_cov': m.POSE_WITH_COVARIANCE, '/place_match': 'sensor_msgs/msg/PointCloud2'}


def _messages(i: int) -> dict[str, bytes]:
    """One message of every recorded type, all stamped ``T0 + i * 0.1 s``."""
    stamp = T0 + i * 10**8
    rgb = np.full((24, 32, 3), 10 * i, np.uint8)
    rgb[:, i] = 255
    odom = Odometry(header=header(stamp / 1e9, 'map'))
    odom.pose.pose.position.x = float(i)
    cov = PoseWithCovarianceStamped(header=header(stamp / 1e9, 'map'))
    cov.pose.pose.position.y = float(i)
    cov.pose.covariance[0] = 4.0
    place = encode_place_match(header(stamp / 1e9, 'map'), [PlaceMatch(
        reference_index=i, similarity=0.75, quality=1.5, accepted=True,
        position=(i, 0.0, 0.0), reference_stamp=0.0, reference_frame=i)], 'map')
    return {'/camera/image_raw': m.image_msg(rgb, stamp),
            '/camera/image_raw/compressed': m.compressed_image_msg(rgb, stamp, 'png'),
            '/gps/fix': m.navsat_msg(-27.5 + i * 1e-5, 153.0, 10.0, stamp),
            '/odom': serialize_message(odom),
            '/pose': m.pose_msg((i, 0.0, 0.0), stamp, 'map'),
            '/pose_cov': serialize_message(cov),
            '/place_match': serialize_message(place)}


@pytest.fixture(scope='module')
def source_bag(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp('record') / 'source'
    with BagWriter(out) as writer:
        for topic, msgtype in TOPICS.items():
            writer.add_topic(topic, msgtype)
        for i in range(N):
            for topic, data in _messages(i).items():
                writer.write(topic, T0 + i * 10**8, data)
    return out


def _read(bag: Path) -> dict[str, list[bytes]]:
    """Each topic's messages, re-serialised by rosbags (DDS pads CDR to 4 bytes)."""
    out: dict[str, list[bytes]] = {}
    with open_bag(bag) as reader:
        for conn, _, raw in iter_raw(reader, reader.connections):
            out.setdefault(conn.topic, []).append(m.serialize(m.deserialize(raw,
                                                                            conn.msgtype)))
    return out


def _env() -> dict:
    return dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', PYTHONUNBUFFERED='1')


def _cli(*args: str) -> list[str]:
    return [sys.executable, '-m', 'fmap_vpr.cli', *args]


def _record(out: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(_cli('record', str(out), *TOPICS, *extra), env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _wait_subscribed(proc: subprocess.Popen, count: int, timeout: float = 60.0) -> list[str]:
    lines = []
    deadline = time.monotonic() + timeout
    while sum(line.startswith('recording /') for line in lines) < count:
        assert time.monotonic() < deadline and proc.poll() is None, ''.join(lines)
        lines.append(proc.stdout.readline())
    return lines


def _play(bag: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run(_cli('play', str(bag), '--wait-for-subscribers', '60', *extra),
                          env=_env(), capture_output=True, text=True, timeout=120)


def test_record_play_round_trip_is_lossless(source_bag, tmp_path):
    """Every message of every type arrives in the recording byte for byte, in order."""
    out = tmp_path / 'rec'
    # The player's publishers exist while it waits for subscribers, so the recorder finds
    # the topics, subscribes, and the player starts once it sees every subscription.
    rec = _record(out)
    player = subprocess.Popen(_cli('play', str(source_bag), '--wait-for-subscribers', '60',
                                   '--qos-depth', '0'), env=_env(), stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True)
    lines = _wait_subscribed(rec, len(TOPICS))
    assert player.wait(120) == 0, player.stdout.read()
    time.sleep(1.0)
    rec.send_signal(signal.SIGINT)
    text = ''.join(lines) + rec.communicate(timeout=60)[0]
    assert rec.returncode == 0, text
    assert f'wrote {out}: {N * len(TOPICS)} messages' in text
    assert (out / 'metadata.yaml').is_file()
    assert _read(out) == _read(source_bag)
    info = bag_info(out)
    assert info['storage'] == 'mcap'
    assert {t: v['type'] for t, v in info['topics'].items()} == TOPICS


def test_sensor_data_publisher_is_recorded_best_effort(source_bag, tmp_path):
    """A best-effort (sensor data) camera is received, and recorded as offered."""
    out = tmp_path / 'rec'
    rec = _record(out)
    player = subprocess.Popen(_cli('play', str(source_bag), '--wait-for-subscribers', '60',
                                   '--qos-reliability', 'best_effort', '--rate', '0.5'),
                              env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              text=True)
    lines = _wait_subscribed(rec, len(TOPICS))
    assert player.wait(120) == 0
    time.sleep(1.0)
    rec.send_signal(signal.SIGINT)
    text = ''.join(lines) + rec.communicate(timeout=60)[0]
    assert 'recording /camera/image_raw (sensor_msgs/msg/Image, 1 publisher(s), best_effort' \
        in text
    with open_bag(out) as reader:
        conn = next(c for c in reader.connections if c.topic == '/camera/image_raw')
        assert [q.reliability.name for q in conn.ext.offered_qos_profiles] == ['BEST_EFFORT']
    # A reliable subscription would have matched no best-effort publisher at all.
    assert len(_read(out).get('/camera/image_raw', [])) > 0


def test_sigkill_loses_at_most_the_last_chunk(tmp_path):
    """What was flushed survives a kill; reindex makes a valid bag of it."""
    out = tmp_path / 'rec'
    writer = RecordingWriter(out, chunk_period=1e-9)
    writer.add_topic('/pose', m.POSE_STAMPED, [])
    sent = [m.pose_msg((i, 0.0, 0.0), T0 + i, 'map') for i in range(20)]
    for i, data in enumerate(sent[:15]):
        writer.write('/pose', T0 + i, data)      # each write closes and syncs a chunk
    writer.chunk_period = 1e9
    for i, data in enumerate(sent[15:], 15):
        writer.write('/pose', T0 + i, data)      # still in the chunk being filled
    killed = tmp_path / 'killed'
    shutil.copytree(out, killed)                 # what a SIGKILL leaves on disk
    writer.close()
    assert not (killed / 'metadata.yaml').exists()
    with pytest.raises(BagError, match='fmap-vpr reindex'):
        bag_info(killed)
    summary = recover_recording(killed)
    assert summary['counts'] == {'/pose': 15}
    assert _read(killed) == {'/pose': sent[:15]}
    assert _read(out) == {'/pose': sent}


def test_killed_recorder_process_is_recovered(source_bag, tmp_path):
    """A recorder killed with SIGKILL mid-stream: the recovered bag is a prefix of the stream."""
    out = tmp_path / 'rec'
    rec = _record(out, '--chunk-period', '0.1')
    player = subprocess.Popen(_cli('play', str(source_bag), '--wait-for-subscribers', '60',
                                   '--rate', '0.5', '--qos-depth', '0'), env=_env(),
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    _wait_subscribed(rec, len(TOPICS))
    mcap_file = out / 'rec.mcap'
    deadline = time.monotonic() + 60
    while mcap_file.stat().st_size < 20_000:  # a few frames' chunks are on disk
        assert time.monotonic() < deadline
        time.sleep(0.05)
    rec.kill()
    rec.wait(30)
    player.wait(120)
    summary = recover_recording(out)
    got, sent = _read(out), _read(source_bag)
    assert summary['messages'] > 0
    for topic, messages in got.items():
        assert messages == sent[topic][:len(messages)]
    assert bag_info(out)['message_count'] == summary['messages']


def test_subscription_qos_matches_publishers():
    class Info:
        def __init__(self, qos):
            self.qos_profile = qos

    from rclpy.qos import QoSProfile, qos_profile_sensor_data
    reliable = QoSProfile(depth=10)
    latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    assert subscription_qos([Info(qos_profile_sensor_data)]).reliability == \
        ReliabilityPolicy.BEST_EFFORT
    mixed = subscription_qos([Info(reliable), Info(qos_profile_sensor_data)])
    assert mixed.reliability == ReliabilityPolicy.BEST_EFFORT
    assert subscription_qos([Info(reliable)]).reliability == ReliabilityPolicy.RELIABLE
    assert subscription_qos([Info(latched)]).durability == DurabilityPolicy.TRANSIENT_LOCAL
    assert subscription_qos([Info(latched), Info(reliable)]).durability == \
        DurabilityPolicy.VOLATILE
    assert offered_qos(latched).durability.name == 'TRANSIENT_LOCAL'


def test_record_all_takes_every_advertised_topic_but_the_graph_s(source_bag, tmp_path):
    out = tmp_path / 'rec'
    rec = subprocess.Popen(_cli('record', str(out), '--all'), env=_env(),
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    player = subprocess.Popen(_cli('play', str(source_bag), '--wait-for-subscribers', '60',
                                   '--qos-depth', '0', '--topics', '/gps/fix', '/pose'),
                              env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              text=True)
    lines = _wait_subscribed(rec, 2)
    assert player.wait(120) == 0
    time.sleep(1.0)
    rec.send_signal(signal.SIGINT)
    text = ''.join(lines) + rec.communicate(timeout=60)[0]
    assert rec.returncode == 0, text
    got = _read(out)
    assert {'/gps/fix', '/pose'} <= set(got) and '/rosout' not in got
    sent = _read(source_bag)
    assert got['/gps/fix'] == sent['/gps/fix'] and got['/pose'] == sent['/pose']
