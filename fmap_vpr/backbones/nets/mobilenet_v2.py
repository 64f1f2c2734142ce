"""The MobileNetV2 network (torch), torchvision's architecture and parameter names."""

from __future__ import annotations

import torch
from torch import nn

from fmap_vpr.backbones.mobilenet_v2 import SPEC, block_table
from fmap_vpr.backbones.nets.base import FeaturesBackbone, run_path


class ConvBNReLU(nn.Sequential):
    """Conv2d + BatchNorm2d + ReLU6 (torchvision ``Conv2dNormActivation``)."""

    def __init__(self, cin: int, cout: int, kernel: int = 3, stride: int = 1,
                 groups: int = 1) -> None:
        super().__init__(
            nn.Conv2d(cin, cout, kernel, stride, (kernel - 1) // 2, groups=groups, bias=False),
            nn.BatchNorm2d(cout),
            nn.ReLU6(inplace=False))


class InvertedResidual(nn.Module):
    """MobileNetV2 inverted residual block (torchvision layout: ``conv`` Sequential)."""

    def __init__(self, cin: int, cout: int, stride: int, expand: int) -> None:
        super().__init__()
        hidden = cin * expand
        self.use_res_connect = stride == 1 and cin == cout
        layers: list[nn.Module] = []
        if expand != 1:
            layers.append(ConvBNReLU(cin, hidden, kernel=1))
        layers += [ConvBNReLU(hidden, hidden, stride=stride, groups=hidden),
                   nn.Conv2d(hidden, cout, 1, 1, 0, bias=False),
                   nn.BatchNorm2d(cout)]
        self.conv = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Block output (with the residual connection where shapes allow)."""
        out: torch.Tensor = self.conv(x)
        return x + out if self.use_res_connect else out

    def run_to(self, x: torch.Tensor, parts: list[str]) -> torch.Tensor:
        """Stop inside ``conv`` (the residual is added only after it)."""
        if parts[0] != 'conv':
            raise KeyError(parts[0])
        return run_path(self.conv, x, parts[1:])


class MobileNetV2(FeaturesBackbone):
    """MobileNetV2 1.0 for 224x224 ImageNet input, torchvision parameter names."""

    def __init__(self, num_classes: int = 1000) -> None:
        super().__init__(SPEC)
        features: list[nn.Module] = [ConvBNReLU(3, 32, stride=2)]
        for cin, cout, stride, t in block_table():
            features.append(InvertedResidual(cin, cout, stride, t))
        features.append(ConvBNReLU(320, 1280, kernel=1))
        self.features = nn.Sequential(*features)
        self.classifier = nn.Sequential(nn.Dropout(0.2), nn.Linear(1280, num_classes))

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        """ImageNet logits."""
        x = self.features(x)
        x = nn.functional.adaptive_avg_pool2d(x, 1).flatten(1)
        logits: torch.Tensor = self.classifier(x)
        return logits
