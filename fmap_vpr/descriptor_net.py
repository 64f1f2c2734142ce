"""The graph both runtimes run (torch): uint8 RGB batch -> normalised -> backbone -> pooling."""

from __future__ import annotations

import torch
from torch import nn

from fmap_vpr.backbones import Normalisation
from fmap_vpr.backbones.nets.base import Backbone
from fmap_vpr.pooling import Pooling, pool_tensor


class DescriptorNet(nn.Module):
    """uint8 (N, H, W, 3) RGB -> normalised input -> backbone to ``layer`` -> (N, C, V).

    ``pooling`` (:class:`~fmap_vpr.pooling.Pooling` or its name; default the paper's 5
    regions, V = 5, whose quadrants ``overlap`` chooses). With ``local_layer`` (canonical) a
    second output: that layer's local descriptors (N, H, W, C), each position's C values of
    unit norm (:func:`fmap_vpr.rerank.unit_positions`), from the same pass.
    """

    mean: torch.Tensor
    std: torch.Tensor

    def __init__(self, model: Backbone, layer: str, normalisation: Normalisation,
                 overlap: bool = True, pooling: str | Pooling | None = None,
                 local_layer: str | None = None) -> None:
        super().__init__()
        self.model = model
        self.layer = layer
        self.local_layer = local_layer or None
        self.overlap = overlap
        self.pooling = Pooling.parse(pooling)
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

    def forward(self, batch: torch.Tensor) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """Pooled descriptors (N, C, V) of a uint8 (N, H, W, 3) RGB batch (and local ones)."""
        x = self.normalise(batch)
        if self.local_layer is None:
            return pool_tensor(self.model.forward_to(x, self.layer), self.pooling, self.overlap)
        acts = self.model.forward_layers(x, [self.layer, self.local_layer])
        local = acts[self.local_layer].permute(0, 2, 3, 1)
        unit = local / local.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        return pool_tensor(acts[self.layer], self.pooling, self.overlap), unit
