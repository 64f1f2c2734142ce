"""Bad bags fail fast with a clear BagError (truncated, empty, unknown type, not a bag)."""

import shutil
import time

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer

from fmap_vpr.bags import BagError, ConvertOptions, bag_info, convert, read_bag_frames
from fmap_vpr.bags import messages as m
from fmap_vpr.bags.sources import FrameAlignedFolder, SourceFrame
from fmap_vpr.bags.writer import BagWriter


class _Tiny(FrameAlignedFolder):
    def __len__(self):
        return 20

    def frames(self, selection):
        for i in range(20):
            yield SourceFrame(i, 10**9 + i * 10**8,
                              lambda i=i: np.full((4, 6, 3), i, np.uint8), position=(i, 0, 0))


@pytest.fixture(params=['mcap', 'sqlite3'])
def tiny_bag(request, tmp_path):
    out = tmp_path / f'tiny_{request.param}'
    convert(_Tiny('folder', tmp_path), out, ConvertOptions(storage=request.param,
                                                           progress=False))
    return out


def test_bag_info_and_single_file(tiny_bag):
    info = bag_info(tiny_bag)
    assert info['message_count'] == 40 and info['duration'] == pytest.approx(1.9)
    storage_file = next(p for p in tiny_bag.iterdir() if p.suffix in ('.mcap', '.db3'))
    frames = list(read_bag_frames(storage_file))  # the storage file alone also works
    assert len(frames) == 20 and frames[7].image[0, 0, 0] == 7
    lone = tiny_bag.parent / f'lone{storage_file.suffix}'
    shutil.copy(storage_file, lone)  # even without its metadata.yaml
    info = bag_info(lone)
    assert info['message_count'] == 40
    assert info['custom']['fmap_vpr.pose_frame'] == 'route'
    assert len(list(read_bag_frames(lone))) == 20


@pytest.mark.parametrize('fraction', [0.0, 0.5, 0.97])
def test_truncated_bag_errors_fast(tiny_bag, tmp_path, fraction):
    bad = tmp_path / 'bad'
    shutil.copytree(tiny_bag, bad)
    storage_file = next(p for p in bad.iterdir() if p.suffix in ('.mcap', '.db3'))
    storage_file.write_bytes(storage_file.read_bytes()[:int(storage_file.stat().st_size
                                                            * fraction)])
    t0 = time.monotonic()
    with pytest.raises(BagError, match='cannot open bag|damaged or truncated'):
        list(read_bag_frames(bad))
    if fraction < 0.9:
        with pytest.raises(BagError):
            bag_info(bad)
    assert time.monotonic() - t0 < 2.0


def test_not_a_bag(tmp_path):
    with pytest.raises(BagError, match='does not exist'):
        bag_info(tmp_path / 'nothing')
    (tmp_path / 'empty_dir').mkdir()
    with pytest.raises(BagError, match='not a rosbag2 bag'):
        bag_info(tmp_path / 'empty_dir')
    (tmp_path / 'junk').mkdir()
    (tmp_path / 'junk' / 'metadata.yaml').write_text('{not: [valid')
    with pytest.raises(BagError, match='cannot open bag'):
        bag_info(tmp_path / 'junk')


def test_empty_bag(tmp_path):
    with BagWriter(tmp_path / 'empty') as bag:
        bag.add_topic(m.IMAGE_TOPIC, m.IMAGE)
    assert bag_info(tmp_path / 'empty')['message_count'] == 0
    with pytest.raises(BagError, match='no images'):
        list(read_bag_frames(tmp_path / 'empty'))


def test_unknown_type_and_wrong_topics(tmp_path, tiny_bag):
    # the same storage as tiny_bag: an MCAP and a sqlite3 bag with a type no one here knows
    plugin = StoragePlugin.SQLITE3 if tiny_bag.name.endswith('sqlite3') else StoragePlugin.MCAP
    path = tmp_path / 'unknown'
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        conn = writer.add_connection('/weird', 'my_pkg/msg/Weird', msgdef='int32 x',
                                     rihs01='RIHS01_' + '0' * 64)
        writer.write(conn, 1, b'\x00\x01\x00\x00\x07\x00\x00\x00')
    info = bag_info(path)
    assert info['topics'] == {'/weird': {'type': 'my_pkg/msg/Weird', 'count': 1}}
    with pytest.raises(BagError, match='no sensor_msgs/Image'):
        list(read_bag_frames(path))
    with pytest.raises(BagError, match='not in the bag'):
        list(read_bag_frames(tiny_bag, image_topic='/nope'))
    with pytest.raises(BagError, match='expected one of'):
        list(read_bag_frames(tiny_bag, image_topic=m.POSE_TOPIC))


def test_frame_indices_run_length():
    from fmap_vpr.bags.metadata import decode_frame_indices, encode_frame_indices
    for indices in ([0, 3, 6, 9], [5], [0, 1, 2, 4, 6, 8, 9], list(range(0, 3901, 3)), []):
        text = encode_frame_indices(indices)
        assert decode_frame_indices(text).tolist() == indices
    assert encode_frame_indices(range(0, 3901, 3)) == '0:3901:3'
    with pytest.raises(Exception, match='increase'):
        encode_frame_indices([3, 1])


def _ros1_gps_bag(path, shared=None):
    """A ROS 1 bag: 20 images at 16 Hz, NavSatFix at 5 Hz (one without a fix), odometry."""
    from scripts.dataset_layouts import ros1_fix, ros1_image, ros1_odometry, write_ros1_bag
    t0 = 1_418_132_416 * 10**9
    msgs = []
    for k in range(20):
        t = t0 + k * 62_500_000
        msgs.append(('/camera/image_raw', t, ros1_image(np.full((4, 6, 3), 10 * k, np.uint8),
                                                        t, k, 'bgr8' if k % 2 else 'rgb8')))
        msgs.append(('/odom', t, ros1_odometry((k * 0.625, 0.0, 0.0), t, 'odom', k)))
    for j in range(-1, 8):  # 5 Hz, from 200 ms before the first image to after the last
        t = t0 + j * 200_000_000
        msgs.append(('/gps/fix', t, ros1_fix(51.76 + j * 1e-5, -1.26, 70.0, t, j + 1,
                                             status=-1 if j == 4 else 0)))
    return write_ros1_bag(path, msgs)


def test_ros1_bag_is_read_like_a_rosbag2_one(tmp_path):
    bag = _ros1_gps_bag(tmp_path / 'drive.bag')
    info = bag_info(bag)
    assert info['storage'] == 'rosbag1' and info['custom'] == {}
    assert info['topics']['/gps/fix'] == {'type': m.NAVSAT_FIX, 'count': 9}
    frames = list(read_bag_frames(bag, position_topic='/gps/fix'))
    assert len(frames) == 20
    assert frames[3].image[0, 0].tolist() == [30, 30, 30]  # bgr8 decoded too
    # GPS at 5 Hz, interpolated: image k (62.5 k ms) lies between fixes floor(k/3.2) and +1.
    # The fix at 800 ms has no fix: images between 600 and 1000 ms bracket a 400 ms gap,
    # still within the default maximum gap, so they are interpolated across it.
    t = np.arange(20) * 0.0625
    lat = np.array([f.navsat[0] for f in frames])
    np.testing.assert_allclose(lat, 51.76 + 1e-5 * t / 0.2, atol=1e-11)
    north = np.array([f.position[1] for f in frames])
    np.testing.assert_allclose(north - north[0], 1e-5 * 111_250 * t / 0.2, rtol=3e-3, atol=1e-6)
    # a smaller maximum gap refuses the images inside the dropout
    strict = list(read_bag_frames(bag, position_topic='/gps/fix', max_position_gap=0.3))
    refused = [k for k, f in enumerate(strict) if f.position is None]
    assert refused == [k for k in range(20) if 0.6 < t[k] < 1.0]
    odom = list(read_bag_frames(bag, position_topic='/odom'))
    assert odom[7].position.tolist() == [7 * 0.625, 0.0, 0.0]


@pytest.mark.slow
def test_build_db_from_ros1_bag(tmp_path):
    from fmap_vpr.cli import main
    from fmap_vpr.database import ReferenceDatabase
    bag = _ros1_gps_bag(tmp_path / 'drive.bag')
    assert main(['build-db', '--bag', str(bag), '--position-topic', '/gps/fix', '--out',
                 str(tmp_path / 'db.npz'), '--quiet']) == 0
    db = ReferenceDatabase.load(tmp_path / 'db.npz')
    assert len(db) == 20 and db.position_frame.kind == 'enu'  # ENU at the first fix
    assert db.position_frame.origin[:2] == pytest.approx((51.76 - 1e-5, -1.26))
    assert main(['build-db', '--bag', str(bag), '--out', str(tmp_path / 'odom.npz'),
                 '--quiet']) == 0
    odom = ReferenceDatabase.load(tmp_path / 'odom.npz')  # the pose-like topic comes first
    assert odom.position_frame.kind == 'metric' and odom.frame_id == 'odom'
    np.testing.assert_allclose(odom.positions[:, 0], np.arange(20) * 0.625)
    # images whose bracketing fixes are too far apart are left out of the database
    assert main(['build-db', '--bag', str(bag), '--position-topic', '/gps/fix',
                 '--max-position-gap', '0.3', '--out', str(tmp_path / 'strict.npz'),
                 '--quiet']) == 0
    strict = ReferenceDatabase.load(tmp_path / 'strict.npz')
    t = np.arange(20) * 0.0625
    kept = [k for k in range(20) if not 0.6 < t[k] < 1.0]
    assert strict.indices.tolist() == kept and strict.extra['images_without_position'] == 6
