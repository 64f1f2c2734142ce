"""Unit tests of the ROS helpers: image conversion, place_match codec, mask codec, sync, DDS."""

import os
from pathlib import Path

import numpy as np
import pytest
from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
from sensor_msgs.msg import CompressedImage, Image, PointCloud2, PointField

from fmap_vpr.errors import FmapVprError
from fmap_vpr.image_messages import ImageMessageError, image_message_to_rgb
from fmap_vpr.mask import FeatureMask
from fmap_vpr.matching import PlaceMatch
from fmap_vpr.ros import dds, qos
from fmap_vpr.ros.images import rgb_to_compressed, rgb_to_image
from fmap_vpr.ros.mask_msg import mask_to_msg, msg_to_mask
from fmap_vpr.ros.place_match import (
    decode_place_match,
    encode_place_match,
    mask_id,
    place_match_points,
)
from fmap_vpr.ros.sync import InterpolatingSynchroniser

from node_testing import header

REPO = Path(__file__).resolve().parents[1]
RNG = np.random.default_rng(0)
RGB = RNG.integers(0, 256, (5, 7, 3), dtype=np.uint8)


def _image(pixels: np.ndarray, encoding: str, step_pad: int = 0, bigendian=False) -> Image:
    h, w = pixels.shape[:2]
    row = pixels.reshape(h, -1).view(np.uint8)
    if step_pad:
        row = np.hstack([row, np.zeros((h, step_pad), np.uint8)])
    return Image(height=h, width=w, encoding=encoding, is_bigendian=int(bigendian),
                 step=row.shape[1], data=row.tobytes())


@pytest.mark.parametrize('encoding, pixels, expected', [
    ('rgb8', RGB, RGB),
    ('bgr8', RGB[:, :, ::-1], RGB),
    ('8UC3', RGB[:, :, ::-1], RGB),
    ('rgba8', np.dstack([RGB, np.full(RGB.shape[:2], 7, np.uint8)]), RGB),
    ('bgra8', np.dstack([RGB[:, :, ::-1], np.full(RGB.shape[:2], 7, np.uint8)]), RGB),
    ('mono8', RGB[:, :, 0], np.repeat(RGB[:, :, :1], 3, axis=2)),
])
def test_image_encodings(encoding, pixels, expected):
    out = image_message_to_rgb(_image(np.ascontiguousarray(pixels), encoding))
    assert out.dtype == np.uint8 and out.flags.c_contiguous
    np.testing.assert_array_equal(out, expected)
    # Row padding (step > width * bytes per pixel) is skipped.
    np.testing.assert_array_equal(
        image_message_to_rgb(_image(np.ascontiguousarray(pixels), encoding, step_pad=3)), expected)


@pytest.mark.parametrize('bigendian', [False, True])
def test_mono16(bigendian):
    wide = (RGB[:, :, 0].astype(np.uint16) << 8) | 0x5A
    pixels = wide.astype('>u2' if bigendian else '<u2')
    out = image_message_to_rgb(_image(pixels, 'mono16', bigendian=bigendian))
    np.testing.assert_array_equal(out, np.repeat(RGB[:, :, :1], 3, axis=2))


def test_round_trip_writers():
    for enc in ('rgb8', 'bgr8'):
        np.testing.assert_array_equal(image_message_to_rgb(rgb_to_image(RGB, encoding=enc)), RGB)
    png = image_message_to_rgb(rgb_to_compressed(RGB, fmt='png'))
    np.testing.assert_array_equal(png, RGB)
    assert image_message_to_rgb(rgb_to_compressed(RGB)).shape == RGB.shape


@pytest.mark.parametrize('msg, reason', [
    (Image(height=2, width=2, encoding='32FC1', step=8, data=bytes(16)), 'unsupported'),
    (Image(height=0, width=0, encoding='rgb8', step=0, data=b''), 'zero-size'),
    (Image(height=2, width=2, encoding='rgb8', step=6, data=b''), 'empty'),
    (Image(height=2, width=2, encoding='rgb8', step=6, data=bytes(7)), 'truncated'),
    (Image(height=2, width=2, encoding='rgb8', step=4, data=bytes(8)), 'step'),
])
def test_bad_images(msg, reason):
    with pytest.raises(ImageMessageError, match=reason):
        image_message_to_rgb(msg)


def test_bad_compressed():
    with pytest.raises(ImageMessageError, match='empty'):
        image_message_to_rgb(CompressedImage(format='jpeg', data=b''))
    jpeg = rgb_to_compressed(RGB)
    with pytest.raises(ImageMessageError, match='cannot decode'):
        image_message_to_rgb(CompressedImage(format='jpeg', data=bytes(jpeg.data[:20])))


def test_place_match_round_trip_with_positions():
    positions = np.array([[i * 1e4 + 0.125, -i * 2e3 + 0.5, 2.0] for i in range(10)])
    cands = [PlaceMatch(3, 0.9, 0.01, True, tuple(positions[3]), 1234.25, 103),
             PlaceMatch(7, 0.5, 0.3, False, tuple(positions[7]), 1236.5, 107, session=2)]
    msg = encode_place_match(header(12.5), cands, 'vpr_map', 'c0ffee12deadbeef')
    assert isinstance(msg, PointCloud2)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (12, 500000000)
    assert msg.header.frame_id == 'vpr_map' and msg.width == 2 and msg.height == 1
    assert [f.name for f in msg.fields] == ['x', 'y', 'z', 'reference_index',
                                           'reference_stamp', 'reference_frame', 'similarity',
                                           'quality', 'mask_id', 'accepted', 'session']
    # RViz2 and PCL need FLOAT32 x/y/z
    assert [f.datatype for f in msg.fields[:3]] == [PointField.FLOAT32] * 3
    assert msg.fields[4].datatype == PointField.FLOAT64  # stamps keep microseconds
    out = decode_place_match(msg)
    assert [h.reference_index for h in out] == [3, 7]
    # local coordinates (70 km, 14 km): float32 keeps them to a few millimetres
    assert out[1].position == pytest.approx(tuple(positions[7]), abs=0.005)
    assert out[0].accepted and not out[1].accepted
    assert out[1].similarity == pytest.approx(0.5) and out[0].quality == pytest.approx(0.01)
    assert (out[0].reference_stamp, out[0].reference_frame) == (1234.25, 103)
    assert (out[1].reference_stamp, out[1].reference_frame) == (1236.5, 107)
    assert [h.session for h in out] == [0, 2]   # the teach run of each reference
    points = place_match_points(msg)
    assert list(points['mask_id']) == [0xc0ffee12] * 2 == [mask_id('c0ffee12deadbeef')] * 2


def test_place_match_without_positions_and_foreign_layout():
    msg = encode_place_match(header(1.0), [PlaceMatch(4, 0.7, 0.05, True, None)], 'map')
    assert msg.header.frame_id == 'route'
    (h,) = decode_place_match(msg)
    assert (h.position, h.reference_index) == ((4.0, 0.0, 0.0), 4)
    # The decoder reads fields by name: a big-endian float32 layout from another tool.
    dt = np.dtype([('x', '>f4'), ('y', '>f4'), ('z', '>f4'), ('reference_index', '>u4'),
                   ('similarity', '>f4'), ('quality', '>f4'), ('accepted', 'u1')])
    pts = np.array([(1.5, 2.5, 0.0, 9, 0.25, 0.125, 1)], dtype=dt)
    types = [PointField.FLOAT32] * 3 + [PointField.UINT32, PointField.FLOAT32,
                                         PointField.FLOAT32, PointField.UINT8]
    fields = [PointField(name=n, offset=dt.fields[n][1], datatype=t, count=1)
              for n, t in zip(dt.names, types)]
    other = PointCloud2(height=1, width=1, fields=fields, is_bigendian=True,
                        point_step=dt.itemsize, row_step=dt.itemsize, data=pts.tobytes())
    (h,) = decode_place_match(other)
    assert (h.position, h.reference_index, h.similarity, h.quality, h.accepted) == (
        (1.5, 2.5, 0.0), 9, 0.25, 0.125, True)
    assert h.reference_stamp is None  # a field the other tool does not send
    with pytest.raises(ValueError, match='missing'):
        decode_place_match(PointCloud2(fields=fields[:3]))


def test_mask_message_round_trip_and_errors():
    mask = FeatureMask.from_flags('mobilenet_v2', 'features.11.conv.0',
                                  np.arange(384) % 3 == 0)
    msg = mask_to_msg(mask)
    assert msg.layout.dim[0].label == 'mobilenet_v2/features.11.conv.0'
    assert msg.layout.dim[0].size == 384 and len(msg.data) == 384
    back = msg_to_mask(msg)
    np.testing.assert_array_equal(back.kept, mask.kept)
    assert (back.backbone, back.layer, back.num_maps) == (mask.backbone, mask.layer, 384)
    bad = mask_to_msg(mask)
    bad.layout.dim[0].size = 100
    with pytest.raises(FmapVprError, match='entries'):
        msg_to_mask(bad)
    bad = mask_to_msg(mask)
    bad.layout.dim[0].label = 'nolayer'
    with pytest.raises(FmapVprError, match='label'):
        msg_to_mask(bad)
    bad = mask_to_msg(mask)
    bad.data = bytes(384)
    with pytest.raises(FmapVprError, match='keeps no map'):
        msg_to_mask(bad)
    bad.data = bytes([2] * 384)
    with pytest.raises(FmapVprError, match='0/1'):
        msg_to_mask(bad)


def test_synchroniser_interpolates_between_bracketing_positions():
    sync = InterpolatingSynchroniser(max_gap=1.0)
    assert sync.add_image(1.25, 'a') == []                       # no position yet: wait
    assert sync.add_position(1.0, [0.0, 0.0, 0.0]) == []         # still before the image
    (pair,) = sync.add_position(2.0, [10.0, -4.0, 2.0])          # brackets 1.25
    assert (pair.stamp, pair.image, pair.gap) == (1.25, 'a', 1.0)
    np.testing.assert_allclose(pair.position, [2.5, -1.0, 0.5])  # a quarter of the way
    # An image whose bracketing samples already arrived is decided at once.
    (pair,) = sync.add_image(1.5, 'b')
    np.testing.assert_allclose(pair.position, [5.0, -2.0, 1.0])
    # A sample at exactly the image stamp is used as it is.
    (pair,) = sync.add_image(2.0, 'c')
    np.testing.assert_allclose(pair.position, [10.0, -4.0, 2.0])
    # A dropout: the next sample is 3 s later; the images in between are refused.
    assert sync.add_image(2.5, 'd') == [] and sync.add_image(4.0, 'e') == []
    assert sync.add_position(5.0, [40.0, -4.0, 2.0]) == []
    assert (sync.stats.gap, sync.stats.last_gap) == (2, 3.0)
    # Never extrapolated: an image older than every buffered sample is refused.
    fresh = InterpolatingSynchroniser(max_gap=1.0)
    fresh.add_position(10.0, [0.0, 0.0, 0.0])
    assert fresh.add_image(9.9, 'old') == [] and fresh.stats.before_track == 1
    # An image after the newest sample waits (it is never paired with the last one alone).
    assert fresh.add_image(10.4, 'late') == [] and fresh.pending == 1
    (pair,) = fresh.add_position(10.8, [8.0, 0.0, 0.0])
    np.testing.assert_allclose(pair.position, [4.0, 0.0, 0.0])
    assert sync.stats.paired == 3 and sync.stats.unmatched == 2
    # 1 Hz fixes stamped to the nanosecond pass a 1 s maximum gap.
    ns = InterpolatingSynchroniser(max_gap=1.0)
    ns.add_position(0.0, [0.0, 0.0, 0.0])
    assert len(ns.add_position(1.000000001, [1.0, 0.0, 0.0]) + ns.add_image(0.5, 'x')) == 1
    # Bounded: the oldest undecided images go first.
    small = InterpolatingSynchroniser(1.0, max_images=2)
    for t in (1.0, 2.0, 3.0):
        small.add_image(t, t)
    assert small.stats.overflow == 1
    # Positions out of order (a bag restarted): start over.
    small.add_position(5.0, [0, 0, 0])
    small.add_position(4.0, [0, 0, 0])
    assert small.stats.resets == 1


def test_qos_profiles():
    assert qos.MASK_QOS.depth == 1
    assert qos.MASK_QOS.reliability == ReliabilityPolicy.RELIABLE
    assert qos.MASK_QOS.durability == DurabilityPolicy.TRANSIENT_LOCAL
    assert qos.SENSOR_QOS.reliability == ReliabilityPolicy.BEST_EFFORT


def test_apply_shm_profile_environment():
    env = {}
    setup = dds.apply_shm_profile(env)
    path = setup.profile
    assert setup.shipped and path.is_file() and path.name == 'fastdds_shm.xml'
    assert env['FASTDDS_DEFAULT_PROFILES_FILE'] == env['FASTRTPS_DEFAULT_PROFILES_FILE'] == str(
        path)
    assert 'shipped shared-memory profile' in setup.reason and str(path) in setup.reason
    user = {'FASTRTPS_DEFAULT_PROFILES_FILE': '/etc/my_profile.xml'}
    setup = dds.apply_shm_profile(user)
    assert setup.profile == Path('/etc/my_profile.xml') and not setup.shipped
    assert 'FASTDDS_DEFAULT_PROFILES_FILE' not in user  # the user's choice is left alone
    assert 'yours (FASTRTPS_DEFAULT_PROFILES_FILE=/etc/my_profile.xml)' in setup.reason
    # the user's own Fast DDS set-up: nothing set, the log says why
    for name, value in (('FASTDDS_BUILTIN_TRANSPORTS', 'LARGE_DATA'),
                        ('ROS_DISCOVERY_SERVER', '127.0.0.1:11811'),
                        ('RMW_IMPLEMENTATION', 'rmw_cyclonedds_cpp')):
        user = {name: value}
        setup = dds.apply_shm_profile(user)
        assert user == {name: value} and setup.profile is None and not setup.shipped
        assert f'{name}={value}' in setup.reason and 'not' in setup.reason
    assert dds.apply_shm_profile({'RMW_IMPLEMENTATION': 'rmw_fastrtps_cpp'}).shipped
    again = dds.apply_shm_profile(dict(env))  # set by a parent process: still ours
    assert again.shipped and 'already set' in again.reason
    assert os.environ is not env


def test_shipped_profile_has_a_large_shm_segment():
    config = dds.shm_profile_path().read_bytes()
    assert b'<segment_size>33554432</segment_size>' in config
    assert b'<useBuiltinTransports>false</useBuiltinTransports>' in config
    assert b'is_default_profile="true"' in config


def test_rate_window_uses_the_recent_window_only():
    from fmap_vpr.ros.diagnostics import RateWindow
    window = RateWindow(window_s=10.0)
    assert window.rates() == {} and window.span_s == 0.0
    window.sample({'frames_in': 0, 'dropped': 0}, now=0.0)
    assert window.increase() == {'frames_in': 0.0, 'dropped': 0.0}
    for t in range(1, 31):  # 10 Hz, half dropped, for 30 s ...
        window.sample({'frames_in': 10 * t, 'dropped': 5 * t}, now=float(t))
    assert window.rates() == {'frames_in': pytest.approx(10.0), 'dropped': pytest.approx(5.0)}
    for t in range(31, 51):  # ... then 20 s without drops
        window.sample({'frames_in': 300 + 10 * (t - 30), 'dropped': 150}, now=float(t))
    assert window.span_s == pytest.approx(10.0)
    assert window.increase() == {'frames_in': pytest.approx(100.0), 'dropped': 0.0}


def test_newest_item_worker_accounts_for_every_item():
    import threading

    from fmap_vpr.ros.worker import NewestItemWorker
    gate, started, done = threading.Event(), threading.Event(), threading.Event()
    seen, problems = [], []

    def process(item, received):
        if item == 'first':
            started.set()
            gate.wait(10)
        if item == 'bad':
            raise FmapVprError('bad input')
        if item == 'bug':
            raise ZeroDivisionError('division by zero')
        seen.append(item)
        if item == 'last':
            done.set()
        return item != 'skip'

    worker = NewestItemWorker(process, 'test_worker', lambda k, m: problems.append((k, m)))
    worker.submit('first')
    assert started.wait(10)  # the worker took it and waits on the gate
    for item in ('a', 'b', 'c'):  # a and b are replaced before the worker is free
        worker.submit(item)
    gate.set()
    for item in ('bad', 'bug', 'skip', 'last'):
        while not worker.idle:
            threading.Event().wait(0.01)
        worker.submit(item)
    assert done.wait(10)
    while not worker.idle:
        threading.Event().wait(0.01)
    worker.stop()
    counts = worker.snapshot()
    assert seen == ['first', 'c', 'skip', 'last']
    assert counts == {'submitted': 8, 'processed': 3, 'dropped': 2, 'rejected': 1, 'failed': 1}
    assert problems[0] == ('rejected', 'bad input')
    assert problems[1][0] == 'failed' and 'ZeroDivisionError' in problems[1][1]
    assert 'test_ros_helpers.py' in worker.last_problem  # where the fault happened
