"""``fmap-vpr generate-demo``: the embedded two-condition route, rendered."""

from __future__ import annotations

import argparse

from fmap_vpr.synthetic import write_demo_dataset


def add_parsers(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``generate-demo``."""
    p = sub.add_parser('generate-demo', help='render the embedded demo route')
    p.add_argument('--out', required=True)
    p.add_argument('--num-places', type=int, default=200)
    p.add_argument('--condition', default='night', choices=('night', 'winter', 'day'))
    p.add_argument('--seed', type=int, default=0)
    p.set_defaults(func=run_generate_demo)


def run_generate_demo(args: argparse.Namespace) -> int:
    """Render the embedded two-condition demo route as image folders."""
    info = write_demo_dataset(args.out, num_places=args.num_places,
                              query_condition=args.condition, seed=args.seed)
    print(f'wrote demo dataset to {args.out}: {args.num_places} places, reference by day, '
          f'query at {args.condition} ({info.get("seconds", 0):.1f} s)')
    return 0
