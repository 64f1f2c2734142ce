"""The recognition node's recognizers: the one in use, the one prepared next, bounded caches.

ROS-free: a mask (or a parameter change) is prepared on a worker thread while frames are
matched with the active recognizer; the prepared one replaces it at the next frame. Tests
drive these without rclpy.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Generic, TypeVar

from fmap_vpr.extractor import FeatureExtractor
from fmap_vpr.mask import FeatureMask
from fmap_vpr.pipeline import PlaceRecognizer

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
