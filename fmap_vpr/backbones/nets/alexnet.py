"""The torchvision AlexNet network (torch), torchvision's parameter names."""

from __future__ import annotations

import torch
from torch import nn

from fmap_vpr.backbones.alexnet import CONVS, SPEC
from fmap_vpr.backbones.nets.base import FeaturesBackbone


class AlexNet(FeaturesBackbone):
    """torchvision AlexNet; ReLUs are not in-place so every tap is a distinct tensor."""

    def __init__(self, num_classes: int = 1000) -> None:
        super().__init__(SPEC)
        layers: list[nn.Module] = []
        for i, (cin, cout, k, s, p) in enumerate(CONVS):
            layers += [nn.Conv2d(cin, cout, k, s, p), nn.ReLU()]
            if i in (0, 1, 4):
                layers.append(nn.MaxPool2d(3, 2))
        self.features = nn.Sequential(*layers)
        self.avgpool = nn.AdaptiveAvgPool2d((6, 6))
        self.classifier = nn.Sequential(
            nn.Dropout(0.5), nn.Linear(256 * 36, 4096), nn.ReLU(),
            nn.Dropout(0.5), nn.Linear(4096, 4096), nn.ReLU(), nn.Linear(4096, num_classes))

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        """ImageNet logits."""
        x = self.avgpool(self.features(x)).flatten(1)
        logits: torch.Tensor = self.classifier(x)
        return logits
