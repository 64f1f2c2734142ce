"""A finer pooling as a user runs it: build-db --pooling, calibrate, a recognition node."""

import os

import numpy as np
import pytest
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import Image, PointCloud2
from test_mapping import _map, teach_bag  # noqa: F401 (the module's fixture)

from fmap_vpr.bags.describe import describe_bag
from fmap_vpr.cli import main
from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.errors import DatabaseMismatchError, StartupError
from fmap_vpr.extractor import FeatureExtractor
from fmap_vpr.images import read_image
from fmap_vpr.mask import FeatureMask
from fmap_vpr.pipeline import PlaceRecognizer
from fmap_vpr.ros.calibration_node import CalibrationNode
from fmap_vpr.ros.images import rgb_to_image
from fmap_vpr.ros.mask_msg import mask_to_msg, msg_to_mask
from fmap_vpr.ros.place_match import decode_place_match
from fmap_vpr.ros.recognition_node import RecognitionNode

from node_testing import (
    TEST_BACKBONE,
    TEST_LAYER,
    Collector,
    executor_with,
    header,
    spin_until,
    wait_for,
)

POOLING = 'gem3:1,2'  # 5 values per map, like pool5, so only the record tells them apart


@pytest.fixture(scope='module')
def built(shared_datasets, tmp_path_factory):
    """A pyramid-pooled DB of 30 day_right frames and a mask from 10 night frames (CLI)."""
    root = tmp_path_factory.mktemp('pooling')
    for src, dst in (('day_right', 'ref'), ('night_right', 'query')):
        (root / dst).mkdir()
        for i in range(30):
            name = f'Image{i:03d}.jpg'
            os.symlink(shared_datasets / 'gardens_point' / src / name, root / dst / name)
    common = ['--backbone', TEST_BACKBONE, '--layer', TEST_LAYER, '--pooling', POOLING,
              '--quiet']
    assert main(['build-db', '--images', str(root / 'ref'), '--out', str(root / 'db.npz'),
                 *common]) == 0
    # calibrate takes backbone, layer and pooling from the database
    assert main(['calibrate', '--db', str(root / 'db.npz'), '--query', str(root / 'query'),
                 '--calibration', '0:10', '--out', str(root / 'mask.yaml'), '--scale-free',
                 '--delta', '1', '--window', '5', '--quiet']) == 0
    return root


def test_the_database_and_mask_record_the_pooling(built):
    db = ReferenceDatabase.load(built / 'db.npz')
    mask = FeatureMask.load(built / 'mask.yaml')
    assert db.pooling == mask.pooling == POOLING and db.values == 5
    ext = FeatureExtractor(TEST_BACKBONE, TEST_LAYER, pooling=POOLING)
    refs = [read_image(p) for p in sorted((built / 'ref').iterdir())[:3]]
    np.testing.assert_allclose(db.descriptors[:3], ext.describe(refs), rtol=1e-5, atol=1e-6)
    paper = FeatureExtractor(TEST_BACKBONE, TEST_LAYER)
    assert not np.allclose(db.descriptors[:3], paper.describe(refs))
    with pytest.raises(DatabaseMismatchError, match=r'pooling gem3:1,2 \(this extractor: pool5'):
        db.check_extractor(paper.metadata())
    back = msg_to_mask(mask_to_msg(mask))
    assert back.pooling == POOLING and back.kept.tolist() == mask.kept.tolist()
    plain = FeatureMask.all_maps(TEST_BACKBONE, TEST_LAYER, db.num_maps)
    assert len(mask_to_msg(plain).layout.dim) == 1  # the paper's message is as before
    assert msg_to_mask(mask_to_msg(plain)).pooling == 'pool5'


def test_recognition_node_pools_queries_as_the_database(built, context):
    db = ReferenceDatabase.load(built / 'db.npz')
    mask = FeatureMask.load(built / 'mask.yaml')
    node = RecognitionNode(context=context, parameter_overrides=[
        Parameter('reference_db', value=str(built / 'db.npz')),
        Parameter('mask_file', value=str(built / 'mask.yaml')),
        Parameter('pooling', value=POOLING), Parameter('window', value=5),
        # the single-frame rule, so each answer is the offline single-frame match of its frame
        Parameter('top_k', value=3), Parameter('sequence_length', value=0)])
    offline = PlaceRecognizer(db, 5, mask=mask, top_k=3)
    ext = FeatureExtractor(TEST_BACKBONE, TEST_LAYER, pooling=POOLING)
    night = [read_image(p) for p in sorted((built / 'query').iterdir())[12:16]]
    client = Node('client', context=context)
    pub = client.create_publisher(Image, 'image', qos_profile_sensor_data)
    matches = Collector()
    client.create_subscription(PointCloud2, 'place_match', matches, 10)
    with executor_with(context, node, client) as ex:
        spin_until(ex, lambda: pub.get_subscription_count() > 0, what='discovery')
        for i, frame in enumerate(night):
            pub.publish(rgb_to_image(frame, header(10.0 + i)))
            got = decode_place_match(wait_for(ex, matches.future(i + 1), what='place_match'))
            want = offline.recognise(ext.describe_one(frame))
            assert [h.reference_index for h in got] == [c.reference_index for c in want]
            assert got[0].quality == pytest.approx(want[0].quality, rel=1e-4, abs=1e-6)


@pytest.mark.parametrize('pooling, message', [('pool5', 'built with gem3:1,2 pooling'),
                                              ('avg:2', 'bad pooling')])
def test_a_pooling_parameter_other_than_the_databases_fails_at_startup(built, context,
                                                                       pooling, message):
    params = [Parameter('reference_db', value=str(built / 'db.npz')),
              Parameter('pooling', value=pooling)]
    for node_class in (RecognitionNode, CalibrationNode):
        with pytest.raises(StartupError, match=message):
            node_class(context=context, parameter_overrides=params)



def test_mapping_node_pools_keyframes(context, teach_bag, tmp_path):  # noqa: F811
    """A map built on the robot with a pyramid pooling equals build-db's with it."""
    bag, _ = teach_bag
    _map(context, bag, tmp_path / 'live.npz', pooling=POOLING)
    live = ReferenceDatabase.load(tmp_path / 'live.npz')
    assert live.pooling == POOLING and len(live) >= 3
    built = describe_bag(FeatureExtractor(TEST_BACKBONE, TEST_LAYER, pooling=POOLING), bag,
                         progress=False)
    rows = [int(np.flatnonzero(built.stamps == s)[0]) for s in live.stamps]
    np.testing.assert_allclose(live.descriptors, built.descriptors[rows], rtol=1e-5, atol=1e-6)


def test_a_pooling_of_other_than_5_values_calibrates_and_evaluates(built, tmp_path):
    """`max:1,3` (10 values per map): the acceptance thresholds are chosen on those values."""
    common = ['--backbone', TEST_BACKBONE, '--layer', TEST_LAYER, '--pooling', 'max:1,3',
              '--quiet']
    report = tmp_path / 'report.json'
    assert main(['evaluate', '--reference', str(built / 'ref'), '--query', str(built / 'query'),
                 '--tolerance-frames', '2', '--calibration', '0:10', '--test', '10:',
                 '--window', '5', '--json', str(report), *common]) == 0
    import json
    assert json.loads(report.read_text())['acceptance']
    db_path, mask_path = tmp_path / 'db.npz', tmp_path / 'mask.yaml'
    assert main(['build-db', '--images', str(built / 'ref'), '--out', str(db_path),
                 *common]) == 0
    assert main(['calibrate', '--db', str(db_path), '--query', str(built / 'query'),
                 '--calibration', '0:10', '--window', '5', '--out', str(mask_path),
                 '--quiet']) == 0
    db, mask = ReferenceDatabase.load(db_path), FeatureMask.load(mask_path)
    assert db.values == 10 and mask.pooling == 'max:1,3'
    assert 'acceptance' in mask.params
