"""Positions of places: the frame they are given in, pairing in time, position files.

A reference database's positions are in one :class:`PositionFrame`, recorded with it and
carried from the dataset (bag metadata, CSV) to the nodes:

- ``route``: frame-aligned traverses without positions (x = frame index, y = z = 0);
- ``enu``: metres east, north, up of the tangent plane at a latitude/longitude origin
  (exact, :func:`fmap_vpr.geo.enu_from_latlon`);
- ``utm``: UTM easting, northing (zone and hemisphere fixed) minus an offset, z = altitude;
- ``metric``: any metric frame of the user's without a geodetic anchor (poses only).

GPS fixes (lat, lon, alt) become positions only through a geodetic frame's
:meth:`PositionFrame.from_latlon`, so a query's fixes land in the database's own frame.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from fmap_vpr.errors import FmapVprError
from fmap_vpr.geo import (
    enu_from_latlon,
    latlon_from_enu,
    latlon_from_utm,
    utm_from_latlon,
    utm_zone,
)

#: ROS frame id of frame-aligned traverses: x = frame index.
ROUTE_FRAME = 'route'
#: ROS frame id of the local metric frame our converters write.
MAP_FRAME = 'map'


def metric_positions(db: Any) -> bool:
    """Return True when a database's positions are metres (not route indices).

    ``db`` is a :class:`~fmap_vpr.database.ReferenceDatabase`; poses and distances in
    metres make sense only then.
    """
    return bool(db.has_positions) and db.frame_id != ROUTE_FRAME
#: Kinds of position frames (see the module docstring).
FRAME_KINDS = ('route', 'enu', 'utm', 'metric')
#: Default largest gap (s) between the two position samples an image stamp is interpolated
#: between: a 1 Hz receiver's fixes pass, a dropout of one fix of it does not (a 1 Hz
#: receiver whose stamps jitter needs a little more, e.g. 1.2).
MAX_POSITION_GAP_S = 1.0
#: Relative slack on the maximum gap: stamps rounded to the nanosecond (a nominal 1 s gap
#: may be 1.000000001 s) still pass.
GAP_SLACK = 1e-6


@dataclass(frozen=True)
class PositionFrame:
    """The frame positions are in: its kind, ROS ``frame_id`` and geodetic anchor.

    ``origin`` (lat, lon, alt) is the tangent point of an ``enu`` frame; ``zone``,
    ``south`` and ``offset`` (easting, northing, altitude subtracted) define a ``utm``
    frame. Build one with :meth:`route`, :meth:`enu`, :meth:`utm` or :meth:`metric`.
    """

    kind: str = 'route'
    frame_id: str = ROUTE_FRAME
    origin: tuple[float, float, float] | None = None
    zone: int | None = None
    south: bool = False
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        """Check that the kind has what it needs."""
        if self.kind not in FRAME_KINDS:
            raise FmapVprError(f'position frame kind must be one of {FRAME_KINDS}, '
                               f'got {self.kind!r}')
        if self.kind == 'enu' and (self.origin is None or len(self.origin) != 3):
            raise FmapVprError('an enu position frame needs an origin (lat, lon, alt)')
        if self.kind == 'utm' and not (self.zone is not None and 1 <= int(self.zone) <= 60):
            raise FmapVprError(f'a utm position frame needs a zone 1..60, got {self.zone}')

    # -------------------------------------------------------------- constructors
    @classmethod
    def route(cls) -> PositionFrame:
        """Frame-aligned traverses: x = frame index."""
        return cls('route', ROUTE_FRAME)

    @classmethod
    def metric(cls, frame_id: str = MAP_FRAME) -> PositionFrame:
        """Return a metric frame without geodetic anchor (a robot's map or odom frame)."""
        return cls('metric', frame_id or MAP_FRAME)

    @classmethod
    def enu(cls, lat: float, lon: float, alt: float = 0.0,
            frame_id: str = MAP_FRAME) -> PositionFrame:
        """East-north-up tangent plane at (lat, lon, alt)."""
        alt = float(alt) if alt is not None and math.isfinite(float(alt)) else 0.0
        return cls('enu', frame_id, origin=(float(lat), float(lon), alt))

    @classmethod
    def utm(cls, zone: int, south: bool, easting0: float = 0.0, northing0: float = 0.0,
            alt0: float = 0.0, frame_id: str = MAP_FRAME) -> PositionFrame:
        """UTM ``zone`` (``south`` hemisphere) minus the offset (easting0, northing0, alt0)."""
        return cls('utm', frame_id, zone=int(zone), south=bool(south),
                   offset=(float(easting0), float(northing0), float(alt0)))

    @classmethod
    def utm_at(cls, lat: float, lon: float, easting0: float | None = None,
               northing0: float | None = None, frame_id: str = MAP_FRAME) -> PositionFrame:
        """Return the UTM frame of the zone of (lat, lon); offset default: that point."""
        zone, south = utm_zone(lat, lon), lat < 0
        if easting0 is None or northing0 is None:
            easting0, northing0 = (float(v) for v in utm_from_latlon(lat, lon, zone, south))
        return cls.utm(zone, south, easting0, northing0, 0.0, frame_id)

    # -------------------------------------------------------------- properties
    @property
    def is_geodetic(self) -> bool:
        """Whether GPS fixes can be converted into this frame."""
        return self.kind in ('enu', 'utm')

    @property
    def is_metric(self) -> bool:
        """Whether positions are metres (everything but ``route``)."""
        return self.kind != 'route'

    @property
    def units(self) -> str:
        """``'m'`` for metric frames, ``'frames'`` for ``route``."""
        return 'm' if self.is_metric else 'frames'

    def compatible(self, other: PositionFrame) -> bool:
        """Whether positions in ``other`` may be compared with positions in this frame.

        Equal frames are; two geodetic frames only when equal; a metric frame without anchor
        is trusted by its frame id (nothing else is known about it).
        """
        if self == other:
            return True
        if self.is_geodetic and other.is_geodetic:
            return False
        if 'route' in (self.kind, other.kind):
            return self.kind == other.kind
        return self.frame_id == other.frame_id

    def describe(self) -> str:
        """One line for logs: kind, anchor and frame id."""
        if self.kind == 'enu' and self.origin is not None:
            lat, lon, alt = self.origin
            return (f'ENU at {lat:.7f},{lon:.7f} (alt {alt:g} m), frame {self.frame_id!r}')
        if self.kind == 'utm':
            e0, n0, a0 = self.offset
            hemi = 'S' if self.south else 'N'
            return (f'UTM zone {self.zone}{hemi} minus E {e0:.3f} N {n0:.3f} '
                    f'(alt {a0:g} m), frame {self.frame_id!r}')
        if self.kind == 'route':
            return f'route (x = frame index), frame {self.frame_id!r}'
        return f'metric frame {self.frame_id!r} without geodetic anchor'

    # -------------------------------------------------------------- conversion
    def from_latlon(self, lat: ArrayLike, lon: ArrayLike, alt: ArrayLike | None = None
                    ) -> np.ndarray:
        """Positions (N, 3) in this frame of WGS84 degrees and altitudes (NaN = unknown).

        Raises :class:`FmapVprError` for frames without a geodetic anchor.
        """
        lat = np.atleast_1d(np.asarray(lat, dtype=np.float64))
        lon = np.atleast_1d(np.asarray(lon, dtype=np.float64))
        alt_arr = (np.full(lat.shape, np.nan) if alt is None
                   else np.broadcast_to(np.asarray(alt, dtype=np.float64), lat.shape))
        if self.kind == 'enu' and self.origin is not None:
            return np.atleast_2d(enu_from_latlon(lat, lon, alt_arr, self.origin))
        if self.kind == 'utm' and self.zone is not None:
            en = utm_from_latlon(lat, lon, int(self.zone), self.south)
            e0, n0, a0 = self.offset
            up = np.where(np.isfinite(alt_arr), alt_arr - a0, 0.0)
            return np.column_stack([en[..., 0] - e0, en[..., 1] - n0, up])
        raise FmapVprError(f'cannot convert GPS fixes into the {self.describe()}: it has no '
                           'geodetic anchor (origin or UTM zone)')

    def to_latlon(self, positions: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """Latitude, longitude of (N, 2+) positions of a ``utm`` frame (tests, tools)."""
        p = np.atleast_2d(np.asarray(positions, dtype=np.float64))
        if self.kind != 'utm' or self.zone is None:
            raise FmapVprError(f'to_latlon needs a utm frame, not the {self.describe()}')
        return latlon_from_utm(p[:, 0] + self.offset[0], p[:, 1] + self.offset[1],
                               int(self.zone), self.south)

    def to_fix(self, positions: ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Latitude, longitude (degrees) and altitude (m) of (N, 3) positions of this frame.

        The inverse of :meth:`from_latlon` (an ``enu`` frame exactly, a ``utm`` frame's
        altitude is z plus its offset); FmapVprError for frames without a geodetic anchor.
        """
        p = np.atleast_2d(np.asarray(positions, dtype=np.float64))
        if self.kind == 'enu':
            assert self.origin is not None  # checked by __post_init__
            return latlon_from_enu(p[:, :3], self.origin)
        if self.kind == 'utm':
            lat, lon = self.to_latlon(p)
            return np.asarray(lat), np.asarray(lon), p[:, 2] + self.offset[2]
        raise FmapVprError(f'positions in the {self.describe()} have no latitude/longitude: it '
                           'has no geodetic anchor')

    # -------------------------------------------------------------- serialisation
    def to_dict(self) -> dict[str, Any]:
        """Return a JSON-able dict (database metadata, bag ``custom_data``)."""
        out: dict[str, Any] = {'kind': self.kind, 'frame_id': self.frame_id}
        if self.kind == 'enu' and self.origin is not None:
            out['origin'] = list(self.origin)
        if self.kind == 'utm' and self.zone is not None:
            out.update(zone=int(self.zone), south=bool(self.south), offset=list(self.offset))
        return out

    def to_json(self) -> str:
        """:meth:`to_dict` as compact JSON."""
        return json.dumps(self.to_dict(), separators=(',', ':'))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PositionFrame:
        """Inverse of :meth:`to_dict` (FmapVprError on malformed data)."""
        try:
            kind = str(data['kind'])
            frame_id = str(data.get('frame_id') or (ROUTE_FRAME if kind == 'route'
                                                    else MAP_FRAME))
            if kind == 'enu':
                lat, lon, alt = (float(v) for v in data['origin'])
                return cls('enu', frame_id, origin=(lat, lon, alt))
            if kind == 'utm':
                e0, n0, a0 = (float(v) for v in data.get('offset', (0.0, 0.0, 0.0)))
                return cls.utm(int(data['zone']), bool(data.get('south', False)), e0, n0, a0,
                               frame_id)
            return cls(kind, frame_id)
        except (KeyError, TypeError, ValueError) as exc:
            raise FmapVprError(f'malformed position frame {data!r}: {exc}') from None

    @classmethod
    def from_json(cls, text: str) -> PositionFrame:
        """Inverse of :meth:`to_json`."""
        try:
            return cls.from_dict(json.loads(text))
        except json.JSONDecodeError as exc:
            raise FmapVprError(f'malformed position frame {text!r}: {exc}') from None

    @classmethod
    def legacy(cls, frame_id: str, origin: Sequence[float] | None = None) -> PositionFrame:
        """Return the frame of data written before frames were recorded (database v1).

        ``route`` stays route; a recorded lat/lon ``origin`` means ENU at it (GPS fixes
        were converted around it); anything else is a metric frame without anchor.
        """
        if frame_id == ROUTE_FRAME:
            return cls.route()
        if origin is not None and len(origin) >= 2:
            alt = float(origin[2]) if len(origin) > 2 else 0.0
            return cls.enu(float(origin[0]), float(origin[1]), alt, frame_id or MAP_FRAME)
        return cls.metric(frame_id or MAP_FRAME)


# --------------------------------------------------------------------------- pairing in time
def within_gap(gap: float, max_gap: float) -> bool:
    """Whether two bracketing samples ``gap`` apart may be interpolated between."""
    return gap <= max_gap * (1.0 + GAP_SLACK)


def interpolate_position(t: float, t0: float, p0: ArrayLike, t1: float, p1: ArrayLike
                         ) -> np.ndarray:
    """Position at time ``t`` on the straight line between (t0, p0) and (t1, p1).

    ``t0 <= t <= t1`` is the caller's business (the bracketing fixes); equal stamps give p0.
    """
    a, b = np.asarray(p0, dtype=np.float64), np.asarray(p1, dtype=np.float64)
    if t1 <= t0:
        return a.copy()
    w = (float(t) - t0) / (t1 - t0)
    return a + w * (b - a)


def interpolate_track(stamps: ArrayLike, positions: ArrayLike, at: ArrayLike,
                      max_gap: float) -> tuple[np.ndarray, np.ndarray]:
    """Positions of a track (sorted ``stamps``, (M, 3) ``positions``) at the times ``at``.

    Each time gets the linear interpolation between the two samples bracketing it (a sample
    at exactly that time is used as is), only when they are at most ``max_gap`` apart
    (plus :data:`GAP_SLACK`);
    times before the first or after the last sample are never extrapolated. Returns
    (N, 3) positions (NaN where refused) and the (N,) mask of times that got one. Stamps
    are in any unit, ``max_gap`` in the same.
    """
    t = np.asarray(stamps, dtype=np.float64).reshape(-1)
    q = np.atleast_1d(np.asarray(at, dtype=np.float64))
    p = np.asarray(positions, dtype=np.float64)
    out = np.full((q.size, p.shape[-1] if p.ndim == 2 else 3), np.nan)
    ok = np.zeros(q.size, dtype=bool)
    if t.size == 0:
        return out, ok
    p = p.reshape(t.size, -1)
    hi = np.searchsorted(t, q, side='left')          # first sample >= q
    exact = (hi < t.size) & (t[np.minimum(hi, t.size - 1)] == q)
    lo = hi - 1
    inside = (lo >= 0) & (hi < t.size)
    gap = np.where(inside, t[np.minimum(hi, t.size - 1)] - t[np.maximum(lo, 0)], np.inf)
    use = inside & (gap <= max_gap * (1.0 + GAP_SLACK))
    if use.any():
        i0, i1 = lo[use], hi[use]
        w = ((q[use] - t[i0]) / (t[i1] - t[i0]))[:, None]
        out[use] = p[i0] + w * (p[i1] - p[i0])
        ok[use] = True
    if exact.any():
        out[exact] = p[hi[exact]]
        ok[exact] = True
    return out, ok


# --------------------------------------------------------------------------- CSV files
def load_positions_csv(path: str | Path, origin: tuple[float, ...] | None = None
                       ) -> tuple[np.ndarray, tuple[float, ...] | None]:
    """Read positions from a CSV with a header: ``x,y[,z]`` metres or ``lat,lon[,alt]``.

    Other columns (index, timestamp, ...) are ignored. Returns (N, 3) local metres and the
    lat/lon origin used (None for metric files). Give ``origin`` to share a frame.
    """
    table = read_positions_csv(path)
    if table.latlon is None:
        assert table.xyz is not None  # a table holds one of the two
        return table.xyz, None
    lat, lon, alt = table.latlon
    if origin is None:
        origin = (float(lat[0]), float(lon[0]), 0.0)
    frame = PositionFrame.enu(origin[0], origin[1], origin[2] if len(origin) > 2 else 0.0)
    return frame.from_latlon(lat, lon, alt if table.has_altitude else None), tuple(origin)


def load_positions_with_frame(path: str | Path, frame: PositionFrame | None = None
                              ) -> tuple[np.ndarray, PositionFrame, np.ndarray | None]:
    """Read a positions CSV into ``frame`` (e.g. a database's), or into the file's own frame.

    With ``frame``, lat/lon rows are converted through it (it must be geodetic) and metric
    ``x,y[,z]`` rows are taken as already in it. Without, lat/lon rows go to ENU at the
    first row and metric rows to a ``metric`` frame. Returns (N, 3) positions, the frame
    and the (N,) yaws of an optional ``yaw`` column (None without one; NaN = empty cell).
    """
    table = read_positions_csv(path)
    if table.latlon is None:
        assert table.xyz is not None  # a table holds one of the two
        return table.xyz, frame if frame is not None else PositionFrame.metric(), table.yaw
    lat, lon, alt = table.latlon
    if frame is None:
        frame = PositionFrame.enu(float(lat[0]), float(lon[0]), 0.0)
    elif not frame.is_geodetic:
        raise FmapVprError(f'{path} has lat/lon, but the positions it must match are in the '
                           f'{frame.describe()}')
    return frame.from_latlon(lat, lon, alt if table.has_altitude else None), frame, table.yaw


@dataclass
class PositionTable:
    """The position columns of a CSV: metric ``xyz`` or ``latlon`` (lat, lon, alt).

    ``yaw``: the optional ``yaw`` column (rad, counter-clockwise from the frame's x axis:
    east for lat/lon; NaN where a cell is empty), None without the column.
    """

    xyz: np.ndarray | None
    latlon: tuple[np.ndarray, np.ndarray, np.ndarray] | None
    has_altitude: bool = False
    yaw: np.ndarray | None = None


def read_positions_csv(path: str | Path) -> PositionTable:
    """Parse a positions CSV (see :func:`load_positions_csv`) without converting it.

    An optional ``yaw`` column (radians, |yaw| <= 2 pi; an empty cell = unknown) is the
    tracked frame's yaw in the positions' frame (REP-103: counter-clockwise from x, east
    for lat/lon files).
    """
    path = Path(path)
    if not path.is_file():
        raise FmapVprError(f'positions file {path} does not exist')
    with open(path, newline='', encoding='utf-8') as f:
        reader = csv.DictReader(f)
        cols = {c.strip().lower(): c for c in (reader.fieldnames or [])}
        rows = list(reader)
    if not rows:
        raise FmapVprError(f'positions file {path} has no rows')

    def column(name: str, limit: float = math.inf, empty_nan: bool = False) -> np.ndarray:
        values = []
        for line, r in enumerate(rows, 2):  # line 1 is the header
            cell = r[cols[name]]
            if empty_nan and (cell is None or not cell.strip()):
                values.append(math.nan)
                continue
            try:
                value = float(cell)
            except (ValueError, TypeError):
                raise FmapVprError(f'{path}:{line}: non-numeric value {cell!r} in '
                                   f'column {name!r}') from None
            if not abs(value) <= limit or not math.isfinite(value):
                raise FmapVprError(f'{path}:{line}: {name} {value} is '
                                   + ('not finite' if not math.isfinite(value)
                                      else f'out of range (|{name}| <= {limit:g}'
                                      + (', radians' if name == 'yaw' else '') + ')'))
            values.append(value)
        return np.array(values)

    yaw = column('yaw', 2 * math.pi, empty_nan=True) if 'yaw' in cols else None
    if 'x' in cols and 'y' in cols:
        z = column('z') if 'z' in cols else np.zeros(len(rows))
        return PositionTable(np.column_stack([column('x'), column('y'), z]), None, yaw=yaw)
    lat_key = next((k for k in ('lat', 'latitude') if k in cols), None)
    lon_key = next((k for k in ('lon', 'lng', 'longitude') if k in cols), None)
    if lat_key and lon_key:
        alt_key = next((k for k in ('alt', 'altitude') if k in cols), None)
        alt = column(alt_key) if alt_key else np.zeros(len(rows))
        return PositionTable(None, (column(lat_key, 90.0), column(lon_key, 180.0), alt),
                             alt_key is not None, yaw)
    raise FmapVprError(f'{path}: need columns x,y[,z] or lat,lon[,alt] (and optional yaw); '
                       f'found {list(cols)}')


def write_positions_csv(path: str | Path, positions: ArrayLike,
                        yaws: ArrayLike | None = None) -> Path:
    """Write ``index,x,y[,z][,yaw]`` rows (metres to the millimetre, yaw in rad to 1e-9).

    ``positions`` (N, 2) or (N, 3); ``yaws`` (N,) with NaN = unknown (an empty cell).
    :func:`read_positions_csv` reads it back.
    """
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] not in (2, 3) or not np.isfinite(p).all():
        raise FmapVprError(f'positions must be finite (N, 2) or (N, 3), got {p.shape}')
    y = None if yaws is None else np.asarray(yaws, dtype=np.float64).reshape(-1)
    if y is not None and y.shape != (p.shape[0],):
        raise FmapVprError(f'{y.size} yaws for {p.shape[0]} positions')
    header = ['index', 'x', 'y', 'z'][:p.shape[1] + 1] + ([] if y is None else ['yaw'])
    lines = [','.join(header)]
    for i, row in enumerate(p):
        cells = [str(i)] + [f'{v:.3f}' for v in row]
        if y is not None:
            cells.append(f'{y[i]:.9f}' if math.isfinite(y[i]) else '')
        lines.append(','.join(cells))
    path = Path(path)
    path.write_text('\n'.join(lines) + '\n', encoding='utf-8')
    return path
