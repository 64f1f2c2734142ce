"""Named Caffe backbones: HybridNet, AMOSNet (Chen et al. 2017) and BVLC AlexNet.

Their weights are user files converted with :func:`fmap_vpr.backbones.caffe.convert_caffe`
(``fmap-vpr convert-caffe``); the converted file carries its own prototxt, which defines
the network. On load the tapped layers and their channel counts are
checked against this registry. The built-in prototxts below are only used to build
randomly initialised networks of the right shape (tests, timing): the BVLC AlexNet one is
the standard deploy net, the HybridNet/AMOSNet one a reconstruction (CaffeNet conv1-5 plus
conv6, 384/384/256/256 maps for conv3..conv6).

Preprocessing (Caffe): BGR, 0..255, minus the per-channel mean stored in the converted
file (``--mean``), or the ImageNet BGR mean (104, 117, 123) when none was given; 227x227.
"""

from __future__ import annotations

from typing import Any

from fmap_vpr.backbones.spec import CAFFE_NORM, BackboneSpec, Deferred, WeightsLocation


def _conv(name: str, bottom: str, num: int, kernel: int, stride: int = 1, pad: int = 0,
          group: int = 1) -> str:
    return (f'layer {{ name: "{name}" type: "Convolution" bottom: "{bottom}" top: "{name}"\n'
            f'  convolution_param {{ num_output: {num} kernel_size: {kernel} stride: {stride}'
            f' pad: {pad} group: {group} }} }}\n')


def _simple(name: str, ltype: str, bottom: str, top: str, params: str = '') -> str:
    return (f'layer {{ name: "{name}" type: "{ltype}" bottom: "{bottom}" top: "{top}" '
            f'{params} }}\n')


def _lrn(name: str, blob: str) -> str:
    return _simple(name, 'LRN', blob, name,
                   'lrn_param { local_size: 5 alpha: 0.0001 beta: 0.75 }')


def _pool(name: str, blob: str) -> str:
    return _simple(name, 'Pooling', blob, name,
                   'pooling_param { pool: MAX kernel_size: 3 stride: 2 }')


def _fc(name: str, bottom: str, num: int) -> str:
    return (f'layer {{ name: "{name}" type: "InnerProduct" bottom: "{bottom}" top: "{name}"'
            f' inner_product_param {{ num_output: {num} }} }}\n')


def _header(name: str) -> str:
    return (f'name: "{name}"\nlayer {{ name: "data" type: "Input" top: "data"\n'
            '  input_param { shape { dim: 1 dim: 3 dim: 227 dim: 227 } } }\n')


def _relu(i: int, blob: str) -> str:
    return _simple(f'relu{i}', 'ReLU', blob, blob)


BVLC_ALEXNET_PROTOTXT = (
    _header('AlexNet')
    + _conv('conv1', 'data', 96, 11, 4) + _relu(1, 'conv1') + _lrn('norm1', 'conv1')
    + _pool('pool1', 'norm1')
    + _conv('conv2', 'pool1', 256, 5, pad=2, group=2) + _relu(2, 'conv2')
    + _lrn('norm2', 'conv2') + _pool('pool2', 'norm2')
    + _conv('conv3', 'pool2', 384, 3, pad=1) + _relu(3, 'conv3')
    + _conv('conv4', 'conv3', 384, 3, pad=1, group=2) + _relu(4, 'conv4')
    + _conv('conv5', 'conv4', 256, 3, pad=1, group=2) + _relu(5, 'conv5')
    + _pool('pool5', 'conv5')
    + _fc('fc6', 'pool5', 4096) + _relu(6, 'fc6') + _simple('drop6', 'Dropout', 'fc6', 'fc6')
    + _fc('fc7', 'fc6', 4096) + _relu(7, 'fc7') + _simple('drop7', 'Dropout', 'fc7', 'fc7')
    + _fc('fc8', 'fc7', 1000) + _simple('prob', 'Softmax', 'fc8', 'prob'))

HYBRIDNET_PROTOTXT = (
    _header('HybridNet')
    + _conv('conv1', 'data', 96, 11, 4) + _relu(1, 'conv1') + _pool('pool1', 'conv1')
    + _lrn('norm1', 'pool1')
    + _conv('conv2', 'norm1', 256, 5, pad=2, group=2) + _relu(2, 'conv2')
    + _pool('pool2', 'conv2') + _lrn('norm2', 'pool2')
    + _conv('conv3', 'norm2', 384, 3, pad=1) + _relu(3, 'conv3')
    + _conv('conv4', 'conv3', 384, 3, pad=1, group=2) + _relu(4, 'conv4')
    + _conv('conv5', 'conv4', 256, 3, pad=1, group=2) + _relu(5, 'conv5')
    + _conv('conv6', 'conv5', 256, 3, pad=1, group=2) + _relu(6, 'conv6')
    + _pool('pool6', 'conv6')
    + _fc('fc7_new', 'pool6', 4096) + _relu(7, 'fc7_new')
    + _simple('drop7', 'Dropout', 'fc7_new', 'fc7_new')
    + _fc('fc8_new', 'fc7_new', 2543) + _simple('prob', 'Softmax', 'fc8_new', 'prob'))

_HYBRID_LAYERS = {'relu3': 384, 'relu4': 384, 'relu5': 256, 'relu6': 256}
_HYBRID_ALIASES = {'conv3': 'relu3', 'conv4': 'relu4', 'conv5': 'relu5', 'conv6': 'relu6'}
# Canonical tap -> candidates in the converted network: a layer name, else a blob name
# (the blob's last writer, i.e. after its in-place ReLU, as Caffe/MATLAB report it).
_HYBRID_TAPS = {f'relu{i}': (f'relu{i}', f'blob:conv{i}') for i in range(3, 7)}

_CONVERT_HINT = ('convert the Caffe model with `fmap-vpr convert-caffe --prototxt '
                 'deploy.prototxt --caffemodel MODEL.caffemodel --out {name}.pt`')


_NETWORK = 'fmap_vpr.backbones.nets.caffe_nets'


def _caffe_spec(name: str, **kwargs: Any) -> BackboneSpec:
    return BackboneSpec(
        name=name, input_size=(227, 227), normalisation=CAFFE_NORM, family='caffe',
        factory=Deferred(_NETWORK, 'random_network', (name,)),
        loader=Deferred(_NETWORK, 'load_converted_backbone'),
        weights_location=WeightsLocation(f'{name}.pt', _CONVERT_HINT.format(name=name)),
        **kwargs)


_SPECS = {name: _caffe_spec(
    name, layers=dict(_HYBRID_LAYERS), aliases=dict(_HYBRID_ALIASES), default_layer='relu3',
    weights=f'{cite}: user-supplied Caffe model, ' + _CONVERT_HINT.format(name=name),
    notes='Taps are conv3..conv6 after their ReLU (relu3..relu6), as the reference.',
    extra={'taps': dict(_HYBRID_TAPS), 'prototxt': HYBRIDNET_PROTOTXT})
    for name, cite in (('hybridnet', 'HybridNet (Chen et al. 2017, places + ImageNet)'),
                       ('amosnet', 'AMOSNet (Chen et al. 2017, SPED places)'))}
_SPECS['bvlc_alexnet'] = _caffe_spec(
    'bvlc_alexnet',
    layers={'conv1': 96, 'relu1': 96, 'conv2': 256, 'relu2': 256, 'conv3': 384,
            'relu3': 384, 'conv4': 384, 'relu4': 384, 'conv5': 256, 'relu5': 256},
    aliases={}, default_layer='conv2',
    weights='BVLC Caffe AlexNet (bvlc_alexnet.caffemodel), '
            + _CONVERT_HINT.format(name='bvlc_alexnet'),
    notes='The paper\'s AlexNet (MATLAB alexnet). convN = before ReLU, reluN = after. '
          'Reference taps: conv2 (before ReLU), relu3, relu4, relu5.',
    extra={'taps': {n: (n,) for n in ('conv1', 'relu1', 'conv2', 'relu2', 'conv3',
                                      'relu3', 'conv4', 'relu4', 'conv5', 'relu5')},
           'prototxt': BVLC_ALEXNET_PROTOTXT})
SPECS = tuple(_SPECS.values())
