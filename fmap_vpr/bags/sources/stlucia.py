"""St Lucia Multiple Times of Day (QUT, 2009): a forward webcam video plus one GPS fix per frame.

Layout of one traverse (as distributed, e.g. ``190809_0845`` and ``180809_1545``)::

    190809_0845/
      webcam_video.avi   # 640x480 video (or a folder of extracted frames, --frames)
      fGPS.txt           # "lat,lon" per line, line i = video frame i; latitude written
                         # without its sign (St Lucia is at 27.5 deg S), restored here

The folder name ``DDMMYY_HHMM`` gives the recording's local start (AEST, UTC+10); stamps are
that time plus ``frame / fps`` (fps from the video, or ``--fps`` for frame folders).

Positions are in the exact ENU frame at ``origin`` (default: the UQ campus). ``fGPS.txt`` is
the per-frame (interpolated) GPS; ``gps_rate`` writes ``/gps/fix`` as a receiver would, a
fix every ``fps / gps_rate`` frames, at its own time, independent of the frame selection.
"""

from __future__ import annotations

import datetime as dt
import functools
import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from fmap_vpr.bags.sources.base import (
    SYNTHETIC_EPOCH_S,
    GpsFix,
    Selection,
    Source,
    SourceFrame,
)
from fmap_vpr.errors import FmapVprError
from fmap_vpr.images import list_images, read_image
from fmap_vpr.positions import PositionFrame

#: Fixed default local origin (lat, lon): the University of Queensland's St Lucia campus, so
#: traverses converted with the defaults share one ``map`` frame.
DEFAULT_ORIGIN = (-27.4975, 153.0137)
AEST = dt.timezone(dt.timedelta(hours=10))


def traverse_epoch_s(name: str) -> float | None:
    """Start time (Unix s) encoded by a traverse folder name ``DDMMYY_HHMM``, if it is one."""
    m = re.fullmatch(r'(\d\d)(\d\d)(\d\d)_(\d\d)(\d\d)', name)
    if not m:
        return None
    day, month, year, hour, minute = (int(g) for g in m.groups())
    try:
        return dt.datetime(2000 + year, month, day, hour, minute, tzinfo=AEST).timestamp()
    except ValueError:
        return None


def read_fgps(path: Path, lat_sign: str = 'auto') -> np.ndarray:
    """Parse ``fGPS.txt`` into an (N, 2) array of signed latitude, longitude."""
    rows = []
    with open(path, encoding='utf-8') as f:
        for n, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                lat, lon = (float(v) for v in re.split(r'[,\s]+', line.strip())[:2])
            except ValueError:
                raise FmapVprError(f'{path}:{n}: expected "lat,lon", got {line.strip()!r}') \
                    from None
            if not (abs(lat) <= 90 and abs(lon) <= 180):  # NaN fails both
                raise FmapVprError(f'{path}:{n}: latitude {lat} / longitude {lon} out of '
                                   'range (|lat| <= 90, |lon| <= 180)')
            rows.append((lat, lon))
    if not rows:
        raise FmapVprError(f'{path} is empty')
    latlon = np.array(rows, dtype=np.float64)
    if lat_sign == 'negate' or (lat_sign == 'auto' and (latlon[:, 0] > 0).all()):
        latlon[:, 0] = -np.abs(latlon[:, 0])
    elif lat_sign not in ('auto', 'keep', 'negate'):
        raise FmapVprError(f'--lat-sign must be auto, keep or negate, not {lat_sign!r}')
    return latlon


@dataclass
class StLuciaSource(Source):
    """One St Lucia traverse (see the module docstring)."""

    video: Path | None = None
    files: list[Path] = field(default_factory=list)
    count: int = 0
    fps: float = 15.0
    epoch_s: float = SYNTHETIC_EPOCH_S
    latlon: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    gps_rate: float = 0.0

    def __len__(self) -> int:
        """Return the number of frames (video frame count or files)."""
        return self.count

    @property
    def has_gps(self) -> bool:
        """St Lucia always has GPS."""
        return True

    def _stamp(self, index: int) -> int:
        return int(round(self.epoch_s * 1e9 + index * 1e9 / self.fps))

    @property
    def gps_every(self) -> int:
        """Frames between two ``/gps/fix`` messages of the receiver stream (0: per frame)."""
        return max(1, int(round(self.fps / self.gps_rate))) if self.gps_rate > 0 else 0

    def _frame(self, index: int, load: Callable[[], np.ndarray]) -> SourceFrame:
        if index >= len(self.latlon):
            return SourceFrame(index, self._stamp(index), load)
        lat, lon = self.latlon[index]
        east, north, up = self.position_frame.from_latlon(lat, lon)[0]
        navsat = None if self.gps_every else (float(lat), float(lon), float('nan'))
        return SourceFrame(index, self._stamp(index), load,
                           position=(float(east), float(north), float(up)), navsat=navsat)

    def gps_fixes(self, t0_ns: int, t1_ns: int) -> Iterator[GpsFix]:
        """With ``gps_rate``: every ``gps_every``-th line of fGPS.txt spanning [t0, t1].

        The last fix before ``t0`` and the first after ``t1`` are included, so every frame
        has a fix on each side.
        """
        every = self.gps_every
        if not every:
            return
        fixes = range(0, len(self.latlon), every)
        first = max((k for k in fixes if self._stamp(k) <= t0_ns), default=0)
        for k in fixes:
            if k < first:
                continue
            lat, lon = self.latlon[k]
            yield GpsFix(self._stamp(k), float(lat), float(lon), float('nan'))
            if self._stamp(k) >= t1_ns:
                return

    def frames(self, selection: Selection) -> Iterator[SourceFrame]:
        """Yield the selected frames; video frames are grabbed sequentially (cheap skips).

        A video frame's ``load()`` is only valid until the next frame is yielded.
        """
        if self.video is None:
            for index, path in enumerate(self.files):
                if selection.past_end(index):
                    return
                if selection.keep(index):
                    yield self._frame(index, functools.partial(read_image, path))
            return
        cap = cv2.VideoCapture(str(self.video))
        if not cap.isOpened():
            raise FmapVprError(f'OpenCV cannot open video {self.video}')
        try:
            index = 0
            while not selection.past_end(index) and cap.grab():
                if selection.keep(index):
                    yield self._frame(index, functools.partial(self._retrieve, cap, index))
                index += 1
        finally:
            cap.release()

    def _retrieve(self, cap: cv2.VideoCapture, index: int) -> np.ndarray:
        ok, bgr = cap.retrieve()
        if not ok or bgr is None:
            raise FmapVprError(f'cannot decode frame {index} of {self.video}')
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def st_lucia_source(path: Path, video: str = 'webcam_video.avi', frames: Path | None = None,
                    gps: str = 'fGPS.txt', fps: float | None = None,
                    origin: tuple[float, float] | None = None, lat_sign: str = 'auto',
                    gps_rate: float = 0.0) -> StLuciaSource:
    """Open a St Lucia traverse folder (video or extracted frames plus ``fGPS.txt``).

    ``gps_rate`` (Hz, 0 = a fix per frame as in fGPS.txt) writes ``/gps/fix`` as a
    receiver stream of that rate instead.
    """
    if gps_rate < 0:
        raise FmapVprError(f'--gps-rate must be >= 0, got {gps_rate}')
    if not path.is_dir():
        raise FmapVprError(f'St Lucia traverse folder {path} does not exist')
    gps_path = path / gps
    if not gps_path.is_file():
        raise FmapVprError(f'{gps_path} not found (expected one "lat,lon" line per frame)')
    latlon = read_fgps(gps_path, lat_sign)
    org = origin if origin is not None else DEFAULT_ORIGIN
    epoch = traverse_epoch_s(path.name)
    src = StLuciaSource('st-lucia', path,
                        position_frame=PositionFrame.enu(org[0], org[1], 0.0), latlon=latlon,
                        gps_rate=float(gps_rate),
                        epoch_s=epoch if epoch is not None else SYNTHETIC_EPOCH_S)
    if frames is not None:
        folder = frames if frames.is_absolute() else path / frames
        src.files = list_images(folder)
        src.count = len(src.files)
        src.fps = fps if fps is not None else 15.0
    else:
        video_path = path / video
        if not video_path.is_file():
            raise FmapVprError(f'{video_path} not found (or pass --frames DIR with extracted '
                               'frames)')
        cap = cv2.VideoCapture(str(video_path))
        if not cap.isOpened():
            raise FmapVprError(f'OpenCV cannot open video {video_path}')
        video_fps = cap.get(cv2.CAP_PROP_FPS)
        src.count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        cap.release()
        src.video = video_path
        src.fps = fps if fps is not None else (video_fps if video_fps > 0 else 15.0)
    if src.fps <= 0:
        raise FmapVprError(f'--fps must be positive, got {src.fps}')
    src.custom.update({'origin': f'{org[0]:.8f},{org[1]:.8f}', 'fps': f'{src.fps:g}',
                       'traverse': path.name})
    if src.gps_every:
        src.custom['gps_rate'] = f'{src.fps / src.gps_every:g}'
    return src
