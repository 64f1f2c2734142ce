"""Recording topics into a bag, as ``ros2 bag record`` does (there is none on PyPI).

:class:`TopicRecorder` subscribes each wanted topic once it is advertised, with a QoS
matching its publishers (best effort if any publisher is, as camera drivers' sensor-data
QoS; transient local only if every publisher is latched, so the last mask or map is
recorded), takes the messages serialised (``raw``: no decode, no copy into Python
objects) and writes them with their receive time to a
:class:`~fmap_vpr.bags.recording.RecordingWriter`. The publishers' QoS is recorded as the
topic's offered QoS, so ``fmap-vpr play`` offers the same again.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.subscription import Subscription
from rosbags.interfaces import Qos

from fmap_vpr.bags.recording import RecordingWriter
from fmap_vpr.bags.writer import make_qos
from fmap_vpr.errors import BagError
from fmap_vpr.ros.player import message_class

#: Topics ``--all`` leaves out: the ROS graph's own.
GRAPH_TOPICS = frozenset({'/rosout', '/parameter_events'})
#: History depth of the recorder's subscriptions (messages a busy writer may lag behind).
RECORD_DEPTH = 100


def subscription_qos(publishers: Sequence[Any]) -> QoSProfile:
    """Return the QoS receiving from every publisher of ``publishers`` (endpoint infos)."""
    profiles = [p.qos_profile for p in publishers]
    reliable = bool(profiles) and all(
        q.reliability == ReliabilityPolicy.RELIABLE for q in profiles)
    latched = bool(profiles) and all(
        q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in profiles)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=RECORD_DEPTH,
                      reliability=(ReliabilityPolicy.RELIABLE if reliable
                                   else ReliabilityPolicy.BEST_EFFORT),
                      durability=(DurabilityPolicy.TRANSIENT_LOCAL if latched
                                  else DurabilityPolicy.VOLATILE))


def offered_qos(profile: QoSProfile) -> Qos:
    """Return a publisher's rclpy QoS as rosbags records it in the bag's metadata."""
    latched = profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
    return make_qos(latched, int(profile.depth) if not latched else 1,
                    best_effort=profile.reliability == ReliabilityPolicy.BEST_EFFORT,
                    keep_all=profile.history == HistoryPolicy.KEEP_ALL)


class TopicRecorder:
    """Record ``topics`` (or every advertised topic if None) seen by ``node`` into ``writer``.

    Topics are looked for every ``discovery_period`` seconds, so publishers that start later
    are recorded from their first message after discovery. ``log`` gets one line per topic
    subscribed or refused.
    """

    def __init__(self, node: Node, writer: RecordingWriter, topics: Sequence[str] | None,
                 discovery_period: float = 0.2, log: Callable[[str], object] = print) -> None:
        """Start discovering and the chunk-flush timer on ``node``."""
        self.node = node
        self.writer = writer
        self.topics = None if topics is None else [node.resolve_topic_name(t) for t in topics]
        self.log = log
        self.subscriptions: dict[str, Subscription] = {}
        self.refused: dict[str, str] = {}
        self._discover()
        self._timer = node.create_timer(discovery_period, self._tick)

    @property
    def missing(self) -> list[str]:
        """Wanted topics not yet subscribed."""
        return [t for t in (self.topics or []) if t not in self.subscriptions]

    def _tick(self) -> None:
        self.writer.flush_if_due()
        if self.topics is None or self.missing:
            self._discover()

    def _discover(self) -> None:
        for topic, types in self.node.get_topic_names_and_types():
            if topic in self.subscriptions or topic in self.refused:
                continue
            if self.topics is None:
                if topic in GRAPH_TOPICS:
                    continue
            elif topic not in self.topics:
                continue
            publishers = self.node.get_publishers_info_by_topic(topic)
            if not publishers:
                continue  # only a subscriber so far: its type may not be the publishers'
            if len(types) != 1:
                self._refuse(topic, f'advertised with several types {types}')
                continue
            try:
                msg_class = message_class(types[0])
                self.writer.add_topic(topic, types[0],
                                      [offered_qos(p.qos_profile) for p in publishers])
            except BagError as exc:
                self._refuse(topic, str(exc))
                continue
            qos = subscription_qos(publishers)
            self.subscriptions[topic] = self.node.create_subscription(
                msg_class, topic, functools.partial(self._on_message, topic), qos, raw=True)
            self.log(f'recording {topic} ({types[0]}, {len(publishers)} publisher(s), '
                     f'{qos.reliability.name.lower()}, {qos.durability.name.lower()})')

    def _refuse(self, topic: str, reason: str) -> None:
        self.refused[topic] = reason
        self.log(f'not recording {topic}: {reason}')

    def _on_message(self, topic: str, data: bytes) -> None:
        self.writer.write(topic, self.node.get_clock().now().nanoseconds, data)

    def close(self) -> None:
        """Stop recording (the writer is the caller's to close)."""
        self.node.destroy_timer(self._timer)
        for sub in self.subscriptions.values():
            self.node.destroy_subscription(sub)
        self.subscriptions.clear()
