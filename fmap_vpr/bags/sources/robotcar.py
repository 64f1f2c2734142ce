"""Oxford RobotCar log folders: Bayer stereo/mono images, ``*.timestamps``, GPS and INS CSVs.

Layout (as extracted from the dataset's per-sensor ``.tar`` chunks into one folder)::

    2014-12-09-13-21-02/
      stereo.timestamps            # "<unix_us> <chunk>" per line, one per stereo frame
      stereo/centre/<unix_us>.png  # 8-bit raw Bayer GBRG (also left/, right/)
      mono_left.timestamps         # mono cameras: mono_left|mono_right|mono_rear/, Bayer RGGB
      gps/gps.csv                  # timestamp,num_satellites,latitude,longitude,altitude,
                                   #   latitude_sigma,longitude_sigma,altitude_sigma,
                                   #   northing,easting,down,utm_zone
      gps/ins.csv                  # timestamp,ins_status,latitude,longitude,altitude,northing,
                                   #   easting,down,utm_zone,velocity_*,roll,pitch,yaw
"""

from __future__ import annotations

import csv
import functools
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import cast

import cv2
import numpy as np

from fmap_vpr.bags.messages import quaternion_from_rpy
from fmap_vpr.bags.sources.base import GpsFix, Selection, Source, SourceFrame
from fmap_vpr.errors import FmapVprError
from fmap_vpr.geo import parse_utm_zone
from fmap_vpr.image_messages import demosaic
from fmap_vpr.positions import PositionFrame, interpolate_track

CAMERAS = ('centre', 'left', 'right', 'mono_left', 'mono_right', 'mono_rear')
#: Fixed default local origin (UTM zone 30U easting, northing in metres): central Oxford, so
#: every traverse converted with the defaults shares one ``map`` frame.
DEFAULT_UTM_ORIGIN = (620000.0, 5735000.0)
#: Oxford's UTM zone, used when the CSVs have no ``utm_zone`` column.
DEFAULT_UTM_ZONE = '30U'
#: An image whose bracketing INS/GPS samples are further apart than this gets no pose.
MAX_POSE_GAP_NS = 1_000_000_000


def read_bayer(path: Path, pattern: str) -> np.ndarray:
    """Read and demosaic one RobotCar image file to 8-bit RGB (colour files pass through)."""
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise FmapVprError(f'cannot read image {path}')
    if raw.ndim == 3:  # already colour (e.g. pre-processed): OpenCV gave BGR
        return cv2.cvtColor(raw, cv2.COLOR_BGR2RGB)
    rgb = demosaic(raw, pattern)
    return rgb if rgb.dtype == np.uint8 else (rgb >> 8).astype(np.uint8)


def _read_table(path: Path, columns: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Numeric columns of a RobotCar CSV with a header (timestamps kept exact as int64)."""
    with open(path, newline='', encoding='utf-8') as f:
        reader = csv.reader(f)
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            raise FmapVprError(f'{path} is empty') from None
        missing = [c for c in columns if c not in header]
        if missing:
            raise FmapVprError(f'{path} lacks columns {missing} (header: {header})')
        idx = [header.index(c) for c in columns]
        rows = [row for row in reader if row]
    zone = header.index('utm_zone') if 'utm_zone' in header else None
    try:
        out = {c: np.array([float(r[j]) for r in rows]) for c, j in zip(columns, idx)
               if c != 'timestamp'}
        if zone is not None and rows:
            out['utm_zone'] = np.array([rows[0][zone].strip()])
        out['timestamp'] = np.array([int(r[idx[0]]) for r in rows], dtype=np.int64) * 1000
    except (ValueError, IndexError) as exc:
        raise FmapVprError(f'{path}: malformed row ({exc})') from None
    order = np.argsort(out['timestamp'], kind='stable')
    return {k: v if k == 'utm_zone' else v[order] for k, v in out.items()}


@dataclass
class RobotCarSource(Source):
    """A RobotCar log folder (see the module docstring)."""

    camera: str = 'centre'
    stamps_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    image_dir: Path = Path()
    pattern: str = 'gbrg'
    gps: dict[str, np.ndarray] | None = None
    ins: dict[str, np.ndarray] | None = None
    latlon_origin: tuple[float, float] | None = None
    utm_origin: tuple[float, float] = DEFAULT_UTM_ORIGIN

    def __len__(self) -> int:
        """Return the number of lines in the camera timestamps file."""
        return len(self.stamps_ns)

    @property
    def has_gps(self) -> bool:
        """Whether ``gps/gps.csv`` exists."""
        return self.gps is not None

    @property
    def has_pose(self) -> bool:
        """Whether ``gps/ins.csv`` or ``gps/gps.csv`` give positions."""
        return self.ins is not None or self.gps is not None

    def _pose_table(self) -> dict[str, np.ndarray] | None:
        return self.ins if self.ins is not None else self.gps

    def _positions(self, table: dict[str, np.ndarray]) -> np.ndarray:
        """Positions in the source's frame of every row of an INS/GPS table.

        UTM frame (default): the tables' own easting/northing minus the origin, z = -down
        (the height); ENU frame (``--origin``): from latitude/longitude/altitude.
        """
        frame = self.position_frame
        if frame.kind == 'enu':
            return frame.from_latlon(table['latitude'], table['longitude'], table['altitude'])
        e0, n0, a0 = frame.offset
        return np.stack([table['easting'] - e0, table['northing'] - n0,
                         -table['down'] - a0], axis=1)

    def frames(self, selection: Selection) -> Iterator[SourceFrame]:
        """Yield the selected frames whose image file exists (missing chunks are skipped).

        The pose is interpolated between the INS (else GPS) rows bracketing the image stamp
        when they are at most :data:`MAX_POSE_GAP_NS` apart (never extrapolated); the
        orientation is the nearest INS row's.
        """
        table = self._pose_table()
        xyz = self._positions(table) if table is not None else None
        for index, stamp in enumerate(self.stamps_ns):
            if selection.past_end(index):
                return
            if not selection.keep(index):
                continue
            path = self.image_dir / f'{int(stamp) // 1000}.png'
            if not path.is_file():
                continue
            pos = orient = None
            if table is not None and xyz is not None:
                t = table['timestamp']
                got, ok = interpolate_track(t, xyz, [float(stamp)], MAX_POSE_GAP_NS)
                if ok[0]:
                    pos = cast('tuple[float, float, float]', tuple(float(v) for v in got[0]))
                    near = int(np.clip(np.searchsorted(t, stamp), 0, len(t) - 1))
                    if near > 0 and abs(t[near - 1] - stamp) < abs(t[near] - stamp):
                        near -= 1
                    if 'yaw' in table:
                        # INS angles are NED (yaw clockwise from north); ENU heading = pi/2 - yaw.
                        orient = quaternion_from_rpy(float(table['roll'][near]),
                                                     -float(table['pitch'][near]),
                                                     math.pi / 2 - float(table['yaw'][near]))
            yield SourceFrame(index, int(stamp), functools.partial(read_bayer, path, self.pattern),
                              position=pos, orientation=orient)

    def gps_fixes(self, t0_ns: int, t1_ns: int) -> Iterator[GpsFix]:
        """Yield the ``gps/gps.csv`` fixes spanning ``[t0_ns, t1_ns]``.

        That is the fixes inside it plus the last one before and the first one after, so
        that every selected image has fixes on both sides to be interpolated between.
        """
        if self.gps is None:
            return
        g = self.gps
        t = g['timestamp']
        first = max(int(np.searchsorted(t, t0_ns, side='right')) - 1, 0)
        last = min(int(np.searchsorted(t, t1_ns, side='left')), len(t) - 1)
        for k in range(first, last + 1):
            sigma = (float(g['longitude_sigma'][k]), float(g['latitude_sigma'][k]),
                     float(g['altitude_sigma'][k]))
            yield GpsFix(int(g['timestamp'][k]), float(g['latitude'][k]),
                         float(g['longitude'][k]), float(g['altitude'][k]), sigma)


def robotcar_source(path: Path, camera: str = 'centre',
                    origin: tuple[float, float] | None = None,
                    utm_origin: tuple[float, float] | None = None) -> RobotCarSource:
    """Open a RobotCar log folder for ``camera`` (centre, left, right or a mono camera)."""
    if camera not in CAMERAS:
        raise FmapVprError(f'unknown RobotCar camera {camera!r} (one of {", ".join(CAMERAS)})')
    if not path.is_dir():
        raise FmapVprError(f'RobotCar log folder {path} does not exist')
    stereo = not camera.startswith('mono')
    sensor = 'stereo' if stereo else camera
    ts_path = path / f'{sensor}.timestamps'
    image_dir = path / 'stereo' / camera if stereo else path / camera
    if not ts_path.is_file():
        raise FmapVprError(f'{ts_path} not found (is {path} a RobotCar log folder?)')
    if not image_dir.is_dir():
        raise FmapVprError(f'image folder {image_dir} not found')
    stamps = []
    with open(ts_path, encoding='utf-8') as f:
        for n, line in enumerate(f, 1):
            tokens = line.split()
            if not tokens:
                continue
            try:
                stamps.append(int(tokens[0]) * 1000)
            except ValueError:
                raise FmapVprError(f'{ts_path}:{n}: expected "<timestamp_us> <chunk>", got '
                                   f'{line.strip()!r}') from None
    if not stamps:
        raise FmapVprError(f'{ts_path} is empty')
    gps_path, ins_path = path / 'gps' / 'gps.csv', path / 'gps' / 'ins.csv'
    gps = ins = None
    if gps_path.is_file():
        gps = _read_table(gps_path, ('timestamp', 'latitude', 'longitude', 'altitude',
                                     'latitude_sigma', 'longitude_sigma', 'altitude_sigma',
                                     'northing', 'easting', 'down'))
    if ins_path.is_file():
        ins = _read_table(ins_path, ('timestamp', 'latitude', 'longitude', 'altitude',
                                     'northing', 'easting', 'down', 'roll', 'pitch', 'yaw'))
    utm = utm_origin if utm_origin is not None else DEFAULT_UTM_ORIGIN
    custom = {'camera': camera, 'pose_source': 'ins' if ins is not None else
              ('gps' if gps is not None else 'none')}
    table = ins if ins is not None else gps
    if origin is not None:
        alt0 = float(table['altitude'][0]) if table is not None and len(table['altitude']) \
            else 0.0
        frame = PositionFrame.enu(origin[0], origin[1], alt0)
        custom['origin'] = f'{origin[0]:.8f},{origin[1]:.8f},{alt0:.3f}'
    else:
        zone_text = str(table['utm_zone'][0]) if table is not None and 'utm_zone' in table \
            else DEFAULT_UTM_ZONE
        zone, south = parse_utm_zone(zone_text)
        frame = PositionFrame.utm(zone, south, utm[0], utm[1])
        custom['origin_utm'] = f'{utm[0]:.3f},{utm[1]:.3f}'
        custom['utm_zone'] = zone_text
    return RobotCarSource('oxford-robotcar', path, position_frame=frame, custom=custom,
                          camera=camera, stamps_ns=np.array(stamps, dtype=np.int64),
                          image_dir=image_dir, pattern='gbrg' if stereo else 'rggb', gps=gps,
                          ins=ins, latlon_origin=origin, utm_origin=utm)
