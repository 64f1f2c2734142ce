"""Import Caffe networks: our own prototxt parser, caffemodel decoder and torch builder.

Nothing from Caffe or its generated protobuf classes is needed. Supported layer types:
Convolution (group, stride, pad, kernel, dilation, bias_term), ReLU (negative_slope),
LRN (ACROSS_CHANNELS; Caffe semantics ``x / (k + alpha/n * sum x^2)^beta``), Pooling
(MAX/AVE, global, Caffe's ceil-mode output size), InnerProduct, Dropout (identity),
Softmax, Flatten, Concat and Split, plus Input / Data layers and the legacy ``input`` /
``input_shape`` / ``input_dim`` headers. Both the current ``layer`` and the legacy V1
``layers`` formats are read, in prototxt and in caffemodel.

Tap names are Caffe *layer* names: with in-place ReLUs, ``conv2`` is the convolution
output before its ReLU and ``relu2`` the value after it.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from fmap_vpr.backbones.weights import load_checked, read_torch_file, sha256_prefix
from fmap_vpr.errors import FmapVprError, WeightsError

CONVERTED_FORMAT = 'fmap_vpr.caffe'
CONVERTED_VERSION = 1
DEFAULT_INPUT_SHAPE = (1, 3, 227, 227)

# ---------------------------------------------------------------------------------------
# prototxt (protobuf text format) parser
# ---------------------------------------------------------------------------------------

Message = dict[str, list]

_TOKEN = re.compile(r'''\s+|\#[^\n]*|("(?:[^"\\]|\\.)*"|'(?:[^'\\]|\\.)*')|([{}:;,\[\]<>])|'''
                    r'''([^\s{}:;,"'\#\[\]<>]+)''')
_ESCAPES = {'n': '\n', 't': '\t', 'r': '\r', '"': '"', "'": "'", '\\': '\\'}


def _tokenise(text: str) -> list[tuple[str, str]]:
    tokens, pos = [], 0
    while pos < len(text):
        m = _TOKEN.match(text, pos)
        if m is None:
            line = text.count('\n', 0, pos) + 1
            raise FmapVprError(f'prototxt: unexpected character {text[pos]!r} on line {line}')
        pos = m.end()
        if m.group(1) is not None:
            raw = m.group(1)[1:-1]
            tokens.append(('str', re.sub(r'\\(.)', lambda e: _ESCAPES.get(e.group(1),
                                                                          e.group(1)), raw)))
        elif m.group(2) is not None:
            tokens.append(('punct', m.group(2)))
        elif m.group(3) is not None:
            tokens.append(('word', m.group(3)))
    return tokens


def _scalar(word: str):
    low = word.lower()
    if low in ('true', 'false'):
        return low == 'true'
    for conv in (int, float):
        try:
            return conv(word)
        except ValueError:
            pass
    if low in ('inf', '-inf', 'nan', 'infinity', '-infinity'):
        return float(low.replace('inity', ''))
    return word  # enum identifier


def parse_prototxt(text: str) -> Message:
    """Parse protobuf text format into ``{field: [values...]}`` (sub-messages are dicts)."""
    tokens = _tokenise(text)
    pos = 0

    def expect_value():
        nonlocal pos
        kind, tok = tokens[pos]
        if kind == 'str':
            parts = []
            while pos < len(tokens) and tokens[pos][0] == 'str':
                parts.append(tokens[pos][1])
                pos += 1
            return ''.join(parts)
        if kind == 'word':
            pos += 1
            return _scalar(tok)
        raise FmapVprError(f'prototxt: unexpected {tok!r} where a value was expected')

    def message(closing: str | None) -> Message:
        nonlocal pos
        msg: Message = {}
        while True:
            if pos >= len(tokens):
                if closing is None:
                    return msg
                raise FmapVprError('prototxt: unexpected end of text (missing "}")')
            kind, tok = tokens[pos]
            if kind == 'punct' and tok == closing:
                pos += 1
                return msg
            if kind == 'punct' and tok in ';,':
                pos += 1
                continue
            if kind != 'word':
                raise FmapVprError(f'prototxt: expected a field name, got {tok!r}')
            name = tok
            pos += 1
            if pos < len(tokens) and tokens[pos] == ('punct', ':'):
                pos += 1
            if pos >= len(tokens):
                raise FmapVprError(f'prototxt: field {name} has no value')
            kind, tok = tokens[pos]
            values = msg.setdefault(name, [])
            if kind == 'punct' and tok in '{<':
                pos += 1
                values.append(message('}' if tok == '{' else '>'))
            elif kind == 'punct' and tok == '[':
                pos += 1
                while tokens[pos] != ('punct', ']'):
                    if tokens[pos] == ('punct', ','):
                        pos += 1
                        continue
                    values.append(expect_value())
                pos += 1
            else:
                values.append(expect_value())

    return message(None)


def _get(msg: Message, key: str, default=None):
    values = msg.get(key)
    return values[0] if values else default


def _ints(msg: Message, key: str) -> list[int]:
    return [int(v) for v in msg.get(key, [])]


# ---------------------------------------------------------------------------------------
# caffemodel (protobuf wire format) decoder
# ---------------------------------------------------------------------------------------

def _varint(buf: memoryview, pos: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        if pos >= len(buf):
            raise WeightsError('caffemodel: truncated varint')
        byte = buf[pos]
        pos += 1
        result |= (byte & 0x7F) << shift
        if not byte & 0x80:
            return result, pos
        shift += 7


def _fields(buf: memoryview):
    """Yield (field number, wire type, value) of one serialised message."""
    pos, end = 0, len(buf)
    while pos < end:
        key, pos = _varint(buf, pos)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, pos = _varint(buf, pos)
        elif wire == 1:
            value, pos = buf[pos:pos + 8], pos + 8
        elif wire == 2:
            length, pos = _varint(buf, pos)
            value, pos = buf[pos:pos + length], pos + length
        elif wire == 5:
            value, pos = buf[pos:pos + 4], pos + 4
        else:
            raise WeightsError(f'caffemodel: unsupported protobuf wire type {wire}')
        if pos > end:
            raise WeightsError('caffemodel: truncated message')
        yield number, wire, value


def _packed_varints(value, wire: int) -> list[int]:
    if wire == 0:
        return [value]
    out, pos = [], 0
    while pos < len(value):
        v, pos = _varint(value, pos)
        out.append(v)
    return out


def decode_blob(buf: memoryview) -> np.ndarray:
    """Decode a BlobProto into a float32 array of its shape (shape or legacy 4-D dims)."""
    legacy: dict[int, int] = {}
    shape: list[int] | None = None
    floats: list[np.ndarray] = []
    doubles: list[np.ndarray] = []
    for number, wire, value in _fields(buf):
        if number in (1, 2, 3, 4) and wire == 0:
            legacy[number] = value
        elif number == 5:
            floats.append(np.frombuffer(value, '<f4'))
        elif number == 8:
            doubles.append(np.frombuffer(value, '<f8'))
        elif number == 7 and wire == 2:
            shape = []
            for n2, w2, v2 in _fields(value):
                if n2 == 1:
                    shape += _packed_varints(v2, w2)
    data = (np.concatenate(floats) if floats else
            np.concatenate(doubles).astype(np.float32) if doubles else np.zeros(0, np.float32))
    if shape is None:
        shape = [legacy.get(i, 1) for i in (1, 2, 3, 4)] if legacy else [data.size]
    if int(np.prod(shape)) != data.size:
        raise WeightsError(f'caffemodel: blob of shape {shape} holds {data.size} values')
    return data.astype(np.float32).reshape(shape)


def read_caffemodel(path: str | os.PathLike) -> dict[str, list[np.ndarray]]:
    """Blobs per layer name of a binary ``.caffemodel`` (NetParameter; V1 or current)."""
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f'caffemodel not found: {path}')
    buf = memoryview(path.read_bytes())
    layers: dict[str, list[np.ndarray]] = {}
    try:
        for number, wire, value in _fields(buf):
            if wire != 2 or number not in (100, 2):
                continue
            name_field, blob_field = (1, 7) if number == 100 else (4, 6)
            name, blobs = None, []
            for n2, w2, v2 in _fields(value):
                if n2 == name_field and w2 == 2:
                    name = bytes(v2).decode('utf-8')
                elif n2 == blob_field and w2 == 2:
                    blobs.append(decode_blob(v2))
            if name is not None and blobs:
                layers[name] = blobs
    except (IndexError, UnicodeDecodeError) as exc:
        raise WeightsError(f'{path} is not a valid caffemodel: {exc}') from exc
    if not layers:
        raise WeightsError(f'{path}: no layer with weights found (not a caffemodel?)')
    return layers


def read_mean_binaryproto(path: str | os.PathLike) -> tuple[float, ...]:
    """Per-channel mean (stored channel order, i.e. BGR for Caffe) of a mean.binaryproto."""
    blob = decode_blob(memoryview(Path(path).read_bytes()))
    blob = blob.reshape(-1, *blob.shape[-2:]) if blob.ndim >= 3 else blob.reshape(1, 1, -1)
    return tuple(float(v) for v in blob.reshape(blob.shape[0], -1).mean(axis=1))


# ---------------------------------------------------------------------------------------
# network definition and torch module
# ---------------------------------------------------------------------------------------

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
    msg: Message = field(repr=False)
    out_shape: tuple[int, ...] = ()

    def param(self, key: str) -> Message:
        """Return the ``<key>`` sub-message ({} when absent)."""
        return _get(self.msg, key, {}) or {}


def _kernel(p: Message, base: str, default: int | None = None) -> tuple[int, int]:
    both = _ints(p, base if base != 'kernel' else 'kernel_size')
    h, w = p.get(f'{base}_h'), p.get(f'{base}_w')
    if h or w:
        return int(_get(p, f'{base}_h', default)), int(_get(p, f'{base}_w', default))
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
        if isinstance(inc, dict) and _get(inc, 'phase') == 'TRAIN':
            return True
    return any(isinstance(e, dict) and _get(e, 'phase') == 'TEST' for e in msg.get('exclude', []))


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

    def __init__(self, prototxt: str,
                 input_shape: tuple[int, int, int, int] | None = None) -> None:
        super().__init__()
        self.prototxt = prototxt
        net = parse_prototxt(prototxt)
        self.name = str(_get(net, 'name', 'caffe'))
        self.input_blob, shape, layer_msgs = self._inputs(net, input_shape)
        self.input_shape: tuple[int, ...] = tuple(int(v) for v in shape)
        self.layer_defs: list[LayerDef] = []
        self.blocks = nn.ModuleDict()
        self._keys: dict[str, str] = {}
        taken: set[str] = set()
        shapes: dict[str, tuple[int, ...]] = {self.input_blob: self.input_shape[1:]}
        for msg in layer_msgs:
            ltype = str(_get(msg, 'type', ''))
            ltype = _V1_TYPES.get(ltype, ltype)
            name = str(_get(msg, 'name', f'layer{len(self.layer_defs)}'))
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
    def _inputs(net: Message, input_shape):
        layers = net.get('layer') or net.get('layers') or []
        names = [str(v) for v in net.get('input', [])]
        shape = None
        if net.get('input_shape'):
            shape = _ints(net['input_shape'][0], 'dim')
        elif net.get('input_dim'):
            shape = _ints(net, 'input_dim')[:4]
        blob = names[0] if names else None
        for msg in layers:
            ltype = _V1_TYPES.get(str(_get(msg, 'type', '')), str(_get(msg, 'type', '')))
            if ltype in _INPUT_TYPES and not _phase_excluded(msg) and blob is None:
                blob = str(_get(msg, 'top'))
                ip = _get(msg, 'input_param', {}) or {}
                if ip.get('shape'):
                    shape = _ints(ip['shape'][0], 'dim')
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
            cout, group = int(_get(p, 'num_output')), int(_get(p, 'group', 1))
            kh, kw = _kernel(p, 'kernel')
            sh, sw = _kernel(p, 'stride', 1)
            ph, pw = _kernel(p, 'pad', 0)
            dil = _ints(p, 'dilation') or [1]
            if cin % group or cout % group:
                raise FmapVprError(f'layer {layer.name}: channels not divisible by group')
            conv = nn.Conv2d(cin, cout, (kh, kw), (sh, sw), (ph, pw), (dil[0], dil[-1]),
                             group, bias=bool(_get(p, 'bias_term', True)))
            self._add(layer, conv, taken)
            oh = (h + 2 * ph - dil[0] * (kh - 1) - 1) // sh + 1
            ow = (w + 2 * pw - dil[-1] * (kw - 1) - 1) // sw + 1
            return (cout, oh, ow)
        if t == 'InnerProduct':
            p = layer.param('inner_product_param')
            if int(_get(p, 'axis', 1)) != 1:
                raise FmapVprError(f'layer {layer.name}: InnerProduct axis != 1 unsupported')
            fc = nn.Linear(int(np.prod(shape)), int(_get(p, 'num_output')),
                           bias=bool(_get(p, 'bias_term', True)))
            self._add(layer, fc, taken)
            return (int(_get(p, 'num_output')),)
        if t == 'Pooling':
            p = layer.param('pooling_param')
            c, h, w = shape
            if _get(p, 'global_pooling', False):
                return (c, 1, 1)
            kh, kw = _kernel(p, 'kernel')
            sh, sw = _kernel(p, 'stride', 1)
            ph, pw = _kernel(p, 'pad', 0)
            if str(_get(p, 'pool', 'MAX')) not in ('MAX', 'AVE', '0', '1'):
                raise FmapVprError(f'layer {layer.name}: only MAX and AVE pooling supported')
            return (c, _pool_out(h, kh, sh, ph), _pool_out(w, kw, sw, pw))
        if t == 'LRN':
            p = layer.param('lrn_param')
            if str(_get(p, 'norm_region', 'ACROSS_CHANNELS')) not in ('ACROSS_CHANNELS', '0'):
                raise FmapVprError(f'layer {layer.name}: only ACROSS_CHANNELS LRN supported')
            return shape
        if t == 'Flatten':
            return (int(np.prod(shape)),)
        if t == 'Concat':
            axis = int(_get(layer.param('concat_param'), 'axis', 1))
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
            return module(x.flatten(1) if t == 'InnerProduct' else x)
        if t == 'ReLU':
            slope = float(_get(layer.param('relu_param'), 'negative_slope', 0.0))
            return F.leaky_relu(x, slope) if slope else F.relu(x)
        if t == 'Pooling':
            p = layer.param('pooling_param')
            ave = str(_get(p, 'pool', 'MAX')) in ('AVE', '1')
            if _get(p, 'global_pooling', False):
                return x.mean((2, 3), keepdim=True) if ave else x.amax((2, 3), keepdim=True)
            k, s, pad = _kernel(p, 'kernel'), _kernel(p, 'stride', 1), _kernel(p, 'pad', 0)
            if ave:
                return F.avg_pool2d(x, k, s, pad, ceil_mode=True, count_include_pad=True)
            return F.max_pool2d(x, k, s, pad, ceil_mode=True)
        if t == 'LRN':
            p = layer.param('lrn_param')
            return F.local_response_norm(x, int(_get(p, 'local_size', 5)),
                                         float(_get(p, 'alpha', 1.0)),
                                         float(_get(p, 'beta', 0.75)), float(_get(p, 'k', 1.0)))
        if t == 'Softmax':
            return F.softmax(x, dim=int(_get(layer.param('softmax_param'), 'axis', 1)))
        if t == 'Flatten':
            return x.flatten(1)
        if t == 'Concat':
            return torch.cat(xs, dim=1)
        return x  # Dropout (inference), Split

    def forward(self, x: torch.Tensor, stop: str | None = None) -> torch.Tensor:
        """Run the network; with ``stop`` (a layer name) return that layer's output early."""
        blobs = {self.input_blob: x}
        out = x
        for layer in self.layer_defs:
            out = self._run(layer, [blobs[b] for b in layer.bottoms])
            for top in layer.tops:
                blobs[top] = out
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
            params = [module.weight] + ([module.bias] if module.bias is not None else [])
            found = blobs[layer.name]
            if len(found) < len(params):
                problems.append(f'{layer.name}: {len(found)} blobs, need {len(params)}')
                continue
            transpose = (layer.type == 'InnerProduct' and bool(
                _get(layer.param('inner_product_param'), 'transpose', False)))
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


def _transform_mean(prototxt: str) -> tuple[float, ...] | None:
    net = parse_prototxt(prototxt)
    for msg in net.get('layer', []) + net.get('layers', []):
        tp = _get(msg, 'transform_param', {}) or {}
        if tp.get('mean_value'):
            values = [float(v) for v in tp['mean_value']]
            return tuple(values * 3) if len(values) == 1 else tuple(values)
    return None


def convert_caffe(prototxt: str | os.PathLike, caffemodel: str | os.PathLike,
                  out: str | os.PathLike, mean_file: str | os.PathLike | None = None,
                  mean_bgr: tuple[float, float, float] | None = None) -> Path:
    """Convert a Caffe deploy prototxt + caffemodel into a torch file ``out``; return it.

    The file holds the state dict, the prototxt text (to rebuild the network) and the
    per-channel BGR mean: from ``mean_bgr``, else the channel average of ``mean_file``
    (a mean.binaryproto), else a ``transform_param { mean_value }`` in the prototxt, else
    none (the named backbones then use the ImageNet BGR mean 104/117/123).
    """
    prototxt, caffemodel, out = Path(prototxt), Path(caffemodel), Path(out)
    if not prototxt.is_file():
        raise FmapVprError(f'prototxt not found: {prototxt}')
    text = prototxt.read_text()
    net = CaffeNet(text)
    net.load_caffe_blobs(read_caffemodel(caffemodel), str(caffemodel))
    if mean_bgr is None and mean_file is not None:
        mean_bgr = read_mean_binaryproto(mean_file)
    if mean_bgr is None:
        mean_bgr = _transform_mean(text)
    if mean_bgr is not None and len(mean_bgr) != 3:
        raise FmapVprError(f'mean must have 3 values (B, G, R), got {list(mean_bgr)}')
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save({'format': CONVERTED_FORMAT, 'version': CONVERTED_VERSION, 'prototxt': text,
                'state_dict': net.state_dict(),
                'mean_bgr': None if mean_bgr is None else [float(v) for v in mean_bgr],
                'source': {'prototxt': prototxt.name, 'caffemodel': caffemodel.name,
                           'caffemodel_sha256': sha256_prefix(caffemodel, 64)}}, out)
    return out


def load_converted(path: str | os.PathLike, backbone: str = 'caffe') -> CaffeNet:
    """Rebuild a network saved by :func:`convert_caffe` (``.mean_bgr``, ``.source`` set)."""
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f'converted Caffe weights not found: {path}')
    data = read_torch_file(path, backbone)
    if not isinstance(data, dict) or data.get('format') != CONVERTED_FORMAT:
        raise WeightsError(f'{path} is not a converted Caffe network; create one with '
                           '`fmap-vpr convert-caffe --prototxt P --caffemodel M --out OUT.pt`')
    if data.get('version') != CONVERTED_VERSION:
        raise WeightsError(f'{path}: unsupported converted-file version {data.get("version")}')
    net = CaffeNet(data['prototxt'])
    load_checked(net, data['state_dict'], str(path))
    net.mean_bgr = data.get('mean_bgr')
    net.source = data.get('source', {})
    return net
