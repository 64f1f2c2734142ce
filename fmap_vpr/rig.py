"""Rig geometry: what a database's positions are of, and the query robot's pose from them.

A reference database records its :class:`ReferenceRig`: the frame its positions are of (the
pose source's child frame, ``base_link`` for poses without one, the GNSS antenna for
``NavSatFix``), the antenna's offset in ``base_link`` when declared, the reference camera's
offset in ``base_link`` when declared (the references' recorded yaws are the database's
``yaws``).

A matched reference says where the reference *camera* was. The query camera at the same view
is at the same pose, so the query robot's ``base_link`` is the reference's ``base_link``
composed with ``reference camera`` (in base_link) and the inverse of ``query camera``
(in base_link): :attr:`PoseGeometry.difference`. On the rig that drove the reference route
both offsets are equal and cancel; only a query rig that differs moves the pose.

Planar poses (x, y, yaw), REP-103 axes (x forward, y left, yaw counter-clockwise).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from fmap_vpr.errors import FmapVprError

#: The robot's body frame (REP-105).
BASE_LINK = 'base_link'
#: Frame of a GNSS antenna whose fixes carry no frame_id.
ANTENNA_FRAME = 'gps'
#: Largest offset (m) of a camera or antenna from base_link taken as meant: a larger one is a
#: unit or sign mistake (millimetres, a map position), refused at start-up.
MAX_OFFSET_M = 50.0


def check_offset(name: str, value: Sequence[float] | None, length: int,
                 angle_last: bool = False) -> tuple[float, ...] | None:
    """Return ``value`` as floats, or FmapVprError saying what is wrong with it (None: unset).

    ``length`` values, all finite; metres within +-:data:`MAX_OFFSET_M`; with
    ``angle_last`` the last is a yaw in radians within [-2 pi, 2 pi].
    """
    if value is None:
        return None
    values = tuple(float(v) for v in value)
    if len(values) != length:
        raise FmapVprError(f'{name} must hold {length} values, got {len(values)}: {list(values)}')
    if not all(math.isfinite(v) for v in values):
        raise FmapVprError(f'{name} must be finite, got {list(values)}')
    metres = values[:-1] if angle_last else values
    if any(abs(v) > MAX_OFFSET_M for v in metres):
        raise FmapVprError(f'{name} {list(values)}: an offset from base_link over '
                           f'{MAX_OFFSET_M:g} m (metres are expected, not millimetres)')
    if angle_last and abs(values[-1]) > 2 * math.pi:
        raise FmapVprError(f'{name} yaw {values[-1]} is outside [-2 pi, 2 pi]: radians are '
                           'expected, not degrees')
    return values


@dataclass(frozen=True)
class Pose2D:
    """A planar pose: position (x, y) and yaw (rad)."""

    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0

    def compose(self, other: Pose2D) -> Pose2D:
        """Return ``self * other`` (``other`` expressed in this pose's frame)."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return Pose2D(self.x + c * other.x - s * other.y, self.y + s * other.x + c * other.y,
                      wrap(self.yaw + other.yaw))

    def inverse(self) -> Pose2D:
        """Return the pose whose composition with this one is the identity."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return Pose2D(-c * self.x - s * self.y, s * self.x - c * self.y, wrap(-self.yaw))

    @property
    def is_identity(self) -> bool:
        """Return True for (0, 0, 0) (up to 1e-12)."""
        return max(abs(self.x), abs(self.y), abs(wrap(self.yaw))) < 1e-12


def wrap(angle: float) -> float:
    """Wrap an angle to (-pi, pi]."""
    return math.atan2(math.sin(angle), math.cos(angle))


def yaw_of_quaternion(x: float, y: float, z: float, w: float) -> float:
    """Return the yaw (rad, about z) of a quaternion; NaN for a zero or non-finite one."""
    norm = x * x + y * y + z * z + w * w
    if not (math.isfinite(norm) and norm > 1e-12):
        return math.nan
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


@dataclass(frozen=True)
class ReferenceRig:
    """What a database's positions are of, and the reference robot's declared geometry.

    ``frame``: the frame whose positions are recorded (Odometry's child frame, ``base_link``
    for poses, the antenna's frame for GNSS fixes); ``source``: the position source
    (``pose``, ``pose_cov``, ``odometry``, ``navsat``, ``csv``, ``route``);
    ``antenna_offset``: (x, y, z) of the antenna in base_link (GNSS only; then place_pose is
    base_link's); ``camera_offset``: (x, y, yaw) of the reference camera in base_link (None =
    not declared).
    """

    frame: str = BASE_LINK
    source: str = 'pose'
    antenna_offset: tuple[float, ...] | None = None
    camera_offset: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        """Check the offsets."""
        object.__setattr__(self, 'antenna_offset',
                           check_offset('antenna_offset', self.antenna_offset, 3))
        object.__setattr__(self, 'camera_offset', check_offset(
            'reference camera_offset', self.camera_offset, 3, angle_last=True))
        if self.antenna_offset is not None and self.source not in ('navsat', 'csv'):
            raise FmapVprError(f'an antenna offset needs GNSS fixes (position source navsat), '
                               f'the positions come from {self.source!r}')

    @property
    def pose_frame(self) -> str:
        """Return the frame place_pose is the pose of: base_link once the antenna is known."""
        return BASE_LINK if self.antenna_offset is not None else self.frame

    def describe(self) -> str:
        """One line for logs."""
        text = f'positions of {self.frame!r} ({self.source})'
        if self.antenna_offset is not None:
            text += f', antenna at {list(self.antenna_offset)} m in base_link'
        if self.camera_offset is not None:
            text += f', reference camera at {list(self.camera_offset)} in base_link'
        return text

    def to_dict(self) -> dict[str, Any]:
        """Return a JSON-able dict (database metadata)."""
        return {'frame': self.frame, 'source': self.source,
                'antenna_offset': None if self.antenna_offset is None
                else list(self.antenna_offset),
                'camera_offset': None if self.camera_offset is None
                else list(self.camera_offset)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ReferenceRig:
        """Inverse of :meth:`to_dict` (FmapVprError on malformed data)."""
        try:
            return cls(str(data.get('frame') or BASE_LINK), str(data.get('source') or 'pose'),
                       data.get('antenna_offset'), data.get('camera_offset'))
        except (TypeError, ValueError, AttributeError) as exc:
            raise FmapVprError(f'malformed rig geometry {data!r}: {exc}') from None


def rig_of_source(source: str, frame: str = '', antenna_offset: Sequence[float] | None = None,
                  camera_offset: Sequence[float] | None = None) -> ReferenceRig:
    """Return the rig of positions from ``source`` (a position source or ``csv``/``route``).

    ``frame`` is the tracked frame the messages name (Odometry's child frame, a fix's
    frame_id); empty: base_link for poses, :data:`ANTENNA_FRAME` for fixes.
    """
    default = ANTENNA_FRAME if source == 'navsat' else BASE_LINK
    return ReferenceRig(frame or default, source,
                        None if antenna_offset is None else tuple(antenna_offset),
                        None if camera_offset is None else tuple(camera_offset))


def declare_offsets(rig: ReferenceRig | None, antenna_offset: Sequence[float] | None = None,
                    camera_offset: Sequence[float] | None = None) -> ReferenceRig | None:
    """Return ``rig`` with the declared offsets (None kept); FmapVprError if they cannot be."""
    if antenna_offset is None and camera_offset is None:
        return rig
    if rig is None:
        raise FmapVprError('antenna and camera offsets need metric positions (a pose or GNSS '
                           'track, or a positions file)')
    return dataclasses.replace(
        rig, antenna_offset=rig.antenna_offset if antenna_offset is None
        else tuple(antenna_offset),
        camera_offset=rig.camera_offset if camera_offset is None else tuple(camera_offset))


@dataclass(frozen=True)
class PoseGeometry:
    """How a reference position and yaw become the pose place_pose publishes.

    ``antenna``: (x, y, z) of the tracked point in base_link (zero unless the database's
    positions are a GNSS antenna's with a declared offset); ``difference``: reference camera
    (in base_link) composed with the inverse of the query camera (identity on one rig);
    ``frame``: what the pose is of.
    """

    antenna: tuple[float, ...] = (0.0, 0.0, 0.0)
    difference: Pose2D = Pose2D()
    frame: str = BASE_LINK

    @property
    def lever(self) -> tuple[float, float]:
        """Return the (x, y) in base_link from the tracked point to the published pose."""
        return (self.difference.x - self.antenna[0], self.difference.y - self.antenna[1])

    def apply(self, position: Sequence[float], yaw: float | None
              ) -> tuple[np.ndarray, float | None, float]:
        """Return (position, yaw, extra variance m^2 per axis) of the published pose.

        ``position`` and ``yaw`` are the tracked frame's (yaw None = unknown). Known yaw:
        the lever is rotated into the map. Unknown: its direction is unknown, so the position
        stays and the lever's squared length is added to each axis' variance.
        """
        p = np.asarray(position, dtype=np.float64).copy()
        p[2] -= self.antenna[2]
        lx, ly = self.lever
        if yaw is None or not math.isfinite(yaw):
            return p, None, lx * lx + ly * ly
        c, s = math.cos(yaw), math.sin(yaw)
        p[0] += c * lx - s * ly
        p[1] += s * lx + c * ly
        return p, wrap(yaw + self.difference.yaw), 0.0


def resolve_geometry(rig: ReferenceRig | None, camera_offset: Sequence[float] | None = None,
                     reference_camera_offset: Sequence[float] | None = None
                     ) -> tuple[PoseGeometry, list[str]]:
    """Return the geometry of a node's place_pose and the log lines that explain it.

    ``rig``: the database's (None: a database written before rigs were recorded, whose
    positions are taken as the camera's, so ``camera_offset`` applies in full, as before);
    ``camera_offset``: (x, y, yaw) of the query camera in base_link; ``reference_camera_offset``:
    the reference camera's, overriding what the database records. An offset that is not
    declared is the other one (the same rig). FmapVprError for an offset out of range.
    """
    query = check_offset('camera_offset', camera_offset, 3, angle_last=True)
    declared = check_offset('reference_camera_offset', reference_camera_offset, 3,
                            angle_last=True)
    notes: list[str] = []
    reference: tuple[float, ...] | None
    if rig is None:
        reference = declared or (0.0, 0.0, 0.0)
        taken = ('base_link\'s, the reference camera at reference_camera_offset' if declared
                 else 'the reference camera\'s'
                 + (', so camera_offset is applied in full' if query else ''))
        notes.append('the database records no rig geometry (built before it was recorded): '
                     f'its positions are taken as {taken}; rebuild it to record what its '
                     'positions are of')
        frame = BASE_LINK if query or declared else 'camera'
        antenna: tuple[float, ...] = (0.0, 0.0, 0.0)
    else:
        if declared is not None and rig.camera_offset is not None \
                and tuple(declared) != tuple(rig.camera_offset):
            notes.append(f'reference_camera_offset {list(declared)} overrides the '
                         f'{list(rig.camera_offset)} the database records')
        reference = declared or rig.camera_offset or query
        antenna = rig.antenna_offset or (0.0, 0.0, 0.0)
        frame = rig.pose_frame
        if query is not None and reference is query and declared is None:
            notes.append('the database records no reference camera offset: the query rig is '
                         'taken as the reference rig, so camera_offset cancels (set '
                         'reference_camera_offset if the reference camera sat elsewhere)')
        if rig.source == 'navsat' and rig.antenna_offset is None:
            notes.append(f'positions are of the GNSS antenna ({rig.frame!r}, no antenna offset '
                         'recorded): place_pose is the antenna\'s pose')
    if query is None:
        query = reference
    difference = (Pose2D(*reference).compose(Pose2D(*query).inverse())
                  if reference is not None and query is not None else Pose2D())
    if not difference.is_identity:
        notes.append(f'query rig differs from the reference rig: place_pose moved by '
                     f'({difference.x:.3f} m, {difference.y:.3f} m, {difference.yaw:.3f} rad) '
                     'in the reference base_link')
    return PoseGeometry(antenna, difference, frame), notes
