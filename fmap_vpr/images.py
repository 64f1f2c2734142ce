"""Image folders and position files: reading with clear errors."""

from __future__ import annotations

import csv
from collections.abc import Iterator, Sequence
from pathlib import Path

import cv2
import numpy as np

from fmap_vpr.errors import FmapVprError
from fmap_vpr.geo import latlon_to_local

IMAGE_SUFFIXES = {'.png', '.jpg', '.jpeg', '.bmp', '.tif', '.tiff', '.ppm', '.pgm', '.webp'}


def list_images(folder) -> list[Path]:
    """Return the image files of ``folder`` sorted by name; error if none."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FmapVprError(f'image folder {folder} does not exist')
    files = sorted(p for p in folder.iterdir()
                   if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise FmapVprError(f'no images ({", ".join(sorted(IMAGE_SUFFIXES))}) in {folder}')
    return files


def read_image(path) -> np.ndarray:
    """Read an image file as uint8 RGB (H, W, 3)."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None or img.size == 0:
        raise FmapVprError(f'cannot read image {path} (missing, truncated or not an image)')
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def iter_batches(paths: Sequence, batch_size: int) -> Iterator[list[np.ndarray]]:
    """Yield lists of decoded RGB images, ``batch_size`` at a time."""
    for start in range(0, len(paths), batch_size):
        yield [read_image(p) for p in paths[start:start + batch_size]]


def load_positions_csv(path, origin=None) -> tuple[np.ndarray, tuple | None]:
    """Read positions from a CSV with a header: ``x,y[,z]`` metres or ``lat,lon[,alt]``.

    Other columns (index, timestamp, ...) are ignored. Returns (N, 3) local metres and the
    lat/lon origin used (None for metric files). Give ``origin`` to share a frame.
    """
    path = Path(path)
    if not path.is_file():
        raise FmapVprError(f'positions file {path} does not exist')
    with open(path, newline='', encoding='utf-8') as f:
        reader = csv.DictReader(f)
        cols = {c.strip().lower(): c for c in (reader.fieldnames or [])}
        rows = list(reader)
    if not rows:
        raise FmapVprError(f'positions file {path} has no rows')

    def column(name):
        try:
            return np.array([float(r[cols[name]]) for r in rows])
        except (ValueError, TypeError):
            raise FmapVprError(f'{path}: non-numeric value in column {name!r}') from None

    if 'x' in cols and 'y' in cols:
        z = column('z') if 'z' in cols else np.zeros(len(rows))
        return np.column_stack([column('x'), column('y'), z]), None
    lat_key = next((k for k in ('lat', 'latitude') if k in cols), None)
    lon_key = next((k for k in ('lon', 'lng', 'longitude') if k in cols), None)
    if lat_key and lon_key:
        lat, lon = column(lat_key), column(lon_key)
        alt = column('alt') if 'alt' in cols else None
        if origin is None:
            origin = (float(lat[0]), float(lon[0]), 0.0)
        return latlon_to_local(lat, lon, alt, origin), origin
    raise FmapVprError(f'{path}: need columns x,y[,z] or lat,lon[,alt]; '
                       f'found {list(cols)}')
