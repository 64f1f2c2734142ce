"""The recognition node's position prior input: subscription and gate.

``prior_topic`` (empty = off) carries ``nav_msgs/Odometry`` or
``geometry_msgs/PoseWithCovarianceStamped`` (``prior_type``) in the database's frame, e.g.
robot_localization's output. Each frame is then searched only among the references within
``prior_radius`` m of the newest prior (or ``prior_sigma`` times its own standard deviation),
:class:`fmap_vpr.prior.PriorGate`; without a prior, with one older than ``prior_timeout`` s
or one too uncertain, the frame is searched globally, and the reason is counted and on
``/diagnostics``.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np
from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rclpy.subscription import Subscription

from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.errors import FmapVprError, StartupError
from fmap_vpr.position_messages import PositionMessageError, pose_of
from fmap_vpr.prior import PositionPrior, PriorGate
from fmap_vpr.ros.qos import POSITION_QOS
from fmap_vpr.ros.sync import stamp_to_sec

PRIOR_TYPES = {'odometry': Odometry, 'pose_cov': PoseWithCovarianceStamped}


class PriorInput:
    """The newest prior of a node and the gate over its database (thread safe)."""

    def __init__(self, node: Node, db: ReferenceDatabase, p: dict[str, Any]) -> None:
        """Check that the database can be gated; StartupError otherwise."""
        self.node = node
        self.topic = p['prior_topic']
        self.frame_id = db.frame_id
        self._type = PRIOR_TYPES[p['prior_type']]
        self._lock = threading.Lock()
        self._prior: PositionPrior | None = None
        self.counts = dict(priors_in=0, priors_rejected=0, frames_gated=0, frames_global=0)
        self.last_reason = 'off' if not self.topic else 'global: no prior received'
        self.last_rejection = ''
        self.gate: PriorGate | None = None
        self._sub: Subscription | None = None
        if not self.topic:
            return
        if db.positions is None or not db.has_positions or not db.position_frame.is_metric:
            raise StartupError(f'prior_topic {self.topic}: the database has no metric '
                               'positions to gate by')
        try:
            self.gate = PriorGate(db.positions, p['prior_radius'], p['prior_sigma'],
                                  p['prior_timeout'], p['prior_max_radius'])
        except FmapVprError as exc:
            raise StartupError(str(exc)) from None

    def subscribe(self) -> None:
        """Subscribe the prior topic (if set)."""
        if self.topic and self._sub is None:
            self._sub = self.node.create_subscription(self._type, self.topic, self._on_prior,
                                                      POSITION_QOS)

    def unsubscribe(self) -> None:
        """Stop receiving priors."""
        if self._sub is not None:
            self.node.destroy_subscription(self._sub)
            self._sub = None

    def _on_prior(self, msg: Any) -> None:
        try:
            frame_id, xyz = pose_of(msg)
            if frame_id != self.frame_id:
                raise PositionMessageError(f'prior in frame {frame_id!r}, the database\'s '
                                           f'positions in {self.frame_id!r}')
            cov = np.asarray(msg.pose.covariance, dtype=np.float64).reshape(6, 6)[:2, :2]
        except PositionMessageError as exc:
            with self._lock:
                self.counts['priors_rejected'] += 1
                self.last_rejection = str(exc)
            self.node.get_logger().warning(f'prior ignored: {exc}', throttle_duration_sec=5.0)
            return
        prior = PositionPrior(stamp_to_sec(msg.header.stamp), xyz,
                              cov if np.any(cov) else None)
        with self._lock:
            self._prior = prior
            self.counts['priors_in'] += 1

    def rows(self, stamp: float) -> np.ndarray | None:
        """Return the rows to search for a frame at ``stamp`` (None: all); count it."""
        if self.gate is None:
            return None
        with self._lock:
            prior = self._prior
        rows, reason = self.gate.rows(prior, stamp)
        with self._lock:
            self.counts['frames_gated' if rows is not None else 'frames_global'] += 1
            self.last_reason = reason
        return rows

    def status(self) -> dict[str, Any]:
        """Return the counters and the last decision for /diagnostics."""
        with self._lock:
            return dict(self.counts, prior=self.last_reason,
                        prior_last_rejection=self.last_rejection)
