"""The ``fmap-vpr`` command line: one module per command group, all over the library API.

User mistakes (:class:`fmap_vpr.errors.FmapVprError`) print one line and exit 1.
"""

from __future__ import annotations

import argparse
import sys

from fmap_vpr.cli import bags, database, demo, evaluation, models, record, ros
from fmap_vpr.errors import FmapVprError

GROUPS = (evaluation, database, models, demo, bags, record, ros)


def build_parser() -> argparse.ArgumentParser:
    """Build the argument parser with every subcommand."""
    parser = argparse.ArgumentParser(
        prog='fmap-vpr', description='Visual place recognition with Feature Map Filtering.')
    sub = parser.add_subparsers(dest='command', required=True)
    for group in GROUPS:
        group.add_parsers(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``fmap-vpr``: user errors print one line and exit 1."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except FmapVprError as exc:
        print(f'fmap-vpr: error: {exc}', file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print('fmap-vpr: interrupted', file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0
