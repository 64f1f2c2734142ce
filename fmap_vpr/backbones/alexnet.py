"""torchvision's AlexNet ("one weird trick" variant, 64/192/384/256/256 maps, no LRN).

NOTE: this is NOT the paper's AlexNet. The paper (and its MATLAB reference) used BVLC
Caffe AlexNet (96/256/384/384/256 maps, grouped convolutions, LRN): use the
``bvlc_alexnet`` backbone with a converted Caffe model for that.

Weights: torchvision's ``alexnet-owt-7be5be79.pth``; it is not shipped, pass
``weights=PATH`` or put it in ``$FMAP_VPR_WEIGHTS_DIR``. A checkpoint without the
``classifier.*`` keys is accepted for feature extraction (no ``classify`` then).
"""

from __future__ import annotations

from fmap_vpr.backbones.spec import IMAGENET_NORM, BackboneSpec, Deferred, WeightsLocation

WEIGHTS_FILE = 'alexnet-owt-7be5be79.pth'
WEIGHTS_URL = 'https://download.pytorch.org/models/alexnet-owt-7be5be79.pth'

CONVS = [(3, 64, 11, 4, 2), (64, 192, 5, 1, 2), (192, 384, 3, 1, 1), (384, 256, 3, 1, 1),
          (256, 256, 3, 1, 1)]
# index in ``features`` of each conv; its ReLU follows at index + 1.
CONV_INDEX = [0, 3, 6, 8, 10]


def _layers() -> dict[str, int]:
    layers = {}
    for idx, (_, cout, _, _, _) in zip(CONV_INDEX, CONVS):
        layers[f'features.{idx}'] = cout
        layers[f'features.{idx + 1}'] = cout
    return layers


SPEC = BackboneSpec(
    name='alexnet',
    input_size=(224, 224),
    layers=_layers(),
    aliases={**{f'conv{i + 1}': f'features.{idx}' for i, idx in enumerate(CONV_INDEX)},
             **{f'relu{i + 1}': f'features.{idx + 1}' for i, idx in enumerate(CONV_INDEX)}},
    default_layer='features.3',
    normalisation=IMAGENET_NORM,
    weights=f'torchvision {WEIGHTS_FILE} (user file: weights=PATH or $FMAP_VPR_WEIGHTS_DIR; '
            f'from {WEIGHTS_URL})',
    family='torchvision',
    notes='NOT the paper\'s AlexNet (see bvlc_alexnet). convN = conv output before its '
          'ReLU, reluN = after it. Default features.3 = conv2 before ReLU, as the reference.',
    factory=Deferred('fmap_vpr.backbones.nets.alexnet', 'AlexNet'),
    weights_location=WeightsLocation(
        WEIGHTS_FILE, f'download it (on a machine with internet) from {WEIGHTS_URL}'),
    head_prefix='classifier.',
)
SPECS = (SPEC,)
