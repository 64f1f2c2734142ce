"""Build the package with ``colcon build`` in a temporary workspace and run an installed node."""

import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

# In-process ROS graphs, node processes or real data: not in the fast tier.
pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
PACKAGE_FILES = ('setup.py', 'setup.cfg', 'package.xml', 'resource', 'fmap_vpr', 'config',
                 'launch', 'integration')
NODES = ('calibration_node', 'recognition_node')


@pytest.fixture(scope='module')
def workspace(tmp_path_factory):
    colcon = shutil.which('colcon') or str(Path(sys.executable).with_name('colcon'))
    if not Path(colcon).is_file():
        pytest.skip('colcon is not installed (pip install colcon-common-extensions==0.3.0)')
    ws = tmp_path_factory.mktemp('colcon_ws')
    src = ws / 'src' / 'fmap_vpr'
    src.mkdir(parents=True)
    ignore = shutil.ignore_patterns('__pycache__', '*.pyc')
    for name in PACKAGE_FILES:
        path = REPO / name
        if path.is_dir():
            shutil.copytree(path, src / name, ignore=ignore)
        else:
            shutil.copy2(path, src / name)
    result = subprocess.run([colcon, 'build', '--event-handlers', 'console_direct-'],
                            cwd=ws, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    assert '1 package finished' in result.stdout
    return ws


def _installed_env(ws):
    prefix = ws / 'install' / 'fmap_vpr'
    site = next(prefix.glob('lib/python3*/site-packages'))
    env = {k: v for k, v in os.environ.items() if k != 'PYTHONPATH'}
    env.update(PYTHONPATH=str(site), AMENT_PREFIX_PATH=str(prefix),
               RCUTILS_LOGGING_BUFFERED_STREAM='0', PYTHONUNBUFFERED='1')
    env.pop('FASTRTPS_DEFAULT_PROFILES_FILE', None)
    env.pop('FASTDDS_DEFAULT_PROFILES_FILE', None)
    return env


def test_install_layout_for_ros2_run(workspace):
    prefix = workspace / 'install' / 'fmap_vpr'
    for node in NODES:  # where `ros2 run fmap_vpr <node>` looks
        exe = prefix / 'lib' / 'fmap_vpr' / node
        assert exe.is_file() and os.access(exe, os.X_OK)
    assert (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / 'fmap_vpr'
            ).is_file()
    config = prefix / 'share' / 'fmap_vpr' / 'config'
    for name in ('default.yaml', 'st_lucia.yaml', 'nordland.yaml', 'oxford_robotcar.yaml',
                 'fastdds_shm.xml'):
        assert (config / name).is_file(), name
    # where `ros2 launch fmap_vpr fmap_vpr.launch.py` looks
    assert (prefix / 'share' / 'fmap_vpr' / 'launch' / 'fmap_vpr.launch.py').is_file()
    for name in ('fmap_vpr.rviz', 'fmap_vpr.foxglove.json'):  # RViz2 and Foxglove
        assert (prefix / 'share' / 'fmap_vpr' / 'integration' / name).is_file(), name


def test_installed_package_finds_its_dds_profile(workspace, tmp_path):
    code = 'from fmap_vpr.ros.dds import shm_profile_path; print(shm_profile_path())'
    out = subprocess.run([sys.executable, '-c', code], cwd=tmp_path, capture_output=True,
                         text=True, env=_installed_env(workspace), timeout=60)
    assert out.returncode == 0, out.stderr
    assert Path(out.stdout.strip()).is_relative_to(workspace / 'install')


def test_installed_node_runs(workspace, tmp_path):
    from fmap_vpr.database import ReferenceDatabase
    from fmap_vpr.extractor import FeatureExtractor
    meta = FeatureExtractor().metadata()
    rng = np.random.default_rng(1)
    ReferenceDatabase(rng.random((20, meta['num_maps'], 5), dtype=np.float32),
                      meta).save(tmp_path / 'db.npz')
    exe = workspace / 'install' / 'fmap_vpr' / 'lib' / 'fmap_vpr' / 'recognition_node'
    config = workspace / 'install' / 'fmap_vpr' / 'share' / 'fmap_vpr' / 'config'
    env = _installed_env(workspace)
    # A missing DB: clear one-line error, exit code 1.
    bad = subprocess.run([str(exe), '--ros-args', '-p', 'reference_db:=/missing.npz'],
                         cwd=tmp_path, capture_output=True, text=True, env=env, timeout=60)
    assert bad.returncode == 1
    assert 'reference database /missing.npz does not exist' in bad.stderr + bad.stdout
    # A good DB: starts, then stops cleanly on Ctrl-C.
    proc = subprocess.Popen([str(exe), '--ros-args', '--params-file',
                             str(config / 'default.yaml'), '-p',
                             f'reference_db:={tmp_path / "db.npz"}'],
                            cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    lines = []
    for line in proc.stdout:
        lines.append(line)
        if 'ready:' in line:
            proc.send_signal(signal.SIGINT)
            break
    rest, _ = proc.communicate(timeout=30)
    output = ''.join(lines) + rest
    assert proc.returncode == 0, output
    assert 'ready:' in output and 'Traceback' not in output
    assert str(workspace / 'install') in subprocess.run(
        [sys.executable, '-c', 'import fmap_vpr; print(fmap_vpr.__file__)'], env=env,
        cwd=tmp_path, capture_output=True, text=True, timeout=60).stdout
