"""Starting without torch: OpenVINO from the model cache, the numpy resize, torch later."""

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from fmap_vpr import lazy_torch
from fmap_vpr.backbones import DEFAULT_BACKBONE
from fmap_vpr.extractor import FeatureExtractor
from fmap_vpr.images import read_image
from fmap_vpr.runtime import openvino_available

pytestmark = pytest.mark.skipif(not openvino_available(), reason='needs openvino')

# Run in a fresh interpreter: this test process has torch loaded long ago.
CHILD = textwrap.dedent('''
    import json, sys
    import numpy as np
    import fmap_vpr.ros.recognition_node, fmap_vpr.ros.calibration_node  # what a node loads
    from fmap_vpr import lazy_torch
    from fmap_vpr.extractor import FeatureExtractor
    from fmap_vpr.images import read_image
    from fmap_vpr.threads import limit_threads
    report = {'after_imports': 'torch' in sys.modules}
    extractor = FeatureExtractor(sys.argv[1], runtime='openvino', num_threads=1)
    frame = read_image(sys.argv[2])
    before = extractor.describe_one(frame)
    report['after_describe'] = 'torch' in sys.modules
    report['loaded_before'] = lazy_torch.is_loaded()
    lazy_torch.load_in_background(then=lambda: limit_threads(1)).join(300)
    report['loaded_after'] = lazy_torch.is_loaded()
    report['torch_threads'] = sys.modules['torch'].get_num_threads()
    after = extractor.describe_one(frame)
    np.save(sys.argv[3], np.stack([before, after]))
    print(json.dumps(report))
''')


@pytest.mark.slow
def test_a_cached_openvino_extractor_needs_no_torch_and_gives_the_same(shared_datasets,
                                                                       tmp_path):
    frame_path = sorted((shared_datasets / 'gardens_point' / 'night_right').glob('*.jpg'))[5]
    frame = read_image(frame_path)
    warm = FeatureExtractor(DEFAULT_BACKBONE, runtime='openvino', num_threads=1)  # caches
    expected = warm.describe_one(frame)
    reference = FeatureExtractor(DEFAULT_BACKBONE, runtime='torch').describe_one(frame)
    out = tmp_path / 'pooled.npy'
    run = subprocess.run([sys.executable, '-c', CHILD, DEFAULT_BACKBONE, str(frame_path),
                          str(out)], capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    report = json.loads(run.stdout.strip().splitlines()[-1])
    assert report == {'after_imports': False, 'after_describe': False,
                      'loaded_before': False, 'loaded_after': True, 'torch_threads': 1}
    before, after = np.load(out)
    # numpy resize (before torch) and torch's kernel (after) feed the same bytes: the same
    # descriptors, and those of this process's extractor on the same cached model
    np.testing.assert_array_equal(before, after)
    np.testing.assert_array_equal(before, expected)
    np.testing.assert_allclose(before, reference, rtol=1e-4,
                               atol=1e-4 * float(np.abs(reference).max()))


def test_loading_when_torch_is_there_calls_back_at_once():
    called = []
    assert lazy_torch.is_loaded()  # this process imported torch
    assert lazy_torch.load_in_background(then=lambda: called.append(True)) is None
    assert called == [True]


@pytest.mark.slow
def test_the_network_is_loaded_when_first_needed(shared_datasets):
    """From the cache the extractor holds no torch network; asking for one loads it."""
    FeatureExtractor(DEFAULT_BACKBONE, runtime='openvino', num_threads=1)  # the cache is warm
    extractor = FeatureExtractor(DEFAULT_BACKBONE, runtime='openvino', num_threads=1)
    assert extractor._model is None
    img = read_image(sorted((shared_datasets / 'gardens_point' / 'day_left').glob('*.jpg'))[0])
    acts = extractor.activations([img])
    assert extractor._model is not None
    assert tuple(acts.shape[:2]) == (1, extractor.num_maps)
    torch_side = FeatureExtractor(DEFAULT_BACKBONE, runtime='torch')
    np.testing.assert_allclose(extractor.describe_layers([img], [extractor.layer])[
        extractor.layer], torch_side.describe([img]), rtol=1e-5, atol=1e-5)


BROKEN = textwrap.dedent('''
    import sys
    import numpy as np
    sys.modules['torch'] = None  # `import torch` now raises ImportError: a broken install
    from fmap_vpr import lazy_torch
    from fmap_vpr.images import resize_image
    called = []
    lazy_torch.load_in_background(then=lambda: called.append(True)).join(60)
    out = resize_image(np.full((90, 120, 3), 77, np.uint8), 30, 40)
    print(called, type(lazy_torch.load_error).__name__, lazy_torch.is_loaded(),
          int(out.min()), int(out.max()))
''')


def test_a_failed_background_import_is_reported_and_the_resize_goes_on():
    run = subprocess.run([sys.executable, '-c', BROKEN], capture_output=True, text=True,
                         timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.split() == ['[True]', 'ModuleNotFoundError', 'False', '77', '77']
