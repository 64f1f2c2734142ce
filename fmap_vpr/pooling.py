"""Max spatial pyramid pooling of conv feature maps into 5 values per map."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike

if TYPE_CHECKING:  # torch is imported by whoever hands tensors in: not needed here
    import torch

POOLED_VALUES = 5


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
    rows, cols = quadrant_slices(*x.shape[-2:], overlap)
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


def flatten_descriptors(pooled: ArrayLike, kept: ArrayLike | None = None) -> np.ndarray:
    """Flatten (..., C, 5) pooled values to (..., K*5), keeping only maps ``kept``.

    The 5 values of a map stay contiguous (map-major layout), so removing a map removes
    its 5 values. ``kept=None`` keeps every map.
    """
    pooled = np.asarray(pooled)
    if pooled.ndim < 2 or pooled.shape[-1] != POOLED_VALUES:
        raise ValueError(f'expected (..., C, 5) pooled descriptors, got shape {pooled.shape}')
    if kept is not None:
        pooled = pooled[..., np.asarray(kept, dtype=np.int64), :]
    return np.ascontiguousarray(pooled.reshape(pooled.shape[:-2] + (-1,)))
