"""``fmap-vpr convert <kind> SRC OUT`` and ``fmap-vpr play BAG`` subcommands."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import rclpy
from rclpy.context import Context

from fmap_vpr.bags.convert import ConvertOptions, convert, parse_crop, parse_resize
from fmap_vpr.bags.reader import bag_info
from fmap_vpr.bags.sources import (
    Selection,
    Source,
    demo_source,
    folder_source,
    gardens_point_source,
    nordland_source,
)
from fmap_vpr.bags.sources.robotcar import CAMERAS, robotcar_source
from fmap_vpr.bags.sources.stlucia import st_lucia_source
from fmap_vpr.cli.common import argtype
from fmap_vpr.errors import FmapVprError
from fmap_vpr.geo import parse_latlon
from fmap_vpr.ros.dds import apply_shm_profile
from fmap_vpr.ros.player import BagPlayer
from fmap_vpr.synthetic import CONDITIONS

KINDS = {
    'nordland': 'Nordland railway: a season folder of images-NNNNN.png (frame-aligned)',
    'st-lucia': 'St Lucia Multiple Times of Day: webcam_video.avi (or frames) + fGPS.txt',
    'oxford-robotcar': 'Oxford RobotCar log folder: stereo|mono Bayer PNGs, *.timestamps, '
                       'gps/gps.csv, gps/ins.csv',
    'gardens-point': 'Gardens Point Walking: ImageNNN.jpg in day_left|day_right|night_right',
    'folder': 'any image folder (natural sort), optional CSV of timestamp and lat,lon or x,y',
    'demo': 'the embedded demo route, rendered (SRC: reference or query traverse)',
}


def add_parsers(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``convert`` and ``play``."""
    _add_convert(subparsers)
    _add_play(subparsers)


def _common_convert_options() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument('src', type=Path, help='dataset folder (layout: see docs/datasets.md)')
    p.add_argument('out', type=Path, help='bag folder to create')
    g = p.add_argument_group('bag')
    g.add_argument('--storage', choices=('mcap', 'sqlite3'), default='mcap',
                   help='rosbag2 storage plugin (default mcap)')
    g.add_argument('--image-format', choices=('raw', 'jpeg', 'png'), default='raw',
                   help='raw: sensor_msgs/Image rgb8 on /camera/image_raw; jpeg|png: '
                        'CompressedImage on /camera/image_raw/compressed (default raw)')
    g.add_argument('--jpeg-quality', type=int, default=90, help='JPEG quality (default 90)')
    g.add_argument('--image-topic', help='override the image topic name')
    g.add_argument('--compress', action='store_true',
                   help='zstd-compress MCAP chunks (sqlite3: each message)')
    g.add_argument('--overwrite', action='store_true', help='replace OUT if it exists')
    g.add_argument('--no-progress', action='store_true', help='no progress bar')
    g.add_argument('--on-bad-image', choices=('fail', 'skip'), default='fail',
                   help='an image file that cannot be read: fail (default; no bag is '
                        'written) or skip it with a warning (its pose and fix too)')
    s = p.add_argument_group('frames')
    s.add_argument('--start', type=int, default=0,
                   help='first frame index of the full sequence (default 0)')
    s.add_argument('--end', type=int, help='stop before this frame index')
    s.add_argument('--skip', type=int, default=1, help='keep every N-th frame (default 1)')
    s.add_argument('--crop', type=argtype(parse_crop), metavar='X,Y,W,H',
                   help='crop the source image (pixels) before resizing')
    s.add_argument('--resize', type=argtype(parse_resize), metavar='WxH',
                   help='resize to W x H pixels')
    return p


def _add_convert(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    conv = subparsers.add_parser('convert', help='convert a dataset to a rosbag2 bag',
                                 description='Convert a VPR dataset in its published on-disk '
                                             'layout to a rosbag2 bag (MCAP or sqlite3).')
    kinds = conv.add_subparsers(dest='kind', metavar='KIND', required=True)
    common = _common_convert_options()
    for kind, text in KINDS.items():
        k = kinds.add_parser(kind, parents=[common], help=text, description=text)
        if kind in ('nordland', 'gardens-point'):
            k.add_argument('--sequence', help='sub-folder of SRC to convert (e.g. summer, '
                                              'winter, day_right, night_right)')
        if kind in ('nordland', 'gardens-point', 'folder', 'st-lucia', 'demo'):
            default = {'nordland': 10.0, 'gardens-point': 1.0, 'folder': 10.0,
                       'demo': 10.0}.get(kind)
            k.add_argument('--fps', type=float, default=default,
                           help='frame rate of the synthetic stamps' +
                                (f' (default {default:g} Hz)' if default else
                                 ' (default: the video\'s, or 15 Hz for --frames)'))
        if kind in ('folder', 'st-lucia', 'oxford-robotcar'):
            k.add_argument('--origin', type=argtype(parse_latlon), metavar='LAT,LON',
                           help='local metric origin shared by traverses (see docs)')
        if kind == 'folder':
            k.add_argument('--csv', type=Path, help='CSV with a header: [filename,]'
                           '[timestamp,](lat,lon[,alt] | x,y[,z])')
            k.add_argument('--pattern', help='regular expression the image names must match')
        if kind == 'st-lucia':
            k.add_argument('--video', default='webcam_video.avi',
                           help='video file in SRC (default webcam_video.avi)')
            k.add_argument('--frames', type=Path,
                           help='folder of extracted frames instead of the video')
            k.add_argument('--gps-file', default='fGPS.txt', help='GPS file (default fGPS.txt)')
            k.add_argument('--lat-sign', choices=('auto', 'keep', 'negate'), default='auto',
                           help='auto: negate latitudes if all are positive (default)')
            k.add_argument('--gps-rate', type=float, default=0.0, metavar='HZ',
                           help='write /gps/fix as a receiver stream of HZ fixes/s (a fix '
                                'every fps/HZ frames, independent of --skip); default 0: a '
                                'fix with every frame, as fGPS.txt')
        if kind == 'oxford-robotcar':
            k.add_argument('--camera', choices=CAMERAS, default='centre',
                           help='camera (default centre = stereo/centre)')
            k.add_argument('--origin-utm', type=_parse_pair, metavar='EASTING,NORTHING',
                           help='UTM origin of the local map frame (default 620000,5735000)')
        if kind == 'demo':
            k.add_argument('--condition', default='night', choices=CONDITIONS,
                           help='condition of the query traverse (default night)')
            k.add_argument('--num-places', type=int, default=200, help='places (default 200)')
            k.add_argument('--seed', type=int, default=0, help='route seed (default 0)')
            k.add_argument('--render-size', type=argtype(parse_resize), metavar='WxH',
                           help='render W x H images (default 320x240)')
        k.set_defaults(func=run_convert)


def _parse_pair(text: str) -> tuple[float, float]:
    try:
        a, b = (float(v) for v in text.split(','))
    except ValueError:
        raise argparse.ArgumentTypeError(f'expected two numbers A,B, got {text!r}') from None
    return a, b


def parse_remap(text: str) -> tuple[str, str]:
    """Parse ``FROM:=TO`` (ROS remapping syntax) for ``fmap-vpr play --remap``."""
    source, sep, target = text.partition(':=')
    if not sep or not source or not target:
        raise FmapVprError(f'--remap expects FROM:=TO, got {text!r}')
    return source, target


def make_source(args: argparse.Namespace) -> Source:
    """Open the dataset named by parsed ``convert`` arguments."""
    kind, src = args.kind, args.src
    if kind == 'nordland':
        return nordland_source(src, args.sequence, args.fps)
    if kind == 'gardens-point':
        return gardens_point_source(src, args.sequence, args.fps)
    if kind == 'folder':
        return folder_source(src, args.csv, args.fps, args.origin, args.pattern)
    if kind == 'st-lucia':
        return st_lucia_source(src, video=args.video, frames=args.frames, gps=args.gps_file,
                               fps=args.fps, origin=args.origin, lat_sign=args.lat_sign,
                               gps_rate=args.gps_rate)
    if kind == 'oxford-robotcar':
        return robotcar_source(src, args.camera, args.origin, args.origin_utm)
    if kind == 'demo':
        size = None if args.render_size is None else args.render_size[::-1]
        return demo_source(str(src), args.condition, args.num_places, args.seed, args.fps,
                           size)
    raise FmapVprError(f'unknown dataset kind {kind!r}')


def run_convert(args: argparse.Namespace) -> int:
    """Run ``fmap-vpr convert``."""
    source = make_source(args)
    opts = ConvertOptions(
        storage=args.storage, image_format=args.image_format, jpeg_quality=args.jpeg_quality,
        image_topic=args.image_topic, selection=Selection(args.start, args.end, args.skip),
        crop=args.crop, resize=args.resize, compress=args.compress, overwrite=args.overwrite,
        progress=not args.no_progress, on_bad_image=args.on_bad_image)
    stats = convert(source, args.out, opts)
    for index, reason in stats.skipped:
        print(f'warning: skipped frame {index}: {reason}', file=sys.stderr)
    print(f'wrote {stats.path}: {stats.frames} frames, {stats.gps} GPS fixes, {stats.poses} '
          f'poses, {stats.bytes / 1e6:.1f} MB in {stats.seconds:.1f} s '
          f'({stats.fps:.1f} frames/s)')
    return 0


def _add_play(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    play = subparsers.add_parser('play', help='publish a bag with its recorded timing',
                                 description='Play a rosbag2 bag (MCAP or sqlite3) into ROS 2.')
    play.add_argument('bag', type=Path, help='bag folder, .mcap or .db3')
    play.add_argument('--rate', type=float, default=1.0,
                      help='speed factor; 0 = as fast as possible (default 1)')
    play.add_argument('--max-speed', action='store_true', help='same as --rate 0')
    play.add_argument('--start', type=float, default=0.0, help='start offset into the bag (s)')
    play.add_argument('--duration', type=float, help='seconds of bag time to play')
    play.add_argument('--loop', action='store_true', help='replay until interrupted')
    play.add_argument('--topics', nargs='+', metavar='TOPIC', help='only these topics')
    play.add_argument('--remap', action='append', default=[], metavar='FROM:=TO',
                      type=argtype(parse_remap),
                      help='publish bag topic FROM as TO (repeatable)')
    play.add_argument('--clock', action='store_true', help='publish /clock with the bag time')
    play.add_argument('--wait-for-subscribers', type=float, default=0.0, metavar='SEC',
                      help='wait up to SEC seconds for a subscriber on every topic')
    play.add_argument('--min-subscribers', type=int, default=1, metavar='N',
                      help='with --wait-for-subscribers: wait for N subscribers per topic '
                           '(default 1; e.g. 2 for two nodes on one camera topic)')
    play.add_argument('--qos-reliability', choices=('reliable', 'best_effort'),
                      help='override the publishers\' reliability')
    play.add_argument('--qos-depth', type=int, default=10, help='history depth (default 10)')
    play.add_argument('--info', action='store_true', help='print the bag summary and exit')
    play.set_defaults(func=run_play)


def run_play(args: argparse.Namespace) -> int:
    """Run ``fmap-vpr play``."""
    info = bag_info(args.bag)
    if args.info:
        print(json.dumps(info, indent=2))
        return 0
    apply_shm_profile()
    context = Context()
    rclpy.init(context=context)
    node = rclpy.create_node('fmap_vpr_player', context=context)
    try:
        player = BagPlayer(args.bag, node, rate=0.0 if args.max_speed else args.rate,
                           start=args.start, duration=args.duration, loop=args.loop,
                           topics=args.topics, clock=args.clock,
                           wait_for_subscribers=args.wait_for_subscribers,
                           min_subscribers=args.min_subscribers,
                           qos_depth=args.qos_depth, reliability=args.qos_reliability,
                           remap=dict(args.remap))
        print(f'playing {args.bag}: {info["message_count"]} messages, '
              f'{info["duration"]:.1f} s, topics {", ".join(sorted(player.publishers))}',
              file=sys.stderr)
        t0 = time.monotonic()
        try:
            sent = player.play()
        except KeyboardInterrupt:
            player.stop()
            sent = player.published
        print(f'published {sent} messages in {time.monotonic() - t0:.1f} s', file=sys.stderr)
    finally:
        node.destroy_node()
        context.try_shutdown()
    return 0
