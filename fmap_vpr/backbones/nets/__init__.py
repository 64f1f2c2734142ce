"""The backbone networks in torch, imported only when a network is built.

Each module holds the network of the spec module of the same name one level up
(:mod:`fmap_vpr.backbones.mobilenet_v2` -> :mod:`fmap_vpr.backbones.nets.mobilenet_v2`);
specs name them through :class:`~fmap_vpr.backbones.spec.Deferred`.
"""
