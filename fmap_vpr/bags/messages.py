"""Build and parse the CDR-serialised ROS 2 messages our bags carry (rosbags Jazzy typestore).

Everything here works on serialised bytes, so neither conversion nor reading needs rclpy.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import cv2
import numpy as np
from rosbags.typesys import Stores, get_typestore

from fmap_vpr.errors import FmapVprError

IMAGE = 'sensor_msgs/msg/Image'
COMPRESSED_IMAGE = 'sensor_msgs/msg/CompressedImage'
NAVSAT_FIX = 'sensor_msgs/msg/NavSatFix'
POSE_STAMPED = 'geometry_msgs/msg/PoseStamped'
CLOCK = 'rosgraph_msgs/msg/Clock'
IMAGE_TYPES = (IMAGE, COMPRESSED_IMAGE)

#: Default topic names written by the converters.
IMAGE_TOPIC = '/camera/image_raw'
COMPRESSED_TOPIC = '/camera/image_raw/compressed'
GPS_TOPIC = '/gps/fix'
POSE_TOPIC = '/ground_truth/pose'

#: Frame ids: ``route`` for frame-aligned sets (x = frame index), ``map`` for metric sets.
ROUTE_FRAME = 'route'
MAP_FRAME = 'map'
CAMERA_FRAME = 'camera'


@functools.cache
def typestore() -> Any:
    """Return the (cached) rosbags typestore for ROS 2 Jazzy."""
    return get_typestore(Stores.ROS2_JAZZY)


def _header(stamp_ns: int, frame_id: str) -> Any:
    ts = typestore()
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return ts.types['std_msgs/msg/Header'](
        stamp=ts.types['builtin_interfaces/msg/Time'](sec=sec, nanosec=nsec), frame_id=frame_id)


def stamp_ns_of(msg: Any) -> int:
    """Header stamp of a deserialised message in integer nanoseconds."""
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def serialize(msg: Any) -> bytes:
    """Serialise a typestore message to CDR bytes (as stored in rosbag2 and sent by DDS)."""
    return bytes(typestore().serialize_cdr(msg, msg.__msgtype__))


def deserialize(data: bytes | memoryview, msgtype: str) -> Any:
    """Deserialise CDR bytes; raise FmapVprError for unknown types or corrupt data."""
    ts = typestore()
    if msgtype not in ts.types:
        raise FmapVprError(f'unknown message type {msgtype!r}')
    try:
        return ts.deserialize_cdr(data, msgtype)
    except Exception as exc:  # rosbags raises assorted errors on corrupt CDR
        raise FmapVprError(f'cannot decode a {msgtype} message: {exc}') from exc


def image_msg(rgb: np.ndarray, stamp_ns: int, frame_id: str = CAMERA_FRAME) -> bytes:
    """Serialise an RGB (HxWx3) or grey (HxW) uint8 image as ``sensor_msgs/Image``."""
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    if rgb.ndim == 2:
        encoding, channels = 'mono8', 1
    elif rgb.ndim == 3 and rgb.shape[2] == 3:
        encoding, channels = 'rgb8', 3
    else:
        raise FmapVprError(f'expected an HxW or HxWx3 image, got shape {rgb.shape}')
    height, width = rgb.shape[:2]
    msg = typestore().types[IMAGE](
        header=_header(stamp_ns, frame_id), height=height, width=width, encoding=encoding,
        is_bigendian=0, step=width * channels, data=rgb.reshape(-1))
    return serialize(msg)


def compressed_image_msg(rgb: np.ndarray, stamp_ns: int, fmt: str = 'jpeg', quality: int = 90,
                         frame_id: str = CAMERA_FRAME) -> bytes:
    """Serialise an RGB image as ``sensor_msgs/CompressedImage`` (``fmt`` 'jpeg' or 'png')."""
    data = encode_image(rgb, fmt, quality)
    msg = typestore().types[COMPRESSED_IMAGE](
        header=_header(stamp_ns, frame_id), format=f'rgb8; {fmt} compressed bgr8',
        data=np.frombuffer(data, dtype=np.uint8))
    return serialize(msg)


def encode_image(rgb: np.ndarray, fmt: str = 'jpeg', quality: int = 90) -> bytes:
    """Encode an RGB or grey image as JPEG or PNG bytes."""
    if fmt not in ('jpeg', 'png'):
        raise FmapVprError(f'unknown compressed image format {fmt!r} (use jpeg or png)')
    img = rgb if rgb.ndim == 2 else cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if fmt == 'jpeg' else []
    ok, buf = cv2.imencode('.jpg' if fmt == 'jpeg' else '.png', img, params)
    if not ok:
        raise FmapVprError(f'OpenCV could not encode a {rgb.shape} image as {fmt}')
    return buf.tobytes()


def navsat_msg(lat: float, lon: float, alt: float, stamp_ns: int, frame_id: str = 'gps',
               sigma: tuple[float, float, float] | None = None) -> bytes:
    """Serialise a ``sensor_msgs/NavSatFix`` (``sigma`` in metres: east, north, up)."""
    ts = typestore()
    cov = np.zeros(9, dtype=np.float64)
    cov_type = 0  # COVARIANCE_TYPE_UNKNOWN
    if sigma is not None and all(math.isfinite(s) for s in sigma):
        cov[[0, 4, 8]] = np.square(sigma)
        cov_type = 2  # COVARIANCE_TYPE_DIAGONAL_KNOWN
    status = ts.types['sensor_msgs/msg/NavSatStatus'](status=0, service=1)
    msg = ts.types[NAVSAT_FIX](
        header=_header(stamp_ns, frame_id), status=status, latitude=float(lat),
        longitude=float(lon), altitude=float(alt) if math.isfinite(alt) else float('nan'),
        position_covariance=cov, position_covariance_type=cov_type)
    return serialize(msg)


def quaternion_from_rpy(roll: float, pitch: float, yaw: float) -> tuple[float, float, float,
                                                                         float]:
    """Quaternion (x, y, z, w) of intrinsic Z-Y-X (yaw, pitch, roll) Euler angles in radians."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy, cr * cp * cy + sr * sp * sy)


def pose_msg(position: tuple[float, float, float], stamp_ns: int, frame_id: str,
             orientation: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)) -> bytes:
    """Serialise a ``geometry_msgs/PoseStamped`` (orientation as quaternion x, y, z, w)."""
    ts = typestore()
    x, y, z = (float(v) for v in position)
    qx, qy, qz, qw = (float(v) for v in orientation)
    pose = ts.types['geometry_msgs/msg/Pose'](
        position=ts.types['geometry_msgs/msg/Point'](x=x, y=y, z=z),
        orientation=ts.types['geometry_msgs/msg/Quaternion'](x=qx, y=qy, z=qz, w=qw))
    return serialize(ts.types[POSE_STAMPED](header=_header(stamp_ns, frame_id), pose=pose))


def clock_msg(stamp_ns: int) -> bytes:
    """Serialise a ``rosgraph_msgs/Clock``."""
    ts = typestore()
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return serialize(ts.types[CLOCK](
        clock=ts.types['builtin_interfaces/msg/Time'](sec=sec, nanosec=nsec)))


_CHANNELS = {'rgb8': 3, 'bgr8': 3, 'rgba8': 4, 'bgra8': 4, 'mono8': 1, '8uc1': 1, '8uc3': 3,
             'mono16': 1, '16uc1': 1}


def image_to_rgb(msg: Any) -> np.ndarray:
    """Convert a deserialised Image or CompressedImage message to an RGB uint8 HxWx3 array."""
    if msg.__msgtype__ == COMPRESSED_IMAGE:
        bgr = cv2.imdecode(np.asarray(msg.data, dtype=np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise FmapVprError(f'cannot decode a CompressedImage ({msg.format!r})')
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    enc = msg.encoding.lower()
    if enc not in _CHANNELS:
        raise FmapVprError(f'unsupported Image encoding {msg.encoding!r}')
    channels = _CHANNELS[enc]
    wide = enc in ('mono16', '16uc1')
    dtype = np.dtype('>u2' if msg.is_bigendian else '<u2') if wide else np.dtype(np.uint8)
    row = msg.width * channels * dtype.itemsize
    buf = np.asarray(msg.data, dtype=np.uint8)
    if msg.step < row or buf.size < msg.step * msg.height:
        raise FmapVprError(f'Image data too short for {msg.width}x{msg.height} {msg.encoding}')
    rows = buf[:msg.step * msg.height].reshape(msg.height, msg.step)[:, :row]
    img = np.ascontiguousarray(rows).view(dtype).reshape(msg.height, msg.width, channels)
    if wide:
        img = (img >> 8).astype(np.uint8)
    if channels == 1:
        return np.repeat(img, 3, axis=2)
    if enc.startswith('bgr'):
        img = img[..., 2::-1]
    return np.ascontiguousarray(img[..., :3])
