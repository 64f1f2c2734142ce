"""The nodes as separate processes: start-up errors, clean Ctrl-C / SIGTERM, DDS profile."""

import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.mask import FeatureMask
from fmap_vpr.ros.dds import PROFILE_VARIABLES
from fmap_vpr.ros.images import rgb_to_image
from fmap_vpr.ros.launcher import NodeProcess
from fmap_vpr.ros.startup import EXECUTORS

from node_testing import (
    declared_parameters,
    executor_with,
    header,
    recognition_client,
    spin_until,
)

# In-process ROS graphs, node processes or real data: not in the fast tier.
pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / 'config'


@pytest.fixture(scope='module')
def small_db(tmp_path_factory):
    """A tiny DB with the default extractor's metadata (random descriptors: no CNN run)."""
    from fmap_vpr.extractor import FeatureExtractor
    meta = FeatureExtractor().metadata()
    rng = np.random.default_rng(0)
    db = ReferenceDatabase(rng.random((30, meta['num_maps'], 5), dtype=np.float32), meta)
    path = tmp_path_factory.mktemp('proc') / 'db.npz'
    db.save(path)
    return path


@pytest.mark.parametrize('module', ['recognition_node', 'calibration_node'])
def test_missing_database_exits_non_zero_with_clear_error(module, tmp_path):
    p = NodeProcess(module, ['-p', 'reference_db:=/nonexistent.npz'], cwd=tmp_path)
    assert p.wait() == 1
    assert 'cannot start: reference database /nonexistent.npz does not exist' in p.output
    assert 'Traceback' not in p.output


def test_recognition_node_ctrl_c_is_clean(small_db, tmp_path):
    # a user's own Fast DDS transports: the node leaves them and says so
    p = NodeProcess('recognition_node', ['--params-file', str(CONFIG / 'default.yaml'),
                                         '-p', f'reference_db:={small_db}'], cwd=tmp_path,
                    unset=PROFILE_VARIABLES, env={'FASTDDS_BUILTIN_TRANSPORTS': 'LARGE_DATA'})
    p.wait_for_line('ready:')
    p.wait_for_line('FASTDDS_BUILTIN_TRANSPORTS=LARGE_DATA: Fast DDS\'s built-in transports')
    p.send_signal(signal.SIGUSR1)  # where each thread is (what a hung node is asked)
    p.wait_for_line('most recent call first')
    p.wait_for_line('in run_node')  # the main thread, spinning
    p.send_signal(signal.SIGINT)
    assert p.wait() == 0, p.output
    assert 'Traceback' not in p.output


@pytest.mark.parametrize('executor', EXECUTORS)
def test_recognition_node_answers_frames_with_each_executor(executor, small_db, context,
                                                            tmp_path):
    """The node as a user starts it (default.yaml + executor) answers every frame sent one
    at a time with a place_match of the frame's stamp, and exits 0 on Ctrl-C."""
    p = NodeProcess('recognition_node', ['--params-file', str(CONFIG / 'default.yaml'),
                                         '-p', f'reference_db:={small_db}',
                                         '-p', f'executor:={executor}'], cwd=tmp_path)
    try:
        p.wait_for_line('ready:')
        client, image_pub, _, matches = recognition_client(context)
        rng = np.random.default_rng(1)
        with executor_with(context, client) as spinning:
            spin_until(spinning, lambda: image_pub.get_subscription_count() > 0)
            for i in range(5):
                msg = rgb_to_image(
                    rng.integers(0, 256, (240, 320, 3), dtype=np.uint8), header(10.0 + i))
                image_pub.publish(msg)
                spin_until(spinning, lambda n=i + 1: len(matches.messages) >= n)
        stamps = [m.header.stamp.sec for m in matches.messages]
    finally:
        code = p.stop()  # Ctrl-C; killed (with its stacks printed) if it hangs
    assert stamps == [10, 11, 12, 13, 14]
    assert code == 0, p.output
    assert 'Traceback' not in p.output
    assert f'spinning with the {executor} executor' in p.output
    assert 'Fast DDS profile: the shipped shared-memory profile' in p.output


def test_recognition_node_starts_without_torch_and_answers_alike(small_db, context, tmp_path):
    """With the model cache warm (``small_db`` built the default extractor in this session)
    the node starts without torch and imports it after ``ready``; a frame answered before
    that and the same frame answered after give the same place_match, byte for byte."""
    p = NodeProcess('recognition_node', ['--params-file', str(CONFIG / 'default.yaml'),
                                         '-p', f'reference_db:={small_db}'], cwd=tmp_path)
    frame = np.random.default_rng(2).integers(0, 256, (240, 320, 3), dtype=np.uint8)
    try:
        p.wait_for_line('ready:')
        p.wait_for_line('started without torch', timeout=30)  # logged just after ready
        client, image_pub, _, matches = recognition_client(context)
        with executor_with(context, client) as spinning:
            spin_until(spinning, lambda: image_pub.get_subscription_count() > 0)
            image_pub.publish(rgb_to_image(frame, header(10.0)))
            spin_until(spinning, lambda: len(matches.messages) >= 1)
            p.wait_for_line('torch loaded in the background')
            image_pub.publish(rgb_to_image(frame, header(11.0)))
            spin_until(spinning, lambda: len(matches.messages) >= 2)
    finally:
        code = p.stop()
    first, second = matches.messages
    assert (first.header.stamp.sec, second.header.stamp.sec) == (10, 11)
    assert bytes(first.data) == bytes(second.data)
    assert code == 0, p.output
    assert 'Traceback' not in p.output


def test_a_signal_while_spinning_only_flags_the_stop():
    # Once a node runs, SIGINT / SIGTERM must not raise inside whatever the main thread
    # runs (a KeyboardInterrupt between a lock's acquire and its `with` block left the lock
    # held and the node hung on Ctrl-C); a second signal after restore() interrupts again.
    code = textwrap.dedent("""
        import os, signal, threading
        from fmap_vpr.ros.startup import StopRequest
        # What an interactive shell gives (a background job, CI's, inherits SIGINT ignored:
        # restore() then rightly gives back "ignored").
        signal.signal(signal.SIGINT, signal.default_int_handler)
        stop = StopRequest()
        stop.interrupt_on_signals()  # while the node starts: abandon the start
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                os.kill(os.getpid(), sig)
                sum(range(10000))
            except KeyboardInterrupt as exc:
                print('starting:', exc)
        stop.flag_on_signals()
        lock = threading.Lock()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with lock:
                os.kill(os.getpid(), sig)
                sum(range(10000))  # Python runs the handler here, inside the lock
            print(signal.Signals(sig).name, stop.requested, lock.locked())
            stop.requested = False
        stop.restore()
        try:
            os.kill(os.getpid(), signal.SIGINT)
            sum(range(10000))
        except KeyboardInterrupt:
            print('restored: KeyboardInterrupt')
    """)
    done = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                          timeout=60, check=False)
    assert done.returncode == 0, done.stderr
    assert done.stdout.splitlines() == ['starting: SIGINT', 'starting: SIGTERM',
                                        'SIGINT True False', 'SIGTERM True False',
                                        'restored: KeyboardInterrupt'], done.stdout


def test_calibration_node_sigterm_is_clean_and_mask_file_intact(small_db, tmp_path):
    mask = FeatureMask.from_flags('mobilenet_v2', 'features.11.conv.0',
                                  np.arange(384) % 2 == 0)
    mask.save(tmp_path / 'feature_mask.yaml')
    before = (tmp_path / 'feature_mask.yaml').read_bytes()
    p = NodeProcess('calibration_node', ['--params-file', str(CONFIG / 'default.yaml'),
                                         '-p', f'reference_db:={small_db}'], cwd=tmp_path)
    p.wait_for_line('collecting 50 calibration pairs')
    p.send_signal(signal.SIGTERM)
    assert p.wait() == 0, p.output
    assert 'Traceback' not in p.output
    assert (tmp_path / 'feature_mask.yaml').read_bytes() == before
    assert not [f for f in tmp_path.iterdir() if f.name.endswith('.tmp')]


@pytest.mark.parametrize('config', sorted(p.name for p in CONFIG.glob('*.yaml')))
def test_shipped_configs_load(config):
    """Each config parses with rcl's parser and sets only parameters the nodes declare."""
    import rclpy
    import yaml
    from rclpy.context import Context

    from fmap_vpr.ros.calibration_node import ManagedCalibrationNode
    from fmap_vpr.ros.mapping_node import ManagedMappingNode
    from fmap_vpr.ros.recognition_node import ManagedRecognitionNode
    declared = {'recognition_node': declared_parameters(ManagedRecognitionNode),
                'calibration_node': declared_parameters(ManagedCalibrationNode),
                'mapping_node': declared_parameters(ManagedMappingNode)}
    data = yaml.safe_load((CONFIG / config).read_text())
    # One wildcard section for the nodes, so that -p overrides it; the replay experiment's
    # own settings may sit beside it under a name no node has.
    assert list(data) in (['/**'], ['/**', 'fmap_vpr_experiment']), list(data)
    for key in set(data) - {'/**'}:
        assert key not in declared
    given = set(data['/**']['ros__parameters'])
    assert given <= set.union(*declared.values())
    for name in declared:
        ctx = Context()
        rclpy.init(context=ctx, args=['--ros-args', '--params-file', str(CONFIG / config),
                                      '-p', 'top_k:=3'])
        try:
            node = rclpy.create_node(name, context=ctx,
                                     automatically_declare_parameters_from_overrides=True)
            assert given <= set(node._parameters)
            assert node.get_parameter('top_k').value == 3  # -p wins over the file
            node.destroy_node()
        finally:
            ctx.try_shutdown()


PROBE = r'''
import sys, time
import numpy as np
import rclpy
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import Image
from fmap_vpr.ros.dds import apply_shm_profile
apply_shm_profile()
role, n = sys.argv[1], int(sys.argv[2])
rclpy.init()
node = rclpy.create_node('shm_probe_' + role)
if role == 'pub':
    pub = node.create_publisher(Image, 'shm_probe', qos_profile_sensor_data)
    while pub.get_subscription_count() == 0:
        rclpy.spin_once(node, timeout_sec=0.05)
    time.sleep(0.3)  # let the reader match the writer's locators
    for i in range(n):
        m = Image(height=360, width=640, encoding='rgb8', step=640 * 3)
        m.header.frame_id = str(i)
        m.data = np.full(360 * 640 * 3, i + 1, np.uint8).tobytes()
        pub.publish(m)
        time.sleep(1 / 15)
    time.sleep(1.0)
else:
    got = {}
    def cb(m):
        a = np.frombuffer(m.data, np.uint8)
        got[m.header.frame_id] = bool(a.size == 691200 and (a == int(m.header.frame_id) + 1).all())
    node.create_subscription(Image, 'shm_probe', cb, qos_profile_sensor_data)
    print('subscribed', flush=True)
    end = time.monotonic() + 15
    while time.monotonic() < end and len(got) < n:
        rclpy.spin_once(node, timeout_sec=0.1)
    print(f'received {len(got)} intact {sum(got.values())}', flush=True)
node.destroy_node()
rclpy.shutdown()
'''


def test_shm_profile_carries_640x360_frames_between_processes(tmp_path):
    """With the shipped profile a best-effort 640x360 rgb8 stream arrives intact (20/20)."""
    script = tmp_path / 'probe.py'
    script.write_text(PROBE)
    unset = ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE')
    sub = NodeProcess('probe', command=[sys.executable, str(script), 'sub', '20'], cwd=REPO,
                      unset=unset)
    sub.wait_for_line('subscribed')
    pub = NodeProcess('probe', command=[sys.executable, str(script), 'pub', '20'], cwd=REPO,
                      unset=unset)
    assert pub.wait(60) == 0, pub.output
    assert sub.wait(60) == 0, sub.output
    assert 'received 20 intact 20' in sub.output, sub.output
    for out in (sub.output, pub.output):
        assert 'XMLPARSER' not in out and 'Error' not in out, out


def test_camera_formats_from_another_process_match_as_rgb8(gp, tmp_path, context):
    """A user's 12-bit / YUV camera: the node process (default.yaml, ``bit_depth:=12``)
    answers real night frames sent as nv12, i420, rgb16 and mono16 (12-bit values in the low
    bits) with the best matches it gives them in rgb8; the query size unlike the
    references' is warned about once."""
    import os

    from fmap_vpr.describe import database_from_images
    from fmap_vpr.extractor import FeatureExtractor
    from fmap_vpr.ros.place_match import decode_place_match

    from node_testing import gardens_point_images
    refs = tmp_path / 'refs'
    refs.mkdir()
    for i in range(30):
        os.symlink(gp / 'day_right' / f'Image{i:03d}.jpg', refs / f'Image{i:03d}.jpg')
    db_path = database_from_images(FeatureExtractor(), refs, progress=False).save(
        tmp_path / 'db.npz')
    frames = gardens_point_images(gp / 'night_right', range(0, 30, 5))
    p = NodeProcess('recognition_node', ['--params-file', str(CONFIG / 'default.yaml'),
                                         '-p', f'reference_db:={db_path}',
                                         '-p', 'bit_depth:=12',
                                         # every 5th frame is no drive: single frames
                                         '-p', 'sequence_length:=0'], cwd=tmp_path)
    best: dict[str, list[int]] = {}
    try:
        p.wait_for_line('ready:')
        client, image_pub, _, matches = recognition_client(context)
        with executor_with(context, client) as spinning:
            spin_until(spinning, lambda: image_pub.get_subscription_count() > 0)
            for encoding in ('rgb8', 'nv12', 'i420', 'rgb16', 'mono16'):
                start = len(matches.messages)
                for i, rgb in enumerate(frames):
                    image_pub.publish(rgb_to_image(rgb, header(float(i)), encoding, 12))
                    spin_until(spinning, lambda n=start + i + 1: len(matches.messages) >= n,
                               timeout=30)
                best[encoding] = [decode_place_match(m)[0].reference_index
                                  for m in matches.messages[start:]]
    finally:
        code = p.stop()
    assert code == 0, p.output
    assert sum(abs(b - i) <= 2 for b, i in zip(best['rgb8'], range(0, 30, 5))) >= 3
    for encoding, got in best.items():
        assert got == best['rgb8'], (encoding, got, best['rgb8'])
    assert p.output.count('query images are 640x360') == 1  # one WARN for the stream
