"""``fmap-vpr record OUT [TOPIC ...]`` and ``fmap-vpr reindex BAG``: recording bags."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions

from fmap_vpr.bags.recording import CHUNK_PERIOD_S, RecordingWriter, recover_recording
from fmap_vpr.errors import FmapVprError
from fmap_vpr.ros.dds import apply_shm_profile
from fmap_vpr.ros.recorder import TopicRecorder
from fmap_vpr.ros.startup import SIGNAL_POLL_S, StopRequest

#: After a stop: keep taking messages while they still arrive, this often and this long at most.
DRAIN_POLL_S = 0.1
DRAIN_MAX_S = 2.0


def add_parsers(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``record`` and ``reindex``."""
    p = subparsers.add_parser(
        'record', help='record topics into an MCAP bag (like ros2 bag record)',
        description='Record topics into an MCAP rosbag2 bag until Ctrl-C (or --duration). '
                    'Each topic is subscribed with a QoS matching its publishers; a chunk is '
                    'written and synced every --chunk-period seconds, so a killed recorder '
                    'loses at most that much (`fmap-vpr reindex OUT` recovers the rest).')
    p.add_argument('out', type=Path, help='bag folder to create')
    p.add_argument('topics', nargs='*', metavar='TOPIC', help='topics to record')
    p.add_argument('--all', action='store_true', help='record every advertised topic '
                   '(except /rosout and /parameter_events)')
    p.add_argument('--duration', type=float, default=None, metavar='SEC',
                   help='stop after SEC seconds (default: until Ctrl-C / SIGTERM)')
    p.add_argument('--chunk-period', type=float, default=CHUNK_PERIOD_S, metavar='SEC',
                   help=f'seconds between chunk flushes (default {CHUNK_PERIOD_S:g})')
    p.add_argument('--ros-args', dest='ros_args', nargs=argparse.REMAINDER, default=[],
                   help='arguments for rclpy (remaps, use_sim_time, ...)')
    p.set_defaults(func=run_record)

    p = subparsers.add_parser('reindex', help='recover a recording that was cut short',
                              description='Rewrite an MCAP recording whose recorder was '
                                          'killed (no summary, no metadata.yaml) as a valid '
                                          'bag, keeping every complete chunk.')
    p.add_argument('bag', type=Path, help='the recording\'s folder')
    p.set_defaults(func=run_reindex)


def run_record(args: argparse.Namespace) -> int:
    """Record until a signal or the duration; the bag is complete on a clean stop."""
    if bool(args.topics) == bool(args.all):
        raise FmapVprError('give the topics to record, or --all')
    apply_shm_profile()
    writer = RecordingWriter(args.out, chunk_period=args.chunk_period)
    context = Context()
    rclpy.init(args=['fmap_vpr_recorder', *(['--ros-args', *args.ros_args]
                                            if args.ros_args else [])],
               context=context, signal_handler_options=SignalHandlerOptions.NO)
    stop = StopRequest()
    stop.flag_on_signals()
    node = recorder = None
    missing: list[str] = []
    executor = SingleThreadedExecutor(context=context)
    t0 = time.monotonic()
    try:
        node = rclpy.create_node('fmap_vpr_recorder', context=context)
        executor.add_node(node)
        recorder = TopicRecorder(node, writer, None if args.all else args.topics,
                                 log=lambda text: print(text, file=sys.stderr))
        print(f'recording into {args.out} (Ctrl-C to stop)', file=sys.stderr)
        while not stop.requested and context.ok():
            if args.duration is not None and time.monotonic() - t0 >= args.duration:
                break
            executor.spin_once(timeout_sec=SIGNAL_POLL_S)
        # What already arrived when the stop came is taken too: spin while messages keep
        # coming in, for a bounded time (a signal lands between messages of a stream).
        deadline, before = time.monotonic() + DRAIN_MAX_S, -1
        while writer.stats.messages != before and time.monotonic() < deadline:
            before = writer.stats.messages
            executor.spin_once(timeout_sec=DRAIN_POLL_S)
    finally:
        stop.restore()
        if recorder is not None:
            missing = recorder.missing
            recorder.close()
        writer.close()
        executor.shutdown()
        if node is not None:
            node.destroy_node()
        context.try_shutdown()
    counts = ', '.join(f'{t} {n}' for t, n in sorted(writer.stats.counts.items())) or 'none'
    print(f'wrote {args.out}: {writer.stats.messages} messages in '
          f'{time.monotonic() - t0:.1f} s ({counts})', file=sys.stderr)
    if missing:
        print(f'never advertised: {", ".join(missing)}', file=sys.stderr)
    return 0


def run_reindex(args: argparse.Namespace) -> int:
    """Recover an interrupted recording in place."""
    summary = recover_recording(args.bag)
    counts = ', '.join(f'{t} {n}' for t, n in sorted(summary['counts'].items()))
    print(f'recovered {summary["bag"]}: {summary["messages"]} messages ({counts})'
          + (f'; the cut: {summary["stopped"]}' if summary['stopped'] else ''))
    return 0
