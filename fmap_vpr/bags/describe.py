"""Describing the images of a bag: a reference database (or a query traverse) from a bag."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fmap_vpr.bags import messages as m
from fmap_vpr.bags.reader import bag_info, open_bag, position_track, read_bag_frames
from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.describe import (
    Describer,
    database_from_images,
    describe_stream,
    describe_stream_layers,
    describe_stream_local,
    local_layer_of,
    source_metadata,
    with_local_descriptors,
)
from fmap_vpr.errors import BagError, FmapVprError
from fmap_vpr.position_messages import source_of_type
from fmap_vpr.positions import MAX_POSITION_GAP_S, PositionFrame
from fmap_vpr.rig import rig_of_source


def describe_bag(extractor: Describer, bag: str | Path, image_topic: str | None = None,
                 position_topic: str | None = None, progress: bool = True,
                 max_position_gap: float = MAX_POSITION_GAP_S,
                 log: Callable[[str], object] | None = None,
                 into: PositionFrame | None = None,
                 layers: Sequence[str] | None = None) -> ReferenceDatabase:
    """Describe every image of ``bag`` (streamed, batch by batch) into a database.

    Each row has the image's header stamp, its index in the full source sequence (as the
    bag records it, else its index in the bag) and its position interpolated from the
    bag's pose/GPS track (see :func:`fmap_vpr.bags.reader.read_bag_frames`). The database
    keeps the track's :class:`~fmap_vpr.positions.PositionFrame` (origin, UTM zone), so
    GPS fixes of a query are later converted into the same frame. When the bag has
    positions, images without one (before the first or after the last sample, or in a gap
    longer than ``max_position_gap`` s) are left out and counted in ``extra``;
    ``log`` (a callable) is told how many. ``into`` (another database's frame) puts the
    positions in that frame, e.g. a query traverse scored against a database.
    With ``layers`` (the extractor's layer first) the database holds all of them. The bag,
    its topics and ``max_position_gap`` are recorded; the database records what the
    positions are of (:func:`fmap_vpr.rig.rig_of_source`) and the poses' yaws. The bag,
    its topics and ``max_position_gap`` are recorded as the database's ``source`` (its
    fingerprint, and what :func:`redescribe_database` reads).
    """
    info = bag_info(bag)
    with open_bag(bag) as reader:
        track = position_track(reader, position_topic, into)
    counts = [t['count'] for t in info['topics'].values() if t['type'] in m.IMAGE_TYPES]
    stamps: list[float] = []
    indices: list[int] = []
    positions: list[np.ndarray | None] = []
    yaws: list[float] = []
    has_track = len(track) > 0
    size: list[int] = []

    def images() -> Iterator[np.ndarray]:
        for frame in read_bag_frames(bag, image_topic, position_topic, max_position_gap,
                                     into):
            if has_track and frame.position is None:
                positions.append(None)
                continue
            stamps.append(frame.stamp)
            indices.append(frame.source_index)
            positions.append(frame.position)
            yaws.append(np.nan if frame.yaw is None else frame.yaw)
            if not size:
                size.extend(frame.image.shape[1::-1])
            yield frame.image

    total, desc = max(counts) if counts else None, f'describe {bag}'
    try:
        local = None
        if local_layer_of(extractor):
            by_layer = {}
            pooled, local = describe_stream_local(extractor, images(), total, desc, progress)
        elif layers:
            by_layer = describe_stream_layers(extractor, images(), layers, total, desc,
                                              progress)
            pooled = by_layer.pop(extractor.layer)
        else:
            by_layer, pooled = {}, describe_stream(extractor, images(), total, desc, progress)
    except FmapVprError as exc:
        if not stamps and not isinstance(exc, BagError):  # the bag's own reason says more
            raise FmapVprError(f'bag {bag} holds no image' + (
                f' with a position on {track.topic} (every image is outside the track or in '
                f'a gap longer than {max_position_gap:g} s)' if positions else '')) from None
        raise
    kept = [p for p in positions if p is not None]
    left_out = len(positions) - len(kept)
    if left_out and log is not None:
        log(f'{left_out} of {len(positions)} images have no position on {track.topic} '
            f'(outside the track or in a gap > {max_position_gap:g} s): left out')
    pos = np.asarray(kept, dtype=np.float64) if has_track else None
    frame = track.frame if has_track and track.frame is not None else PositionFrame.route()
    yaw = np.asarray(yaws, dtype=np.float64)
    rig = (rig_of_source(source_of_type(track.msgtype), track.tracked_frame)
           if has_track and frame.is_metric else None)
    extra = {'bag': str(bag), 'position_topic': track.topic,
             'images_without_position': left_out}
    source: dict[str, Any] = {
        'kind': 'bag', 'path': str(Path(bag).resolve()), 'topic': image_topic,
        'position_topic': position_topic, 'max_position_gap': max_position_gap}
    if into is not None:
        source['into'] = into.to_dict()
    db = ReferenceDatabase(pooled, source_metadata(extractor, source, *size),
                           np.asarray(stamps), np.asarray(indices), pos, position_frame=frame,
                           extra=extra, other_layers=by_layer,
                           yaws=yaw if rig is not None and np.isfinite(yaw).any() else None,
                           rig=rig)
    return with_local_descriptors(db, extractor, local)


def redescribe_database(db: ReferenceDatabase, extractor: Describer,
                        progress: bool = False) -> ReferenceDatabase:
    """Describe ``db``'s references again with ``extractor``, from the source it records.

    For a Filter Early, Match Late mask the references must be described by the network
    with the mask's maps zeroed. The source (image folder or bag, ``db.metadata['source']``)
    is read again; the result keeps ``db``'s stamps, indices, positions, frame and
    fingerprint, and is refused if the source no longer gives the same references.
    """
    source = db.metadata.get('source') or {}
    if source.get('kind') == 'images':
        new = database_from_images(extractor, source['path'], source.get('positions_path'),
                                   progress=progress)
    elif source.get('kind') == 'bag':
        into = source.get('into')
        new = describe_bag(extractor, source['path'], source.get('topic'),
                           source.get('position_topic'), progress=progress,
                           max_position_gap=source.get('max_position_gap', MAX_POSITION_GAP_S),
                           into=None if into is None else PositionFrame.from_dict(into))
    else:
        raise FmapVprError('the reference database records no source (image folder or bag) '
                           'to describe its references again: rebuild it with '
                           '`fmap-vpr build-db`, or build the Filter Early, Match Late '
                           'database with `fmap-vpr build-db --feml-mask MASK`')
    if new.fingerprint != db.fingerprint:
        raise FmapVprError(f'the source {source.get("path")} no longer holds the references '
                           f'of the database ({len(new)} images now, {len(db)} then, or '
                           'other names/stamps)')
    return ReferenceDatabase(new.descriptors, dict(new.metadata, fingerprint=db.fingerprint),
                             db.stamps, db.indices, db.positions, db.position_frame,
                             dict(db.extra), yaws=db.yaws, rig=db.rig)
