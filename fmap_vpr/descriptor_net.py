"""The graph both runtimes run (torch): uint8 RGB batch -> normalised -> backbone -> pool5."""

from __future__ import annotations

import torch
from torch import nn

from fmap_vpr.backbones import Normalisation
from fmap_vpr.backbones.nets.base import Backbone
from fmap_vpr.pooling import pool5_tensor


class DescriptorNet(nn.Module):
    """uint8 (N, H, W, 3) RGB -> normalised input -> backbone to ``layer`` -> (N, C, 5)."""

    def __init__(self, model: Backbone, layer: str, normalisation: Normalisation,
                 overlap: bool = True) -> None:
        super().__init__()
        self.model = model
        self.layer = layer
        self.overlap = overlap
        self.normalisation = normalisation
        self.bgr = normalisation.channel_order == 'BGR'
        self.scale = float(normalisation.scale)
        self.register_buffer('mean', torch.tensor(normalisation.mean,
                                                  dtype=torch.float32).view(1, 3, 1, 1))
        self.register_buffer('std', torch.tensor(normalisation.std,
                                                 dtype=torch.float32).view(1, 3, 1, 1))

    def normalise(self, batch: torch.Tensor) -> torch.Tensor:
        """Return the network input (N, 3, H, W) float of a uint8 (N, H, W, 3) RGB batch."""
        x = batch.permute(0, 3, 1, 2).to(self.mean.dtype)
        if self.bgr:
            x = x.flip(1)
        return (x * self.scale - self.mean) / self.std

    def forward(self, batch: torch.Tensor) -> torch.Tensor:
        """Pooled descriptors (N, C, 5) of a uint8 (N, H, W, 3) RGB batch."""
        return pool5_tensor(self.model.forward_to(self.normalise(batch), self.layer),
                            self.overlap)
