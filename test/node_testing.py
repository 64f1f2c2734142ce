"""Helpers of the in-process node tests: private contexts, waiting on futures, test data."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import rclpy
from rclpy.context import Context
from rclpy.executors import Executor, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rclpy.task import Future
from sensor_msgs.msg import Image, PointCloud2
from std_msgs.msg import Header, UInt8MultiArray

from fmap_vpr.images import read_image
from fmap_vpr.positions import PositionFrame
from fmap_vpr.ros.qos import MASK_QOS, SENSOR_QOS

#: The node tests' UTM database frame: RobotCar's zone 30U, 2 km east of its usual origin.
UTM_FRAME = PositionFrame.utm(30, False, 622000.0, 5735500.0)
#: The backbone and layer of the node tests' extractor and databases (conftest.py).
TEST_BACKBONE, TEST_LAYER = 'mobilenet_v2', 'features.11.conv.0'


@contextlib.contextmanager
def private_context(domain_id: int | None = None) -> Iterator[Context]:
    """Yield an initialised private ``Context`` (optionally on ``domain_id``), then shut it."""
    context = Context()
    rclpy.init(context=context, domain_id=domain_id)
    try:
        yield context
    finally:
        context.try_shutdown()


@contextlib.contextmanager
def executor_with(context: Context, *nodes, executor_type=SingleThreadedExecutor
                  ) -> Iterator[Executor]:
    """Yield an executor of ``context`` spinning ``nodes``; destroy them afterwards.

    Every node the executor holds at the end is destroyed too (also those a test added
    later): a node left alive keeps its DDS participant, and its latched topics (masks)
    would reach the next test on the same domain.
    """
    executor = executor_type(context=context)
    for node in nodes:
        executor.add_node(node)
    try:
        yield executor
    finally:
        held = list(dict.fromkeys([*nodes, *executor.get_nodes()]))
        executor.shutdown(timeout_sec=5.0)
        for node in held:
            node.destroy_node()


def declared_parameters(node_class: type) -> set[str]:
    """Return the names of the parameters a (managed) node class declares.

    A managed node only declares its parameters at construction (no database needed).
    """
    with private_context() as context:
        node = node_class(context=context)
        try:
            return set(node.params.values)
        finally:
            node.destroy_node()


def spin_until(executor: Executor, condition: Callable[[], bool], timeout: float = 20.0,
               what: str = 'condition') -> None:
    """Spin ``executor`` until ``condition()`` holds; raise ``TimeoutError`` after ``timeout``.

    Each spin waits for the next event (message, timer, worker publication), it never sleeps.
    """
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise TimeoutError(f'timed out after {timeout:.0f} s waiting for {what}')
        executor.spin_once(timeout_sec=0.05)


def wait_for(executor: Executor, future: Future, timeout: float = 20.0,
             what: str = 'a message'):
    """Spin until ``future`` is done and return its result (``TimeoutError`` otherwise)."""
    executor.spin_until_future_complete(future, timeout_sec=timeout)
    if not future.done():
        raise TimeoutError(f'timed out after {timeout:.0f} s waiting for {what}')
    return future.result()


class Collector:
    """Subscription callback that stores messages and completes futures on demand."""

    def __init__(self) -> None:
        """Start empty."""
        self.messages: list = []
        self._waiters: list[tuple[int, Future]] = []

    def __call__(self, msg) -> None:
        """Store ``msg`` and complete the futures waiting for this many messages."""
        self.messages.append(msg)
        for count, future in list(self._waiters):
            if len(self.messages) >= count and not future.done():
                future.set_result(self.messages[count - 1])
                self._waiters.remove((count, future))

    def future(self, count: int | None = None) -> Future:
        """Return a future for the ``count``-th message (default: the next one)."""
        count = len(self.messages) + 1 if count is None else int(count)
        future = Future()
        if len(self.messages) >= count:
            future.set_result(self.messages[count - 1])
        else:
            self._waiters.append((count, future))
        return future


def header(seconds: float, frame_id: str = 'camera') -> Header:
    """Return a ``Header`` stamped ``seconds``."""
    h = Header(frame_id=frame_id)
    h.stamp.sec = int(seconds)
    h.stamp.nanosec = int(round((seconds - int(seconds)) * 1e9))
    return h


def gardens_point_images(folder: Path, indices) -> list[np.ndarray]:
    """Read Gardens Point images ``ImageNNN.jpg`` of ``folder`` as RGB arrays."""
    return [read_image(Path(folder) / f'Image{int(i):03d}.jpg') for i in indices]


def describe_cached(extractor, folder: Path, indices, cache: Path) -> np.ndarray:
    """Describe images of ``folder`` once, caching the (N, C, 5) array in ``cache`` (.npy)."""
    cache = Path(cache)
    if cache.is_file():
        return np.load(cache)
    pooled = extractor.describe(gardens_point_images(folder, indices))
    cache.parent.mkdir(parents=True, exist_ok=True)
    np.save(cache, pooled)
    return pooled


def nordland_map(shared_datasets: Path, extractor, real: int, winter: slice, references: int,
                 folder: Path) -> tuple[np.ndarray, np.ndarray]:
    """Real Nordland summer places then blends (``benchmarks/scale.py``), winter queries.

    Returns the unit float16 references (``references``, D; the first ``real`` summer
    frames first) and the flattened winter frames ``winter``; skips without the data.
    """
    import pytest

    from benchmarks.scale import write_references
    from fmap_vpr.describe import describe_paths
    from fmap_vpr.images import list_images
    from fmap_vpr.pooling import flatten_descriptors

    root = Path(shared_datasets) / 'nordland_tiny'
    if not root.is_dir():
        pytest.skip(f'no {root}')
    summer = list_images(root / 'summer')[:real]
    queries = list_images(root / 'winter')[winter]
    ref = flatten_descriptors(describe_paths(extractor, summer, progress=False))
    qry = flatten_descriptors(describe_paths(extractor, queries, progress=False))
    return np.load(write_references(ref, references, Path(folder) / 'refs.npy')), qry


def recognition_client(context: Context, image_qos: QoSProfile | int = SENSOR_QOS
                       ) -> tuple[Node, object, object, Collector]:
    """A client of a recognition node: image and mask publishers, a place_match collector.

    Returns ``(client node, image publisher, mask publisher, place_match Collector)``.
    """
    client = Node('client', context=context)
    image_pub = client.create_publisher(Image, 'image', image_qos)
    mask_pub = client.create_publisher(UInt8MultiArray, 'feature_mask', MASK_QOS)
    matches = Collector()
    client.create_subscription(PointCloud2, 'place_match', matches, 10)
    return client, image_pub, mask_pub, matches


def calibration_feeder(context: Context) -> tuple[Node, object, object, Collector]:
    """A feeder of a calibration node: image and route-pose publishers, a mask collector.

    Returns ``(feeder node, image publisher, pose publisher, feature_mask Collector)``.
    """
    from geometry_msgs.msg import PoseStamped

    feeder = Node('feeder', context=context)
    image_pub = feeder.create_publisher(Image, 'image', SENSOR_QOS)
    pose_pub = feeder.create_publisher(PoseStamped, 'position', 10)
    masks = Collector()
    feeder.create_subscription(UInt8MultiArray, 'feature_mask', masks, MASK_QOS)
    return feeder, image_pub, pose_pub, masks
