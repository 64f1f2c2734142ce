"""Position messages to positions in a database's frame: one decoder for bags and nodes.

Works on any object shaped like ``sensor_msgs/NavSatFix``, ``geometry_msgs/PoseStamped``,
``geometry_msgs/PoseWithCovarianceStamped`` or ``nav_msgs/Odometry``: the rclpy classes the
calibration node receives and the rosbags classes the bag reader deserialises alike. Fixes
go through the frame's own geodesy (:meth:`fmap_vpr.positions.PositionFrame.from_latlon`);
poses must already be in the frame, which their ``header.frame_id`` must say. Every refusal
raises :class:`PositionMessageError` with a one-line reason (what the node counts and
reports).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fmap_vpr.errors import FmapVprError
from fmap_vpr.positions import ROUTE_FRAME, PositionFrame
from fmap_vpr.rig import yaw_of_quaternion

#: Position sources (the calibration node's ``position_source``) and their message types.
POSITION_SOURCES: dict[str, str] = {
    'navsat': 'sensor_msgs/msg/NavSatFix',
    'pose': 'geometry_msgs/msg/PoseStamped',
    'pose_cov': 'geometry_msgs/msg/PoseWithCovarianceStamped',
    'odometry': 'nav_msgs/msg/Odometry',
}
def source_of_type(msgtype: str | None) -> str:
    """Return the position source of a message type (a key of :data:`POSITION_SOURCES`)."""
    for source, name in POSITION_SOURCES.items():
        if name == msgtype or (msgtype or '').replace('/msg/', '/') == name.replace('/msg/',
                                                                                 '/'):
            return source
    raise FmapVprError(f'{msgtype!r} is not a position message type '
                       f'({", ".join(POSITION_SOURCES.values())})')


#: ``sensor_msgs/NavSatStatus.STATUS_NO_FIX``.
STATUS_NO_FIX = -1


class PositionMessageError(FmapVprError):
    """A position message cannot be used (the reason is the message)."""


def fix_of(msg: Any) -> tuple[float, float, float]:
    """(lat, lon, alt) of a ``NavSatFix``; no-fix statuses and NaN positions are refused.

    A NaN altitude is kept (unknown altitude): the frame decides what it means.
    """
    status = int(getattr(getattr(msg, 'status', None), 'status', 0))
    if status <= STATUS_NO_FIX:
        raise PositionMessageError('NavSatFix without a fix (status STATUS_NO_FIX)')
    lat, lon = float(msg.latitude), float(msg.longitude)
    if not (math.isfinite(lat) and math.isfinite(lon)):
        raise PositionMessageError('NavSatFix latitude/longitude is NaN')
    return lat, lon, float(msg.altitude)


def pose_of(msg: Any) -> tuple[str, np.ndarray]:
    """(frame_id, position) of a ``PoseStamped``, ``PoseWithCovarianceStamped`` or ``Odometry``."""
    pose = msg.pose
    if hasattr(pose, 'pose'):       # PoseWithCovarianceStamped, Odometry
        pose = pose.pose
    p = pose.position
    xyz = np.array([p.x, p.y, p.z], dtype=np.float64)
    if not np.isfinite(xyz).all():
        raise PositionMessageError('pose position is NaN/inf')
    return str(msg.header.frame_id), xyz


def quaternion_of(msg: Any) -> tuple[float, float, float, float]:
    """(x, y, z, w) orientation of a PoseStamped, PoseWithCovarianceStamped or Odometry."""
    pose = msg.pose
    if hasattr(pose, 'pose'):
        pose = pose.pose
    o = pose.orientation
    return float(o.x), float(o.y), float(o.z), float(o.w)


def yaw_of(msg: Any) -> float:
    """Return the yaw (rad) of a pose message; NaN when it carries no orientation.

    Converters and simulators without an orientation write the identity quaternion, so the
    identity means "unknown" (a robot then gets the track heading), as does a zero one.
    """
    q = quaternion_of(msg)
    if q == (0.0, 0.0, 0.0, 1.0):
        return float('nan')
    return yaw_of_quaternion(*q)


def tracked_frame_of(msg: Any) -> str:
    """Return the frame a position message's position is of ('' = not named).

    ``Odometry``: its ``child_frame_id``; ``NavSatFix``: its ``header.frame_id`` (the
    antenna); poses name none (the robot's base_link by convention).
    """
    if hasattr(msg, 'child_frame_id'):
        return str(msg.child_frame_id)
    if hasattr(msg, 'latitude'):
        return str(msg.header.frame_id)
    return ''


@dataclass
class PositionConverter:
    """Turns messages of one position source into positions in ``frame``.

    ``source`` is a key of :data:`POSITION_SOURCES`. NavSatFix needs a geodetic frame. Poses
    must carry ``frame``'s frame_id (``route`` frames also accept an empty one); with
    ``require_frame_id`` false, a pose in another frame is used as it is (the caller warns).
    """

    frame: PositionFrame
    source: str = 'pose'
    require_frame_id: bool = True
    other_frames: set[str] = field(default_factory=set)

    def __post_init__(self) -> None:
        """Check the source and, for fixes, that the frame has a geodetic anchor."""
        if self.source not in POSITION_SOURCES:
            raise FmapVprError(f'position source must be one of {", ".join(POSITION_SOURCES)}, '
                               f'got {self.source!r}')
        if self.source == 'navsat' and not self.frame.is_geodetic:
            raise FmapVprError(f'NavSatFix positions need a geodetic frame, the reference '
                               f'positions are in the {self.frame.describe()}')

    @property
    def expected_frame_ids(self) -> tuple[str, ...]:
        """The pose frame ids accepted."""
        return (ROUTE_FRAME, '') if self.frame.kind == 'route' else (self.frame.frame_id,)

    def __call__(self, msg: Any) -> np.ndarray:
        """Return the (3,) position of ``msg`` in the frame; PositionMessageError if unusable."""
        if self.source == 'navsat':
            lat, lon, alt = fix_of(msg)
            position: np.ndarray = self.frame.from_latlon(lat, lon, alt)[0]
            return position
        frame_id, xyz = pose_of(msg)
        if frame_id not in self.expected_frame_ids:
            if self.require_frame_id:
                raise PositionMessageError(
                    f'pose in frame {frame_id!r}, but the reference positions are in '
                    f'{self.frame.frame_id!r} (no transform is applied: publish poses in '
                    f'{self.frame.frame_id!r} or set require_pose_frame false)')
            self.other_frames.add(frame_id)
        return xyz

    def yaw(self, msg: Any) -> float:
        """Return the yaw of ``msg`` in the frame (:func:`yaw_of`; NaN for fixes)."""
        return float('nan') if self.source == 'navsat' else yaw_of(msg)
