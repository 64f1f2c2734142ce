"""Play a bag into ROS 2 with its recorded timing, passing serialised bytes through.

rosbag2 bags (MCAP, sqlite3) and ROS 1 ``.bag`` files alike: ROS 1 messages are converted to
CDR bytes as they are read (:func:`fmap_vpr.bags.reader.iter_raw`).

:class:`BagPlayer` publishes on a caller-supplied rclpy node, so tests and experiments can play
a bag in-process: ``play()`` blocks, ``start()`` plays on a background thread (spin your
subscribers meanwhile) and ``wait_done()`` joins it, ``step()`` publishes one message at once.
``rate=0`` publishes as fast as possible. Messages are never deserialised: the CDR bytes read
from the bag go straight to ``Publisher.publish`` (rclpy's raw publish path).
"""

from __future__ import annotations

import importlib
import threading
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosbags.interfaces import Connection, QosDurability, QosReliability

from fmap_vpr.bags import messages as m
from fmap_vpr.bags.reader import iter_raw, open_bag
from fmap_vpr.errors import BagError

#: Topics that are latched (transient local) even when the bag recorded no QoS for them.
LATCHED_TOPICS = frozenset({'/tf_static', '/map', '/robot_description'})
#: How often ``/clock`` is published while waiting between messages (Hz of wall time).
CLOCK_HZ = 100.0
#: Extra wait once every publisher sees a subscriber, so that the subscribers' side of the
#: discovery (which DDS completes separately) is done before the first message.
SETTLE_S = 0.25
#: How long the end of playback waits for reliable subscribers to acknowledge what was sent:
#: a player that exits at once takes its unacknowledged last messages with it.
ACK_TIMEOUT_S = 5.0


def message_class(msgtype: str) -> type:
    """Return the rclpy class of ``pkg/msg/Name`` (BagError if no Python package has it)."""
    parts = msgtype.split('/')
    if len(parts) == 2:
        parts = [parts[0], 'msg', parts[1]]
    if len(parts) != 3:
        raise BagError(f'malformed message type {msgtype!r}')
    try:
        cls: type = getattr(importlib.import_module(f'{parts[0]}.{parts[1]}'), parts[2])
        return cls
    except (ImportError, AttributeError):
        raise BagError(f'unknown message type {msgtype!r}: no installed ROS 2 Python package '
                       f'provides it') from None


def topic_qos(conn: Connection, depth: int = 10, reliability: str | None = None) -> QoSProfile:
    """Choose the publisher QoS for a recorded topic.

    Latched topics (recorded transient-local durability, a ROS 1 latching connection, or
    ``/tf_static``-like names) get
    reliable, transient-local, depth 1. Data topics get keep-last ``depth``, volatile, and the
    recorded reliability (reliable when none was recorded: a reliable publisher serves both
    reliable and best-effort/sensor-data subscribers). ``reliability`` ('reliable' or
    'best_effort') overrides it. ``depth <= 0`` selects keep-all history.
    """
    offered = list(getattr(conn.ext, 'offered_qos_profiles', []) or [])
    latched = conn.topic in LATCHED_TOPICS or bool(getattr(conn.ext, 'latching', 0)) or any(
        q.durability == QosDurability.TRANSIENT_LOCAL for q in offered)
    if latched:
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                          reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.TRANSIENT_LOCAL)
    rel = ReliabilityPolicy.RELIABLE
    if offered and all(q.reliability == QosReliability.BEST_EFFORT for q in offered):
        rel = ReliabilityPolicy.BEST_EFFORT
    if reliability is not None:
        if reliability not in ('reliable', 'best_effort'):
            raise BagError(f'reliability must be reliable or best_effort, not {reliability!r}')
        rel = ReliabilityPolicy.RELIABLE if reliability == 'reliable' else \
            ReliabilityPolicy.BEST_EFFORT
    if depth <= 0:
        return QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=rel,
                          durability=DurabilityPolicy.VOLATILE)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=rel,
                      durability=DurabilityPolicy.VOLATILE)


class BagPlayer:
    """Publish a bag's messages on ``node`` with their original timing.

    Args:
        bag_path: bag folder, ``.mcap`` or ``.db3``.
        node: rclpy node owning the publishers (it need not be spun).
        rate: playback speed factor; 0 publishes as fast as possible.
        start: seconds into the bag to start at; duration: seconds of bag time to play.
        loop: replay forever (until :meth:`stop`).
        topics: only these topics (all by default).
        clock: also publish ``/clock`` (rosgraph_msgs/Clock) with the bag time.
        wait_for_subscribers: seconds to wait, before the first message, until every topic
            has ``min_subscribers`` subscribers (0: do not wait).
        min_subscribers: how many subscribers that is (two cameras' nodes on one topic: 2).
        qos_depth: publisher history depth; 0 means keep-all, which with reliable
            subscribers makes max-speed playback lossless (the publisher waits for them).
        reliability: override, see :func:`topic_qos`.
        remap: publish a bag topic under another name (``{'/camera/image_raw': '/cam0/...'}``);
            :attr:`publishers` stays keyed by the bag's topic names.

    Raises BagError at construction for a missing, truncated, empty or unplayable bag.
    """

    def __init__(self, bag_path: str | Path, node: Node, rate: float = 1.0, start: float = 0.0,
                 duration: float | None = None, loop: bool = False,
                 topics: Iterable[str] | None = None, clock: bool = False,
                 wait_for_subscribers: float = 0.0, qos_depth: int = 10,
                 reliability: str | None = None, remap: dict[str, str] | None = None,
                 min_subscribers: int = 1) -> None:
        if rate < 0:
            raise BagError(f'rate must be >= 0, got {rate}')
        if start < 0 or (duration is not None and duration <= 0):
            raise BagError('start must be >= 0 and duration > 0')
        if min_subscribers < 1:
            raise BagError(f'min_subscribers must be >= 1, got {min_subscribers}')
        self.bag_path = Path(bag_path)
        self.node = node
        self.rate = float(rate)
        self.loop = loop
        self.clock = clock
        self.wait_for_subscribers = wait_for_subscribers
        self.min_subscribers = int(min_subscribers)
        self.published = 0
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._iter: Iterator[tuple[str, int, bytes]] | None = None
        with open_bag(self.bag_path) as reader:
            if reader.message_count == 0:
                raise BagError(f'bag {self.bag_path} has no messages')
            conns = list(reader.connections)
            bag_start = reader.start_time
            bag_end = reader.end_time
        wanted = set(topics) if topics is not None else None
        if wanted is not None:
            missing = wanted - {c.topic for c in conns}
            if missing:
                raise BagError(f'topics not in the bag: {", ".join(sorted(missing))}')
            conns = [c for c in conns if c.topic in wanted]
        self._start_ns = bag_start + int(round(start * 1e9))
        self._stop_ns = (self._start_ns + int(round(duration * 1e9))) if duration else None
        if self._start_ns >= bag_end:
            raise BagError(f'start {start} s is past the end of the bag '
                           f'({(bag_end - bag_start) / 1e9:.3f} s long)')
        self._conn_topics = {c.id: c.topic for c in conns}
        self._wanted = wanted
        remap = dict(remap or {})
        unknown = set(remap) - {c.topic for c in conns}
        if unknown:
            raise BagError(f'cannot remap topics the bag does not play: '
                           f'{", ".join(sorted(unknown))}')
        self.publishers: dict[str, Any] = {}
        for conn in conns:
            if conn.topic not in self.publishers:
                self.publishers[conn.topic] = node.create_publisher(
                    message_class(conn.msgtype), remap.get(conn.topic, conn.topic),
                    topic_qos(conn, qos_depth, reliability))
        self._clock_pub = None
        if clock:
            self._clock_pub = node.create_publisher(
                message_class(m.CLOCK), '/clock',
                QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE))

    # -- stepping -------------------------------------------------------------------------
    def _messages(self) -> Iterator[tuple[str, int, bytes]]:
        """One pass over the selected messages as (topic, bag time ns, bytes)."""
        with open_bag(self.bag_path) as reader:
            conns = [c for c in reader.connections
                     if self._wanted is None or c.topic in self._wanted]
            for conn, stamp, data in iter_raw(reader, conns, self._start_ns, self._stop_ns):
                yield conn.topic, stamp, data

    def step(self) -> bool:
        """Publish the next message immediately; False once the bag (or one pass) is done."""
        if self._iter is None:
            self._iter = self._messages()
        try:
            topic, stamp, data = next(self._iter)
        except StopIteration:
            self._iter = None
            return False
        self._publish(topic, stamp, data)
        return True

    def _publish(self, topic: str, stamp: int, data: bytes) -> None:
        if self._clock_pub is not None:
            self._clock_pub.publish(m.clock_msg(stamp))
        self.publishers[topic].publish(bytes(data))
        self.published += 1

    # -- timed playback -------------------------------------------------------------------
    def _wait_subscribers(self) -> None:
        deadline = time.monotonic() + self.wait_for_subscribers
        while time.monotonic() < deadline and not self._stop.is_set():
            if all(p.get_subscription_count() >= self.min_subscribers
                   for p in self.publishers.values()):
                self._stop.wait(SETTLE_S)
                return
            self._stop.wait(0.01)

    def _sleep_until(self, wall: float, wall0: float, t0: int) -> None:
        """Sleep until monotonic ``wall``, meanwhile publishing /clock if enabled.

        ``wall0`` is the wall time at which bag time ``t0`` (ns) was played.
        """
        while not self._stop.is_set():
            left = wall - time.monotonic()
            if left <= 0:
                return
            if self._clock_pub is None:
                self._stop.wait(left)
                continue
            self._stop.wait(min(left, 1.0 / CLOCK_HZ))
            now = time.monotonic()
            self._clock_pub.publish(m.clock_msg(t0 + int((now - wall0) * self.rate * 1e9)))

    def play(self) -> int:
        """Play (blocking) until the end, or forever with ``loop``; returns messages sent."""
        if self.wait_for_subscribers > 0:
            self._wait_subscribers()
        while not self._stop.is_set():
            wall0 = time.monotonic()
            t0 = None
            sent = 0
            for topic, stamp, data in self._messages():
                if self._stop.is_set():
                    break
                if t0 is None:
                    # the clock starts with the first message, not before the bag is opened
                    # (opening it took tens of ms: the next messages would catch up)
                    t0, wall0 = stamp, time.monotonic()
                if self.rate > 0:
                    self._sleep_until(wall0 + (stamp - t0) / 1e9 / self.rate, wall0, t0)
                    if self._stop.is_set():
                        break
                self._publish(topic, stamp, data)
                sent += 1
            if not self.loop or sent == 0:
                break
        self._wait_acknowledged()
        return self.published

    def _wait_acknowledged(self) -> None:
        """Wait (up to :data:`ACK_TIMEOUT_S` in all) until reliable subscribers hold all sent."""
        deadline = time.monotonic() + ACK_TIMEOUT_S
        for pub in self.publishers.values():
            left = deadline - time.monotonic()
            if left <= 0 or self._stop.is_set():
                return
            pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9)))

    def start(self) -> BagPlayer:
        """Play on a daemon thread; see :meth:`wait_done` and :meth:`stop`."""
        if self._thread is not None and self._thread.is_alive():
            raise BagError('player is already running')
        self._stop.clear()
        self.error = None

        def run() -> None:
            try:
                self.play()
            except BaseException as exc:  # noqa: BLE001 - reported by wait_done
                self.error = exc

        self._thread = threading.Thread(target=run, name='fmap_vpr_bag_player', daemon=True)
        self._thread.start()
        return self

    def wait_done(self, timeout: float | None = None) -> bool:
        """Wait for background playback; True when finished. Re-raises a playback error."""
        if self._thread is None:
            return True
        self._thread.join(timeout)
        if self._thread.is_alive():
            return False
        if self.error is not None:
            raise self.error
        return True

    @property
    def done(self) -> bool:
        """Whether background playback has finished (or never started)."""
        return self._thread is None or not self._thread.is_alive()

    def stop(self, timeout: float | None = 5.0) -> None:
        """Stop playback and join the thread."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)

    def close(self) -> None:
        """Stop and destroy the publishers."""
        self.stop()
        for pub in self.publishers.values():
            self.node.destroy_publisher(pub)
        if self._clock_pub is not None:
            self.node.destroy_publisher(self._clock_pub)
        self.publishers.clear()
        self._clock_pub = None
