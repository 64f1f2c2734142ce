"""The backbone registry: every module of this package that defines ``SPECS`` is a backbone.

Adding a backbone is one file here with its :class:`~fmap_vpr.backbones.spec.BackboneSpec`
(layers, weights location, its factory as a :class:`~fmap_vpr.backbones.spec.Deferred`)
and one in :mod:`fmap_vpr.backbones.nets` with its torch network. The specs import no
torch: listing backbones, resolving layers and locating weights stay cheap. The functions
below are generic over the specs.
"""

from __future__ import annotations

import functools
import importlib
import os
import pkgutil
from typing import TYPE_CHECKING

import fmap_vpr.backbones as package
from fmap_vpr.backbones.spec import DEFAULT_BACKBONE, BackboneSpec
from fmap_vpr.backbones.weights import load_state_dict_backbone
from fmap_vpr.backbones.weights import locate_weights as _locate
from fmap_vpr.errors import FmapVprError

if TYPE_CHECKING:
    from pathlib import Path

    import torch

    from fmap_vpr.backbones.nets.base import Backbone

#: Modules of the package that are infrastructure, not backbones.
_NOT_BACKBONES = frozenset({'registry', 'spec', 'weights'})


@functools.cache
def _registry() -> dict[str, BackboneSpec]:
    specs: dict[str, BackboneSpec] = {}
    for info in pkgutil.iter_modules(package.__path__):
        if info.ispkg or info.name in _NOT_BACKBONES:
            continue
        module = importlib.import_module(f'{package.__name__}.{info.name}')
        for spec in getattr(module, 'SPECS', ()):
            if spec.name in specs:
                raise ValueError(f'backbone {spec.name} is defined twice')
            specs[spec.name] = spec
    return specs


def list_backbones() -> list[str]:
    """Names of all registered backbones, the default first."""
    names = sorted(_registry())
    names.remove(DEFAULT_BACKBONE)
    return [DEFAULT_BACKBONE, *names]


def get_spec(name: str) -> BackboneSpec:
    """Return the spec of ``name``; unknown names raise FmapVprError listing valid ones."""
    try:
        return _registry()[name]
    except (KeyError, TypeError):
        raise FmapVprError(f'unknown backbone {name!r}; valid backbones: '
                           f'{", ".join(list_backbones())}') from None


def resolve_layer(backbone: str, layer: str | None) -> str:
    """Canonical layer name for ``layer`` (an alias or canonical name; None = default)."""
    return get_spec(backbone).resolve_layer(layer)


def layers_table() -> list[tuple[str, str, tuple[str, ...], int]]:
    """(backbone, canonical layer, its aliases, channel count) for every tap-able layer."""
    return [(name, layer, get_spec(name).aliases_of(layer), channels)
            for name in list_backbones() for layer, channels in get_spec(name).layers.items()]


def create_model(name: str) -> Backbone:
    """Backbone ``name`` with random weights, in eval mode (for tests and timing)."""
    return get_spec(name).factory().eval()


def locate_weights(name: str, weights: str | os.PathLike[str] | None = None) -> Path:
    """Find the weights file of backbone ``name`` (see :func:`weights.locate_weights`)."""
    return _locate(get_spec(name), weights)


def load_backbone(name: str, weights: str | os.PathLike[str] | None = None,
                  device: str | torch.device = 'cpu') -> Backbone:
    """Backbone ``name`` with its weights loaded and checked, in eval mode on ``device``.

    The result has ``.spec``, ``.weights_path`` and ``.has_classifier``. Missing or
    mismatched weights raise WeightsError saying what is wrong.
    """
    spec = get_spec(name)
    path = _locate(spec, weights)
    model = (spec.loader or load_state_dict_backbone)(spec, path)
    model.weights_path = path
    return model.eval().to(device)
