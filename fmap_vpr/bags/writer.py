"""Crash-safe rosbag2 writing: a bag appears at its final path only once it is complete.

The bag is written with rosbags into a hidden sibling folder and renamed into place after the
storage file and ``metadata.yaml`` are closed and synced, so an interrupted conversion never
leaves a bag that looks finished (only a ``.NAME.partial-*`` folder, removed on errors).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path
from types import TracebackType

from rosbags.interfaces import (
    Connection,
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.rosbag2.enums import CompressionFormat, CompressionMode

from fmap_vpr.bags.messages import typestore
from fmap_vpr.errors import FmapVprError
from fmap_vpr.fileio import fsync_path, replace_directory

STORAGES = {'mcap': StoragePlugin.MCAP, 'sqlite3': StoragePlugin.SQLITE3}


def make_qos(latched: bool = False, depth: int = 10, best_effort: bool = False,
             keep_all: bool = False) -> Qos:
    """QoS offered by a recorded topic: reliable, volatile (or transient-local if latched).

    ``best_effort`` and ``keep_all`` record a publisher that offers those (a live recording).
    """
    return Qos(
        history=QosHistory.KEEP_ALL if keep_all else QosHistory.KEEP_LAST,
        depth=1 if latched else depth,
        reliability=QosReliability.BEST_EFFORT if best_effort else QosReliability.RELIABLE,
        durability=QosDurability.TRANSIENT_LOCAL if latched else QosDurability.VOLATILE,
        deadline=QosTime(0, 0), lifespan=QosTime(0, 0), liveliness=QosLiveliness.AUTOMATIC,
        liveliness_lease_duration=QosTime(0, 0), avoid_ros_namespace_conventions=False)


class BagWriter:
    """Context manager writing one rosbag2 bag atomically.

    ``storage`` is ``'mcap'`` (default) or ``'sqlite3'``; ``compress`` enables zstd
    compression of MCAP chunks (storage mode) or of each sqlite3 message. An existing ``path``
    is an error unless ``overwrite`` is set, in which case it is replaced only on success.
    """

    def __init__(self, path: str | os.PathLike[str], storage: str = 'mcap', compress: bool = False,
                 overwrite: bool = False) -> None:
        if storage not in STORAGES:
            raise FmapVprError(f'unknown bag storage {storage!r} (use mcap or sqlite3)')
        self.path = Path(path)
        self.storage = storage
        self.compress = compress
        self.overwrite = overwrite
        self.counts: dict[str, int] = {}
        self._tmpdir: Path | None = None
        self._writer: Writer | None = None
        self._conns: dict[str, Connection] = {}

    def __enter__(self) -> BagWriter:
        """Create the temporary bag folder and open the rosbags writer."""
        if self.path.exists() and not self.overwrite:
            raise FmapVprError(f'{self.path} exists already (pass --overwrite to replace it)')
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmpdir = Path(tempfile.mkdtemp(prefix=f'.{self.path.name}.partial-',
                                             dir=self.path.parent))
        writer = Writer(self._tmpdir / self.path.name, version=9,
                        storage_plugin=STORAGES[self.storage])
        if self.compress:
            mode = CompressionMode.STORAGE if self.storage == 'mcap' else CompressionMode.MESSAGE
            writer.set_compression(mode, CompressionFormat.ZSTD)
        writer.open()
        self._writer = writer
        return self

    def add_topic(self, topic: str, msgtype: str, latched: bool = False) -> None:
        """Register a topic (before its first message)."""
        assert self._writer is not None, 'BagWriter used outside its with-block'
        self._conns[topic] = self._writer.add_connection(
            topic, msgtype, typestore=typestore(), offered_qos_profiles=[make_qos(latched)])
        self.counts[topic] = 0

    def set_custom_data(self, key: str, value: str) -> None:
        """Store a string in the bag's ``metadata.yaml`` ``custom_data``."""
        assert self._writer is not None, 'BagWriter used outside its with-block'
        self._writer.set_custom_data(key, str(value))

    def write(self, topic: str, stamp_ns: int, data: bytes) -> None:
        """Write one serialised message with receive time ``stamp_ns``."""
        assert self._writer is not None, 'BagWriter used outside its with-block'
        self._writer.write(self._conns[topic], int(stamp_ns), data)
        self.counts[topic] += 1

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        """Finish and rename the bag into place, or abort and remove the partial folder."""
        writer, self._writer = self._writer, None
        tmpdir, self._tmpdir = self._tmpdir, None
        assert writer is not None and tmpdir is not None
        try:
            if exc_type is not None:
                with contextlib.suppress(Exception):
                    writer.abort()
                return
            writer.close()
            built = tmpdir / self.path.name
            for item in built.iterdir():
                fsync_path(item)
            fsync_path(built)
            replace_directory(built, self.path, tmpdir)
        finally:
            shutil.rmtree(tmpdir, ignore_errors=True)

