"""The recognition node with an approximate index: stored once, loaded at the next start."""

import threading

import numpy as np
import pytest
from rclpy.parameter import Parameter

from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.index import ApproximateIndex, index_key
from fmap_vpr.pipeline import PlaceRecognizer, calibrate_against_database
from fmap_vpr.ros.images import rgb_to_image
from fmap_vpr.ros.mask_msg import mask_to_msg
from fmap_vpr.ros.place_match import decode_place_match
from fmap_vpr.ros.recognition_node import RecognitionNode

from node_testing import executor_with, header, recognition_client, spin_until, wait_for


def _node(context, db_path, index_dir, kind='ivf'):
    return RecognitionNode(context=context, parameter_overrides=[
        Parameter('reference_db', value=str(db_path)), Parameter('window', value=5),
        Parameter('index', value=kind), Parameter('index_dir', value=str(index_dir))])


def test_node_matches_with_a_stored_index(context, databases, night, night_pooled, tmp_path,
                                          monkeypatch):
    db = ReferenceDatabase.load(databases['route'])
    folder = tmp_path / 'indexes'
    node = _node(context, databases['route'], folder)
    assert node.db.memory_mapped  # the node reads the rows it needs from the file
    stored = folder / index_key(db.fingerprint, None, db.layer, 'ivf', db.metadata)
    assert (stored / 'meta.json').is_file()
    # The map is small: every list is searched and the shortlist holds every reference, so
    # the node's answer is the exact one (of the stored float16 rows).
    exact = PlaceRecognizer(db, 5, index='exact', store='float16')
    client, pub, _, matches = recognition_client(context)
    with executor_with(context, node, client) as ex:
        spin_until(ex, lambda: pub.get_subscription_count() > 0, what='discovery')
        for k in (3, 7):
            n = len(matches.messages)
            pub.publish(rgb_to_image(night[k], header(float(k))))
            got = decode_place_match(wait_for(ex, matches.future(n + 1)))
            want = exact.recognise(night_pooled[k])
            # The best first; the order of the others may differ where their similarities
            # tie to float32 precision (the exact scan ranks them in float32).
            assert got[0].reference_index == want[0].reference_index
            quality = {c.reference_index: c.quality for c in want}
            assert set(quality) == {c.reference_index for c in got}
            for c in got:
                assert c.quality == pytest.approx(quality[c.reference_index], rel=1e-6,
                                                  abs=1e-6)
        _, _, values = node.diagnostic_status()
        assert values['index'] == 'ivf'
    node.destroy_node()
    client.destroy_node()

    def no_build(*args, **kwargs):
        raise AssertionError('the stored index was built again')

    monkeypatch.setattr(ApproximateIndex, 'build', no_build)
    again = _node(context, databases['route'], folder)
    assert again.recognizer.matcher.index_kind == 'ivf'
    assert np.isfinite(again.recognizer.match(night_pooled[3])[1])
    again.destroy_node()


def test_a_new_mask_is_indexed_in_the_background_while_the_old_index_answers(
        context, databases, night, night_pooled, tmp_path, monkeypatch):
    db = ReferenceDatabase.load(databases['route'])
    mask = calibrate_against_database(night_pooled[:5], np.arange(5), db, exclusion=5)
    node = _node(context, databases['route'], tmp_path / 'indexes', kind='hnsw')
    real_build = ApproximateIndex.build
    entered, release = threading.Event(), threading.Event()

    def held(cls, *args, **kwargs):  # the new mask's index takes its time
        entered.set()
        assert release.wait(60), 'the test never released the build'
        return real_build(*args, **kwargs)

    monkeypatch.setattr(ApproximateIndex, 'build', classmethod(held))
    client, pub, mask_pub, matches = recognition_client(context)

    def answer(k):
        n = len(matches.messages)
        pub.publish(rgb_to_image(night[k], header(float(k))))
        return decode_place_match(wait_for(ex, matches.future(n + 1)))

    with executor_with(context, node, client) as ex:
        spin_until(ex, lambda: pub.get_subscription_count() > 0
                   and mask_pub.get_subscription_count() > 0, what='discovery')
        mask_pub.publish(mask_to_msg(mask))
        spin_until(ex, entered.is_set, what='the new index build')
        # Meanwhile frames are matched with the previous index (all maps).
        got = answer(3)
        want = PlaceRecognizer(db, 5, index='exact', store='float16').recognise(night_pooled[3])
        assert got[0].reference_index == want[0].reference_index
        level, message, values = node.diagnostic_status()
        assert values['index'] == 'hnsw' and values['mask_fingerprint'] == ''
        assert 'preparing' in message
        release.set()
        spin_until(ex, lambda: node.prepared and node.next_recognizer.mask is not None,
                   what='the new index')
        got = answer(7)
        _, _, values = node.diagnostic_status()
        assert values['index'] == 'hnsw' and values['mask_fingerprint'] == mask.fingerprint
    masked = PlaceRecognizer(db, 5, mask=mask, index='exact', store='float16')
    assert got[0].reference_index == masked.recognise(night_pooled[7])[0].reference_index
    assert (tmp_path / 'indexes' / index_key(db.fingerprint, mask.fingerprint, db.layer, 'hnsw',
                                             db.metadata) / 'meta.json').is_file()
    node.destroy_node()
    client.destroy_node()
