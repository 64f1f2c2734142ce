from pathlib import Path

import cv2
import numpy as np
import pytest

from fmap_vpr.bags import ConvertOptions, Selection, bag_info, convert, read_bag_frames
from fmap_vpr.bags import messages as m
from fmap_vpr.bags.sources import (
    SYNTHETIC_EPOCH_S,
    folder_source,
    gardens_point_source,
    nordland_source,
)
from fmap_vpr.errors import FmapVprError
from fmap_vpr.images import resize_image

QUIET = {'progress': False}


def _rgb(path: Path) -> np.ndarray:
    return cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)


def _check_stamps(frames, fps):
    stamps = np.array([f.stamp for f in frames])
    assert (np.diff(stamps) > 0).all()
    idx = np.array([f.position[0] for f in frames])
    np.testing.assert_allclose(stamps, SYNTHETIC_EPOCH_S + idx / fps, atol=1e-6)


@pytest.mark.slow
def test_gardens_point_mcap_raw_roundtrip(shared_datasets, tmp_path):
    src_dir = shared_datasets / 'gardens_point' / 'day_right'
    source = gardens_point_source(shared_datasets / 'gardens_point', 'day_right')
    stats = convert(source, tmp_path / 'gp', ConvertOptions(**QUIET))
    assert (stats.frames, stats.poses, stats.gps) == (200, 200, 0)
    info = bag_info(tmp_path / 'gp')
    assert info['storage'] == 'mcap' and info['message_count'] == 400
    assert info['topics'][m.IMAGE_TOPIC] == {'type': m.IMAGE, 'count': 200}
    assert info['topics'][m.POSE_TOPIC]['count'] == 200
    assert info['duration'] == pytest.approx(199.0)  # 1 Hz default for Gardens Point
    assert info['custom']['fmap_vpr.pose_frame'] == 'route'
    frames = list(read_bag_frames(tmp_path / 'gp'))
    assert [f.index for f in frames] == list(range(200))
    _check_stamps(frames, 1.0)
    for i in (0, 57, 199):
        np.testing.assert_array_equal(frames[i].image, _rgb(src_dir / f'Image{i:03d}.jpg'))
        np.testing.assert_array_equal(frames[i].position, [i, 0, 0])
        assert frames[i].navsat is None
    assert not [p for p in tmp_path.iterdir() if p.name.startswith('.')]


def test_gardens_point_sqlite3_slice(shared_datasets, tmp_path):
    src_dir = shared_datasets / 'gardens_point' / 'night_right'
    opts = ConvertOptions(storage='sqlite3', selection=Selection(10, 100, 3), **QUIET)
    convert(gardens_point_source(src_dir), tmp_path / 'night', opts)
    assert bag_info(tmp_path / 'night')['storage'] == 'sqlite3'
    assert (tmp_path / 'night' / 'night.db3').is_file()
    frames = list(read_bag_frames(tmp_path / 'night'))
    assert [int(f.position[0]) for f in frames] == list(range(10, 100, 3))
    _check_stamps(frames, 1.0)
    for f in frames[::7]:
        name = f'Image{int(f.position[0]):03d}.jpg'
        np.testing.assert_array_equal(f.image, _rgb(src_dir / name))


@pytest.mark.slow
def test_gardens_point_jpeg_is_small_and_close(shared_datasets, tmp_path):
    src_dir = shared_datasets / 'gardens_point' / 'day_left'
    raw_bytes = sum(p.stat().st_size for p in src_dir.iterdir()) * 1.0
    stats = convert(gardens_point_source(src_dir), tmp_path / 'jpg',
                    ConvertOptions(image_format='jpeg', jpeg_quality=95, **QUIET))
    assert stats.bytes < 3 * raw_bytes  # vs ~300 MB raw
    info = bag_info(tmp_path / 'jpg')
    assert info['topics'][m.COMPRESSED_TOPIC] == {'type': m.COMPRESSED_IMAGE, 'count': 200}
    frames = list(read_bag_frames(tmp_path / 'jpg'))
    assert len(frames) == 200
    for i in (0, 150):
        diff = np.abs(frames[i].image.astype(int) - _rgb(src_dir / f'Image{i:03d}.jpg'))
        assert diff.mean() < 2.5


def test_nordland_seasons_line_up_with_crop_resize(shared_datasets, tmp_path):
    root = shared_datasets / 'nordland_tiny'
    opts = ConvertOptions(selection=Selection(100, 400, 10), crop=(8, 4, 48, 24),
                          resize=(24, 12), **QUIET)
    bags = {}
    for season in ('summer', 'winter'):
        stats = convert(nordland_source(root, season), tmp_path / season, opts)
        assert stats.frames == 30
        bags[season] = list(read_bag_frames(tmp_path / season))
    summer, winter = bags['summer'], bags['winter']
    assert [f.position[0] for f in summer] == [f.position[0] for f in winter] == \
        list(range(100, 400, 10))
    assert [f.stamp for f in summer] == [f.stamp for f in winter]
    _check_stamps(summer, 10.0)
    # images-NNNNN.png: the k-th file (0-based) is images-{10 (k + 1):05d}.png
    src = _rgb(root / 'winter' / 'images-01010.png')[4:28, 8:56]
    # convert --resize uses the extractor's resize (antialiased when shrinking)
    np.testing.assert_array_equal(winter[0].image, resize_image(src, 12, 24))


def test_existing_output_and_atomic_failure(tmp_path):
    folder = tmp_path / 'imgs'
    folder.mkdir()
    for i in range(4):
        cv2.imwrite(str(folder / f'f{i}.png'), np.full((6, 8, 3), i * 40, np.uint8))
    (folder / 'f4.png').write_bytes(b'not a png')
    out = tmp_path / 'bag'
    with pytest.raises(FmapVprError, match='cannot read image'):
        convert(folder_source(folder), out, ConvertOptions(**QUIET))
    assert sorted(p.name for p in tmp_path.iterdir()) == ['imgs']  # nothing half-written
    convert(folder_source(folder), out, ConvertOptions(selection=Selection(0, 2), **QUIET))
    with pytest.raises(FmapVprError, match='exists already'):
        convert(folder_source(folder), out, ConvertOptions(**QUIET))
    convert(folder_source(folder), out, ConvertOptions(selection=Selection(1, 4),
                                                       overwrite=True, **QUIET))
    frames = list(read_bag_frames(out))
    assert [f.position[0] for f in frames] == [1, 2, 3]
    assert frames[2].image[0, 0, 0] == 120
    with pytest.raises(FmapVprError, match='no frames selected'):
        convert(folder_source(folder), tmp_path / 'none',
                ConvertOptions(selection=Selection(50), **QUIET))
    assert not (tmp_path / 'none').exists()
    with pytest.raises(FmapVprError, match='exceeds'):
        convert(folder_source(folder), tmp_path / 'crop',
                ConvertOptions(crop=(0, 0, 9, 9), **QUIET))


def _image_folder(path: Path, n: int) -> Path:
    path.mkdir()
    for i in range(n):
        cv2.imwrite(str(path / f'img{i}.jpg'), np.full((8, 8, 3), 10 * i, np.uint8))
    return path


def test_folder_csv_latlon_and_xy(tmp_path):
    folder = _image_folder(tmp_path / 'walk', 12)  # img10 sorts after img9 (natural order)
    rows = ['filename,timestamp,lat,lon,alt']
    for i in reversed(range(12)):  # row order must not matter with a filename column
        rows.append(f'img{i}.jpg,{1600000000 + 0.5 * i},{-27.5 + i * 1e-5},153.0,{20 + i}')
    (tmp_path / 'gps.csv').write_text('\n'.join(rows) + '\n')
    source = folder_source(folder, tmp_path / 'gps.csv', origin=(-27.5, 153.0))
    stats = convert(source, tmp_path / 'bag', ConvertOptions(storage='sqlite3', **QUIET))
    assert (stats.frames, stats.gps, stats.poses) == (12, 12, 12)
    frames = list(read_bag_frames(tmp_path / 'bag'))
    assert [f.stamp for f in frames] == pytest.approx([1600000000 + 0.5 * i for i in range(12)])
    assert frames[11].navsat == pytest.approx((-27.5 + 11e-5, 153.0, 31.0))
    assert frames[11].position == pytest.approx([0.0, 11e-5 * 110_790, 11.0], rel=2e-3,
                                                abs=1e-6)
    assert frames[10].image[0, 0, 0] == pytest.approx(100, abs=2)
    assert bag_info(tmp_path / 'bag')['custom']['fmap_vpr.pose_frame'] == 'map'

    (tmp_path / 'xy.csv').write_text('x,y\n' + ''.join(f'{i * 2.0},{-i}\n' for i in range(12)))
    convert(folder_source(folder, tmp_path / 'xy.csv'), tmp_path / 'xy', ConvertOptions(**QUIET))
    frames = list(read_bag_frames(tmp_path / 'xy'))
    np.testing.assert_allclose(frames[3].position, [6.0, -3.0, 0.0])
    assert frames[3].navsat is None

    (tmp_path / 'short.csv').write_text('x,y\n1,2\n')
    with pytest.raises(FmapVprError, match='1 rows but'):
        folder_source(folder, tmp_path / 'short.csv')


def test_folder_csv_yaw_becomes_the_pose_orientation(tmp_path):
    folder = _image_folder(tmp_path / 'walk', 3)
    # yaw in radians; an empty cell is unknown: that pose carries no orientation
    (tmp_path / 'yaw.csv').write_text('x,y,yaw\n0,0,1.5\n1,0,\n2,0,-3.0\n')
    convert(folder_source(folder, tmp_path / 'yaw.csv'), tmp_path / 'bag',
            ConvertOptions(**QUIET))
    frames = list(read_bag_frames(tmp_path / 'bag'))
    assert frames[0].yaw == pytest.approx(1.5) and frames[2].yaw == pytest.approx(-3.0)
    assert frames[1].yaw is None
    (tmp_path / 'deg.csv').write_text('x,y,yaw\n0,0,0\n1,0,90\n2,0,0\n')
    with pytest.raises(FmapVprError, match=r'yaw 90.0 of image img1.jpg .*radians'):
        folder_source(folder, tmp_path / 'deg.csv')


def test_demo_route_is_written_straight_to_a_bag(tmp_path):
    from fmap_vpr.cli import main
    from fmap_vpr.synthetic import demo_traverses
    reference, query = demo_traverses('winter')
    for name, traverse in (('reference', reference), ('query', query)):
        out = tmp_path / name
        assert main(['convert', 'demo', name, str(out), '--condition', 'winter',
                     '--num-places', '6', '--end', '4', '--no-progress']) == 0
        frames = list(read_bag_frames(out))
        assert [f.index for f in frames] == [0, 1, 2, 3]
        xy = traverse.positions(6)
        for f in frames:
            np.testing.assert_array_equal(f.image, traverse.render(f.index, 6))
            np.testing.assert_allclose(f.position, [*xy[f.index], 0.0])
        assert bag_info(out)['custom']['fmap_vpr.pose_frame'] == 'map'
    assert not np.array_equal(query.render(1, 6), reference.render(1, 6))
