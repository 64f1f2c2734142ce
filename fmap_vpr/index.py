"""Approximate search for large reference maps: a FAISS index over the masked references.

Above :data:`AUTO_EXACT_MAX_VALUES` stored values, ``Matcher(index='auto')`` searches an
uncentred-PCA projection of the references in a FAISS inverted file (``ivf``, 8-bit
codes; ``hnsw``, chosen by name: a neighbour graph over the float32 projection) and
re-ranks its shortlist exactly from the stored rows, in memory (:class:`ArrayRows`) or read
with ``pread`` from a ``.npy`` file (:class:`FileRows`). :func:`save_index` /
:func:`load_index` keep an index beside its database under the database's and the mask's
fingerprints. How it works and what it costs: docs/large_maps.md.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import mmap
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from fmap_vpr.errors import FmapVprError
from fmap_vpr.fileio import fsync_path, replace_directory

#: Index kinds a matcher accepts; ``auto`` picks ``exact`` or an approximate kind by size.
KINDS = ('auto', 'exact', 'ivf', 'hnsw')
#: The approximate kinds (FAISS factory strings in :func:`_factory`).
APPROXIMATE = ('ivf', 'hnsw')
#: The approximate kind ``auto`` uses above :data:`AUTO_EXACT_MAX_VALUES`.
AUTO_APPROXIMATE = 'ivf'
#: ``auto`` scans exactly up to this many stored values (N x D): 20,000 places of the default
#: 3360-value descriptor, about 10 ms of a 33 ms camera frame here.
AUTO_EXACT_MAX_VALUES = 20_000 * 3360
#: Rows per block when references are normalised, projected or written.
_BLOCK = 16384
_EPS = 1e-12
#: Format of a stored index (``meta.json``).
INDEX_FORMAT = 1
#: References the lists a query searches hold (``IndexParams.probes`` 0): the codes it scans.
SCAN_REFERENCES = 200_000
#: The least share of the lists a query searches (``IndexParams.probes`` 0): a fifth where
#: there are at least 1.5 sqrt(N) lists (the default 2 sqrt(N)), a third with fewer, coarser
#: lists (as many as ``sqrt(N)``: the earlier default, and what stored indexes built with it
#: are still searched in).
MIN_PROBE_SHARE = (1 / 5, 1 / 3)


def resolve_kind(kind: str, num_references: int, dim: int) -> str:
    """Return the index kind ``kind`` means for ``num_references`` x ``dim`` references."""
    if kind not in KINDS:
        raise FmapVprError(f'index must be one of {", ".join(KINDS)}, got {kind!r}')
    if kind != 'auto':
        return kind
    return 'exact' if num_references * dim <= AUTO_EXACT_MAX_VALUES else AUTO_APPROXIMATE


@dataclass(frozen=True)
class IndexParams:
    """Settings of an approximate index (defaults chosen on a selection set, docs/large_maps.md).

    The defaults depend on the number of references ``N``:

    - ``lists`` 0: about ``2 sqrt(N)`` lists (2000 at a million references), at most one per
      39 training rows (FAISS's minimum for a stable k-means);
    - ``train_size`` 0: k-means trains on 39 rows per list, at least 40,000 (78,000 at a
      million); a set value also caps the lists at ``train_size // 39``;
    - ``probes`` 0: a query searches the lists holding about :data:`SCAN_REFERENCES`
      references: every list of a smaller map, and of a larger one at least a fifth of
      the default lists (a third of fewer, coarser lists: :data:`MIN_PROBE_SHARE`), and at
      least 32 lists. With the default lists: all of them up to 200,000 references, two
      thirds at 300,000, a fifth from a million on.

    Queries of another season lie far from their references' lists (Nordland winter against
    summer plus blends, 100k references: the exact best is in the 8 nearest of 256 lists for
    59% of the queries, in the 64 nearest for 99%), so a large share of the lists is
    searched: the projected 8-bit codes are small enough for that. The time of a query is
    that of the codes it scans, not of the number of lists: at a million references twice
    as many lists searched in the same share of the codes cost the same and hold the exact
    best more often (a fifth of 2000 lists: the exact best for all selection queries, an
    eighth for 99%; a fifth of 1000 lists for 99%). The misses of the
    projection are what ``shortlist`` covers (300k references: the exact best is in the
    top 64 of the projected search for 98% of the queries, in the top 128 for all).
    ``far_probes`` is the
    search of the least similar references (their similarity only normalises the scores).
    ``shortlist`` is raised to ``2 window + 32`` by
    the matcher, so that a reference outside the best's window is always re-ranked.
    ``hnsw_m`` / ``ef_construction``: the graph's links per node and its build's candidate
    list (kept small: the build inserts every row by a search); ``ef_search`` the search's
    candidate list (0: :meth:`ef_for`). ``parallel_mode`` 1 lets FAISS's threads split one
    query's lists (``ivf``; the benchmarks and tests search on one thread).
    """

    projection_dim: int = 128
    lists: int = 0
    probes: int = 0
    shortlist: int = 128
    far: int = 16
    far_probes: int = 8
    train_size: int = 0
    seed: int = 0
    hnsw_m: int = 16
    ef_construction: int = 40
    ef_search: int = 0
    parallel_mode: int = 0

    def __post_init__(self) -> None:
        """Check the values."""
        for name in ('projection_dim', 'shortlist', 'far', 'far_probes', 'hnsw_m',
                     'ef_construction'):
            if getattr(self, name) < 1:
                raise FmapVprError(f'index {name} must be >= 1, got {getattr(self, name)}')
        for name in ('lists', 'probes', 'train_size', 'ef_search', 'parallel_mode'):
            if getattr(self, name) < 0:
                raise FmapVprError(f'index {name} must be >= 0, got {getattr(self, name)}')

    def lists_for(self, n: int) -> int:
        """Return the number of IVF lists for ``n`` references."""
        most = max(1, min(n, self.train_size or n) // 39)
        return int(max(1, min(self.lists or round(2 * math.sqrt(n)), most)))

    def training_rows(self, n: int) -> int:
        """Return the number of rows the index of ``n`` references trains on."""
        return int(min(n, self.train_size or max(40000, 39 * self.lists_for(n))))

    def probes_for(self, lists: int, n: int) -> int:
        """Return the number of lists a query searches (``lists`` over ``n`` references)."""
        if self.probes:
            return int(max(1, min(lists, self.probes)))
        fine = lists >= 1.5 * math.sqrt(max(1, n))
        least = MIN_PROBE_SHARE[0] if fine else MIN_PROBE_SHARE[1]
        share = max(least, min(1.0, SCAN_REFERENCES / max(1, n)))
        return int(max(1, min(lists, max(math.ceil(lists * share), 32))))

    def ef_for(self, k: int) -> int:
        """Return an HNSW search's candidate list for ``k`` results (0: 4 k, at least 256)."""
        return int(max(k, self.ef_search or max(4 * k, 256)))


# ------------------------------------------------------------------------------ rows
class ArrayRows:
    """Unit references held in memory: an (N, D) float32 or float16 array."""

    def __init__(self, units: np.ndarray) -> None:
        """Wrap ``units`` (already unit norm)."""
        self.units = units

    def __len__(self) -> int:
        """Return N."""
        return int(self.units.shape[0])

    @property
    def dim(self) -> int:
        """Return D."""
        return int(self.units.shape[1])

    @property
    def nbytes(self) -> int:
        """Return the bytes held in memory."""
        return int(self.units.nbytes)

    def take(self, ids: np.ndarray) -> np.ndarray:
        """Return rows ``ids`` (sorted or not) in the stored dtype."""
        rows: np.ndarray = self.units[ids]
        return rows

    def blocks(self, size: int = _BLOCK) -> Iterator[tuple[int, np.ndarray]]:
        """Yield ``(start, rows)`` blocks in order."""
        for start in range(0, len(self), size):
            yield start, self.units[start:start + size]


class FileRows:
    """Unit references in a ``.npy`` file, read row by row with ``pread``.

    A re-rank reads a few hundred rows (:meth:`take`), which the operating system caches;
    they never accumulate in the process's resident memory.
    """

    def __init__(self, path: str | os.PathLike[str], limit: int | None = None) -> None:
        """Open ``path`` (a 2-D C-order .npy file); ``limit``: only its first rows."""
        self.path = Path(path)
        try:
            with open(self.path, 'rb') as f:
                version = np.lib.format.read_magic(f)
                read = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                        else np.lib.format.read_array_header_2_0)
                shape, fortran, dtype = read(f)
                offset = f.tell()
        except (OSError, ValueError) as exc:
            raise FmapVprError(f'{self.path} is not a reference rows file: {exc}') from None
        if len(shape) != 2 or fortran:
            raise FmapVprError(f'{self.path}: rows must be a 2-D C-order array, got {shape}')
        if limit is not None:
            shape = (min(int(limit), shape[0]), shape[1])
        self._open((int(shape[0]), int(shape[1])), np.dtype(dtype), offset)

    def _open(self, shape: tuple[int, int], dtype: np.dtype[Any], offset: int) -> None:
        self.shape, self.dtype, self.offset = shape, dtype, int(offset)
        self.row_bytes = int(self.shape[1] * self.dtype.itemsize)
        self._fd = os.open(self.path, os.O_RDONLY)

    @classmethod
    def of_memmap(cls, array: np.ndarray) -> FileRows:
        """Return the rows of a memory-mapped C-order array (N, ...) as (N, prod(...)).

        Read with ``pread`` too, so a pass over all of them (a mask's index build, a
        validation) does not map every page of the file into the process.
        """
        if not isinstance(array, np.memmap) or not is_file_backed(array):
            raise FmapVprError('FileRows.of_memmap needs a memory-mapped C-order array')
        rows = object.__new__(cls)
        rows.path = Path(str(array.filename))
        rows._open((int(array.shape[0]), int(np.prod(array.shape[1:]))), array.dtype,
                   array.offset)
        return rows

    def __del__(self) -> None:
        """Close the file."""
        with contextlib.suppress(Exception):
            os.close(self._fd)

    def __len__(self) -> int:
        """Return N."""
        return int(self.shape[0])

    @property
    def dim(self) -> int:
        """Return D."""
        return int(self.shape[1])

    @property
    def nbytes(self) -> int:
        """Return the bytes held in memory (none: the rows stay in the file)."""
        return 0

    @property
    def file_bytes(self) -> int:
        """Return the size of the rows on disk."""
        return len(self) * self.row_bytes

    def take(self, ids: np.ndarray) -> np.ndarray:
        """Return rows ``ids`` (any order), read with ``pread`` (:meth:`read`).

        Not copied out of a memory map: the kernel maps the cached pages around each fault
        too (fault-around), so a re-rank's rows grew a node's resident memory by gigabytes
        between releases of the map (a million references, 30 Hz).
        """
        return self.read(ids)

    def read(self, ids: np.ndarray) -> np.ndarray:
        """Return rows ``ids`` read with ``pread``; consecutive rows in one call."""
        ids = np.asarray(ids, dtype=np.int64)
        out = np.empty((ids.size, self.dim), dtype=self.dtype)
        if ids.size == 0:
            return out
        order = np.argsort(ids, kind='stable')
        sorted_ids = ids[order]
        breaks = np.flatnonzero(np.diff(sorted_ids) != 1) + 1
        buf = np.empty((ids.size, self.dim), dtype=self.dtype)
        view = buf.reshape(-1).view(np.uint8).data
        for lo, hi in zip(np.r_[0, breaks], np.r_[breaks, ids.size], strict=True):
            first = int(sorted_ids[lo])
            want = (hi - lo) * self.row_bytes
            got = os.preadv(self._fd, [view[lo * self.row_bytes:hi * self.row_bytes]],
                            self.offset + first * self.row_bytes)
            if got != want:
                raise FmapVprError(f'{self.path}: short read at row {first}')
        out[order] = buf
        return out

    def blocks(self, size: int = _BLOCK) -> Iterator[tuple[int, np.ndarray]]:
        """Yield ``(start, rows)`` blocks in order."""
        for start in range(0, len(self), size):
            yield start, self.read(np.arange(start, min(start + size, len(self))))


def is_file_backed(array: object) -> bool:
    """Return True for an array memory-mapped from a file (its own map, C order)."""
    return (isinstance(array, np.memmap) and isinstance(array.base, mmap.mmap)
            and bool(array.filename) and array.flags.c_contiguous)


class MaskedRows:
    """The flattened descriptors of maps ``kept`` (N, K V), made block by block.

    ``descriptors`` (N, C, V) in memory or memory-mapped (read with ``pread`` then, see
    :meth:`FileRows.of_memmap`): a mask's references for an index build without a masked
    copy of the whole map in memory.
    """

    def __init__(self, descriptors: np.ndarray, kept: ArrayLike | None = None) -> None:
        """Wrap ``descriptors`` (N, C, V); ``kept``: map indices (None: all)."""
        n, c, v = descriptors.shape
        self._maps = (c, v)
        self._source: ArrayRows | FileRows = (
            FileRows.of_memmap(descriptors) if is_file_backed(descriptors)
            else ArrayRows(descriptors.reshape(n, c * v)))
        self.kept = None if kept is None else np.asarray(kept, dtype=np.int64)
        self.shape = (n, v * (c if self.kept is None else self.kept.size))
        self.ndim = 2

    def __len__(self) -> int:
        """Return N."""
        return int(self.shape[0])

    @property
    def dim(self) -> int:
        """Return K V."""
        return int(self.shape[1])

    def _flat(self, rows: np.ndarray) -> np.ndarray:
        rows = rows.reshape(rows.shape[0], *self._maps)
        if self.kept is not None:
            rows = rows[:, self.kept]
        return np.ascontiguousarray(rows.reshape(rows.shape[0], -1), dtype=np.float32)

    def take(self, ids: np.ndarray) -> np.ndarray:
        """Return the flattened float32 rows ``ids``."""
        return self._flat(self._source.take(np.asarray(ids, dtype=np.int64)))

    def blocks(self, size: int = _BLOCK) -> Iterator[tuple[int, np.ndarray]]:
        """Yield ``(start, flattened float32 rows)`` blocks in order."""
        for start, block in self._source.blocks(size):
            yield start, self._flat(block)


def unit_rows(references: np.ndarray | MaskedRows, store: str = 'float32',
              path: str | os.PathLike[str] | None = None) -> ArrayRows | FileRows:
    """Return the unit-norm rows of ``references`` (N, D), in memory or written to ``path``.

    Normalised block by block (norms accumulated in float64), so ``references`` may be a
    memory-mapped array or :class:`MaskedRows` larger than the memory. With ``path`` the
    rows go to a ``.npy`` file (written in place; callers write into a temporary
    directory), block by block with ``write``: a file written through a memory map would
    count in the process's resident memory.
    """
    refs = references
    if refs.ndim != 2 or refs.shape[0] < 1:
        raise FmapVprError(f'reference descriptors must be (N, D) with N >= 1, got {refs.shape}')
    n, d = refs.shape
    blocks = (refs.blocks() if isinstance(refs, MaskedRows) else
              ((start, refs[start:start + _BLOCK]) for start in range(0, n, _BLOCK)))
    out = np.empty((n, d), dtype=store) if path is None else None
    with contextlib.ExitStack() as stack:
        if path is not None:
            f = stack.enter_context(open(path, 'wb'))
            np.lib.format.write_array_header_2_0(f, {'descr': np.lib.format.dtype_to_descr(
                np.dtype(store)), 'fortran_order': False, 'shape': (n, d)})
        for start, raw in blocks:
            block = np.asarray(raw, dtype=np.float32)
            if not np.isfinite(block).all():
                raise FmapVprError('the reference descriptors hold NaN/inf values (a broken '
                                   'network, weights or input): refusing to match them')
            norms = np.sqrt(np.einsum('ij,ij->i', block, block, dtype=np.float64))
            unit = (block * (1.0 / np.maximum(norms, _EPS)).astype(np.float32)[:, None]
                    ).astype(store)
            if out is not None:
                out[start:start + unit.shape[0]] = unit
            else:
                f.write(unit.tobytes())
    if path is not None:
        return FileRows(path)
    assert out is not None
    return ArrayRows(out)


# ------------------------------------------------------------------------------ index
def _faiss() -> Any:  # the module, imported on first use (about 0.3 s)
    try:
        import faiss
    except ImportError as exc:  # pragma: no cover - faiss-cpu is a pinned dependency
        raise FmapVprError(f'approximate indexes need faiss-cpu ({exc})') from None
    return faiss


def set_threads(count: int) -> None:
    """Let FAISS use ``count`` threads (0: all cores)."""
    faiss = _faiss()
    faiss.omp_set_num_threads(int(count) if count > 0 else os.cpu_count() or 1)


def _factory(kind: str, lists: int, params: IndexParams) -> str:
    if kind == 'ivf':
        return f'IVF{lists},SQ8'
    if kind == 'hnsw':
        return f'HNSW{params.hnsw_m}'
    raise FmapVprError(f'{kind!r} is not an approximate index kind ({", ".join(APPROXIMATE)})')


def leading_directions(sample: np.ndarray, dim: int, seed: int = 0) -> np.ndarray:
    """Return (D, dim) orthonormal leading eigenvectors of ``sample``'s second moment.

    Uncentred: projected inner products approximate the full ones best in the mean square.
    Randomised subspace iteration (Halko et al. 2011): a few products with the D x D
    moment instead of its full eigendecomposition (10 s instead of 51 s at D = 3360 here).
    """
    x = np.asarray(sample, dtype=np.float32)
    moment = (x.T @ x).astype(np.float64) / max(1, x.shape[0])
    rng = np.random.default_rng(seed)
    basis = np.linalg.qr(moment @ rng.standard_normal((moment.shape[0], dim + 32)))[0]
    for _ in range(4):
        basis = np.linalg.qr(moment @ basis)[0]
    _, vectors = np.linalg.eigh(basis.T @ moment @ basis)
    return np.ascontiguousarray((basis @ vectors[:, ::-1])[:, :dim], dtype=np.float32)


class ApproximateIndex:
    """A projection and a FAISS IVF index over unit references (see the module docstring)."""

    def __init__(self, kind: str, params: IndexParams, projection: np.ndarray | None,
                 index: Any, num_references: int, dim: int, build_seconds: float = 0.0
                 ) -> None:
        """Wrap built parts (use :meth:`build` or :func:`load_index`)."""
        self.kind, self.params, self.projection, self.index = kind, params, projection, index
        self.num_references, self.dim = int(num_references), int(dim)
        self.build_seconds = float(build_seconds)
        faiss = _faiss()
        # Every search passes this wrapper's own settings: the FAISS index is shared by
        # the wrappers of :meth:`with_params` (its nprobe / efSearch are the last one's).
        if kind == 'hnsw':
            self.index.hnsw.efSearch = params.ef_for(params.shortlist)
            self._near = faiss.SearchParametersHNSW(efSearch=self.index.hnsw.efSearch)
            # the least similar references only normalise the scores: a short search
            self._far = faiss.SearchParametersHNSW(efSearch=params.ef_for(params.far) // 4)
        else:
            self.index.nprobe = params.probes_for(self.index.nlist, self.num_references)
            self._near = faiss.SearchParametersIVF(nprobe=self.index.nprobe)
            # 0: FAISS's threads split the queries; 1: they split one query's lists
            self.index.parallel_mode = params.parallel_mode
            self._far = faiss.SearchParametersIVF(nprobe=min(params.far_probes,
                                                             self.index.nlist))

    @classmethod
    def build(cls, rows: ArrayRows | FileRows, kind: str = 'ivf',
              params: IndexParams | None = None,
              log: Callable[[str], None] | None = None) -> ApproximateIndex:
        """Train and fill the index over ``rows`` (unit references)."""
        faiss = _faiss()
        params = params or IndexParams()
        t0 = time.perf_counter()
        n, d = len(rows), rows.dim
        rng = np.random.default_rng(params.seed)
        take = params.training_rows(n)
        sample_ids = np.sort(rng.choice(n, take, replace=False)) if take < n else np.arange(n)
        sample = np.asarray(rows.take(sample_ids), dtype=np.float32)
        projection = (leading_directions(sample[:20000], params.projection_dim, params.seed)
                      if params.projection_dim < d else None)
        pdim = d if projection is None else projection.shape[1]
        lists = params.lists_for(n)
        index = faiss.index_factory(pdim, _factory(kind, lists, params),
                                    faiss.METRIC_INNER_PRODUCT)
        if kind == 'hnsw':
            index.hnsw.efConstruction = params.ef_construction
        else:
            index.cp.seed = params.seed
            index.train(sample if projection is None else sample @ projection)
        del sample
        # HNSW inserts in parallel within one add: larger blocks keep the threads busy
        size = _BLOCK * (8 if kind == 'hnsw' else 1)
        for start, block in rows.blocks(size):
            block = np.asarray(block, dtype=np.float32)
            index.add(block if projection is None else block @ projection)
            if log is not None and (start // size) % (16 * _BLOCK // size) == 0:
                log(f'index {kind}: {start + block.shape[0]}/{n} references added')
        return cls(kind, params, projection, index, n, d, time.perf_counter() - t0)

    @property
    def nbytes(self) -> int:
        """Return the bytes of the index (codes, lists, projection)."""
        faiss = _faiss()
        size = int(faiss.serialize_index(self.index).size)
        return size + (0 if self.projection is None else int(self.projection.nbytes))

    def with_params(self, params: IndexParams) -> ApproximateIndex:
        """Return this index searched with ``params`` (probes, shortlist, far)."""
        return ApproximateIndex(self.kind, params, self.projection, self.index,
                                self.num_references, self.dim, self.build_seconds)

    def _project(self, units: np.ndarray) -> np.ndarray:
        q = np.ascontiguousarray(units, dtype=np.float32)
        if self.projection is None:
            return q
        if q.shape[0] <= 8:  # einsum, not BLAS: its thread pool waits on busy cores
            return np.ascontiguousarray(np.einsum('md,dp->mp', q, self.projection))
        return np.ascontiguousarray(q @ self.projection)

    def search(self, units: np.ndarray, k: int) -> np.ndarray:
        """Return (M, k) reference ids most similar to unit queries (M, D); -1 = none."""
        k = max(1, min(int(k), self.num_references))
        ids: np.ndarray = self.index.search(self._project(units), k, params=self._near)[1]
        return ids

    def shortlists(self, units: np.ndarray, near: int, far: int) -> list[np.ndarray]:
        """Per query: sorted unique ids of the ``near`` most and ``far`` least similar."""
        projected = self._project(units)
        k = max(1, min(int(near), self.num_references))
        ids = self.index.search(projected, k, params=self._near)[1]
        lows = self.index.search(-projected, max(1, min(int(far), self.num_references)),
                                 params=self._far)[1]
        out = []
        for a, b in zip(ids, lows, strict=True):
            both = np.concatenate([a, b])
            out.append(np.unique(both[both >= 0]))
        return out

    def meta(self) -> dict[str, Any]:
        """Return what :func:`save_index` records about the index."""
        return {'kind': self.kind, 'params': asdict(self.params),
                'num_references': self.num_references, 'dim': self.dim,
                'build_seconds': self.build_seconds}


# ------------------------------------------------------------------------------ storage
def index_directory(database_path: str | os.PathLike[str]) -> Path:
    """Return the folder of the indexes kept beside a database file (``DB.index``)."""
    return Path(f'{database_path}.index')


def index_key(database_fingerprint: str, mask_fingerprint: str | None, layer: str,
              kind: str, metadata: dict[str, Any] | None = None) -> str:
    """Return the name of a stored index: database, mask (``all``), layer and kind.

    ``metadata`` (the database's: network, weights, pooling) adds 8 hex digits of its hash:
    the fingerprint names the reference traverse, which another network's database of the
    same images shares.
    """
    safe = ''.join(c if c.isalnum() or c in '-_' else '_' for c in layer)
    key = f'{database_fingerprint}-{mask_fingerprint or "all"}-{safe}-{kind}'
    if metadata:
        digest = hashlib.sha256(json.dumps(metadata, sort_keys=True, default=str).encode())
        key += f'-{digest.hexdigest()[:8]}'
    return key


def save_index(folder: str | os.PathLike[str], key: str, rows: np.ndarray | MaskedRows,
               index: ApproximateIndex | None = None, extra: dict[str, Any] | None = None,
               build: Callable[[FileRows], ApproximateIndex] | None = None
               ) -> tuple[FileRows, ApproximateIndex]:
    """Write unit ``rows`` and the index as ``folder/key/`` atomically; return them loaded.

    Either ``index`` (built) or ``build`` (called with the written rows, so a large map is
    normalised once, on disk). Nothing partial is ever left under ``key``: the files are
    written in a temporary folder beside it and renamed.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f'.{key}.', dir=folder))
    try:
        stored = unit_rows(rows, 'float16', tmp / 'rows.npy')
        if index is not None:
            built = index
        elif build is not None and isinstance(stored, FileRows):
            built = build(stored)
        else:
            raise FmapVprError('save_index needs a built index or a build function')
        faiss = _faiss()
        faiss.write_index(built.index, str(tmp / 'index.faiss'))
        if built.projection is not None:
            np.save(tmp / 'projection.npy', built.projection)
        meta = {'format': INDEX_FORMAT, **built.meta(), **(extra or {})}
        (tmp / 'meta.json').write_text(json.dumps(meta, indent=1), encoding='utf-8')
        for name in os.listdir(tmp):
            fsync_path(tmp / name)
        del stored
        replace_directory(tmp, folder / key, folder)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.rmtree(folder / '.replaced', ignore_errors=True)
    loaded = load_index(folder, key)
    assert loaded is not None
    return loaded


def load_index(folder: str | os.PathLike[str], key: str, mmap: bool = True
               ) -> tuple[FileRows, ApproximateIndex] | None:
    """Return the rows and index stored as ``folder/key`` (None when there is none).

    With ``mmap`` the FAISS codes are memory-mapped (read on demand) instead of read.
    """
    path = Path(folder) / key
    if not (path / 'meta.json').is_file():
        return None
    try:
        meta = json.loads((path / 'meta.json').read_text(encoding='utf-8'))
        if meta.get('format') != INDEX_FORMAT:
            raise FmapVprError(f'unsupported index format {meta.get("format")!r}')
        faiss = _faiss()
        flags = faiss.IO_FLAG_MMAP if mmap else 0
        index = faiss.read_index(str(path / 'index.faiss'), flags)
        projection = (np.load(path / 'projection.npy')
                      if (path / 'projection.npy').is_file() else None)
        rows = FileRows(path / 'rows.npy')
        params = replace(IndexParams(), **meta['params'])
    except (OSError, ValueError, KeyError, RuntimeError, TypeError) as exc:
        raise FmapVprError(f'{path} is not a usable index: {exc}') from None
    if len(rows) != meta['num_references'] or rows.dim != meta['dim']:
        raise FmapVprError(f'{path}: rows {rows.shape} do not fit the index '
                           f'({meta["num_references"]}, {meta["dim"]})')
    return rows, ApproximateIndex(meta['kind'], params, projection, index,
                                  meta['num_references'], meta['dim'],
                                  meta.get('build_seconds', 0.0))
