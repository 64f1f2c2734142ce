"""GPS to local metric coordinates: a local east-north-up plane around a fixed origin."""

from __future__ import annotations

import math

import numpy as np

from fmap_vpr.errors import FmapVprError

_A = 6378137.0  # WGS84 semi-major axis (m)
_E2 = 6.69437999014e-3  # WGS84 first eccentricity squared


def parse_origin(text: str) -> tuple[float, float]:
    """Parse ``'LAT,LON'`` (decimal degrees) as given to ``--origin``."""
    try:
        lat, lon = (float(v) for v in text.split(','))
    except ValueError:
        raise FmapVprError(f'--origin expects LAT,LON in decimal degrees, got {text!r}') from None
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        raise FmapVprError(f'--origin {text!r} is not a valid latitude,longitude')
    return lat, lon


def enu_from_latlon(lat, lon, alt, origin: tuple[float, float, float]) -> np.ndarray:
    """East, north, up metres of WGS84 positions relative to ``origin`` (lat, lon, alt).

    Uses the local tangent plane with the ellipsoid's meridian and prime-vertical radii at the
    origin (equirectangular); within a few km of the origin it is accurate to centimetres, well
    inside GPS noise, and every traverse converted with the same origin shares one frame.
    """
    lat0, lon0, alt0 = origin
    phi = math.radians(lat0)
    s2 = math.sin(phi) ** 2
    r_n = _A / math.sqrt(1.0 - _E2 * s2)  # prime vertical radius
    r_m = r_n * (1.0 - _E2) / (1.0 - _E2 * s2)  # meridian radius
    lat = np.asarray(lat, dtype=np.float64)
    dlon = (np.asarray(lon, dtype=np.float64) - lon0 + 180.0) % 360.0 - 180.0
    east = np.radians(dlon) * r_n * math.cos(phi)
    north = np.radians(lat - lat0) * r_m
    up = np.nan_to_num(np.asarray(alt, dtype=np.float64) - alt0)
    return np.stack(np.broadcast_arrays(east, north, up), axis=-1)
