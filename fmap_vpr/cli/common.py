"""Arguments and helpers several ``fmap-vpr`` command groups share."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from fmap_vpr.backbones import DEFAULT_BACKBONE
from fmap_vpr.calibration import STOP_RULES, VOTE_RULES
from fmap_vpr.describe import describe_paths
from fmap_vpr.errors import FmapVprError
from fmap_vpr.extractor import FeatureExtractor
from fmap_vpr.images import list_images
from fmap_vpr.methods import MethodSettings
from fmap_vpr.pooling import REFERENCE_POOLING, Pooling
from fmap_vpr.runtime import RUNTIMES


def argtype(parse: Callable[[str], object]) -> Callable[[str], object]:
    """Adapt a parser raising FmapVprError to an argparse ``type`` (usage error, exit 2)."""
    def wrapped(text: str) -> object:
        try:
            return parse(text)
        except FmapVprError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
    wrapped.__name__ = parse.__name__
    return wrapped


def parse_crop_rows(text: str) -> tuple[int, int]:
    """Parse ``TOP,BOTTOM`` pixels cropped before resizing (``--crop 20,60``)."""
    try:
        top, bottom = (int(v) for v in text.split(','))
    except ValueError:
        raise FmapVprError('crop must be TOP,BOTTOM pixels, e.g. 20,60') from None
    if top < 0 or bottom < 0:
        raise FmapVprError('crop values must be >= 0')
    return top, bottom


def add_backbone_args(p: argparse.ArgumentParser) -> None:
    """Options of the feature extractor (backbone, layer, weights, crop, batching)."""
    p.add_argument('--backbone', default=DEFAULT_BACKBONE, help='backbone name (see layers)')
    p.add_argument('--layer', default=None, help='layer name or alias (default: backbone\'s)')
    p.add_argument('--weights', default=None, help='weights file for user-supplied networks')
    p.add_argument('--crop', type=argtype(parse_crop_rows), default=(0, 0),
                   metavar='TOP,BOTTOM',
                   help='pixels cropped from the top and bottom before resizing')
    p.add_argument('--batch-size', type=int, default=16)
    p.add_argument('--threads', type=int, default=None,
                   help='CPU threads of the network (default: all cores)')
    p.add_argument('--runtime', choices=RUNTIMES, default='auto',
                   help='where the network runs: auto = OpenVINO on CPU when installed, '
                        'else torch (the reference)')
    p.add_argument('--non-overlapping', action='store_true',
                   help='non-overlapping pooling quadrants (reference: overlapping)')
    p.add_argument('--pooling', default=None, type=argtype(Pooling.parse), metavar='NAME',
                   help=f'values per map: {REFERENCE_POOLING} (the paper, the default: the '
                        'map and its 4 quadrants, max), or a grid pyramid max:G1,G2,... / '
                        'gemP:G1,G2,... (e.g. gem3:1,2,3,4 = 1+4+9+16 regions, GeM p=3); '
                        'calibrate: the database\'s')
    p.add_argument('--cache', default=None, metavar='DIR',
                   help='cache descriptors of image folders in DIR')
    p.add_argument('--quiet', action='store_true', help='no progress bars')


def add_calibration_args(p: argparse.ArgumentParser) -> None:
    """Options of the calibration (cut-off, stop and vote rules, negatives)."""
    p.add_argument('--delta', type=float, default=0.1,
                   help='stop threshold of the greedy elimination (paper: 0.1, absolute)')
    p.add_argument('--scale-free', action='store_true',
                   help='relative delta: DELTA times the mean per-map share of the '
                        'reference-negative distance (scale-free rule)')
    p.add_argument('--stop-rule', choices=STOP_RULES, default='reference')
    p.add_argument('--vote-rule', choices=VOTE_RULES, default='max_remaining')
    p.add_argument('--vote-fraction', type=float, default=0.66)
    p.add_argument('--num-negatives', type=int, default=1)
    p.add_argument('--exclusion', type=int, default=None,
                   help='negatives lie more than this many references from the true one '
                        '(default: the window)')
    p.add_argument('--seed', type=int, default=0)


def calibration_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    """Return the calibration options as :class:`fmap_vpr.methods.MethodSettings` fields."""
    return {'seed': args.seed, 'delta': args.delta,
            'delta_mode': 'relative' if args.scale_free else 'absolute',
            'num_negatives': args.num_negatives, 'stop_rule': args.stop_rule,
            'vote_rule': args.vote_rule, 'vote_fraction': args.vote_fraction}


def method_settings(args: argparse.Namespace, method: str = 'paper',
                    **settings: Any) -> MethodSettings:
    """Return the settings of ``method`` from the calibration options (and ``settings``)."""
    return MethodSettings(method, **{**calibration_kwargs(args), **settings})


def make_extractor(args: argparse.Namespace, layer: str | None = None,
                   zeroed: tuple[str, list[int]] | None = None) -> FeatureExtractor:
    """Build the extractor the backbone options describe (``layer``: instead of --layer).

    ``zeroed`` = ``(filter layer, maps)`` zeroes those maps (Filter Early, Match Late).
    """
    if args.threads:
        import torch  # on demand: play, record and --help start without it

        torch.set_num_threads(args.threads)
    return FeatureExtractor(args.backbone, layer or args.layer, weights=args.weights,
                            crop=args.crop, batch_size=args.batch_size,
                            overlap=not args.non_overlapping, runtime=args.runtime,
                            num_threads=args.threads, zeroed=zeroed, pooling=args.pooling,
                            local_layer=getattr(args, 'local', None) or None)


def describe_folder(extractor: FeatureExtractor, folder: str | Path,
                    args: argparse.Namespace, desc: str) -> tuple[list[Path], np.ndarray]:
    """Return the image paths of ``folder`` and their pooled descriptors."""
    paths = list_images(folder)
    return paths, describe_paths(extractor, paths, desc=desc, progress=not args.quiet,
                                 cache_dir=args.cache)
