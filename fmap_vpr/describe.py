"""Describing image sets with a backbone: batched extraction, progress bar, on-disk cache."""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from fmap_vpr.fileio import atomic_path
from fmap_vpr.images import iter_batches


def _progress(total: int, desc: str, enabled: bool):
    from tqdm import tqdm
    return tqdm(total=total, desc=desc, unit='img', disable=not enabled, leave=False)


def describe_paths(extractor, paths: Sequence, desc: str = 'describe',
                   progress: bool = True, cache_dir=None) -> np.ndarray:
    """Return pooled descriptors (N, C, 5) of image files, batch by batch.

    With ``cache_dir``, results are stored under a key made of the extractor's metadata and
    the files' names, sizes and modification times, and reused when nothing changed.
    """
    paths = [Path(p) for p in paths]
    cache_file = None
    if cache_dir is not None:
        key = hashlib.sha256(json.dumps({
            'extractor': extractor.metadata(),
            'files': [(str(p.resolve()), p.stat().st_size, p.stat().st_mtime_ns)
                      for p in paths]}, sort_keys=True, default=str).encode()).hexdigest()
        cache_file = Path(cache_dir) / f'{extractor.backbone}-{key[:20]}.npy'
        if cache_file.is_file():
            return np.load(cache_file)
    out = np.empty((len(paths), extractor.num_maps, 5), dtype=np.float32)
    batch = getattr(extractor, 'batch_size', 16)
    with _progress(len(paths), desc, progress) as bar:
        done = 0
        for images in iter_batches(paths, batch):
            out[done:done + len(images)] = extractor.describe(images)
            done += len(images)
            bar.update(len(images))
    if cache_file is not None:
        os.makedirs(cache_file.parent, exist_ok=True)
        with atomic_path(cache_file, suffix='.npy') as tmp:
            with open(tmp, 'wb') as f:
                np.save(f, out)
    return out
