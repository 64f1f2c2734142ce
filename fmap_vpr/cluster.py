"""Work on a Ray cluster: describing images batch by batch, and independent tasks.

:class:`RayDescriber` stands in for an extractor in :func:`fmap_vpr.describe.describe_stream`
(and its bag and multi-layer forms): each Ray worker (an actor) builds its own extractor from
the same settings, the driver reads and decodes the images and sends batches of the
extractor's batch size round the workers, and the results come back in input order. Each
batch is what the plain run would describe as one batch, so the database is the same.

A worker that dies (its process killed, its node lost) is restarted and its batches sent
again (``max_restarts`` / ``max_task_retries``); a batch that still fails raises, and the
caller writes nothing (databases are written only whole, atomically).

:func:`map_tasks` runs independent calls (the layer sweep of ``make results``: one task per
layer and pairing) as Ray tasks, in input order, with the same retries.

``address`` is ``'local'`` (a Ray cluster of ``workers`` CPUs started for the run and
stopped after it; a process already connected to Ray uses that one) or the address of a
running cluster (``ray start --head`` on one machine,
``ray start --address HEAD:6379`` on the others; docs/cluster.md).
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from fmap_vpr.errors import FmapVprError

if TYPE_CHECKING:
    from fmap_vpr.extractor import FeatureExtractor

#: Restarts of a dead worker, and resubmissions of its batches, before the run fails.
RETRIES = 3
#: Batches in flight per worker (the driver decodes ahead, the object store holds them).
IN_FLIGHT = 2
#: Task arguments of at least this many bytes (arrays) are put in the object store once.
SHARE_BYTES = 1 << 20
#: Seconds to wait for CPUs that stopped workers still hold (Ray frees them asynchronously).
FREE_CPU_WAIT_S = 30.0


def _ray() -> Any:  # the module, imported only for a cluster run
    try:
        import ray
    except ImportError as exc:  # pragma: no cover - ray is a pinned dependency
        raise FmapVprError(f'--ray needs the ray package ({exc})') from None
    return ray


def connect(address: str, workers: int | None = None) -> bool:
    """Join the Ray cluster at ``address``, or start a local one of ``workers`` CPUs.

    Returns True when this call started (or joined) it and must :func:`disconnect`; a
    process already connected to Ray keeps that connection (False).
    """
    ray = _ray()
    if ray.is_initialized():
        return False
    if address == 'local':
        ray.init(num_cpus=workers or os.cpu_count() or 1, include_dashboard=False,
                 logging_level='warning', log_to_driver=False)
    else:
        ray.init(address=address, logging_level='warning', log_to_driver=False)
    return True


def _free_cpus(needed: float) -> float:
    """Return the cluster's free CPUs, waiting up to FREE_CPU_WAIT_S for ``needed`` of them.

    The workers of a run that just ended (``ray.kill``) release their CPUs a moment later;
    a cluster with fewer CPUs in all than ``needed`` is answered at once.
    """
    ray = _ray()
    deadline = time.monotonic() + FREE_CPU_WAIT_S
    free = float(ray.available_resources().get('CPU', 0.0))
    total = float(ray.cluster_resources().get('CPU', 0.0))
    while free < needed <= total and time.monotonic() < deadline:
        time.sleep(0.1)
        free = float(ray.available_resources().get('CPU', 0.0))
    return free


@contextlib.contextmanager
def session(address: str, workers: int | None = None) -> Iterator[None]:
    """Keep one Ray connection (:func:`connect`) for the runs inside the block."""
    started = connect(address, workers)
    try:
        yield
    finally:
        if started:
            _ray().shutdown()


def _call(fn: Callable[..., Any], *args: Any) -> Any:
    """Run one task of :func:`map_tasks` on a worker."""
    return fn(*args)


def map_tasks(fn: Callable[..., Any], items: Sequence[Any], address: str = 'local',
              workers: int | None = None, cpus_per_task: float = 1.0,
              log: Callable[[str], object] | None = None, label: str = 'task',
              ship_module: bool = False) -> list[Any]:
    """Return ``[fn(item) for item in items]`` computed as Ray tasks, in input order.

    A tuple item is unpacked into the arguments; arrays of :data:`SHARE_BYTES` or more are
    put in the object store once, however many tasks take them. ``fn`` and the items are
    pickled to the workers (``fn`` must be importable there, or defined in the script that
    runs). A task whose worker dies is run again, up to :data:`RETRIES` times; an exception
    raised by ``fn`` itself is not retried: it stops the run (the tasks still queued are cancelled)
    and is raised as :class:`~fmap_vpr.errors.FmapVprError`. ``log`` gets a progress line
    as each task comes back. ``ship_module``: ``fn``'s module is sent by value (a script,
    e.g. ``scripts/results.py``, that the workers cannot import).
    """
    ray = _ray()
    if ship_module and fn.__module__ != '__main__':  # __main__ always goes by value
        import ray.cloudpickle

        ray.cloudpickle.register_pickle_by_value(sys.modules[fn.__module__])
    started = connect(address, workers)
    try:
        remote = ray.remote(num_cpus=cpus_per_task, max_retries=RETRIES)(_call)
        stored: dict[int, Any] = {}

        def put(value: Any) -> Any:  # a large array shared by tasks goes to the store once
            if isinstance(value, np.ndarray) and value.nbytes >= SHARE_BYTES:
                if id(value) not in stored:
                    stored[id(value)] = ray.put(value)
                return stored[id(value)]
            return value

        fn_ref = ray.put(fn)
        refs = [remote.remote(fn_ref, *(put(a) for a in (item if isinstance(item, tuple)
                                                          else (item,))))
                for item in items]
        if log is not None:
            log(f'ray: {len(refs)} {label}s on {ray.cluster_resources().get("CPU", 0):g} '
                f'CPUs of {len(ray.nodes())} node(s) ({address})')
        position = {ref: k for k, ref in enumerate(refs)}
        out: list[Any] = [None] * len(refs)
        waiting = list(refs)
        try:
            while waiting:
                done, waiting = ray.wait(waiting, num_returns=1)
                out[position[done[0]]] = ray.get(done[0])
                if log is not None:
                    log(f'ray: {len(refs) - len(waiting)}/{len(refs)} {label}s done')
        except ray.exceptions.RayError as exc:
            for ref in waiting:
                with contextlib.suppress(Exception):
                    ray.cancel(ref)
            raise FmapVprError(f'a Ray {label} failed (a lost worker is retried {RETRIES} '
                               f'times): {exc}') from None
        return out
    finally:
        if started:
            ray.shutdown()


class _Worker:
    """One extractor on a Ray worker (wrapped by ``ray.remote`` in :class:`RayDescriber`)."""

    def __init__(self, factory: Callable[[], FeatureExtractor]) -> None:
        self.extractor = factory()

    def describe(self, batch: list[np.ndarray]) -> np.ndarray:
        return self.extractor.describe(batch)

    def describe_layers(self, batch: list[np.ndarray], layers: Sequence[str]) -> dict[str, Any]:
        return self.extractor.describe_layers(batch, layers)

    def pid(self) -> int:
        return os.getpid()


class RayDescriber:
    """An extractor's stand-in that describes batches on Ray workers.

    ``factory`` builds the extractor (called once here, for its metadata, and once per
    worker; it must be picklable, e.g. a :func:`functools.partial`). ``workers`` is the
    number of workers (default: the cluster's CPUs), each given ``cpus_per_worker``.
    Use as a context manager: leaving it stops the workers (and a local cluster).
    """

    def __init__(self, factory: Callable[[], FeatureExtractor], address: str = 'local',
                 workers: int | None = None, cpus_per_worker: float = 1.0,
                 log: Callable[[str], object] | None = None) -> None:
        """Connect to (or start) the cluster and start the workers."""
        ray = _ray()
        self._started = connect(address, workers)
        self._extractor = factory()
        free = _free_cpus(workers * cpus_per_worker if workers else 0.0)
        count = workers or max(1, int(free // cpus_per_worker))
        if count * cpus_per_worker > free:  # the workers would wait for CPUs for ever
            self.workers = []
            self.close()
            raise FmapVprError(f'the Ray cluster has {free:g} free CPUs, {count} workers of '
                               f'{cpus_per_worker:g} CPUs need {count * cpus_per_worker:g}')
        actor = ray.remote(num_cpus=cpus_per_worker, max_restarts=RETRIES,
                           max_task_retries=RETRIES)(_Worker)
        self.workers = [actor.remote(factory) for _ in range(count)]
        if log is not None:
            log(f'ray: {count} workers on {len(ray.nodes())} node(s) ({address})')

    def __enter__(self) -> RayDescriber:
        """Return self."""
        return self

    def __exit__(self, *exc: object) -> None:
        """Stop the workers, and the cluster if this run started it."""
        self.close()

    def close(self) -> None:
        """Stop the workers, and the cluster if this run started it."""
        ray = _ray()
        for w in self.workers:
            ray.kill(w)
        self.workers = []
        if self._started:
            ray.shutdown()
            self._started = False

    # What describe_stream reads of an extractor.
    @property
    def backbone(self) -> str:
        """Return the extractor's backbone."""
        return self._extractor.backbone

    @property
    def layer(self) -> str:
        """Return the extractor's layer."""
        return self._extractor.layer

    @property
    def num_maps(self) -> int:
        """Return the extractor's map count."""
        return self._extractor.num_maps

    @property
    def batch_size(self) -> int:
        """Return the extractor's batch size (each worker describes batches of it)."""
        return self._extractor.batch_size

    @property
    def runtime(self) -> object:
        """Return the extractor's runtime (what its workers run)."""
        return self._extractor.runtime

    def metadata(self) -> dict[str, Any]:
        """Return the extractor's metadata (the workers' are the same)."""
        return self._extractor.metadata()

    def describe(self, images: Sequence[np.ndarray]) -> np.ndarray:
        """Describe one batch on a worker (prefer :meth:`map_batches`)."""
        return next(self.map_batches([list(images)]))

    def describe_layers(self, images: Sequence[np.ndarray],
                        layers: Sequence[str]) -> dict[str, np.ndarray]:
        """Describe one batch at several layers on a worker."""
        return next(self.map_batches([list(images)], layers))

    def worker_pids(self) -> list[int]:
        """Return the process ids of the workers (tests kill one)."""
        ray = _ray()
        pids: list[int] = ray.get([w.pid.remote() for w in self.workers])
        return pids

    def map_batches(self, batches: Iterable[list[np.ndarray]],
                    layers: Sequence[str] | None = None) -> Iterator[Any]:
        """Describe ``batches`` round the workers; yield the results in input order."""
        ray = _ray()
        pending: deque[Any] = deque()
        limit = IN_FLIGHT * len(self.workers)
        try:
            for k, batch in enumerate(batches):
                w = self.workers[k % len(self.workers)]
                pending.append(w.describe.remote(batch) if layers is None
                               else w.describe_layers.remote(batch, list(layers)))
                if len(pending) >= limit:
                    yield ray.get(pending.popleft())
            while pending:
                yield ray.get(pending.popleft())
        except ray.exceptions.RayError as exc:
            raise FmapVprError(f'a Ray worker could not describe a batch (a lost worker is '
                               f'retried {RETRIES} times): {exc}') from None
        finally:  # a failed or abandoned run: drop the batches still queued
            for ref in pending:
                with contextlib.suppress(Exception):
                    ray.cancel(ref)
