"""Backbones and FeatureExtractor: real ImageNet weights, truncation, layouts, errors."""

import hashlib

import cv2
import numpy as np
import pytest
import torch
from skimage import data

from fmap_vpr.backbones import (
    CaffeNet,
    create_model,
    get_spec,
    list_backbones,
    load_backbone,
    locate_weights,
    resolve_layer,
)
from fmap_vpr.backbones.caffe_nets import BVLC_ALEXNET_PROTOTXT
from fmap_vpr.errors import FmapVprError, WeightsError
from fmap_vpr.extractor import FeatureExtractor, layers_table
from fmap_vpr.images import resize_image
from fmap_vpr.pooling import pool5

# Real networks on real frames, both runtimes: not in the fast tier.
pytestmark = pytest.mark.slow

CAT = {281, 282, 285}  # tabby, tiger cat, Egyptian cat
COFFEE = {967, 968, 504}  # espresso, cup, coffee mug


@pytest.fixture(scope='module', autouse=True)
def few_threads():
    # One: torch's second thread spins while the other waits for a core on a busy machine
    # (with test_efficientnet_lite.py: 131 s with 2 threads, 54-67 s with 1, load 4, 2 cores).
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope='module')
def mobilenet():
    return FeatureExtractor('mobilenet_v2', 'features.11.conv.0')  # conv2, 384 maps


@pytest.fixture(scope='module')
def photos():
    """16 real photos of various sizes, colour and grey."""
    base = [data.chelsea(), data.coffee(), data.astronaut(), data.rocket()]
    out = []
    for i in range(16):
        img = base[i % 4]
        h, w = img.shape[:2]
        img = img[(i * 7) % 40:h - (i * 5) % 30, (i * 11) % 50:]
        if i % 5 == 4:
            img = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)
        out.append(np.ascontiguousarray(img))
    return out


# --- registry -----------------------------------------------------------------------

def test_registry_names_and_errors():
    names = list_backbones()
    assert names[0] == 'efficientnet_lite0'  # the default first
    assert set(names) >= {'mobilenet_v2', 'efficientnet_lite0', 'alexnet', 'hybridnet',
                          'amosnet', 'bvlc_alexnet'}
    with pytest.raises(FmapVprError, match='mobilenet_v2.*alexnet|alexnet.*mobilenet_v2'):
        get_spec('resnet9000')
    # each backbone's default layer: its best by the protocol of docs/results.md
    assert resolve_layer('mobilenet_v2', None) == 'features.12.conv.1'
    assert get_spec('mobilenet_v2').layers['features.12.conv.1'] == 576
    assert get_spec('mobilenet_v2').layers['features.11.conv.0'] == 384
    assert resolve_layer('mobilenet_v2', 'features.4') == 'features.4'
    assert resolve_layer('alexnet', 'conv2') == 'features.3'
    assert resolve_layer('alexnet', 'relu2') == 'features.4'
    assert resolve_layer('hybridnet', 'conv3') == 'relu3'
    with pytest.raises(FmapVprError, match='features.11.conv.0') as err:
        resolve_layer('mobilenet_v2', 'features.99')
    assert 'features.99' in str(err.value)
    for name in names:
        spec = get_spec(name)
        assert spec.default_layer in spec.layers
        assert len(spec.layers) >= 4 and spec.preprocessing
        assert all(target in spec.layers for target in spec.aliases.values())
    paper = {'hybridnet': [384, 384, 256, 256], 'amosnet': [384, 384, 256, 256]}
    for name, channels in paper.items():
        assert [get_spec(name).layers[resolve_layer(name, f'conv{i}')] for i in range(3, 7)] \
            == channels
    bvlc = get_spec('bvlc_alexnet').layers
    assert [bvlc[f'conv{i}'] for i in range(1, 6)] == [96, 256, 384, 384, 256]
    tv = get_spec('alexnet').layers
    assert [tv[resolve_layer('alexnet', f'conv{i}')] for i in range(1, 6)] == \
        [64, 192, 384, 256, 256]


def test_layers_table():
    rows = layers_table()
    assert {r[0] for r in rows} == set(list_backbones())
    row = next(r for r in rows if r[:2] == ('mobilenet_v2', 'features.11.conv.0'))
    assert row[3] == 384 and 'conv2' in row[2]
    for backbone, layer, _, channels in rows:
        assert get_spec(backbone).layers[layer] == channels


# --- real weights: ImageNet classes -------------------------------------------------

@pytest.mark.parametrize('backbone', ['mobilenet_v2', 'efficientnet_lite0'])
def test_imagenet_top5_on_real_photos(backbone, mobilenet):
    ext = mobilenet if backbone == 'mobilenet_v2' else FeatureExtractor(backbone)
    logits = ext.classify([data.chelsea(), data.coffee()])
    assert logits.shape == (2, 1000)
    top5 = logits.topk(5, dim=1).indices.tolist()
    assert int(logits[0].argmax()) in CAT and len(CAT & set(top5[0])) >= 2
    assert int(logits[1].argmax()) in COFFEE and set(top5[1]) & COFFEE
    # cat and coffee descriptors differ; the pooled shape is (N, C, 5)
    d = ext.describe([data.chelsea(), data.coffee()])
    assert d.shape == (2, ext.num_maps, 5) and d.dtype == np.float32
    assert not np.allclose(d[0], d[1])


# --- truncated forward == intermediate of the full forward ----------------------------

def _hooked(model, layers, x):
    found = {}
    handles = [model.get_submodule(name).register_forward_hook(
        lambda _m, _i, out, name=name: found.__setitem__(name, out.clone()))
        for name in layers]
    with torch.no_grad():
        model.logits(x)
    for h in handles:
        h.remove()
    return found


@pytest.mark.parametrize('backbone', ['mobilenet_v2', 'efficientnet_lite0', 'alexnet'])
def test_truncated_equals_full_forward_every_layer(backbone):
    torch.manual_seed(0)
    # real weights where shipped (random BN nets decay into slow denormal activations)
    model = create_model(backbone) if backbone == 'alexnet' else load_backbone(backbone)
    spec = model.spec
    x = torch.randn(1, 3, 128, 128)  # any size works; channels do not depend on it
    full = _hooked(model, list(spec.layers), x)
    assert list(full) == list(spec.layers)
    for i, (layer, channels) in enumerate(spec.layers.items()):
        assert full[layer].shape[1] == channels, layer
        if i % 4 == 0 or layer == spec.default_layer:
            with torch.no_grad():
                part = model.forward_to(x, layer)
            torch.testing.assert_close(part, full[layer], rtol=1e-5, atol=1e-5)


def test_truncated_forward_stops_at_the_tap():
    model = load_backbone('mobilenet_v2')

    def boom(*_):
        raise AssertionError('computed past the tap')

    model.features[11].conv[1].forward = boom
    model.features[12].forward = boom
    with torch.no_grad():
        out = model.forward_to(torch.randn(1, 3, 224, 224), 'features.11.conv.0')
    assert out.shape == (1, 384, 14, 14)
    eff = load_backbone('efficientnet_lite0')
    eff._blocks[9].forward = boom
    eff._blocks[8]._depthwise_conv.forward = boom
    with torch.no_grad():
        assert eff.forward_to(torch.randn(1, 3, 224, 224), '_blocks.8._act0').shape == \
            (1, 480, 14, 14)


@pytest.mark.parametrize('backbone', ['hybridnet', 'amosnet', 'bvlc_alexnet'])
def test_caffe_backbone_layer_shapes(backbone):
    torch.manual_seed(0)
    model = create_model(backbone)
    x = torch.randn(1, 3, 227, 227)
    spatial = {'conv1': 55, 'relu1': 55, 'conv2': 27, 'relu2': 27}
    with torch.no_grad():
        for layer, channels in model.spec.layers.items():
            assert model.forward_to(x, layer).shape == \
                (1, channels, spatial.get(layer, 13), spatial.get(layer, 13)), layer
        if backbone == 'bvlc_alexnet':
            conv2, relu2 = model.forward_to(x, 'conv2'), model.forward_to(x, 'relu2')
            assert (conv2 < 0).any()  # conv2 is taken BEFORE its ReLU
            torch.testing.assert_close(relu2, conv2.clamp(min=0))


# --- extractor ----------------------------------------------------------------------

def test_batch_equals_one_by_one(mobilenet, photos):
    batch = mobilenet.describe(photos)
    assert batch.shape == (16, 384, 5) and batch.dtype == np.float32
    single = np.stack([mobilenet.describe_one(p) for p in photos[:6]])
    np.testing.assert_allclose(batch[:6], single, rtol=1e-4, atol=1e-4)
    small = FeatureExtractor('mobilenet_v2', mobilenet.layer, batch_size=5)
    np.testing.assert_allclose(small.describe(photos), batch, rtol=1e-4, atol=1e-4)
    acts = mobilenet.activations(photos[:3])
    assert acts.shape == (3, 384, 14, 14)
    np.testing.assert_allclose(pool5(acts), batch[:3], rtol=1e-4, atol=1e-4)


def test_preprocessing_is_antialiased_resize_imagenet_and_crop(mobilenet):
    img = data.coffee()
    x = mobilenet.preprocess([img])[0].numpy()
    resized = resize_image(img, 224, 224) / 255.0
    want = ((resized - [0.485, 0.456, 0.406]) / [0.229, 0.224, 0.225]).transpose(2, 0, 1)
    np.testing.assert_allclose(x, want, rtol=1e-5, atol=1e-5)
    cropped = FeatureExtractor('mobilenet_v2', mobilenet.layer, crop=(20, 60))
    np.testing.assert_allclose(cropped.describe_one(img),
                               mobilenet.describe_one(np.ascontiguousarray(img[20:-60])),
                               rtol=1e-5, atol=1e-5)
    grey = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    np.testing.assert_allclose(mobilenet.describe_one(grey),
                               mobilenet.describe_one(np.repeat(grey[:, :, None], 3, 2)),
                               rtol=1e-5, atol=1e-5)
    eff = FeatureExtractor('efficientnet_lite0')
    xe = eff.preprocess([img])[0].numpy()
    want_e = (resize_image(img, 224, 224) - 127.0) / 128.0
    np.testing.assert_allclose(xe, want_e.transpose(2, 0, 1), rtol=1e-6, atol=1e-6)


def test_bad_images_are_rejected(mobilenet):
    img = data.chelsea()
    cases = [[img.astype(np.float32)], [np.zeros((10, 10, 4), np.uint8)],
             [np.zeros((0, 10, 3), np.uint8)], [], img, ['not an image']]
    for bad in cases:
        with pytest.raises(FmapVprError):
            mobilenet.describe(bad)
    with pytest.raises(FmapVprError, match='crop'):
        FeatureExtractor('mobilenet_v2', crop=(200, 200)).describe([img])
    with pytest.raises(FmapVprError, match='unknown layer'):
        FeatureExtractor('mobilenet_v2', layer='conv99')


def test_metadata(mobilenet):
    meta = mobilenet.metadata()
    assert meta['backbone'] == 'mobilenet_v2' and meta['layer'] == 'features.11.conv.0'
    assert meta['num_maps'] == mobilenet.num_maps == 384
    assert meta['input_size'] == [224, 224] and meta['resize'] == 'bicubic-antialiased'
    assert meta['crop'] == [0, 0] and meta['overlap'] is True
    assert meta['normalisation']['channel_order'] == 'RGB'
    path = locate_weights('mobilenet_v2')
    assert meta['weights']['file'] == 'mobilenet_v2-b0353104.pth' == path.name
    assert hashlib.sha256(path.read_bytes()).hexdigest().startswith(meta['weights']['sha256'])
    assert isinstance(meta['fmap_vpr_version'], str)


# --- weight layouts and errors --------------------------------------------------------

def _random_state(backbone, drop_prefix=None):
    torch.manual_seed(1)
    state = create_model(backbone).state_dict()
    return {k: v for k, v in state.items() if not (drop_prefix and k.startswith(drop_prefix))}


def test_alexnet_user_weights_and_env_dir(tmp_path, monkeypatch):
    monkeypatch.delenv('FMAP_VPR_WEIGHTS_DIR', raising=False)
    with pytest.raises(WeightsError, match='FMAP_VPR_WEIGHTS_DIR'):
        FeatureExtractor('alexnet')
    state = _random_state('alexnet', drop_prefix='classifier.')  # a features-only file
    path = tmp_path / 'alexnet-owt-7be5be79.pth'
    torch.save({'state_dict': state}, path)
    monkeypatch.setenv('FMAP_VPR_WEIGHTS_DIR', str(tmp_path))
    ext = FeatureExtractor('alexnet', layer='relu3', runtime='torch')
    assert ext.layer == 'features.7' and ext.num_maps == 384
    img = data.rocket()
    assert ext.activations([img]).shape == (1, 384, 13, 13)
    assert FeatureExtractor('alexnet', weights=path, runtime='torch').describe(
        [img]).shape == (1, 192, 5)
    torch.testing.assert_close(ext.model.features[0].weight, state['features.0.weight'])
    with pytest.raises(FmapVprError, match='classifier'):
        ext.classify([img])


@pytest.mark.parametrize('backbone', ['alexnet', 'mobilenet_v2'])
def test_mismatched_state_dicts_name_the_problem(tmp_path, backbone):
    state = _random_state(backbone, drop_prefix='classifier.')
    key = next(k for k in state if k.endswith('weight') and state[k].ndim == 4)
    path = tmp_path / 'w.pth'
    variants = {
        f'missing keys: {key}': {k: v for k, v in state.items() if k != key},
        'unexpected keys: extra.weight': {**state, 'extra.weight': torch.zeros(1)},
        rf'shape mismatch: {key}: file \(1, 2\)': {**state, key: torch.zeros(1, 2)},
    }
    for message, bad in variants.items():
        torch.save(bad, path)
        with pytest.raises(WeightsError, match=message):
            load_backbone(backbone, weights=path)
    path.write_bytes(b'not a torch file')
    with pytest.raises(WeightsError, match='cannot read'):
        load_backbone(backbone, weights=path)
    with pytest.raises(WeightsError, match='not found'):
        load_backbone(backbone, weights=tmp_path / 'nope.pth')


def _converted(tmp_path, prototxt, name='net.pt', mean=None, drop=None):
    torch.manual_seed(2)
    state = CaffeNet(prototxt).state_dict()
    if drop:
        state = {k: v for k, v in state.items() if drop not in k}
    path = tmp_path / name
    torch.save({'format': 'fmap_vpr.caffe', 'version': 1, 'prototxt': prototxt,
                'state_dict': state, 'mean_bgr': mean, 'source': {}}, path)
    return path


CONV_ONLY = BVLC_ALEXNET_PROTOTXT.split('layer { name: "fc6"')[0]


def test_bvlc_alexnet_converted_weights(tmp_path):
    path = _converted(tmp_path, CONV_ONLY, mean=[100.0, 110.0, 120.0])
    ext = FeatureExtractor('bvlc_alexnet', weights=path, runtime='torch')
    assert ext.layer == 'conv2' and ext.num_maps == 256 and ext.input_size == (227, 227)
    red = np.zeros((50, 60, 3), np.uint8)
    red[..., 0] = 255
    x = ext.preprocess([red])[0]
    # BGR order, 0..255, minus the stored mean
    torch.testing.assert_close(x[:, 5, 5], torch.tensor([-100.0, -110.0, 135.0]))
    assert ext.describe([data.coffee()]).shape == (1, 256, 5)
    assert ext.metadata()['normalisation']['mean'] == [100.0, 110.0, 120.0]
    default_mean = FeatureExtractor('bvlc_alexnet', runtime='torch',
                                    weights=_converted(tmp_path, CONV_ONLY, 'b.pt'))
    assert default_mean.normalisation.mean == (104.0, 117.0, 123.0)


def test_caffe_backbone_mismatch_and_missing(tmp_path, monkeypatch):
    monkeypatch.delenv('FMAP_VPR_WEIGHTS_DIR', raising=False)
    with pytest.raises(WeightsError, match='convert-caffe'):
        FeatureExtractor('hybridnet')
    wrong = CONV_ONLY.replace('name: "conv3" type: "Convolution" bottom: "pool2" top: "conv3"\n'
                              '  convolution_param { num_output: 384',
                              'name: "conv3" type: "Convolution" bottom: "pool2" top: "conv3"\n'
                              '  convolution_param { num_output: 300')
    assert wrong != CONV_ONLY
    with pytest.raises(WeightsError, match='conv3.*300 channels.*384'):
        load_backbone('bvlc_alexnet', weights=_converted(tmp_path, wrong, 'w.pt'))
    with pytest.raises(WeightsError, match='missing keys.*conv4'):
        load_backbone('bvlc_alexnet', weights=_converted(tmp_path, CONV_ONLY, 'm.pt',
                                                          drop='conv4'))
    # bvlc AlexNet has no conv6: it is not a HybridNet
    with pytest.raises(WeightsError, match='relu6'):
        load_backbone('hybridnet', weights=_converted(tmp_path, CONV_ONLY, 'h.pt'))


def test_hybridnet_taps_follow_inplace_relu_blobs(tmp_path, monkeypatch):
    from fmap_vpr.backbones.caffe_nets import HYBRIDNET_PROTOTXT
    renamed = HYBRIDNET_PROTOTXT
    for i in range(1, 8):
        renamed = renamed.replace(f'name: "relu{i}"', f'name: "r{i}_act"')
    path = _converted(tmp_path, renamed, 'hybridnet.pt')
    monkeypatch.setenv('FMAP_VPR_WEIGHTS_DIR', str(tmp_path))
    model = load_backbone('hybridnet')
    assert model.taps['relu3'] == 'r3_act'
    x = torch.randn(1, 3, 227, 227)
    with torch.no_grad():
        torch.testing.assert_close(model.forward_to(x, 'relu4'),
                                   model.net(x, stop='conv4').clamp(min=0))
    assert model.weights_path == path


def test_nan_weights_and_activations_are_clear_errors():
    model = create_model('mobilenet_v2')
    with torch.no_grad():
        model.features[0][0].weight[0, 0, 0, 0] = float('nan')
    for runtime in ('torch', 'openvino'):
        with pytest.raises(FmapVprError, match=r'weights hold NaN/inf values \(features.0.0'):
            FeatureExtractor('mobilenet_v2', model=model, runtime=runtime)
    model = create_model('mobilenet_v2')
    with torch.no_grad():  # finite weights whose batch norm yields NaN (sqrt of a negative)
        model.features[0][1].running_var.fill_(-1.0)
    ext = FeatureExtractor('mobilenet_v2', model=model, runtime='torch')
    with pytest.raises(FmapVprError, match='NaN/inf activations'):
        ext.describe([data.coffee()])
    with pytest.raises(FmapVprError, match='model is a mobilenet_v2, not a alexnet'):
        FeatureExtractor('alexnet', model=model)


@pytest.mark.parametrize('backbone, layers', [
    ('mobilenet_v2', ['conv2', 'features.3', 'conv5', 'features.11', 'features.0']),
    ('efficientnet_lite0', ['_blocks.8', 'conv2', '_stem_act', 'conv4', '_blocks.15']),
    ('alexnet', ['features.1', 'features.8']),
    ('bvlc_alexnet', ['conv2', 'relu2', 'relu5']),
])
def test_several_layers_in_one_pass_equal_one_layer_each(backbone, layers):
    torch.manual_seed(3)
    model = create_model(backbone)
    images = [data.coffee(), data.chelsea()]
    many = FeatureExtractor(backbone, model=model, runtime='torch').describe_layers(images,
                                                                                   layers)
    for layer in layers:
        single = FeatureExtractor(backbone, layer, model=model, runtime='torch').describe(images)
        np.testing.assert_allclose(many[get_spec(backbone).resolve_layer(layer)], single,
                                   rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize('runtime', ['torch', 'openvino'])
def test_zeroed_maps_change_the_later_layer_as_zeroed_activations_would(runtime):
    # Filter Early, Match Late: maps 0..99 of conv1 (features.7.conv.0) zeroed inside the
    # network change conv3; computed by hand: run to conv1, zero, continue to conv3.
    img = data.coffee()
    plain = FeatureExtractor('mobilenet_v2', 'conv3', runtime='torch')
    feml = FeatureExtractor('mobilenet_v2', 'conv3', zeroed=('conv1', range(100)),
                            runtime=runtime)
    assert feml.zeroed == ('features.7.conv.0', list(range(100)))
    assert feml.metadata()['zeroed'] == {'layer': 'features.7.conv.0', 'maps': list(range(100))}
    model = plain.model
    with torch.inference_mode():
        x = plain.preprocess([img])
        for i in range(7):
            x = model.features[i](x)
        block = model.features[7]
        h = block.conv[0](x)
        h[:, :100] = 0
        for part in list(block.conv)[1:]:
            h = part(h)
        x = h  # features.7 has no residual (stride 2)
        for i in range(8, 14):
            x = model.features[i](x)
        want = pool5(model.features[14].conv[0](x))
    got = feml.describe([img])
    scale = np.abs(want).max()
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5 * scale)
    assert not np.allclose(got, plain.describe([img]), rtol=1e-3)
    assert plain.model is not feml.model  # the zeroing stays in the copy
    with pytest.raises(FmapVprError, match='must come before'):
        FeatureExtractor('mobilenet_v2', 'conv1', zeroed=('conv3', [0]), runtime='torch')
