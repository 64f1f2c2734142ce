"""Images: listing a dataset folder in sequence order, reading frames as RGB, resizing.

:func:`resize_image` is the one resize of the project (extractor, ``convert --resize``):
shrinking low-passes first, as MATLAB's ``imresize`` used by the authors does.
"""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from fmap_vpr.errors import FmapVprError

#: How :func:`resize_image` resizes (recorded in databases: descriptors depend on it).
RESIZE_METHOD = 'bicubic-antialiased'
IMAGE_SUFFIXES = frozenset({'.png', '.jpg', '.jpeg', '.bmp', '.tif', '.tiff', '.ppm', '.pgm',
                            '.webp'})


def natural_key(name: str) -> list:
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


def resize_image(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """Resize a uint8 RGB (H, W, 3) or grey (H, W) image to ``height`` x ``width``.

    Shrinking uses an antialiased bicubic filter (the kernel widened by the scale factor,
    like MATLAB's ``imresize`` and PIL): OpenCV's Lanczos and cubic kernels keep a fixed
    support and alias when shrinking (fine textures turn into false patterns). Enlarging
    in both directions uses OpenCV's Lanczos (no aliasing when enlarging).
    """
    h, w = image.shape[:2]
    if (h, w) == (height, width):
        return image
    if height >= h and width >= w:
        return cv2.resize(image, (width, height), interpolation=cv2.INTER_LANCZOS4)
    grey = image.ndim == 2
    if not image.flags.writeable:  # e.g. a view of a message buffer: torch wants its own
        image = image.copy()
    x = torch.from_numpy(np.ascontiguousarray(image))
    x = (x[None, None] if grey else x.permute(2, 0, 1)[None])
    out = F.interpolate(x, size=(height, width), mode='bicubic', antialias=True,
                        align_corners=False)[0].numpy()
    # torch returns planes (3, h, w): interleave them in one pass (a strided numpy copy of
    # the transposed view took half a millisecond, half the resize itself).
    return out[0] if grey else cv2.merge(list(out))
