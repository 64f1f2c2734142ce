"""Images: listing a dataset folder in sequence order, reading frames as RGB, resizing.

:func:`resize_image` is the one resize of the project (extractor, ``convert --resize``):
shrinking low-passes first, as MATLAB's ``imresize`` used by the authors does.
"""

from __future__ import annotations

import functools
import re
from pathlib import Path

import cv2
import numpy as np

from fmap_vpr import lazy_torch
from fmap_vpr.errors import FmapVprError

#: How :func:`resize_image` resizes (recorded in databases: descriptors depend on it).
RESIZE_METHOD = 'bicubic-antialiased'
IMAGE_SUFFIXES = frozenset({'.png', '.jpg', '.jpeg', '.bmp', '.tif', '.tiff', '.ppm', '.pgm',
                            '.webp'})


def natural_key(name: str) -> list[int | str]:
    """Sort key comparing digit runs numerically (``img2`` before ``img10``)."""
    return [int(tok) if tok.isdigit() else tok.lower() for tok in re.split(r'(\d+)', name)]


def list_images(folder: str | Path, pattern: str | None = None) -> list[Path]:
    """Return the image files of ``folder`` in natural order; error if there are none.

    ``pattern`` is an optional regular expression the file names must match in full.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FmapVprError(f'image folder {folder} does not exist')
    rx = re.compile(pattern) if pattern else None
    files = [p for p in folder.iterdir()
             if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES
             and (rx is None or rx.fullmatch(p.name))]
    if not files:
        what = f'matching {pattern!r} ' if pattern else ''
        raise FmapVprError(f'no image files {what}in {folder} (suffixes: '
                           f'{", ".join(sorted(IMAGE_SUFFIXES))})')
    return sorted(files, key=lambda p: natural_key(p.name))


def read_image(path: str | Path) -> np.ndarray:
    """Read an image file as uint8 RGB (H, W, 3); grey files are expanded to 3 channels."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None or img.size == 0:
        raise FmapVprError(f'cannot read image {path} (missing, truncated or not an image)')
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def resize_image(image: np.ndarray, height: int, width: int,
                 out: np.ndarray | None = None) -> np.ndarray:
    """Resize a uint8 RGB (H, W, 3) or grey (H, W) image to ``height`` x ``width``.

    Shrinking uses an antialiased bicubic filter (the kernel widened by the scale factor,
    like MATLAB's ``imresize`` and PIL): OpenCV's Lanczos and cubic kernels keep a fixed
    support and alias when shrinking (fine textures turn into false patterns). Enlarging
    in both directions uses OpenCV's Lanczos (no aliasing when enlarging).

    The filter is torch's uint8 antialiased bicubic kernel. Until torch is imported
    (:mod:`fmap_vpr.lazy_torch`: a node on OpenVINO starts without it) a numpy form of the
    same integer arithmetic gives the same bytes, about ten times slower.

    ``out``, a C-contiguous uint8 array of the result's shape (e.g. a row of the network's
    input batch), receives the result and is returned: torch's kernel then writes straight
    into it, with no array made per call.
    """
    h, w = image.shape[:2]
    if out is not None and (out.shape != (height, width) + image.shape[2:]
                            or out.dtype != np.uint8 or not out.flags.c_contiguous):
        raise FmapVprError(f'out must be a C-contiguous uint8 array of shape '
                           f'{(height, width) + image.shape[2:]}, got {out.dtype} {out.shape}')
    if (h, w) == (height, width):
        result = image
    elif height >= h and width >= w:
        result = cv2.resize(image, (width, height), interpolation=cv2.INTER_LANCZOS4)
    elif lazy_torch.is_loaded():
        return _shrink_torch(image, height, width, out)
    else:
        result = _shrink_numpy(image, height, width)
    if out is None:
        return result
    out[...] = result
    return out


def _shrink_torch(image: np.ndarray, height: int, width: int,
                  out: np.ndarray | None) -> np.ndarray:
    import torch

    grey = image.ndim == 2
    if not image.flags.writeable:  # e.g. a view of a message buffer: torch wants its own
        image = image.copy()
    x = torch.from_numpy(np.ascontiguousarray(image))
    x = (x[None, None] if grey else x.permute(2, 0, 1)[None])
    if out is None:  # (H, W, 3): torch writes it as a channels-last (1, 3, H, W) view
        out = np.empty((height, width) + image.shape[2:], np.uint8)
    target = torch.from_numpy(out)
    target = target[None, None] if grey else target.permute(2, 0, 1)[None]  # channels last
    start = target.data_ptr()
    torch.ops.aten._upsample_bicubic2d_aa.out(x, [height, width], False, None, None,
                                              out=target)
    if target.data_ptr() != start:  # the kernel chose its own memory: copy back
        out[...] = (target[0, 0] if grey else target[0].permute(1, 2, 0)).numpy()
    return out


def _cubic(x: float, a: float = -0.5) -> float:
    """Return the bicubic kernel of torch's antialiased resize (a = -0.5) at ``x``."""
    x = abs(x)
    if x < 1.0:
        return ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
    if x < 2.0:
        return (((x - 5.0) * x + 8.0) * x - 4.0) * a
    return 0.0


#: Outputs per matrix product in :func:`_shrink_numpy` (their inputs overlap little).
_CHUNK = 8


@functools.lru_cache(maxsize=16)
def _axis_weights(n_in: int, n_out: int) -> tuple[int, tuple[tuple[int, int, int, int,
                                                                   np.ndarray], ...]]:
    """Return the integer weights torch resamples one axis ``n_in`` -> ``n_out`` with.

    As torch computes them (``_compute_indices_min_size_weights_aa`` and the uint8 kernel's
    ``_compute_weights_aa``): each output's float weights over its support, normalised,
    then scaled by ``2**precision`` (the largest precision whose weights fit int16) and
    rounded half away from zero. Returns the precision and, per chunk of outputs
    ``[o0, o1)``, the input span ``[lo, hi)`` and the (hi - lo, o1 - o0) weights.
    """
    scale = n_in / n_out
    support = 2.0 * scale if scale >= 1.0 else 2.0
    invscale = 1.0 / scale if scale >= 1.0 else 1.0
    rows = []
    for i in range(n_out):
        center = scale * (i + 0.5)
        xmin = max(int(center - support + 0.5), 0)
        xsize = min(int(center + support + 0.5), n_in) - xmin
        weights = [_cubic((j + xmin - center + 0.5) * invscale) for j in range(xsize)]
        total = sum(weights)
        if total != 0.0:
            weights = [v / total for v in weights]
        rows.append((xmin, weights))
    w_max = max(max(weights) for _, weights in rows)
    precision = 0
    while precision < 22 and int(0.5 + w_max * (1 << (precision + 1))) < (1 << 15):
        precision += 1
    one = 1 << precision
    chunks = []
    for o0 in range(0, n_out, _CHUNK):
        part = rows[o0:o0 + _CHUNK]
        lo = min(xmin for xmin, _ in part)
        hi = max(xmin + len(weights) for xmin, weights in part)
        matrix = np.zeros((hi - lo, len(part)))
        for k, (xmin, weights) in enumerate(part):
            for j, v in enumerate(weights):
                matrix[xmin - lo + j, k] = int(v * one - 0.5) if v < 0 else int(v * one + 0.5)
        chunks.append((o0, o0 + len(part), lo, hi, matrix))
    return precision, tuple(chunks)


def _resample(x: np.ndarray, n_out: int, axis: int) -> np.ndarray:
    """One pass of the integer kernel along ``axis`` (0 or 1) of a float64 matrix ``x``.

    Every sum is an integer below 2**53, so float64 products add up exactly; the result is
    rounded and clamped to 0..255 as torch does between and after its passes.
    """
    precision, chunks = _axis_weights(x.shape[axis], n_out)
    if axis == 1:
        out = np.empty((x.shape[0], n_out))
        for o0, o1, lo, hi, matrix in chunks:
            np.matmul(x[:, lo:hi], matrix, out=out[:, o0:o1])
    else:
        out = np.empty((n_out, x.shape[1]))
        for o0, o1, lo, hi, matrix in chunks:
            np.matmul(matrix.T, x[lo:hi], out=out[o0:o1])
    out += 1 << (precision - 1)
    out *= 1.0 / (1 << precision)
    np.floor(out, out=out)
    return np.clip(out, 0, 255, out=out)


def _shrink_numpy(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """Resize as torch's uint8 antialiased bicubic kernel, in numpy: the same bytes.

    torch runs the horizontal pass first, rounds to uint8, then the vertical pass; a pass
    whose size does not change is skipped.
    """
    grey = image.ndim == 2
    planes = image[:, :, None] if grey else image
    h, w, c = planes.shape
    x = planes.transpose(0, 2, 1).reshape(h * c, w).astype(np.float64)  # rows (y, channel)
    if width != w:
        x = _resample(x, width, axis=1)
    x = x.reshape(h, c * width)
    if height != h:
        x = _resample(x, height, axis=0)
    out = x.reshape(height, c, width).transpose(0, 2, 1).astype(np.uint8)
    return out[:, :, 0] if grey else out
