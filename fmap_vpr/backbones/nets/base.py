"""Common base of the torch backbones: truncated forward pass along a module path."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn

from fmap_vpr.backbones.spec import BackboneSpec
from fmap_vpr.errors import FmapVprError


def run_path(module: nn.Module, x: torch.Tensor, parts: list[str]) -> torch.Tensor:
    """Run ``module`` on ``x`` but stop at the submodule ``parts`` (a split module path).

    Sequential containers run their children up to the named one and recurse into it;
    other modules must implement ``run_to(x, parts)``. Nothing after the tap is computed.
    """
    if not parts:
        out: torch.Tensor = module(x)
        return out
    if isinstance(module, nn.Sequential):
        index = int(parts[0])
        for i in range(index):
            x = module[i](x)
        return run_path(module[index], x, parts[1:])
    run_to = getattr(module, 'run_to', None)
    if run_to is None:
        raise FmapVprError(f'cannot tap inside {type(module).__name__} at {".".join(parts)}')
    tapped: torch.Tensor = run_to(x, parts)
    return tapped


class Backbone(nn.Module):
    """A feature extractor network that can stop at a named layer."""

    def __init__(self, spec: BackboneSpec) -> None:
        super().__init__()
        self.spec = spec
        self.has_classifier = self.spec.has_classifier
        self.weights_path: Path | None = None

    def forward_to(self, x: torch.Tensor, layer: str) -> torch.Tensor:
        """Activations of canonical ``layer`` for the normalised input batch ``x``."""
        if layer not in self.spec.layers:
            raise FmapVprError(f'{self.spec.name} has no layer {layer!r}')
        return run_path(self, x, layer.split('.'))

    def forward_layers(self, x: torch.Tensor, layers: Sequence[str]) -> dict[str, torch.Tensor]:
        """Activations of several canonical ``layers`` in one pass, up to the deepest only.

        The deepest layer is what :meth:`forward_to` returns; the others are caught on the
        way by forward hooks on their modules (module path = layer name).
        """
        unknown = [layer for layer in layers if layer not in self.spec.layers]
        if unknown:
            raise FmapVprError(f'{self.spec.name} has no layer {unknown[0]!r}')
        order = list(self.spec.layers)
        deepest = max(layers, key=order.index)
        caught: dict[str, torch.Tensor] = {}
        handles = []
        for layer in set(layers) - {deepest}:
            def keep(_module: nn.Module, _args: tuple[Any, ...], output: torch.Tensor,
                     name: str = layer) -> None:
                caught[name] = output
            handles.append(self.get_submodule(layer).register_forward_hook(keep))
        try:
            caught[deepest] = self.forward_to(x, deepest)
        finally:
            for handle in handles:
                handle.remove()
        missing = [layer for layer in layers if layer not in caught]
        if missing:
            raise FmapVprError(f'{self.spec.name}: layer {missing[0]} was not reached on the way '
                               f'to {deepest}')
        return {layer: caught[layer] for layer in layers}

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        """Full forward pass to the classifier output."""
        raise NotImplementedError

    def classify(self, x: torch.Tensor) -> torch.Tensor:
        """Classifier outputs for the normalised batch ``x`` (FmapVprError without a head)."""
        if not self.has_classifier:
            raise FmapVprError(f'{self.spec.name}: these weights have no classifier head')
        return self.logits(x)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Compute :meth:`logits`."""
        return self.logits(x)


class FeaturesBackbone(Backbone):
    """A torchvision-style network whose taps lie in its first stage, ``features``."""

    features: nn.Sequential

    def run_to(self, x: torch.Tensor, parts: list[str]) -> torch.Tensor:
        """Run ``features`` up to the tap only."""
        if parts[0] != 'features':
            raise KeyError(parts[0])
        return run_path(self.features, x, parts[1:])
