"""Positions: latitude/longitude to a local metric frame (east, north, up)."""

from __future__ import annotations

import numpy as np

EARTH_RADIUS_M = 6378137.0


def latlon_to_local(lat, lon, alt=None, origin=None) -> np.ndarray:
    """Convert degrees to local ENU metres about ``origin`` (lat0, lon0[, alt0]).

    Equirectangular approximation: exact enough (< 0.1% error) over the few kilometres of
    a VPR route. ``origin`` defaults to the first point; give the same origin to two
    traverses so their positions are comparable.
    """
    lat = np.asarray(lat, dtype=np.float64)
    lon = np.asarray(lon, dtype=np.float64)
    alt = np.zeros_like(lat) if alt is None else np.asarray(alt, dtype=np.float64)
    if origin is None:
        origin = (float(lat.flat[0]), float(lon.flat[0]), float(alt.flat[0]))
    lat0, lon0 = float(origin[0]), float(origin[1])
    alt0 = float(origin[2]) if len(origin) > 2 else 0.0
    east = np.radians(lon - lon0) * EARTH_RADIUS_M * np.cos(np.radians(lat0))
    north = np.radians(lat - lat0) * EARTH_RADIUS_M
    return np.stack([east, north, alt - alt0], axis=-1)
