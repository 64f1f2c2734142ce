"""The OpenVINO runtime gives torch's descriptors (real frames, every default layer)."""

from pathlib import Path

import numpy as np
import pytest
import torch
from test_backbones import few_threads  # noqa: F401 (the module's fixture: torch on 1 thread)

from fmap_vpr.backbones import get_spec
from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.errors import FmapVprError
from fmap_vpr.extractor import FeatureExtractor
from fmap_vpr.images import list_images, read_image
from fmap_vpr.pipeline import calibrate_against_database
from fmap_vpr.runtime import cache_dir, resolve_runtime

# Real networks on real frames, both runtimes: not in the fast tier.
pytestmark = pytest.mark.slow

#: conv1..conv5 and (None) each backbone's default layer.
DEFAULT_LAYERS = ('conv1', 'conv2', 'conv3', 'conv4', 'conv5', None)


@pytest.fixture(scope='module')
def frames(shared_datasets):
    gp = shared_datasets / 'gardens_point'
    day = [read_image(p) for p in list_images(gp / 'day_right')[:4]]
    night = [read_image(p) for p in list_images(gp / 'night_right')[:2]]
    return day + night  # 960x540 colour and 640x360 grey-looking frames


@pytest.mark.parametrize('backbone', ['mobilenet_v2', 'efficientnet_lite0'])
@pytest.mark.parametrize('alias', DEFAULT_LAYERS)
def test_openvino_equals_torch_on_real_frames(backbone, alias, frames):
    layer = get_spec(backbone).resolve_layer(alias)
    ov = FeatureExtractor(backbone, layer, runtime='openvino', num_threads=1)
    ref = FeatureExtractor(backbone, layer, runtime='torch')
    assert (ov.runtime.name, ref.runtime.name) == ('openvino', 'torch')
    b = ref.describe(frames)
    batched = ov.describe(frames)  # the dynamic-batch graph
    single = np.stack([ov.describe_one(f) for f in frames])  # the batch-1 graph
    assert ov.runtime.compiled_batches is not None
    # 1e-4 relative; zeros of ReLU6 maps are compared to 1e-5 of each image's largest value.
    scale = np.abs(b).reshape(len(frames), -1).max(axis=1)[:, None, None]
    for a in (batched, single):
        assert a.shape == b.shape == (len(frames), ov.num_maps, 5) and a.dtype == np.float32
        assert (np.abs(a - b) <= 1e-4 * np.abs(b) + 1e-5 * scale).all()
    assert ov.metadata()['runtime'] == 'openvino'


def test_calibration_masks_are_identical_across_runtimes(shared_datasets):
    gp = shared_datasets / 'gardens_point'
    refs = [read_image(p) for p in list_images(gp / 'day_right')[:80]]
    queries = [read_image(p) for p in list_images(gp / 'night_right')[:30]]
    masks = []
    for runtime in ('openvino', 'torch'):
        ex = FeatureExtractor(runtime=runtime)
        db = ReferenceDatabase(ex.describe(refs), ex.metadata())
        masks.append(calibrate_against_database(ex.describe(queries), np.arange(30), db,
                                                delta=1.0, delta_mode='relative',
                                                exclusion=10))
    assert masks[0].kept.tolist() == masks[1].kept.tolist()
    assert masks[0].kept.size < ex.num_maps  # the calibration did remove maps


def test_converted_models_are_cached_and_a_damaged_entry_is_replaced(tmp_path, monkeypatch,
                                                                     frames):
    monkeypatch.setenv('FMAP_VPR_CACHE_DIR', str(tmp_path))
    assert cache_dir() == tmp_path
    first = FeatureExtractor('mobilenet_v2', 'conv1', runtime='openvino', num_threads=1)
    # One converted model, whose batch-1 graph is compiled at once, the batch graph on use.
    assert first.runtime.compiled_batches is None
    models = sorted((tmp_path / 'openvino' / 'models').glob('*.xml'))
    assert len(models) == 1 and models[0].with_suffix('.bin').stat().st_size > 100_000
    again = FeatureExtractor('mobilenet_v2', 'conv1', runtime='openvino', num_threads=1)
    np.testing.assert_array_equal(first.describe(frames[:1]), again.describe(frames[:1]))
    models[0].write_text('not a model')  # damaged: converted again, not a crash
    third = FeatureExtractor('mobilenet_v2', 'conv1', runtime='openvino', num_threads=1)
    np.testing.assert_array_equal(first.describe(frames[:1]), third.describe(frames[:1]))
    assert Path(models[0]).read_text().startswith('<?xml')


def test_runtime_choices():
    cpu = torch.device('cpu')
    assert resolve_runtime('auto', cpu) == 'openvino'  # installed from requirements-nodeps
    assert resolve_runtime('torch', cpu) == 'torch'
    with pytest.raises(FmapVprError, match='runtime must be one of'):
        resolve_runtime('tensorrt', cpu)
    with pytest.raises(FmapVprError, match='runs on the CPU'):
        resolve_runtime('openvino', torch.device('cuda'))
    with pytest.raises(FmapVprError, match='num_threads'):
        FeatureExtractor(runtime='torch', num_threads=0)
