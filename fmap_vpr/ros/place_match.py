"""The ``place_match`` topic: candidate places as a ``sensor_msgs/PointCloud2``, and back.

One point per candidate, best first, in the layout of ``_FIELDS`` (``point_step`` 48; x,
y, z float32 so RViz2 and PCL display it). :func:`decode_place_match` reads any
PointCloud2 with the :data:`REQUIRED_FIELDS`, whatever its layout and types. The fields and
what they mean: docs/ros_nodes.md, "place_match".
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header

from fmap_vpr.matching import PlaceMatch
from fmap_vpr.positions import ROUTE_FRAME

_FIELDS = (  # name, PointField datatype, numpy type, offset
    ('x', PointField.FLOAT32, '<f4', 0),
    ('y', PointField.FLOAT32, '<f4', 4),
    ('z', PointField.FLOAT32, '<f4', 8),
    ('reference_index', PointField.UINT32, '<u4', 12),
    ('reference_stamp', PointField.FLOAT64, '<f8', 16),
    ('reference_frame', PointField.UINT32, '<u4', 24),
    ('similarity', PointField.FLOAT32, '<f4', 28),
    ('quality', PointField.FLOAT32, '<f4', 32),
    ('mask_id', PointField.UINT32, '<u4', 36),
    ('accepted', PointField.UINT8, 'u1', 40),
    ('session', PointField.UINT16, '<u2', 42),
)
POINT_STEP = 48
POINT_DTYPE = np.dtype({'names': [f[0] for f in _FIELDS], 'formats': [f[2] for f in _FIELDS],
                        'offsets': [f[3] for f in _FIELDS], 'itemsize': POINT_STEP})
#: Fields a cloud must have to be decoded (the others default to 0 / unknown).
REQUIRED_FIELDS = ('x', 'reference_index', 'similarity', 'quality', 'accepted')

_NUMPY_OF_DATATYPE = {
    PointField.INT8: 'i1', PointField.UINT8: 'u1', PointField.INT16: 'i2',
    PointField.UINT16: 'u2', PointField.INT32: 'i4', PointField.UINT32: 'u4',
    PointField.FLOAT32: 'f4', PointField.FLOAT64: 'f8',
}


def place_fields() -> list[PointField]:
    """Return the ``PointField`` list of a ``place_match`` cloud."""
    return [PointField(name=name, offset=offset, datatype=datatype, count=1)
            for name, datatype, _, offset in _FIELDS]


def mask_id(fingerprint: str | None) -> int:
    """Return the ``mask_id`` field of a mask fingerprint (0 for none)."""
    return int(fingerprint[:8], 16) if fingerprint else 0


def encode_place_match(header: Header, matches: Sequence[PlaceMatch],
                       frame_id: str = ROUTE_FRAME, mask_fingerprint: str | None = None
                       ) -> PointCloud2:
    """Encode candidate places (best first) as a ``place_match`` PointCloud2.

    A match with a ``position`` is written at it in ``frame_id``; without positions x =
    reference index and the frame is ``route``. The stamp is copied from ``header`` (the
    query image's); ``mask_fingerprint`` (:attr:`fmap_vpr.mask.FeatureMask.fingerprint`)
    goes into every point's ``mask_id``.
    """
    matches = list(matches)
    points = np.zeros(len(matches), dtype=POINT_DTYPE)
    positioned = all(c.position is not None for c in matches) and bool(matches)
    for i, c in enumerate(matches):
        idx = int(c.reference_index)
        if positioned and c.position is not None:
            points[i]['x'], points[i]['y'], points[i]['z'] = c.position
        else:
            points[i]['x'] = float(idx)
        points[i]['reference_index'] = idx
        points[i]['reference_stamp'] = (float('nan') if c.reference_stamp is None
                                        else c.reference_stamp)
        points[i]['reference_frame'] = idx if c.reference_frame is None else c.reference_frame
        points[i]['similarity'] = c.similarity
        points[i]['quality'] = c.quality
        points[i]['accepted'] = 1 if c.accepted else 0
        points[i]['session'] = 0 if c.session is None else c.session
    points['mask_id'] = mask_id(mask_fingerprint)
    msg = PointCloud2()
    msg.header.stamp = header.stamp
    msg.header.frame_id = frame_id if positioned else ROUTE_FRAME
    msg.height = 1
    msg.width = len(matches)
    msg.fields = place_fields()
    msg.is_bigendian = False
    msg.point_step = POINT_STEP
    msg.row_step = POINT_STEP * len(matches)
    msg.is_dense = True
    msg.data = points.tobytes()
    return msg


def place_match_points(msg: PointCloud2) -> np.ndarray:
    """Return the points of a ``place_match`` cloud as a structured array (every field).

    Reads the fields by name from ``msg.fields`` (any offsets, datatypes and endianness);
    missing optional fields are 0 (``reference_stamp``: NaN). Raises ``ValueError`` when a
    required field is missing or the data is too short.
    """
    by_name = {f.name: f for f in msg.fields}
    missing = [name for name in REQUIRED_FIELDS if name not in by_name]
    if missing:
        raise ValueError(f'not a place_match cloud: missing fields {missing}')
    n = int(msg.width) * int(msg.height)
    step = int(msg.point_step)
    if len(msg.data) < n * step:
        raise ValueError(f'place_match data has {len(msg.data)} B, need {n * step} B')
    order = '>' if msg.is_bigendian else '<'
    present = [name for name, *_ in _FIELDS if name in by_name]
    dtype = np.dtype({
        'names': present,
        'formats': [order + _NUMPY_OF_DATATYPE[by_name[name].datatype] for name in present],
        'offsets': [int(by_name[name].offset) for name in present],
        'itemsize': step})
    raw = np.frombuffer(bytes(msg.data[:n * step]), dtype=dtype, count=n)
    points = np.zeros(n, dtype=POINT_DTYPE)
    points['reference_stamp'] = np.nan
    for name in present:
        points[name] = raw[name]
    return points


def decode_place_match(msg: PointCloud2) -> list[PlaceMatch]:
    """Decode a ``place_match`` PointCloud2 into :class:`PlaceMatch` objects, in order.

    See :func:`place_match_points`; positions are returned as given (x = the reference
    index in the ``route`` frame).
    """
    return [PlaceMatch(int(p['reference_index']), float(p['similarity']), float(p['quality']),
                       bool(p['accepted']), (float(p['x']), float(p['y']), float(p['z'])),
                       None if np.isnan(p['reference_stamp']) else float(p['reference_stamp']),
                       int(p['reference_frame']), int(p['session']))
            for p in place_match_points(msg)]

