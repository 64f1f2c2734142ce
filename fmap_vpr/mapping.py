"""Building a reference database while the robot drives: keyframes and incremental writing.

ROS-free (the mapping node feeds it). :class:`KeyframeSelector` decides, frame by frame,
which frames become references: one every ``spacing`` metres of travelled path when frames
have positions, else one every ``period`` seconds or every ``every``-th frame.
:class:`MapBuilder` collects the described keyframes of one teach run (a *session*) and
writes the database atomically whenever asked; started on an existing database it continues
that session (frames no newer than its last keyframe are skipped, so a bag played again
from its start after a crash adds only what was lost) or appends a new one
(:func:`fmap_vpr.database.append_session`). The database equals what
:func:`fmap_vpr.bags.describe.describe_bag` makes of a bag holding the same keyframes.
:class:`MapFrameRule` says which frame the map's positions are in, :func:`map_local_layer`
which local descriptors (re-ranking) the map stores.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fmap_vpr.backbones import DEFAULT_BACKBONE, get_spec
from fmap_vpr.database import (
    ReferenceDatabase,
    append_session,
    check_local_layers,
    concatenate_yaws,
)
from fmap_vpr.errors import DatabaseMismatchError, FmapVprError
from fmap_vpr.position_messages import fix_of, pose_of
from fmap_vpr.positions import ROUTE_FRAME, PositionFrame
from fmap_vpr.rerank import DEFAULT_LOCAL_LAYER
from fmap_vpr.rig import ReferenceRig

#: Why a frame was not made a keyframe (the counters' names).
SKIP_REASONS = ('spacing', 'period', 'every', 'mapped_already')


@dataclass
class KeyframeRule:
    """When a frame becomes a keyframe.

    With positions: once ``spacing`` metres of path (frames of a ``route`` frame) were
    travelled since the last keyframe (0: every frame). Without: once ``period`` seconds
    passed since the last keyframe, or (``period`` 0) every ``every``-th frame.
    """

    spacing: float = 2.0
    period: float = 0.0
    every: int = 1

    def __post_init__(self) -> None:
        """Check the values."""
        if self.spacing < 0 or self.period < 0 or self.every < 1:
            raise FmapVprError(f'keyframe spacing and period must be >= 0 and every >= 1, got '
                               f'{self.spacing}, {self.period}, {self.every}')


@dataclass
class KeyframeSelector:
    """The keyframe decision over a stream of (stamp, position) frames.

    ``travelled`` is the path length since the last keyframe, ``distance`` the path length
    through the keyframes so far (the distance mapped); ``skipped`` counts frames left out
    by reason (:data:`SKIP_REASONS`).
    """

    rule: KeyframeRule
    last_stamp: float | None = None
    last_position: np.ndarray | None = None
    previous: np.ndarray | None = None
    travelled: float = 0.0
    frames_since: int = 0
    distance: float = 0.0
    skipped: dict[str, int] = field(default_factory=lambda: dict.fromkeys(SKIP_REASONS, 0))

    def resume(self, stamp: float, position: np.ndarray | None, distance: float) -> None:
        """Continue after a stored keyframe (stamp, position) with ``distance`` mapped."""
        self.last_stamp = float(stamp)
        self.last_position = self.previous = (None if position is None
                                              else np.asarray(position, dtype=np.float64))
        self.travelled, self.frames_since, self.distance = 0.0, 0, float(distance)

    def offer(self, stamp: float, position: np.ndarray | None) -> str:
        """Return '' if the frame is a keyframe, else why not (and count it)."""
        stamp = float(stamp)
        if self.last_stamp is not None and stamp <= self.last_stamp:
            return self._skip('mapped_already')
        self.frames_since += 1
        if position is not None:
            position = np.asarray(position, dtype=np.float64)
            if self.previous is not None:
                self.travelled += float(np.linalg.norm(position - self.previous))
            self.previous = position
            if self.last_stamp is not None and self.travelled < self.rule.spacing:
                return self._skip('spacing')
            if self.last_position is not None:
                self.distance += float(np.linalg.norm(position - self.last_position))
        elif self.last_stamp is not None:
            if self.rule.period > 0:
                if stamp - self.last_stamp < self.rule.period:
                    return self._skip('period')
            elif self.frames_since < self.rule.every:
                return self._skip('every')
        self.last_stamp, self.last_position = stamp, position
        self.travelled, self.frames_since = 0.0, 0
        return ''

    def _skip(self, reason: str) -> str:
        self.skipped[reason] += 1
        return reason


@dataclass(frozen=True)
class MapFrameRule:
    """Which frame a map's positions are in: the map's own, an origin given, the first position.

    ``source`` is the position source (``navsat``, a pose source, or ``none``);
    ``navsat_origin`` ``[lat, lon(, alt)]`` puts GPS fixes in ENU at that origin; ``path``
    names the map in the errors. The sessions of one map share one frame.
    """

    source: str
    navsat_origin: Sequence[float] | None = None
    path: str | os.PathLike[str] = ''

    def known(self, existing: ReferenceDatabase | None) -> PositionFrame | None:
        """Return the frame before the first position (None: none yet, or no positions).

        ``existing`` is the map continued (None: a new one). Raises FmapVprError when its
        frame or kind of position does not fit the source or the origin.
        """
        source, origin = self.source, self.navsat_origin
        if source == 'none':
            return None
        if source == 'navsat' and origin is not None:
            lat, lon, *alt = (float(v) for v in origin)
            frame = PositionFrame.enu(lat, lon, alt[0] if alt else 0.0)
            if existing is not None and existing.has_positions and \
                    not existing.position_frame.compatible(frame):
                raise FmapVprError(f'navsat_origin {origin} gives the {frame.describe()}, the '
                                   f'map {self.path} is in the '
                                   f'{existing.position_frame.describe()}: the sessions of '
                                   'one map share one frame')
            return frame
        if existing is None:
            return None
        if not existing.has_positions:
            raise FmapVprError(f'output_db {self.path} has no positions, position_source is '
                               f'{source}: the sessions of one map share one kind of position '
                               '(position_source none, or a new output_db)')
        frame = existing.position_frame
        if source == 'navsat' and not frame.is_geodetic:
            raise FmapVprError(f'position_source navsat: the map {self.path} is in the '
                               f'{frame.describe()}, GPS fixes cannot be placed in it')
        return frame

    def first(self, msg: Any) -> PositionFrame:
        """Return the frame a new map takes from its first position message (as build-db --bag).

        A fix: ENU at it (altitude 0 when unknown); a pose: the ``route`` frame for frame id
        ``route`` or none, else a metric frame of that id.
        """
        if self.source == 'navsat':
            lat, lon, alt = fix_of(msg)
            return PositionFrame.enu(lat, lon, alt if np.isfinite(alt) else 0.0)
        frame_id, _ = pose_of(msg)
        return (PositionFrame.route() if frame_id in (ROUTE_FRAME, '')
                else PositionFrame.metric(frame_id))


def map_local_layer(requested: str | None, backbone: str,
                    existing: ReferenceDatabase | None = None, without: str = '',
                    size: Callable[[], tuple[int, int]] | None = None) -> tuple[str, str]:
    """Return the local layer a new map stores ('' = none) and why ``auto`` chose none.

    The one rule of ``build-db --local`` and mapping_node's ``local`` parameter, each giving
    the inputs it has.

    Parameters
    ----------
    requested : str or None
        ``LAYER`` (name or alias of ``backbone``), ``auto`` or ``none`` (or '', None).
    backbone : str
        The backbone describing the map.
    existing : ReferenceDatabase, optional
        The map continued or appended to.
    without : str, optional
        What makes the new database one that nodes do not re-rank with (build-db's
        ``--layers``, ``--feml-mask``, ``--ray``), said in the reason.
    size : callable, optional
        Returns the number of places to describe and the values of each descriptor, when
        known beforehand (build-db): a map the nodes search with the approximate index
        (:func:`fmap_vpr.index.resolve_kind` with ``auto``) is not re-ranked.

    Returns
    -------
    layer : str
        ``auto``: the existing map's own local layer (every session stores what the first
        did); for a new map the default network's local layer
        (:data:`fmap_vpr.rerank.DEFAULT_LOCAL_LAYER`) unless ``without``, another
        ``backbone`` or ``size`` say the nodes would not re-rank with it. A layer given is
        resolved to its name; one the existing map does not store raises
        :class:`DatabaseMismatchError` (as :func:`append_session`).
    why : str
        A sentence when ``auto`` stores none for a new map, else ''.
    """
    why = ''
    if requested in (None, '', 'none'):
        layer = ''
    elif requested == 'auto':
        if existing is not None:
            return existing.local_layer, ''
        layer = ''
        if backbone != DEFAULT_BACKBONE:
            without = without or f'{backbone} (auto stores those of {DEFAULT_BACKBONE})'
        if without:
            why = f'no local descriptors stored with {without}'
        elif size is not None:
            from fmap_vpr.index import resolve_kind

            places, values = size()
            if resolve_kind('auto', places, values) != 'exact':
                why = (f'{places} images are a map for the approximate index, where nodes do '
                       'not re-rank: no local descriptors stored')
        layer = '' if why else DEFAULT_LOCAL_LAYER
    else:
        layer = get_spec(backbone).resolve_layer(requested)
    if existing is not None:
        check_local_layers(existing.local_layer, layer)
    return layer, why


def path_length(positions: np.ndarray | None) -> float:
    """Return the length of the polyline through ``positions`` (0 for none)."""
    if positions is None or len(positions) < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(positions, axis=0), axis=1).sum())


class MapBuilder:
    """The database being built: earlier sessions (if any) plus this run's keyframes.

    ``metadata`` is the extractor's (:meth:`~fmap_vpr.extractor.FeatureExtractor.metadata`)
    with the run's ``source``; ``frame`` the frame of this run's positions (None: no
    positions); ``rig`` what they are of (:class:`fmap_vpr.rig.ReferenceRig`). ``existing``
    is the database on disk: when ``session`` is its last session
    (or both are unnamed) this run continues it, else it appends ``session`` to it.
    ``local_layer``: each keyframe comes with its local descriptors of that layer
    (re-ranking; '' = none), as the existing database's sessions do. Thread safe: the
    worker adds, the executor saves.
    """

    def __init__(self, metadata: dict[str, Any], frame: PositionFrame | None, session: str = '',
                 existing: ReferenceDatabase | None = None,
                 rig: ReferenceRig | None = None, local_layer: str = '') -> None:
        """Check that ``existing`` can be continued or appended to; DatabaseMismatchError."""
        self.metadata = dict(metadata)
        self.session = session
        self.frame = frame
        self.rig = rig if frame is not None and frame.is_metric else None
        self.local_layer = local_layer
        self._yaws: list[float] = []
        self._lock = threading.Lock()
        self._rows: list[np.ndarray] = []
        self._locals: list[np.ndarray] = []
        self._stamps: list[float] = []
        self._indices: list[int] = []
        self._positions: list[np.ndarray] = []
        self._dirty = False
        self.base: ReferenceDatabase | None = None     # earlier sessions, kept as they are
        self.continued: ReferenceDatabase | None = None  # this session's stored part
        if existing is None:
            return
        existing.check_extractor(metadata)
        check_local_layers(existing.local_layer, local_layer)
        if (existing.positions is None) != (frame is None):
            raise DatabaseMismatchError(
                f'{"the existing database has no positions" if frame is not None else "this run has no positions"}'  # noqa: E501
                f', {"this run has" if frame is not None else "the existing database has"} '
                'them: the sessions of one database share one kind of position')
        if frame is not None and not existing.position_frame.compatible(frame):
            raise DatabaseMismatchError(
                f'this run\'s positions are in the {frame.describe()}, the existing '
                f'database\'s in the {existing.position_frame.describe()}: the sessions of '
                'one map must share one frame')
        sessions = np.asarray(existing.sessions)   # filled by the database (never None)
        last = str(sessions[-1]) if len(existing) else ''
        if session == last:
            rows = sessions == last
            if bool(rows.all()):
                self.continued = existing
            else:
                first = int(np.flatnonzero(rows)[0])
                self.base = _rows(existing, slice(0, first))
                self.continued = _rows(existing, slice(first, None))
        elif session in existing.session_names:
            raise DatabaseMismatchError(
                f'session {session!r} is in the database already but not its last '
                f'({", ".join(map(repr, existing.session_names))}): only the last session '
                'can be continued')
        else:
            self.base = existing
        if frame is not None:
            self.frame = existing.position_frame

    @property
    def last_keyframe(self) -> tuple[float, np.ndarray | None, int] | None:
        """Return (stamp, position, index) of this session's newest keyframe (None: none)."""
        with self._lock:
            if self._stamps:
                return (self._stamps[-1], self._positions[-1] if self._positions else None,
                        self._indices[-1])
        c = self.continued
        if c is None or not len(c):
            return None
        return (float(np.asarray(c.stamps)[-1]),
                None if c.positions is None else c.positions[-1],
                int(np.asarray(c.indices)[-1]))

    @property
    def stored_distance(self) -> float:
        """Return the path length through this session's stored keyframes."""
        return path_length(None if self.continued is None else self.continued.positions)

    def __len__(self) -> int:
        """Return the number of references of the whole database."""
        with self._lock:
            added = len(self._rows)
        return added + sum(len(d) for d in (self.base, self.continued) if d is not None)

    @property
    def added(self) -> int:
        """Return the keyframes added by this run."""
        with self._lock:
            return len(self._rows)

    @property
    def dirty(self) -> bool:
        """Return True when keyframes were added since the last save."""
        with self._lock:
            return self._dirty

    def add(self, pooled: np.ndarray, stamp: float, index: int,
            position: np.ndarray | None, yaw: float | None = None,
            local: np.ndarray | None = None) -> None:
        """Add one described keyframe (pooled (C, V)) with its yaw (None = unknown).

        ``local``: its local descriptors (H, W, C) of :attr:`local_layer` (None without).
        """
        pooled = np.asarray(pooled, dtype=np.float32)
        if (self.frame is None) != (position is None):
            raise FmapVprError('a keyframe of this run must have a position' if self.frame
                               is not None else 'this run has no positions')
        if bool(self.local_layer) != (local is not None):
            raise FmapVprError(f'a keyframe of this run must have local descriptors of '
                               f'{self.local_layer}' if self.local_layer else
                               'this run stores no local descriptors')
        with self._lock:
            self._rows.append(pooled)
            if local is not None:
                self._locals.append(np.asarray(local, dtype=np.float16))
            self._stamps.append(float(stamp))
            self._indices.append(int(index))
            if position is not None:
                self._positions.append(np.asarray(position, dtype=np.float64))
                self._yaws.append(np.nan if yaw is None else float(yaw))
            self._dirty = True

    def database(self) -> ReferenceDatabase | None:
        """Return the whole database now (None while it has no reference)."""
        with self._lock:
            rows, stamps, local = list(self._rows), list(self._stamps), list(self._locals)
            indices, positions = list(self._indices), list(self._positions)
            yaws = np.asarray(self._yaws, dtype=np.float64)
        run = None
        if rows:
            run = ReferenceDatabase(
                np.stack(rows), dict(self.metadata), np.asarray(stamps),
                np.asarray(indices, dtype=np.int64),
                np.stack(positions) if positions else None,
                position_frame=self.frame or PositionFrame.route(),
                sessions=np.full(len(rows), self.session),
                yaws=yaws if self.rig is not None and np.isfinite(yaws).any() else None,
                rig=self.rig)
            if local:
                run = run.with_local(np.stack(local), self.local_layer)
        if self.continued is not None:
            run = self.continued if run is None else _concatenate(self.continued, run)
        if self.base is None:
            return run
        if run is None:
            return self.base
        return append_session(self.base, run, self.session or 'session1')

    def save(self, path: str | os.PathLike[str]) -> ReferenceDatabase | None:
        """Write the database atomically to ``path`` if keyframes were added; return it."""
        with self._lock:
            if not self._dirty:
                return None
            self._dirty = False
        try:
            db = self.database()
            if db is not None:
                db.save(Path(path))
        except BaseException:
            with self._lock:
                self._dirty = True
            raise
        return db


def _rows(db: ReferenceDatabase, rows: slice) -> ReferenceDatabase:
    """Return rows of ``db`` as a database of their own (its metadata, fingerprint dropped)."""
    meta = {k: v for k, v in db.metadata.items() if k != 'fingerprint'}
    sources = (meta.get('source') or {}).get('sessions')
    sessions = np.asarray(db.sessions)
    if sources:
        names = dict.fromkeys(sessions[rows].tolist())
        kept = [s for s in sources if s.get('session') in names]
        meta['source'] = (kept[0] if len(kept) == 1 else {'kind': 'sessions',
                                                           'sessions': kept})
    return ReferenceDatabase(
        db.descriptors[rows], meta, np.asarray(db.stamps)[rows], np.asarray(db.indices)[rows],
        None if db.positions is None else db.positions[rows], db.position_frame,
        dict(db.extra), {k: v[rows] for k, v in db.other_layers.items()}, sessions[rows],
        None if db.yaws is None else db.yaws[rows], db.rig,
        None if db.local is None else db.local[rows])


def _concatenate(stored: ReferenceDatabase, run: ReferenceDatabase) -> ReferenceDatabase:
    """Return ``stored`` continued by ``run`` (one session; the stored metadata)."""
    meta = {k: v for k, v in stored.metadata.items() if k != 'fingerprint'}
    return ReferenceDatabase(
        np.concatenate([stored.descriptors, run.descriptors]), meta,
        np.concatenate([stored.stamps, run.stamps]),
        np.concatenate([stored.indices, run.indices]),
        None if stored.positions is None else np.concatenate([stored.positions,
                                                              run.positions]),
        stored.position_frame, dict(stored.extra), {},
        np.concatenate([stored.sessions, run.sessions]), concatenate_yaws(stored, run),
        stored.rig or run.rig,
        None if stored.local is None or run.local is None
        else np.concatenate([stored.local, run.local]))
