"""EfficientNet-Lite1 and Lite2: the real ImageNet weights, layers, aliases, both runtimes."""

import numpy as np
import pytest
import torch
from skimage import data
from test_backbones import CAT, COFFEE, few_threads  # noqa: F401 (the module's fixture)

from fmap_vpr.backbones import get_spec, load_backbone, locate_weights
from fmap_vpr.backbones.efficientnet_lite import round_filters
from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.extractor import FeatureExtractor
from fmap_vpr.images import list_images, read_image
from fmap_vpr.pooling import pool

# Real networks on real frames, both runtimes: not in the fast tier.
pytestmark = pytest.mark.slow

LITES = ('efficientnet_lite1', 'efficientnet_lite2')


@pytest.fixture(scope='module')
def frames(shared_datasets):
    gp = shared_datasets / 'gardens_point'
    return ([read_image(p) for p in list_images(gp / 'day_right')[:3]]
            + [read_image(p) for p in list_images(gp / 'night_right')[:2]])


def test_round_filters_is_tensorflows():
    # efficientnet_model.round_filters with divisor 8, as printed by the TF reference
    assert [round_filters(c, 1.1) for c in (16, 24, 40, 80, 112, 192, 320)] == \
        [16, 24, 48, 88, 120, 208, 352]
    assert [round_filters(c, 1.0) for c in (16, 24, 40)] == [16, 24, 40]


@pytest.mark.parametrize('backbone', LITES)
def test_block_table_is_the_weights_files(backbone):
    """Every block's kernel, widths and stride agree with the shipped state dict."""
    spec = get_spec(backbone)
    state = torch.load(locate_weights(backbone), map_location='cpu', weights_only=True)
    blocks = spec.extra['blocks']
    assert len(blocks) == 1 + max(int(k.split('.')[1]) for k in state if k.startswith('_blocks'))
    for i, (t, k, _, cin, cout) in enumerate(blocks):
        dw = state[f'_blocks.{i}._depthwise_conv.weight']
        assert tuple(dw.shape) == (cin * t, 1, k, k)
        assert tuple(state[f'_blocks.{i}._project_conv.weight'].shape[:2]) == (cout, cin * t)
        assert (f'_blocks.{i}._expand_conv.weight' in state) == (t != 1)
    assert tuple(state['_conv_head.weight'].shape[:2]) == (1280, blocks[-1][4])
    # each stride-2 block halves the map: the stride product to the head is 32
    assert np.prod([b[2] for b in blocks]) * 2 == 32


@pytest.mark.parametrize('backbone', LITES)
def test_imagenet_top5_on_real_photos(backbone):
    ext = FeatureExtractor(backbone, runtime='torch')
    logits = ext.classify([data.chelsea(), data.coffee()])
    top5 = logits.topk(5, dim=1).indices.tolist()
    assert int(logits[0].argmax()) in CAT and len(CAT & set(top5[0])) >= 2
    assert int(logits[1].argmax()) in COFFEE and set(top5[1]) & COFFEE


@pytest.mark.parametrize('backbone', LITES)
def test_layers_aliases_and_truncation(backbone):
    spec = get_spec(backbone)
    size = spec.input_size[0]
    assert size == {'efficientnet_lite1': 240, 'efficientnet_lite2': 260}[backbone]
    assert spec.aliases == {'conv1': '_blocks.7._act0', 'conv2': '_blocks.11._act0',
                            'conv3': '_blocks.15._act0', 'conv4': '_blocks.20._act0',
                            'conv5': '_head_act'}
    assert spec.default_layer == '_blocks.12._act1'
    model = load_backbone(backbone)
    x = torch.randn(1, 3, size, size)
    found = {}
    hooks = [model.get_submodule(n).register_forward_hook(
        lambda _m, _i, out, n=n: found.__setitem__(n, out.clone())) for n in spec.layers]
    with torch.no_grad():
        model.logits(x)
    for h in hooks:
        h.remove()
    assert list(found) == list(spec.layers)
    for i, (layer, channels) in enumerate(spec.layers.items()):
        assert found[layer].shape[1] == channels, layer
        if i % 6 == 0 or layer in spec.aliases.values() or layer == spec.default_layer:
            with torch.no_grad():
                torch.testing.assert_close(model.forward_to(x, layer), found[layer],
                                           rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize('backbone,layer,pooling', [
    ('efficientnet_lite1', None, 'gem3:1,2,3,4'), ('efficientnet_lite1', 'conv3', 'pool5'),
    ('efficientnet_lite2', None, 'max:1,2,3,4'), ('efficientnet_lite2', 'conv3', 'gem3:4'),
])
def test_openvino_equals_torch_on_real_frames(backbone, layer, pooling, frames):
    ov = FeatureExtractor(backbone, layer, runtime='openvino', num_threads=1, pooling=pooling)
    ref = FeatureExtractor(backbone, layer, runtime='torch', pooling=pooling)
    b = ref.describe(frames)
    values = {'pool5': 5, 'gem3:4': 16}.get(pooling, 30)
    assert b.shape == (len(frames), ref.num_maps, values) and ref.values == values
    # the torch graph pools as the reference functions do, from the layer's activations
    np.testing.assert_allclose(b, pool(ref.activations(frames), pooling), rtol=1e-5,
                               atol=1e-6)
    scale = np.abs(b).reshape(len(frames), -1).max(axis=1)[:, None, None]
    for a in (ov.describe(frames), np.stack([ov.describe_one(f) for f in frames])):
        assert a.shape == b.shape
        assert (np.abs(a - b) <= 1e-4 * np.abs(b) + 1e-5 * scale).all()
    meta = ov.metadata()
    assert (meta['backbone'], meta['pooling']) == (backbone, pooling)
    ReferenceDatabase(b, ref.metadata()).check_extractor(meta)
    layers = ref.describe_layers(frames, [ref.layer, 'conv1'])
    np.testing.assert_allclose(layers[ref.layer], b, rtol=1e-5, atol=1e-6)
