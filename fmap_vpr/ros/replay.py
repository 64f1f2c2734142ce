"""Replaying a query bag through the real nodes on real topics, in two phases.

1. :meth:`Replay.calibrate`: the query bag's frames and every position topic (poses and
   GPS, on their recorded topics) go to the calibration node, which uses its own
   configured position source and topic, until it publishes the mask (latched, RELIABLE +
   TRANSIENT_LOCAL).
2. :meth:`Replay.recognise`: two recognition nodes, ``/baseline`` (all maps, never sees a
   mask) and ``/filtered`` (started after the mask, so it gets it as a late joiner),
   receive the test frames in lock-step (a frame is published again until both answered,
   so nothing is dropped) and their ``place_match`` outputs are recorded. Optionally a
   third, ``/decision`` (the node's default decision rule, which keeps a sequence of
   frames), gets each frame once on a topic of its own, so that a frame published again
   for the other two never enters its sequence twice.

Images are published on the bag's own image topic; the nodes' ``image`` is remapped to it
(for a CompressedImage topic ``<base>/compressed``, to ``<base>``, the image_transport
convention the nodes follow). Nodes start through
:class:`fmap_vpr.ros.launcher.NodeLauncher`: in this process or as separate processes, with
the same parameters.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import rclpy
from rclpy.context import Context
from rclpy.executors import MultiThreadedExecutor
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import UInt8MultiArray

from fmap_vpr.bags import messages as m
from fmap_vpr.bags.reader import iter_raw, open_bag
from fmap_vpr.errors import FmapVprError
from fmap_vpr.matching import PlaceMatch
from fmap_vpr.position_messages import POSITION_SOURCES
from fmap_vpr.ros.dds import apply_shm_profile
from fmap_vpr.ros.launcher import NodeLauncher
from fmap_vpr.ros.place_match import decode_place_match
from fmap_vpr.ros.player import message_class
from fmap_vpr.ros.qos import MASK_QOS, OUTPUT_QOS, POSITION_QOS, SENSOR_QOS

#: The mask topic the nodes are remapped onto.
MASK_TOPIC = '/feature_mask'
#: The decision node's own image topic (base name), and how long it may take to answer
#: before its frame counts as lost and is published again.
DECISION_IMAGE = '/decision/image'
DECISION_RETRY_S = 5.0


@dataclass
class QueryBag:
    """The messages of a query bag the replay needs, as serialised bytes.

    ``frames`` are (header stamp ns, image bytes) in bag order on ``image_topic``;
    ``positions`` maps a topic (pose, odometry or GPS) to its message type and (stamp ns,
    bytes) messages.
    """

    image_type: str
    frames: list[tuple[int, bytes]]
    positions: dict[str, tuple[str, list[tuple[int, bytes]]]] = field(default_factory=dict)
    image_topic: str = m.IMAGE_TOPIC

    @classmethod
    def read(cls, path: str | Path) -> QueryBag:
        """Read the image topic (``/camera/image_raw`` first) and every position topic."""
        with open_bag(path) as reader:
            conns = list(reader.connections)
            images = [c for c in conns if c.msgtype in m.IMAGE_TYPES]
            if not images:
                raise FmapVprError(f'query bag {path} has no image topic')
            image = next((c for c in images if c.topic == m.IMAGE_TOPIC), None) or \
                next((c for c in images if c.topic == m.COMPRESSED_TOPIC), images[0])
            wanted = [c for c in conns if c.msgtype in m.POSITION_TYPES]
            bag = cls(image.msgtype, [], image_topic=image.topic)
            for conn, _, raw in iter_raw(reader, [image, *wanted]):
                stamp = m.stamp_ns_of(m.deserialize(raw, conn.msgtype))
                if conn.topic == image.topic:
                    bag.frames.append((stamp, bytes(raw)))
                else:
                    bag.positions.setdefault(conn.topic, (conn.msgtype, []))[1].append(
                        (stamp, bytes(raw)))
        return bag

    @property
    def compressed(self) -> bool:
        """Whether the images are ``CompressedImage``."""
        return self.image_type == m.COMPRESSED_IMAGE

    def image_remap(self) -> tuple[str, dict[str, Any]]:
        """Return the nodes' ``image`` remapping and the parameters that go with it.

        Raw images: ``image:=<topic>``. CompressedImage on ``<base>/compressed`` (what our
        converters write): ``image:=<base>`` with the image_transport suffix; on any other
        topic: ``image:=<topic>`` with ``compressed_suffix: ''``.
        """
        if not self.compressed:
            return self.image_topic, {'image_type': 'raw'}
        if self.image_topic.endswith('/compressed'):
            return self.image_topic[:-len('/compressed')], {'image_type': 'compressed',
                                                            'compressed_suffix': '/compressed'}
        return self.image_topic, {'image_type': 'compressed', 'compressed_suffix': ''}

    def position_topic_for(self, source: str, configured: str) -> str:
        """Return the bag topic a calibration node with position_source ``source`` hears.

        The configured ``position_topic`` (made absolute) when the bag has it with the
        source's type; else the bag's only topic of that type; else FmapVprError naming
        what the bag has. The node's source is never changed.
        """
        msgtype = POSITION_SOURCES[source]
        name = configured if configured.startswith('/') else '/' + configured
        if self.positions.get(name, ('',))[0] == msgtype:
            return name
        same = [t for t, (kind, _) in self.positions.items() if kind == msgtype]
        if len(same) == 1:
            return same[0]
        have = ', '.join(f'{t} ({kind})' for t, (kind, _) in self.positions.items()) or 'none'
        raise FmapVprError(f'the calibration node takes position_source {source} ({msgtype}) '
                           f'on {configured}; the query bag has no such topic '
                           f'{"(several of that type)" if same else ""} (it has: {have})')


class _Recorder:
    """Collects decoded ``place_match`` messages per image stamp (ns)."""

    def __init__(self, node: rclpy.node.Node, topic: str) -> None:
        self.results: dict[int, list[PlaceMatch]] = {}
        self.cond = threading.Condition()
        self.sub = node.create_subscription(PointCloud2, topic, self._on_msg, OUTPUT_QOS)

    def _on_msg(self, msg: PointCloud2) -> None:
        stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        matches = decode_place_match(msg)
        with self.cond:
            self.results[stamp] = matches
            self.cond.notify_all()

    def wait_for(self, stamp: int, timeout: float) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: stamp in self.results, timeout)


@dataclass
class RecognitionRecord:
    """What the two recognition nodes published for the test frames."""

    stamps: list[int]
    baseline: dict[int, list[PlaceMatch]]
    filtered: dict[int, list[PlaceMatch]]
    republished: int
    seconds: float
    decision: dict[int, list[PlaceMatch]] = field(default_factory=dict)


class Replay:
    """A driver node publishing a query bag's messages to nodes it starts (context manager)."""

    def __init__(self, query: QueryBag, processes: bool = False,
                 log_dir: str | Path | None = None) -> None:
        apply_shm_profile()
        self.query = query
        self.context = Context()
        rclpy.init(context=self.context, args=[])
        self.executor = MultiThreadedExecutor(num_threads=4, context=self.context)
        self.driver = rclpy.create_node('fmap_vpr_replay', context=self.context)
        self.executor.add_node(self.driver)
        self.launcher = NodeLauncher(self.context, self.executor, processes, log_dir)
        self.image_pub = self.driver.create_publisher(message_class(query.image_type),
                                                      query.image_topic, SENSOR_QOS)
        self.image_base, self.image_params = query.image_remap()
        self.position_pubs = {topic: self.driver.create_publisher(message_class(msgtype),
                                                                  topic, POSITION_QOS)
                              for topic, (msgtype, _) in query.positions.items()}
        self.mask_event = threading.Event()
        self.driver.create_subscription(UInt8MultiArray, MASK_TOPIC,
                                        lambda msg: self.mask_event.set(), MASK_QOS)
        self._spin = threading.Thread(target=self.executor.spin, daemon=True)
        self._spin.start()

    def __enter__(self) -> Replay:
        """Return self."""
        return self

    def __exit__(self, *exc: object) -> None:
        """Stop every node and the driver."""
        self.close()

    def close(self) -> None:
        """Stop the nodes, the executor and the context."""
        self.launcher.close()
        self.executor.shutdown()
        self.driver.destroy_node()
        self.context.try_shutdown()
        self._spin.join(5)

    def _wait_subscribers(self, publisher: Any, count: int, what: str,
                          timeout: float = 120.0) -> None:
        deadline = time.monotonic() + timeout
        while publisher.get_subscription_count() < count:
            if time.monotonic() > deadline:
                raise FmapVprError(f'{what} did not subscribe within {timeout:.0f} s')
            self.launcher.check_alive()
            time.sleep(0.05)

    def calibrate(self, params: Mapping[str, Any], rate: float, timeout: float,
                  mask_path: Path, log: Callable[[str], object] | None = None) -> float:
        """Play frames to a calibration node until the mask arrives; return the seconds.

        The node keeps its configured ``position_source`` and ``position_topic``
        (:meth:`QueryBag.position_topic_for` says which bag topic that is; it is remapped
        only when the bag names it otherwise). Frames are played at ``rate`` Hz, each after
        the positions stamped up to it (GPS is slower than the camera), until the mask
        arrives or the bag ends.
        """
        source = str(params.get('position_source', 'pose'))
        node_topic = str(params.get('position_topic', 'position'))
        position_topic = self.query.position_topic_for(source, node_topic)
        remaps = [f'image:={self.image_base}', f'feature_mask:={MASK_TOPIC}']
        if position_topic != (node_topic if node_topic.startswith('/') else '/' + node_topic):
            remaps.append(f'{node_topic}:={position_topic}')
            if log is not None:
                log(f'calibration node: {source} on {node_topic} remapped to the bag\'s '
                    f'{position_topic}')
        t0 = time.monotonic()
        self.launcher.start('calibration_node', '/', {**params, **self.image_params}, remaps)
        self._wait_subscribers(self.image_pub, 1, 'the calibration node')
        self._wait_subscribers(self.position_pubs[position_topic], 1, 'the calibration node')
        time.sleep(0.5)  # let discovery settle both ways before the first frame
        positions = sorted((stamp, topic, raw) for topic, (_, msgs) in
                           self.query.positions.items() for stamp, raw in msgs)
        period = 1.0 / rate if rate > 0 else 0.0
        k = 0
        for stamp, raw in self.query.frames:
            if self.mask_event.is_set():
                break
            # Every position up to this frame's stamp goes first (GPS may be slower).
            while k < len(positions) and positions[k][0] <= stamp:
                self.position_pubs[positions[k][1]].publish(positions[k][2])
                k += 1
            self.image_pub.publish(raw)
            time.sleep(period)
        for _, topic, raw in positions[k:k + 10]:  # the next positions decide the last pairs
            self.position_pubs[topic].publish(raw)
        if not self.mask_event.wait(timeout):
            self.launcher.check_alive()
            raise FmapVprError(f'the calibration node published no mask within {timeout:.0f} '
                               's: see its log')
        deadline = time.monotonic() + 10
        while not mask_path.is_file() and time.monotonic() < deadline:
            time.sleep(0.05)
        return time.monotonic() - t0

    def recognise(self, params: Mapping[str, Any], test_frames: Sequence[tuple[int, bytes]],
                  timeout: float, decision_params: Mapping[str, Any] | None = None
                  ) -> RecognitionRecord:
        """Feed ``test_frames`` in lock-step to a baseline and a filtered recognition node.

        With ``decision_params`` a third node, ``/decision`` (with the mask), gets every
        frame once on its own image topic (again only if it has not answered within
        :data:`DECISION_RETRY_S`: the frame was lost, not slow).
        """
        t0 = time.monotonic()
        baseline = _Recorder(self.driver, '/baseline/place_match')
        filtered = _Recorder(self.driver, '/filtered/place_match')
        decision = None
        if decision_params is not None:
            decision = _Recorder(self.driver, '/decision/place_match')
            topic = DECISION_IMAGE + self.image_params.get('compressed_suffix', '')
            decision_pub = self.driver.create_publisher(message_class(self.query.image_type),
                                                        topic, SENSOR_QOS)
            self.launcher.start('recognition_node', '/decision',
                                {**decision_params, **self.image_params,
                                 'wait_for_mask': True},
                                [f'image:={DECISION_IMAGE}', f'feature_mask:={MASK_TOPIC}'])
            self._wait_subscribers(decision_pub, 1, 'the decision node')
        self.launcher.start('recognition_node', '/baseline',
                            {**params, **self.image_params, 'wait_for_mask': False},
                            [f'image:={self.image_base}', 'feature_mask:=/baseline/no_mask'])
        self.launcher.start('recognition_node', '/filtered',
                            {**params, **self.image_params, 'wait_for_mask': True},
                            [f'image:={self.image_base}', f'feature_mask:={MASK_TOPIC}'])
        self._wait_subscribers(self.image_pub, 3, 'the calibration and recognition nodes')
        time.sleep(0.5)
        stamps, republished = [], 0
        for stamp, raw in test_frames:
            for attempt in range(max(1, int(timeout))):
                republished += attempt > 0
                self.image_pub.publish(raw)
                if baseline.wait_for(stamp, 1.0) and filtered.wait_for(stamp, 1.0):
                    break
                self.launcher.check_alive()
            else:
                raise FmapVprError(f'no place_match for the frame stamped {stamp} ns within '
                                   f'{timeout:.0f} s')
            if decision is not None:
                for attempt in range(max(1, int(timeout / DECISION_RETRY_S))):
                    republished += attempt > 0
                    if attempt == 0 or stamp not in decision.results:
                        decision_pub.publish(raw)
                    if decision.wait_for(stamp, DECISION_RETRY_S):
                        break
                    self.launcher.check_alive()
                else:
                    raise FmapVprError(f'the decision node did not answer the frame stamped '
                                       f'{stamp} ns within {timeout:.0f} s')
            stamps.append(stamp)
        return RecognitionRecord(stamps, baseline.results, filtered.results, republished,
                                 time.monotonic() - t0,
                                 {} if decision is None else decision.results)
