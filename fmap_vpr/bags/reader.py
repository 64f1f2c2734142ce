"""Read bags (rosbag2 MCAP or sqlite3, folder or single file; ROS 1 ``.bag``) with clear errors.

ROS 1 bags are read with rosbags' rosbag1 reader and every message is converted to ROS 2
CDR bytes on the way (:func:`iter_raw`), so everything downstream (decoding, the bag player,
the replay) handles both alike.

:func:`read_bag_frames` streams images as RGB arrays, each paired with its position
interpolated between the two bracketing samples of the position track (:class:`PositionTrack`:
``/ground_truth/pose`` or any pose topic first, else GPS converted into the bag's frame).
"""

from __future__ import annotations

import contextlib
import functools
import sqlite3
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np
import yaml
from mcap.reader import make_reader
from rosbags.interfaces import Connection
from rosbags.rosbag1 import Reader as Ros1Reader
from rosbags.rosbag2 import Reader

from fmap_vpr.bags import messages as m
from fmap_vpr.bags.metadata import recorded_frame_indices, recorded_position_frame
from fmap_vpr.errors import BagError, FmapVprError
from fmap_vpr.image_messages import BitDepth, image_message_to_rgb
from fmap_vpr.position_messages import (
    PositionMessageError,
    fix_of,
    pose_of,
    tracked_frame_of,
    yaw_of,
)
from fmap_vpr.positions import (
    MAX_POSITION_GAP_S,
    ROUTE_FRAME,
    PositionFrame,
    interpolate_track,
)

if TYPE_CHECKING:
    from typing_extensions import TypeIs

#: File suffix of ROS 1 bags.
ROS1_SUFFIX = '.bag'


@dataclass
class Frame:
    """One image of a bag with its ground truth.

    ``index`` counts the bag's images from 0; ``source_index`` is the frame's index in the
    full source sequence when the bag records it (else ``index``); ``stamp`` is the header
    stamp in seconds; ``image`` is RGB uint8 HxWx3; ``position`` is in the track's frame
    (metric x, y, z or, for frame-aligned sets, (frame index, 0, 0)), interpolated at the
    stamp; ``navsat`` is (lat, lon, alt) likewise. Either may be None (no bracketing samples
    within the gap). ``yaw`` is the pose track's yaw interpolated likewise (None: the track
    has none there).
    """

    stamp: float
    index: int
    image: np.ndarray
    position: np.ndarray | None
    navsat: tuple[float, float, float] | None
    source_index: int = -1
    yaw: float | None = None


def is_ros1(reader: Any) -> TypeIs[Ros1Reader]:
    """Whether ``reader`` reads a ROS 1 bag."""
    return isinstance(reader, Ros1Reader)


@contextlib.contextmanager
def open_bag(bag_path: str | Path) -> Iterator[Reader | Ros1Reader]:
    """Open a bag folder, ``.mcap``, ``.db3`` or ROS 1 ``.bag``; wrap every failure in BagError."""
    path = Path(bag_path)
    if not path.exists():
        raise BagError(f'bag {path} does not exist')
    if path.is_file() and path.suffix == ROS1_SUFFIX:
        reader_class: type = Ros1Reader
    else:
        reader_class = Reader
        if path.is_file() and (path.parent / 'metadata.yaml').is_file() and \
                path.suffix in ('.mcap', '.db3') and path.name in (
                    path.parent / 'metadata.yaml').read_text(errors='replace'):
            path = path.parent  # a bag's storage file: read it with its metadata (custom_data)
        if path.is_dir() and not (path / 'metadata.yaml').is_file():
            files = sorted([*path.glob('*.mcap'), *path.glob('*.db3')])
            if len(files) != 1:
                raise BagError(f'{path} is not a rosbag2 bag (no metadata.yaml) nor a ROS 1 '
                               f'{ROS1_SUFFIX} file')
            path = files[0]
    try:
        reader = reader_class(path)
        reader.open()
    except BagError:
        raise
    except Exception as exc:  # rosbags raises ReaderError, KeyError, struct errors, ...
        hint = ''
        if 'end magic' in str(exc) or 'metadata.yaml' in str(exc):
            hint = (' (a recording cut short? `fmap-vpr reindex '
                    f'{path.parent if path.is_file() else path}` recovers its complete '
                    'chunks)')
        raise BagError(f'cannot open bag {path}: {exc}{hint}') from exc
    try:
        yield reader
    finally:
        with contextlib.suppress(Exception):
            reader.close()


def iter_raw(reader: Reader | Ros1Reader,
             connections: list[Connection] | tuple[Connection, ...] = (),
             start: int | None = None, stop: int | None = None
             ) -> Iterator[tuple[Connection, int, bytes]]:
    """``reader.messages`` as ROS 2 CDR bytes, storage failures as BagError.

    Messages of a ROS 1 bag are converted to CDR (:func:`fmap_vpr.bags.messages.ros1_to_cdr`).
    """
    ros1 = is_ros1(reader)
    it = reader.messages(connections=connections, start=start, stop=stop)
    while True:
        try:
            conn, stamp, raw = next(it)
        except StopIteration:
            return
        except Exception as exc:
            raise BagError(f'bag {reader.path} is damaged or truncated: {exc}') from exc
        if ros1:
            try:
                raw = m.ros1_to_cdr(raw, conn.msgtype)
            except FmapVprError as exc:
                raise BagError(f'bag {reader.path}, topic {conn.topic}: {exc}') from None
        yield conn, stamp, raw


def bag_info(bag_path: str | Path) -> dict[str, Any]:
    """Summary of a bag: storage, duration, start/end, counts and topics with types and counts.

    ``start`` and ``end`` are seconds (bag receive times); ``custom`` is the bag's custom_data
    (our converters record ``fmap_vpr.kind``, ``fmap_vpr.position_frame``, options, ...).
    """
    path = Path(bag_path)
    with open_bag(path) as reader:
        storage = _storage_of(reader)
        count = reader.message_count
        topics = {name: {'type': info.msgtype, 'count': info.msgcount}
                  for name, info in reader.topics.items()}
        custom = custom_data(reader)
        start = reader.start_time / 1e9 if count else None
        end = (reader.end_time - 1) / 1e9 if count else None
        duration = (reader.end_time - 1 - reader.start_time) / 1e9 if count else 0.0
        return {'path': str(path), 'storage': storage, 'message_count': count,
                'duration': duration, 'start': start, 'end': end, 'topics': topics,
                'custom': custom}


def custom_data(reader: Reader | Ros1Reader) -> dict[str, str]:
    """Return the bag's ``custom_data`` (metadata.yaml, or a lone MCAP's rosbag2 record).

    ROS 1 bags have none.
    """
    if is_ros1(reader):
        return {}
    metadata = getattr(getattr(reader, 'storage', None), 'metadata', None)
    if metadata is not None and getattr(metadata, 'custom', None):
        return dict(metadata.custom)
    path = Path(str(reader.path))  # a Path, typed as rosbags' path protocol
    if path.is_file() and path.suffix == '.mcap':
        with contextlib.suppress(Exception), open(path, 'rb') as f:
            for record in make_reader(f).iter_metadata():
                if record.name == 'rosbag2':
                    meta = yaml.safe_load(record.metadata['serialized_metadata'])
                    return dict(meta.get('custom_data') or {})
    if path.is_file() and path.suffix == '.db3':
        with contextlib.suppress(Exception):
            with contextlib.closing(sqlite3.connect(f'file:{path}?mode=ro', uri=True)) as db:
                row = db.execute('SELECT metadata FROM metadata ORDER BY metadata_version DESC'
                                 ).fetchone()
            return dict(yaml.safe_load(row[0]).get('custom_data') or {})
    return {}


def _storage_of(reader: Reader | Ros1Reader) -> str:
    if is_ros1(reader):
        return 'rosbag1'
    names = {'McapReader': 'mcap', 'Sqlite3Reader': 'sqlite3'}
    storage = reader.storage
    inner = getattr(storage, 'storages', None)
    if inner:
        return names.get(type(inner[0]).__name__, type(inner[0]).__name__)
    return names.get(type(storage).__name__, type(storage).__name__)


def _pick(reader: Reader | Ros1Reader, wanted: str | None, types: tuple[str, ...],
          preferred: str, what: str) -> list[Connection]:
    """Select topic ``wanted`` (checked), else the preferred or first topic of ``types``."""
    conns = reader.connections
    if wanted is not None:
        chosen = [c for c in conns if c.topic == wanted]
        if not chosen:
            raise BagError(f'{what} topic {wanted} is not in the bag (topics: '
                           f'{", ".join(sorted({c.topic for c in conns}))})')
        bad = [c.msgtype for c in chosen if c.msgtype not in types]
        if bad:
            raise BagError(f'{what} topic {wanted} has type {bad[0]}, expected one of '
                           f'{", ".join(types)}')
        return chosen
    matching = [c for c in conns if c.msgtype in types]
    if not matching:
        return []
    topic = preferred if any(c.topic == preferred for c in matching) else \
        sorted(c.topic for c in matching)[0]
    return [c for c in matching if c.topic == topic]


@dataclass
class PositionTrack:
    """The position samples of one topic of a bag, in one frame, sorted by header stamp.

    ``positions`` (M, 3) are in ``frame``; ``latlon`` (M, 3) holds the fixes themselves for
    a GPS topic. ``skipped`` counts fixes without a fix or with NaN positions. ``yaws``
    (M,) are the poses' yaws (NaN = none, :func:`fmap_vpr.position_messages.yaw_of`; None
    for GPS); ``tracked_frame`` the frame the samples are of (Odometry's child frame, the
    fixes' frame id; '' = not named).
    """

    topic: str | None = None
    msgtype: str | None = None
    stamps_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    positions: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    frame: PositionFrame | None = None
    latlon: np.ndarray | None = None
    skipped: int = 0
    yaws: np.ndarray | None = None
    tracked_frame: str = ''

    def __len__(self) -> int:
        """Return the number of samples."""
        return int(self.stamps_ns.size)

    def at(self, stamps_ns: np.ndarray | int, max_gap_s: float = MAX_POSITION_GAP_S,
           values: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Interpolated ``values`` (default the positions) at stamps; see interpolate_track."""
        return interpolate_track(self.stamps_ns, self.positions if values is None else values,
                                 np.asarray(stamps_ns, dtype=np.float64), max_gap_s * 1e9)

    @functools.cached_property
    def _unit_yaws(self) -> np.ndarray | None:
        # cos/sin interpolate through the shorter arc; a NaN neighbour gives NaN
        if self.yaws is None or not np.isfinite(self.yaws).any():
            return None
        return np.column_stack([np.cos(self.yaws), np.sin(self.yaws)])

    def yaw_at(self, stamp_ns: int, max_gap_s: float = MAX_POSITION_GAP_S) -> float | None:
        """Return the yaw at a stamp (interpolated on the circle); None where unknown."""
        unit = self._unit_yaws
        if unit is None:
            return None
        got, ok = self.at(stamp_ns, max_gap_s, unit)
        c, s = got[0]
        if not ok[0] or not (np.isfinite(c) and np.isfinite(s)) or c * c + s * s < 1e-12:
            return None
        return float(np.arctan2(s, c))


def _load_track(reader: Reader | Ros1Reader, conns: list[Connection]) -> PositionTrack:
    """Every usable sample of ``conns`` (one topic), sorted; positions not yet framed."""
    track = PositionTrack(conns[0].topic, conns[0].msgtype) if conns else PositionTrack()
    stamps, values, frame_ids, yaws, tracked = [], [], [], [], set()
    for conn, _, raw in iter_raw(reader, conns):
        msg = m.deserialize(raw, conn.msgtype)
        try:
            if conn.msgtype == m.NAVSAT_FIX:
                values.append(fix_of(msg))
            else:
                frame_id, xyz = pose_of(msg)
                values.append(tuple(xyz))
                frame_ids.append(frame_id)
                yaws.append(yaw_of(msg))
        except PositionMessageError:
            track.skipped += 1
            continue
        tracked.add(tracked_frame_of(msg))
        stamps.append(m.stamp_ns_of(msg))
    if len(tracked - {''}) > 1:
        raise BagError(f'the samples on {track.topic} are of several frames '
                       f'{sorted(tracked - {""})}: positions of one database are of one frame')
    track.tracked_frame = next(iter(tracked - {''}), '')
    order = np.argsort(np.array(stamps, dtype=np.int64), kind='stable')
    track.stamps_ns = np.array(stamps, dtype=np.int64)[order]
    vals = np.array(values, dtype=np.float64).reshape(-1, 3)[order]
    if track.msgtype == m.NAVSAT_FIX:
        track.latlon = vals
    else:
        track.positions = vals
        track.yaws = np.array(yaws, dtype=np.float64)[order]
        pose_frames = sorted(set(frame_ids))
        if len(pose_frames) > 1:
            raise BagError(f'poses on {track.topic} come in several frames {pose_frames}: '
                           'positions of one database must share one frame')
        track.frame = (PositionFrame.route() if pose_frames in ([ROUTE_FRAME], [])
                       else PositionFrame.metric(pose_frames[0]))
    return track


def position_track(reader: Reader | Ros1Reader, position_topic: str | None = None,
                   into: PositionFrame | None = None) -> PositionTrack:
    """Load the bag's position track: ``position_topic``, else a pose topic, else GPS.

    Pose topics (PoseStamped, PoseWithCovarianceStamped, Odometry): ``/ground_truth/pose``
    first, else the first by name; their frame is the one the bag records when its frame id
    matches the poses', else a metric (or route) frame named by the poses' frame id. GPS:
    fixes without a fix are skipped, the rest converted into the bag's recorded geodetic
    frame, else ENU at its recorded origin, else ENU at the first fix.

    ``into`` (a database's frame) asks for positions in that frame: GPS fixes are converted
    into it, and a pose track in another frame gives way to the bag's GPS topic (else
    BagError: poses are never transformed).
    """
    if position_topic is not None:
        conns = _pick(reader, position_topic, m.POSITION_TYPES, '', 'position')
    else:
        conns = (_pick(reader, None, m.POSE_TYPES, m.POSE_TOPIC, 'position')
                 or _pick(reader, None, (m.NAVSAT_FIX,), m.GPS_TOPIC, 'GPS'))
    if not conns:
        return PositionTrack()
    track = _load_track(reader, conns)
    recorded = recorded_position_frame(custom_data(reader))
    if track.latlon is None:
        assert track.frame is not None  # _load_track frames poses
        if recorded is not None and recorded.frame_id == track.frame.frame_id:
            track.frame = recorded
        if into is None or into.compatible(track.frame):
            return track
        gps = _pick(reader, None, (m.NAVSAT_FIX,), m.GPS_TOPIC, 'GPS')
        if position_topic is None and gps and into.is_geodetic:
            return position_track(reader, gps[0].topic, into)
        instead = ('no GPS to use instead' if not gps else
                   'GPS, but that frame has no geodetic anchor')
        raise BagError(f'the poses on {track.topic} are in the {track.frame.describe()}, the '
                       f'database\'s positions in the {into.describe()}, and the bag has '
                       f'{instead}')
    if into is not None:
        if not into.is_geodetic:
            raise BagError(f'GPS fixes on {track.topic} cannot be placed in the '
                           f'{into.describe()}')
        track.frame = into
    elif recorded is not None and recorded.is_geodetic:
        track.frame = recorded
    elif len(track):
        lat, lon, alt = track.latlon[0]
        track.frame = PositionFrame.enu(lat, lon, alt if np.isfinite(alt) else 0.0)
    else:
        track.frame = PositionFrame.enu(0.0, 0.0)  # no fix at all: positions stay empty
    if len(track):
        track.positions = track.frame.from_latlon(*track.latlon.T)
    return track


def read_bag_frames(bag_path: str | Path, image_topic: str | None = None,
                    position_topic: str | None = None,
                    max_position_gap: float = MAX_POSITION_GAP_S,
                    into: PositionFrame | None = None) -> Iterator[Frame]:
    """Stream a bag's images as :class:`Frame` objects in bag order.

    ``image_topic`` defaults to ``/camera/image_raw``, else ``/camera/image_raw/compressed``,
    else the first Image/CompressedImage topic. Positions come from :func:`position_track`
    (``position_topic`` or the default choice) and GPS fixes from ``/gps/fix`` (or the first
    NavSatFix topic); both are interpolated at each image's header stamp between the two
    samples bracketing it, if those are at most ``max_position_gap`` seconds apart (never
    extrapolated). ``into`` asks for positions in that frame (see :func:`position_track`).
    Positions and fixes are read in a first pass (small); images are decoded one at a time.
    """
    with open_bag(bag_path) as reader:
        img_conns = _pick(reader, image_topic, m.IMAGE_TYPES, m.IMAGE_TOPIC, 'image')
        if not img_conns and image_topic is None:
            img_conns = _pick(reader, None, m.IMAGE_TYPES, m.COMPRESSED_TOPIC, 'image')
        if not img_conns:
            raise BagError(f'bag {bag_path} has no sensor_msgs/Image or CompressedImage topic')
        track = position_track(reader, position_topic, into)
        gps_conns = _pick(reader, None, (m.NAVSAT_FIX,), m.GPS_TOPIC, 'GPS')
        gps = (track if track.latlon is not None and gps_conns
               and track.topic == gps_conns[0].topic
               else _load_track(reader, gps_conns) if gps_conns else PositionTrack())
        count = reader.topics[img_conns[0].topic].msgcount
        sources = recorded_frame_indices(custom_data(reader), count)
        index = -1
        depth = BitDepth()  # 16-bit images: the bag's range
        for index, (conn, _, raw) in enumerate(iter_raw(reader, img_conns)):
            msg = m.deserialize(raw, conn.msgtype)
            stamp = m.stamp_ns_of(msg)
            position = navsat = yaw = None
            if len(track):
                got, ok = track.at(stamp, max_position_gap)
                position = got[0] if ok[0] else None
                yaw = track.yaw_at(stamp, max_position_gap)
            if len(gps):
                got, ok = gps.at(stamp, max_position_gap, gps.latlon)
                navsat = (cast('tuple[float, float, float]', tuple(float(v) for v in got[0]))
                          if ok[0] else None)  # lat, lon, alt
            source = int(sources[index]) if sources is not None else index
            yield Frame(stamp / 1e9, index, image_message_to_rgb(msg, depth), position, navsat,
                        source, yaw)
        if index < 0:
            raise BagError(f'bag {bag_path} has no images on {img_conns[0].topic}')
