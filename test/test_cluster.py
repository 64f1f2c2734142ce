"""Describing on a 2-worker local Ray cluster gives the plain run's descriptors and database.

One cluster for the module (starting Ray takes several seconds); the plain extractor is the
independent reference, compared bit for bit.
"""

import functools
import os
import signal

import numpy as np
import pytest

from fmap_vpr.cli import main as cli_main
from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.describe import describe_stream
from fmap_vpr.errors import FmapVprError
from fmap_vpr.extractor import FeatureExtractor
from fmap_vpr.images import list_images, read_image

from node_testing import TEST_BACKBONE, TEST_LAYER

ray = pytest.importorskip('ray')
# each module run starts a local Ray cluster (about 20 s): not in the fast tier
pytestmark = pytest.mark.slow
IMAGES = 40


@pytest.fixture(scope='module')
def images(gp):
    return [read_image(p) for p in list_images(gp / 'day_right')[:IMAGES]]


@pytest.fixture(scope='module')
def cluster():
    """One local cluster for the module: 4 logical CPUs (two describers of 2 workers)."""
    ray.init(num_cpus=4, include_dashboard=False, logging_level='warning')
    yield
    ray.shutdown()


@pytest.fixture(scope='module')
def describer(cluster):
    from fmap_vpr.cluster import RayDescriber

    factory = functools.partial(FeatureExtractor, TEST_BACKBONE, TEST_LAYER, batch_size=8,
                                num_threads=1)
    with RayDescriber(factory, 'local', workers=2) as d:
        yield d


def test_two_workers_describe_as_one_process(describer, extractor, images):
    assert len(describer.workers) == 2
    assert describer.metadata() == FeatureExtractor(TEST_BACKBONE, TEST_LAYER,
                                                    batch_size=8).metadata()
    plain = FeatureExtractor(TEST_BACKBONE, TEST_LAYER, batch_size=8, num_threads=1)
    expected = describe_stream(plain, images, progress=False)
    got = describe_stream(describer, images, progress=False)
    np.testing.assert_array_equal(got, expected)


def test_a_killed_worker_is_restarted_and_its_batches_sent_again(describer, images):
    plain = FeatureExtractor(TEST_BACKBONE, TEST_LAYER, batch_size=8, num_threads=1)
    batches = [images[i:i + 8] for i in range(0, len(images), 8)]
    results = describer.map_batches(batches)
    first = next(results)
    os.kill(describer.worker_pids()[1], signal.SIGKILL)
    got = np.concatenate([first, *results])
    np.testing.assert_array_equal(got, np.concatenate([plain.describe(b) for b in batches]))


def test_a_failing_batch_raises(describer):
    with pytest.raises(FmapVprError, match='Ray worker could not describe'):
        list(describer.map_batches([['not an image']]))


def test_more_workers_than_free_cpus_is_an_error(describer):
    from fmap_vpr.cluster import RayDescriber

    with pytest.raises(FmapVprError, match='free CPUs'):
        RayDescriber(functools.partial(FeatureExtractor, TEST_BACKBONE, TEST_LAYER), 'local',
                     workers=3)


def test_build_db_on_ray_writes_the_plain_database(gp, tmp_path, cluster, describer, capsys):
    folder = tmp_path / 'images'
    folder.mkdir()
    for p in list_images(gp / 'day_right')[:24]:
        (folder / p.name).symlink_to(p)
    common = ['build-db', '--images', str(folder), '--backbone', TEST_BACKBONE, '--layer',
              TEST_LAYER, '--batch-size', '8', '--quiet']
    assert cli_main([*common, '--out', str(tmp_path / 'plain.npz')]) == 0
    assert cli_main([*common, '--out', str(tmp_path / 'ray.npz'), '--ray', 'local',
                     '--ray-workers', '2']) == 0
    assert 'on Ray local' in capsys.readouterr().out
    plain = ReferenceDatabase.load(tmp_path / 'plain.npz')
    on_ray = ReferenceDatabase.load(tmp_path / 'ray.npz')
    np.testing.assert_array_equal(on_ray.descriptors, plain.descriptors)
    assert on_ray.fingerprint == plain.fingerprint and on_ray.metadata == plain.metadata
    # A run that fails writes nothing.
    (folder / 'zzz_broken.jpg').write_bytes(b'not an image')
    assert cli_main([*common, '--out', str(tmp_path / 'broken.npz'), '--ray', 'local']) == 1
    assert not (tmp_path / 'broken.npz').exists()



def test_free_cpus_waits_for_the_cpus_stopped_workers_release(monkeypatch):
    """Killed workers free their CPUs a moment later: the count is read again until the
    CPUs asked for are free; a cluster that has fewer in all is answered at once."""
    from fmap_vpr import cluster

    class FakeRay:
        def __init__(self, free, total):
            self.free, self.total, self.calls = list(free), total, 0

        def available_resources(self):
            self.calls += 1
            return {'CPU': self.free.pop(0) if len(self.free) > 1 else self.free[0]}

        def cluster_resources(self):
            return {'CPU': self.total}

    fake = FakeRay([0.0, 1.0, 1.0, 2.0], total=2.0)
    monkeypatch.setattr(cluster, '_ray', lambda: fake)
    assert cluster._free_cpus(2.0) == 2.0 and fake.calls == 4
    fake = FakeRay([1.0], total=2.0)
    monkeypatch.setattr(cluster, '_ray', lambda: fake)
    assert cluster._free_cpus(3.0) == 1.0 and fake.calls == 1  # can never fit: no wait
    monkeypatch.setattr(cluster, 'FREE_CPU_WAIT_S', 0.3)
    assert cluster._free_cpus(2.0) == 1.0 and fake.calls > 1  # gives up after the wait
