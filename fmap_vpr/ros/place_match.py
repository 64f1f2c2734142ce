"""The ``place_match`` topic: candidate places as a ``sensor_msgs/PointCloud2``, and back.

One point per candidate, best first. Fields (little endian, ``point_step`` 40):

========================  =========  ======  ===============================================
field                     type       offset  meaning
========================  =========  ======  ===============================================
``x``, ``y``, ``z``       float64    0/8/16  reference position in the DB's frame; without
                                             positions x = reference index, y = z = 0 in
                                             the ``route`` frame
``reference_index``       uint32     24      row of the reference in the database
``similarity``            float32    28      cosine similarity of query and reference
``quality``               float32    32      log-ratio quality, smaller = more confident
``accepted``              uint8      36      1 when quality <= the node's threshold
========================  =========  ======  ===============================================

x, y, z are float64 so that UTM-sized coordinates keep centimetre precision.
:func:`decode_place_match` reads any PointCloud2 with these field names, whatever their
layout, and returns :class:`PlaceHypothesis` objects.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header

ROUTE_FRAME = 'route'

_FIELDS = (  # name, PointField datatype, numpy type, offset
    ('x', PointField.FLOAT64, '<f8', 0),
    ('y', PointField.FLOAT64, '<f8', 8),
    ('z', PointField.FLOAT64, '<f8', 16),
    ('reference_index', PointField.UINT32, '<u4', 24),
    ('similarity', PointField.FLOAT32, '<f4', 28),
    ('quality', PointField.FLOAT32, '<f4', 32),
    ('accepted', PointField.UINT8, 'u1', 36),
)
POINT_STEP = 40
POINT_DTYPE = np.dtype({'names': [f[0] for f in _FIELDS], 'formats': [f[2] for f in _FIELDS],
                        'offsets': [f[3] for f in _FIELDS], 'itemsize': POINT_STEP})

_NUMPY_OF_DATATYPE = {
    PointField.INT8: 'i1', PointField.UINT8: 'u1', PointField.INT16: 'i2',
    PointField.UINT16: 'u2', PointField.INT32: 'i4', PointField.UINT32: 'u4',
    PointField.FLOAT32: 'f4', PointField.FLOAT64: 'f8',
}


@dataclass(frozen=True)
class PlaceHypothesis:
    """One decoded candidate place of a ``place_match`` message."""

    reference_index: int
    similarity: float
    quality: float
    accepted: bool
    x: float
    y: float
    z: float

    @property
    def position(self) -> tuple[float, float, float]:
        """Return ``(x, y, z)``."""
        return (self.x, self.y, self.z)


def place_fields() -> list[PointField]:
    """Return the ``PointField`` list of a ``place_match`` cloud."""
    return [PointField(name=name, offset=offset, datatype=datatype, count=1)
            for name, datatype, _, offset in _FIELDS]


def encode_place_match(header: Header, candidates, positions=None,
                       frame_id: str | None = None) -> PointCloud2:
    """Encode candidates (best first) as a ``place_match`` PointCloud2.

    ``candidates`` are objects with ``index``, ``similarity``, ``quality`` and ``accepted``
    (``fmap_vpr.pipeline.PlaceCandidate``). ``positions`` is the DB's (N, 3) position array
    or None; ``frame_id`` is the DB's frame (default ``route``, always ``route`` without
    positions). The stamp is copied from ``header`` (the query image's).
    """
    cands = list(candidates)
    points = np.zeros(len(cands), dtype=POINT_DTYPE)
    for i, c in enumerate(cands):
        idx = int(c.index)
        if positions is not None:
            points[i]['x'], points[i]['y'], points[i]['z'] = positions[idx]
        else:
            points[i]['x'] = float(idx)
        points[i]['reference_index'] = idx
        points[i]['similarity'] = c.similarity
        points[i]['quality'] = c.quality
        points[i]['accepted'] = 1 if c.accepted else 0
    msg = PointCloud2()
    msg.header.stamp = header.stamp
    msg.header.frame_id = (frame_id or ROUTE_FRAME) if positions is not None else ROUTE_FRAME
    msg.height = 1
    msg.width = len(cands)
    msg.fields = place_fields()
    msg.is_bigendian = False
    msg.point_step = POINT_STEP
    msg.row_step = POINT_STEP * len(cands)
    msg.is_dense = True
    msg.data = points.tobytes()
    return msg


def decode_place_match(msg: PointCloud2) -> list[PlaceHypothesis]:
    """Decode a ``place_match`` PointCloud2 into :class:`PlaceHypothesis` objects, in order.

    Reads the fields by name from ``msg.fields`` (any offsets, datatypes and endianness).
    Raises ``ValueError`` when a required field is missing or the data is too short.
    """
    by_name = {f.name: f for f in msg.fields}
    missing = [name for name, *_ in _FIELDS if name not in by_name]
    if missing:
        raise ValueError(f'not a place_match cloud: missing fields {missing}')
    n = int(msg.width) * int(msg.height)
    step = int(msg.point_step)
    if len(msg.data) < n * step:
        raise ValueError(f'place_match data has {len(msg.data)} B, need {n * step} B')
    order = '>' if msg.is_bigendian else '<'
    dtype = np.dtype({
        'names': [name for name, *_ in _FIELDS],
        'formats': [order + _NUMPY_OF_DATATYPE[by_name[name].datatype] for name, *_ in _FIELDS],
        'offsets': [int(by_name[name].offset) for name, *_ in _FIELDS],
        'itemsize': step})
    points = np.frombuffer(bytes(msg.data[:n * step]), dtype=dtype, count=n)
    return [PlaceHypothesis(int(p['reference_index']), float(p['similarity']),
                            float(p['quality']), bool(p['accepted']),
                            float(p['x']), float(p['y']), float(p['z']))
            for p in points]



def main(argv=None) -> int:
    """Print decoded ``place_match`` messages: ``python -m fmap_vpr.ros.place_match [TOPIC]``.

    A stand-in for ``ros2 topic echo`` that shows the hypotheses as readable lines; extra
    ``--ros-args`` are passed to rclpy. Stops on Ctrl-C.
    """
    import sys

    import rclpy
    from rclpy.executors import ExternalShutdownException

    from fmap_vpr.ros.dds import apply_shm_profile
    from fmap_vpr.ros.qos import OUTPUT_QOS

    argv = sys.argv[1:] if argv is None else list(argv)
    cut = argv.index('--ros-args') if '--ros-args' in argv else len(argv)
    topic = argv[0] if cut > 0 else 'place_match'

    def show(msg: PointCloud2) -> None:
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        items = ', '.join(f'#{h.reference_index} ({h.x:.1f},{h.y:.1f}) s={h.similarity:.4f} '
                          f'q={h.quality:.4f}{" ACCEPTED" if h.accepted else ""}'
                          for h in decode_place_match(msg))
        print(f'[{stamp:.3f} {msg.header.frame_id}] {items}', flush=True)

    apply_shm_profile()
    try:
        rclpy.init(args=['place_match_echo'] + argv[cut:])
        node = rclpy.create_node('place_match_echo')
        node.create_subscription(PointCloud2, topic, show, OUTPUT_QOS)
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
