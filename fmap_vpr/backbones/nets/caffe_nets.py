"""The named Caffe backbones as torch networks (an imported :class:`CaffeNet` each)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch

from fmap_vpr.backbones.caffe import CaffeNet, load_converted
from fmap_vpr.backbones.nets.base import Backbone
from fmap_vpr.backbones.registry import get_spec
from fmap_vpr.backbones.spec import BackboneSpec
from fmap_vpr.errors import FmapVprError, WeightsError


class CaffeBackbone(Backbone):
    """A named backbone backed by an imported Caffe network."""

    def __init__(self, spec: BackboneSpec, net: CaffeNet, source: str = 'network') -> None:
        super().__init__(spec)
        self.net = net
        self.taps: dict[str, str] = {}
        problems = []
        for layer, channels in spec.layers.items():
            found = None
            for candidate in spec.extra['taps'][layer]:
                try:
                    found = net.resolve_tap(candidate)
                    break
                except FmapVprError:
                    continue
            if found is None:
                problems.append(f'no layer {" or ".join(spec.extra["taps"][layer])} '
                                f'(for {layer})')
                continue
            shape = net.output_shape(found)
            if len(shape) != 3 or shape[0] != channels:
                problems.append(f'{layer} ({found}) has {shape[0]} channels, '
                                f'{spec.name} needs {channels}')
                continue
            self.taps[layer] = found
        if problems:
            raise WeightsError(f'{source} is not a {spec.name} network: ' + '; '.join(problems))
        self.mean_bgr = getattr(net, 'mean_bgr', None)

    def forward_to(self, x: torch.Tensor, layer: str) -> torch.Tensor:
        """Activations of canonical ``layer``; the network stops there."""
        if layer not in self.taps:
            raise FmapVprError(f'{self.spec.name} has no layer {layer!r}')
        out: torch.Tensor = self.net(x, stop=self.taps[layer])
        return out

    def forward_layers(self, x: torch.Tensor, layers: Sequence[str]) -> dict[str, torch.Tensor]:
        """Activations of several canonical ``layers`` in one pass (up to the deepest)."""
        unknown = [layer for layer in layers if layer not in self.taps]
        if unknown:
            raise FmapVprError(f'{self.spec.name} has no layer {unknown[0]!r}')
        order = list(self.spec.layers)
        deepest = max(layers, key=order.index)
        caught: dict[str, torch.Tensor | None] = {self.taps[layer]: None for layer in layers}
        self.net(x, stop=self.taps[deepest], collect=caught)
        out: dict[str, torch.Tensor] = {}
        for layer in layers:
            value = caught[self.taps[layer]]
            assert value is not None  # every layer up to the deepest ran
            out[layer] = value
        return out

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        """Output of the last layer (probabilities if the prototxt ends in Softmax)."""
        out: torch.Tensor = self.net(x)
        return out


def random_network(name: str) -> CaffeBackbone:
    """Build the named network from its built-in prototxt, randomly initialised."""
    spec = get_spec(name)
    return CaffeBackbone(spec, CaffeNet(spec.extra['prototxt']), 'built-in prototxt')


def load_converted_backbone(spec: BackboneSpec, path: Path) -> CaffeBackbone:
    """Build the named network from a file written by ``fmap-vpr convert-caffe``."""
    return CaffeBackbone(spec, load_converted(path, spec.name), str(path))
