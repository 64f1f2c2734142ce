"""Caffe importer: prototxt parser, caffemodel decoder, torch net vs a numpy reference."""

import numpy as np
import pytest
import torch
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from fmap_vpr.backbones.caffe import (
    CaffeNet,
    convert_caffe,
    load_converted,
    parse_prototxt,
    read_caffemodel,
)
from fmap_vpr.errors import FmapVprError, WeightsError

# ---------------------------------------------------------------------------------------
# An independent caffemodel encoder: protobuf message classes built from a descriptor
# that mirrors the relevant part of caffe.proto.
# ---------------------------------------------------------------------------------------

F = descriptor_pb2.FieldDescriptorProto


def _caffe_classes(packed: bool):
    fdp = descriptor_pb2.FileDescriptorProto(name=f'caffe_test_{packed}.proto',
                                             package=f'caffetest{int(packed)}', syntax='proto2')

    def msg(name, fields):
        m = fdp.message_type.add(name=name)
        for fname, number, ftype, label, type_name in fields:
            f = m.field.add(name=fname, number=number, type=ftype, label=label)
            if type_name:
                f.type_name = f'.{fdp.package}.{type_name}'
            if label == F.LABEL_REPEATED and ftype in (F.TYPE_FLOAT, F.TYPE_INT64):
                f.options.packed = packed
        return m

    opt, rep = F.LABEL_OPTIONAL, F.LABEL_REPEATED
    msg('BlobShape', [('dim', 1, F.TYPE_INT64, rep, None)])
    msg('BlobProto', [('num', 1, F.TYPE_INT32, opt, None),
                      ('channels', 2, F.TYPE_INT32, opt, None),
                      ('height', 3, F.TYPE_INT32, opt, None),
                      ('width', 4, F.TYPE_INT32, opt, None),
                      ('data', 5, F.TYPE_FLOAT, rep, None),
                      ('shape', 7, F.TYPE_MESSAGE, opt, 'BlobShape')])
    msg('LayerParameter', [('name', 1, F.TYPE_STRING, opt, None),
                           ('type', 2, F.TYPE_STRING, opt, None),
                           ('bottom', 3, F.TYPE_STRING, rep, None),
                           ('top', 4, F.TYPE_STRING, rep, None),
                           ('blobs', 7, F.TYPE_MESSAGE, rep, 'BlobProto')])
    msg('V1LayerParameter', [('bottom', 2, F.TYPE_STRING, rep, None),
                             ('top', 3, F.TYPE_STRING, rep, None),
                             ('name', 4, F.TYPE_STRING, opt, None),
                             ('type', 5, F.TYPE_INT32, opt, None),
                             ('blobs', 6, F.TYPE_MESSAGE, rep, 'BlobProto')])
    msg('NetParameter', [('name', 1, F.TYPE_STRING, opt, None),
                         ('layers', 2, F.TYPE_MESSAGE, rep, 'V1LayerParameter'),
                         ('layer', 100, F.TYPE_MESSAGE, rep, 'LayerParameter')])
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fdp)
    return {n: message_factory.GetMessageClass(pool.FindMessageTypeByName(f'{fdp.package}.{n}'))
            for n in ('BlobProto', 'NetParameter')}


def _fill_blob(blob, arr, legacy):
    if legacy:  # V1 style: 4-D num/channels/height/width, left-padded with 1s
        dims = (1,) * (4 - arr.ndim) + arr.shape
        blob.num, blob.channels, blob.height, blob.width = dims
    else:
        blob.shape.dim.extend(arr.shape)
    blob.data.extend(arr.ravel().tolist())


def write_caffemodel(path, params, v1=False, packed=True):
    classes = _caffe_classes(packed)
    net = classes['NetParameter'](name='tiny')
    net.layer.add(name='data', type='Input')  # a layer without blobs
    for name, arrays in params.items():
        layer = net.layers.add(name=name, type=4) if v1 else net.layer.add(name=name, type='X')
        for arr in arrays:
            _fill_blob(layer.blobs.add(), arr, legacy=v1)
    path.write_bytes(net.SerializeToString())
    return path


# ---------------------------------------------------------------------------------------
# The tiny test network and a hand-written numpy reference of it
# ---------------------------------------------------------------------------------------

PROTOTXT = '''# tiny net with every supported layer kind
name: "tiny"
input: "data"
input_shape { dim: 1 dim: 4 dim: 11 dim: 11 }
layer { name: "conv1" type: "Convolution" bottom: "data" top: "conv1"
  param { lr_mult: 1 } param { lr_mult: 2 }
  convolution_param { num_output: 6 kernel_size: 3 stride: 2 pad: 1 group: 2
    weight_filler { type: "gaussian" std: 0.01 } } }
layer { name: "relu1" type: "ReLU" bottom: "conv1" top: "conv1" }
layer { name: "norm1" type: "LRN" bottom: "conv1" top: "norm1"
  lrn_param { local_size: 3 alpha: 0.3 beta: 0.75 k: 2.0 } }
layer { name: "pool1" type: "Pooling" bottom: "norm1" top: "pool1"
  pooling_param { pool: MAX kernel_size: 3 stride: 2 } }
layer { name: "conv2" type: "Convolution" bottom: "pool1" top: "conv2"
  convolution_param { num_output: 4 kernel_size: 2 } }
layer { name: "relu2" type: "ReLU" bottom: "conv2" top: "conv2" }
layer { name: "pool2" type: "Pooling" bottom: "conv2" top: "pool2"
  pooling_param { pool: AVE kernel_size: 2 stride: 2 pad: 1 } }
layer { name: "fc3" type: "InnerProduct" bottom: "pool2" top: "fc3"
  inner_product_param { num_output: 5 } }
layer { name: "drop3" type: "Dropout" bottom: "fc3" top: "fc3"
  dropout_param { dropout_ratio: 0.5 } }
layer { name: "prob" type: "Softmax" bottom: "fc3" top: "prob" }
layer { name: "loss" type: "SoftmaxWithLoss" bottom: "fc3" bottom: "label" top: "loss"
  include { phase: TRAIN } }
'''

V1_PROTOTXT = '''name: "tiny"
input: "data"
input_dim: 1 input_dim: 4 input_dim: 11 input_dim: 11
layers { name: "conv1" type: CONVOLUTION bottom: "data" top: "conv1"
  convolution_param { num_output: 6 kernel_size: 3 stride: 2 pad: 1 group: 2 } }
layers { name: "relu1" type: RELU bottom: "conv1" top: "conv1" }
layers { name: "norm1" type: LRN bottom: "conv1" top: "norm1"
  lrn_param { local_size: 3 alpha: 0.3 beta: 0.75 k: 2.0 } }
layers { name: "pool1" type: POOLING bottom: "norm1" top: "pool1"
  pooling_param { pool: MAX kernel_size: 3 stride: 2 } }
layers { name: "conv2" type: CONVOLUTION bottom: "pool1" top: "conv2"
  convolution_param { num_output: 4 kernel_size: 2 } }
layers { name: "relu2" type: RELU bottom: "conv2" top: "conv2" }
layers { name: "pool2" type: POOLING bottom: "conv2" top: "pool2"
  pooling_param { pool: AVE kernel_size: 2 stride: 2 pad: 1 } }
layers { name: "fc3" type: INNER_PRODUCT bottom: "pool2" top: "fc3"
  inner_product_param { num_output: 5 } }
layers { name: "prob" type: SOFTMAX bottom: "fc3" top: "prob" }
'''


@pytest.fixture(scope='module')
def params():
    rng = np.random.default_rng(7)
    return {'conv1': [rng.normal(0, 0.5, (6, 2, 3, 3)).astype(np.float32),
                      rng.normal(0, 0.2, 6).astype(np.float32)],
            'conv2': [rng.normal(0, 0.5, (4, 6, 2, 2)).astype(np.float32),
                      rng.normal(0, 0.2, 4).astype(np.float32)],
            'fc3': [rng.normal(0, 0.5, (5, 16)).astype(np.float32),
                    rng.normal(0, 0.2, 5).astype(np.float32)]}


def ref_conv(x, w, b, stride=1, pad=0, group=1):
    c, h, wd = x.shape
    xp = np.zeros((c, h + 2 * pad, wd + 2 * pad), np.float64)
    xp[:, pad:pad + h, pad:pad + wd] = x
    cout, cin_g, kh, kw = w.shape
    oh, ow = (h + 2 * pad - kh) // stride + 1, (wd + 2 * pad - kw) // stride + 1
    out = np.zeros((cout, oh, ow))
    per_group = cout // group
    for o in range(cout):
        g = o // per_group
        for i in range(oh):
            for j in range(ow):
                patch = xp[g * cin_g:(g + 1) * cin_g, i * stride:i * stride + kh,
                           j * stride:j * stride + kw]
                out[o, i, j] = (patch * w[o]).sum() + b[o]
    return out


def ref_lrn(x, n, alpha, beta, k):
    c = x.shape[0]
    out = np.empty_like(x)
    for ch in range(c):
        lo, hi = max(0, ch - (n - 1) // 2), min(c, ch + (n - 1) // 2 + 1)
        out[ch] = x[ch] / (k + alpha / n * (x[lo:hi] ** 2).sum(0)) ** beta
    return out


def ref_pool(x, k, s, pad, mode):
    c, h, w = x.shape

    def size(n):
        out = int(np.ceil((n + 2 * pad - k) / s)) + 1
        return out - 1 if pad and (out - 1) * s >= n + pad else out

    oh, ow = size(h), size(w)
    out = np.zeros((c, oh, ow))
    for i in range(oh):
        for j in range(ow):
            hs, ws = i * s - pad, j * s - pad
            he, we = min(hs + k, h + pad), min(ws + k, w + pad)
            area = (he - hs) * (we - ws)
            h0, w0, h1, w1 = max(hs, 0), max(ws, 0), min(he, h), min(we, w)
            win = x[:, h0:h1, w0:w1]
            out[:, i, j] = win.max((1, 2)) if mode == 'max' else win.sum((1, 2)) / area
    return out


def reference(x, p):
    """All intermediate outputs of the tiny net, computed independently in numpy."""
    r = {}
    r['conv1'] = ref_conv(x, *p['conv1'], stride=2, pad=1, group=2)
    r['relu1'] = np.maximum(r['conv1'], 0)
    r['norm1'] = ref_lrn(r['relu1'], 3, 0.3, 0.75, 2.0)
    r['pool1'] = ref_pool(r['norm1'], 3, 2, 0, 'max')
    r['conv2'] = ref_conv(r['pool1'], *p['conv2'])
    r['relu2'] = np.maximum(r['conv2'], 0)
    r['pool2'] = ref_pool(r['relu2'], 2, 2, 1, 'ave')
    r['fc3'] = p['fc3'][0] @ r['pool2'].ravel() + p['fc3'][1]
    e = np.exp(r['fc3'] - r['fc3'].max())
    r['prob'] = e / e.sum()
    return r


@pytest.fixture(scope='module')
def image():
    return np.random.default_rng(3).normal(0, 1, (4, 11, 11)).astype(np.float32)


def _net(prototxt, model_path):
    net = CaffeNet(prototxt).eval()
    net.load_caffe_blobs(read_caffemodel(model_path), str(model_path))
    return net


@pytest.mark.parametrize('fmt', ['layer', 'v1'])
def test_imported_net_matches_numpy_reference(tmp_path, params, image, fmt):
    v1 = fmt == 'v1'
    model = write_caffemodel(tmp_path / 'tiny.caffemodel', params, v1=v1, packed=not v1)
    net = _net(V1_PROTOTXT if v1 else PROTOTXT, model)
    ref = reference(image.astype(np.float64), params)
    x = torch.from_numpy(image)[None]
    # ceil-mode pooling: 6x6 -> 3x3 (floor would give 2x2)
    assert net.output_shape('pool1') == (6, 3, 3) == ref['pool1'].shape
    with torch.no_grad():
        for layer, expected in ref.items():
            got = net(x, stop=layer)[0].numpy()
            assert got.shape == expected.shape, layer
            assert net.output_shape(layer) == expected.shape, layer
            np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-5, err_msg=layer)
        np.testing.assert_allclose(net(x)[0].numpy(), ref['prob'], rtol=1e-4, atol=1e-6)
    # conv1 is the value BEFORE the in-place ReLU, relu1 after it
    assert (ref['conv1'] < 0).any()
    # the blob name of an in-place chain resolves to its last writer
    assert net.resolve_tap('conv1') == 'conv1' and net.resolve_tap('blob:conv1') == 'relu1'
    assert net.resolve_tap('blob:norm1') == 'norm1'
    with pytest.raises(FmapVprError, match='no layer or blob'):
        net.resolve_tap('conv9')


def test_decoder_reads_blobs(tmp_path, params):
    for v1, packed in ((False, True), (True, False)):
        blobs = read_caffemodel(write_caffemodel(tmp_path / f'm{v1}.caffemodel', params,
                                                 v1=v1, packed=packed))
        assert set(blobs) == set(params)  # the Input layer has no blobs
        for name, arrays in params.items():
            for got, want in zip(blobs[name], arrays):
                assert got.size == want.size
                np.testing.assert_array_equal(got.reshape(want.shape), want)
        if not v1:
            assert blobs['conv1'][0].shape == (6, 2, 3, 3)


def test_convert_round_trip(tmp_path, params, image):
    model = write_caffemodel(tmp_path / 'tiny.caffemodel', params)
    proto = tmp_path / 'deploy.prototxt'
    proto.write_text(PROTOTXT)
    mean = _caffe_classes(True)['BlobProto']()
    mean_img = np.stack([np.full((2, 2), v, np.float32) for v in (10.0, 20.0, 30.0)])
    mean_img[0, 0, 0] = 14.0
    _fill_blob(mean, mean_img[None], legacy=True)
    mean_path = tmp_path / 'mean.binaryproto'
    mean_path.write_bytes(mean.SerializeToString())
    out = convert_caffe(proto, model, tmp_path / 'sub' / 'tiny.pt', mean_file=mean_path)
    assert out.is_file()
    saved = torch.load(out, weights_only=True)
    assert saved['prototxt'] == PROTOTXT
    net = load_converted(out)
    assert net.mean_bgr == pytest.approx([11.0, 20.0, 30.0])
    assert net.source['caffemodel'] == 'tiny.caffemodel'
    x = torch.from_numpy(image)[None]
    with torch.no_grad():
        np.testing.assert_allclose(net(x, stop='relu2').numpy(),
                                   _net(PROTOTXT, model)(x, stop='relu2').numpy(), rtol=1e-6)
        np.testing.assert_allclose(net(x)[0].numpy(), reference(image, params)['prob'],
                                   rtol=1e-4, atol=1e-6)


def test_weight_problems_are_named(tmp_path, params):
    broken = dict(params)
    del broken['conv2']
    with pytest.raises(WeightsError, match='conv2'):
        _net(PROTOTXT, write_caffemodel(tmp_path / 'a.caffemodel', broken))
    wrong = dict(params, fc3=[np.zeros((5, 17), np.float32), params['fc3'][1]])
    with pytest.raises(WeightsError, match=r'fc3 weight.*\(5, 17\).*\(5, 16\)'):
        _net(PROTOTXT, write_caffemodel(tmp_path / 'b.caffemodel', wrong))
    junk = tmp_path / 'junk.caffemodel'
    junk.write_bytes(b'\xff' * 10)
    with pytest.raises(WeightsError):
        read_caffemodel(junk)
    with pytest.raises(WeightsError, match='not found'):
        read_caffemodel(tmp_path / 'nope.caffemodel')
    # a layer 'a' whose blob holds its data (field 5) as a number, not as bytes
    blob = bytes([5 << 3 | 0, 1])
    layer = bytes([1 << 3 | 2, 1]) + b'a' + bytes([7 << 3 | 2, len(blob)]) + blob
    number_data = tmp_path / 'number.caffemodel'
    number_data.write_bytes(bytes([0xA2, 0x06, len(layer)]) + layer)  # field 100, wire 2
    with pytest.raises(WeightsError, match='a number where'):
        read_caffemodel(number_data)
    not_converted = tmp_path / 'plain.pt'
    torch.save({'a': torch.zeros(1)}, not_converted)
    with pytest.raises(WeightsError, match='convert-caffe'):
        load_converted(not_converted)


def test_converted_state_dict_mismatch(tmp_path, params):
    model = write_caffemodel(tmp_path / 'tiny.caffemodel', params)
    proto = tmp_path / 'deploy.prototxt'
    proto.write_text(PROTOTXT)
    out = convert_caffe(proto, model, tmp_path / 'tiny.pt')
    data = torch.load(out, weights_only=True)
    key = next(k for k in data['state_dict'] if 'conv2' in k and k.endswith('weight'))
    del data['state_dict'][key]
    torch.save(data, out)
    with pytest.raises(WeightsError, match=f'missing keys: {key}'):
        load_converted(out)


def test_unsupported_layer_and_bad_prototxt():
    bad = PROTOTXT.replace('type: "LRN"', 'type: "Deconvolution"')
    with pytest.raises(FmapVprError, match='Deconvolution.*norm1'):
        CaffeNet(bad)
    with pytest.raises(FmapVprError, match='unknown blob'):
        CaffeNet(PROTOTXT.replace('bottom: "pool1" top: "conv2"', 'bottom: "nope" top: "conv2"'))
    with pytest.raises(FmapVprError):
        parse_prototxt('layer { name: "x" ')


def test_prototxt_parser():
    msg = parse_prototxt('''
        name: "n"  # comment
        input_dim: 1 input_dim: 3
        layer { name: 'a\\'b' type: "Con" "cat" param: { lr_mult: 1.5 } param { lr_mult: -2 } }
        layer < name: "c" flag: true mode: MAX list: [1, 2, 3] >
    ''')
    assert msg['name'] == ['n'] and msg['input_dim'] == [1, 3]
    first, second = msg['layer']
    assert first['name'] == ["a'b"] and first['type'] == ['Concat']
    assert [p['lr_mult'][0] for p in first['param']] == [1.5, -2]
    assert second['flag'] == [True] and second['mode'] == ['MAX'] and second['list'] == [1, 2, 3]


def test_input_layer_header_and_shapes():
    text = PROTOTXT.replace('input: "data"\ninput_shape { dim: 1 dim: 4 dim: 11 dim: 11 }\n',
                            'layer { name: "data" type: "Input" top: "data" '
                            'input_param { shape { dim: 2 dim: 4 dim: 15 dim: 15 } } }\n')
    text = text.replace('num_output: 5', 'num_output: 7')
    net = CaffeNet(text)
    assert net.input_shape == (2, 4, 15, 15)
    # 15 -> conv1 8 -> pool1 ceil((8-3)/2)+1 = 4 -> conv2 3 -> pool2 (pad 1) 2
    assert net.output_shape('pool1') == (6, 4, 4)
    assert net.output_shape('pool2') == (4, 2, 2)
    assert net.output_shape('prob') == (7,)
    assert 'loss' not in net.layer_names  # TRAIN-only layer skipped
    with torch.no_grad():
        assert net(torch.zeros(2, 4, 15, 15)).shape == (2, 7)
