"""Backbone registry: names, tap-able layers, channel counts and preprocessing."""

from __future__ import annotations

from dataclasses import dataclass, field

from fmap_vpr.errors import FmapVprError

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
CAFFE_IMAGENET_MEAN_BGR = (104.0, 117.0, 123.0)


@dataclass(frozen=True)
class Normalisation:
    """How a resized uint8 image becomes the network input.

    The image is put in ``channel_order`` ('RGB' or 'BGR'), converted to float and
    multiplied by ``scale``; then ``(x - mean) / std`` per channel, with ``mean`` and
    ``std`` given in that same channel order and after scaling.
    """

    channel_order: str
    scale: float
    mean: tuple[float, float, float]
    std: tuple[float, float, float]

    def describe(self) -> str:
        """One-line human-readable description."""
        rng = '0..1' if self.scale != 1.0 else '0..255'
        return (f'{self.channel_order}, x*{self.scale:g} ({rng}), (x - {list(self.mean)})'
                f' / {list(self.std)}')

    def as_dict(self) -> dict:
        """Plain-data form for metadata files."""
        return {'channel_order': self.channel_order, 'scale': self.scale,
                'mean': list(self.mean), 'std': list(self.std)}


IMAGENET_NORM = Normalisation('RGB', 1.0 / 255.0, IMAGENET_MEAN, IMAGENET_STD)
TFLITE_NORM = Normalisation('RGB', 1.0, (127.0, 127.0, 127.0), (128.0, 128.0, 128.0))
CAFFE_NORM = Normalisation('BGR', 1.0, CAFFE_IMAGENET_MEAN_BGR, (1.0, 1.0, 1.0))


@dataclass(frozen=True)
class BackboneSpec:
    """Static description of one backbone.

    ``layers`` maps canonical layer names (module paths of the torch model, or Caffe
    layer names) to channel counts, ordered early to late. ``aliases`` maps friendly
    names (e.g. 'conv3') to canonical names.
    """

    name: str
    input_size: tuple[int, int]
    layers: dict[str, int]
    aliases: dict[str, str]
    default_layer: str
    normalisation: Normalisation
    weights: str
    family: str
    resize: str = 'lanczos'
    notes: str = ''
    has_classifier: bool = True
    extra: dict = field(default_factory=dict)

    @property
    def preprocessing(self) -> str:
        """Human-readable preprocessing description."""
        h, w = self.input_size
        return f'resize {h}x{w} ({self.resize}); {self.normalisation.describe()}'


_REGISTRY: dict[str, BackboneSpec] = {}


def register(spec: BackboneSpec) -> BackboneSpec:
    """Add ``spec`` to the registry (checks its aliases and default layer)."""
    for alias, target in spec.aliases.items():
        if target not in spec.layers:
            raise ValueError(f'{spec.name}: alias {alias} -> unknown layer {target}')
        if alias in spec.layers and alias != target:
            raise ValueError(f'{spec.name}: alias {alias} shadows a canonical layer')
    if spec.default_layer not in spec.layers:
        raise ValueError(f'{spec.name}: default layer {spec.default_layer} unknown')
    _REGISTRY[spec.name] = spec
    return spec


def _ensure_loaded() -> None:
    # The spec definitions live next to each model; importing them registers them.
    from fmap_vpr.backbones import (  # noqa: F401
        alexnet,
        caffe_nets,
        efficientnet_lite0,
        mobilenet_v2,
    )


def list_backbones() -> list[str]:
    """Names of all registered backbones (the default, mobilenet_v2, first)."""
    _ensure_loaded()
    names = sorted(_REGISTRY)
    names.remove('mobilenet_v2')
    return ['mobilenet_v2'] + names


def get_spec(name: str) -> BackboneSpec:
    """Return the spec of ``name``; unknown names raise FmapVprError listing valid ones."""
    _ensure_loaded()
    try:
        return _REGISTRY[name]
    except (KeyError, TypeError):
        raise FmapVprError(f'unknown backbone {name!r}; valid backbones: '
                           f'{", ".join(list_backbones())}') from None


def resolve_layer(backbone: str, layer: str | None) -> str:
    """Canonical layer name for ``layer`` (an alias or canonical name; None = default)."""
    spec = get_spec(backbone)
    if layer is None:
        return spec.default_layer
    if layer in spec.layers:
        return layer
    if layer in spec.aliases:
        return spec.aliases[layer]
    alias_text = ', '.join(f'{a} (= {c})' for a, c in spec.aliases.items())
    raise FmapVprError(
        f'unknown layer {layer!r} for backbone {backbone}; valid layers: '
        f'{", ".join(spec.layers)}' + (f'; aliases: {alias_text}' if alias_text else ''))


def layers_table() -> list[tuple[str, str, tuple[str, ...], int]]:
    """(backbone, canonical layer, its aliases, channel count) for every tap-able layer."""
    rows = []
    for name in list_backbones():
        spec = get_spec(name)
        for layer, channels in spec.layers.items():
            aliases = tuple(a for a, target in spec.aliases.items() if target == layer)
            rows.append((name, layer, aliases, channels))
    return rows
