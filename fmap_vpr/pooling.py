"""Pooling of conv feature maps into a few values per map.

The reference (the paper) is :func:`pool5`: 5 maxima per map (the whole map and its four
quadrants). :class:`Pooling` names it and the finer options: a pyramid of square grids
(``1 + 2x2 + 3x3 + 4x4`` regions, ...) pooled by max or by generalised mean (GeM). Every
option keeps the values of one map together, so calibration, vote and mask stay per map.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike

if TYPE_CHECKING:  # torch is imported by whoever hands tensors in: not needed here
    import torch

POOLED_VALUES = 5
#: Name of the paper's pooling (:func:`pool5`), the default.
REFERENCE_POOLING = 'pool5'
#: Pooling operators of the grid pyramids.
POOLING_OPS = ('max', 'gem')
#: Floor of GeM's input: the p-th power of a negative activation is not defined.
GEM_EPS = 1e-6
_NAME = re.compile(r'^(max|gem(\d+(?:\.\d+)?)?):(\d+(?:,\d+)*)$')


@dataclass(frozen=True)
class Pooling:
    """How a (C, H, W) layer becomes (C, V) values: the paper's 5 regions or a pyramid.

    ``grids = ()`` is the reference (:func:`pool5`, V = 5). Otherwise each ``g`` of
    ``grids`` splits the map into g x g regions (row-major; region i of g spans rows
    ``floor(i H / g)`` to ``ceil((i + 1) H / g)``, torch's adaptive pooling bins) and V is
    the sum of g^2. ``op`` pools a region: ``max``, or ``gem`` = (mean x^p)^(1/p) of the
    activations floored at :data:`GEM_EPS`. Written as a name: ``pool5``, ``max:1,2,3,4``,
    ``gem3:1,2,3,4``, ``gem3:4`` (:meth:`parse`, :attr:`name`).
    """

    grids: tuple[int, ...] = ()
    op: str = 'max'
    p: float = 3.0

    def __post_init__(self) -> None:
        """Check the grids and the operator."""
        from fmap_vpr.errors import FmapVprError

        if self.op not in POOLING_OPS:
            raise FmapVprError(f'pooling operator must be one of {POOLING_OPS}, got '
                               f'{self.op!r}')
        if any(int(g) < 1 for g in self.grids) or len(set(self.grids)) != len(self.grids):
            raise FmapVprError(f'pooling grids must be distinct sizes >= 1, got {self.grids}')
        if self.op == 'gem' and not (math.isfinite(self.p) and self.p > 0):
            raise FmapVprError(f'GeM needs p > 0, got {self.p}')
        if not self.grids and self.op != 'max':
            raise FmapVprError('the paper\'s 5-region pooling is max pooling')

    @classmethod
    def parse(cls, name: str | Pooling | None) -> Pooling:
        """Return the pooling ``name`` stands for (None or ``''``: the reference)."""
        if isinstance(name, Pooling):
            return name
        text = REFERENCE_POOLING if name is None or name == '' else str(name).strip().lower()
        if text == REFERENCE_POOLING:
            return cls()
        m = _NAME.match(text)
        if m is None:
            from fmap_vpr.errors import FmapVprError

            raise FmapVprError(f'bad pooling {name!r}: use pool5 (the paper), '
                               'max:G1,G2,... or gemP:G1,G2,... (grid sizes, e.g. '
                               'gem3:1,2,3,4)')
        grids = tuple(int(g) for g in m.group(3).split(','))
        if m.group(1) == 'max':
            return cls(grids, 'max')
        return cls(grids, 'gem', float(m.group(2) or 3))

    @property
    def is_reference(self) -> bool:
        """Return True for the paper's 5-region max pooling."""
        return not self.grids

    @property
    def name(self) -> str:
        """Return the canonical name (what databases, masks and the model cache record)."""
        if self.is_reference:
            return REFERENCE_POOLING
        op = 'max' if self.op == 'max' else f'gem{self.p:g}'
        return f'{op}:{",".join(str(g) for g in self.grids)}'

    @property
    def values(self) -> int:
        """Return V, the values per map."""
        return POOLED_VALUES if self.is_reference else sum(g * g for g in self.grids)

    def __str__(self) -> str:
        """Return :attr:`name`."""
        return self.name


def grid_bins(size: int, g: int) -> list[slice]:
    """Return the g bins of a dimension of ``size``: ``floor(i n/g) : ceil((i+1) n/g)``."""
    return [slice(i * size // g, -(-(i + 1) * size // g)) for i in range(g)]


def pool(activations: ArrayLike | torch.Tensor, pooling: str | Pooling | None = None,
         overlap: bool = True) -> np.ndarray:
    """Pool (..., C, H, W) activations into (..., C, V) float32 values with ``pooling``.

    The reference pooling is :func:`pool5` (``overlap`` chooses its quadrants); a torch
    tensor is pooled by :func:`pool_tensor` (the graph's operations), an array by loops
    over the regions. Returns a float32 numpy array.
    """
    spec = Pooling.parse(pooling)
    if spec.is_reference:
        return pool5(activations, overlap)
    if hasattr(activations, 'detach'):
        import torch

        with torch.inference_mode():
            return pool_tensor(activations.detach(), spec).cpu().numpy().astype(
                np.float32, copy=False)
    x = np.asarray(activations, dtype=np.float32)
    if x.ndim < 3 or x.shape[-2] < 1 or x.shape[-1] < 1:
        raise ValueError(f'pooling needs (..., C, H, W) activations, got shape {x.shape}')
    h, w = x.shape[-2:]
    if spec.op == 'gem':
        x = np.maximum(x, np.float32(GEM_EPS)) ** np.float32(spec.p)
    parts = []
    for g in spec.grids:
        for r in grid_bins(h, g):
            for c in grid_bins(w, g):
                region = x[..., r, c]
                parts.append(region.max(axis=(-2, -1)) if spec.op == 'max'
                             else region.mean(axis=(-2, -1), dtype=np.float64))
    out = np.stack(parts, axis=-1)
    if spec.op == 'gem':
        out = out ** (1.0 / spec.p)
    return out.astype(np.float32)


def pool5(activations: ArrayLike | torch.Tensor, overlap: bool = True) -> np.ndarray:
    """Pool (..., C, H, W) activations into (..., C, 5) maxima.

    The 5 values of a map are: the global maximum, then the maxima of the top-left,
    top-right, bottom-left and bottom-right quadrants. The split row is ``ceil(H/2)`` and
    the split column ``ceil(W/2)`` (1-based, as the reference MATLAB code). With
    ``overlap=True`` (the reference behaviour) the quadrants share that row and column;
    with ``overlap=False`` they partition the map.

    Accepts numpy arrays and torch tensors; returns a float32 numpy array.
    """
    if hasattr(activations, 'detach'):
        activations = activations.detach().cpu().numpy()
    x = np.asarray(activations)
    if x.ndim < 3:
        raise ValueError(f'pool5 needs (..., C, H, W) activations, got shape {x.shape}')
    h, w = x.shape[-2:]
    rows, cols = quadrant_slices(h, w, overlap)
    out = np.empty(x.shape[:-2] + (POOLED_VALUES,), dtype=np.float32)
    out[..., 0] = x.max(axis=(-2, -1))
    for k, (r, c) in enumerate(((rows[0], cols[0]), (rows[0], cols[1]), (rows[1], cols[0]),
                                (rows[1], cols[1])), start=1):
        out[..., k] = x[..., r, c].max(axis=(-2, -1))
    return out


def quadrant_slices(h: int, w: int, overlap: bool = True
                    ) -> tuple[tuple[slice, slice], tuple[slice, slice]]:
    """Rows (top, bottom) and columns (left, right) of the quadrants of an H x W map.

    The split row is ``ceil(H/2)`` and the split column ``ceil(W/2)`` (1-based); with
    ``overlap`` the halves share that row and column (the reference), else they partition
    the map (a 1-pixel dimension cannot be split: both halves are that pixel).
    """
    if h < 1 or w < 1:
        raise ValueError(f'pool5 needs non-empty maps, got H={h}, W={w}')
    sh, sw = -(-h // 2), -(-w // 2)  # ceil(H/2), ceil(W/2): last row/column of the first half
    if overlap:
        return (slice(0, sh), slice(sh - 1, h)), (slice(0, sw), slice(sw - 1, w))
    return ((slice(0, sh), slice(sh if h > 1 else 0, h)),
            (slice(0, sw), slice(sw if w > 1 else 0, w)))


def pool5_tensor(activations: torch.Tensor, overlap: bool = True) -> torch.Tensor:
    """:func:`pool5` in torch operations, (N, C, H, W) -> (N, C, 5), for compiled graphs."""
    rows, cols = quadrant_slices(int(activations.shape[-2]), int(activations.shape[-1]),
                                 overlap)
    parts = [activations.amax(dim=(-2, -1))]
    parts += [activations[..., r, c].amax(dim=(-2, -1))
              for r in rows for c in cols]
    import torch

    return torch.stack(parts, dim=-1)


def pool_tensor(activations: torch.Tensor, pooling: str | Pooling | None = None,
                overlap: bool = True) -> torch.Tensor:
    """:func:`pool` in torch operations, (N, C, H, W) -> (N, C, V), for compiled graphs."""
    spec = Pooling.parse(pooling)
    if spec.is_reference:
        return pool5_tensor(activations, overlap)
    import torch
    import torch.nn.functional as F

    x = activations
    if spec.op == 'gem':
        x = x.clamp(min=GEM_EPS).pow(spec.p)
    parts = []
    for g in spec.grids:
        pooled = (F.adaptive_max_pool2d(x, g) if spec.op == 'max'
                  else F.adaptive_avg_pool2d(x, g))
        parts.append(pooled.flatten(-2))
    out = torch.cat(parts, dim=-1)
    return out.pow(1.0 / spec.p) if spec.op == 'gem' else out


def flatten_descriptors(pooled: ArrayLike, kept: ArrayLike | None = None,
                        values: int | None = POOLED_VALUES) -> np.ndarray:
    """Flatten (..., C, V) pooled values to (..., K*V), keeping only maps ``kept``.

    The V values of a map stay contiguous (map-major layout), so removing a map removes
    its V values. ``kept=None`` keeps every map. ``values`` is the V expected (the paper's
    5 by default; None: any).
    """
    pooled = np.asarray(pooled)
    if pooled.ndim < 2 or (values is not None and pooled.shape[-1] != values):
        raise ValueError(f'expected (..., C, {values or "V"}) pooled descriptors, got shape '
                         f'{pooled.shape}')
    if kept is not None:
        pooled = pooled[..., np.asarray(kept, dtype=np.int64), :]
    return np.ascontiguousarray(pooled.reshape(pooled.shape[:-2] + (-1,)))
