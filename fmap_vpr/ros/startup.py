"""Starting a node: the reference database and its extractor, CPU threads, ``main()``."""

from __future__ import annotations

import contextlib
import faulthandler
import signal
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import rclpy
from rclpy._rclpy_pybind11 import RCLError
from rclpy.executors import Executor, ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args

from fmap_vpr import lazy_torch
from fmap_vpr.backbones import resolve_layer
from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.errors import FmapVprError, StartupError
from fmap_vpr.extractor import FeatureExtractor
from fmap_vpr.pooling import Pooling
from fmap_vpr.rerank import RerankSettings, node_rerank
from fmap_vpr.ros.dds import apply_shm_profile
from fmap_vpr.threads import limit_threads, thread_budget


def load_reference_database(path: str, backbone: str = '', layer: str = '',
                            crop: Sequence[int] | None = None, pooling: str = ''
                            ) -> ReferenceDatabase:
    """Load the reference DB; raise StartupError if it is missing or was built otherwise.

    ``backbone``/``layer``/``pooling`` (empty = the DB's) and ``crop`` (None = the DB's) are
    checks: a DB built otherwise is refused. ``layer`` may be any of the DB's layers.
    """
    if not path:
        raise StartupError('parameter reference_db is not set (path of a reference '
                           'database built with "fmap-vpr build-db")')
    try:
        # Memory-mapped: a node holds the rows a frame reads, not a large map's descriptors.
        db = ReferenceDatabase.load(path, mmap=True)
        if backbone:
            db.check(backbone)
        if layer:
            want = resolve_layer(db.backbone, layer)
            if want not in db.layers:
                raise StartupError(f'reference database {path} holds layers '
                                   f'{", ".join(db.layers)}, parameter layer is {want}')
            db = db.for_layer(want)
        if pooling and Pooling.parse(pooling).name != db.pooling:
            raise StartupError(f'reference database {path} was built with {db.pooling} '
                               f'pooling, parameter pooling is {Pooling.parse(pooling).name}')
    except StartupError:
        raise
    except FmapVprError as exc:
        raise StartupError(str(exc)) from None
    db_crop = database_crop(db)
    if crop is not None and tuple(int(v) for v in crop) != db_crop:
        raise StartupError(f'reference database {path} was built with crop {db_crop}, '
                           f'parameter crop is {tuple(crop)}')
    return db


def database_crop(db: ReferenceDatabase) -> tuple[int, int]:
    """Return the [top, bottom] crop the database's images were described with."""
    top, bottom = (int(v) for v in db.metadata.get('crop', (0, 0)))
    return top, bottom


def make_query_extractor(db: ReferenceDatabase, weights: str = '', runtime: str = 'auto',
                         num_threads: int = 1, *, batch_size: int = 1,
                         check: bool = True, local_layer: str = '') -> FeatureExtractor:
    """Build (and warm up) the extractor that describes queries as ``db`` was described.

    Backbone, layer, crop, pooling (and its overlap) and zeroed maps (Filter Early, Match
    Late) are the DB's (for a multi-layer DB: the layer of this view); raises FmapVprError if
    the result would describe otherwise (weights, map count). ``check=False`` (describing
    the references again for a new mask, in batches) neither checks against ``db`` nor warms
    up. ``local_layer``: the graph also gives that layer's local descriptors (re-ranking).
    """
    zeroed = db.metadata.get('zeroed')
    crop = database_crop(db)
    extractor = FeatureExtractor(db.backbone, db.layer, weights=weights or None, crop=crop,
                                 overlap=bool(db.metadata.get('overlap', True)),
                                 batch_size=batch_size, runtime=runtime,
                                 num_threads=num_threads, pooling=db.pooling,
                                 zeroed=None if not zeroed else (zeroed['layer'],
                                                                 list(zeroed['maps'])),
                                 local_layer=local_layer or None)
    if not check:
        return extractor
    db.check_extractor(extractor.metadata())
    # Warm up (lazy allocations, first-call kernels) so the first camera frame is not
    # several times slower than the rest and does not push later frames out.
    h, w = extractor.input_size
    extractor.describe([np.zeros((h + sum(crop), w, 3), dtype=np.uint8)])
    return extractor


@dataclass(frozen=True)
class LoadedDatabase:
    """What a node starts from: the reference DB, its query extractor, the CPU threads.

    ``rerank``: the re-ranking the node's ``rerank`` parameter chose with this DB (None:
    plain matching); the extractor then gives the local descriptors too.
    """

    db: ReferenceDatabase
    extractor: FeatureExtractor
    threads: int
    rerank: RerankSettings | None = None


def load_database_and_extractor(node: Node, path: str, backbone: str, layer: str,
                                weights: str, crop: Sequence[int] | None,
                                num_threads: int = 0, runtime: str = 'auto', pooling: str = '',
                                rerank: str = 'never', index: str = 'auto',
                                feml: bool = False) -> LoadedDatabase:
    """Load the reference DB and the extractor it was built with; raise StartupError.

    See :func:`load_reference_database` and :func:`make_query_extractor`; limits torch and
    BLAS to the node's threads (:func:`fmap_vpr.threads.thread_budget`: 0 = all cores;
    :func:`fmap_vpr.threads.limit_threads`: the BLAS at 1) and logs what was loaded.
    ``rerank`` is the node's parameter (:func:`fmap_vpr.rerank.node_rerank`), ``index``
    its search (an approximate one does not re-rank; the calibration node, which has no
    such parameter, decides as a recognition node with the default ``auto`` does), ``feml``
    whether the node's masks are all Filter Early, Match Late ones.
    """
    db = load_reference_database(path, backbone, layer, crop, pooling)
    threads = limit_threads(thread_budget(num_threads))
    try:
        settings, said = node_rerank(rerank, db, index, feml)
    except FmapVprError as exc:
        raise StartupError(f'parameter rerank {rerank}: {exc}') from None
    try:
        extractor = make_query_extractor(db, weights, runtime, threads,
                                         local_layer=settings.layer if settings else '')
    except FmapVprError as exc:
        raise StartupError(str(exc)) from None
    node.get_logger().info(
        f'reference database {path}: {len(db)} places x {db.num_maps} maps of '
        f'{db.backbone}/{db.layer} (layers: {", ".join(db.layers)}), pooling {db.pooling}, '
        f'crop {database_crop(db)}, runtime '
        f'{extractor.runtime.name if extractor.runtime is not None else runtime} '
        f'({threads} threads), '
        f'positions '
        f'{"in frame " + repr(db.frame_id) if db.has_positions else "none (route indices)"}, '
        f'fingerprint {db.fingerprint}')
    node.get_logger().info(said)
    return LoadedDatabase(db, extractor, threads, settings)


def load_torch_after_start(node: Node, threads: int) -> None:
    """Import torch in the background once ``node`` is ready (it started without it).

    A node on OpenVINO with its compiled model cached starts without torch (about 3 s of
    imports, :mod:`fmap_vpr.lazy_torch`) and resizes frames in numpy meanwhile: the same
    bytes, about ten times slower. Once torch is in, the resize runs its kernel and torch
    gets the node's ``threads``. Nothing happens where torch is loaded already.
    """
    def loaded() -> None:
        limit_threads(threads)
        with contextlib.suppress(Exception):  # the node may be gone by now: only a log line
            if lazy_torch.load_error is not None:
                node.get_logger().warning(
                    f'torch failed to load in the background ({lazy_torch.load_error!r}): '
                    'frames stay resized in numpy (the same result, about 7 ms per 960x540 '
                    'frame)')
            else:
                node.get_logger().info(
                    f'torch loaded in the background in {lazy_torch.load_seconds:.1f} s: '
                    'frames are resized with its kernel from now on')

    if lazy_torch.load_in_background(then=loaded) is not None:
        node.get_logger().info(
            'started without torch (OpenVINO from the model cache): importing it in the '
            'background; until then frames are resized in numpy (the same result, slower)')


#: Values of the nodes' ``executor`` parameter: how the process waits for messages.
EXECUTORS = ('single_threaded', 'events')


def make_executor(kind: str) -> Executor:
    """Return the executor ``kind`` (one of :data:`EXECUTORS`) names.

    ``events`` is rclpy's EventsExecutor (C++, experimental in Jazzy): per message it costs
    the process less than half the CPU of the SingleThreadedExecutor, which rebuilds its
    wait set in Python each time.
    """
    if kind == 'events':
        from rclpy.experimental import EventsExecutor
        return EventsExecutor()
    if kind == 'single_threaded':
        return SingleThreadedExecutor()
    raise FmapVprError(f'executor must be one of {", ".join(EXECUTORS)}, got {kind!r}')


#: Seconds between checks for a stop request while spinning (a signal handler only sets it).
SIGNAL_POLL_S = 0.1
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class StopRequest:
    """SIGINT / SIGTERM handling of a node process.

    While the node starts a signal interrupts (KeyboardInterrupt: nothing to shut down yet);
    once it runs, a signal only sets :attr:`requested` and the spin loop ends after the
    callback in hand, so no exception ever lands inside a callback or a lock.
    """

    def __init__(self) -> None:
        self.requested = False
        self._saved = {sig: signal.getsignal(sig) for sig in STOP_SIGNALS}

    def _interrupt(self, signum: int, _frame: object) -> None:
        raise KeyboardInterrupt(signal.Signals(signum).name)

    def _flag(self, _signum: int, _frame: object) -> None:
        self.requested = True

    def interrupt_on_signals(self) -> None:
        """Raise KeyboardInterrupt on SIGINT / SIGTERM."""
        for sig in STOP_SIGNALS:
            signal.signal(sig, self._interrupt)

    def flag_on_signals(self) -> None:
        """Only note SIGINT / SIGTERM in :attr:`requested`."""
        for sig in STOP_SIGNALS:
            signal.signal(sig, self._flag)

    def restore(self) -> None:
        """Give the signals back their handlers from before."""
        for sig, handler in self._saved.items():
            signal.signal(sig, handler if handler is not None else signal.SIG_DFL)


def run_node(factory: Callable[[], Node], name: str, args: list[str] | None = None,
             managed: Callable[[], Node] | None = None) -> int:
    """Run a node until Ctrl-C / SIGTERM; return the process exit code.

    Applies the shipped Fast DDS profile first. With ``--managed`` among the arguments
    before ``--ros-args`` the ``managed`` (lifecycle) factory is used: the node then waits
    for its lifecycle transitions. A :class:`StartupError` (or any FmapVprError) raised
    while constructing the node is logged as one line and gives exit code 1; Ctrl-C and
    SIGTERM end the node cleanly with code 0.
    """
    dds = apply_shm_profile()
    # `kill -USR1 <pid>` prints every thread's stack (where a hung node waits).
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    argv = list(sys.argv if args is None else args)
    user_args = [a for a in remove_ros_args(argv)[1:] if a]  # launch may pass ''
    unknown = [a for a in user_args if a != '--managed' or managed is None]
    if unknown:
        print(f'{name}: unknown arguments {unknown} (use --ros-args -p name:=value'
              + (', or --managed' if managed is not None else '') + ')', file=sys.stderr)
        return 2
    if '--managed' in user_args and managed is not None:
        factory = managed
    node = executor = None
    stop = StopRequest()
    try:
        # Our own signal handlers, not rclpy's: its chained Python handler raises
        # KeyboardInterrupt at whatever line the main thread is on; one raised between a
        # lock's acquire and its ``with`` block leaves the lock held for the shutdown to
        # wait on (most likely why a calibration node hung on Ctrl-C in a suite run).
        rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
        stop.interrupt_on_signals()  # while the node starts: abandon the start
        try:
            node = factory()
        except FmapVprError as exc:
            rclpy.logging.get_logger(name).fatal(f'cannot start: {exc}')
            return 1
        # The node says it is ready while it is built: from here a signal only flags the
        # stop (one raised inside the executor's constructor would leave it half made).
        stop.flag_on_signals()  # while it runs: finish the callback in hand, then stop
        kind = (node.get_parameter('executor').value if node.has_parameter('executor')
                else EXECUTORS[0])
        executor = make_executor(kind)
        executor.add_node(node)
        node.get_logger().info(dds.reason)
        node.get_logger().info(f'spinning with the {kind} executor')
        while not stop.requested and rclpy.ok():
            executor.spin_once(timeout_sec=SIGNAL_POLL_S)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        if rclpy.ok():
            raise
        # A signal shut the context down while the node was starting: not an error.
    finally:
        stop.restore()  # a second Ctrl-C while shutting down interrupts as usual
        if executor is not None:
            executor.shutdown()
        if node is not None:
            node.destroy_node()
        with contextlib.suppress(RCLError):
            rclpy.try_shutdown()
    return 0
