"""The nodes as separate processes: start-up errors, clean Ctrl-C / SIGTERM, DDS profile."""

import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.mask import FeatureMask

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / 'config'


class NodeProcess:
    """A node subprocess whose log (stderr + stdout) is collected line by line."""

    def __init__(self, args, cwd, env=None):
        env = dict(os.environ if env is None else env, RCUTILS_LOGGING_BUFFERED_STREAM='0',
                   PYTHONUNBUFFERED='1')
        # Run the checkout's package, whether or not it is installed in the environment.
        env['PYTHONPATH'] = os.pathsep.join(
            [str(REPO)] + [p for p in env.get('PYTHONPATH', '').split(os.pathsep) if p])
        self.proc = subprocess.Popen(args, cwd=cwd, env=env, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True)
        self.lines = []
        self._events = {}
        self._lock = threading.Lock()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        for line in self.proc.stdout:
            with self._lock:
                self.lines.append(line)
                for text, event in self._events.items():
                    if text in line:
                        event.set()

    def wait_for_line(self, text, timeout=60.0):
        with self._lock:
            event = self._events.setdefault(text, threading.Event())
            if any(text in line for line in self.lines):
                event.set()
        assert event.wait(timeout), f'no {text!r} in:\n{self.output}'

    def finish(self, timeout=30.0):
        rc = self.proc.wait(timeout)
        self._reader.join(timeout)
        return rc

    @property
    def output(self):
        with self._lock:
            return ''.join(self.lines)


def _node(module):
    return [sys.executable, '-m', f'fmap_vpr.ros.{module}']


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
    p = NodeProcess(_node(module) + ['--ros-args', '-p', 'reference_db:=/nonexistent.npz'],
                    cwd=tmp_path)
    assert p.finish() == 1
    assert 'cannot start: reference database /nonexistent.npz does not exist' in p.output
    assert 'Traceback' not in p.output


def test_recognition_node_ctrl_c_is_clean(small_db, tmp_path):
    p = NodeProcess(_node('recognition_node') + [
        '--ros-args', '--params-file', str(CONFIG / 'default.yaml'),
        '-p', f'reference_db:={small_db}'], cwd=tmp_path)
    p.wait_for_line('ready:')
    p.proc.send_signal(signal.SIGINT)
    assert p.finish() == 0, p.output
    assert 'Traceback' not in p.output


def test_calibration_node_sigterm_is_clean_and_mask_file_intact(small_db, tmp_path):
    mask = FeatureMask.from_flags('mobilenet_v2', 'features.11.conv.0',
                                  np.arange(384) % 2 == 0)
    mask.save(tmp_path / 'feature_mask.yaml')
    before = (tmp_path / 'feature_mask.yaml').read_bytes()
    p = NodeProcess(_node('calibration_node') + [
        '--ros-args', '--params-file', str(CONFIG / 'default.yaml'),
        '-p', f'reference_db:={small_db}'], cwd=tmp_path)
    p.wait_for_line('collecting 50 calibration pairs')
    p.proc.send_signal(signal.SIGTERM)
    assert p.finish() == 0, p.output
    assert 'Traceback' not in p.output
    assert (tmp_path / 'feature_mask.yaml').read_bytes() == before
    assert not [f for f in tmp_path.iterdir() if f.name.endswith('.tmp')]


def _declared(module) -> set:
    """Parameter names a node module declares, with those of ``declare_input_parameters``."""
    import inspect
    import re

    from fmap_vpr.ros import common
    source = inspect.getsource(module) + inspect.getsource(common.declare_input_parameters)
    return set(re.findall(r"declare\((?:self|node), '([a-z_]+)'", source))


@pytest.mark.parametrize('config', sorted(p.name for p in CONFIG.glob('*.yaml')))
def test_shipped_configs_load(config):
    """Each config parses with rcl's parser and sets only parameters the nodes declare."""
    import rclpy
    import yaml
    from rclpy.context import Context

    from fmap_vpr.ros import calibration_node, recognition_node
    declared = {'recognition_node': _declared(recognition_node),
                'calibration_node': _declared(calibration_node)}
    data = yaml.safe_load((CONFIG / config).read_text())
    # One wildcard section for the nodes, so that -p overrides it; the replay experiment's
    # own settings may sit beside it under a name no node has.
    assert list(data) in (['/**'], ['/**', 'fmap_vpr_experiment']), list(data)
    for key in set(data) - {'/**'}:
        assert key not in declared
    given = set(data['/**']['ros__parameters'])
    assert given <= declared['recognition_node'] | declared['calibration_node']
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
    env = {k: v for k, v in os.environ.items()
           if k not in ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE')}
    sub = NodeProcess([sys.executable, str(script), 'sub', '20'], cwd=REPO, env=env)
    sub.wait_for_line('subscribed')
    pub = NodeProcess([sys.executable, str(script), 'pub', '20'], cwd=REPO, env=env)
    assert pub.finish(60) == 0, pub.output
    assert sub.finish(60) == 0, sub.output
    assert 'received 20 intact 20' in sub.output, sub.output
    for out in (sub.output, pub.output):
        assert 'XMLPARSER' not in out and 'Error' not in out, out
