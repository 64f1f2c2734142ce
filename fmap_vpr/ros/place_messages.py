"""The recognition node's pose messages: ``~/candidates`` (PoseArray) and ``place_pose``."""

from __future__ import annotations

import numpy as np
from geometry_msgs.msg import Pose, PoseArray, PoseWithCovarianceStamped
from std_msgs.msg import Header

from fmap_vpr.matching import PlaceMatch
from fmap_vpr.place_pose import PoseEstimate
from fmap_vpr.rig import PoseGeometry


def heading_of(headings: np.ndarray | None, index: int) -> float | None:
    """Return the track heading (rad) at reference ``index``; None where it is unknown."""
    if headings is None or not np.isfinite(headings[index]):
        return None
    return float(headings[index])


def candidates_pose_array(header: Header, candidates: list[PlaceMatch], frame: str,
                          headings: np.ndarray | None,
                          geometry: PoseGeometry | None = None) -> PoseArray:
    """Return the candidates as poses (x = reference index without positions), for RViz.

    With positions, each is the pose place_pose would publish for it: ``geometry``
    (:func:`fmap_vpr.rig.resolve_geometry`) applied to its position and heading.
    """
    msg = PoseArray()
    msg.header.stamp, msg.header.frame_id = header.stamp, frame
    for c in candidates:
        pose = Pose()
        heading = heading_of(headings, c.reference_index)
        if c.position is not None:
            position, heading, _ = (geometry or PoseGeometry()).apply(c.position, heading)
            pose.position.x, pose.position.y, pose.position.z = (float(v) for v in position)
        else:
            pose.position.x = float(c.reference_index)
        if heading is not None:
            pose.orientation.z, pose.orientation.w = np.sin(heading / 2), np.cos(heading / 2)
        else:
            pose.orientation.w = 1.0
        msg.poses.append(pose)
    return msg


def pose_message(header: Header, estimate: PoseEstimate,
                 frame: str) -> PoseWithCovarianceStamped:
    """Return ``estimate`` as a ``PoseWithCovarianceStamped`` in ``frame``."""
    pose = PoseWithCovarianceStamped()
    pose.header.stamp = header.stamp
    pose.header.frame_id = frame
    position = pose.pose.pose.position
    position.x, position.y, position.z = estimate.position
    o = pose.pose.pose.orientation
    o.x, o.y, o.z, o.w = estimate.quaternion
    pose.pose.covariance = estimate.covariance.ravel().tolist()
    return pose
