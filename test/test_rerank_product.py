"""Re-ranking as the product runs it: build-db --local, the network's second output, the
acceptance calibration, and a recognition node that re-ranks against the offline run.

Real Gardens Point frames and the default network (efficientnet_lite0, local layer
_blocks.9); each expectation is computed independently (torch beside OpenVINO, the
recogniser's own qualities beside the calibration's, evaluate beside the node).
"""

import copy
import os

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import PointCloud2

from fmap_vpr.cli import main
from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.errors import DatabaseMismatchError, StartupError
from fmap_vpr.evaluation import evaluate_descriptors
from fmap_vpr.extractor import FeatureExtractor
from fmap_vpr.groundtruth import GroundTruth
from fmap_vpr.images import list_images, read_image
from fmap_vpr.mask import FeatureMask
from fmap_vpr.methods import CalibrationPairs, MethodSettings, calibrate
from fmap_vpr.pipeline import PlaceRecognizer, attach_acceptance
from fmap_vpr.rerank import DEFAULT_LOCAL_LAYER, RerankSettings
from fmap_vpr.ros.calibration_node import CalibrationNode
from fmap_vpr.ros.images import rgb_to_image
from fmap_vpr.ros.mask_msg import msg_to_mask
from fmap_vpr.ros.place_match import decode_place_match
from fmap_vpr.ros.recognition_node import RecognitionNode

from node_testing import (
    Collector,
    calibration_feeder,
    executor_with,
    header,
    spin_until,
    wait_for,
)

# Real networks, real frames, an in-process node: not in the fast tier.
pytestmark = pytest.mark.slow

REFERENCES, QUERIES, CALIBRATION = 40, 40, 20


@pytest.fixture(scope='module')
def gp_rerank(shared_datasets, tmp_path_factory):
    """40 day_right references (a DB built with --local), 40 night_right queries."""
    root = tmp_path_factory.mktemp('rerank')
    (root / 'ref').mkdir()
    (root / 'query').mkdir()
    gp = shared_datasets / 'gardens_point'
    for i in range(REFERENCES):
        os.symlink(gp / 'day_right' / f'Image{i:03d}.jpg', root / 'ref' / f'Image{i:03d}.jpg')
    for i in range(QUERIES):
        os.symlink(gp / 'night_right' / f'Image{i:03d}.jpg',
                   root / 'query' / f'Image{i:03d}.jpg')
    assert main(['build-db', '--images', str(root / 'ref'), '--out', str(root / 'db.npz'),
                 '--local', DEFAULT_LOCAL_LAYER, '--quiet']) == 0
    night = [read_image(p) for p in list_images(gp / 'night_right')[:QUERIES]]
    # one frame at a time: the batch-1 graph a node runs, so node and offline get the same bits
    extractor = FeatureExtractor(local_layer=DEFAULT_LOCAL_LAYER, batch_size=1)
    pooled, local = (np.stack(v) for v in zip(*[extractor.describe_frame(f) for f in night],
                                              strict=True))
    return root, ReferenceDatabase.load(root / 'db.npz'), night, pooled, local


def test_build_db_stores_the_networks_second_output(gp_rerank):
    root, db, _, _, _ = gp_rerank
    assert db.local_layer == DEFAULT_LOCAL_LAYER and db.local.shape == (REFERENCES, 14, 14, 112)
    frames = [read_image(p) for p in list_images(root / 'ref')]
    ov = FeatureExtractor(local_layer=DEFAULT_LOCAL_LAYER, runtime='openvino', num_threads=1)
    torch_ = FeatureExtractor(local_layer=DEFAULT_LOCAL_LAYER, runtime='torch')
    plain = FeatureExtractor(runtime='openvino', num_threads=1)
    pooled, local = ov.describe_with_local(frames)
    np.testing.assert_array_equal(local, db.local)  # what build-db stored
    # the first output is the one-output graph's; the two runtimes agree on both
    np.testing.assert_allclose(pooled, plain.describe(frames), rtol=1e-5, atol=1e-5)
    t_pooled, t_local = torch_.describe_with_local(frames[:6])
    scale = np.abs(t_pooled).reshape(6, -1).max(axis=1)[:, None, None]
    assert (np.abs(pooled[:6] - t_pooled) <= 1e-4 * np.abs(t_pooled) + 1e-5 * scale).all()
    # unit vectors rounded to float16: within a few of its steps (2**-11 near 1)
    assert np.abs(local[:6].astype(np.float32) - t_local.astype(np.float32)).max() < 2e-3
    np.testing.assert_allclose(np.linalg.norm(t_local.astype(np.float32), axis=-1), 1.0,
                               atol=2e-3)
    # the batch-1 graph (what a node runs) gives the batched graph's values
    one, one_local = ov.describe_frame(frames[3])
    np.testing.assert_allclose(one, pooled[3], rtol=1e-5, atol=1e-5)
    assert np.abs(one_local.astype(np.float32) - local[3].astype(np.float32)).max() < 2e-3
    assert plain.describe_frame(frames[3])[1] is None


@pytest.fixture(scope='module')
def calibrated(gp_rerank):
    """evaluate_descriptors with re-ranking: the mask, its acceptance, the decisions."""
    _, db, _, pooled, local = gp_rerank
    gt = GroundTruth.from_frames(QUERIES, REFERENCES, 2)
    calib = np.arange(CALIBRATION)
    result = evaluate_descriptors(db, pooled, gt, calib, np.arange(CALIBRATION, QUERIES),
                                  calib, window=5, exclusion=5, target_precision=0.99,
                                  rerank=RerankSettings(DEFAULT_LOCAL_LAYER),
                                  query_local=local)
    return result


def test_acceptance_is_chosen_on_the_qualities_the_recogniser_thresholds(gp_rerank,
                                                                        calibrated):
    _, db, _, pooled, local = gp_rerank
    mask, report = calibrated.mask, calibrated.report
    record = mask.params['acceptance']
    assert record['rerank'] == RerankSettings(DEFAULT_LOCAL_LAYER).as_dict()
    single = record['single']
    rec = PlaceRecognizer(db, 5, mask=mask, rerank=RerankSettings(DEFAULT_LOCAL_LAYER))
    matches = [rec.match(pooled[i], local[i]) for i in range(CALIBRATION)]
    right = [abs(best - i) <= 2 for i, (best, _) in enumerate(matches)]
    assert single['genuine'] == CALIBRATION and single['genuine_right'] == sum(right)
    # a chosen threshold is one of the right calibration matches' qualities
    if single['threshold'] > 0:
        assert min(abs(q - single['threshold']) for (_, q), ok in zip(matches, right) if ok) \
            < 1e-9
    # the plain recogniser's qualities are other numbers: it refuses the mask
    plain = [PlaceRecognizer(db, 5).match(pooled[i])[1] for i in range(CALIBRATION)]
    assert not np.allclose(plain, [q for _, q in matches])
    # sequences match the plain similarities: the sequence threshold is a plain calibration's
    off = copy.deepcopy(mask)
    attach_acceptance(off, db, pooled[:CALIBRATION], np.arange(CALIBRATION), window=5,
                      tolerance=2, exclusion=5, target_precision=0.99)
    assert record['sequence'] is not None
    assert record['sequence'] == pytest.approx(off.params['acceptance']['sequence'])
    assert record['single'] != pytest.approx(off.params['acceptance']['single'])
    assert report['reranked']['layer'] == DEFAULT_LOCAL_LAYER
    assert report['reranked']['bytes_per_place'] == 14 * 14 * 112 * 2


#: The node's threshold parameter and the evaluate decision entry it must reproduce.
NODE_RUNS = ((0.0, 'sequence, calibrated'), (0.1, 'sequence, fixed 0.1'))


@pytest.mark.parametrize(('threshold', 'entry_name'), NODE_RUNS)
def test_node_that_reranks_decides_as_evaluate(context, gp_rerank, calibrated, tmp_path,
                                               threshold, entry_name):
    root, db, night, _, _ = gp_rerank
    entry = next(e for e in calibrated.report['decisions'] if e['name'] == entry_name)
    calibrated.mask.save(tmp_path / 'mask.yaml')
    assert FeatureMask.load(tmp_path / 'mask.yaml').params['acceptance']['rerank']
    node = RecognitionNode(context=context, parameter_overrides=[
        Parameter(k, value=v) for k, v in dict(
            reference_db=str(root / 'db.npz'), mask_file=str(tmp_path / 'mask.yaml'),
            window=5, rerank='always', sequence_frame_period=1.0,
            threshold=threshold).items()])
    client = Node('client', context=context)
    pub = client.create_publisher(type(rgb_to_image(night[0], header(0.0))), 'image',
                                  qos_profile_sensor_data)
    matches = Collector()
    client.create_subscription(PointCloud2, 'place_match', matches, 20)
    got_best, got_accepted = [], []
    with executor_with(context, node, client) as ex:
        spin_until(ex, lambda: pub.get_subscription_count() > 0, what='discovery')
        for k, i in enumerate(range(CALIBRATION, QUERIES)):
            pub.publish(rgb_to_image(night[i], header(float(i))))
            top = decode_place_match(wait_for(ex, matches.future(k + 1), what=f'match {i}'))[0]
            got_best.append(top.reference_index)
            got_accepted.append(top.accepted)
    assert got_best == entry['per_query']['best_reference']
    assert got_accepted == entry['per_query']['accepted']
    if threshold:
        assert any(got_accepted)  # the comparison covers accepted frames too


def test_rerank_parameter_without_local_descriptors(context, gp_rerank, tmp_path):
    _, db, night, pooled, _ = gp_rerank
    plain = ReferenceDatabase(db.descriptors, {k: v for k, v in db.metadata.items()
                                               if k != 'local'})
    plain.save(tmp_path / 'plain.npz')
    with pytest.raises(StartupError, match='build-db --local'):
        RecognitionNode(context=context, parameter_overrides=[
            Parameter('reference_db', value=str(tmp_path / 'plain.npz')),
            Parameter('rerank', value='always')])
    node = RecognitionNode(context=context, parameter_overrides=[
        Parameter('reference_db', value=str(tmp_path / 'plain.npz')),
        Parameter('rerank', value='auto'), Parameter('sequence_length', value=0)])
    try:
        assert node.extractor.local_layer == ''  # plain matching, one pass as before
        assert node._rerank is None
    finally:
        node.destroy_node()


def test_calibration_node_that_reranks_chooses_thresholds_as_offline(context, gp_rerank):
    root, db, night, _, _ = gp_rerank
    calib = CalibrationNode(context=context, parameter_overrides=[
        Parameter(k, value=v) for k, v in dict(
            reference_db=str(root / 'db.npz'), rerank='always', num_pairs=CALIBRATION,
            stride=1, exclusion=5, pair_tolerance=2.0, window=5, mask_file='').items()])
    feeder, image_pub, pose_pub, masks = calibration_feeder(context)
    with executor_with(context, calib, feeder) as ex:
        spin_until(ex, lambda: image_pub.get_subscription_count() > 0
                   and pose_pub.get_subscription_count() > 0, what='discovery')
        for i in range(CALIBRATION):
            stamp = 100.0 + i / 15.0
            pose = PoseStamped(header=header(stamp, 'route'))
            pose.pose.position.x = float(i)
            pose_pub.publish(pose)
            image_pub.publish(rgb_to_image(night[i], header(stamp)))
            spin_until(ex, lambda i=i: calib.status()['images_in'] > i, what=f'frame {i}')
        got = msg_to_mask(wait_for(ex, masks.future(1), timeout=120, what='the mask'))
    # offline: the node's batch-1 graph on the same frames, the same method and settings
    pooled, local = gp_rerank[3][:CALIBRATION], gp_rerank[4][:CALIBRATION]
    frames = np.arange(CALIBRATION)
    settings = RerankSettings(DEFAULT_LOCAL_LAYER)
    truth = np.abs(np.arange(REFERENCES)[None, :] - frames[:, None]) <= 2
    want = calibrate(CalibrationPairs({db.layer: pooled}, frames, truth=truth, local=local),
                     db,
                     MethodSettings('paper', exclusion=5, window=5, target_precision=0.99,
                                    rerank=settings)).mask
    assert got.kept.tolist() == want.kept.tolist()
    assert got.params['acceptance']['rerank'] == settings.as_dict()
    for rule in ('single', 'sequence'):
        assert got.params['acceptance'][rule] == pytest.approx(want.params['acceptance'][rule])


def test_build_db_from_a_bag_stores_the_same_local_descriptors(shared_datasets, gp_rerank,
                                                               tmp_path):
    _, db, _, _, _ = gp_rerank
    bag = tmp_path / 'day_right'
    assert main(['convert', 'gardens-point', str(shared_datasets / 'gardens_point'), str(bag),
                 '--sequence', 'day_right', '--end', '12', '--fps', '5', '--no-progress']) == 0
    assert main(['build-db', '--bag', str(bag), '--out', str(tmp_path / 'bag.npz'),
                 '--local', DEFAULT_LOCAL_LAYER, '--quiet']) == 0
    from_bag = ReferenceDatabase.load(tmp_path / 'bag.npz')
    assert from_bag.local_layer == DEFAULT_LOCAL_LAYER and len(from_bag) == 12
    # the bag's images are the folder's (rgb8): the same local descriptors
    assert np.abs(from_bag.local.astype(np.float32)
                  - db.local[:12].astype(np.float32)).max() < 2e-3
    assert main(['build-db', '--bag', str(bag), '--out', str(tmp_path / 'bag.npz'),
                 '--append', '--session', 'second', '--quiet']) == 0
    both = ReferenceDatabase.load(tmp_path / 'bag.npz')
    assert both.local.shape == (24, 14, 14, 112)  # the new session stores them too


def _cli_calibrate(root, db_path, out, *extra):
    """``fmap-vpr calibrate`` on the first CALIBRATION night frames (frame-aligned pairs)."""
    assert main(['calibrate', '--db', str(db_path), '--query', str(root / 'query'),
                 '--calibration', f'0:{CALIBRATION}', '--window', '5', '--exclusion', '5',
                 '--out', str(out), '--quiet', *extra]) == 0
    return FeatureMask.load(out)


def test_calibrate_cli_reranks_as_the_nodes_and_evaluate(gp_rerank, tmp_path, capsys):
    root, db, _, pooled, local = gp_rerank
    got = _cli_calibrate(root, root / 'db.npz', tmp_path / 'mask.yaml')  # every default
    assert 're-ranking the 10 best' in capsys.readouterr().out
    settings = RerankSettings(DEFAULT_LOCAL_LAYER)
    frames = np.arange(CALIBRATION)
    # the calibration node's computation (test above) on the node's batch-1 descriptors
    want = calibrate(CalibrationPairs({db.layer: pooled[:CALIBRATION]}, frames,
                                      local=local[:CALIBRATION]), db,
                     MethodSettings('paper', exclusion=5, window=5, target_precision=0.99,
                                    rerank=settings)).mask
    # evaluate's, with the exact frame as the ground truth of the pairs
    evaluated = evaluate_descriptors(db, pooled, GroundTruth.from_frames(QUERIES, REFERENCES, 0),
                                     frames, np.arange(CALIBRATION, QUERIES), frames, window=5,
                                     exclusion=5, target_precision=0.99, rerank=settings,
                                     query_local=local).mask
    record = got.params['acceptance']
    assert record['rerank'] == settings.as_dict()
    for other in (want, evaluated):
        assert got.kept.tolist() == other.kept.tolist()
        theirs = other.params['acceptance']
        assert sorted(record) == sorted(theirs)
        assert record['rerank'] == theirs['rerank']
        for rule in ('single', 'sequence'):
            assert record[rule] == pytest.approx(theirs[rule])
    # not the plain calibration's single-frame threshold: the qualities differ
    plain = _cli_calibrate(root, root / 'db.npz', tmp_path / 'plain.yaml', '--rerank', 'off')
    assert plain.kept.tolist() == got.kept.tolist()
    assert plain.params['acceptance'].get('rerank') is None
    assert plain.params['acceptance']['single'] != pytest.approx(record['single'])
    assert plain.params['acceptance']['sequence'] == pytest.approx(record['sequence'])


def test_nodes_with_default_rerank_accept_a_calibrate_mask_and_refuse_a_plain_one(
        context, gp_rerank, tmp_path):
    root, db, _, pooled, local = gp_rerank
    reranked = _cli_calibrate(root, root / 'db.npz', tmp_path / 'mask.yaml')
    _cli_calibrate(root, root / 'db.npz', tmp_path / 'plain.yaml', '--rerank', 'off')
    settings = RerankSettings(DEFAULT_LOCAL_LAYER)
    rec = PlaceRecognizer(db, 5, mask=reranked, rerank=settings)
    best, quality = rec.match(pooled[3], local[3])
    assert rec.matcher.index_kind == 'exact' and np.isfinite(quality)
    # a node with every default (rerank auto) re-ranks with this database and takes the mask
    node = RecognitionNode(context=context, parameter_overrides=[
        Parameter('reference_db', value=str(root / 'db.npz')),
        Parameter('mask_file', value=str(tmp_path / 'mask.yaml'))])
    try:
        assert node._rerank == settings
    finally:
        node.destroy_node()
    # a mask calibrated on plain qualities: refused, the error says how to calibrate
    with pytest.raises(StartupError, match='calibrate --rerank'):
        RecognitionNode(context=context, parameter_overrides=[
            Parameter('reference_db', value=str(root / 'db.npz')),
            Parameter('mask_file', value=str(tmp_path / 'plain.yaml'))])
    with pytest.raises(DatabaseMismatchError, match='plain similarities'):
        PlaceRecognizer(db, 5, mask=FeatureMask.load(tmp_path / 'plain.yaml'), rerank=settings)
    # ... and taken by a node that does not re-rank
    node = RecognitionNode(context=context, parameter_overrides=[
        Parameter('reference_db', value=str(root / 'db.npz')), Parameter('rerank', value='never'),
        Parameter('mask_file', value=str(tmp_path / 'plain.yaml'))])
    node.destroy_node()


def test_calibrate_rerank_with_a_database_without_local_descriptors(gp_rerank, tmp_path,
                                                                    capsys):
    root, db, _, _, _ = gp_rerank
    plain_db = ReferenceDatabase(db.descriptors, {k: v for k, v in db.metadata.items()
                                                  if k != 'local'})
    plain_db.save(tmp_path / 'plain.npz')
    assert main(['calibrate', '--db', str(tmp_path / 'plain.npz'), '--query',
                 str(root / 'query'), '--calibration', f'0:{CALIBRATION}', '--quiet',
                 '--out', str(tmp_path / 'm.yaml'), '--rerank', DEFAULT_LOCAL_LAYER]) == 1
    assert 'build-db --local' in capsys.readouterr().err
    assert not (tmp_path / 'm.yaml').exists()
    # auto, the default: plain, as a node with rerank auto matches this database
    mask = _cli_calibrate(root, tmp_path / 'plain.npz', tmp_path / 'm.yaml')
    assert 'stores no local descriptors, matching without' in capsys.readouterr().out
    assert mask.params['acceptance'].get('rerank') is None
    PlaceRecognizer(plain_db, 5, mask=mask)  # the plain recogniser takes it
