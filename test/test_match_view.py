"""The match picture (query | reference, text, mask strip) and where its references come from.

Real Gardens Point frames; the reference panels are compared with the source images read
and scaled here, and the database's recorded source size with the files' own.
"""

import os
import time

import numpy as np
import pytest

from fmap_vpr.bags import ConvertOptions, Selection, convert
from fmap_vpr.bags.describe import describe_bag
from fmap_vpr.bags.sources import gardens_point_source
from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.describe import database_from_images
from fmap_vpr.images import read_image
from fmap_vpr.match_view import (
    ACCEPTED_RGB,
    BAND_HEIGHT,
    PANEL_HEIGHT,
    REJECTED_RGB,
    STRIP_HEIGHT,
    MaskView,
    ReferenceImages,
    draw_match,
    fit_height,
)
from fmap_vpr.matching import PlaceMatch


@pytest.fixture(scope='module')
def folder_db(gp, extractor, tmp_path_factory):
    """A database of day_right 0..9 (an image folder of links), recording its source."""
    folder = tmp_path_factory.mktemp('refs')
    for i in range(10):
        os.symlink(gp / 'day_right' / f'Image{i:03d}.jpg', folder / f'Image{i:03d}.jpg')
    return database_from_images(extractor, folder, progress=False), folder


def test_the_picture_shows_query_reference_verdict_and_mask(gp):
    query = read_image(gp / 'night_right' / 'Image005.jpg')     # 640x360
    reference = read_image(gp / 'day_right' / 'Image006.jpg')   # 960x540
    kept = np.arange(0, 100, 2)
    for accepted, colour in ((True, ACCEPTED_RGB), (False, REJECTED_RGB)):
        match = PlaceMatch(6, 0.9, 0.05 if accepted else 0.4, accepted)
        pic = draw_match(query, reference, match, MaskView('net/layer', kept, 100), 0.1, 5.0)
        width = round(640 * PANEL_HEIGHT / 360)
        assert pic.shape == (PANEL_HEIGHT + BAND_HEIGHT + STRIP_HEIGHT, 2 * width, 3)
        left, right = pic[:PANEL_HEIGHT, :width], pic[:PANEL_HEIGHT, width:]
        # below the label, the panels are the images scaled to the panel height
        want_left = fit_height(query, PANEL_HEIGHT)
        assert np.abs(left[30:].astype(int) - want_left[30:]).mean() < 1
        want_right = fit_height(reference, PANEL_HEIGHT)
        assert np.abs(right[30:-8, 8:-8].astype(int) - want_right[30:-8, 8:-8]).mean() < 1
        assert tuple(right[PANEL_HEIGHT // 2, 1]) == colour  # the border says the verdict
        band = pic[PANEL_HEIGHT:PANEL_HEIGHT + BAND_HEIGHT, :width]
        assert (np.abs(band.astype(int) - colour).sum(axis=2) < 60).any()  # coloured text
        strip = pic[-STRIP_HEIGHT:, :, 0]
        # one stretched column per map: kept (even) maps bright, removed (odd) ones dark
        columns = strip[0, (np.arange(100) * 2 * width + width) // 100]
        np.testing.assert_array_equal(columns > 128, np.arange(100) % 2 == 0)
    missing = draw_match(query, None, match, MaskView('all', None, 100), 0.1)
    assert missing[:PANEL_HEIGHT, width + 10:-10].std() < 25  # a flat grey placeholder
    assert (missing[-STRIP_HEIGHT:] > 128).all()               # every map used


def test_references_from_the_databases_image_folder(folder_db):
    db, folder = folder_db
    images = ReferenceImages(db)
    assert images.problem == ''
    for row in (0, 7, 3):
        want = fit_height(read_image(folder / f'Image{row:03d}.jpg'), PANEL_HEIGHT)
        got = images.get(row)  # decoded at half scale (the JPEG's DCT), then scaled
        assert got.shape == want.shape and np.abs(got.astype(int) - want).mean() < 3
        assert np.abs(images.get((row + 5) % 10).astype(int) - want).mean() > 10
    plain = ReferenceDatabase(db.descriptors, {k: v for k, v in db.metadata.items()
                                               if k != 'source'})
    none = ReferenceImages(plain)
    assert none.get(0) is None and 'records no image folder or bag' in none.missing


def test_references_from_the_databases_bag(gp, extractor, tmp_path):
    convert(gardens_point_source(gp / 'day_right'), tmp_path / 'bag',
            ConvertOptions(selection=Selection(0, 12, 2), progress=False))
    db = describe_bag(extractor, tmp_path / 'bag', progress=False)
    images = ReferenceImages(db)
    first = images.get(4)  # starts reading the bag in the background
    deadline = time.monotonic() + 30
    while images.get(4) is None and time.monotonic() < deadline:
        assert 'loading' in images.missing or first is not None
        time.sleep(0.05)
    got = images.get(4)
    want = fit_height(read_image(gp / 'day_right' / 'Image008.jpg'), PANEL_HEIGHT)  # row 4
    assert got.shape == want.shape
    assert np.abs(got.astype(int) - want).mean() < 3  # a JPEG thumbnail
    other = fit_height(read_image(gp / 'day_right' / 'Image000.jpg'), PANEL_HEIGHT)
    assert np.abs(got.astype(int) - other).mean() > 10


def test_the_database_records_its_source_size_and_crop(folder_db, tmp_path):
    db, _ = folder_db
    assert db.source_image == {'size': [960, 540], 'crop': list(db.metadata['crop'])}
    assert db.image_size_mismatch(960, 540) == ''
    scaled = db.image_size_mismatch(640, 360)
    assert '640x360' in scaled and '960x540' in scaled and 'same aspect' in scaled
    assert 'another aspect' in db.image_size_mismatch(640, 480)
    assert ReferenceDatabase.load(db.save(tmp_path / 'db.npz')).source_image == db.source_image
    from fmap_vpr.database import QuerySizeCheck
    check = QuerySizeCheck(db)
    assert check.update(960, 540) == '' and check.values()['image_size_warning'] == ''
    assert 'another aspect' in check.update(640, 480)  # a new size: warned
    assert check.update(640, 480) == ''                 # the same stream: not again
    assert check.values() == {'query_image_size': '640x480',
                              'reference_image_size': '960x540',
                              'image_size_warning': check.warning} and check.warning
    old = ReferenceDatabase(db.descriptors, {k: v for k, v in db.metadata.items()
                                             if k != 'source_image'})
    assert QuerySizeCheck(old).update(640, 480) == ''  # size not recorded: nothing to say


def test_the_node_draws_match_image_only_while_subscribed(context, folder_db, tmp_path, gp):
    """recognition_node's ~/match_image: nothing drawn unwatched; watched, the picture of
    the best match it published; a query size unlike the references' warned once."""
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import Image, PointCloud2

    from fmap_vpr.image_messages import image_message_to_rgb
    from fmap_vpr.ros.images import rgb_to_image
    from fmap_vpr.ros.place_match import decode_place_match
    from fmap_vpr.ros.qos import SENSOR_QOS
    from fmap_vpr.ros.recognition_node import RecognitionNode

    from node_testing import Collector, executor_with, header, spin_until, wait_for
    db, folder = folder_db
    db_path = db.save(tmp_path / 'refs.npz')
    node = RecognitionNode(context=context, parameter_overrides=[
        Parameter('reference_db', value=str(db_path)),
        Parameter('diagnostics_period', value=0.2)])
    client = Node('client', context=context)
    pub = client.create_publisher(Image, 'image', SENSOR_QOS)
    matches, pictures, diags = Collector(), Collector(), Collector()
    client.create_subscription(PointCloud2, 'place_match', matches, 10)
    client.create_subscription(DiagnosticArray, '/diagnostics', diags, 10)
    queries = [read_image(gp / 'night_right' / f'Image{i:03d}.jpg') for i in (2, 6)]
    with executor_with(context, node, client) as ex:
        spin_until(ex, lambda: pub.get_subscription_count() > 0, what='discovery')
        pub.publish(rgb_to_image(queries[0], header(1.0)))
        wait_for(ex, matches.future(1), what='place_match')
        assert node._match_image.drawn == 0  # nobody watched: nothing drawn
        client.create_subscription(Image, '/recognition_node/match_image', pictures, 1)
        spin_until(ex, lambda: node._match_image.watched, what='match_image subscriber')
        pub.publish(rgb_to_image(queries[1], header(2.0)))
        best = decode_place_match(wait_for(ex, matches.future(2), what='place_match'))[0]
        msg = wait_for(ex, pictures.future(1), what='match_image')
        assert msg.header.stamp.sec == 2 and msg.encoding == 'rgb8'
        pic = image_message_to_rgb(msg)
        width = round(640 * PANEL_HEIGHT / 360)
        assert pic.shape == (PANEL_HEIGHT + BAND_HEIGHT + STRIP_HEIGHT, 2 * width, 3)
        want = fit_height(read_image(folder / f'Image{best.reference_index:03d}.jpg'),
                          PANEL_HEIGHT)
        right = pic[30:PANEL_HEIGHT - 8, width + 8:-8].astype(int)
        assert np.abs(right - want[30:-8, 8:-8]).mean() < 3  # the matched reference
        colour = ACCEPTED_RGB if best.accepted else REJECTED_RGB
        assert tuple(pic[PANEL_HEIGHT // 2, width + 1]) == colour
        assert np.abs(pic[30:PANEL_HEIGHT, :width].astype(int)
                      - fit_height(queries[1], PANEL_HEIGHT)[30:]).mean() < 1
        spin_until(ex, lambda: any(
            'image_size_warning' in {v.key for v in s.values}
            and dict((v.key, v.value) for v in s.values)['query_image_size'] == '640x360'
            for m in diags.messages for s in m.status), what='diagnostics with the sizes')
    values = dict((v.key, v.value) for v in diags.messages[-1].status[0].values)
    assert values['reference_image_size'] == '960x540'
    assert 'same aspect at another size' in values['image_size_warning']
