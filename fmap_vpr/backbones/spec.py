"""What describes a backbone: layers, preprocessing, where its weights are, how to build it.

A leaf module (no model code, no torch): every backbone module of this package defines its
``SPECS`` with these types and the registry (:mod:`fmap_vpr.backbones.registry`) collects
them; the networks themselves (torch) live in :mod:`fmap_vpr.backbones.nets` and are
imported only when one is built (:class:`Deferred`).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fmap_vpr.errors import FmapVprError

if TYPE_CHECKING:  # only for annotations: the model classes import this module
    from fmap_vpr.backbones.nets.base import Backbone

#: The backbone of the CLI, the nodes and the Python API when none is named.
DEFAULT_BACKBONE = 'efficientnet_lite0'

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
CAFFE_IMAGENET_MEAN_BGR = (104.0, 117.0, 123.0)


@dataclass(frozen=True)
class Normalisation:
    """How a resized uint8 image becomes the network input.

    The image is put in ``channel_order`` ('RGB' or 'BGR'), converted to float and
    multiplied by ``scale``; then ``(x - mean) / std`` per channel, with ``mean`` and
    ``std`` given in that same channel order and after scaling.
    """

    channel_order: str
    scale: float
    mean: tuple[float, float, float]
    std: tuple[float, float, float]

    def describe(self) -> str:
        """One-line human-readable description."""
        rng = '0..1' if self.scale != 1.0 else '0..255'
        return (f'{self.channel_order}, x*{self.scale:g} ({rng}), (x - {list(self.mean)})'
                f' / {list(self.std)}')

    def as_dict(self) -> dict[str, Any]:
        """Plain-data form for metadata files."""
        return {'channel_order': self.channel_order, 'scale': self.scale,
                'mean': list(self.mean), 'std': list(self.std)}


IMAGENET_NORM = Normalisation('RGB', 1.0 / 255.0, IMAGENET_MEAN, IMAGENET_STD)
TFLITE_NORM = Normalisation('RGB', 1.0, (127.0, 127.0, 127.0), (128.0, 128.0, 128.0))
CAFFE_NORM = Normalisation('BGR', 1.0, CAFFE_IMAGENET_MEAN_BGR, (1.0, 1.0, 1.0))


@dataclass(frozen=True)
class WeightsLocation:
    """Where a backbone's weights file is looked for; nothing is ever downloaded.

    The file ``filename`` is searched in the installed pip ``package`` (import name) under
    ``package_dir``, then in ``$FMAP_VPR_WEIGHTS_DIR``. ``install_hint`` tells a user how to
    get it (shown when it is missing).
    """

    filename: str
    install_hint: str
    package: str | None = None
    package_dir: str = ''


@dataclass(frozen=True)
class Deferred:
    """``module.name(*args, ...)``, imported at the first call: specs stay torch-free.

    A node that runs a compiled model from the cache never builds a network, so it never
    imports torch (:mod:`fmap_vpr.lazy_torch`).
    """

    module: str
    name: str
    args: tuple[Any, ...] = ()

    def __call__(self, *args: object, **kwargs: object) -> Any:
        """Import the target and call it with ``args`` first, then the call's arguments."""
        target = getattr(importlib.import_module(self.module), self.name)
        return target(*self.args, *args, **kwargs)


@dataclass(frozen=True)
class BackboneSpec:
    """Static description of one backbone.

    ``layers`` maps canonical layer names (module paths of the torch model, or Caffe layer
    names) to channel counts, ordered early to late; ``aliases`` maps friendly names (e.g.
    'conv3') to canonical names. ``factory`` builds the network with random weights;
    ``loader`` builds it from a weights file (default: a torch state dict loaded into
    ``factory()``, where keys under ``head_prefix`` may be absent: a features-only file).
    """

    name: str
    input_size: tuple[int, int]
    layers: dict[str, int]
    aliases: dict[str, str]
    default_layer: str
    normalisation: Normalisation
    weights: str
    family: str
    factory: Callable[[], Backbone]
    weights_location: WeightsLocation
    head_prefix: str | None = None
    loader: Callable[[BackboneSpec, Path], Backbone] | None = None
    notes: str = ''
    has_classifier: bool = True
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        """Check the aliases and the default layer."""
        for alias, target in self.aliases.items():
            if target not in self.layers:
                raise ValueError(f'{self.name}: alias {alias} -> unknown layer {target}')
            if alias in self.layers and alias != target:
                raise ValueError(f'{self.name}: alias {alias} shadows a canonical layer')
        if self.default_layer not in self.layers:
            raise ValueError(f'{self.name}: default layer {self.default_layer} unknown')

    @property
    def preprocessing(self) -> str:
        """Human-readable preprocessing description."""
        h, w = self.input_size
        return f'resize {h}x{w} (antialiased when shrinking); {self.normalisation.describe()}'

    def resolve_layer(self, layer: str | None) -> str:
        """Canonical layer name for ``layer`` (an alias or canonical name; None = default)."""
        if layer is None:
            return self.default_layer
        if layer in self.layers:
            return layer
        if layer in self.aliases:
            return self.aliases[layer]
        alias_text = ', '.join(f'{a} (= {c})' for a, c in self.aliases.items())
        raise FmapVprError(
            f'unknown layer {layer!r} for backbone {self.name}; valid layers: '
            f'{", ".join(self.layers)}' + (f'; aliases: {alias_text}' if alias_text else ''))

    def aliases_of(self, layer: str) -> tuple[str, ...]:
        """Friendly names of canonical ``layer``."""
        return tuple(a for a, target in self.aliases.items() if target == layer)
