"""Recording a live bag: MCAP written in place, chunk by chunk, and recovery after a crash.

A recording cannot be written aside and renamed at the end (:class:`~fmap_vpr.bags.writer.
BagWriter`): a process killed mid-run must leave what it had. :class:`RecordingWriter`
writes the MCAP file at its final path with rosbags' writer and closes a chunk (flushed and
synced) every ``chunk_period`` seconds or 1 MiB, so a SIGKILL loses at most the chunk being
filled. A clean stop writes the MCAP summary and ``metadata.yaml``. A recording cut short
has neither; :func:`recover_recording` reads its complete chunks (the ``mcap`` stream
reader, which needs no summary) and rewrites it as a valid bag, as ``ros2 bag reindex``
would.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

from mcap.exceptions import McapError
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from rosbags.interfaces import Connection, Qos
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.rosbag2.storage_mcap import McapWriter, get_qos

from fmap_vpr.bags.messages import typestore
from fmap_vpr.errors import BagError
from fmap_vpr.fileio import fsync_path, replace_directory

#: Seconds between two chunk flushes: what a SIGKILL can lose of a slow topic.
CHUNK_PERIOD_S = 1.0


@dataclass
class RecordingStats:
    """Messages written per topic, chunks flushed, bytes of message data."""

    counts: dict[str, int] = field(default_factory=dict)
    chunks: int = 0
    bytes: int = 0

    @property
    def messages(self) -> int:
        """Messages written in all."""
        return sum(self.counts.values())


class RecordingWriter:
    """An MCAP rosbag2 bag written in place at ``path`` (a folder that must not exist).

    :meth:`add_topic` before a topic's first :meth:`write`; :meth:`flush_if_due` from a
    timer, so that a quiet topic's messages reach the disk too; :meth:`close` finishes the
    bag. ``custom_data`` goes to ``metadata.yaml``.
    """

    def __init__(self, path: str | os.PathLike[str], chunk_period: float = CHUNK_PERIOD_S,
                 custom_data: dict[str, str] | None = None) -> None:
        """Create the bag folder and its MCAP file (BagError if ``path`` exists)."""
        self.path = Path(path)
        if self.path.exists():
            raise BagError(f'{self.path} exists already: record into a new folder')
        if chunk_period <= 0:
            raise BagError(f'chunk period must be > 0 s, got {chunk_period}')
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.chunk_period = float(chunk_period)
        self.stats = RecordingStats()
        self._writer: Writer | None = Writer(self.path, version=9,
                                             storage_plugin=StoragePlugin.MCAP)
        for key, value in (custom_data or {}).items():
            self._writer.set_custom_data(key, str(value))
        self._writer.open()
        self._conns: dict[str, Connection] = {}
        self._last_flush = time.monotonic()
        self._chunks_seen = 0
        fsync_path(self.path)

    @property
    def storage_file(self) -> Path:
        """The MCAP file being written."""
        return self.path / f'{self.path.name}.mcap'

    def has_topic(self, topic: str) -> bool:
        """Whether ``topic`` is registered."""
        return topic in self._conns

    def add_topic(self, topic: str, msgtype: str, offered_qos: list[Qos]) -> None:
        """Register ``topic`` with its type and the QoS its publishers offer."""
        assert self._writer is not None, 'recording closed'
        if msgtype not in typestore().types:
            raise BagError(f'topic {topic}: type {msgtype} is not a ROS 2 Jazzy standard '
                           'message (only those are recorded)')
        self._conns[topic] = self._writer.add_connection(
            topic, msgtype, typestore=typestore(), offered_qos_profiles=offered_qos)
        self.stats.counts[topic] = 0

    def write(self, topic: str, stamp_ns: int, data: bytes) -> None:
        """Write one serialised message received at ``stamp_ns``."""
        assert self._writer is not None, 'recording closed'
        self._writer.write(self._conns[topic], int(stamp_ns), data)
        self.stats.counts[topic] += 1
        self.stats.bytes += len(data)
        storage = cast(McapWriter, self._writer.storage)  # the MCAP plugin's, open
        if len(storage.chunks) != self._chunks_seen:  # rosbags closed a full chunk itself
            self._sync()
        self.flush_if_due()

    def flush_if_due(self) -> None:
        """Close the chunk being filled and sync it, once ``chunk_period`` has passed."""
        if self._writer is None or time.monotonic() - self._last_flush < self.chunk_period:
            return
        storage = cast(McapWriter, self._writer.storage)
        if storage.chunk.bio.tell():
            storage.close_chunk()
        self._sync()

    def _sync(self) -> None:
        assert self._writer is not None, 'recording closed'
        storage = cast(McapWriter, self._writer.storage)
        storage.bio.flush()
        os.fsync(storage.bio.fileno())
        self._chunks_seen = len(storage.chunks)
        self.stats.chunks = self._chunks_seen
        self._last_flush = time.monotonic()

    def close(self) -> None:
        """Write the MCAP summary and ``metadata.yaml``; the bag is complete."""
        writer, self._writer = self._writer, None
        if writer is None:
            return
        writer.close()
        for item in self.path.iterdir():
            fsync_path(item)
        fsync_path(self.path)


def _stream_records(path: Path) -> tuple[list[Any], str]:
    """Return the records of an MCAP file up to its cut, and why reading stopped ('')."""
    records: list[Any] = []
    with open(path, 'rb') as f:
        try:
            for record in StreamReader(f, skip_magic=False, emit_chunks=False).records:
                records.append(record)
        except (McapError, EOFError, ValueError, OSError) as exc:  # a cut or torn record
            return records, f'{type(exc).__name__}: {exc}'
        except Exception as exc:  # noqa: BLE001 - the stream reader's struct/zstd errors
            return records, f'{type(exc).__name__}: {exc}'
    return records, ''


def _offered_qos(text: str) -> list[Qos]:
    """Return a channel's recorded offered QoS (none when absent or unreadable)."""
    if not text.strip() or text.strip() == '[]':
        return []
    try:
        return list(get_qos(text.encode()))
    except Exception:  # noqa: BLE001 - a QoS we cannot parse is left out, not fatal
        return []


def recover_recording(bag: str | os.PathLike[str]) -> dict[str, Any]:
    """Rewrite an interrupted MCAP recording as a valid bag, in place; return a summary.

    ``bag`` is the recording's folder (or its ``.mcap`` file). The messages of every complete
    chunk are kept with their topics, types and offered QoS; the chunk being written when
    the recorder died is lost. The summary has ``messages``, ``counts`` per topic and
    ``stopped`` (why reading ended: the cut). BagError when there is nothing to recover.
    """
    path = Path(bag)
    if path.is_dir():
        files = sorted(path.glob('*.mcap'))
        if len(files) != 1:
            raise BagError(f'{path} holds {len(files)} .mcap files, not one recording')
        mcap_file, folder = files[0], path
    else:
        mcap_file, folder = path, path.parent
    if not mcap_file.is_file():
        raise BagError(f'recording {mcap_file} does not exist')
    records, stopped = _stream_records(mcap_file)
    schemas = {r.id: r for r in records if isinstance(r, Schema)}
    channels = {r.id: r for r in records if isinstance(r, Channel)}
    messages = [r for r in records if isinstance(r, Message)]
    if not channels:
        raise BagError(f'{mcap_file} holds no complete chunk to recover ({stopped or "empty"})')
    tmpdir = Path(tempfile.mkdtemp(prefix=f'.{folder.name}.recover-', dir=folder.parent))
    built = tmpdir / folder.name
    counts: dict[str, int] = {}
    try:
        writer = Writer(built, version=9, storage_plugin=StoragePlugin.MCAP)
        writer.open()
        conns = {}
        for cid, channel in channels.items():
            schema = schemas.get(channel.schema_id)
            if schema is None:
                continue
            qos = _offered_qos(channel.metadata.get('offered_qos_profiles', ''))
            conns[cid] = writer.add_connection(channel.topic, schema.name,
                                               typestore=typestore(), offered_qos_profiles=qos)
            counts[channel.topic] = 0
        for msg in sorted(messages, key=lambda r: (r.log_time, r.sequence)):
            conn = conns.get(msg.channel_id)
            if conn is not None:
                writer.write(conn, msg.log_time, msg.data)
                counts[conn.topic] += 1
        writer.close()
        for item in built.iterdir():
            fsync_path(item)
        replace_directory(built, folder, tmpdir)
    finally:
        shutil.rmtree(tmpdir, ignore_errors=True)
    return {'bag': str(folder), 'messages': sum(counts.values()), 'counts': counts,
            'stopped': stopped}
