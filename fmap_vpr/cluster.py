"""Describing images on a Ray cluster: the same descriptors as one process, batch by batch.

:class:`RayDescriber` stands in for an extractor in :func:`fmap_vpr.describe.describe_stream`
(and its bag and multi-layer forms): each Ray worker (an actor) builds its own extractor from
the same settings, the driver reads and decodes the images and sends batches of the
extractor's batch size round the workers, and the results come back in input order. Each
batch is what the plain run would describe as one batch, so the database is the same.

A worker that dies (its process killed, its node lost) is restarted and its batches sent
again (``max_restarts`` / ``max_task_retries``); a batch that still fails raises, and the
caller writes nothing (databases are written only whole, atomically).

``address`` is ``'local'`` (a Ray cluster of ``workers`` CPUs started for the run and
stopped after it; a process already connected to Ray uses that one) or the address of a
running cluster (``ray start --head`` on one machine,
``ray start --address HEAD:6379`` on the others; docs/cluster.md).
"""

from __future__ import annotations

import contextlib
import os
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


def _ray() -> Any:  # the module, imported only for a cluster run
    try:
        import ray
    except ImportError as exc:  # pragma: no cover - ray is a pinned dependency
        raise FmapVprError(f'--ray needs the ray package ({exc})') from None
    return ray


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
        self._local = address == 'local'
        self._started = False
        if not ray.is_initialized():
            if self._local:
                ray.init(num_cpus=workers or os.cpu_count() or 1, include_dashboard=False,
                         logging_level='warning', log_to_driver=False)
            else:
                ray.init(address=address, logging_level='warning', log_to_driver=False)
            self._started = True
        self._extractor = factory()
        free = ray.available_resources().get('CPU', 0.0)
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
