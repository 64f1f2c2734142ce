"""Search gated by a position prior: only the references near where the robot thinks it is.

ROS-free (the recognition node feeds it). A :class:`PositionPrior` (a localiser's estimate,
e.g. robot_localization's odometry, in the database's frame) limits matching to the
references within a radius of it: ``radius`` metres, or ``sigma`` times the prior's own
horizontal standard deviation (the larger eigenvalue of its x/y covariance) when ``sigma``
is set. :meth:`PriorGate.rows` says which rows to search, or None (search them all) with the
reason: no prior yet, a prior older than ``timeout`` seconds, one too uncertain (a radius
beyond ``max_radius``), or no reference within the radius. The rows are what
:meth:`fmap_vpr.pipeline.PlaceRecognizer.recognise` takes, so the gate composes with any
search behind it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fmap_vpr.errors import FmapVprError


@dataclass(frozen=True)
class PositionPrior:
    """Where the robot is believed to be: stamp (s), position (3,), x/y covariance or None."""

    stamp: float
    position: np.ndarray
    covariance: np.ndarray | None = None

    def sigma(self) -> float | None:
        """Return the larger horizontal standard deviation (m), None without covariance."""
        if self.covariance is None:
            return None
        cov = np.asarray(self.covariance, dtype=np.float64)[:2, :2]
        if not np.isfinite(cov).all():
            return None
        return float(np.sqrt(max(np.linalg.eigvalsh((cov + cov.T) / 2).max(), 0.0)))


@dataclass
class PriorGate:
    """Which references a prior allows, over the database's ``positions`` (N, 3)."""

    positions: np.ndarray
    radius: float = 50.0
    sigma: float = 0.0
    timeout: float = 1.0
    max_radius: float = 500.0

    def __post_init__(self) -> None:
        """Check the settings."""
        if self.positions is None or not np.isfinite(self.positions).all():
            raise FmapVprError('a position prior needs a database whose references all have '
                               'positions')
        if self.radius <= 0 or self.sigma < 0 or self.timeout <= 0 or self.max_radius <= 0:
            raise FmapVprError(f'prior radius, timeout and max radius must be > 0 and sigma '
                               f'>= 0, got {self.radius}, {self.timeout}, {self.max_radius}, '
                               f'{self.sigma}')
        self.positions = np.asarray(self.positions, dtype=np.float64)

    def search_radius(self, prior: PositionPrior) -> tuple[float, str]:
        """Return the radius this prior allows and how it was chosen."""
        if self.sigma > 0:
            sd = prior.sigma()
            if sd is not None:
                return self.sigma * sd, f'{self.sigma:g} sigma of the prior ({sd:.1f} m)'
            return self.radius, 'prior_radius (the prior has no covariance)'
        return self.radius, 'prior_radius'

    def rows(self, prior: PositionPrior | None, stamp: float
             ) -> tuple[np.ndarray | None, str]:
        """Return the rows to search for a frame taken at ``stamp`` (None: all), and why."""
        if prior is None:
            return None, 'global: no prior received'
        age = abs(float(stamp) - prior.stamp)
        if age > self.timeout:
            return None, (f'global: the prior is {age:.2f} s from the frame (timeout '
                          f'{self.timeout:g} s)')
        radius, how = self.search_radius(prior)
        if radius > self.max_radius:
            return None, (f'global: the prior is too uncertain (radius {radius:.1f} m by {how}, '
                          f'max {self.max_radius:g} m)')
        d = np.linalg.norm(self.positions[:, :2] - np.asarray(prior.position)[:2], axis=1)
        rows = np.flatnonzero(d <= radius)
        if rows.size == 0:
            return None, (f'global: no reference within {radius:.1f} m of the prior (nearest '
                          f'{d.min():.1f} m)')
        return rows, f'gated: {rows.size} references within {radius:.1f} m ({how})'
