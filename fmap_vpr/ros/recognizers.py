"""The recognition node's recognizers: the one in use, the one prepared next, bounded caches.

ROS-free: a mask (or a parameter change) is prepared on a worker thread while frames are
matched with the active recognizer; the prepared one replaces it at the next frame;
:class:`FemlReferences` describes the references a Filter Early, Match Late mask needs.
Tests drive these without rclpy.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Generic, TypeVar

from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.errors import DatabaseMismatchError, FmapVprError
from fmap_vpr.extractor import FeatureExtractor
from fmap_vpr.mask import FeatureMask
from fmap_vpr.pipeline import PlaceRecognizer, matching_database
from fmap_vpr.runtime import cache_dir

if TYPE_CHECKING:
    from fmap_vpr.describe import Describer

K = TypeVar('K')
V = TypeVar('V')


@dataclass(frozen=True)
class MaskRequest:
    """A mask to match with (None: all maps) and where it came from."""

    source: str
    mask: FeatureMask | None


@dataclass(frozen=True)
class PreparedRecognizer:
    """A recognizer with the extractor that describes its queries, and its request."""

    recognizer: PlaceRecognizer
    extractor: FeatureExtractor
    request: MaskRequest

    @property
    def mask(self) -> FeatureMask | None:
        """Return the mask matched with (None: all maps)."""
        return self.recognizer.mask


class RecognizerSlots:
    """The active recognizer, the pending one, and the newest mask requested (thread-safe).

    :meth:`request` records what was asked for last (a live parameter change prepares that
    again, never an older one); :meth:`offer` hands over a prepared recognizer, refused
    once :meth:`close` was called; :meth:`take` puts the pending one in use.
    """

    def __init__(self) -> None:
        """Start with nothing in use."""
        self._lock = threading.Lock()
        self.active: PreparedRecognizer | None = None
        self.pending: PreparedRecognizer | None = None
        self.requested: MaskRequest | None = None
        self.closed = False

    def request(self, request: MaskRequest) -> None:
        """Record ``request`` as the newest one."""
        with self._lock:
            self.requested = request

    def offer(self, prepared: PreparedRecognizer) -> bool:
        """Make ``prepared`` the next recognizer; False (dropped) once closed."""
        with self._lock:
            if self.closed:
                return False
            self.pending = prepared
            return True

    def refused(self, request: MaskRequest) -> None:
        """``request`` could not be prepared: the newest request is the one in use again."""
        with self._lock:
            if self.requested is request:
                current = self.pending or self.active
                self.requested = None if current is None else current.request

    def take(self) -> PreparedRecognizer | None:
        """Return the recognizer to match with now (the pending one goes into use)."""
        with self._lock:
            if self.pending is not None:
                self.active, self.pending = self.pending, None
            return self.active

    def set_active(self, prepared: PreparedRecognizer | None) -> None:
        """Use ``prepared`` from now on (start-up, or None: wait for a mask)."""
        with self._lock:
            self.active = prepared
            if prepared is not None and self.requested is None:
                self.requested = prepared.request

    def drop_all_maps(self) -> None:
        """Stop matching with all maps (``wait_for_mask`` set): wait for a real mask."""
        with self._lock:
            if self.active is not None and self.active.mask is None:
                self.active = None
            if self.pending is not None and self.pending.mask is None:
                self.pending = None
            if self.requested is not None and self.requested.mask is None:
                self.requested = None

    def entries(self) -> list[PreparedRecognizer]:
        """Return the active and the pending recognizer (those that exist)."""
        with self._lock:
            return [e for e in (self.active, self.pending) if e is not None]

    def close(self) -> None:
        """Forget every recognizer; refuse what a worker still offers."""
        with self._lock:
            self.closed = True
            self.active = self.pending = self.requested = None


class BoundedCache(Generic[K, V]):
    """A dict that keeps the ``size`` entries used last (least recently used go first)."""

    def __init__(self, size: int) -> None:
        """Keep at most ``size`` entries."""
        self.size = int(size)
        self._items: OrderedDict[K, V] = OrderedDict()

    def get(self, key: K, make: Callable[[], V]) -> V:
        """Return the entry of ``key``, made by ``make()`` if absent."""
        if key in self._items:
            self._items.move_to_end(key)
            return self._items[key]
        value = make()
        self._items[key] = value
        while len(self._items) > self.size:
            self._items.popitem(last=False)
        return value

    def __len__(self) -> int:
        """Return the number of entries."""
        return len(self._items)

    def clear(self) -> None:
        """Forget every entry."""
        self._items.clear()


def prune_files(folder: Path, pattern: str, keep: int) -> list[Path]:
    """Delete all but the ``keep`` newest files of ``folder`` matching ``pattern``.

    Returns the deleted paths (a file that cannot be deleted is left).
    """
    files = sorted(Path(folder).glob(pattern), key=lambda f: f.stat().st_mtime, reverse=True)
    deleted = []
    for old in files[keep:]:
        try:
            old.unlink()
            deleted.append(old)
        except OSError:
            pass
    return deleted


def _ignore(message: str) -> None:
    """Say nothing (the default of the log callbacks)."""


@dataclass
class FemlReferences:
    """The references a Filter Early, Match Late mask matches with, described when needed.

    Such a mask matches at its extraction layer, whose references must come from the
    network with the mask's maps zeroed; a database described otherwise cannot serve it.
    With ``redescribe`` they are then described again from the source ``db`` records
    (:func:`fmap_vpr.bags.describe.redescribe_database`) by ``describer(template)``, the
    extractor that describes as ``template`` (``db`` at the extraction layer, with the
    zeroed maps) says. The results are kept in ``memory`` and as ``feml-*.npz`` files in
    ``folder`` (None: :func:`fmap_vpr.runtime.cache_dir`; all but the ``max_files`` newest
    are deleted). ``log`` and ``warn`` take the messages, ``progress`` what is being
    described (for diagnostics).
    """

    db: ReferenceDatabase
    describer: Callable[[ReferenceDatabase], Describer]
    redescribe: bool = True
    log: Callable[[str], None] = _ignore
    warn: Callable[[str], None] = _ignore
    progress: Callable[[str], None] = _ignore
    folder: Path | None = None
    memory: BoundedCache[str, ReferenceDatabase] = field(
        default_factory=lambda: BoundedCache(2))
    max_files: int = 4

    def needed(self, mask: FeatureMask) -> bool:
        """Return True when ``mask`` is matched only after the references are described."""
        if not mask.extraction_layer or not self.redescribe:
            return False
        if mask.database_fingerprint and mask.database_fingerprint != self.db.fingerprint:
            return False  # refused at once, by the recognizer
        try:
            matching_database(self.db, mask)
        except DatabaseMismatchError:
            return True
        return False

    def recognizer(self, mask: FeatureMask | None,
                   make: Callable[[ReferenceDatabase], PlaceRecognizer]) -> PlaceRecognizer:
        """Return ``make(db)``, else, for a mask ``db`` cannot serve, ``make`` of its references.

        The DatabaseMismatchError of ``make(db)`` is raised for a plain mask, or when
        ``redescribe`` is off.
        """
        try:
            return make(self.db)
        except DatabaseMismatchError:
            if mask is None or not mask.extraction_layer or not self.redescribe:
                raise
        return make(self.database(mask))

    def database(self, mask: FeatureMask) -> ReferenceDatabase:
        """Return the references described by ``mask``'s zeroed network (from a cache if kept)."""
        key = f'{self.db.fingerprint}-{mask.fingerprint}'
        return self.memory.get(key, lambda: self._load_or_describe(key, mask))

    def _load_or_describe(self, key: str, mask: FeatureMask) -> ReferenceDatabase:
        folder = self.folder if self.folder is not None else cache_dir()
        path = folder / f'feml-{key}.npz'
        if path.is_file():
            try:
                db = ReferenceDatabase.load(path)
                path.touch()  # used now: pruned last
                self.log(f'Filter Early, Match Late references from {path}')
                return db
            except FmapVprError as exc:
                self.warn(f'ignoring cached {path}: {exc}')
        zeroed = mask.zeroed_maps()
        template = ReferenceDatabase(
            self.db.descriptors, dict(self.db.metadata, layer=mask.extraction_layer,
                                      zeroed={'layer': zeroed[0], 'maps': zeroed[1]}))
        extractor = self.describer(template)
        t0 = time.monotonic()
        what = (f'describing {len(self.db)} references with {len(zeroed[1])} maps of '
                f'{zeroed[0]} zeroed (mask {mask.label})')
        self.progress(what)
        self.log(f'Filter Early, Match Late: {what}')
        # Imported here: the bag readers (rosbags, mcap) cost every start 0.35 s, and only
        # a Filter Early, Match Late mask needs them.
        from fmap_vpr.bags.describe import redescribe_database
        db = redescribe_database(self.db, extractor)
        self.log(f'described the references in {time.monotonic() - t0:.1f} s; cached as '
                 f'{path}')
        try:
            db.save(path)
            prune_files(folder, 'feml-*.npz', self.max_files)
        except OSError as exc:
            self.warn(f'cannot cache {path}: {exc}')
        return db

    def clear(self) -> None:
        """Forget the references kept in memory (the files stay)."""
        self.memory.clear()
