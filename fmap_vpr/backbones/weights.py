"""Locating, reading and checking weight files (nothing is ever downloaded).

Locating and hashing need no torch (a node on a cached compiled model only locates and
hashes); reading and loading import it.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fmap_vpr.backbones.spec import BackboneSpec
from fmap_vpr.errors import WeightsError

if TYPE_CHECKING:
    import torch
    from torch import nn

    from fmap_vpr.backbones.nets.base import Backbone

WEIGHTS_DIR_ENV = 'FMAP_VPR_WEIGHTS_DIR'
_SHA_CACHE: dict[tuple[str, int, int], str] = {}


def package_file(package: str, *parts: str) -> Path | None:
    """Path of a data file inside an installed top-level package, without importing it."""
    try:
        spec = importlib.util.find_spec(package)
    except (ImportError, ValueError):
        return None
    if spec is None or not spec.submodule_search_locations:
        return None
    for location in spec.submodule_search_locations:
        candidate = Path(location).joinpath(*parts)
        if candidate.is_file():
            return candidate
    return None


def weights_dir_file(filename: str) -> Path | None:
    """``$FMAP_VPR_WEIGHTS_DIR/filename`` when that variable is set and the file exists."""
    directory = os.environ.get(WEIGHTS_DIR_ENV)
    if not directory:
        return None
    candidate = Path(directory).expanduser() / filename
    return candidate if candidate.is_file() else None


def explicit_file(weights: str | os.PathLike[str], backbone: str) -> Path:
    """Check that a user-given weights path exists."""
    path = Path(weights).expanduser()
    if not path.is_file():
        raise WeightsError(f'weights file for {backbone} not found: {path}')
    return path


def sha256_prefix(path: Path, length: int = 12) -> str:
    """First ``length`` hex digits of the file's SHA-256 (cached per path/size/mtime)."""
    st = path.stat()
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    if key not in _SHA_CACHE:
        digest = hashlib.sha256()
        with open(path, 'rb') as f:
            for chunk in iter(lambda: f.read(1 << 20), b''):
                digest.update(chunk)
        _SHA_CACHE[key] = digest.hexdigest()
    return _SHA_CACHE[key][:length]


def read_torch_file(path: Path, backbone: str) -> Any:
    """``torch.load`` a weights file safely (weights_only), as WeightsError on failure."""
    import torch

    try:
        return torch.load(path, map_location='cpu', weights_only=True)
    except Exception as exc:  # any failure means unusable weights
        raise WeightsError(f'cannot read {backbone} weights {path}: {exc}') from exc


def unwrap_state_dict(obj: object, path: Path, backbone: str) -> dict[str, torch.Tensor]:
    """Get the tensor dict out of a checkpoint (plain, {'state_dict': ...}, DataParallel)."""
    import torch

    if isinstance(obj, Mapping):
        for key in ('state_dict', 'model'):
            if key in obj and isinstance(obj[key], Mapping):
                obj = obj[key]
                break
    if not isinstance(obj, Mapping) or not all(isinstance(v, torch.Tensor)
                                                for v in obj.values()):
        raise WeightsError(f'{path} is not a {backbone} state dict (expected a mapping of '
                           'parameter names to tensors)')
    state = dict(obj)
    if state and all(k.startswith('module.') for k in state):
        state = {k[len('module.'):]: v for k, v in state.items()}
    return state


def _listing(names: list[str], limit: int = 8) -> str:
    shown = ', '.join(names[:limit])
    return shown + (f', ... ({len(names)} in all)' if len(names) > limit else '')


def load_checked(model: nn.Module, state: Mapping[str, torch.Tensor], source: str,
                 optional_prefixes: tuple[str, ...] = ()) -> list[str]:
    """Load ``state`` into ``model`` after checking keys and shapes.

    Raises WeightsError naming missing keys, unexpected keys and shape mismatches.
    BatchNorm ``num_batches_tracked`` buffers may be absent. When *all* keys under one of
    ``optional_prefixes`` are absent (e.g. a checkpoint without the classifier head) the
    load succeeds and the absent prefixes are returned.
    """
    expected = model.state_dict()
    missing = [k for k in expected if k not in state and not k.endswith('num_batches_tracked')]
    absent_prefixes = []
    for prefix in optional_prefixes:
        under = [k for k in expected if k.startswith(prefix)
                 and not k.endswith('num_batches_tracked')]
        if under and all(k in missing for k in under):
            absent_prefixes.append(prefix)
            missing = [k for k in missing if not k.startswith(prefix)]
    unexpected = [k for k in state if k not in expected]
    mismatched = [f'{k}: file {tuple(state[k].shape)} vs network {tuple(expected[k].shape)}'
                  for k in expected if k in state and state[k].shape != expected[k].shape]
    problems = []
    if missing:
        problems.append(f'missing keys: {_listing(missing)}')
    if unexpected:
        problems.append(f'unexpected keys: {_listing(unexpected)}')
    if mismatched:
        problems.append(f'shape mismatch: {_listing(mismatched, 4)}')
    if problems:
        raise WeightsError(f'weights {source} do not fit the network: ' + '; '.join(problems))
    full = dict(expected)
    full.update({k: v.to(expected[k].dtype) for k, v in state.items()})
    model.load_state_dict(full, strict=True)
    return absent_prefixes


def locate_weights(spec: BackboneSpec, weights: str | os.PathLike[str] | None = None) -> Path:
    """Find the weights file of ``spec``: ``weights`` if given, else its default places.

    Defaults (:class:`~fmap_vpr.backbones.spec.WeightsLocation`): the pip package that ships
    the file, then ``$FMAP_VPR_WEIGHTS_DIR``. Raises WeightsError saying how to get it.
    """
    if weights is not None:
        return explicit_file(weights, spec.name)
    loc = spec.weights_location
    found = package_file(loc.package, loc.package_dir, loc.filename) if loc.package else None
    found = found or weights_dir_file(loc.filename)
    if found is None:
        raise WeightsError(f'{spec.name} weights {loc.filename} not found: {loc.install_hint}'
                           f'; or put the file in ${WEIGHTS_DIR_ENV}, or pass weights=PATH '
                           '(--weights PATH)')
    return found


def load_state_dict_backbone(spec: BackboneSpec, path: Path) -> Backbone:
    """Build ``spec``'s network and load a torch state-dict file into it (checked).

    Keys under ``spec.head_prefix`` may all be absent (a features-only checkpoint): the
    network then has no classifier.
    """
    model = spec.factory()
    state = unwrap_state_dict(read_torch_file(path, spec.name), path, spec.name)
    prefixes = (spec.head_prefix,) if spec.head_prefix else ()
    absent = load_checked(model, state, str(path), optional_prefixes=prefixes)
    model.has_classifier = not absent
    return model
