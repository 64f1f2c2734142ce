"""CNN backbones for Feature Map Filtering: registry, truncated models and weight loading.

``list_backbones()``, ``get_spec(name)`` and ``resolve_layer(name, layer)`` describe the
registered networks; ``load_backbone(name, weights)`` builds one with its weights (never
downloading anything) and ``create_model(name)`` builds it randomly initialised. Only
building a network imports torch (the networks are in :mod:`fmap_vpr.backbones.nets`).
"""

from typing import TYPE_CHECKING, Any

from fmap_vpr.backbones.registry import (
    create_model,
    get_spec,
    layers_table,
    list_backbones,
    load_backbone,
    locate_weights,
    resolve_layer,
)
from fmap_vpr.backbones.spec import DEFAULT_BACKBONE, BackboneSpec, Normalisation

if TYPE_CHECKING:
    from fmap_vpr.backbones.caffe import CaffeNet, convert_caffe, load_converted
    from fmap_vpr.backbones.nets.base import Backbone

#: Names exported from modules that import torch: imported on first use.
_WITH_TORCH = {'Backbone': 'fmap_vpr.backbones.nets.base', 'CaffeNet': 'fmap_vpr.backbones.caffe',
               'convert_caffe': 'fmap_vpr.backbones.caffe',
               'load_converted': 'fmap_vpr.backbones.caffe'}


def __getattr__(name: str) -> Any:
    """Import the torch-side exports (:data:`_WITH_TORCH`) when first used."""
    if name in _WITH_TORCH:
        import importlib

        return getattr(importlib.import_module(_WITH_TORCH[name]), name)
    raise AttributeError(f'module {__name__!r} has no attribute {name!r}')

__all__ = ['DEFAULT_BACKBONE', 'Backbone', 'BackboneSpec', 'CaffeNet', 'Normalisation',
           'convert_caffe', 'create_model', 'get_spec', 'layers_table', 'list_backbones',
           'load_backbone', 'load_converted', 'locate_weights', 'resolve_layer']
