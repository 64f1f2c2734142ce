"""Converting a Caffe model (prototxt + caffemodel) to one torch file, and loading it back.

The converted file holds the state dict, the prototxt text (to rebuild the network) and
the per-channel BGR mean, so it is self-contained: ``fmap-vpr convert-caffe`` writes it,
the Caffe backbones (:mod:`fmap_vpr.backbones.caffe_nets`) load it.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import torch

from fmap_vpr.backbones.caffe.net import CaffeNet
from fmap_vpr.backbones.caffe.prototxt import get_field, parse_prototxt
from fmap_vpr.backbones.caffe.wire import read_caffemodel, read_mean_binaryproto
from fmap_vpr.backbones.weights import load_checked, read_torch_file, sha256_prefix
from fmap_vpr.errors import FmapVprError, WeightsError
from fmap_vpr.fileio import atomic_path

CONVERTED_FORMAT = 'fmap_vpr.caffe'
CONVERTED_VERSION = 1


def _transform_mean(prototxt: str) -> tuple[float, ...] | None:
    net = parse_prototxt(prototxt)
    for msg in net.get('layer', []) + net.get('layers', []):
        tp = get_field(msg, 'transform_param', {}) or {}
        if tp.get('mean_value'):
            values = [float(v) for v in tp['mean_value']]
            return tuple(values * 3) if len(values) == 1 else tuple(values)
    return None


def convert_caffe(prototxt: str | os.PathLike[str], caffemodel: str | os.PathLike[str],
                  out: str | os.PathLike[str], mean_file: str | os.PathLike[str] | None = None,
                  mean_bgr: Sequence[float] | None = None) -> Path:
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
    data = {'format': CONVERTED_FORMAT, 'version': CONVERTED_VERSION, 'prototxt': text,
            'state_dict': net.state_dict(),
            'mean_bgr': None if mean_bgr is None else [float(v) for v in mean_bgr],
            'source': {'prototxt': prototxt.name, 'caffemodel': caffemodel.name,
                       'caffemodel_sha256': sha256_prefix(caffemodel, 64)}}
    with atomic_path(out, suffix='.pt') as tmp:
        torch.save(data, tmp)
    return out


def load_converted(path: str | os.PathLike[str], backbone: str = 'caffe') -> CaffeNet:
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
