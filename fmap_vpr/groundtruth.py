"""Ground truth: which references count as correct for each query.

From a frame tolerance (aligned traverses), a position tolerance in metres, or a file
(CSV ``query_index,reference_indices``, .npy/.npz boolean matrices, MATLAB .mat matrices).
"""

from __future__ import annotations

import csv
import os
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from fmap_vpr.errors import FmapVprError


class GroundTruth:
    """Boolean (num_queries, num_references) matrix of true matches."""

    def __init__(self, matrix: ArrayLike) -> None:
        """Wrap a (Q, R) matrix; nonzero entries are true matches."""
        m = np.asarray(matrix)
        if m.ndim != 2:
            raise FmapVprError(f'ground truth must be a 2-D matrix, got shape {m.shape}')
        self.matrix = m.astype(bool)

    @property
    def shape(self) -> tuple[int, int]:
        """Return (num_queries, num_references)."""
        return self.matrix.shape

    def has_match(self) -> np.ndarray:
        """Return (Q,) True where the query has at least one true reference."""
        return np.asarray(self.matrix.any(axis=1))

    def is_correct(self, query_indices: ArrayLike, reference_indices: ArrayLike) -> np.ndarray:
        """Return whether each (query, reference) pair is a true match."""
        correct: np.ndarray = self.matrix[np.asarray(query_indices), np.asarray(reference_indices)]
        return correct

    def true_references(self, query_index: int) -> np.ndarray:
        """Return the reference indices that are correct for one query."""
        return np.flatnonzero(self.matrix[query_index])

    def subset(self, query_indices: ArrayLike) -> GroundTruth:
        """Return the ground truth of some queries only (rows)."""
        return GroundTruth(self.matrix[np.asarray(query_indices)])

    @classmethod
    def from_frames(cls, num_queries: int, num_references: int, tolerance: float,
                    query_frames: ArrayLike | None = None,
                    reference_frames: ArrayLike | None = None) -> GroundTruth:
        """Match where |query_frame - reference_frame| <= tolerance (aligned traverses).

        Frame numbers default to the indices 0..N-1.
        """
        qf = np.arange(num_queries) if query_frames is None else np.asarray(query_frames)
        rf = (np.arange(num_references) if reference_frames is None
              else np.asarray(reference_frames))
        return cls(np.abs(qf[:, None] - rf[None, :]) <= tolerance)

    @classmethod
    def from_positions(cls, query_positions: ArrayLike, reference_positions: ArrayLike,
                       tolerance_m: float) -> GroundTruth:
        """Match where the reference lies within ``tolerance_m`` metres of the query."""
        q = np.asarray(query_positions, dtype=np.float64)
        r = np.asarray(reference_positions, dtype=np.float64)
        if q.ndim != 2 or r.ndim != 2 or q.shape[1] != r.shape[1]:
            raise FmapVprError(f'position arrays must be (N, d) alike, got {q.shape}, {r.shape}')
        m = np.zeros((q.shape[0], r.shape[0]), dtype=bool)
        for start in range(0, q.shape[0], 1024):  # chunked: constant memory
            block = q[start:start + 1024]
            d2 = ((block[:, None, :] - r[None, :, :]) ** 2).sum(axis=2)
            m[start:start + 1024] = d2 <= tolerance_m ** 2
        return cls(m)

    @classmethod
    def from_file(cls, path: str | os.PathLike[str], num_queries: int | None = None,
                  num_references: int | None = None) -> GroundTruth:
        """Load a ground-truth file; ``path`` may be ``file.mat:variable``."""
        spec = str(path)
        var = None
        if ':' in Path(spec).name and not Path(spec).exists():
            spec, var = spec.rsplit(':', 1)
        p = Path(spec)
        if not p.is_file():
            raise FmapVprError(f'ground-truth file {p} does not exist')
        suffix = p.suffix.lower()
        if suffix == '.csv':
            gt = cls._from_csv(p, num_queries, num_references)
        elif suffix == '.npy':
            gt = cls(np.load(p, allow_pickle=False))
        elif suffix == '.npz':
            with np.load(p, allow_pickle=False) as z:
                gt = cls(_pick_matrix({k: z[k] for k in z.files}, var, p))
        elif suffix == '.mat':
            gt = cls(_pick_matrix(_load_mat(p), var, p))
        else:
            raise FmapVprError(f'unsupported ground-truth format {suffix!r} '
                               '(use .csv, .npy, .npz or .mat)')
        if (num_queries is not None and num_references is not None
                and gt.shape != (num_queries, num_references)):
            if gt.shape == (num_references, num_queries):
                gt = cls(gt.matrix.T)  # MATLAB files are often (references, queries)
            else:
                raise FmapVprError(
                    f'ground truth {p} is {gt.shape[0]}x{gt.shape[1]}, expected '
                    f'{num_queries} queries x {num_references} references')
        return gt

    @classmethod
    def _from_csv(cls, path: Path, num_queries: int | None,
                  num_references: int | None) -> GroundTruth:
        rows: list[tuple[int, list[int]]] = []
        with open(path, newline='', encoding='utf-8') as f:
            for lineno, row in enumerate(csv.reader(f), start=1):
                if not row or not row[0].strip():
                    continue
                try:
                    qi = int(row[0])
                except ValueError:
                    if lineno == 1:
                        continue  # header
                    raise FmapVprError(f'{path}:{lineno}: bad query index {row[0]!r}') from None
                try:
                    refs = [int(x) for x in ' '.join(row[1:]).split()]
                except ValueError:
                    raise FmapVprError(f'{path}:{lineno}: bad reference list') from None
                rows.append((qi, refs))
        if not rows:
            raise FmapVprError(f'{path} holds no ground-truth rows')
        nq = num_queries or max(q for q, _ in rows) + 1
        nr = num_references or max((max(r) for _, r in rows if r), default=-1) + 1
        m = np.zeros((nq, max(nr, 1)), dtype=bool)
        for qi, refs in rows:
            if qi >= nq or any(r >= m.shape[1] or r < 0 for r in refs) or qi < 0:
                raise FmapVprError(f'{path}: index out of range in row for query {qi}')
            m[qi, refs] = True
        return cls(m)


def _load_mat(path: Path) -> dict[str, Any]:
    try:
        from scipy.io import loadmat
    except ImportError:
        raise FmapVprError('reading .mat files needs scipy (pip install scipy)') from None
    try:
        data = loadmat(path)
    except NotImplementedError:
        raise FmapVprError(f'{path} is a MATLAB v7.3 (HDF5) file; re-save it with '
                           "save(..., '-v7') or convert it to .npy") from None
    except ValueError as exc:
        raise FmapVprError(f'{path} is not a readable .mat file: {exc}') from None
    return {k: v for k, v in data.items() if not k.startswith('__')}


def _pick_matrix(arrays: dict[str, Any], var: str | None, path: Path) -> np.ndarray:
    if var is not None:
        if var not in arrays:
            raise FmapVprError(f'{path} has no variable {var!r} (has {sorted(arrays)})')
        return np.asarray(arrays[var])
    mats = {k: v for k, v in arrays.items() if np.ndim(v) == 2 and min(np.shape(v)) > 1}
    if len(mats) != 1:
        raise FmapVprError(f'{path}: choose the matrix with {path}:NAME '
                           f'(2-D variables: {sorted(mats)})')
    return np.asarray(next(iter(mats.values())))
