"""The feature-map mask: which maps of a layer calibration kept, and its file format.

A plain mask (the paper) keeps maps of the layer that is matched. A Filter Early, Match Late
mask (``extraction_layer`` set) says which maps of an early ``layer`` stay; the others are
zeroed in the network and the descriptor is read from the later ``extraction_layer``.

``pooling`` names the pooling of the descriptors it was calibrated on (the paper's
``pool5`` unless a finer one, :class:`fmap_vpr.pooling.Pooling`): a mask filters maps, and
which maps change with appearance depends on how they were pooled, so a mask is only used
with descriptors pooled alike.

``database_fingerprint`` names the reference database the mask was calibrated against
(:attr:`fmap_vpr.database.ReferenceDatabase.fingerprint`): a recognition node refuses a mask
made for another database.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import ArrayLike

from fmap_vpr.errors import FmapVprError
from fmap_vpr.fileio import write_text_atomic
from fmap_vpr.pooling import REFERENCE_POOLING, Pooling

#: Version of the mask file layout (a file without one is version 1).
MASK_FORMAT_VERSION = 1


@dataclass
class FeatureMask:
    """Kept map indices of one backbone layer, with how calibration got them."""

    backbone: str
    layer: str
    num_maps: int
    kept: np.ndarray
    removal_counts: np.ndarray | None = None
    params: dict[str, Any] = field(default_factory=dict)
    pair_stamps: list[float] = field(default_factory=list)
    extraction_layer: str | None = None
    database_fingerprint: str | None = None
    pooling: str = REFERENCE_POOLING
    # (inputs, fingerprint) of the last fingerprint: the nodes stamp it on every message
    _fingerprint: tuple[tuple[Any, ...], str] | None = field(
        default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        """Normalise and check the kept indices and the pooling's name."""
        self.pooling = Pooling.parse(self.pooling).name
        self.kept = np.unique(np.asarray(self.kept, dtype=np.int64))
        if self.num_maps < 1:
            raise FmapVprError(f'mask has no maps (num_maps={self.num_maps})')
        if self.kept.size == 0:
            raise FmapVprError('mask keeps no map')
        if self.kept[0] < 0 or self.kept[-1] >= self.num_maps:
            raise FmapVprError(f'mask indices out of range 0..{self.num_maps - 1}')
        if self.removal_counts is not None:
            self.removal_counts = np.asarray(self.removal_counts, dtype=np.int64)

    @property
    def label(self) -> str:
        """Return the mask topic's label: ``"<backbone>/<layer>"``.

        For Filter Early, Match Late: ``"<backbone>/<layer>-><extraction layer>"``.
        """
        if self.extraction_layer:
            return f'{self.backbone}/{self.layer}->{self.extraction_layer}'
        return f'{self.backbone}/{self.layer}'

    @property
    def fingerprint(self) -> str:
        """Return 16 hex digits naming this mask (label, map count, kept maps, pooling).

        The reference pooling adds nothing (fingerprints made before poolings were recorded
        stay valid).
        """
        key = (self.label, self.num_maps, self.pooling, self.kept.tobytes())
        if self._fingerprint is not None and self._fingerprint[0] == key:
            return self._fingerprint[1]
        text = f'{self.label}:{self.num_maps}:' + ','.join(str(int(i)) for i in self.kept)
        if self.pooling != REFERENCE_POOLING:
            text += f':{self.pooling}'
        value = hashlib.sha256(text.encode()).hexdigest()[:16]
        self._fingerprint = (key, value)
        return value

    def zeroed_maps(self) -> tuple[str, list[int]]:
        """Return ``(filter_layer, maps to zero)`` of a Filter Early, Match Late mask."""
        if not self.extraction_layer:
            raise FmapVprError(f'mask {self.label} is not a Filter Early, Match Late mask (one '
                               'has an extraction layer: calibration_node -p method:=feml '
                               'writes it)')
        return self.layer, np.flatnonzero(~self.as_bool()).tolist()

    def as_bool(self) -> np.ndarray:
        """Return a (num_maps,) boolean array, True for kept maps."""
        flags = np.zeros(self.num_maps, dtype=bool)
        flags[self.kept] = True
        return flags

    @classmethod
    def from_flags(cls, backbone: str, layer: str, flags: ArrayLike,
                   **kwargs: Any) -> FeatureMask:
        """Build a mask from a 0/1 sequence of length num_maps."""
        flags = np.asarray(flags).astype(bool)
        return cls(backbone, layer, int(flags.size), np.flatnonzero(flags), **kwargs)

    @classmethod
    def all_maps(cls, backbone: str, layer: str, num_maps: int) -> FeatureMask:
        """Return the mask that keeps every map."""
        return cls(backbone, layer, num_maps, np.arange(num_maps))

    def to_dict(self) -> dict[str, Any]:
        """Return a JSON/YAML-serialisable dict."""
        return {
            'format_version': MASK_FORMAT_VERSION,
            'backbone': self.backbone,
            'layer': self.layer,
            'num_maps': int(self.num_maps),
            'kept': [int(i) for i in self.kept],
            'removal_counts': (None if self.removal_counts is None
                               else [int(c) for c in self.removal_counts]),
            'params': self.params,
            'pair_stamps': [float(s) for s in self.pair_stamps],
            'extraction_layer': self.extraction_layer,
            'database_fingerprint': self.database_fingerprint,
            'pooling': self.pooling,
        }

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the mask atomically as YAML (.yaml/.yml) or JSON (anything else)."""
        path = Path(path)
        data = self.to_dict()
        if path.suffix.lower() in ('.yaml', '.yml'):
            text = yaml.safe_dump(data, sort_keys=False)
        else:
            text = json.dumps(data, indent=1)
        write_text_atomic(path, text)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> FeatureMask:
        """Read a mask file written by :meth:`save`."""
        path = Path(path)
        try:
            text = path.read_text(encoding='utf-8')
        except OSError as exc:
            raise FmapVprError(f'cannot read mask file {path}: {exc.strerror}') from None
        except UnicodeDecodeError:
            raise FmapVprError(f'{path} is not a feature-mask file (binary data)') from None
        try:
            data = yaml.safe_load(text)  # YAML is a superset of JSON
            version = data.get('format_version', MASK_FORMAT_VERSION)  # absent: version 1
            if version != MASK_FORMAT_VERSION:
                raise FmapVprError(f'{path}: unsupported feature-mask format {version!r} '
                                   f'(this fmap_vpr reads {MASK_FORMAT_VERSION})')
            return cls(data['backbone'], data['layer'], int(data['num_maps']),
                       np.asarray(data['kept'], dtype=np.int64),
                       data.get('removal_counts'), data.get('params') or {},
                       data.get('pair_stamps') or [], data.get('extraction_layer'),
                       data.get('database_fingerprint'),
                       data.get('pooling') or REFERENCE_POOLING)  # absent: written before
        except (yaml.YAMLError, KeyError, TypeError, ValueError, AttributeError) as exc:
            raise FmapVprError(f'{path} is not a feature-mask file: {exc}') from None

    def check_compatible(self, backbone: str, layer: str, num_maps: int,
                         pooling: str | None = None) -> None:
        """Raise if this mask was made for another backbone, layer, map count or pooling.

        ``pooling`` None: not checked.
        """
        if (self.backbone, self.layer, self.num_maps) != (backbone, layer, num_maps):
            raise FmapVprError(
                f'mask is for {self.label} with {self.num_maps} maps, '
                f'but {backbone}/{layer} has {num_maps} maps')
        if pooling is not None and Pooling.parse(pooling).name != self.pooling:
            raise FmapVprError(
                f'mask {self.label} was calibrated on {self.pooling} pooling, the '
                f'descriptors are {Pooling.parse(pooling).name}: calibrate with this '
                'pooling')
