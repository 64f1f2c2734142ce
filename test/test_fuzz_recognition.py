"""Property-based tests of the recognition path: whatever arrives, only a clear error comes out.

The recognition node's worker counts a frame whose processing raises
:class:`~fmap_vpr.errors.FmapVprError` as rejected (with the reason) and anything else as a
failure. Here arbitrary image messages, feature-mask messages and descriptor arrays go
through the very functions the node's callbacks run: each must either be answered or be
refused with an ``FmapVprError``, never with another exception (a bug).
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from rclpy.parameter import Parameter
from sensor_msgs.msg import CompressedImage, Image
from std_msgs.msg import MultiArrayDimension, MultiArrayLayout, UInt8MultiArray

from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.errors import FmapVprError
from fmap_vpr.image_messages import SUPPORTED_ENCODINGS, encode_compressed
from fmap_vpr.matching import Matcher, match
from fmap_vpr.pipeline import PlaceRecognizer
from fmap_vpr.ros.mask_msg import msg_to_mask
from fmap_vpr.ros.recognition_node import RecognitionNode
from fmap_vpr.ros.recognizers import MaskRequest

from node_testing import executor_with, spin_until

# In-process ROS graphs, node processes or real data: not in the fast tier.
pytestmark = pytest.mark.slow

SETTINGS = settings(max_examples=120, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.function_scoped_fixture,
                                           HealthCheck.too_slow])

encodings = st.sampled_from([*SUPPORTED_ENCODINGS, 'RGB8', 'nv12', '32FC1', '', 'bayer_xyzw8'])
raw_images = st.builds(
    lambda h, w, enc, step_extra, big, data: Image(
        height=h, width=w, encoding=enc, is_bigendian=big,
        step=max(0, w * 3 + step_extra), data=data),
    st.integers(0, 48), st.integers(0, 48), encodings, st.integers(-8, 8), st.integers(0, 1),
    st.binary(max_size=48 * 48 * 4))
picture = np.random.default_rng(0).integers(0, 255, (40, 56, 3), dtype=np.uint8)
valid_jpeg = encode_compressed(picture, 'jpeg')[1]
compressed_images = st.builds(
    lambda fmt, data: CompressedImage(format=fmt, data=data),
    st.sampled_from(['jpeg', 'png', 'rgb8; jpeg compressed bgr8', '', 'tiff']),
    st.one_of(st.binary(max_size=2048),
              st.integers(0, len(valid_jpeg)).map(lambda n: valid_jpeg[:n]),
              st.binary(min_size=1, max_size=64).map(lambda b: valid_jpeg[:200] + b)))


@pytest.fixture
def ready_node(context, databases):
    """A recognition node of the route DB, its recognizer ready (all maps)."""
    node = RecognitionNode(context=context, parameter_overrides=[
        Parameter('reference_db', value=str(databases['route'])),
        Parameter('wait_for_mask', value=False)])
    with executor_with(context, node) as ex:
        spin_until(ex, lambda: node.next_recognizer is not None,
                   what='the recognizer')
        yield node


def _answered_or_refused(call) -> bool:
    try:
        call()
    except FmapVprError:
        return False
    return True


@SETTINGS
@given(msg=st.one_of(raw_images, compressed_images))
def test_any_image_message_is_answered_or_refused_with_a_reason(ready_node, msg):
    _answered_or_refused(lambda: ready_node._process_frame(msg, time.monotonic()))


def test_the_fuzzed_frames_include_answers(ready_node):
    # The strategies reach the matcher, not only the decoder's refusals.
    ok = Image(height=40, width=56, encoding='rgb8', step=168, data=picture.tobytes())
    assert _answered_or_refused(lambda: ready_node._process_frame(ok, time.monotonic()))
    jpeg = CompressedImage(format='jpeg', data=valid_jpeg)
    assert _answered_or_refused(lambda: ready_node._process_frame(jpeg, time.monotonic()))


labels = st.one_of(
    st.sampled_from(['mobilenet_v2/features.11.conv.0', 'mobilenet_v2/features.3',
                     'alexnet/conv2', 'mobilenet_v2/', '/features.11.conv.0',
                     'mobilenet_v2/features.11.conv.0->features.99', '']),
    st.text(max_size=40))
mask_messages = st.builds(
    lambda label, size, offset, data, extra: UInt8MultiArray(
        layout=MultiArrayLayout(
            dim=[MultiArrayDimension(label=label, size=size, stride=size),
                 *([MultiArrayDimension(label=extra, size=0, stride=0)]
                   if extra is not None else [])],
            data_offset=offset),
        data=data),
    labels, st.integers(0, 400), st.integers(0, 8),
    st.one_of(st.binary(max_size=400),
              st.lists(st.integers(0, 1), min_size=384, max_size=392).map(bytes)),
    st.one_of(st.none(), st.text(max_size=30), st.just('database 0123456789abcdef')))


@SETTINGS
@given(msg=mask_messages)
def test_any_mask_message_is_taken_or_refused_with_a_reason(ready_node, msg):
    def take() -> None:
        ready_node._prepare_mask(MaskRequest('topic feature_mask', msg_to_mask(msg)),
                                 time.monotonic())
    _answered_or_refused(take)


# No subnormals: OpenVINO, loaded by earlier tests, sets the CPU to flush them to zero.
descriptor_values = st.floats(allow_nan=True, allow_infinity=True, allow_subnormal=False,
                              width=32)


@settings(max_examples=200, deadline=None, derandomize=True)
@given(refs=hnp.arrays(np.float64, st.tuples(st.integers(0, 6), st.integers(0, 5)),
                       elements=descriptor_values),
       query=hnp.arrays(np.float64, st.integers(0, 6), elements=descriptor_values),
       window=st.integers(-1, 8))
def test_any_descriptor_arrays_are_matched_or_refused(refs, query, window):
    results = []
    for call in (lambda: Matcher(refs, window).match(query), lambda: match(query, refs, window)):
        try:
            results.append(call())
        except FmapVprError:
            results.append(None)
    assert (results[0] is None) == (results[1] is None)  # both forms agree on what is valid
    for result in results:
        if result is not None:
            best, quality = result
            assert 0 <= best < len(refs) and np.isfinite(quality)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(pooled=hnp.arrays(np.float32, st.sampled_from([(384, 5), (384, 4), (100, 5), (384,)]),
                         elements=descriptor_values))
def test_any_pooled_descriptor_is_recognised_or_refused(databases, pooled):
    db = ReferenceDatabase.load(databases['route'])
    recognizer = PlaceRecognizer(db, 5)
    try:
        candidates = recognizer.recognise(pooled)
    except FmapVprError:
        return
    assert 0 <= candidates[0].reference_index < len(db.descriptors)
