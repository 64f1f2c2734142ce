"""``fmap-vpr layers`` and ``fmap-vpr convert-caffe``: the networks."""

from __future__ import annotations

import argparse

from fmap_vpr.backbones import layers_table, list_backbones
from fmap_vpr.errors import FmapVprError


def add_parsers(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``layers`` and ``convert-caffe``."""
    p = sub.add_parser('layers', help='list backbones and tap-able layers')
    p.add_argument('--backbone', default=None)
    p.set_defaults(func=run_layers)

    p = sub.add_parser('convert-caffe', help='convert a Caffe model to a torch file')
    p.add_argument('--prototxt', required=True)
    p.add_argument('--caffemodel', required=True)
    p.add_argument('--out', required=True)
    p.add_argument('--mean-file', default=None, help='mean .binaryproto of the model')
    p.add_argument('--mean-bgr', default=None, help='per-channel mean B,G,R')
    p.set_defaults(func=run_convert_caffe)


def run_layers(args: argparse.Namespace) -> int:
    """List the backbones and their tap-able layers."""
    rows = layers_table()
    if args.backbone:
        rows = [r for r in rows if r[0] == args.backbone]
        if not rows:
            raise FmapVprError(f'unknown backbone {args.backbone!r}; '
                               f'known: {", ".join(list_backbones())}')
    print(f'{"backbone":20s} {"layer":28s} {"maps":>5s}  aliases')
    for backbone, layer, aliases, channels in rows:
        print(f'{backbone:20s} {layer:28s} {channels:5d}  {", ".join(aliases)}')
    return 0


def run_convert_caffe(args: argparse.Namespace) -> int:
    """Convert a Caffe deploy.prototxt + .caffemodel into a torch state-dict file."""
    mean_bgr = None
    if args.mean_bgr:
        try:
            mean_bgr = [float(v) for v in args.mean_bgr.split(',')]
        except ValueError:
            raise FmapVprError('--mean-bgr must be B,G,R numbers, e.g. 104,117,123') from None
    from fmap_vpr.backbones import convert_caffe  # imports torch

    out = convert_caffe(args.prototxt, args.caffemodel, args.out, mean_file=args.mean_file,
                        mean_bgr=mean_bgr)
    print(f'wrote {out}')
    return 0
