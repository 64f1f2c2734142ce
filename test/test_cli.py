import json
import os

import numpy as np
import pytest

from fmap_vpr.cli import main
from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.mask import FeatureMask
from fmap_vpr.matching import match
from fmap_vpr.pooling import flatten_descriptors


@pytest.fixture(scope='module')
def gp_subset(shared_datasets, tmp_path_factory):
    """40 day_right references and 40 night_right queries (symlinks, not copies)."""
    root = tmp_path_factory.mktemp('gp')
    for src, dst in (('day_right', 'ref'), ('night_right', 'query')):
        (root / dst).mkdir()
        for i in range(40):
            name = f'Image{i:03d}.jpg'
            os.symlink(shared_datasets / 'gardens_point' / src / name, root / dst / name)
    return root


def test_evaluate_report_matches_direct_computation(gp_subset, tmp_path):
    out = tmp_path / 'report.json'
    rc = main(['evaluate', '--reference', str(gp_subset / 'ref'), '--query',
               str(gp_subset / 'query'), '--tolerance-frames', '2', '--calibration', '0:20',
               '--test', '20:40', '--window', '5', '--json', str(out), '--plot',
               str(tmp_path / 'pr.png'), '--cache', str(gp_subset / 'cache'), '--quiet',
               '--scale-free', '--delta', '1.0'])
    assert rc == 0
    report = json.loads(out.read_text())
    for key in ('backbone', 'layer', 'maps_total', 'maps_kept', 'baseline', 'filtered',
                'timing_ms'):
        assert key in report
    for part in ('baseline', 'filtered'):
        assert set(report[part]) >= {'max_f1', 'auc_pr', 'recall_at_1', 'recall_at_100p'}
    assert report['backbone'] == 'mobilenet_v2' and report['maps_total'] == 384
    assert (tmp_path / 'pr.png').stat().st_size > 1000
    # Recompute R@1 of both runs from the cached descriptors with the plain matcher.
    cached = sorted((gp_subset / 'cache').glob('*.npy'), key=lambda p: p.stat().st_mtime)
    ref, qry = (np.load(p) for p in cached[:2])
    for part, kept in (('baseline', None), ('filtered', report['kept'])):
        refs = flatten_descriptors(ref, kept)
        hits = [abs(match(flatten_descriptors(qry[i], kept), refs, 5)[0] - i) <= 2
                for i in range(20, 40)]
        assert report[part]['recall_at_1'] == pytest.approx(np.mean(hits))


def test_build_db_and_calibrate(gp_subset, tmp_path):
    db_path = tmp_path / 'db.npz'
    assert main(['build-db', '--images', str(gp_subset / 'ref'), '--out', str(db_path),
                 '--cache', str(gp_subset / 'cache'), '--quiet']) == 0
    db = ReferenceDatabase.load(db_path, 'mobilenet_v2', 'features.11.conv.0')
    assert len(db) == 40 and db.num_maps == 384
    mask_path = tmp_path / 'mask.yaml'
    assert main(['calibrate', '--db', str(db_path), '--query', str(gp_subset / 'query'),
                 '--calibration', '0:20', '--out', str(mask_path), '--cache',
                 str(gp_subset / 'cache'), '--quiet', '--scale-free', '--window', '5']) == 0
    mask = FeatureMask.load(mask_path)
    assert mask.label == 'mobilenet_v2/features.11.conv.0'
    assert 0 < mask.kept.size <= 384 and mask.params['true_indices'] == list(range(20))


def test_user_errors_exit_1_without_traceback(gp_subset, tmp_path, capsys):
    rc = main(['evaluate', '--reference', str(tmp_path / 'missing'), '--query',
               str(gp_subset / 'query'), '--tolerance-frames', '2'])
    err = capsys.readouterr().err
    assert rc == 1 and 'does not exist' in err and 'Traceback' not in err
    rc = main(['evaluate', '--reference', str(gp_subset / 'ref'), '--query',
               str(gp_subset / 'query'), '--tolerance-frames', '2', '--calibration', '0:1',
               '--cache', str(gp_subset / 'cache'), '--quiet'])
    assert rc == 1 and 'too few calibration frames' in capsys.readouterr().err
    rc = main(['evaluate', '--reference', str(gp_subset / 'ref'), '--query',
               str(gp_subset / 'query'), '--backbone', 'nope', '--tolerance-frames', '2'])
    assert rc == 1 and 'nope' in capsys.readouterr().err
    (tmp_path / 'bad').mkdir()
    (tmp_path / 'bad' / 'x.jpg').write_bytes(b'not a jpeg')
    rc = main(['build-db', '--images', str(tmp_path / 'bad'), '--out', str(tmp_path / 'd.npz'),
               '--quiet'])
    assert rc == 1 and 'cannot read image' in capsys.readouterr().err
    assert not (tmp_path / 'd.npz').exists()


def test_layers_lists_default_backbone(capsys):
    assert main(['layers', '--backbone', 'mobilenet_v2']) == 0
    out = capsys.readouterr().out
    assert 'features.11.conv.0' in out and '384' in out
