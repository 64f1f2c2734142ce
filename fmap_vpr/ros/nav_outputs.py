"""The recognition node's outputs for a navigation stack: place_pose, place_fix, relocalize.

For an accepted decision on a database with metric positions the node publishes
``place_pose`` (``geometry_msgs/PoseWithCovarianceStamped`` in ``map_frame``: the pose of
the frame the database's positions are of, moved by the rig geometry,
:func:`fmap_vpr.rig.resolve_geometry`) and, for databases in an ENU or UTM frame,
``place_fix`` (``sensor_msgs/NavSatFix`` of the same position, for navsat_transform). The
``~/relocalize`` service (``std_srvs/Trigger``) publishes the newest accepted estimate on
``initialpose``, as AMCL and RViz's "2D Pose Estimate" take it, or answers why there is none.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from geometry_msgs.msg import PoseWithCovarianceStamped
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import NavSatFix, NavSatStatus
from std_msgs.msg import Header
from std_srvs.srv import Trigger

from fmap_vpr.ambiguity import DEFAULT_RIVAL_SCORE
from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.errors import FmapVprError, StartupError
from fmap_vpr.matching import PlaceMatch
from fmap_vpr.place_pose import AcceptedEstimate, PoseEstimate, estimate_pose, reference_yaws
from fmap_vpr.positions import metric_positions
from fmap_vpr.rig import resolve_geometry
from fmap_vpr.ros.place_messages import heading_of, pose_message
from fmap_vpr.ros.qos import OUTPUT_QOS

#: ``initialpose`` as AMCL subscribes it (system default: reliable, volatile): a late
#: subscriber must not get an old pose.
INITIALPOSE_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)


def check_frame_id(name: str, frame: str) -> str:
    """Return ``frame`` if it is a usable tf2 frame id, else StartupError saying why."""
    if not frame or frame != frame.strip() or ' ' in frame or frame.startswith('/'):
        raise StartupError(f'parameter {name} {frame!r}: a tf2 frame id is a non-empty name '
                           'without spaces or a leading "/"')
    return frame


def fix_message(header: Header, estimate: PoseEstimate, db: ReferenceDatabase,
                frame_id: str) -> NavSatFix:
    """Return ``estimate`` as a NavSatFix (covariance: the pose's x, y, z as east, north, up)."""
    lat, lon, alt = db.position_frame.to_fix([estimate.position])
    msg = NavSatFix()
    msg.header.stamp, msg.header.frame_id = header.stamp, frame_id
    msg.status.status = NavSatStatus.STATUS_FIX
    msg.latitude, msg.longitude, msg.altitude = float(lat[0]), float(lon[0]), float(alt[0])
    msg.position_covariance = [float(v) for v in estimate.covariance[:3, :3].ravel()]
    msg.position_covariance_type = NavSatFix.COVARIANCE_TYPE_KNOWN
    return msg


class NavOutputs:
    """place_pose, place_fix and ``~/relocalize`` of one node.

    Made (the parameters checked) early in the node's configuration, before anything that
    would need undoing; :meth:`open` creates the publishers and the service, :meth:`destroy`
    the service.
    """

    def __init__(self, node: Any, db: ReferenceDatabase, p: Any) -> None:
        """Check the geometry parameters (StartupError) and log what place_pose will be."""
        self.node, self.db = node, db
        self.map_frame = check_frame_id('map_frame', p['map_frame'])
        self.metric = metric_positions(db)
        try:
            self.geometry, notes = resolve_geometry(
                db.rig if self.metric else None, p['camera_offset'],
                p['reference_camera_offset'])
        except FmapVprError as exc:
            raise StartupError(f'rig geometry: {exc}') from None
        if not self.metric and (p['camera_offset'] or p['reference_camera_offset']):
            node.get_logger().warning('the database has no metric positions: no place_pose, '
                                      'camera offsets unused')
        self.yaws = (reference_yaws(db.positions, db.yaws)
                     if self.metric and db.positions is not None else None)
        self.latest = AcceptedEstimate(p['relocalize_max_age'])
        if self.metric:
            rig = db.rig.describe() if db.rig is not None else 'no rig recorded'
            yaw = ('recorded yaws, track heading where none' if db.yaws is not None
                   else 'track heading')
            node.get_logger().info(f'place_pose: the pose of {self.geometry.frame!r} in '
                                   f'{self.map_frame!r} ({rig}; yaw: {yaw})')
            for note in notes:
                node.get_logger().info(f'place_pose: {note}')
        self._publishers: list[Any] = []
        self._fix_pub: Any = None
        self._srv: Any = None

    def open(self, publisher: Callable[[Any, str, QoSProfile], Any]) -> None:
        """Create the publishers (with the node's ``publisher`` factory) and the service."""
        db = self.db
        self._publishers = [publisher(PoseWithCovarianceStamped, 'place_pose', OUTPUT_QOS),
                            publisher(PoseWithCovarianceStamped, 'initialpose',
                                      INITIALPOSE_QOS)]
        self._pose_pub, self._initial_pub = self._publishers
        if self.metric and db.position_frame.is_geodetic:
            self._fix_pub = publisher(NavSatFix, 'place_fix', OUTPUT_QOS)
            self._publishers.append(self._fix_pub)
        self._srv = self.node.create_service(Trigger, '~/relocalize', self._on_relocalize)

    @property
    def publishers(self) -> list[Any]:
        """Return the publishers (the node destroys them at cleanup)."""
        return list(self._publishers)

    def publish(self, header: Header, candidates: list[PlaceMatch], threshold: float,
                sigma: float, yaw_sigma: float, rival_score: float = DEFAULT_RIVAL_SCORE
                ) -> PoseWithCovarianceStamped | None:
        """Publish the pose (and fix) of an accepted best candidate; return it (else None).

        The covariance spans the best's rivals (``rival_score``, :mod:`fmap_vpr.ambiguity`).
        """
        if not self.metric or not candidates or not candidates[0].accepted:
            return None
        best = candidates[0]
        estimate = estimate_pose(candidates, sigma=sigma, threshold=threshold,
                                 heading=heading_of(self.yaws, best.reference_index),
                                 yaw_sigma=yaw_sigma, geometry=self.geometry,
                                 rival_score=rival_score)
        msg = pose_message(header, estimate, self.map_frame)
        self._pose_pub.publish(msg)
        if self._fix_pub is not None:
            self._fix_pub.publish(fix_message(header, estimate, self.db, self.geometry.frame))
        self.latest.update(msg, time.monotonic())
        return msg

    def _on_relocalize(self, request: Trigger.Request,
                       response: Trigger.Response) -> Trigger.Response:
        if not self.metric:
            response.success = False
            response.message = 'the database has no metric positions: there is no pose'
            return response
        msg, why = self.latest.current(time.monotonic())
        if msg is None:
            response.success, response.message = False, why
            return response
        assert isinstance(msg, PoseWithCovarianceStamped)
        self._initial_pub.publish(msg)
        p = msg.pose.pose.position
        response.success = True
        response.message = (f'published on {self._initial_pub.topic_name}: x {p.x:.2f} y '
                            f'{p.y:.2f} in {msg.header.frame_id!r} (stamp '
                            f'{msg.header.stamp.sec}.{msg.header.stamp.nanosec:09d})')
        self.node.get_logger().info(f'relocalize: {response.message}')
        return response

    def destroy(self) -> None:
        """Destroy the service (the publishers are the node's to destroy) and forget."""
        if self._srv is not None:
            self.node.destroy_service(self._srv)
            self._srv = None
        self.latest.clear()
