"""A torch network built from a Caffe deploy prototxt, executing Caffe's layer semantics.

Supported layer types: Convolution (group, stride, pad, kernel, dilation, bias_term), ReLU
(negative_slope), LRN (ACROSS_CHANNELS; Caffe semantics ``x / (k + alpha/n * sum x^2)^beta``),
Pooling (MAX/AVE, global, Caffe's ceil-mode output size), InnerProduct, Dropout (identity),
Softmax, Flatten, Concat and Split, plus Input / Data layers and the legacy ``input`` /
``input_shape`` / ``input_dim`` headers, in the current ``layer`` and the legacy V1
``layers`` formats.

Tap names are Caffe *layer* names: with in-place ReLUs, ``conv2`` is the convolution
output before its ReLU and ``relu2`` the value after it.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from dataclasses import field as dataclass_field

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from fmap_vpr.backbones.caffe.prototxt import Message, get_field, int_fields, parse_prototxt
from fmap_vpr.errors import FmapVprError, WeightsError

DEFAULT_INPUT_SHAPE = (1, 3, 227, 227)

_V1_TYPES = {'CONVOLUTION': 'Convolution', 'RELU': 'ReLU', 'LRN': 'LRN',
             'POOLING': 'Pooling', 'INNER_PRODUCT': 'InnerProduct', 'DROPOUT': 'Dropout',
             'SOFTMAX': 'Softmax', 'CONCAT': 'Concat', 'FLATTEN': 'Flatten',
             'SPLIT': 'Split', 'DATA': 'Data', 'IMAGE_DATA': 'ImageData',
             'MEMORY_DATA': 'MemoryData', 'SOFTMAX_LOSS': 'SoftmaxWithLoss',
             'ACCURACY': 'Accuracy', 'WINDOW_DATA': 'WindowData', 'HDF5_DATA': 'HDF5Data',
             'DUMMY_DATA': 'DummyData'}
_INPUT_TYPES = {'Input', 'Data', 'ImageData', 'MemoryData', 'WindowData', 'HDF5Data',
                'DummyData', 'Python'}
_SKIP_TYPES = {'Accuracy', 'Silence'}
SUPPORTED_TYPES = ('Convolution', 'ReLU', 'LRN', 'Pooling', 'InnerProduct', 'Dropout',
                   'Softmax', 'Flatten', 'Concat', 'Split')


@dataclass
class LayerDef:
    """One Caffe layer: name, type, bottom/top blob names and its parameter messages."""

    name: str
    type: str
    bottoms: list[str]
    tops: list[str]
    msg: Message = dataclass_field(repr=False)
    out_shape: tuple[int, ...] = ()

    def param(self, key: str) -> Message:
        """Return the ``<key>`` sub-message ({} when absent)."""
        return get_field(self.msg, key, {}) or {}


def _kernel(p: Message, base: str, default: int | None = None) -> tuple[int, int]:
    both = int_fields(p, base if base != 'kernel' else 'kernel_size')
    h, w = p.get(f'{base}_h'), p.get(f'{base}_w')
    if h or w:
        return int(get_field(p, f'{base}_h', default)), int(get_field(p, f'{base}_w', default))
    if both:
        return (both[0], both[-1])
    if default is None:
        raise FmapVprError(f'prototxt: {base} is missing')
    return default, default


def _pool_out(size: int, k: int, s: int, p: int) -> int:
    out = -(-(size + 2 * p - k) // s) + 1
    if p > 0 and (out - 1) * s >= size + p:
        out -= 1
    return out


def _phase_excluded(msg: Message) -> bool:
    for inc in msg.get('include', []):
        if isinstance(inc, dict) and get_field(inc, 'phase') == 'TRAIN':
            return True
    return any(isinstance(e, dict) and get_field(e, 'phase') == 'TEST'
               for e in msg.get('exclude', []))


def _module_key(name: str, taken: set[str]) -> str:
    key = re.sub(r'[^0-9A-Za-z_]', '_', name) or 'layer'
    base, i = key, 1
    while key in taken:
        i += 1
        key = f'{base}_{i}'
    taken.add(key)
    return key


class CaffeNet(nn.Module):
    """A torch network built from a Caffe deploy prototxt (weights loaded separately)."""

    #: BGR mean and origin of a converted network (set by its loader, absent otherwise)
    mean_bgr: list[float] | None
    source: dict[str, object]

    def __init__(self, prototxt: str,
                 input_shape: tuple[int, int, int, int] | None = None) -> None:
        super().__init__()
        self.prototxt = prototxt
        net = parse_prototxt(prototxt)
        self.name = str(get_field(net, 'name', 'caffe'))
        self.input_blob, shape, layer_msgs = self._inputs(net, input_shape)
        self.input_shape: tuple[int, ...] = tuple(int(v) for v in shape)
        self.layer_defs: list[LayerDef] = []
        self.blocks = nn.ModuleDict()
        self._keys: dict[str, str] = {}
        taken: set[str] = set()
        shapes: dict[str, tuple[int, ...]] = {self.input_blob: self.input_shape[1:]}
        for msg in layer_msgs:
            ltype = str(get_field(msg, 'type', ''))
            ltype = _V1_TYPES.get(ltype, ltype)
            name = str(get_field(msg, 'name', f'layer{len(self.layer_defs)}'))
            if _phase_excluded(msg) or ltype in _INPUT_TYPES or ltype in _SKIP_TYPES \
                    or ltype.endswith('Loss'):
                continue
            if ltype not in SUPPORTED_TYPES:
                raise FmapVprError(f'unsupported Caffe layer type {ltype!r} (layer {name}); '
                                   f'supported: {", ".join(SUPPORTED_TYPES)}')
            layer = LayerDef(name, ltype, [str(b) for b in msg.get('bottom', [])],
                             [str(t) for t in msg.get('top', [])], msg)
            for b in layer.bottoms:
                if b not in shapes:
                    raise FmapVprError(f'prototxt: layer {name} reads unknown blob {b!r}')
            if any(ld.name == name for ld in self.layer_defs):
                raise FmapVprError(f'prototxt: duplicate layer name {name!r}')
            layer.out_shape = self._build(layer, [shapes[b] for b in layer.bottoms], taken)
            for t in layer.tops:
                shapes[t] = layer.out_shape
            self.layer_defs.append(layer)
        if not self.layer_defs:
            raise FmapVprError('prototxt defines no supported layers')
        self.blob_shapes = shapes

    @staticmethod
    def _inputs(net: Message, input_shape: tuple[int, int, int, int] | None
                ) -> tuple[str, list[int], list[Message]]:
        layers = net.get('layer') or net.get('layers') or []
        names = [str(v) for v in net.get('input', [])]
        shape = None
        if net.get('input_shape'):
            shape = int_fields(net['input_shape'][0], 'dim')
        elif net.get('input_dim'):
            shape = int_fields(net, 'input_dim')[:4]
        blob = names[0] if names else None
        for msg in layers:
            ltype = _V1_TYPES.get(str(get_field(msg, 'type', '')), str(get_field(msg, 'type', '')))
            if ltype in _INPUT_TYPES and not _phase_excluded(msg) and blob is None:
                blob = str(get_field(msg, 'top'))
                ip = get_field(msg, 'input_param', {}) or {}
                if ip.get('shape'):
                    shape = int_fields(ip['shape'][0], 'dim')
        if blob is None:
            raise FmapVprError('prototxt has no input (input:, Input or Data layer)')
        if input_shape is not None:
            shape = list(input_shape)
        if not shape:
            shape = list(DEFAULT_INPUT_SHAPE)
        if len(shape) != 4:
            raise FmapVprError(f'prototxt input shape {shape} is not N x C x H x W')
        return blob, shape, layers

    def _build(self, layer: LayerDef, in_shapes: list[tuple[int, ...]],
               taken: set[str]) -> tuple[int, ...]:
        t, shape = layer.type, in_shapes[0] if in_shapes else ()
        if t == 'Convolution':
            p = layer.param('convolution_param')
            cin, h, w = shape
            cout, group = int(get_field(p, 'num_output')), int(get_field(p, 'group', 1))
            kh, kw = _kernel(p, 'kernel')
            sh, sw = _kernel(p, 'stride', 1)
            ph, pw = _kernel(p, 'pad', 0)
            dil = int_fields(p, 'dilation') or [1]
            if cin % group or cout % group:
                raise FmapVprError(f'layer {layer.name}: channels not divisible by group')
            conv = nn.Conv2d(cin, cout, (kh, kw), (sh, sw), (ph, pw), (dil[0], dil[-1]),
                             group, bias=bool(get_field(p, 'bias_term', True)))
            self._add(layer, conv, taken)
            oh = (h + 2 * ph - dil[0] * (kh - 1) - 1) // sh + 1
            ow = (w + 2 * pw - dil[-1] * (kw - 1) - 1) // sw + 1
            return (cout, oh, ow)
        if t == 'InnerProduct':
            p = layer.param('inner_product_param')
            if int(get_field(p, 'axis', 1)) != 1:
                raise FmapVprError(f'layer {layer.name}: InnerProduct axis != 1 unsupported')
            fc = nn.Linear(int(np.prod(shape)), int(get_field(p, 'num_output')),
                           bias=bool(get_field(p, 'bias_term', True)))
            self._add(layer, fc, taken)
            return (int(get_field(p, 'num_output')),)
        if t == 'Pooling':
            p = layer.param('pooling_param')
            c, h, w = shape
            if get_field(p, 'global_pooling', False):
                return (c, 1, 1)
            kh, kw = _kernel(p, 'kernel')
            sh, sw = _kernel(p, 'stride', 1)
            ph, pw = _kernel(p, 'pad', 0)
            if str(get_field(p, 'pool', 'MAX')) not in ('MAX', 'AVE', '0', '1'):
                raise FmapVprError(f'layer {layer.name}: only MAX and AVE pooling supported')
            return (c, _pool_out(h, kh, sh, ph), _pool_out(w, kw, sw, pw))
        if t == 'LRN':
            p = layer.param('lrn_param')
            if str(get_field(p, 'norm_region', 'ACROSS_CHANNELS')) not in ('ACROSS_CHANNELS', '0'):
                raise FmapVprError(f'layer {layer.name}: only ACROSS_CHANNELS LRN supported')
            return shape
        if t == 'Flatten':
            return (int(np.prod(shape)),)
        if t == 'Concat':
            axis = int(get_field(layer.param('concat_param'), 'axis', 1))
            if axis != 1:
                raise FmapVprError(f'layer {layer.name}: Concat axis != 1 unsupported')
            return (sum(s[0] for s in in_shapes),) + tuple(shape[1:])
        return shape  # ReLU, Dropout, Softmax, Split

    def _add(self, layer: LayerDef, module: nn.Module, taken: set[str]) -> None:
        key = _module_key(layer.name, taken)
        self._keys[layer.name] = key
        self.blocks[key] = module

    def module_of(self, layer_name: str) -> nn.Module | None:
        """Return the parameter-holding module of a Convolution/InnerProduct layer."""
        key = self._keys.get(layer_name)
        return None if key is None else self.blocks[key]

    @property
    def layer_names(self) -> list[str]:
        """Names of the executed layers, in order."""
        return [ld.name for ld in self.layer_defs]

    def resolve_tap(self, name: str) -> str:
        """Layer name for ``name``: a layer name, or ``blob:NAME`` = that blob's last writer.

        A plain name that is no layer is also tried as a blob name. With in-place ReLUs the
        blob's last writer is the ReLU, i.e. ``blob:conv3`` is conv3 after its ReLU.
        """
        if name.startswith('blob:'):
            name, layer_ok = name[len('blob:'):], False
        else:
            layer_ok = True
        if layer_ok and name in self.layer_names:
            return name
        writers = [ld.name for ld in self.layer_defs if name in ld.tops]
        if writers:
            return writers[-1]
        raise FmapVprError(f'Caffe network {self.name} has no layer or blob {name!r}; '
                           f'layers: {", ".join(self.layer_names)}')

    def output_shape(self, name: str) -> tuple[int, ...]:
        """Per-image output shape (C, H, W) or (D,) of a layer (for the prototxt input)."""
        tap = self.resolve_tap(name)
        return next(ld.out_shape for ld in self.layer_defs if ld.name == tap)

    def _run(self, layer: LayerDef, xs: list[torch.Tensor]) -> torch.Tensor:
        t, x = layer.type, xs[0]
        if t in ('Convolution', 'InnerProduct'):
            module = self.blocks[self._keys[layer.name]]
            out: torch.Tensor = module(x.flatten(1) if t == 'InnerProduct' else x)
            return out
        if t == 'ReLU':
            slope = float(get_field(layer.param('relu_param'), 'negative_slope', 0.0))
            return F.leaky_relu(x, slope) if slope else F.relu(x)
        if t == 'Pooling':
            p = layer.param('pooling_param')
            ave = str(get_field(p, 'pool', 'MAX')) in ('AVE', '1')
            if get_field(p, 'global_pooling', False):
                return x.mean((2, 3), keepdim=True) if ave else x.amax((2, 3), keepdim=True)
            k, s, pad = _kernel(p, 'kernel'), _kernel(p, 'stride', 1), _kernel(p, 'pad', 0)
            if ave:
                return F.avg_pool2d(x, k, s, pad, ceil_mode=True, count_include_pad=True)
            return F.max_pool2d(x, k, s, pad, ceil_mode=True)
        if t == 'LRN':
            p = layer.param('lrn_param')
            return F.local_response_norm(x, int(get_field(p, 'local_size', 5)),
                                         float(get_field(p, 'alpha', 1.0)),
                                         float(get_field(p, 'beta', 0.75)),
                                         float(get_field(p, 'k', 1.0)))
        if t == 'Softmax':
            return F.softmax(x, dim=int(get_field(layer.param('softmax_param'), 'axis', 1)))
        if t == 'Flatten':
            return x.flatten(1)
        if t == 'Concat':
            return torch.cat(xs, dim=1)
        return x  # Dropout (inference), Split

    def forward(self, x: torch.Tensor, stop: str | None = None,
                collect: dict[str, torch.Tensor | None] | None = None) -> torch.Tensor:
        """Run the network; with ``stop`` (a layer name) return that layer's output early.

        ``collect`` (layer name -> None) is filled with the outputs of the layers it names.
        """
        blobs = {self.input_blob: x}
        out = x
        for layer in self.layer_defs:
            out = self._run(layer, [blobs[b] for b in layer.bottoms])
            for top in layer.tops:
                blobs[top] = out
            if collect is not None and layer.name in collect:
                collect[layer.name] = out
            if layer.name == stop:
                return out
        if stop is not None:
            raise FmapVprError(f'Caffe network {self.name} has no layer {stop!r}')
        return out

    def load_caffe_blobs(self, blobs: dict[str, list[np.ndarray]], source: str) -> None:
        """Copy caffemodel blobs into the parameters (WeightsError naming any problem)."""
        problems, missing = [], []
        for layer in self.layer_defs:
            module = self.module_of(layer.name)
            if module is None:
                continue
            if layer.name not in blobs:
                missing.append(layer.name)
                continue
            params = [module.get_parameter('weight')] + (
                [module.get_parameter('bias')] if module.bias is not None else [])
            found = blobs[layer.name]
            if len(found) < len(params):
                problems.append(f'{layer.name}: {len(found)} blobs, need {len(params)}')
                continue
            transpose = (layer.type == 'InnerProduct' and bool(
                get_field(layer.param('inner_product_param'), 'transpose', False)))
            for param, blob, what in zip(params, found, ('weight', 'bias')):
                arr = blob
                if transpose and what == 'weight':
                    arr = arr.reshape(-1, param.shape[0]).T
                want = tuple(param.shape)
                squeezed = tuple(d for d in arr.shape if d != 1)
                if tuple(arr.shape) != want and squeezed != tuple(d for d in want if d != 1):
                    problems.append(f'{layer.name} {what}: caffemodel {tuple(arr.shape)} vs '
                                    f'prototxt {want}')
                    continue
                with torch.no_grad():
                    param.copy_(torch.from_numpy(np.ascontiguousarray(arr).reshape(want)))
        if missing:
            problems.insert(0, f'no weights for layers {", ".join(missing)}')
        if problems:
            raise WeightsError(f'caffemodel {source} does not fit the prototxt: '
                               + '; '.join(problems))
