"""Shared pytest fixtures: the real datasets in ../shared and ROS 2 environment safety."""

import atexit
import os
import shutil
import tempfile
import threading
from pathlib import Path

import pytest

from fmap_vpr.ros.dds import apply_shm_profile

# DDS traffic must never leave loopback; each test session picks its own domain id.
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', str(100 + os.getpid() % 100))
# Compiled runtime models (OpenVINO) go to a cache of this test session, not ~/.cache.
os.environ['FMAP_VPR_CACHE_DIR'] = tempfile.mkdtemp(prefix='fmap_vpr_test_cache_')
atexit.register(shutil.rmtree, os.environ['FMAP_VPR_CACHE_DIR'], True)
# Fast DDS loads its profile once, when this process creates its first participant: set the
# shipped shared-memory profile now, so that whichever test comes first, in-process
# publishers of camera-sized frames (the replay driver, the bag player) use it, as the
# nodes and the CLI do (otherwise such frames go as UDP fragments and best effort drops them).
apply_shm_profile()


def _convert_on_one_torch_thread() -> None:
    """Let OpenVINO's converter trace torch networks on one torch thread in this process.

    Each network and layer the suite uses is converted once per session (tens of them), and
    the trace runs the network on one zero frame: with torch's default (all cores) it took
    9.5-15.5 s per MobileNetV2 layer on this busy 2-core machine, with one thread 4.4-8.9 s,
    and the saved model is the same file, byte for byte (test_runtime.py: 269 s -> 94 s).
    Inference keeps its thread counts; node processes convert as users' do.
    """
    try:
        import openvino
    except ImportError:
        return
    convert, one_at_a_time = openvino.convert_model, threading.Lock()

    def convert_model(*args, **kwargs):
        import torch
        with one_at_a_time:  # two threads converting at once must not restore each other's
            before = torch.get_num_threads()
            torch.set_num_threads(1)
            try:
                return convert(*args, **kwargs)
            finally:
                torch.set_num_threads(before)

    openvino.convert_model = convert_model


_convert_on_one_torch_thread()

REPO = Path(__file__).resolve().parents[1]
SHARED_DATASETS = Path(os.environ.get('FMAP_VPR_SHARED', REPO.parent / 'shared')) / 'datasets'


#: Reason of every real-data skip (the summary line counts these).
REAL_DATA_SKIP = 'real data: ../shared/datasets not found'


@pytest.fixture(scope='session')
def shared_datasets() -> Path:
    """Path of ../shared/datasets (skips the test when it is absent)."""
    if not SHARED_DATASETS.is_dir():
        pytest.skip(f'{REAL_DATA_SKIP} (looked for {SHARED_DATASETS})')
    return SHARED_DATASETS


def _real_data_skips(terminalreporter) -> list:
    return [r for r in terminalreporter.stats.get('skipped', [])
            if REAL_DATA_SKIP in str(getattr(r, 'longrepr', ''))]


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    """Print one line naming the real-data tests that were skipped, and why."""
    skipped = _real_data_skips(terminalreporter)
    if skipped:
        names = ', '.join(sorted({r.nodeid.split('::')[0].removeprefix('test/')
                                  + '::' + r.nodeid.split('::')[-1] for r in skipped}))
        terminalreporter.write_line(
            f'{len(skipped)} real-data tests skipped: {REAL_DATA_SKIP} '
            f'(set FMAP_VPR_SHARED to the folder holding datasets/): {names}', yellow=True)
    elif SHARED_DATASETS.is_dir():
        terminalreporter.write_line(f'real data: {SHARED_DATASETS} (no test skipped for it)')


def pytest_sessionfinish(session, exitstatus):
    """Fail the run if a real-data test skipped although the datasets are there."""
    reporter = session.config.pluginmanager.get_plugin('terminalreporter')
    if reporter is not None and SHARED_DATASETS.is_dir() and _real_data_skips(reporter):
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


# ------------------------------------------------------------------------------------------
# ROS node tests: Gardens Point references and queries, private contexts
# ------------------------------------------------------------------------------------------
#: References in the node tests' databases (day_right 0..39).
NODE_TEST_REFERENCES = 40


@pytest.fixture(scope='session')
def gp(shared_datasets) -> Path:
    """Gardens Point Walking (real images)."""
    return shared_datasets / 'gardens_point'


@pytest.fixture(scope='session')
def extractor():
    """The node tests' extractor: MobileNetV2 ``features.11.conv.0`` (384 maps, fast).

    Named, not the package default: these tests check the nodes against the library, which
    holds for any layer; the default configuration has its own pinned test
    (test_default_configuration.py).
    """
    from fmap_vpr.extractor import FeatureExtractor

    from node_testing import TEST_BACKBONE, TEST_LAYER
    return FeatureExtractor(TEST_BACKBONE, TEST_LAYER)


@pytest.fixture(scope='session')
def databases(gp, extractor, tmp_path_factory):
    """Route DB (no positions) and map DB (positions) of day_right 0..39, built once."""
    import numpy as np

    from fmap_vpr.database import ReferenceDatabase
    from fmap_vpr.positions import PositionFrame

    from node_testing import UTM_FRAME, describe_cached
    base = tmp_path_factory.getbasetemp()
    n = NODE_TEST_REFERENCES
    pooled = describe_cached(extractor, gp / 'day_right', range(n), base / 'ros_day_right.npy')
    route = ReferenceDatabase(pooled, extractor.metadata())
    route.save(base / 'ros_route_db.npz')
    positions = np.column_stack([np.arange(n) * 2.0, np.arange(n) * 0.5, np.zeros(n)])
    mapped = ReferenceDatabase(pooled, extractor.metadata(), positions=positions,
                               position_frame=PositionFrame.metric('map'))
    mapped.save(base / 'ros_map_db.npz')
    # The same places 2 km east of RobotCar's UTM origin, in its UTM frame (zone 30U).
    utm = ReferenceDatabase(pooled, extractor.metadata(), positions=positions,
                            position_frame=UTM_FRAME)
    utm.save(base / 'ros_utm_db.npz')
    return {'route': base / 'ros_route_db.npz', 'map': base / 'ros_map_db.npz',
            'utm': base / 'ros_utm_db.npz'}


@pytest.fixture(scope='session')
def night(gp):
    """Night query images 0..29 (RGB arrays)."""
    from node_testing import gardens_point_images
    return gardens_point_images(gp / 'night_right', range(30))


@pytest.fixture(scope='session')
def night_pooled(gp, extractor, tmp_path_factory):
    """Pooled descriptors of the night queries 0..29 (default extractor)."""
    from node_testing import describe_cached
    return describe_cached(extractor, gp / 'night_right', range(30),
                           tmp_path_factory.getbasetemp() / 'ros_night.npy')


@pytest.fixture
def context():
    """A private rclpy Context on this session's domain id."""
    from node_testing import private_context
    with private_context(domain_id=int(os.environ['ROS_DOMAIN_ID'])) as ctx:
        yield ctx
