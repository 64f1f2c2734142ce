import json
import os

import cv2
import numpy as np
import pytest

from fmap_vpr.backbones import DEFAULT_BACKBONE, get_spec
from fmap_vpr.calibration import calibrate, calibrate_naive
from fmap_vpr.cli import main
from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.errors import FmapVprError
from fmap_vpr.extractor import FeatureExtractor
from fmap_vpr.images import read_image
from fmap_vpr.mask import FeatureMask
from fmap_vpr.sequence import SequenceParams, match_sequence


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


def naive_match(query, refs, window):
    """method.md section 3, written out literally (independent of fmap_vpr.matching)."""
    d = [1.0 - float(np.dot(query, r) / (np.linalg.norm(query) * np.linalg.norm(r)))
         for r in refs]
    hi, lo = max(d), min(d)
    o = [(hi - x) / (hi - lo) - 0.001 for x in d]
    o = [x if x >= 0.1 else 0.001 for x in o]
    best = int(np.argmax(o))
    outside = [o[k] for k in range(len(o)) if abs(k - best) > window] or [0.001]
    return best, float(np.log(o[best]) / np.log(max(outside)))


@pytest.mark.slow
def test_evaluate_report_matches_direct_computation(gp_subset, tmp_path, capsys):
    out = tmp_path / 'report.json'
    rc = main(['evaluate', '--reference', str(gp_subset / 'ref'), '--query',
               str(gp_subset / 'query'), '--tolerance-frames', '2', '--calibration', '0:20',
               '--test', '20:40', '--window', '5', '--json', str(out), '--plot',
               str(tmp_path / 'pr.png'), '--cache', str(gp_subset / 'cache'), '--quiet',
               '--scale-free', '--delta', '1.0'])
    assert rc == 0
    assert 'standard metrics' in capsys.readouterr().out
    report = json.loads(out.read_text())
    assert (report['backbone'], report['layer']) == (DEFAULT_BACKBONE,
                                                     get_spec(DEFAULT_BACKBONE).default_layer)
    assert report['calibration_pairs'] == {
        'requested': 20, 'used': 20, 'rejected_without_true_reference': 0,
        'rejected_beyond_tolerance': 0}
    assert (tmp_path / 'pr.png').stat().st_size > 1000
    for name in ('pr_similarity.png', 'pr_matches.jpg'):  # beside the PR curves
        assert cv2.imread(str(tmp_path / name)) is not None, name
    cached = sorted((gp_subset / 'cache').glob('*.npy'), key=lambda p: p.stat().st_mtime)
    ref, qry = (np.load(p) for p in cached[:2])
    assert ref.shape == (40, report['maps_total'], 5)
    for part, kept in (('baseline', np.arange(report['maps_total'])),
                       ('filtered', report['kept'])):
        refs = [ref[k][kept].ravel().astype(np.float64) for k in range(40)]
        matches = [naive_match(qry[i][kept].ravel().astype(np.float64), refs, 5)
                   for i in range(20, 40)]
        correct = [abs(b - i) <= 2 for (b, _), i in zip(matches, range(20, 40))]
        figures = report[part]
        assert figures['recall_at_1'] == pytest.approx(np.mean(correct))
        # max F1 over the distinct qualities: accepted & right = TP, accepted & wrong = FP,
        # rejected = FN (every test query has a true reference here).
        best_f1 = 0.0
        for t in {q for _, q in matches}:
            tp = sum(c and q <= t for (_, q), c in zip(matches, correct))
            fp = sum(not c and q <= t for (_, q), c in zip(matches, correct))
            fn = sum(q > t for _, q in matches)
            if tp:
                p, r = tp / (tp + fp), tp / (tp + fn)
                best_f1 = max(best_f1, 2 * p * r / (p + r))
        assert figures['max_f1'] == pytest.approx(best_f1, abs=1e-9)
        assert set(figures['standard']) == {'auc_pr_multi', 'auc_pr_single', 'recall_at_1',
                                            'recall_at_5', 'recall_at_10',
                                            'recall_at_1_strict', 'recall_at_100p_single'}
        # The strict standard R@1 (best similarity) uses the same +-2 hard ground truth.
        assert figures['standard']['recall_at_1_strict'] == pytest.approx(np.mean(correct))
        # VPR_Tutorial's: the references 3..8 frames away (soft only, default 4 x 2) do not
        # compete, the best of the others must lie within +-2.
        hits = []
        for i in range(20, 40):
            q = qry[i][kept].ravel().astype(np.float64)
            cos = {k: q @ r / (np.linalg.norm(q) * np.linalg.norm(r))
                   for k, r in enumerate(refs) if not 2 < abs(k - i) <= 8}
            hits.append(abs(max(cos, key=lambda k: (cos[k], -k)) - i) <= 2)
        assert figures['standard']['recall_at_1'] == pytest.approx(np.mean(hits))
        assert figures['standard']['recall_at_1'] >= figures['standard']['recall_at_1_strict']


@pytest.mark.slow
def test_evaluate_with_sequence_matching(gp_subset, tmp_path, capsys):
    out = tmp_path / 'seq.json'
    rc = main(['evaluate', '--reference', str(gp_subset / 'ref'), '--query',
               str(gp_subset / 'query'), '--tolerance-frames', '2', '--calibration', '0:20',
               '--test', '20:40', '--window', '5', '--json', str(out), '--cache',
               str(gp_subset / 'cache'), '--quiet', '--scale-free', '--delta', '1.0',
               '--sequence-length', '5', '--sequence-velocities', '0.8,1.2,0.1',
               '--plot', str(tmp_path / 'pr.png')])
    assert rc == 0
    printed = capsys.readouterr().out
    assert 'base+seq5' in printed and 'filt+seq5' in printed and '4 warm-up queries' in printed
    report = json.loads(out.read_text())
    seq = report['sequence']
    assert seq['params'] == {'length': 5, 'v_min': 0.8, 'v_max': 1.2, 'v_step': 0.1,
                             'contrast_window': 10, 'frame_period': None,
                             'max_gap_frames': None, 'reset_quality': None,
                             'reset_frames': None}
    assert seq['warmup_queries'] == 4
    assert seq['resets']['filtered'] == {'gap': 0, 'time_backwards': 0, 'poor_quality': 0,
                                         'external': 0}
    assert set(seq['baseline']) == set(report['baseline'])
    cached = sorted((gp_subset / 'cache').glob('*.npy'), key=lambda p: p.stat().st_mtime)
    ref, qry = (np.load(p).astype(np.float64) for p in cached[:2])
    frames = np.arange(20, 40)
    for part, kept in (('baseline', np.arange(report['maps_total'])),
                       ('filtered', report['kept'])):
        refs = ref[:, kept].reshape(40, -1)
        queries = qry[20:40][:, kept].reshape(20, -1)
        cos = queries @ refs.T / np.outer(np.linalg.norm(queries, axis=1),
                                          np.linalg.norm(refs, axis=1))
        run = match_sequence(1.0 - cos, frames, 5, SequenceParams(length=5, v_step=0.1))
        correct = np.abs(run.best - frames) <= 2
        assert seq[part]['recall_at_1'] == pytest.approx(correct.mean())
        assert seq[part]['standard']['recall_at_1_strict'] == pytest.approx(correct.mean())
        assert 0.0 <= seq[part]['max_f1'] <= 1.0
    rc = main(['evaluate', '--reference', str(gp_subset / 'ref'), '--query',
               str(gp_subset / 'query'), '--tolerance-frames', '2', '--sequence-length', '5',
               '--sequence-velocities', '1.3,1.0'])
    assert rc == 1 and 'v_min <= v_max' in capsys.readouterr().err


def test_evaluate_refuses_overlap_and_rejects_far_pairs(gp_subset, tmp_path, capsys):
    base = ['evaluate', '--reference', str(gp_subset / 'ref'), '--query',
            str(gp_subset / 'query'), '--window', '5', '--cache', str(gp_subset / 'cache'),
            '--quiet', '--json', str(tmp_path / 'r.json')]
    assert main(base + ['--tolerance-frames', '2', '--calibration', '0:20',
                        '--test', '10:40']) == 1
    assert '10 calibration frames are also test frames' in capsys.readouterr().err
    assert main(base + ['--tolerance-frames', '2', '--calibration', '0:20', '--test', '10:40',
                        '--allow-overlap']) == 0
    # Query frames 30..39 have no reference within 2 frames in a database of frames
    # 0..29: metre positions make that visible (1 m per frame, tolerance 2 m).
    pos_q, pos_r = tmp_path / 'q.csv', tmp_path / 'r.csv'
    pos_q.write_text('x,y\n' + ''.join(f'{i},0\n' for i in range(40)))
    pos_r.write_text('x,y\n' + ''.join(f'{min(i, 25)},0\n' for i in range(40)))
    assert main(base + ['--tolerance-meters', '2', '--reference-positions', str(pos_r),
                        '--query-positions', str(pos_q), '--calibration', '20:40:2',
                        '--test', '0:20']) == 0
    pairs = json.loads((tmp_path / 'r.json').read_text())['calibration_pairs']
    # Calibration frames 20, 22, ..., 38 against references capped at x = 25: frames 28 and
    # beyond are more than 2 m from every reference.
    assert pairs == {'requested': 10, 'used': 4, 'rejected_without_true_reference': 0,
                     'rejected_beyond_tolerance': 6}
    assert '6 rejected beyond tolerance' in capsys.readouterr().out


@pytest.mark.slow
def test_build_db_and_calibrate(gp_subset, tmp_path):
    db_path = tmp_path / 'db.npz'
    assert main(['build-db', '--images', str(gp_subset / 'ref'), '--out', str(db_path),
                 '--cache', str(gp_subset / 'cache'), '--quiet']) == 0
    default = FeatureExtractor()  # what build-db and calibrate use without --backbone
    db = ReferenceDatabase.load(db_path, default.backbone, default.layer)
    assert len(db) == 40 and db.num_maps == default.num_maps
    mask_path = tmp_path / 'mask.yaml'
    assert main(['calibrate', '--db', str(db_path), '--query', str(gp_subset / 'query'),
                 '--calibration', '0:8', '--out', str(mask_path), '--cache',
                 str(gp_subset / 'cache'), '--quiet', '--scale-free', '--delta', '1',
                 '--window', '5']) == 0
    mask = FeatureMask.load(mask_path)
    assert mask.label == f'{default.backbone}/{default.layer}'
    assert mask.params['true_indices'] == list(range(8))
    # The same mask from the literal calibration on the stored descriptors and the
    # recorded negatives (frame-aligned: query i shows reference i).
    query = default.describe([read_image(p) for p in
                              sorted((gp_subset / 'query').iterdir())[:8]])
    negatives = np.asarray(mask.params['negative_indices'])
    assert negatives.shape == (8,) and (np.abs(negatives - np.arange(8)) > 5).all()
    triplets = (query, db.descriptors[:8], db.descriptors[negatives])
    fast = calibrate(*triplets, 1.0, delta_mode='relative')
    assert mask.kept.tolist() == fast.kept.tolist()
    assert 0 < mask.kept.size < db.num_maps
    # ... and that calibration is the literal one on these real descriptors (O(C^3): the
    # first 96 maps; all 672 took 70 s, and test_calibration covers the ties).
    first = tuple(x[:, :96] for x in triplets)
    naive = calibrate_naive(*first, 1.0, delta_mode='relative')
    assert calibrate(*first, 1.0, delta_mode='relative').kept.tolist() == naive.kept.tolist()
    assert 0 < naive.kept.size < 96


def test_build_db_stores_float16_descriptors_on_request(gp_subset, tmp_path, capsys):
    paths = {dtype: tmp_path / f'{dtype}.npz' for dtype in ('float32', 'float16')}
    for dtype, path in paths.items():
        assert main(['build-db', '--images', str(gp_subset / 'ref'), '--out', str(path),
                     '--cache', str(gp_subset / 'cache'), '--quiet', '--local', 'none',
                     '--descriptor-dtype', dtype]) == 0  # the global descriptors' size alone
        assert f'maps, {dtype} (' in capsys.readouterr().out
    full = ReferenceDatabase.load(paths['float32'])
    mapped = ReferenceDatabase.load(paths['float16'], mmap=True)
    whole = ReferenceDatabase.load(paths['float16'])
    assert mapped.memory_mapped and mapped.descriptors.dtype == np.float16
    assert whole.descriptors.dtype == np.float32 and len(whole) == len(full) == 40
    np.testing.assert_array_equal(mapped.descriptors, full.descriptors.astype(np.float16))
    np.testing.assert_array_equal(whole.descriptors, full.descriptors.astype(np.float16))
    assert whole.fingerprint == full.fingerprint  # the same references, only rounded
    assert paths['float16'].stat().st_size < 0.6 * paths['float32'].stat().st_size
    with pytest.raises(SystemExit):  # argparse: the choices are listed
        main(['build-db', '--images', str(gp_subset / 'ref'), '--out',
              str(tmp_path / 'x.npz'), '--descriptor-dtype', 'float64'])
    assert 'float32' in capsys.readouterr().err and not (tmp_path / 'x.npz').exists()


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


def test_evaluate_refuses_bad_options_before_describing(gp_subset, tmp_path, capsys,
                                                        monkeypatch):
    """Mistakes that the file lists reveal end the run before any image is described."""
    import fmap_vpr.cli.evaluation as cli_evaluation

    def no_description(*args):
        raise AssertionError('the images were described before the options were checked')
    monkeypatch.setattr(cli_evaluation, '_describe', no_description)
    base = ['evaluate', '--reference', str(gp_subset / 'ref'), '--query',
            str(gp_subset / 'query'), '--quiet']
    sections = ['--calibration', '0:10', '--test', '10:']
    metric, latlon = tmp_path / 'metric.csv', tmp_path / 'latlon.csv'
    metric.write_text('x,y\n' + ''.join(f'{2.0 * i},0\n' for i in range(40)))
    latlon.write_text('lat,lon\n' + ''.join(f'{-27.47 + 1e-5 * i},153.02\n'
                                              for i in range(40)))
    cases = [
        (['--tolerance-frames', '2', '--calibration', '0:1'],
         'too few calibration frames: --calibration 0:1 selects 1 of 40 query images'),
        (['--tolerance-frames', '2', '--test', '40:'], '--test 40: selects no query image'),
        (sections + ['--tolerance-meters', '5', '--reference-positions', str(metric),
                     '--query-positions', str(tmp_path / 'missing.csv')], 'missing.csv'),
        # lat/lon and metric files cannot share a frame: refused, not scored as if they did
        (sections + ['--tolerance-meters', '5', '--reference-positions', str(latlon),
                     '--query-positions', str(metric)], 'lat,lon columns and --query-positions'),
        (sections + ['--tolerance-meters', '5', '--reference-positions', str(metric),
                     '--query-positions', str(latlon)], 'metric x,y[,z] columns'),
    ]
    for extra, message in cases:
        assert main(base + extra) == 1, extra
        err = capsys.readouterr().err
        assert message in err and 'Traceback' not in err, (extra, err)


def test_layers_lists_default_backbone(capsys):
    assert main(['layers', '--backbone', 'mobilenet_v2']) == 0
    out = capsys.readouterr().out
    assert 'features.11.conv.0' in out and '384' in out


@pytest.mark.slow
def test_build_db_with_several_layers_and_self_tuning(gp_subset, tmp_path, capsys):
    db_path = tmp_path / 'multi.npz'
    assert main(['build-db', '--images', str(gp_subset / 'ref'), '--out', str(db_path),
                 '--backbone', 'mobilenet_v2', '--layers', 'conv2', 'conv4', '--quiet']) == 0
    db = ReferenceDatabase.load(db_path)
    assert db.layers == ['features.11.conv.0', 'features.17.conv.0']
    assert db.for_layer('features.17.conv.0').num_maps == 960
    # Each stored layer equals a single-layer database of that layer (same images).
    single = FeatureExtractor('mobilenet_v2', 'conv4', runtime='torch').describe(
        [read_image(p) for p in sorted((gp_subset / 'ref').iterdir())[:5]])
    np.testing.assert_allclose(db.other_layers['features.17.conv.0'][:5], single,
                               rtol=1e-4, atol=1e-5)
    out = tmp_path / 'auto.json'
    assert main(['evaluate', '--reference', str(gp_subset / 'ref'), '--query',
                 str(gp_subset / 'query'), '--tolerance-frames', '2', '--calibration', '0:20',
                 '--test', '20:40', '--window', '5', '--auto', '--layers', 'conv2', 'conv4',
                 '--backbone', 'mobilenet_v2', '--quiet', '--json', str(out)]) == 0
    assert 'self-tuning chose' in capsys.readouterr().out
    report = json.loads(out.read_text())
    auto = report['auto']
    assert auto['chosen_layer'] in ('features.11.conv.0', 'features.17.conv.0')
    assert report['layer'] == auto['chosen_layer'] and len(auto['trials']) == 12
    best = max(auto['trials'], key=lambda t: (t['recall_at_1'], t['mean_reciprocal_rank']))
    assert (best['recall_at_1'], best['mean_reciprocal_rank']) == (
        next(t for t in auto['trials'] if t['layer'] == auto['chosen_layer']
             and t['rule'] == auto['chosen_rule'])['recall_at_1'],
        next(t for t in auto['trials'] if t['layer'] == auto['chosen_layer']
             and t['rule'] == auto['chosen_rule'])['mean_reciprocal_rank'])


@pytest.mark.slow
def test_filter_early_match_late(gp_subset, tmp_path, capsys):
    out = tmp_path / 'feml.json'
    assert main(['evaluate', '--reference', str(gp_subset / 'ref'), '--query',
                 str(gp_subset / 'query'), '--tolerance-frames', '2', '--calibration', '0:20',
                 '--test', '20:40', '--window', '5', '--feml', 'conv2:conv4',
                 '--backbone', 'mobilenet_v2', '--quiet',
                 '--scale-free', '--delta', '1', '--json', str(out),
                 '--sequence-length', '3']) == 0
    report = json.loads(out.read_text())
    assert (report['filter_layer'], report['extraction_layer']) == ('features.11.conv.0',
                                                                    'features.17.conv.0')
    assert report['calibration']['vote_rule'] == 'fraction'
    assert report['calibration']['num_negatives'] == 5
    assert report['calibration']['hard_negative_offset'] == 20  # half of the 40 references
    assert report['maps_total'] == 384 and 0 < report['maps_kept'] <= 384
    assert 'Filter Early, Match Late' in capsys.readouterr().out
    # the baseline (sequence too) is the unmodified network at the extraction layer
    plain = tmp_path / 'plain.json'
    assert main(['evaluate', '--reference', str(gp_subset / 'ref'), '--query',
                 str(gp_subset / 'query'), '--tolerance-frames', '2', '--calibration', '0:20',
                 '--test', '20:40', '--window', '5', '--backbone', 'mobilenet_v2',
                 '--layer', 'conv4', '--quiet',
                 '--json', str(plain), '--sequence-length', '3']) == 0
    plain_report = json.loads(plain.read_text())
    assert report['baseline'] == plain_report['baseline']
    assert report['sequence']['baseline'] == plain_report['sequence']['baseline']
    assert report['sequence']['warmup_queries'] == 2


def test_build_db_refuses_a_plain_mask_as_a_feml_mask(gp_subset, tmp_path, capsys):
    """--feml-mask with an ordinary mask says what a Filter Early, Match Late mask is."""
    FeatureMask('mobilenet_v2', 'features.7.conv.0', 192, np.arange(0, 192, 3)).save(
        tmp_path / 'plain.yaml')
    assert main(['build-db', '--images', str(gp_subset / 'ref'), '--out',
                 str(tmp_path / 'db.npz'), '--feml-mask', str(tmp_path / 'plain.yaml'),
                 '--quiet']) == 1
    err = capsys.readouterr().err
    assert 'is not a Filter Early, Match Late mask' in err and 'method:=feml' in err
    assert not (tmp_path / 'db.npz').exists()


@pytest.mark.slow
def test_build_db_for_a_filter_early_match_late_mask(gp_subset, tmp_path, capsys):
    from fmap_vpr.bags.describe import redescribe_database
    plain_path, feml_path = tmp_path / 'plain.npz', tmp_path / 'feml.npz'
    assert main(['build-db', '--images', str(gp_subset / 'ref'), '--out', str(plain_path),
                 '--backbone', 'mobilenet_v2', '--layer', 'features.11.conv.0',
                 '--cache', str(gp_subset / 'cache'), '--quiet']) == 0
    plain = ReferenceDatabase.load(plain_path)
    assert plain.metadata['source']['kind'] == 'images'
    mask = FeatureMask('mobilenet_v2', 'features.7.conv.0', 192, np.arange(0, 192, 3),
                       extraction_layer='features.11.conv.0',
                       database_fingerprint=plain.fingerprint)
    mask.save(tmp_path / 'feml.yaml')
    assert main(['build-db', '--images', str(gp_subset / 'ref'), '--out', str(feml_path),
                 '--feml-mask', str(tmp_path / 'feml.yaml'), '--quiet']) == 0
    assert '128 maps of features.7.conv.0 zeroed' in capsys.readouterr().out
    feml = ReferenceDatabase.load(feml_path)
    zeroed = FeatureExtractor('mobilenet_v2', 'features.11.conv.0', zeroed=mask.zeroed_maps())
    refs = [read_image(p) for p in sorted((gp_subset / 'ref').iterdir())]
    np.testing.assert_allclose(feml.descriptors, zeroed.describe(refs), rtol=1e-5, atol=1e-6)
    assert feml.metadata['zeroed'] == {'layer': 'features.7.conv.0',
                                       'maps': mask.zeroed_maps()[1]}
    assert feml.fingerprint == plain.fingerprint  # the same references
    again = redescribe_database(plain, zeroed)
    np.testing.assert_array_equal(again.descriptors, feml.descriptors)
    assert again.fingerprint == plain.fingerprint
    # the source changed since: refused
    moved = tmp_path / 'fewer'
    moved.mkdir()
    for p in sorted((gp_subset / 'ref').iterdir())[:30]:
        os.symlink(p.resolve(), moved / p.name)
    plain.metadata['source']['path'] = str(moved)
    with pytest.raises(FmapVprError, match='no longer holds the references'):
        redescribe_database(plain, zeroed)
    assert main(['build-db', '--images', str(gp_subset / 'ref'), '--out', str(feml_path),
                 '--feml-mask', str(tmp_path / 'feml.yaml'), '--layers', 'conv1']) == 1


@pytest.mark.slow
def test_evaluate_rerank_reports_the_reranked_filtered_match(gp_subset, tmp_path):
    base = ['evaluate', '--reference', str(gp_subset / 'ref'), '--query',
            str(gp_subset / 'query'), '--tolerance-frames', '2', '--calibration', '0:20',
            '--test', '20:40', '--window', '5', '--cache', str(gp_subset / 'cache'),
            '--quiet', '--scale-free', '--delta', '1.0', '--rerank', '_blocks.9']
    reports = {}
    for weight in ('0', '1'):
        out = tmp_path / f'w{weight}.json'
        assert main(base + ['--rerank-weight', weight, '--json', str(out)]) == 0
        reports[weight] = json.loads(out.read_text())
    zero, one = reports['0'], reports['1']
    # weight 0 leaves the filtered similarities as they are: the same figures
    for key in ('max_f1', 'recall_at_1', 'recall_at_5'):
        assert zero['reranked'][key] == pytest.approx(zero['filtered'][key])
    assert zero['reranked']['standard']['auc_pr_multi'] == pytest.approx(
        zero['filtered']['standard']['auc_pr_multi'])
    assert one['filtered'] == zero['filtered']
    assert one['reranked']['layer'] == '_blocks.9'
    assert one['reranked']['k'] == 10
    h, w = get_spec(DEFAULT_BACKBONE).input_size
    assert one['reranked']['bytes_per_place'] == (h // 16) * (w // 16) * 112 * 2  # float16
    assert one['reranked']['recall_at_10'] == pytest.approx(one['filtered']['recall_at_10'])
