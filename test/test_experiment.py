"""The replay experiment: real nodes on real topics agree with the offline pipeline."""

import json
import os

import cv2
import numpy as np
import pytest

from fmap_vpr.bags import bag_info
from fmap_vpr.cli import main
from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.mask import FeatureMask
from fmap_vpr.rerank import DEFAULT_LOCAL_LAYER, RerankSettings
from fmap_vpr.ros.experiment import (
    ExperimentConfig,
    format_experiment,
    reference_local_layer,
    run_experiment,
)
from scripts.dataset_layouts import rosbag2_to_ros1

# In-process ROS graphs, node processes or real data: not in the fast tier.
pytestmark = pytest.mark.slow

CONFIG = os.path.join(os.path.dirname(__file__), '..', 'config', 'gardens_point.yaml')
N = 70  # frames per traverse: calibration 0..19, scored 20..69


@pytest.fixture(scope='module')
def gp_bags(shared_datasets, tmp_path_factory):
    root = tmp_path_factory.mktemp('exp')
    for seq in ('day_right', 'night_right'):
        assert main(['convert', 'gardens-point', str(shared_datasets / 'gardens_point'),
                     str(root / seq), '--sequence', seq, '--end', str(N), '--fps', '5',
                     '--no-progress']) == 0
    return root


def test_config_sections_and_overrides():
    cfg = ExperimentConfig.from_yaml(CONFIG, {'tolerance': 3.0}, {'num_pairs': 7})
    assert cfg.tolerance == 3.0
    assert cfg.calibration['num_pairs'] == 7 and cfg.recognition['window'] == 10
    assert cfg.calibration['delta_mode'] == 'relative'


def test_the_experiments_database_stores_local_descriptors_as_build_db_auto():
    assert reference_local_layer({}) == DEFAULT_LOCAL_LAYER  # the nodes' default re-ranks
    assert reference_local_layer({'rerank': 'always'}) == DEFAULT_LOCAL_LAYER
    assert reference_local_layer({'rerank': 'never'}) == ''
    # another network: none (build-db --local auto), the nodes' auto then matches plainly
    assert reference_local_layer({'backbone': 'mobilenet_v2'}) == ''


def test_replay_keeps_the_configs_position_source_and_the_bags_topics():
    from fmap_vpr.bags import messages as m
    from fmap_vpr.errors import FmapVprError
    from fmap_vpr.ros.replay import QueryBag
    bag = QueryBag(m.COMPRESSED_IMAGE, [], {'/gps/fix': (m.NAVSAT_FIX, []),
                                             '/ground_truth/pose': (m.POSE_STAMPED, []),
                                             '/odom': (m.ODOMETRY, [])},
                   image_topic='/camera/image_raw/compressed')
    assert bag.position_topic_for('navsat', 'gps/fix') == '/gps/fix'
    assert bag.position_topic_for('navsat', 'fix') == '/gps/fix'      # the one NavSatFix
    assert bag.position_topic_for('pose', 'position') == '/ground_truth/pose'
    assert bag.position_topic_for('odometry', '/odom') == '/odom'
    with pytest.raises(FmapVprError, match='pose_cov'):
        bag.position_topic_for('pose_cov', 'position')
    assert bag.image_remap() == ('/camera/image_raw', {'image_type': 'compressed',
                                                       'compressed_suffix': '/compressed'})
    raw = QueryBag(m.IMAGE, [], image_topic='/cam')
    assert raw.image_remap() == ('/cam', {'image_type': 'raw'})


def test_replay_experiment_agrees_with_offline(gp_bags, shared_datasets, tmp_path):
    out = tmp_path / 'run'
    report = run_experiment(gp_bags / 'day_right', gp_bags / 'night_right', CONFIG, out,
                            node_params={'num_pairs': 20}, log=lambda *a: None)
    assert report['num_test_queries'] == N - 20 and report['num_references'] == N
    assert report['mask_equals_offline']
    # the defaults re-rank single frames (the database stores local descriptors): the
    # nodes and the offline run alike
    assert report['rerank'] == RerankSettings(DEFAULT_LOCAL_LAYER).as_dict()
    assert report['offline']['same_best_match_fraction'] == {'baseline': 1.0,
                                                             'filtered': 1.0}
    # the decision node's accept decisions (the node's default rule: the config names
    # none; the mask's calibrated thresholds) are the offline ones, frame by frame
    assert report['decisions']['rule'] == 'sequence'
    assert report['decisions']['source'] == 'calibrated'
    assert report['decisions']['ros']['frames'] == N - 20
    assert report['decisions']['same_decision_fraction'] == 1.0
    assert report['decisions']['ros'] == report['decisions']['offline']
    # what `fmap-vpr experiment` prints of them: the rule, its threshold and both precisions
    decisions = format_experiment(report).splitlines()[-1]
    threshold = report['decisions']['threshold']
    assert decisions.startswith(f"decisions ({report['decisions']['rule']} rule, threshold "
                                f'{threshold:.4g} calibrated)')
    for part in ('baseline', 'filtered'):
        for key in ('max_f1', 'auc_pr', 'recall_at_1', 'recall_at_100p'):
            assert report[part][key] == pytest.approx(report['offline'][part][key])
    assert json.loads((out / 'experiment.json').read_text())['maps_kept'] == \
        report['maps_kept']
    # the figures beside the PR curves: the matrices, and matches with images from the bags
    assert set(report['figures']) == {'similarity', 'matches'}
    for path in report['figures'].values():
        image = cv2.imread(path)
        assert image is not None and image.shape[0] > 300 and image.std() > 20, path

    # Independent path: the image files themselves through the offline CLI give the same
    # database descriptors and the same mask as the nodes fed from the bags.
    imgs = tmp_path / 'imgs'
    for seq in ('day_right', 'night_right'):
        (imgs / seq).mkdir(parents=True)
        for i in range(N):
            os.symlink(shared_datasets / 'gardens_point' / seq / f'Image{i:03d}.jpg',
                       imgs / seq / f'Image{i:03d}.jpg')
    assert main(['build-db', '--images', str(imgs / 'day_right'), '--out',
                 str(tmp_path / 'db.npz'), '--quiet']) == 0
    folder_db = ReferenceDatabase.load(tmp_path / 'db.npz')
    bag_db = ReferenceDatabase.load(out / 'reference_db.npz')
    np.testing.assert_allclose(folder_db.descriptors, bag_db.descriptors, rtol=1e-5,
                               atol=1e-6)
    assert main(['calibrate', '--db', str(tmp_path / 'db.npz'), '--query',
                 str(imgs / 'night_right'), '--calibration', '0:20', '--window', '10',
                 '--scale-free', '--delta', '1.0', '--exclusion', '10', '--out',
                 str(tmp_path / 'mask.yaml'), '--quiet']) == 0
    offline = FeatureMask.load(tmp_path / 'mask.yaml')
    ros = FeatureMask.load(out / 'mask.yaml')
    np.testing.assert_array_equal(offline.kept, ros.kept)


def test_replay_experiment_with_node_processes_on_ros1_bags(gp_bags, tmp_path):
    """ROS 1 .bag files, the nodes as separate processes: the same figures as offline.

    The bags are the rosbag2 ones rewritten as ROS 1 bags (rosbags' rosbag1 writer, ROS 1
    Noetic message definitions), as most St Lucia / RobotCar users have their data.
    """
    bags = {seq: rosbag2_to_ros1(gp_bags / seq, tmp_path / f'{seq}.bag')
            for seq in ('day_right', 'night_right')}
    assert bag_info(bags['night_right'])['storage'] == 'rosbag1'
    report = run_experiment(bags['day_right'], bags['night_right'], CONFIG, tmp_path / 'out',
                            processes=True, node_params={'num_pairs': 20}, plot=False,
                            log=lambda *a: None)
    assert report['mode'] == 'processes' and report['mask_equals_offline']
    assert report['num_test_queries'] == N - 20
    for part in ('baseline', 'filtered'):
        assert report['offline']['same_best_match_fraction'][part] == 1.0
        assert report[part]['max_f1'] == pytest.approx(report['offline'][part]['max_f1'])
    assert report['decisions']['rule'] == 'sequence'
    assert report['decisions']['same_decision_fraction'] == 1.0


def test_build_db_from_bag(gp_bags, tmp_path):
    """`fmap-vpr build-db --bag` keeps stamps, frame indices and route positions."""
    out = tmp_path / 'db.npz'
    assert main(['build-db', '--bag', str(gp_bags / 'day_right'), '--out', str(out),
                 '--quiet', '--backbone', 'mobilenet_v2', '--layers', 'conv2', 'conv1']) == 0
    db = ReferenceDatabase.load(out, 'mobilenet_v2')
    assert db.layers == ['features.11.conv.0', 'features.7.conv.0']
    assert len(db) == N and db.frame_id == 'route' and db.has_positions
    np.testing.assert_array_equal(db.indices, np.arange(N))
    np.testing.assert_allclose(db.positions[:, 0], np.arange(N))  # x = frame index
    assert np.all(np.diff(db.stamps) > 0)
    assert db.metadata['source'] == {'kind': 'bag', 'path': str((gp_bags / 'day_right').resolve()),
                                     'topic': None, 'position_topic': None,
                                     'max_position_gap': 1.0}
    assert db.for_layer('features.7.conv.0').fingerprint == db.fingerprint
    # described again from the bag it records (what a Filter Early, Match Late mask needs)
    from fmap_vpr.bags.describe import redescribe_database
    from fmap_vpr.extractor import FeatureExtractor
    zeroed = FeatureExtractor('mobilenet_v2', 'conv2', zeroed=('conv1', [0, 5, 7]))
    again = redescribe_database(db, zeroed)
    assert again.fingerprint == db.fingerprint and again.metadata['zeroed']['maps'] == [0, 5, 7]
    np.testing.assert_array_equal(again.stamps, db.stamps)
    assert not np.allclose(again.descriptors, db.descriptors)
    assert main(['build-db', '--bag', str(tmp_path / 'missing'), '--out',
                 str(tmp_path / 'x.npz'), '--quiet']) == 1
