"""ROS tools: ``fmap-vpr experiment``, ``fmap-vpr echo`` and ``fmap-vpr dds-profile``."""

from __future__ import annotations

import argparse
from typing import Any

import yaml

from fmap_vpr.errors import FmapVprError
from fmap_vpr.ros.dds import shm_profile_path
from fmap_vpr.ros.echo import echo_place_match
from fmap_vpr.ros.experiment import format_experiment, run_experiment


def add_parsers(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``experiment``, ``echo`` and ``dds-profile``."""
    p = subparsers.add_parser(
        'experiment', help='replay a query bag through the nodes and score the matches',
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ref = p.add_mutually_exclusive_group(required=True)
    ref.add_argument('--reference-bag', help='reference traverse (rosbag2)')
    ref.add_argument('--reference-db', help='reference database instead (e.g. made by '
                     'mapping_node)')
    p.add_argument('--query-bag', required=True, help='query traverse (rosbag2)')
    p.add_argument('--config', required=True, help='params file, e.g. config/nordland.yaml')
    p.add_argument('--out', default='out/experiment', help='output folder')
    p.add_argument('--processes', action='store_true',
                   help='run the nodes as separate processes (default: in this process)')
    p.add_argument('--tolerance', type=float, default=None,
                   help='ground-truth tolerance (metres, or frames for route-frame bags)')
    p.add_argument('--test-start', type=int, default=None,
                   help='first query frame scored (default: right after calibration)')
    p.add_argument('--test-stop', type=int, default=None, help='end of the scored section')
    p.add_argument('--set', action='append', default=[], metavar='NAME=VALUE',
                   help='override a node parameter of the config (YAML value), repeatable')
    p.set_defaults(func=run_experiment_command)

    p = subparsers.add_parser('echo', help='print decoded place_match messages (like '
                                           'ros2 topic echo)')
    p.add_argument('topic', nargs='?', default='place_match', help='place_match topic')
    p.add_argument('--ros-args', dest='ros_args', nargs=argparse.REMAINDER, default=[],
                   help='arguments for rclpy (remaps, ...)')
    p.set_defaults(func=lambda args: echo_place_match(
        args.topic, ['--ros-args', *args.ros_args] if args.ros_args else []))

    p = subparsers.add_parser('dds-profile', help='print the path of the shipped Fast DDS '
                                                  'profile (32 MB shared memory)')
    p.set_defaults(func=lambda args: print(shm_profile_path()) or 0)


def parse_sets(items: list[str]) -> dict[str, Any]:
    """Parse ``NAME=VALUE`` items (values as YAML scalars/lists)."""
    out = {}
    for item in items:
        name, sep, value = item.partition('=')
        if not sep or not name.strip():
            raise FmapVprError(f'--set expects NAME=VALUE, got {item!r}')
        try:
            out[name.strip()] = yaml.safe_load(value)
        except yaml.YAMLError:
            raise FmapVprError(f'--set {item!r}: value is not valid YAML') from None
    return out


def run_experiment_command(args: argparse.Namespace) -> int:
    """Run the replay experiment and print the comparison table."""
    report = run_experiment(args.reference_bag, args.query_bag, args.config, args.out,
                            processes=args.processes,
                            overrides={'tolerance': args.tolerance,
                                       'test_start': args.test_start,
                                       'test_stop': args.test_stop},
                            node_params=parse_sets(args.set), reference_db=args.reference_db)
    print(format_experiment(report))
    print(f'report: {args.out}/experiment.json, PR curves: {args.out}/experiment_pr.png')
    figures = report.get('figures', {})
    if figures:
        print(f'similarity matrices: {figures["similarity"]}, matches: {figures["matches"]}')
    return 0
