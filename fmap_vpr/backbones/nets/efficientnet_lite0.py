"""The EfficientNet-Lite networks (torch), lukemelas/EfficientNet-PyTorch parameter names."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import cast

import torch
import torch.nn.functional as F
from torch import nn

from fmap_vpr.backbones.efficientnet_lite0 import BLOCKS, BN_EPS, BN_MOMENTUM, SPEC
from fmap_vpr.backbones.nets.base import Backbone
from fmap_vpr.backbones.spec import BackboneSpec


class SameConv2d(nn.Conv2d):
    """Conv2d with TensorFlow 'SAME' padding (asymmetric for even inputs and stride 2)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Pad like TF, then convolve without padding."""
        ih, iw = x.shape[-2:]
        kh, kw = self.weight.shape[-2:]
        sh, sw = self.stride
        ph = max((math.ceil(ih / sh) - 1) * sh + kh - ih, 0)
        pw = max((math.ceil(iw / sw) - 1) * sw + kw - iw, 0)
        if ph or pw:
            x = F.pad(x, [pw // 2, pw - pw // 2, ph // 2, ph - ph // 2])
        return F.conv2d(x, self.weight, self.bias, self.stride, 0, self.dilation, self.groups)


def _bn(channels: int) -> nn.BatchNorm2d:
    return nn.BatchNorm2d(channels, eps=BN_EPS, momentum=BN_MOMENTUM)


class MBConvBlock(nn.Module):
    """Mobile inverted bottleneck without squeeze-excitation (Lite), ReLU6."""

    def __init__(self, expand: int, kernel: int, stride: int, cin: int, cout: int) -> None:
        super().__init__()
        hidden = cin * expand
        self.expand = expand != 1
        if self.expand:
            self._expand_conv = SameConv2d(cin, hidden, 1, bias=False)
            self._bn0 = _bn(hidden)
            self._act0 = nn.ReLU6()
        self._depthwise_conv = SameConv2d(hidden, hidden, kernel, stride, groups=hidden,
                                          bias=False)
        self._bn1 = _bn(hidden)
        self._act1 = nn.ReLU6()
        self._project_conv = SameConv2d(hidden, cout, 1, bias=False)
        self._bn2 = _bn(cout)
        self.skip = stride == 1 and cin == cout

    def run_to(self, x: torch.Tensor, parts: list[str] | None = None) -> torch.Tensor:
        """Forward, stopping at ``_act0`` or ``_act1`` when ``parts`` names one."""
        stop = parts[0] if parts else None
        h: torch.Tensor = x
        if self.expand:
            h = self._act0(self._bn0(self._expand_conv(h)))
            if stop == '_act0':
                return h
        h = self._act1(self._bn1(self._depthwise_conv(h)))
        if stop == '_act1':
            return h
        if stop is not None:
            raise KeyError(stop)
        h = self._bn2(self._project_conv(h))
        return x + h if self.skip else h

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Block output."""
        return self.run_to(x)


class EfficientNetLite(Backbone):
    """An EfficientNet-Lite: ``blocks`` of (expansion, kernel, stride, in, out), stem 32.

    Head 1280, lukemelas parameter names (Lite1 and Lite2: :mod:`.efficientnet_lite`).
    """

    def __init__(self, spec: BackboneSpec, blocks: Sequence[tuple[int, int, int, int, int]],
                 num_classes: int = 1000, dropout: float = 0.2) -> None:
        super().__init__(spec)
        self._conv_stem = SameConv2d(3, 32, 3, 2, bias=False)
        self._bn0 = _bn(32)
        self._stem_act = nn.ReLU6()
        self._blocks = nn.ModuleList(MBConvBlock(*b) for b in blocks)
        self._conv_head = SameConv2d(blocks[-1][4], 1280, 1, bias=False)
        self._bn1 = _bn(1280)
        self._head_act = nn.ReLU6()
        self._dropout = nn.Dropout(dropout)
        self._fc = nn.Linear(1280, num_classes)

    def run_to(self, x: torch.Tensor, parts: list[str] | None = None) -> torch.Tensor:
        """Forward pass that stops at the tap named by ``parts`` (None: head output)."""
        x = self._stem_act(self._bn0(self._conv_stem(x)))
        if parts and parts[0] == '_stem_act':
            return x
        last = len(self._blocks) - 1
        if parts and parts[0] == '_blocks':
            last = int(parts[1])
        for i in range(last + 1):
            if i == last and parts and parts[0] == '_blocks':
                block = cast(MBConvBlock, self._blocks[i])  # a ModuleList item is a Module
                return block.run_to(x, parts[2:] or None)
            x = self._blocks[i](x)
        x = self._head_act(self._bn1(self._conv_head(x)))
        if parts and parts[0] != '_head_act':
            raise KeyError(parts[0])
        return x

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        """ImageNet logits."""
        x = self.run_to(x)
        x = F.adaptive_avg_pool2d(x, 1).flatten(1)
        logits: torch.Tensor = self._fc(self._dropout(x))
        return logits


class EfficientNetLite0(EfficientNetLite):
    """EfficientNet-Lite0 for 224x224 ImageNet input, lukemelas parameter names."""

    def __init__(self, num_classes: int = 1000) -> None:
        super().__init__(SPEC, BLOCKS, num_classes)
