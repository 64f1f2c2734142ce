"""From candidate places to a pose estimate with a covariance a filter can trust.

The recognition node publishes the best accepted match as a pose (``place_pose``). A filter
such as robot_localization weighs it by its covariance, so the covariance must say how far
off the match may be:

- ``sigma`` (m): the 1-sigma error of a correct match (references are metres apart);
- the **spread** of the rivals: distinct places that look almost as alike as the best
  (:mod:`fmap_vpr.ambiguity`); if one lies kilometres away, the place is ambiguous and the
  covariance grows with their similarity-weighted second moment around the best one;
- the **quality ratio** q of the best match (0 = unambiguous, 1 = no better than the
  rest): everything is scaled by ``(1 + q / threshold)^2``.

So ``cov_xy = (sigma^2 I + spread) (1 + q / threshold)^2``. Yaw comes from the reference's
yaw (the orientation the database recorded where it has one, else the direction of the
reference track: :func:`reference_yaws`), with ``yaw_sigma`` scaled the same way; without a
yaw the yaw variance is :data:`UNKNOWN_VARIANCE` ("do not use"). The rig geometry
(:class:`fmap_vpr.rig.PoseGeometry`: antenna lever, query rig against reference rig) turns
the tracked frame's pose into the published one.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from fmap_vpr.ambiguity import DEFAULT_RIVAL_SCORE, assess
from fmap_vpr.errors import FmapVprError
from fmap_vpr.matching import PlaceMatch
from fmap_vpr.rig import PoseGeometry

#: Variance (m^2 or rad^2) of a quantity the estimate does not know: "do not use".
UNKNOWN_VARIANCE = 1e6
#: Track headings use neighbours at least this far apart (m), so GPS jitter at a standstill
#: does not decide the direction.
HEADING_BASELINE_M = 2.0


@dataclass
class PoseEstimate:
    """Position (x, y, z), yaw (rad, None = unknown) and 6x6 covariance (x y z R P Y)."""

    position: tuple[float, float, float]
    yaw: float | None
    covariance: np.ndarray

    @property
    def quaternion(self) -> tuple[float, float, float, float]:
        """Return the orientation (x, y, z, w): yaw about z, identity when unknown."""
        if self.yaw is None:
            return 0.0, 0.0, 0.0, 1.0
        return 0.0, 0.0, math.sin(self.yaw / 2), math.cos(self.yaw / 2)


def track_headings(positions: ArrayLike, baseline_m: float = HEADING_BASELINE_M
                   ) -> np.ndarray:
    """Return the direction of travel (rad, ENU: 0 = +x, counter-clockwise) at each position.

    The direction from the last position at least ``baseline_m / 2`` of travel before to
    the first one at least ``baseline_m / 2`` after (the window slides inwards at the ends
    of the track); all NaN when the whole track is shorter than ``baseline_m``.
    """
    p = np.asarray(positions, dtype=np.float64)[:, :2]
    out = np.full(len(p), np.nan)
    if len(p) < 2:
        return out
    travelled = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    if travelled[-1] < baseline_m:
        return out
    lo = np.clip(travelled - baseline_m / 2, 0.0, travelled[-1] - baseline_m)
    a = np.searchsorted(travelled, lo, side='right') - 1
    b = np.minimum(np.searchsorted(travelled, lo + baseline_m, side='left'), len(p) - 1)
    d = p[b] - p[a]
    return np.arctan2(d[:, 1], d[:, 0])


def reference_yaws(positions: ArrayLike, yaws: ArrayLike | None = None,
                   baseline_m: float = HEADING_BASELINE_M) -> np.ndarray:
    """Return each reference's yaw: the recorded one where finite, else the track heading."""
    heading = track_headings(positions, baseline_m)
    if yaws is None:
        return heading
    y = np.asarray(yaws, dtype=np.float64)
    return np.where(np.isfinite(y), y, heading)


def estimate_pose(candidates: Sequence[PlaceMatch], *, sigma: float, threshold: float,
                  heading: float | None = None, yaw_sigma: float = 0.3,
                  geometry: PoseGeometry | None = None,
                  rival_score: float = DEFAULT_RIVAL_SCORE) -> PoseEstimate:
    """Return the pose of the best candidate (``candidates[0]``, which needs a position).

    ``heading`` is the reference's yaw (rad, None = unknown: :func:`reference_yaws`);
    ``geometry`` turns the tracked frame's pose into the published one (default: as it is).
    ``rival_score``: which candidates rival the best (:func:`fmap_vpr.ambiguity.rivals`).
    """
    if not candidates or candidates[0].position is None:
        raise FmapVprError('a pose needs a best candidate with a position')
    if not (sigma >= 0 and threshold >= 0 and yaw_sigma >= 0):
        raise FmapVprError('sigma, threshold and yaw_sigma must be >= 0')
    best = candidates[0]
    assert best.position is not None  # checked above
    scale = (1.0 + (best.quality / threshold if threshold > 0 else 0.0)) ** 2
    cov = np.zeros((6, 6))
    cov[:3, :3] = (sigma ** 2 * np.eye(3)
                   + assess(candidates, rival_score).spread) * scale
    cov[3, 3] = cov[4, 4] = UNKNOWN_VARIANCE
    known = heading is not None and math.isfinite(heading)
    position, yaw, extra = (geometry or PoseGeometry()).apply(best.position,
                                                              heading if known else None)
    cov[0, 0] += extra   # a lever of unknown direction
    cov[1, 1] += extra
    cov[5, 5] = yaw_sigma ** 2 * scale if yaw is not None else UNKNOWN_VARIANCE
    return PoseEstimate((float(position[0]), float(position[1]), float(position[2])), yaw, cov)


@dataclass
class AcceptedEstimate:
    """The newest pose estimate of an accepted decision, for a relocalization on request.

    :meth:`update` is called with each accepted frame's estimate (any payload: the message to
    publish) at monotonic time ``now``; :meth:`current` returns it while it is at most
    ``max_age`` seconds old, else None and the reason. Thread safe.
    """

    max_age: float = 2.0
    _value: object = None
    _since: float = math.nan
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def __post_init__(self) -> None:
        """Check ``max_age``."""
        if not self.max_age > 0:
            raise FmapVprError(f'the largest age of an estimate must be > 0 s, got '
                               f'{self.max_age}')

    def update(self, value: object, now: float) -> None:
        """Keep ``value`` as the newest accepted estimate, made at ``now`` (s, monotonic)."""
        with self._lock:
            self._value, self._since = value, float(now)

    def clear(self) -> None:
        """Forget the estimate (the node was deactivated)."""
        with self._lock:
            self._value, self._since = None, math.nan

    def current(self, now: float) -> tuple[object | None, str]:
        """Return (estimate, '') while fresh, else (None, why there is none)."""
        with self._lock:
            value, since = self._value, self._since
        if value is None:
            return None, 'no accepted place yet'
        age = float(now) - since
        if age > self.max_age:
            return None, (f'the last accepted place is {age:.1f} s old (relocalize_max_age '
                          f'{self.max_age:g} s): no decision was accepted since')
        return value, ''
