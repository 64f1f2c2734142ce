"""Image -> pooled conv-layer descriptors (N, C, V) with any registered backbone."""

from __future__ import annotations

import copy
import os
import sys
import time
from collections.abc import Iterable, Iterator, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from fmap_vpr import __version__, lazy_torch
from fmap_vpr.backbones import (
    DEFAULT_BACKBONE,
    Normalisation,
    get_spec,
    layers_table,
    load_backbone,
    locate_weights,
)
from fmap_vpr.backbones.weights import sha256_prefix
from fmap_vpr.errors import FmapVprError
from fmap_vpr.images import RESIZE_METHOD, resize_image
from fmap_vpr.pooling import Pooling, pool
from fmap_vpr.runtime import (
    OpenVINORuntime,
    compiled_model_key,
    make_runtime,
    resolve_runtime,
)
from fmap_vpr.threads import available_cores

if TYPE_CHECKING:
    from pathlib import Path

    import torch

    from fmap_vpr.backbones.nets.base import Backbone
    from fmap_vpr.descriptor_net import DescriptorNet
    from fmap_vpr.runtime import Runtime

__all__ = ['DEFAULT_BACKBONE', 'FeatureExtractor', 'layers_table']


def _as_image_list(images: np.ndarray | Iterable[np.ndarray]) -> list[np.ndarray]:
    if isinstance(images, np.ndarray):
        if images.ndim == 4:
            return list(images)
        if images.ndim == 3 and images.shape[-1] in (1, 3):
            raise FmapVprError(f'got one image of shape {images.shape}, expected a sequence '
                               'of images: use describe_one(image) or pass [image]')
        if images.ndim == 3:
            return list(images)  # a stack of grey images
        raise FmapVprError(f'expected a sequence of images, got an array of shape '
                           f'{images.shape}')
    if isinstance(images, (str, bytes)) or not isinstance(images, Sequence):
        try:
            images = list(images)
        except TypeError:
            raise FmapVprError(f'expected a sequence of images, got {type(images).__name__}'
                               ) from None
    return list(images)


def _check_image(image: object, index: int) -> np.ndarray:
    if not isinstance(image, np.ndarray):
        raise FmapVprError(f'image {index} is a {type(image).__name__}, expected a numpy array')
    if image.dtype != np.uint8:
        raise FmapVprError(f'image {index} has dtype {image.dtype}, expected uint8 (0..255)')
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 3)):
        raise FmapVprError(f'image {index} has shape {image.shape}, expected HxWx3 RGB or '
                           'HxW grey')
    if image.shape[0] < 1 or image.shape[1] < 1:
        raise FmapVprError(f'image {index} is empty (shape {image.shape})')
    return image


def _parse_device(device: str | torch.device) -> str | torch.device:
    """Return ``device`` checked: ``'cpu'`` stays a name (no torch needed), others parse."""
    if isinstance(device, str) and device == 'cpu':
        return device  # torch takes the name wherever it takes a device
    import torch

    try:
        return torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise FmapVprError(f'bad device {device!r}: {exc}') from exc


def _threads(num_threads: int | None) -> int:
    """Return ``num_threads``, else torch's setting (all cores while torch is not loaded)."""
    if num_threads is not None:
        return int(num_threads)
    if lazy_torch.is_loaded():
        return int(sys.modules['torch'].get_num_threads())
    return available_cores()


class FeatureExtractor:
    """Pooled activations of one layer of one backbone (the Feature Map Filtering input).

    Each image (uint8 RGB HxWx3 or grey HxW) loses ``crop = (top_px, bottom_px)`` rows, is
    resized to the network input (:func:`fmap_vpr.images.resize_image`: antialiased when
    shrinking), normalised as the backbone was trained, and run up to ``layer`` only; the
    (C, H, W) activations are pooled to (C, V): ``pooling`` (a
    :class:`~fmap_vpr.pooling.Pooling` or its name) is the paper's 5 regions by default
    (:func:`fmap_vpr.pooling.pool5`, V = 5), or a grid pyramid with max or GeM.
    Normalisation, network and pooling run as one graph in the chosen ``runtime``
    (:mod:`fmap_vpr.runtime`): ``auto`` = OpenVINO on CPU when installed, else torch.

    On OpenVINO with the compiled model in the cache, nothing here imports torch: the
    network (:attr:`model`, for :meth:`activations`, :meth:`classify` and the like) is
    loaded when first used.
    """

    def __init__(self, backbone: str = DEFAULT_BACKBONE, layer: str | None = None,
                 weights: str | os.PathLike[str] | None = None, crop: Sequence[int] = (0, 0),
                 device: str | torch.device = 'cpu', batch_size: int = 16,
                 overlap: bool = True, model: Backbone | None = None,
                 runtime: str = 'auto', num_threads: int | None = None,
                 zeroed: tuple[str, Sequence[int]] | None = None,
                 pooling: str | Pooling | None = None,
                 local_layer: str | None = None) -> None:
        """Load ``backbone`` with its weights (or use ``model``, e.g. random weights).

        ``crop`` is (top_px, bottom_px); ``overlap`` selects the reference's overlapping
        pooling quadrants (of the reference pooling); ``pooling`` the pooling (default
        the paper's, ``pool5``); ``num_threads`` the CPU threads of the runtime (default: torch's
        setting; all cores for a cached OpenVINO model while torch is not loaded).
        ``zeroed = (filter_layer, maps)`` zeroes those maps of an earlier layer inside the
        network (Filter Early, Match Late). ``local_layer`` (name or alias) makes the graph
        give that layer's local descriptors as a second output of the same pass
        (:meth:`describe_with_local`, for re-ranking). Raises FmapVprError / WeightsError on
        unusable settings.
        """
        self.spec = get_spec(backbone)
        self.backbone = backbone
        self.layer = self.spec.resolve_layer(layer)
        self.num_maps = self.spec.layers[self.layer]
        #: The layer of the graph's second output, the local descriptors ('' for none).
        self.local_layer = self.spec.resolve_layer(local_layer) if local_layer else ''
        self.input_size = self.spec.input_size
        try:
            top, bottom = (int(v) for v in crop)
        except (TypeError, ValueError):
            raise FmapVprError(f'crop must be (top_px, bottom_px), got {crop!r}') from None
        if top < 0 or bottom < 0:
            raise FmapVprError(f'crop values must be >= 0, got {crop!r}')
        self.crop = (top, bottom)
        if int(batch_size) < 1:
            raise FmapVprError(f'batch_size must be >= 1, got {batch_size}')
        self.batch_size = int(batch_size)
        self.overlap = bool(overlap)
        self.pooling = Pooling.parse(pooling)
        #: Values per map (V) of the descriptors.
        self.values = self.pooling.values
        self.last_ms_per_image: float | None = None
        self.device = _parse_device(device)
        if model is not None and model.spec.name != backbone:
            raise FmapVprError(f'model is a {model.spec.name}, not a {backbone}')
        if num_threads is not None and int(num_threads) < 1:
            raise FmapVprError(f'num_threads must be >= 1, got {num_threads}')
        self._weights = weights
        self._model: Backbone | None = None
        self._net: DescriptorNet | None = None
        self.zeroed: tuple[str, list[int]] | None = None
        self.normalisation = self.spec.normalisation
        self.weights_path: Path | None = None
        chosen: Runtime | None = None
        if model is None and zeroed is None and self.spec.family != 'caffe':
            # (a Caffe model's mean is in its file: only loading it tells the graph)
            chosen = self._cached_runtime(runtime, num_threads)
        if chosen is None:
            if model is not None:
                self._model = model.eval().to(self.device)
                self._check_weights()
            self.zeroed = None if zeroed is None else self._zero_maps(*zeroed)
            self.normalisation = self._normalisation()
            self.weights_path = self.model.weights_path
            chosen = make_runtime(runtime, self.net, self.device, self.input_size,
                                  _threads(num_threads))
        self.runtime: Runtime = chosen

    def _cached_runtime(self, runtime: str, num_threads: int | None) -> OpenVINORuntime | None:
        """Return OpenVINO on the cached compiled model of these settings, else None."""
        if resolve_runtime(runtime, self.device) != 'openvino':
            return None
        path = locate_weights(self.backbone, self._weights)
        key = compiled_model_key(self.backbone, self.layer, self.overlap, self.input_size,
                                 sha256_prefix(path, 64), self.normalisation,
                                 pooling=self.pooling.name, local_layer=self.local_layer)
        compiled = OpenVINORuntime.from_cache(key, self.input_size, _threads(num_threads))
        if compiled is not None:
            self.weights_path = path
        return compiled

    @property
    def model(self) -> Backbone:
        """The torch network with its weights (loaded now if the runtime did not need it)."""
        if self._model is None:
            self._model = load_backbone(self.backbone, self._weights, self.device)
            self._check_weights()
        return self._model

    @property
    def net(self) -> DescriptorNet:
        """The torch graph the runtimes run (:class:`~fmap_vpr.descriptor_net.DescriptorNet`)."""
        if self._net is None:
            from fmap_vpr.descriptor_net import DescriptorNet

            self._net = DescriptorNet(self.model, self.layer, self.normalisation, self.overlap,
                                      self.pooling, self.local_layer)
            self._net.to(self.device)
        return self._net

    def _check_weights(self) -> None:
        import torch

        model = self.model
        bad = [name for name, t in [*model.named_parameters(), *model.named_buffers()]
               if t.is_floating_point() and not torch.isfinite(t).all()]
        if bad:
            raise FmapVprError(f'{self.backbone} weights hold NaN/inf values '
                               f'({", ".join(bad[:3])}{" ..." if len(bad) > 3 else ""}): a '
                               'broken weights file')

    def _zero_maps(self, filter_layer: str, maps: Sequence[int]) -> tuple[str, list[int]]:
        """Zero ``maps`` of ``filter_layer`` in (a copy of) the network; check it is used."""
        import torch

        layer = self.spec.resolve_layer(filter_layer)
        order = list(self.spec.layers)
        if order.index(layer) >= order.index(self.layer):
            raise FmapVprError(f'the filter layer {layer} must come before the extraction '
                               f'layer {self.layer}')
        maps = sorted({int(m) for m in maps})
        channels = self.spec.layers[layer]
        if maps and not 0 <= maps[0] <= maps[-1] < channels:
            raise FmapVprError(f'{layer} has maps 0..{channels - 1}, cannot zero {maps[-1]}')
        try:
            module = self.model.get_submodule(layer)
        except AttributeError:
            raise FmapVprError(f'{self.backbone}: zeroing maps needs a layer that is a module '
                               f'of the network ({layer} is not)') from None
        self._model = copy.deepcopy(self.model)
        module = self.model.get_submodule(layer)
        keep = torch.ones(1, channels, 1, 1, device=self.device)
        keep[0, maps] = 0.0
        self.model.register_buffer('zeroed_maps_keep', keep)
        fired: list[bool] = []

        def zero(_module: torch.nn.Module, _args: tuple[Any, ...], output: torch.Tensor
                 ) -> torch.Tensor:
            fired.append(True)
            return output * self.model.get_buffer('zeroed_maps_keep')
        module.register_forward_hook(zero)
        with torch.inference_mode():
            h, w = self.input_size
            self.model.forward_to(torch.zeros(1, 3, h, w, device=self.device), self.layer)
        if not fired:
            raise FmapVprError(f'{layer} is not computed on the way to {self.layer}')
        return layer, maps

    def _normalisation(self) -> Normalisation:
        norm = self.spec.normalisation
        mean = getattr(self.model, 'mean_bgr', None)
        if mean is not None:  # the converted Caffe model carries its own mean
            norm = Normalisation(norm.channel_order, norm.scale, tuple(mean), norm.std)
        return norm

    def prepare(self, images: np.ndarray | Iterable[np.ndarray]) -> np.ndarray:
        """Crop and resize images into one uint8 (N, H, W, 3) RGB batch (the graph's input)."""
        items = _as_image_list(images)
        if not items:
            raise FmapVprError('no images given')
        h, w = self.input_size
        top, bottom = self.crop
        batch = np.empty((len(items), h, w, 3), dtype=np.uint8)
        for i, image in enumerate(items):
            image = _check_image(image, i)
            if top + bottom >= image.shape[0]:
                raise FmapVprError(f'crop {self.crop} removes all {image.shape[0]} rows of '
                                   f'image {i}')
            cropped = image[top:image.shape[0] - bottom]
            if cropped.ndim == 2:  # grey: resized once, then into all three channels
                batch[i] = resize_image(cropped, h, w)[:, :, None]
            else:  # straight into the batch: no array per frame
                resize_image(cropped, h, w, out=batch[i])
        return batch

    def preprocess(self, images: np.ndarray | Iterable[np.ndarray]) -> torch.Tensor:
        """Return the network input: cropped, resized, normalised (N, 3, H, W) floats."""
        import torch

        with torch.inference_mode():
            return self.net.normalise(torch.from_numpy(self.prepare(images)).to(self.device))

    def _batches(self, images: np.ndarray | Iterable[np.ndarray]) -> Iterator[np.ndarray]:
        items = _as_image_list(images)
        if not items:
            raise FmapVprError('no images given')
        for start in range(0, len(items), self.batch_size):
            yield self.prepare(items[start:start + self.batch_size])

    def _inputs(self, images: np.ndarray | Iterable[np.ndarray]) -> Iterator[torch.Tensor]:
        import torch

        for batch in self._batches(images):
            yield self.net.normalise(torch.from_numpy(batch).to(self.device))

    def activations(self, images: np.ndarray | Iterable[np.ndarray]) -> torch.Tensor:
        """Raw (N, C, H, W) activations of the layer (torch, on the CPU)."""
        import torch

        with torch.inference_mode():
            return torch.cat([self.model.forward_to(x, self.layer).cpu()
                              for x in self._inputs(images)])

    def describe(self, images: np.ndarray | Iterable[np.ndarray]) -> np.ndarray:
        """Pooled descriptors, float32 array (N, C, V)."""
        start = time.perf_counter()
        pooled = np.concatenate([self.runtime(batch) for batch in self._batches(images)])
        self._check_finite(pooled, self.layer)
        self.last_ms_per_image = 1000.0 * (time.perf_counter() - start) / len(pooled)
        return pooled

    def _check_finite(self, values: np.ndarray, layer: str) -> None:
        if not np.isfinite(values).all():
            raise FmapVprError(f'{self.backbone}/{layer} gave NaN/inf activations: '
                               'broken weights (or a model that overflows) for these images')

    def describe_with_local(self, images: np.ndarray | Iterable[np.ndarray]
                            ) -> tuple[np.ndarray, np.ndarray]:
        """Pooled descriptors (N, C, V) float32 and local ones (N, H, W, C) float16, one pass.

        The local descriptors are the graph's second output (``local_layer``): unit vectors
        per position, stored as float16 as a database keeps them.
        """
        if not self.local_layer:
            raise FmapVprError('this extractor has no local layer: make it with local_layer=')
        start = time.perf_counter()
        parts = [self.runtime.run(batch) for batch in self._batches(images)]
        pooled = np.concatenate([p[0] for p in parts])
        local = np.concatenate([p[1] for p in parts])
        self._check_finite(pooled, self.layer)
        self._check_finite(local, self.local_layer)
        self.last_ms_per_image = 1000.0 * (time.perf_counter() - start) / len(pooled)
        return pooled, local.astype(np.float16)

    def describe_one_with_local(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pooled (C, V) and local (H, W, C) descriptors of one image (one pass)."""
        pooled, local = self.describe_with_local([image])
        return pooled[0], local[0]

    def describe_frame(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Pooled (C, V) descriptor of one image and its local ones (None without a layer)."""
        if self.local_layer:
            return self.describe_one_with_local(image)
        return self.describe_one(image), None

    def describe_layers(self, images: np.ndarray | Iterable[np.ndarray],
                        layers: Sequence[str]) -> dict[str, np.ndarray]:
        """Pooled descriptors (N, C_l, V) of several layers (names or aliases), in one pass.

        The network runs once per batch (torch), up to the deepest of ``layers``; each
        result equals what an extractor for that layer alone gives.
        """
        canonical = {self.spec.resolve_layer(layer): layer for layer in layers}
        out: dict[str, list[np.ndarray]] = {layer: [] for layer in canonical}
        import torch

        with torch.inference_mode():
            for x in self._inputs(images):
                acts = self.model.forward_layers(x, list(canonical))
                for layer, act in acts.items():
                    out[layer].append(pool(act, self.pooling, self.overlap))
        pooled = {layer: np.concatenate(parts).astype(np.float32, copy=False)
                  for layer, parts in out.items()}
        for layer, values in pooled.items():
            if not np.isfinite(values).all():
                raise FmapVprError(f'{self.backbone}/{layer} gave NaN/inf activations')
        return pooled

    def local_descriptors(self, images: np.ndarray | Iterable[np.ndarray],
                          layer: str) -> np.ndarray:
        """Return unit local descriptors (N, H, W, C) float16 of ``layer`` (torch).

        One descriptor per position of the layer's maps, for re-ranking
        (:func:`fmap_vpr.rerank.unit_positions`); float16 halves what a database keeps.
        """
        import torch

        from fmap_vpr.rerank import unit_positions

        name = self.spec.resolve_layer(layer)
        with torch.inference_mode():
            parts = [unit_positions(self.model.forward_layers(x, [name])[name].numpy())
                     .astype(np.float16) for x in self._inputs(images)]
        return np.concatenate(parts)

    def describe_one(self, image: np.ndarray) -> np.ndarray:
        """Pooled descriptor (C, V) of one image."""
        pooled: np.ndarray = self.describe([image])[0]
        return pooled

    def classify(self, images: np.ndarray | Iterable[np.ndarray]) -> torch.Tensor:
        """Full-network classifier outputs (N, classes) (where the weights have a head)."""
        import torch

        with torch.inference_mode():
            return torch.cat([self.model.classify(x).cpu() for x in self._inputs(images)])

    def metadata(self) -> dict[str, Any]:
        """Describe what produced the descriptors (stored with databases, checked on match)."""
        path = self.weights_path
        return {
            'backbone': self.backbone,
            'layer': self.layer,
            'num_maps': self.num_maps,
            'input_size': list(self.input_size),
            'crop': list(self.crop),
            'resize': RESIZE_METHOD,
            'normalisation': self.normalisation.as_dict(),
            'weights': None if path is None else {'file': path.name,
                                                  'sha256': sha256_prefix(path)},
            'overlap': self.overlap,
            'pooling': self.pooling.name,
            'zeroed': (None if self.zeroed is None
                       else {'layer': self.zeroed[0], 'maps': self.zeroed[1]}),
            'runtime': self.runtime.name,
            'fmap_vpr_version': __version__,
        }
