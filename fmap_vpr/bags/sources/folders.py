"""Image-folder datasets: Nordland, Gardens Point, and any folder with an optional CSV."""

from __future__ import annotations

import csv
import functools
import math
import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import cast

import numpy as np

from fmap_vpr.bags.messages import quaternion_from_rpy
from fmap_vpr.bags.sources.base import Selection, Source, SourceFrame, synthetic_stamp_ns
from fmap_vpr.errors import FmapVprError
from fmap_vpr.images import list_images, natural_key, read_image
from fmap_vpr.positions import PositionFrame


def resolve_sequence(path: Path, sequence: str | None) -> Path:
    """Return ``path/sequence`` if a sequence is given, else ``path`` (checked)."""
    folder = path / sequence if sequence else path
    if not folder.is_dir():
        raise FmapVprError(f'{folder} is not a folder')
    return folder


@dataclass
class FrameAlignedFolder(Source):
    """A sorted image folder where the n-th file is place n (pose x = n, frame ``route``)."""

    files: list[Path] = field(default_factory=list)
    fps: float = 10.0

    def __len__(self) -> int:
        """Return the number of files."""
        return len(self.files)

    def frames(self, selection: Selection) -> Iterator[SourceFrame]:
        """Yield the selected files as frames."""
        for index, path in enumerate(self.files):
            if selection.past_end(index):
                return
            if selection.keep(index):
                yield SourceFrame(index, synthetic_stamp_ns(index, self.fps),
                                  functools.partial(read_image, path),
                                  position=(float(index), 0.0, 0.0))


def nordland_source(path: Path, sequence: str | None = None, fps: float = 10.0) -> Source:
    """Nordland: a season folder of ``images-NNNNN.png`` (``path`` or ``path/sequence``)."""
    folder = resolve_sequence(path, sequence)
    subdirs = sorted(p.name for p in folder.iterdir() if p.is_dir())
    files = [p for p in folder.iterdir() if re.fullmatch(r'images-\d+\.(png|jpg)', p.name)]
    if not files:
        hint = f' (pass --sequence, one of: {", ".join(subdirs)})' if subdirs else ''
        raise FmapVprError(f'no Nordland frames images-NNNNN.png in {folder}{hint}')
    files.sort(key=lambda p: natural_key(p.name))
    return FrameAlignedFolder('nordland', folder, files=files, fps=fps,
                              custom={'fps': str(fps), 'sequence': folder.name})


def gardens_point_source(path: Path, sequence: str | None = None, fps: float = 1.0) -> Source:
    """Gardens Point Walking: ``ImageNNN.jpg`` in day_left, day_right or night_right."""
    folder = resolve_sequence(path, sequence)
    files = [p for p in folder.iterdir() if re.fullmatch(r'Image\d+\.(jpg|png)', p.name)]
    if not files:
        subdirs = sorted(p.name for p in folder.iterdir() if p.is_dir())
        hint = f' (pass --sequence, one of: {", ".join(subdirs)})' if subdirs else ''
        raise FmapVprError(f'no Gardens Point frames ImageNNN.jpg in {folder}{hint}')
    files.sort(key=lambda p: natural_key(p.name))
    return FrameAlignedFolder('gardens-point', folder, files=files, fps=fps,
                              custom={'fps': str(fps), 'sequence': folder.name})


_COLS = {'filename': ('filename', 'file', 'image', 'name'),
         'timestamp': ('timestamp', 'stamp', 'time', 't'),
         'lat': ('lat', 'latitude'), 'lon': ('lon', 'lng', 'longitude'),
         'alt': ('alt', 'altitude', 'height'), 'x': ('x',), 'y': ('y',), 'z': ('z',),
         'yaw': ('yaw',)}


@dataclass
class CsvFolder(Source):
    """Any sorted image folder with a CSV of per-image timestamp and lat/lon or x/y.

    ``yaws``: the optional ``yaw`` column (rad, in the positions' frame; NaN = empty cell),
    written as the poses' orientation.
    """

    files: list[Path] = field(default_factory=list)
    stamps_ns: list[int] = field(default_factory=list)
    positions: np.ndarray | None = None
    navsats: np.ndarray | None = None
    yaws: np.ndarray | None = None

    def __len__(self) -> int:
        """Return the number of images."""
        return len(self.files)

    @property
    def has_gps(self) -> bool:
        """Whether the CSV has lat/lon."""
        return self.navsats is not None

    @property
    def has_pose(self) -> bool:
        """Whether the CSV has positions (lat/lon or x/y)."""
        return self.positions is not None

    def frames(self, selection: Selection) -> Iterator[SourceFrame]:
        """Yield the selected images with their CSV row."""
        for index, path in enumerate(self.files):
            if selection.past_end(index):
                return
            if not selection.keep(index):
                continue
            pos = (None if self.positions is None else cast(  # (N, 3) rows
                'tuple[float, float, float]', tuple(float(v) for v in self.positions[index])))
            nav = (None if self.navsats is None else cast(
                'tuple[float, float, float]', tuple(float(v) for v in self.navsats[index])))
            yaw = None if self.yaws is None else float(self.yaws[index])
            orientation = (quaternion_from_rpy(0.0, 0.0, yaw)
                           if pos is not None and yaw is not None and math.isfinite(yaw)
                           else None)
            yield SourceFrame(index, self.stamps_ns[index], functools.partial(read_image, path),
                              position=pos, orientation=orientation, navsat=nav)


def folder_source(path: Path, csv_path: Path | None = None, fps: float = 10.0,
                  origin: tuple[float, float] | None = None, pattern: str | None = None
                  ) -> Source:
    """Any image folder (natural sort); with ``csv_path``, per-image stamps and positions.

    The CSV has a header naming its columns: optional ``filename`` (else rows follow the sorted
    images), optional ``timestamp`` (seconds), and ``lat,lon[,alt]`` or ``x,y[,z]`` (metres),
    optional ``yaw`` (radians, counter-clockwise from x, east for lat/lon; empty = unknown).
    """
    files = list_images(path, pattern)
    if csv_path is None:
        return FrameAlignedFolder('folder', path, files=files, fps=fps,
                                  custom={'fps': str(fps)})
    rows = _read_csv(csv_path)
    try:
        return _csv_source(path, files, rows, csv_path, fps, origin)
    except ValueError as exc:
        raise FmapVprError(f'{csv_path}: bad number ({exc})') from None


def _csv_source(path: Path, files: list[Path], rows: dict[str, list[str]], csv_path: Path,
                fps: float, origin: tuple[float, float] | None) -> Source:
    """Build the CsvFolder of :func:`folder_source` (may raise ValueError on bad numbers)."""
    if 'filename' in rows:
        by_name = {Path(n).name: i for i, n in enumerate(rows['filename'])}
        missing = [p.name for p in files if p.name not in by_name]
        if missing:
            raise FmapVprError(f'{csv_path} has no row for {len(missing)} images, e.g. '
                               f'{missing[0]}')
        order = [by_name[p.name] for p in files]
    else:
        if len(rows['_n']) != len(files):
            raise FmapVprError(f'{csv_path} has {len(rows["_n"])} rows but {path} has '
                               f'{len(files)} images (add a filename column to map them)')
        order = list(range(len(files)))
    stamps = ([int(round(float(rows['timestamp'][i]) * 1e9)) for i in order]
              if 'timestamp' in rows else
              [synthetic_stamp_ns(i, fps) for i in range(len(files))])
    if any(b <= a for a, b in zip(stamps, stamps[1:])):
        raise FmapVprError(f'timestamps in {csv_path} are not strictly increasing in image order')
    src = CsvFolder('folder', path, files=files, stamps_ns=stamps, custom={'csv': str(csv_path)})
    if 'lat' in rows and 'lon' in rows:
        lat = np.array([float(rows['lat'][i]) for i in order])
        lon = np.array([float(rows['lon'][i]) for i in order])
        alt = (np.array([float(rows['alt'][i] or 'nan') for i in order]) if 'alt' in rows
               else np.full(len(order), np.nan))
        org = origin if origin is not None else (float(lat[0]), float(lon[0]))
        src.navsats = np.stack([lat, lon, alt], axis=1)
        alt0 = float(np.nanmin(alt)) if np.isfinite(alt).any() else 0.0
        src.position_frame = PositionFrame.enu(org[0], org[1], alt0)
        src.positions = src.position_frame.from_latlon(lat, lon, alt)
        src.custom['origin'] = f'{org[0]:.8f},{org[1]:.8f},{alt0:.3f}'
    elif 'x' in rows and 'y' in rows:
        xyz = [[float(rows[c][i]) if c in rows else 0.0 for c in 'xyz'] for i in order]
        src.positions = np.array(xyz, dtype=np.float64)
        src.position_frame = PositionFrame.metric()
    elif 'timestamp' not in rows:
        raise FmapVprError(f'{csv_path} needs timestamp, lat,lon or x,y columns')
    else:
        src.positions = np.array([[float(i), 0.0, 0.0] for i in range(len(files))])
    if 'yaw' in rows:
        src.yaws = np.array([float(rows['yaw'][i] or 'nan') for i in order])
        bad = np.flatnonzero(~(np.abs(src.yaws) <= 2 * math.pi) & ~np.isnan(src.yaws))
        if bad.size:
            raise FmapVprError(f'{csv_path}: yaw {src.yaws[bad[0]]} of image '
                               f'{files[bad[0]].name} is outside [-2 pi, 2 pi] (radians)')
    return src


def _read_csv(path: Path) -> dict[str, list[str]]:
    """Columns of a CSV with a header, keyed by canonical name (see ``_COLS``)."""
    if not path.is_file():
        raise FmapVprError(f'CSV file {path} does not exist')
    with open(path, newline='', encoding='utf-8') as f:
        reader = csv.reader(f)
        try:
            header = [h.strip().lower() for h in next(reader)]
        except StopIteration:
            raise FmapVprError(f'{path} is empty') from None
        data = [row for row in reader if row and any(c.strip() for c in row)]
    cols: dict[str, list[str]] = {'_n': [''] * len(data)}
    for key, names in _COLS.items():
        for name in names:
            if name in header:
                j = header.index(name)
                try:
                    cols[key] = [row[j].strip() for row in data]
                except IndexError:
                    raise FmapVprError(f'{path}: a row has fewer columns than the header') \
                        from None
                break
    return cols
