"""Convert a dataset :class:`~fmap_vpr.bags.sources.Source` into a rosbag2 bag (streaming).

Topics: images on ``/camera/image_raw`` (``sensor_msgs/Image`` rgb8) or, compressed,
``/camera/image_raw/compressed`` (``sensor_msgs/CompressedImage``); ``/gps/fix``
(``sensor_msgs/NavSatFix``) when the dataset has GPS; ``/ground_truth/pose``
(``geometry_msgs/PoseStamped``) in frame ``route`` (x = frame index) or ``map`` (local metres).
Every message's bag time equals its header stamp. Memory stays constant: one image at a time.
The bag's ``custom_data`` records the position frame and the written frames' source indices
(:mod:`fmap_vpr.bags.metadata`).
"""

from __future__ import annotations

import heapq
import json
import math
import os
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from fmap_vpr.bags import messages as m
from fmap_vpr.bags.metadata import (
    FRAME_INDICES_KEY,
    POSITION_FRAME_KEY,
    encode_frame_indices,
)
from fmap_vpr.bags.sources import GpsFix, Selection, Source, SourceFrame
from fmap_vpr.bags.writer import BagWriter
from fmap_vpr.errors import FmapVprError
from fmap_vpr.images import resize_image

IMAGE_FORMATS = ('raw', 'jpeg', 'png')


@dataclass
class ConvertOptions:
    """How to write the bag (see ``fmap-vpr convert --help``)."""

    storage: str = 'mcap'
    image_format: str = 'raw'
    jpeg_quality: int = 90
    image_topic: str | None = None
    selection: Selection = field(default_factory=Selection)
    crop: tuple[int, int, int, int] | None = None
    resize: tuple[int, int] | None = None
    compress: bool = False
    overwrite: bool = False
    progress: bool = True
    #: An image file that cannot be read: 'fail' (no bag is written) or 'skip' (the frame,
    #: its pose and fix are left out; the bag's frame indices keep the others' numbers).
    on_bad_image: str = 'fail'


@dataclass
class ConvertStats:
    """What a conversion wrote."""

    path: Path
    frames: int = 0
    gps: int = 0
    poses: int = 0
    seconds: float = 0.0
    bytes: int = 0
    topics: dict[str, str] = field(default_factory=dict)
    indices: list[int] = field(default_factory=list)
    #: Frames left out by ``on_bad_image='skip'``: (frame index, reason).
    skipped: list[tuple[int, str]] = field(default_factory=list)

    @property
    def fps(self) -> float:
        """Frames converted per second of wall time."""
        return self.frames / self.seconds if self.seconds > 0 else math.inf


def parse_crop(text: str) -> tuple[int, int, int, int]:
    """Parse ``X,Y,W,H`` (pixels of the source image)."""
    try:
        x, y, w, h = (int(v) for v in text.split(','))
    except ValueError:
        raise FmapVprError(f'--crop expects X,Y,W,H in pixels, got {text!r}') from None
    if x < 0 or y < 0 or w <= 0 or h <= 0:
        raise FmapVprError(f'--crop {text!r}: need x, y >= 0 and w, h > 0')
    return x, y, w, h


def parse_resize(text: str) -> tuple[int, int]:
    """Parse ``WxH`` (output pixels)."""
    try:
        w, h = (int(v) for v in text.lower().split('x'))
    except ValueError:
        raise FmapVprError(f'--resize expects WIDTHxHEIGHT, got {text!r}') from None
    if w <= 0 or h <= 0:
        raise FmapVprError(f'--resize {text!r}: width and height must be positive')
    return w, h


def process_image(rgb: np.ndarray, crop: tuple[int, int, int, int] | None,
                  resize: tuple[int, int] | None) -> np.ndarray:
    """Crop (``x, y, w, h``) then resize (``w, h``; see :func:`fmap_vpr.images.resize_image`)."""
    if crop is not None:
        x, y, w, h = crop
        if x + w > rgb.shape[1] or y + h > rgb.shape[0]:
            raise FmapVprError(f'--crop {crop} exceeds the {rgb.shape[1]}x{rgb.shape[0]} image')
        rgb = rgb[y:y + h, x:x + w]
    if resize is not None and (rgb.shape[1], rgb.shape[0]) != tuple(resize):
        rgb = resize_image(rgb, resize[1], resize[0])
    return np.ascontiguousarray(rgb)


def _selected_count(n: int, sel: Selection) -> int:
    stop = n if sel.end is None else min(n, sel.end)
    return len(range(sel.start, stop, sel.skip))


def _span(source: Source, sel: Selection) -> tuple[int, int]:
    """First and last stamp of the selected frames (loaders are not called)."""
    stamps = [f.stamp_ns for f in source.frames(sel)]
    if not stamps:
        raise FmapVprError(f'no frames selected from {source.path}')
    return stamps[0], stamps[-1]


def _events(source: Source, sel: Selection) -> Iterator[tuple[int, int, SourceFrame | GpsFix]]:
    """Frames and separate GPS fixes merged in stamp order (frames first on ties)."""
    frames: Iterator[tuple[int, int, SourceFrame | GpsFix]] = (
        (f.stamp_ns, 0, f) for f in source.frames(sel))
    if not source.has_gps or type(source).gps_fixes is Source.gps_fixes:
        yield from frames
        return
    t0, t1 = _span(source, sel)
    fixes: Iterator[tuple[int, int, SourceFrame | GpsFix]] = (
        (g.stamp_ns, 1, g) for g in source.gps_fixes(t0, t1))
    yield from heapq.merge(frames, fixes, key=lambda e: (e[0], e[1]))


def convert(source: Source, out: str | os.PathLike[str], options: ConvertOptions | None = None
            ) -> ConvertStats:
    """Write ``source`` to the bag folder ``out``; returns counts, wall time and size."""
    opts = options or ConvertOptions()
    if opts.image_format not in IMAGE_FORMATS:
        raise FmapVprError(f'unknown image format {opts.image_format!r} '
                           f'(one of {", ".join(IMAGE_FORMATS)})')
    out = Path(out)
    compressed = opts.image_format != 'raw'
    image_topic = opts.image_topic or (m.COMPRESSED_TOPIC if compressed else m.IMAGE_TOPIC)
    image_type = m.COMPRESSED_IMAGE if compressed else m.IMAGE
    stats = ConvertStats(out)
    t_start = time.perf_counter()
    total = _selected_count(len(source), opts.selection)
    with BagWriter(out, storage=opts.storage, compress=opts.compress,
                   overwrite=opts.overwrite) as bag:
        stats.topics[image_topic] = image_type
        bag.add_topic(image_topic, image_type)
        if source.has_gps:
            stats.topics[m.GPS_TOPIC] = m.NAVSAT_FIX
            bag.add_topic(m.GPS_TOPIC, m.NAVSAT_FIX)
        if source.has_pose:
            stats.topics[m.POSE_TOPIC] = m.POSE_STAMPED
            bag.add_topic(m.POSE_TOPIC, m.POSE_STAMPED)
        custom = {'kind': source.kind, 'source': str(source.path),
                  'pose_frame': source.pose_frame, **source.custom,
                  'options': json.dumps({k: v for k, v in asdict(opts).items()
                                         if k not in ('overwrite', 'progress')})}
        for key, value in custom.items():
            bag.set_custom_data(f'fmap_vpr.{key}', str(value))
        bag.set_custom_data(POSITION_FRAME_KEY, source.position_frame.to_json())
        last = -1
        with tqdm(total=total, unit='frame', desc=f'convert {source.kind}',
                  disable=not opts.progress) as bar:
            for stamp, _, item in _events(source, opts.selection):
                if stamp <= last and isinstance(item, SourceFrame):
                    raise FmapVprError(f'frame {item.index} of {source.path}: timestamps are '
                                       'not increasing')
                last = max(last, stamp)
                if isinstance(item, GpsFix):
                    bag.write(m.GPS_TOPIC, stamp, m.navsat_msg(
                        item.lat, item.lon, item.alt, stamp, sigma=item.sigma))
                    stats.gps += 1
                    continue
                _write_frame(bag, item, image_topic, source, opts, stats)
                bar.update(1)
        if stats.frames == 0:
            raise FmapVprError(f'no frames selected from {source.path} '
                               f'({len(source)} in the sequence)')
        bag.set_custom_data(FRAME_INDICES_KEY, encode_frame_indices(stats.indices))
    stats.seconds = time.perf_counter() - t_start
    stats.bytes = sum(p.stat().st_size for p in out.iterdir() if p.is_file())
    return stats


def _write_frame(bag: BagWriter, frame: SourceFrame, image_topic: str, source: Source,
                 opts: ConvertOptions, stats: ConvertStats) -> None:
    stamp = frame.stamp_ns
    try:
        image = frame.load()
    except FmapVprError as exc:
        if opts.on_bad_image != 'skip':
            raise FmapVprError(f'frame {frame.index}: {exc} (--on-bad-image skip leaves such '
                               'frames out)') from None
        stats.skipped.append((frame.index, str(exc)))
        return
    rgb = process_image(image, opts.crop, opts.resize)
    if opts.image_format == 'raw':
        data = m.image_msg(rgb, stamp)
    else:
        data = m.compressed_image_msg(rgb, stamp, opts.image_format, opts.jpeg_quality)
    bag.write(image_topic, stamp, data)
    stats.frames += 1
    stats.indices.append(frame.index)
    if frame.navsat is not None:
        lat, lon, alt = frame.navsat
        bag.write(m.GPS_TOPIC, stamp, m.navsat_msg(lat, lon, alt, stamp))
        stats.gps += 1
    if frame.position is not None and source.has_pose:
        kwargs = {'orientation': frame.orientation} if frame.orientation is not None else {}
        bag.write(m.POSE_TOPIC, stamp, m.pose_msg(frame.position, stamp, source.pose_frame,
                                                  **kwargs))
        stats.poses += 1
