"""Reference database: pooled descriptors of ALL maps of a layer for every reference image.

Each map holds V values: the paper's 5 (``pool5``) or those of the pooling recorded in the
metadata (:attr:`ReferenceDatabase.pooling`; a database without one is ``pool5``).

Stored as one ``.npz`` file (written atomically) so that any mask can be applied later. A
database may hold several layers of the same network (``build-db --layers``): the first is
its layer, the others (:attr:`ReferenceDatabase.other_layers`) let a calibration choose the
layer (:mod:`fmap_vpr.autotune`) and :meth:`ReferenceDatabase.for_layer` switch to it.

A database's :attr:`~ReferenceDatabase.fingerprint` names its reference traverse (stamps,
indices, positions and the descriptors it was first built with); views of other layers and
re-descriptions of the same references keep it, so a mask records the database it was
calibrated against and a recognition node refuses masks made for another one.
"""

from __future__ import annotations

import hashlib
import json
import os
import zipfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from fmap_vpr.errors import DatabaseMismatchError, FmapVprError
from fmap_vpr.fileio import atomic_path
from fmap_vpr.index import FileRows, is_file_backed
from fmap_vpr.pooling import Pooling
from fmap_vpr.positions import ROUTE_FRAME, PositionFrame
from fmap_vpr.rig import ReferenceRig

#: Version 1 throughout: the position frame is one more metadata key, and a database
#: without it (written before frames were recorded) loads with :meth:`PositionFrame.legacy`.
FORMAT_VERSION = 1
#: Array name prefix of the additional layers in the .npz file.
OTHER_LAYER_PREFIX = 'descriptors@'
#: How :meth:`ReferenceDatabase.save` may store the descriptors.
DESCRIPTOR_DTYPES = ('float32', 'float16')
#: Array name of the local descriptors (re-ranking) in the .npz file; their layer and shape
#: are the metadata's ``local`` entry.
LOCAL_ARRAY = 'local_descriptors'


@dataclass
class ReferenceDatabase:
    """Per reference image: pooled descriptors (N, C, V), stamp, index and position.

    ``positions`` are in ``position_frame`` (route indices, ENU at an origin, UTM, or a
    metric frame of the user's); ``indices`` are the frames' indices in their full source
    sequence (the bag's order when the bag does not record them). ``sessions`` names the
    teach run of each reference ('' for a database of one unnamed run); the rows of one
    session are contiguous (:func:`append_session`). ``yaws`` are the references' recorded
    yaws in the frame (rad, NaN = unknown; None = none recorded) and ``rig`` what the
    positions are of (None: a database written before it was recorded). ``local``: the
    references' local descriptors (N, H, W, C) float16 of the layer ``metadata['local']``
    names, for re-ranking (:mod:`fmap_vpr.rerank`; None: not stored).
    """

    descriptors: np.ndarray
    metadata: dict[str, Any]
    stamps: np.ndarray | None = None
    indices: np.ndarray | None = None
    positions: np.ndarray | None = None
    position_frame: PositionFrame = field(default_factory=PositionFrame.route)
    extra: dict[str, Any] = field(default_factory=dict)
    other_layers: dict[str, np.ndarray] = field(default_factory=dict)
    sessions: np.ndarray | None = None
    yaws: np.ndarray | None = None
    rig: ReferenceRig | None = None
    local: np.ndarray | None = None

    def __post_init__(self) -> None:
        """Check shapes and fill defaults.

        Memory-mapped descriptors (:meth:`load` with ``mmap``) are kept as they are, float32
        or float16, and their values were checked by :meth:`load`.
        """
        self.descriptors = _descriptor_array(self.descriptors)
        pooled = Pooling.parse(self.metadata.get('pooling')).values
        if self.descriptors.ndim != 3 or self.descriptors.shape[2] != pooled:
            raise FmapVprError(
                f'descriptors must be (N, C, {pooled}) ({self.pooling} pooling), got '
                f'{self.descriptors.shape}')
        if not is_file_backed(self.descriptors) and not np.isfinite(self.descriptors).all():
            rows = np.flatnonzero(~np.isfinite(self.descriptors).all(axis=(1, 2)))
            raise FmapVprError(f'{rows.size} reference descriptors hold NaN/inf values '
                               f'(first: row {rows[0]}): a broken network, weights or image')
        n = len(self)
        self.stamps = (np.zeros(n) if self.stamps is None
                       else np.asarray(self.stamps, dtype=np.float64))
        self.indices = (np.arange(n) if self.indices is None
                        else np.asarray(self.indices, dtype=np.int64))
        if self.positions is not None:
            self.positions = np.asarray(self.positions, dtype=np.float64)
            if self.positions.shape[1] == 2:
                self.positions = np.column_stack([self.positions, np.zeros(n)])
            if self.positions.shape != (n, 3):
                raise FmapVprError(f'positions must be (N, 3), got {self.positions.shape}')
            if not np.isfinite(self.positions).all():
                rows = np.flatnonzero(~np.isfinite(self.positions).all(axis=1))
                raise FmapVprError(f'{rows.size} reference positions are NaN/inf (first: row '
                                   f'{rows[0]}): give every reference a position, or none')
        if self.yaws is not None:
            self.yaws = np.asarray(self.yaws, dtype=np.float64).reshape(-1)
            if self.positions is None or self.yaws.shape != (n,):
                raise FmapVprError(f'yaws need positions and one entry per reference ({n}), '
                                   f'got {self.yaws.shape}')
        for layer, values in list(self.other_layers.items()):
            values = _descriptor_array(values)
            if values.ndim != 3 or values.shape[0] != n or values.shape[2] != self.values:
                raise FmapVprError(f'layer {layer}: descriptors must be ({n}, C, '
                                   f'{self.values}), got {values.shape}')
            if not is_file_backed(values) and not np.isfinite(values).all():
                raise FmapVprError(f'layer {layer}: reference descriptors hold NaN/inf values')
            self.other_layers[layer] = values
        self._check_local(n)
        if self.stamps.shape != (n,) or self.indices.shape != (n,):
            raise FmapVprError('stamps and indices must have one entry per reference')
        self.sessions = (np.full(n, '', dtype='<U1') if self.sessions is None
                         else np.asarray(self.sessions, dtype=str))
        if self.sessions.shape != (n,):
            raise FmapVprError(f'sessions must have one entry per reference ({n}), got '
                               f'{self.sessions.shape}')

    def _check_local(self, n: int) -> None:
        """Check the local descriptors against the shape and layer the metadata records."""
        record = self.metadata.get('local')
        if self.local is None:  # e.g. a view re-described without them: nothing recorded
            self.metadata.pop('local', None)
            return
        if not record or not record.get('layer'):
            raise FmapVprError('local descriptors need their layer: metadata["local"] = '
                               '{"layer": ..., "shape": [H, W, C]}')
        self.local = np.ascontiguousarray(self.local, dtype=np.float16)
        shape = tuple(int(v) for v in record.get('shape') or self.local.shape[1:])
        if self.local.ndim != 4 or self.local.shape != (n, *shape):
            raise FmapVprError(f'local descriptors of {record["layer"]} must be ({n}, '
                               f'{", ".join(map(str, shape))}) (N, H, W, C), got '
                               f'{self.local.shape}')
        if not np.isfinite(self.local).all():
            raise FmapVprError(f'local descriptors of {record["layer"]} hold NaN/inf values')
        self.metadata['local'] = {'layer': str(record['layer']), 'shape': list(shape),
                                  'dtype': 'float16'}

    @property
    def local_layer(self) -> str:
        """Return the layer of the stored local descriptors ('' when none are stored)."""
        return '' if self.local is None else str(self.metadata['local']['layer'])

    def with_local(self, local: np.ndarray, layer: str) -> ReferenceDatabase:
        """Return this database with local descriptors (N, H, W, C) of ``layer`` added."""
        local = np.asarray(local)
        meta = dict(self.metadata, fingerprint=self.fingerprint,
                    local={'layer': layer, 'shape': list(local.shape[1:])})
        return replace(self, metadata=meta, local=local)

    def check_local(self, layer: str | None) -> None:
        """Raise :class:`DatabaseMismatchError` unless local descriptors of ``layer`` are stored.

        ``layer`` is the canonical layer the query extractor gives as its second output.
        """
        if self.local is None:
            raise DatabaseMismatchError(
                'the reference database stores no local descriptors for re-ranking: rebuild '
                'it with `fmap-vpr build-db --local LAYER` (or switch re-ranking off)')
        if layer is not None and layer != self.local_layer:
            raise DatabaseMismatchError(
                f'the reference database stores local descriptors of {self.local_layer}, the '
                f'extractor gives {layer}: use the same local layer or rebuild the database')

    def __len__(self) -> int:
        """Return the number of references."""
        return int(self.descriptors.shape[0])

    @property
    def num_maps(self) -> int:
        """Return the number of feature maps C of the layer."""
        return int(self.descriptors.shape[1])

    @property
    def values(self) -> int:
        """Return V, the pooled values per map."""
        return int(self.descriptors.shape[2])

    @property
    def pooling(self) -> str:
        """Return the name of the pooling the descriptors were made with (``pool5``: paper)."""
        return Pooling.parse(self.metadata.get('pooling')).name

    @property
    def session_names(self) -> list[str]:
        """Return the sessions (teach runs) in the order of their rows."""
        assert self.sessions is not None  # filled by __post_init__
        return list(dict.fromkeys(self.sessions.tolist()))

    def session_ids(self) -> np.ndarray:
        """Return each reference's session as an integer (its place in session_names)."""
        names = {name: k for k, name in enumerate(self.session_names)}
        assert self.sessions is not None  # filled by __post_init__
        return np.array([names[s] for s in self.sessions.tolist()], dtype=np.int64)

    @property
    def backbone(self) -> str:
        """Return the backbone name the database was built with."""
        return str(self.metadata.get('backbone', ''))

    @property
    def layer(self) -> str:
        """Return the layer name the database was built with."""
        return str(self.metadata.get('layer', ''))

    @property
    def frame_id(self) -> str:
        """Return the ROS frame id of the positions (``route`` without positions)."""
        return self.position_frame.frame_id

    @property
    def layers(self) -> list[str]:
        """Return the layers the database holds, its own first."""
        return [self.layer, *self.other_layers]

    def for_layer(self, layer: str) -> ReferenceDatabase:
        """Return this database as seen by ``layer`` (one of :attr:`layers`), sharing arrays.

        The result's layer is ``layer`` and its other layers are the remaining ones.
        """
        if layer == self.layer:
            return self
        if layer not in self.other_layers:
            raise DatabaseMismatchError(f'the reference database holds layers '
                                        f'{", ".join(self.layers)}, not {layer!r}: build it '
                                        'with `fmap-vpr build-db --layers ...`')
        others = {self.layer: self.descriptors,
                  **{k: v for k, v in self.other_layers.items() if k != layer}}
        meta = dict(self.metadata, layer=layer, fingerprint=self.fingerprint,
                    num_maps=int(self.other_layers[layer].shape[1]))
        return ReferenceDatabase(self.other_layers[layer], meta, self.stamps, self.indices,
                                 self.positions, self.position_frame, dict(self.extra), others,
                                 self.sessions, self.yaws, self.rig, self.local)

    @property
    def fingerprint(self) -> str:
        """Return the fingerprint of the references (16 hex digits; kept in the metadata).

        It names the reference traverse, not the network: the stamps, indices, positions
        and frame, and the source's identity (``metadata['source']``: a bag's topic, an image
        folder's file names; its path is left out so a copied bag keeps it). Without a
        recorded source the descriptors stand in for it. Computed once, then kept in
        :attr:`metadata`, so :meth:`for_layer` views share it, and a database re-described
        from the same source (e.g. by the network of a Filter Early, Match Late mask) gets
        the same one.
        """
        value = self.metadata.get('fingerprint')
        if not value:
            digest = hashlib.sha256()
            source = {k: v for k, v in (self.metadata.get('source') or {}).items()
                      if not k.endswith('path')}
            arrays = [self.stamps, self.indices, self.positions]
            assert self.sessions is not None  # filled by __post_init__
            if (self.sessions != '').any():  # one unnamed session keeps the fingerprint it had
                arrays.append(self.sessions)
            if not source:
                arrays.append(self.descriptors)
            for array in arrays:
                if array is not None:
                    digest.update(str(array.shape).encode())
                    digest.update(np.ascontiguousarray(array).tobytes())
            digest.update(json.dumps([self.position_frame.to_dict(), source], sort_keys=True,
                                     default=str).encode())
            value = self.metadata['fingerprint'] = digest.hexdigest()[:16]
        return str(value)

    @property
    def source_image(self) -> dict[str, Any] | None:
        """Return the source images' ``{'size': [width, height], 'crop': [top, bottom]}``.

        Recorded by ``build-db`` (the first reference image's size; the crop the extractor
        cut before resizing); None for a database written before it was recorded.
        """
        value = self.metadata.get('source_image')
        return dict(value) if isinstance(value, dict) and value.get('size') else None

    def image_size_mismatch(self, width: int, height: int) -> str:
        """Return why a ``width`` x ``height`` query is not like the references ('' if it is).

        Matching still works (every image is cropped and resized to the network's input
        alike) but a query of another aspect is stretched otherwise, and one of another size
        sees the scene at another scale: both lower the similarities.
        """
        source = self.source_image
        if source is None:
            return ''
        ref_w, ref_h = (int(v) for v in source['size'])
        if (ref_w, ref_h) == (int(width), int(height)):
            return ''
        aspect, ref_aspect = width / height, ref_w / ref_h
        what = ('another aspect' if abs(aspect / ref_aspect - 1) > 0.01
                else 'the same aspect at another size')
        return (f'query images are {width}x{height} (aspect {aspect:.2f}), the references '
                f'{ref_w}x{ref_h} (aspect {ref_aspect:.2f}, crop {source.get("crop")}): '
                f'{what}; matching goes on as offline would, with both resized to the '
                f'network\'s input, but similarities may be lower')

    @property
    def has_positions(self) -> bool:
        """Return True when every reference has a known position."""
        return self.positions is not None and bool(np.isfinite(self.positions).all())

    @property
    def memory_mapped(self) -> bool:
        """Return True when the descriptors are read from the file as needed (``mmap``)."""
        return is_file_backed(self.descriptors)

    def save(self, path: str | os.PathLike[str], descriptor_dtype: str = 'float32') -> Path:
        """Write the database atomically to ``path`` (.npz, uncompressed).

        ``descriptor_dtype`` ``float16`` halves the file (a million places of 672 x 5 values:
        6.7 GB instead of 13.4): the values are rounded to about 3 decimal digits, and the
        database loads as float32 again (or memory-mapped as float16, :meth:`load`).
        """
        path = Path(path)
        if descriptor_dtype not in DESCRIPTOR_DTYPES:
            raise FmapVprError(f'descriptor_dtype must be one of {", ".join(DESCRIPTOR_DTYPES)}'
                               f', got {descriptor_dtype!r}')
        _ = self.fingerprint  # computed into the metadata before it is written
        assert self.stamps is not None and self.indices is not None  # by __post_init__
        assert self.sessions is not None
        arrays: dict[str, np.ndarray] = {
            'descriptors': _stored(self.descriptors, descriptor_dtype, 'descriptors'),
            'stamps': self.stamps,
            'indices': self.indices,
            'metadata': np.array(json.dumps({
                'format_version': FORMAT_VERSION, 'frame_id': self.frame_id,
                'position_frame': self.position_frame.to_dict(),
                **({'rig': self.rig.to_dict()} if self.rig is not None else {}),
                'extra': self.extra, **self.metadata})),
        }
        if self.positions is not None:
            arrays['positions'] = self.positions
        if self.yaws is not None:
            arrays['yaws'] = self.yaws
        if (self.sessions != '').any():
            arrays['sessions'] = self.sessions
        for layer, values in self.other_layers.items():
            arrays[f'{OTHER_LAYER_PREFIX}{layer}'] = _stored(values, descriptor_dtype, layer)
        if self.local is not None:  # unit vectors: float16 always holds them
            arrays[LOCAL_ARRAY] = np.asarray(self.local, dtype=np.float16)
        with atomic_path(path, suffix='.npz') as tmp, open(tmp, 'wb') as f:
            # numpy's stub matches **arrays against allow_pickle too (no key is that)
            np.savez(f, **arrays)  # type: ignore[arg-type]
        return path

    @classmethod
    def load(cls, path: str | os.PathLike[str], backbone: str | None = None,
             layer: str | None = None, mmap: bool = False) -> ReferenceDatabase:
        """Read a database; if ``backbone``/``layer`` are given, check they match.

        With ``mmap`` the descriptors (of every layer) are read-only memory maps of the file
        (float32, or float16 as saved): a map larger than the memory loads, and only the rows
        used are read (:attr:`memory_mapped`). Their values are checked once, block by block.
        A compressed file (not written by :meth:`save`) is read whole.
        """
        path = Path(path)
        if not path.is_file():
            raise FmapVprError(f'reference database {path} does not exist')
        try:
            with np.load(path, allow_pickle=False) as z:
                def array(name: str) -> np.ndarray:
                    mapped = _npz_memmap(path, name) if mmap else None
                    return z[name] if mapped is None else mapped

                meta = json.loads(str(z['metadata']))
                others = {name[len(OTHER_LAYER_PREFIX):]: array(name) for name in z.files
                          if name.startswith(OTHER_LAYER_PREFIX)}
                # what checks the arrays: V of the descriptors, layer and shape of the local ones
                checked = {k: meta[k] for k in ('pooling', 'local') if k in meta}
                # read whole (re-ranking is for maps that fit the memory, docs/large_maps.md)
                local = z[LOCAL_ARRAY] if LOCAL_ARRAY in z.files else None
                db = cls(array('descriptors'), checked, z['stamps'], z['indices'],
                         z['positions'] if 'positions' in z.files else None,
                         other_layers=others,
                         sessions=z['sessions'] if 'sessions' in z.files else None,
                         yaws=z['yaws'] if 'yaws' in z.files else None, local=local)
            for name, values in [('descriptors', db.descriptors), *others.items()]:
                _check_mapped(values, name)
        except (OSError, KeyError, ValueError, zipfile.BadZipFile) as exc:
            raise FmapVprError(f'{path} is not a reference database: {exc}') from None
        frame_id = meta.pop('frame_id', ROUTE_FRAME)
        frame = meta.pop('position_frame', None)
        rig = meta.pop('rig', None)
        db.extra = meta.pop('extra', {})
        if meta.get('format_version') != FORMAT_VERSION:
            raise FmapVprError(f'{path}: unsupported database format '
                               f'{meta.get("format_version")!r}')
        if isinstance(frame, dict):
            db.position_frame = PositionFrame.from_dict(frame)
        else:  # written before frames were recorded: what the old code assumed
            db.position_frame = PositionFrame.legacy(
                frame_id, meta.get('origin') or db.extra.get('origin'))
        if db.local is not None:
            meta['local'] = db.metadata['local']  # as checked
        db.metadata = meta
        db.rig = ReferenceRig.from_dict(rig) if isinstance(rig, dict) else None
        db.check(backbone, layer)
        return db

    def check(self, backbone: str | None = None, layer: str | None = None,
              num_maps: int | None = None) -> None:
        """Raise :class:`DatabaseMismatchError` if the DB was built otherwise."""
        for what, want, have in (('backbone', backbone, self.backbone),
                                 ('layer', layer, self.layer)):
            if want is not None and want != have:
                raise DatabaseMismatchError(
                    f'reference database was built with {what} {have!r}, not {want!r}')
        if num_maps is not None and num_maps != self.num_maps:
            raise DatabaseMismatchError(
                f'reference database has {self.num_maps} maps per image, not {num_maps}')

    def check_extractor(self, metadata: dict[str, Any]) -> None:
        """Raise :class:`DatabaseMismatchError` unless ``metadata`` describes as this DB did.

        ``metadata`` is :meth:`fmap_vpr.extractor.FeatureExtractor.metadata`: backbone, layer,
        map count, input size, crop, resize method, normalisation, pooling (the quadrants'
        overlap and :attr:`pooling`) and the weights' hash must all be those the database
        was built with, or its descriptors and the queries' would not be comparable.
        """
        self.check(metadata.get('backbone'), metadata.get('layer'), metadata.get('num_maps'))
        problems = []
        for key in ('input_size', 'crop', 'resize', 'normalisation', 'overlap'):
            have, want = self.metadata.get(key), metadata.get(key)
            if have is not None and want is not None and have != want:
                problems.append(f'{key} {have!r} (this extractor: {want!r})')
        want_pooling = Pooling.parse(metadata.get('pooling')).name
        if self.pooling != want_pooling:
            problems.append(f'pooling {self.pooling} (this extractor: {want_pooling})')
        if self.metadata.get('zeroed') != metadata.get('zeroed'):  # Filter Early, Match Late
            problems.append(f'zeroed maps {self.metadata.get("zeroed")} (this extractor: '
                            f'{metadata.get("zeroed")})')
        have = (self.metadata.get('weights') or {}).get('sha256')
        want = (metadata.get('weights') or {}).get('sha256')
        if have and want and have != want:
            problems.append(f'weights sha256 {have} (loaded weights: {want})')
        if problems:
            raise DatabaseMismatchError(
                'the reference database was built with ' + '; '.join(problems)
                + ': rebuild it with `fmap-vpr build-db` (or load the matching weights)')


def _descriptor_array(values: np.ndarray) -> np.ndarray:
    """Return ``values`` as float32 in memory; a memory-mapped float32/16 array as it is."""
    if is_file_backed(values) and values.dtype in (np.float32, np.float16):
        return values
    return np.ascontiguousarray(values, dtype=np.float32)


def _largest(values: np.ndarray) -> float:
    return float(np.abs(values).max(initial=0.0))


def fits_float16(db: ReferenceDatabase) -> bool:
    """Return True when every descriptor value of ``db`` (all layers) fits float16."""
    limit = float(np.finfo(np.float16).max)
    return all(_largest(v) <= limit for v in (db.descriptors, *db.other_layers.values()))


def stored_descriptor_dtype(path: str | os.PathLike[str]) -> str:
    """Return the dtype the database file ``path`` stores its descriptors in (header only)."""
    mapped = _npz_memmap(Path(path), 'descriptors')
    return 'float32' if mapped is None else str(mapped.dtype)


def _stored(values: np.ndarray, dtype: str, what: str) -> np.ndarray:
    """Return ``values`` in ``dtype`` for saving; refuse values float16 cannot hold."""
    if values.dtype == dtype:
        return values
    if dtype == 'float16':
        big = _largest(values)
        if big > float(np.finfo(np.float16).max):
            raise FmapVprError(f'{what}: values up to {big:g} do not fit float16; save as '
                               'float32')
    return values.astype(dtype)


def _npz_memmap(path: Path, name: str) -> np.memmap | None:
    """Return the stored (uncompressed) member ``name`` of an .npz file memory-mapped.

    None when it is compressed or not a plain C-order float array (then it is read whole).
    """
    with zipfile.ZipFile(path) as z:
        info = z.getinfo(f'{name}.npy')
    if info.compress_type != zipfile.ZIP_STORED:
        return None
    with open(path, 'rb') as f:
        f.seek(info.header_offset)
        local = f.read(30)  # the local header: its name and extra field lengths at 26..30
        if local[:4] != b'PK\x03\x04':
            raise ValueError(f'member {name}: no zip local header')
        f.seek(info.header_offset + 30 + int.from_bytes(local[26:28], 'little')
               + int.from_bytes(local[28:30], 'little'))
        version = np.lib.format.read_magic(f)
        read = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                else np.lib.format.read_array_header_2_0)
        shape, fortran, dtype = read(f)
        offset = f.tell()
    if fortran or dtype not in (np.float32, np.float16) or 0 in shape:
        return None
    return np.memmap(path, dtype=dtype, mode='r', offset=offset, shape=shape)


def _check_mapped(values: np.ndarray, what: str) -> None:
    """Check a memory-mapped array's values, block by block (read, not mapped in)."""
    if not is_file_backed(values):
        return
    for start, block in FileRows.of_memmap(values).blocks():
        if not np.isfinite(block).all():
            rows = start + np.flatnonzero(~np.isfinite(block).all(axis=1))
            raise FmapVprError(f'{what}: {rows.size} reference descriptors hold NaN/inf '
                               f'values (first: row {rows[0]}): a broken network, weights '
                               'or image')


@dataclass
class QuerySizeCheck:
    """A query stream's image size against the references': one warning per new size."""

    db: ReferenceDatabase
    size: tuple[int, int] | None = None
    warning: str = ''

    def update(self, width: int, height: int) -> str:
        """Note a frame's size; return the warning if the size is new and unlike the DB's."""
        size = (int(width), int(height))
        if size == self.size:
            return ''
        self.size = size
        self.warning = self.db.image_size_mismatch(*size)
        return self.warning

    def values(self) -> dict[str, str]:
        """Return the diagnostics values: query and reference sizes, the warning."""
        reference = (self.db.source_image or {}).get('size', ())
        return {'query_image_size': 'x'.join(map(str, self.size or ())),
                'reference_image_size': 'x'.join(map(str, reference)),
                'image_size_warning': self.warning}


def append_session(db: ReferenceDatabase, new: ReferenceDatabase,
                   session: str) -> ReferenceDatabase:
    """Return ``db`` with the references of ``new`` added as teach run ``session``.

    Refused (:class:`DatabaseMismatchError`, with the reason) unless both were described
    alike (extractor metadata and layers), both have positions or neither, and their
    positions are in one frame (:meth:`~fmap_vpr.positions.PositionFrame.compatible`:
    describe the new run ``into`` the database's frame), and ``session`` is a new name.
    The result records every run's source; its fingerprint is that of all its references.
    """
    if not session:
        raise DatabaseMismatchError('name the new session (teach run): a database of several '
                                    'runs tells them apart by name')
    if session in db.session_names:
        raise DatabaseMismatchError(f'the database holds session {session!r} already '
                                    f'(sessions: {", ".join(map(repr, db.session_names))})')
    db.check_extractor(new.metadata)
    check_local_layers(db.local_layer, new.local_layer)
    if set(db.layers) != set(new.layers):
        raise DatabaseMismatchError(f'the database holds layers {", ".join(db.layers)}, the '
                                    f'new session {", ".join(new.layers)}')
    if (db.positions is None) != (new.positions is None):
        have = 'has' if db.positions is not None else 'has no'
        raise DatabaseMismatchError(f'the database {have} positions, the new session '
                                    f'{"has none" if new.positions is None else "has"}: the '
                                    'sessions of one database share one kind of position')
    if db.positions is not None and not db.position_frame.compatible(new.position_frame):
        raise DatabaseMismatchError(
            f'the new session\'s positions are in the {new.position_frame.describe()}, the '
            f'database\'s in the {db.position_frame.describe()}: the sessions of one map must '
            'share one frame (GPS fixes are converted into it; poses must carry its frame id)')
    if db.positions is not None and db.rig is not None and new.rig is not None \
            and db.rig != new.rig:
        raise DatabaseMismatchError(
            f'the new session\'s rig ({new.rig.describe()}) is not the database\'s '
            f'({db.rig.describe()}): the sessions of one map share one rig geometry')
    assert db.sessions is not None  # filled by __post_init__
    sessions = db.sessions.copy()
    if not (sessions != '').any():
        sessions = np.full(len(db), db.metadata.get('session') or 'session0')
    meta = {k: v for k, v in db.metadata.items() if k not in ('fingerprint', 'source')}
    sources = list((db.metadata.get('source') or {}).get('sessions') or [
        dict(db.metadata.get('source') or {}, session=str(sessions[0]) if len(db) else '')])
    sources.append(dict(new.metadata.get('source') or {}, session=session))
    meta['source'] = {'kind': 'sessions', 'sessions': sources}
    others = {k: np.concatenate([v, new.other_layers[k]]) for k, v in db.other_layers.items()}
    return ReferenceDatabase(
        np.concatenate([db.descriptors, new.descriptors]), meta,
        np.concatenate([db.stamps, new.stamps]), np.concatenate([db.indices, new.indices]),
        None if db.positions is None else np.concatenate([db.positions, new.positions]),
        db.position_frame, dict(db.extra), others,
        np.concatenate([sessions.astype(str), np.full(len(new), session)]),
        concatenate_yaws(db, new), db.rig or new.rig,
        None if db.local is None or new.local is None
        else np.concatenate([db.local, new.local]))


def check_local_layers(stored: str, new: str) -> None:
    """Raise :class:`DatabaseMismatchError` unless ``new`` is the ``stored`` local layer.

    Every session of a map stores the local descriptors the first did (``''``: none).
    """
    if stored != new:
        raise DatabaseMismatchError(f'the database stores local descriptors of '
                                    f'{stored or "no layer"}, the new session of '
                                    f'{new or "no layer"}')


def concatenate_yaws(first: ReferenceDatabase, second: ReferenceDatabase) -> np.ndarray | None:
    """Return the yaws of ``first`` then ``second`` (NaN for a part without; None: neither)."""
    if first.yaws is None and second.yaws is None:
        return None
    return np.concatenate([np.full(len(d), np.nan) if d.yaws is None else d.yaws
                           for d in (first, second)])
