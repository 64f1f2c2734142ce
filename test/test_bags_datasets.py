"""RobotCar and St Lucia converters on tiny fixtures built in each dataset's raw layout."""

import datetime as dt
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from fmap_vpr.bags import ConvertOptions, Selection, bag_info, convert, read_bag_frames
from fmap_vpr.bags import messages as m
from fmap_vpr.bags.sources.robotcar import robotcar_source
from fmap_vpr.bags.sources.stlucia import DEFAULT_ORIGIN, st_lucia_source
from fmap_vpr.errors import FmapVprError
from fmap_vpr.image_messages import demosaic
from fmap_vpr.positions import PositionFrame

# In-process ROS graphs, node processes or real data: not in the fast tier.
pytestmark = pytest.mark.slow

QUIET = ConvertOptions(progress=False)
T0_US = 1418132416000000  # 2014-12-09 13:40:16 UTC
COLOURS = [(200, 100, 30), (30, 200, 100), (100, 30, 200), (250, 250, 10), (5, 60, 120),
           (90, 90, 90)]


def mosaic_gbrg(rgb: np.ndarray) -> np.ndarray:
    """Raw GBRG Bayer image of an RGB image (row 0: G B, row 1: R G)."""
    raw = np.empty(rgb.shape[:2], np.uint8)
    raw[0::2, 0::2] = rgb[0::2, 0::2, 1]
    raw[0::2, 1::2] = rgb[0::2, 1::2, 2]
    raw[1::2, 0::2] = rgb[1::2, 0::2, 0]
    raw[1::2, 1::2] = rgb[1::2, 1::2, 1]
    return raw


def make_robotcar(root: Path, missing: int = 4) -> Path:
    """A log folder: 6 stereo frames at 16 Hz (frame ``missing`` absent), GPS 5 Hz, INS 50 Hz."""
    log = root / '2014-12-09-13-21-02'
    centre = log / 'stereo' / 'centre'
    centre.mkdir(parents=True)
    lines = []
    for k, colour in enumerate(COLOURS):
        ts = T0_US + k * 62_500
        lines.append(f'{ts} {1 + k // 3}')
        if k != missing:
            rgb = np.empty((12, 16, 3), np.uint8)
            rgb[:] = colour
            cv2.imwrite(str(centre / f'{ts}.png'), mosaic_gbrg(rgb))
    (log / 'stereo.timestamps').write_text('\n'.join(lines) + '\n')
    (log / 'gps').mkdir()
    gps = ['timestamp,num_satellites,latitude,longitude,altitude,latitude_sigma,'
           'longitude_sigma,altitude_sigma,northing,easting,down,utm_zone']
    for k in range(-1, 4):  # 5 Hz, one fix before the first image
        ts = T0_US + k * 200_000
        gps.append(f'{ts},9,{51.76 + k * 1e-5},{-1.26},{70 + k},1.5,1.2,3.0,'
                   f'{5735500 + k},{620100 + k},{-70 - k},30U')
    (log / 'gps' / 'gps.csv').write_text('\n'.join(gps) + '\n')
    ins = ['timestamp,ins_status,latitude,longitude,altitude,northing,easting,down,utm_zone,'
           'velocity_north,velocity_east,velocity_down,roll,pitch,yaw']
    for k in range(0, 30):  # 50 Hz: easting grows 10 m/s, northing 1 m/s
        ts = T0_US + k * 20_000
        t = k * 0.02
        ins.append(f'{ts},INS_SOLUTION_GOOD,51.76,-1.26,70,{5735500 + t},{620100 + 10 * t},'
                   f'-70,30U,1,10,0,0,0,{math.radians(90)}')
    (log / 'gps' / 'ins.csv').write_text('\n'.join(ins) + '\n')
    return log


def test_demosaic_gbrg_exact_on_flat_colour():
    rgb = np.empty((8, 10, 3), np.uint8)
    rgb[:] = (200, 100, 30)
    np.testing.assert_array_equal(demosaic(mosaic_gbrg(rgb), 'gbrg')[2:-2, 2:-2],
                                  rgb[2:-2, 2:-2])


def test_robotcar_log_folder(tmp_path):
    log = make_robotcar(tmp_path)
    stats = convert(robotcar_source(log), tmp_path / 'rc', QUIET)
    assert (stats.frames, stats.poses) == (5, 5)
    info = bag_info(tmp_path / 'rc')
    # the fixes spanning the images' time span: 0 and 200 ms inside, 400 ms after the last
    assert info['topics'][m.GPS_TOPIC]['count'] == 3
    assert info['custom']['fmap_vpr.origin_utm'] == '620000.000,5735000.000'
    frame = PositionFrame.from_json(info['custom']['fmap_vpr.position_frame'])
    assert frame == PositionFrame.utm(30, False, 620000.0, 5735000.0)
    assert info['custom']['fmap_vpr.frame_indices'] == '0:4:1,5:6:1'
    frames = list(read_bag_frames(tmp_path / 'rc'))
    assert len(frames) == 5  # the missing chunk's frame is skipped
    kept = [0, 1, 2, 3, 5]
    for f, k in zip(frames, kept):
        assert f.stamp == pytest.approx((T0_US + k * 62_500) / 1e6)
        np.testing.assert_array_equal(f.image[6, 8], COLOURS[k])
        t = k * 0.0625
        np.testing.assert_allclose(f.position, [100 + 10 * t, 500 + t, 70], atol=1e-6)
        # GPS at 5 Hz interpolated at the image stamp: 1e-5 deg north per 200 ms
        assert f.navsat[0] == pytest.approx(51.76 + 1e-5 * t / 0.2, abs=1e-10)
        assert f.source_index == k
    by_gps = list(read_bag_frames(tmp_path / 'rc', position_topic=m.GPS_TOPIC))
    # the fixes go through the bag's UTM frame, like a node's NavSatFix
    np.testing.assert_allclose(by_gps[0].position, frame.from_latlon(51.76, -1.26, 70)[0],
                               atol=1e-6)
    north = by_gps[4].position[1] - by_gps[0].position[1]
    assert north == pytest.approx(1.5625e-5 * 111_250, rel=2e-3)  # 312.5 ms of 5 Hz fixes
    # stamps of the bag: images and GPS interleaved in time order
    from fmap_vpr.bags.reader import open_bag
    with open_bag(tmp_path / 'rc') as reader:
        times = [t for _, t, _ in reader.messages()]
        pose = next(m.deserialize(raw, c.msgtype) for c, _, raw in reader.messages()
                    if c.topic == m.POSE_TOPIC)
    assert times == sorted(times)
    assert pose.header.frame_id == 'map'
    # NED yaw 90 deg (east) -> ENU heading 0: identity orientation
    assert pose.pose.orientation.w == pytest.approx(1.0)


def test_robotcar_selection_and_errors(tmp_path):
    log = make_robotcar(tmp_path)
    convert(robotcar_source(log, utm_origin=(620100.0, 5735500.0)), tmp_path / 'sel',
            ConvertOptions(selection=Selection(1, 6, 2), progress=False))
    frames = list(read_bag_frames(tmp_path / 'sel'))
    assert [f.position[0] for f in frames] == pytest.approx([0.625, 1.875, 3.125], abs=1e-5)
    with pytest.raises(FmapVprError, match='stereo.timestamps'):
        robotcar_source(tmp_path)
    with pytest.raises(FmapVprError, match='unknown RobotCar camera'):
        robotcar_source(log, camera='rear')
    (log / 'stereo.timestamps').write_text('garbage line\n')
    with pytest.raises(FmapVprError, match='timestamp_us'):
        robotcar_source(log)


def make_st_lucia(root: Path, n: int = 12, lines: int | None = None) -> Path:
    trav = root / '190809_0845'
    trav.mkdir()
    writer = cv2.VideoWriter(str(trav / 'webcam_video.avi'), cv2.VideoWriter_fourcc(*'MJPG'),
                             15, (32, 24))
    assert writer.isOpened()
    for i in range(n):
        writer.write(np.full((24, 32, 3), 20 * i, np.uint8))
    writer.release()
    gps = [f'{-DEFAULT_ORIGIN[0] + i * 1e-4:.7f},{DEFAULT_ORIGIN[1]:.7f}'
           for i in range(lines if lines is not None else n)]
    (trav / 'fGPS.txt').write_text('\n'.join(gps) + '\n')
    return trav


def test_st_lucia_video_traverse(tmp_path):
    trav = make_st_lucia(tmp_path, lines=10)
    stats = convert(st_lucia_source(trav), tmp_path / 'stl',
                    ConvertOptions(selection=Selection(1, None, 2), progress=False))
    assert (stats.frames, stats.gps, stats.poses) == (6, 5, 5)  # frame 11 has no GPS line
    frames = list(read_bag_frames(tmp_path / 'stl'))
    epoch = dt.datetime(2009, 8, 19, 8, 45, tzinfo=dt.timezone(dt.timedelta(hours=10)))
    for f, i in zip(frames, range(1, 12, 2)):
        assert f.stamp == pytest.approx(epoch.timestamp() + i / 15, abs=1e-6)
        assert abs(float(f.image.mean()) - 20 * i) < 3  # MJPG is lossy
    lat = DEFAULT_ORIGIN[0] - 3e-4  # frame 3: southern hemisphere, sign restored
    assert frames[1].navsat[:2] == pytest.approx((lat, DEFAULT_ORIGIN[1]))
    assert frames[1].position == pytest.approx([0.0, -3e-4 * 110_800, 0.0], rel=3e-3, abs=1e-3)


def test_st_lucia_frames_folder(tmp_path):
    trav = make_st_lucia(tmp_path, n=2)
    (trav / 'frames').mkdir()
    for i in range(4):
        cv2.imwrite(str(trav / 'frames' / f'{i:05d}.png'), np.full((6, 6, 3), i, np.uint8))
    (trav / 'fGPS.txt').write_text(''.join(f'27.5,{153 + i * 1e-4}\n' for i in range(4)))
    source = st_lucia_source(trav, frames=Path('frames'), fps=5.0, origin=(-27.5, 153.0))
    convert(source, tmp_path / 'b', QUIET)
    frames = list(read_bag_frames(tmp_path / 'b'))
    assert [f.image[0, 0, 0] for f in frames] == [0, 1, 2, 3]
    assert np.diff([f.stamp for f in frames]) == pytest.approx([0.2] * 3)
    assert frames[3].position[0] == pytest.approx(3e-4 * 98_800, rel=3e-3)
    with pytest.raises(FmapVprError, match='fGPS'):
        st_lucia_source(tmp_path)


def test_st_lucia_gps_as_a_slower_receiver_stream(tmp_path):
    """--gps-rate 5 at 15 fps: a fix every 3rd frame, whatever frames --skip keeps."""
    trav = make_st_lucia(tmp_path, n=12)
    source = st_lucia_source(trav, gps_rate=5.0)
    stats = convert(source, tmp_path / 'stl',
                    ConvertOptions(selection=Selection(1, 10, 2), progress=False))
    assert (stats.frames, stats.poses) == (5, 5)  # frames 1, 3, 5, 7, 9
    info = bag_info(tmp_path / 'stl')
    assert info['custom']['fmap_vpr.gps_rate'] == '5'
    assert info['custom']['fmap_vpr.frame_indices'] == '1:10:2'
    from fmap_vpr.bags.reader import open_bag
    with open_bag(tmp_path / 'stl') as reader:
        fixes = [m.deserialize(raw, c.msgtype) for c, _, raw in reader.messages()
                 if c.topic == m.GPS_TOPIC]
    epoch = st_lucia_source(trav).epoch_s
    stamps = [m.stamp_ns_of(f) / 1e9 - epoch for f in fixes]
    assert stamps == pytest.approx([0.0, 0.2, 0.4, 0.6])  # frames 0, 3, 6, 9 (spanning 1..9)
    frames = list(read_bag_frames(tmp_path / 'stl', position_topic=m.GPS_TOPIC))
    exact = list(read_bag_frames(tmp_path / 'stl'))  # /ground_truth/pose: per frame
    for f, g in zip(frames, exact):
        # linear between fixes 3 frames apart on a straight track: the pose (to 0.1 mm)
        np.testing.assert_allclose(f.position, g.position, atol=1e-4)
    assert [f.source_index for f in frames] == [1, 3, 5, 7, 9]


def _read_fgps(path):
    from fmap_vpr.bags.sources.stlucia import read_fgps
    return read_fgps(path)


def _read_csv(path):
    from fmap_vpr.positions import read_positions_csv
    return read_positions_csv(path)


@pytest.mark.parametrize('name, text, message', [
    ('fGPS.txt', '-27.4975,153.0136\n-27.49,abc\n', r'fGPS.txt:2: expected "lat,lon"'),
    ('fGPS.txt', '-27.4975,153.0136\nnan,153.01\n',
     r'fGPS.txt:2: latitude nan / longitude 153.01 out of range'),
    ('fGPS.txt', '-27.4975,153.0136\n-27.49,253.0\n',
     r'fGPS.txt:2: latitude -27.49 / longitude 253.0 out of range'),
    ('positions.csv', 'lat,lon\n-27.4975,153.0136\n1.5,x\n',
     r'positions.csv:3: non-numeric value .x. in column .lon.'),
    ('positions.csv', 'lat,lon\n-27.4975,153.0136\ninf,153.0\n',
     r'positions.csv:3: lat inf is not finite'),
    ('positions.csv', 'lat,lon\n-27.4975,153.0136\n-97.0,153.0\n',
     r'positions.csv:3: lat -97.0 is out of range \(\|lat\| <= 90\)'),
    ('positions.csv', 'x,y\n0,0\n1,nan\n', r'positions.csv:3: y nan is not finite'),
])
def test_gps_and_position_files_with_bad_rows_name_the_line(tmp_path, name, text, message):
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(FmapVprError, match=message):
        (_read_fgps if name == 'fGPS.txt' else _read_csv)(path)
