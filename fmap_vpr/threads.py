"""CPU threads: one budget for torch's intra-op pool and numpy's BLAS (OpenBLAS) pool.

A node on a small robot computer gives the network ``n`` threads and leaves the rest to DDS
and image decoding. numpy's bundled OpenBLAS otherwise starts a thread per core for every
matrix product (the matcher's similarities) and its idle threads spin: on 2 cores that spin
took a whole core from a recognition node at 30 Hz (154% CPU, 51 ms CPU per frame).
"""

from __future__ import annotations

import ctypes
import functools
import os
import sys
from pathlib import Path

from fmap_vpr import lazy_torch

#: Entry points that set the pool size of an OpenBLAS build (numpy's wheels: scipy_openblas).
_OPENBLAS_SETTERS = ('scipy_openblas_set_num_threads64_', 'scipy_openblas_set_num_threads',
                     'openblas_set_num_threads64_', 'openblas_set_num_threads')
_OPENBLAS_GETTERS = ('scipy_openblas_get_num_threads64_', 'scipy_openblas_get_num_threads',
                     'openblas_get_num_threads64_', 'openblas_get_num_threads')


def available_cores() -> int:
    """Return the cores this process may run on (its affinity), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def thread_budget(requested: int) -> int:
    """Return the thread count for ``requested``: itself if >= 1, 0 = all cores.

    All cores, not all but one for DDS: once the BLAS stopped spinning (:func:`limit_threads`)
    a node with 2 network threads on 2 cores answered 99.3% of 960x540 frames at 60 Hz
    (p95 31 ms) against 93.0% (p95 40 ms) with 1, and two such nodes at 30 Hz 99% against 86%
    (the ``benchmarks/ros_e2e.py`` node runs).
    """
    if requested > 0:
        return int(requested)
    return available_cores()


@functools.cache
def _openblas_libraries() -> tuple[tuple[ctypes.CDLL, str, str], ...]:
    """Return every loaded OpenBLAS (numpy's, OpenCV's own) with its setter and getter."""
    import numpy  # noqa: F401 - numpy loads its BLAS; find that very library

    try:
        maps = Path('/proc/self/maps').read_text()
    except OSError:
        return ()
    paths = dict.fromkeys(fields[5] for fields in (line.split(maxsplit=5)
                                                    for line in maps.splitlines())
                          if len(fields) == 6 and 'openblas' in Path(fields[5]).name.lower())
    found = []
    for path in paths:
        try:
            lib = ctypes.CDLL(path)  # already loaded: the same handle, nothing new runs
        except OSError:
            continue
        setter = next((s for s in _OPENBLAS_SETTERS if hasattr(lib, s)), None)
        getter = next((g for g in _OPENBLAS_GETTERS if hasattr(lib, g)), None)
        if setter and getter:
            found.append((lib, setter, getter))
    return tuple(found)


def blas_threads() -> dict[str, int]:
    """Return the thread count of each loaded OpenBLAS, by file name (empty: none found)."""
    return {Path(lib._name).name: int(getattr(lib, getter)())
            for lib, _, getter in _openblas_libraries()}


def limit_threads(threads: int, blas: int = 1) -> int:
    """Use ``threads`` (>= 1) threads in torch and ``blas`` in numpy's BLAS; return ``threads``.

    The BLAS gets one thread by default: the matcher's products are memory-bound
    matrix-vector products, and OpenBLAS's idle threads spin, taking the cores the network
    and DDS need. Every OpenBLAS loaded by then is limited (numpy's, and OpenCV's own copy);
    another BLAS keeps its own settings (``OMP_NUM_THREADS`` and the like). torch is set
    only if it is loaded (:func:`fmap_vpr.lazy_torch.is_loaded`): call this again once it
    is (``lazy_torch.load_in_background(then=...)``).
    """
    threads, blas = int(threads), int(blas)
    if threads < 1 or blas < 1:
        raise ValueError(f'thread counts must be >= 1, got {threads} and {blas}')
    if lazy_torch.is_loaded():
        sys.modules['torch'].set_num_threads(threads)
    for lib, setter, _ in _openblas_libraries():
        getattr(lib, setter)(ctypes.c_int(blas))
    return threads
