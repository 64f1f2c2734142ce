"""Geodesy on the WGS84 ellipsoid: local east-north-up frames and UTM, both exact.

- :func:`enu_from_latlon`: latitude/longitude/altitude -> earth-centred earth-fixed (ECEF)
  -> east, north, up of a tangent plane at an origin. Exact (no small-area approximation),
  so distances stay right over many kilometres.
- :func:`utm_from_latlon` / :func:`latlon_from_utm`: Transverse Mercator with the Krüger
  series to order n^6 (Karney 2011, "Transverse Mercator with an accuracy of a few
  nanometers"), nanometre-accurate within a zone and well beyond; :func:`utm_zone` applies
  the Norway and Svalbard exceptions.

Which of these a database's positions are in is :class:`fmap_vpr.positions.PositionFrame`.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike

from fmap_vpr.errors import FmapVprError

WGS84_A = 6378137.0                      # semi-major axis (m)
WGS84_F = 1.0 / 298.257223563            # flattening
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)     # first eccentricity squared

UTM_K0 = 0.9996
UTM_FALSE_EASTING = 500_000.0
UTM_FALSE_NORTHING_SOUTH = 10_000_000.0
#: Latitude band letters C..X (8 degrees each from 80 S; X covers 72..84 N).
UTM_BANDS = 'CDEFGHJKLMNPQRSTUVWX'

_N = WGS84_F / (2.0 - WGS84_F)
_E = math.sqrt(WGS84_E2)
#: Rectifying radius A of the Krüger series.
_RECTIFYING_A = WGS84_A / (1.0 + _N) * (1.0 + _N ** 2 / 4 + _N ** 4 / 64 + _N ** 6 / 256)
_ALPHA = (
    _N / 2 - 2 * _N ** 2 / 3 + 5 * _N ** 3 / 16 + 41 * _N ** 4 / 180 - 127 * _N ** 5 / 288
    + 7891 * _N ** 6 / 37800,
    13 * _N ** 2 / 48 - 3 * _N ** 3 / 5 + 557 * _N ** 4 / 1440 + 281 * _N ** 5 / 630
    - 1983433 * _N ** 6 / 1935360,
    61 * _N ** 3 / 240 - 103 * _N ** 4 / 140 + 15061 * _N ** 5 / 26880
    + 167603 * _N ** 6 / 181440,
    49561 * _N ** 4 / 161280 - 179 * _N ** 5 / 168 + 6601661 * _N ** 6 / 7257600,
    34729 * _N ** 5 / 80640 - 3418889 * _N ** 6 / 1995840,
    212378941 * _N ** 6 / 319334400,
)
_BETA = (
    _N / 2 - 2 * _N ** 2 / 3 + 37 * _N ** 3 / 96 - _N ** 4 / 360 - 81 * _N ** 5 / 512
    + 96199 * _N ** 6 / 604800,
    _N ** 2 / 48 + _N ** 3 / 15 - 437 * _N ** 4 / 1440 + 46 * _N ** 5 / 105
    - 1118711 * _N ** 6 / 3870720,
    17 * _N ** 3 / 480 - 37 * _N ** 4 / 840 - 209 * _N ** 5 / 4480 + 5569 * _N ** 6 / 90720,
    4397 * _N ** 4 / 161280 - 11 * _N ** 5 / 504 - 830251 * _N ** 6 / 7257600,
    4583 * _N ** 5 / 161280 - 108847 * _N ** 6 / 3991680,
    20648693 * _N ** 6 / 638668800,
)


# --------------------------------------------------------------------------- ENU
def ecef_from_latlon(lat: ArrayLike, lon: ArrayLike, alt: ArrayLike = 0.0) -> np.ndarray:
    """Earth-centred earth-fixed (x, y, z) metres of WGS84 degrees and ellipsoidal height."""
    phi = np.radians(np.asarray(lat, dtype=np.float64))
    lam = np.radians(np.asarray(lon, dtype=np.float64))
    h = np.asarray(alt, dtype=np.float64)
    sin_phi = np.sin(phi)
    prime_vertical = WGS84_A / np.sqrt(1.0 - WGS84_E2 * sin_phi ** 2)
    x = (prime_vertical + h) * np.cos(phi) * np.cos(lam)
    y = (prime_vertical + h) * np.cos(phi) * np.sin(lam)
    z = (prime_vertical * (1.0 - WGS84_E2) + h) * sin_phi
    return np.stack(np.broadcast_arrays(x, y, z), axis=-1)


def enu_from_latlon(lat: ArrayLike, lon: ArrayLike, alt: ArrayLike | None,
                    origin: Sequence[float]) -> np.ndarray:
    """East, north, up metres of WGS84 positions in the tangent plane at ``origin``.

    ``origin`` is (lat, lon[, alt]). Exact: the points and the origin go to ECEF and the
    difference is rotated into the origin's east-north-up axes, so straight-line distances
    are right at any range. A missing (None or NaN) altitude means the origin's altitude;
    far from the origin such points then have a small negative ``up`` (the earth's
    curvature: -2 m at 5 km), the same for every traverse converted alike.
    """
    lat0, lon0 = float(origin[0]), float(origin[1])
    alt0 = float(origin[2]) if len(origin) > 2 and math.isfinite(float(origin[2])) else 0.0
    lat = np.asarray(lat, dtype=np.float64)
    h = np.full(lat.shape, alt0) if alt is None else np.asarray(alt, dtype=np.float64)
    h = np.where(np.isfinite(h), h, alt0)
    d = ecef_from_latlon(lat, lon, h) - ecef_from_latlon(lat0, lon0, alt0)
    phi0, lam0 = math.radians(lat0), math.radians(lon0)
    sp, cp, sl, cl = math.sin(phi0), math.cos(phi0), math.sin(lam0), math.cos(lam0)
    rotation = np.array([[-sl, cl, 0.0],
                         [-sp * cl, -sp * sl, cp],
                         [cp * cl, cp * sl, sp]])
    enu: np.ndarray = d @ rotation.T
    return enu


def latlon_from_ecef(ecef: ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """WGS84 latitude, longitude (degrees) and ellipsoidal height of ECEF (..., 3) metres.

    Fixed-point iteration on the latitude (converges to well below a millimetre in a few
    steps for any point near the earth's surface).
    """
    p = np.asarray(ecef, dtype=np.float64)
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    lon = np.arctan2(y, x)
    r = np.hypot(x, y)
    phi = np.arctan2(z, r * (1.0 - WGS84_E2))
    for _ in range(8):
        n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * np.sin(phi) ** 2)
        h = r / np.cos(phi) - n
        phi = np.arctan2(z, r * (1.0 - WGS84_E2 * n / (n + h)))
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * np.sin(phi) ** 2)
    h = r / np.cos(phi) - n
    return np.degrees(phi), np.degrees(lon), h


def latlon_from_enu(enu: ArrayLike, origin: Sequence[float]
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of :func:`enu_from_latlon`: latitude, longitude, height of ENU (..., 3) metres."""
    lat0, lon0 = float(origin[0]), float(origin[1])
    alt0 = float(origin[2]) if len(origin) > 2 and math.isfinite(float(origin[2])) else 0.0
    phi0, lam0 = math.radians(lat0), math.radians(lon0)
    sp, cp, sl, cl = math.sin(phi0), math.cos(phi0), math.sin(lam0), math.cos(lam0)
    rotation = np.array([[-sl, cl, 0.0],
                         [-sp * cl, -sp * sl, cp],
                         [cp * cl, cp * sl, sp]])
    d = np.asarray(enu, dtype=np.float64) @ rotation
    return latlon_from_ecef(d + ecef_from_latlon(lat0, lon0, alt0))


def latlon_to_local(lat: ArrayLike, lon: ArrayLike, alt: ArrayLike | None = None,
                    origin: Sequence[float] | None = None) -> np.ndarray:
    """Convert degrees to local ENU metres about ``origin`` (lat0, lon0[, alt0]).

    ``origin`` defaults to the first point; give the same origin to two traverses so that
    their positions are comparable.
    """
    lat = np.asarray(lat, dtype=np.float64)
    alt = np.zeros_like(lat) if alt is None else np.asarray(alt, dtype=np.float64)
    if origin is None:
        origin = (float(lat.flat[0]), float(np.asarray(lon).flat[0]), float(alt.flat[0]))
    return enu_from_latlon(lat, lon, alt, origin)


# --------------------------------------------------------------------------- UTM
def utm_zone(lat: float, lon: float) -> int:
    """UTM zone number of a point, with the Norway (32V) and Svalbard (31X..37X) rules."""
    lat, lon = float(lat), float(lon)
    if not (-80.0 <= lat <= 84.0):
        raise FmapVprError(f'latitude {lat} is outside UTM (80 S .. 84 N)')
    if not -180.0 <= lon <= 180.0:
        lon = (lon + 180.0) % 360.0 - 180.0
    zone = min(int((lon + 180.0) // 6.0) + 1, 60)  # lon 180 belongs to zone 60
    if 56.0 <= lat < 64.0 and 3.0 <= lon < 12.0:
        return 32
    if 72.0 <= lat <= 84.0 and 0.0 <= lon < 42.0:
        return 31 if lon < 9.0 else 33 if lon < 21.0 else 35 if lon < 33.0 else 37
    return zone


def utm_band(lat: float) -> str:
    """Latitude band letter (C..X) of a latitude in degrees."""
    lat = float(lat)
    if not (-80.0 <= lat <= 84.0):
        raise FmapVprError(f'latitude {lat} is outside UTM (80 S .. 84 N)')
    return UTM_BANDS[min(int((lat + 80.0) // 8.0), len(UTM_BANDS) - 1)]


def parse_utm_zone(text: str) -> tuple[int, bool]:
    """Parse a zone with its latitude band, ``'30U'`` or ``'56J'`` (or ``'30'``): (zone, south).

    The letter is the latitude band (as RobotCar's ``utm_zone`` column writes it): C..M are
    southern, N..X northern, so ``'56S'`` is band S (8..16 N), not "south"; a bare number
    means north.
    """
    m = re.fullmatch(r'\s*(\d{1,2})\s*([A-Za-z]?)\s*', str(text))
    if not m or not 1 <= int(m.group(1)) <= 60:
        raise FmapVprError(f'expected a UTM zone like 30U or 56S, got {text!r}')
    letter = m.group(2).upper()
    if letter and letter not in UTM_BANDS:
        raise FmapVprError(f'{text!r}: {letter!r} is not a UTM latitude band (C..X)')
    return int(m.group(1)), bool(letter) and letter < 'N'


def _central_meridian(zone: int) -> float:
    return math.radians(6.0 * zone - 183.0)


def utm_from_latlon(lat: ArrayLike, lon: ArrayLike, zone: int, south: bool) -> np.ndarray:
    """(easting, northing) metres of WGS84 degrees in UTM ``zone`` (north or ``south``).

    The zone is given, not chosen per point: one traverse stays in one zone (points up
    to a few degrees outside it are still exact to well under a millimetre).
    """
    if not 1 <= int(zone) <= 60:
        raise FmapVprError(f'UTM zone must be 1..60, got {zone}')
    phi = np.radians(np.asarray(lat, dtype=np.float64))
    lam = np.radians(np.asarray(lon, dtype=np.float64)) - _central_meridian(int(zone))
    lam = (lam + math.pi) % (2.0 * math.pi) - math.pi
    sin_phi = np.sin(phi)
    t = np.sinh(np.arctanh(sin_phi) - _E * np.arctanh(_E * sin_phi))
    xi_p = np.arctan2(t, np.cos(lam))
    eta_p = np.arctanh(np.sin(lam) / np.sqrt(1.0 + t ** 2))
    xi, eta = xi_p.copy(), eta_p.copy()
    for j, a in enumerate(_ALPHA, 1):
        xi += a * np.sin(2 * j * xi_p) * np.cosh(2 * j * eta_p)
        eta += a * np.cos(2 * j * xi_p) * np.sinh(2 * j * eta_p)
    easting = UTM_FALSE_EASTING + UTM_K0 * _RECTIFYING_A * eta
    northing = UTM_K0 * _RECTIFYING_A * xi + (UTM_FALSE_NORTHING_SOUTH if south else 0.0)
    return np.stack(np.broadcast_arrays(easting, northing), axis=-1)


def latlon_from_utm(easting: ArrayLike, northing: ArrayLike, zone: int, south: bool
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`utm_from_latlon`: (lat, lon) degrees of UTM metres."""
    if not 1 <= int(zone) <= 60:
        raise FmapVprError(f'UTM zone must be 1..60, got {zone}')
    north = np.asarray(northing, dtype=np.float64) - (UTM_FALSE_NORTHING_SOUTH if south
                                                      else 0.0)
    xi = north / (UTM_K0 * _RECTIFYING_A)
    eta = (np.asarray(easting, dtype=np.float64) - UTM_FALSE_EASTING) / (UTM_K0 *
                                                                        _RECTIFYING_A)
    xi_p, eta_p = xi.copy(), eta.copy()
    for j, b in enumerate(_BETA, 1):
        xi_p -= b * np.sin(2 * j * xi) * np.cosh(2 * j * eta)
        eta_p -= b * np.cos(2 * j * xi) * np.sinh(2 * j * eta)
    tau_p = np.sin(xi_p) / np.sqrt(np.sinh(eta_p) ** 2 + np.cos(xi_p) ** 2)
    lam = np.arctan2(np.sinh(eta_p), np.cos(xi_p))
    tau = tau_p / (1.0 - WGS84_E2)
    for _ in range(5):  # Newton on tau = tan(phi); 5 steps reach machine precision
        sigma = np.sinh(_E * np.arctanh(_E * tau / np.sqrt(1.0 + tau ** 2)))
        tau_of = tau * np.sqrt(1.0 + sigma ** 2) - sigma * np.sqrt(1.0 + tau ** 2)
        tau = tau + (tau_p - tau_of) * (1.0 + (1.0 - WGS84_E2) * tau ** 2) / (
            (1.0 - WGS84_E2) * np.sqrt(1.0 + tau_of ** 2) * np.sqrt(1.0 + tau ** 2))
    lat = np.degrees(np.arctan(tau))
    lon = np.degrees(lam + _central_meridian(int(zone)))
    return lat, (lon + 180.0) % 360.0 - 180.0


def parse_latlon(text: str) -> tuple[float, float]:
    """Parse ``'LAT,LON'`` (decimal degrees), e.g. an ``--origin`` option."""
    try:
        lat, lon = (float(v) for v in text.split(','))
    except ValueError:
        raise FmapVprError(f'expected LAT,LON in decimal degrees, got {text!r}') from None
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        raise FmapVprError(f'{text!r} is not a valid latitude,longitude')
    return lat, lon
