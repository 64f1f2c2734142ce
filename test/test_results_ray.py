"""The layer sweep of ``make results`` on a 2-worker local Ray cluster gives the plain rows.

A tiny section (30 Gardens Point day/night frames, the first two layers of the test
network); the plain run (one process) is the independent reference, compared exactly: the
cached descriptors bit for bit, the report rows as JSON.
"""

import json
import os

import numpy as np
import pytest

from node_testing import TEST_BACKBONE

ray = pytest.importorskip('ray')
pytestmark = pytest.mark.slow
FRAMES = 30


@pytest.fixture
def section(gp, tmp_path, monkeypatch):
    """A shared-data folder of 30 day and 30 night frames, and a pairing over them."""
    from fmap_vpr.images import list_images
    from scripts import results

    for season in ('day_right', 'night_right'):
        folder = tmp_path / 'shared' / 'gp' / season
        folder.mkdir(parents=True)
        for p in list_images(gp / season)[:FRAMES]:
            os.symlink(p, folder / p.name)
    monkeypatch.setattr(results, 'SHARED', tmp_path / 'shared')
    pairing = results.Pairing('gp/day_right', 'gp/night_right', slice(0, 15), slice(15, None),
                              2, 3)
    return results, {'gp day->night': pairing}


def test_the_sweep_on_ray_gives_the_plain_rows(section, tmp_path):
    results, pairings = section
    from fmap_vpr.backbones import get_spec

    layers = {TEST_BACKBONE: list(get_spec(TEST_BACKBONE).layers)[:2]}
    lines = []
    plain = results.sweep([TEST_BACKBONE], tmp_path / 'plain', log=lines.append,
                          pairings=pairings, layers=layers)
    on_ray = results.sweep([TEST_BACKBONE], tmp_path / 'ray', log=lines.append, ray='local',
                           ray_workers=2, pairings=pairings, layers=layers)
    assert not ray.is_initialized()  # the local cluster was stopped
    assert len(plain) == 2
    assert json.dumps(on_ray) == json.dumps(plain)
    for folder in ('gp_day_right', 'gp_night_right'):
        for layer in layers[TEST_BACKBONE]:
            np.testing.assert_array_equal(
                np.load(tmp_path / 'ray' / TEST_BACKBONE / folder / f'{layer}.npy'),
                np.load(tmp_path / 'plain' / TEST_BACKBONE / folder / f'{layer}.npy'))
    assert any('ray: 2 workers' in line for line in lines)
    assert any('2/2 evaluations done' in line for line in lines)


def test_a_task_whose_worker_dies_is_run_again(tmp_path):
    from fmap_vpr.cluster import map_tasks

    marker = tmp_path / 'died'

    def square_or_die(k):  # dies once, on its first try of item 2
        if k == 2 and not marker.exists():
            marker.touch()
            os._exit(1)
        return k * k

    assert map_tasks(square_or_die, list(range(5)), 'local', 2) == [0, 1, 4, 9, 16]
    assert marker.exists()


def test_a_failing_task_raises(tmp_path):
    from fmap_vpr.cluster import map_tasks
    from fmap_vpr.errors import FmapVprError

    def fail(k):
        raise ValueError(f'bad item {k}')

    with pytest.raises(FmapVprError, match='bad item'):
        map_tasks(fail, [1], 'local', 1)
