"""The EfficientNet-Lite1 and Lite2 networks (torch): Lite0's modules, scaled blocks."""

from __future__ import annotations

from fmap_vpr.backbones.efficientnet_lite import LITE1, LITE2
from fmap_vpr.backbones.nets.efficientnet_lite0 import EfficientNetLite


class EfficientNetLite1(EfficientNetLite):
    """EfficientNet-Lite1 for 240x240 ImageNet input, lukemelas parameter names."""

    def __init__(self, num_classes: int = 1000) -> None:
        super().__init__(LITE1, LITE1.extra['blocks'], num_classes, dropout=0.2)


class EfficientNetLite2(EfficientNetLite):
    """EfficientNet-Lite2 for 260x260 ImageNet input, lukemelas parameter names."""

    def __init__(self, num_classes: int = 1000) -> None:
        super().__init__(LITE2, LITE2.extra['blocks'], num_classes, dropout=0.3)
