"""Describing image sequences with an extractor: batches, a progress bar, an on-disk cache.

:func:`describe_stream` is the one batching loop (image folders here, bags in
:func:`fmap_vpr.bags.describe.describe_bag`); :func:`describe_paths` adds reading files
and a cache keyed by the extractor and the files; :func:`database_from_images` makes a
reference database of an image folder (recording the folder as its source).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from tqdm import tqdm

from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.errors import FmapVprError
from fmap_vpr.fileio import atomic_path
from fmap_vpr.images import list_images, read_image
from fmap_vpr.positions import PositionFrame, load_positions_with_frame
from fmap_vpr.rig import rig_of_source


class Describer(Protocol):
    """What the loop needs of an extractor (:class:`fmap_vpr.extractor.FeatureExtractor`)."""

    backbone: str
    num_maps: int
    batch_size: int

    @property
    def layer(self) -> str:
        """Return the layer described."""

    def describe(self, images: Sequence[np.ndarray]) -> np.ndarray:
        """Return pooled descriptors (N, C, 5) of a batch of images."""

    def describe_layers(self, images: Sequence[np.ndarray],
                        layers: Sequence[str]) -> dict[str, np.ndarray]:
        """Return pooled descriptors of several layers of a batch of images."""

    def metadata(self) -> dict[str, Any]:
        """Return what produced the descriptors."""


def describe_stream(extractor: Describer, images: Iterable[np.ndarray],
                    total: int | None = None, desc: str = 'describe',
                    progress: bool = True) -> np.ndarray:
    """Return pooled descriptors (N, C, 5) of a stream of RGB images, batch by batch.

    Only one batch of decoded images is held at a time (a few per worker when
    ``extractor`` is a :class:`fmap_vpr.cluster.RayDescriber`). ``total`` sizes the progress
    bar.
    """
    pooled: np.ndarray = _describe_batches(extractor, None, images, total, desc, progress)
    return pooled


def describe_stream_layers(extractor: Describer, images: Iterable[np.ndarray],
                           layers: Sequence[str], total: int | None = None,
                           desc: str = 'describe', progress: bool = True
                           ) -> dict[str, np.ndarray]:
    """Like :func:`describe_stream` for several layers at once (one network pass each)."""
    parts = _describe_batches(extractor, list(layers), images, total, desc, progress)
    return {layer: np.concatenate([p[layer] for p in parts]) for layer in parts[0]}


def describe_stream_local(extractor: Describer, images: Iterable[np.ndarray],
                          total: int | None = None, desc: str = 'describe',
                          progress: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Like :func:`describe_stream`, with the local descriptors (N, H, W, C) float16 too.

    One pass of the network per batch: the extractor's graph gives both
    (:meth:`fmap_vpr.extractor.FeatureExtractor.describe_with_local`).
    """
    parts = _describe_batches(extractor, None, images, total, desc, progress, local=True)
    return (np.concatenate([p[0] for p in parts]).astype(np.float32, copy=False),
            np.concatenate([p[1] for p in parts]))


def local_layer_of(extractor: Describer) -> str:
    """Return the extractor's local layer ('' when it gives no local descriptors)."""
    return str(getattr(extractor, 'local_layer', '') or '')


def with_local_descriptors(db: ReferenceDatabase, extractor: Describer,
                           local: np.ndarray | None) -> ReferenceDatabase:
    """Return ``db`` with ``local`` descriptors of the extractor's local layer (None: as is)."""
    return db if local is None else db.with_local(local, local_layer_of(extractor))


def _batches(images: Iterable[np.ndarray], batch_size: int) -> Iterator[list[np.ndarray]]:
    batch: list[np.ndarray] = []
    for image in images:
        batch.append(image)
        if len(batch) >= batch_size:
            yield batch
            batch = []
    if batch:
        yield batch


def _describe_batches(extractor: Describer, layers: list[str] | None,
                      images: Iterable[np.ndarray], total: int | None, desc: str,
                      progress: bool, local: bool = False) -> Any:
    """Describe ``images`` in batches of the extractor's size, in order.

    An extractor with ``map_batches`` (a cluster) describes them in parallel; the batches
    are the same either way, so are the descriptors. ``local``: (pooled, local) per batch.
    """
    out: list[Any] = []
    results: Iterable[Any]
    batches = _batches(images, extractor.batch_size)
    mapper = getattr(extractor, 'map_batches', None)
    if local:
        if mapper is not None or layers:
            raise FmapVprError('local descriptors are described by one local extractor, for '
                               'one layer (not on Ray, not with --layers)')
        results = map(extractor.describe_with_local, batches)  # type: ignore[attr-defined]
    elif mapper is not None:
        results = mapper(batches, layers)
    elif layers is None:
        results = map(extractor.describe, batches)
    else:
        results = (extractor.describe_layers(batch, layers) for batch in batches)
    with tqdm(total=total, desc=desc, unit='img', disable=not progress, leave=False) as bar:
        for result in results:
            out.append(result)
            some = (result[0] if local else result if layers is None
                    else next(iter(result.values())))
            bar.update(len(some))
    if not out:
        raise FmapVprError(f'{desc}: no images to describe')
    if isinstance(out[0], (dict, tuple)):
        return out
    return np.concatenate(out).astype(np.float32, copy=False)


def describe_paths(extractor: Describer, paths: Sequence[str | Path], desc: str = 'describe',
                   progress: bool = True, cache_dir: str | Path | None = None) -> np.ndarray:
    """Return pooled descriptors (N, C, 5) of image files.

    With ``cache_dir``, results are stored under a key made of the extractor's metadata and
    the files' names, sizes and modification times, and reused when nothing changed.
    """
    files = [Path(p) for p in paths]
    cache_file = None
    if cache_dir is not None:
        key = hashlib.sha256(json.dumps({
            'extractor': extractor.metadata(),
            'files': [(str(p.resolve()), p.stat().st_size, p.stat().st_mtime_ns)
                      for p in files]}, sort_keys=True, default=str).encode()).hexdigest()
        cache_file = Path(cache_dir) / f'{extractor.backbone}-{key[:20]}.npy'
        if cache_file.is_file():
            cached: np.ndarray = np.load(cache_file)
            return cached
    pooled = describe_stream(extractor, (read_image(p) for p in files), len(files), desc,
                             progress)
    if cache_file is not None:
        os.makedirs(cache_file.parent, exist_ok=True)
        with atomic_path(cache_file, suffix='.npy') as tmp, open(tmp, 'wb') as f:
            np.save(f, pooled)
    return pooled


def database_from_images(extractor: Describer, folder: str | Path,
                         positions_csv: str | Path | None = None,
                         layers: Sequence[str] | None = None, progress: bool = True,
                         cache_dir: str | Path | None = None) -> ReferenceDatabase:
    """Describe every image of ``folder`` (natural order) into a reference database.

    ``positions_csv`` gives one position per image (x,y[,z] metres, or lat,lon into ENU at
    the first row: :func:`fmap_vpr.positions.load_positions_with_frame`; an optional ``yaw``
    column, radians, becomes the references' recorded yaws); with ``layers`` (the
    extractor's layer first) the database holds all of them. The folder, its file names and
    the positions file are recorded as the database's ``source`` (its fingerprint, and what
    a re-description reads). An extractor with a local layer adds the references' local
    descriptors (re-ranking, :mod:`fmap_vpr.rerank`).
    """
    paths = list_images(folder)
    local = None
    if local_layer_of(extractor):
        pooled, local = describe_stream_local(extractor, (read_image(p) for p in paths),
                                              len(paths), f'describe {folder}', progress)
        others = {}
    elif layers:
        others = describe_stream_layers(extractor, (read_image(p) for p in paths), layers,
                                        len(paths), f'describe {folder}', progress)
        pooled = others.pop(extractor.layer)
    else:
        pooled = describe_paths(extractor, paths, f'describe {folder}', progress, cache_dir)
        others = {}
    positions, frame, yaws = None, PositionFrame.route(), None
    if positions_csv:
        # lat/lon: ENU at the first row, recorded, so queries are converted alike
        positions, frame, yaws = load_positions_with_frame(positions_csv)
        if len(positions) != len(paths):
            raise FmapVprError(f'{positions_csv} has {len(positions)} rows for {len(paths)} '
                               f'images in {folder}')
    names = hashlib.sha256('\n'.join(p.name for p in paths).encode()).hexdigest()
    height, width = read_image(paths[0]).shape[:2]
    source = {'kind': 'images', 'path': str(Path(folder).resolve()), 'names_sha256': names,
              'positions_path': (str(Path(positions_csv).resolve()) if positions_csv
                                 else None)}
    rig = rig_of_source('csv') if positions is not None else None
    if yaws is not None and not np.isfinite(yaws).any():
        yaws = None  # an empty yaw column records nothing
    db = ReferenceDatabase(pooled, source_metadata(extractor, source, width, height),
                           positions=positions, position_frame=frame, other_layers=others,
                           rig=rig, yaws=yaws)
    return with_local_descriptors(db, extractor, local)


def source_metadata(extractor: Describer, source: dict[str, Any], width: int,
                    height: int) -> dict[str, Any]:
    """Return a database's metadata: the extractor's, ``source`` and the source image size."""
    meta = extractor.metadata()
    return dict(meta, source=source, source_image={'size': [int(width), int(height)],
                                                   'crop': meta.get('crop')})
