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
    path = tmp_path / 'unknown'
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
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
