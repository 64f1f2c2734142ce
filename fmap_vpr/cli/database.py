"""``fmap-vpr build-db``: a reference database from an image folder or a bag."""

from __future__ import annotations

import argparse
import contextlib
import functools
import time
from typing import Any

import numpy as np

from fmap_vpr.backbones import DEFAULT_BACKBONE, get_spec
from fmap_vpr.bags.describe import describe_bag
from fmap_vpr.bags.messages import IMAGE_TYPES
from fmap_vpr.bags.reader import bag_info
from fmap_vpr.cli.common import add_backbone_args, make_extractor
from fmap_vpr.database import (
    DESCRIPTOR_DTYPES,
    ReferenceDatabase,
    append_session,
    fits_float16,
    stored_descriptor_dtype,
)
from fmap_vpr.describe import database_from_images
from fmap_vpr.errors import FmapVprError
from fmap_vpr.images import list_images
from fmap_vpr.mapping import map_local_layer
from fmap_vpr.mask import FeatureMask
from fmap_vpr.pooling import Pooling
from fmap_vpr.positions import MAX_POSITION_GAP_S
from fmap_vpr.rerank import DEFAULT_LOCAL_LAYER
from fmap_vpr.rig import declare_offsets


def add_parsers(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``build-db``."""
    p = sub.add_parser('build-db', help='build a reference database')
    p.add_argument('--images', default=None, help='reference image folder')
    p.add_argument('--positions', default=None, help='CSV of positions for --images')
    p.add_argument('--bag', default=None, help='reference rosbag2 (folder or .mcap)')
    p.add_argument('--topic', default=None, help='image topic in the bag')
    p.add_argument('--position-topic', default=None,
                   help='pose (PoseStamped, PoseWithCovarianceStamped, Odometry) or GPS '
                        '(NavSatFix) topic in the bag; default /ground_truth/pose, else a '
                        'pose topic, else /gps/fix')
    p.add_argument('--max-position-gap', type=float, default=MAX_POSITION_GAP_S, metavar='S',
                   help='interpolate an image\'s position only between samples at most S '
                        f'seconds apart (default {MAX_POSITION_GAP_S:g}); images without '
                        'one are left out')
    p.add_argument('--out', required=True, help='output database (.npz)')
    p.add_argument('--append', action='store_true',
                   help='add the bag as a new session (teach run) of the existing --out '
                        'database, its positions in that database\'s frame')
    p.add_argument('--session', default='', help='name of this session (teach run); '
                   'needed with --append')
    p.add_argument('--descriptor-dtype', choices=DESCRIPTOR_DTYPES, default=None,
                   help='how the descriptors are stored: float16 halves the file (values '
                        'rounded to about 3 decimal digits; the nodes map it as it is), for '
                        'large maps. Default float32; with --append the existing database\'s')
    add_backbone_args(p)
    p.add_argument('--layers', nargs='+', default=None, metavar='LAYER',
                   help='store several layers (names or aliases; the first is the '
                        'database\'s layer): lets `calibrate --auto` choose among them')
    p.add_argument('--feml-mask', default=None, metavar='MASK',
                   help='Filter Early, Match Late: describe with the maps this mask removes '
                        'zeroed, at its extraction layer (overrides --backbone/--layer)')
    p.add_argument('--local', default=BUILD_DB_LOCAL, metavar='LAYER|auto|none',
                   help='also store the references\' local descriptors of LAYER (name or '
                        f'alias; {DEFAULT_LOCAL_LAYER} for the default network), float16, '
                        'for re-ranking (43.9 KB per place; docs/results.md, "Re-ranking in '
                        f'the nodes"); auto = {DEFAULT_LOCAL_LAYER} for {DEFAULT_BACKBONE} '
                        'when the map is small enough for the exact search (a node re-ranks '
                        'only there), else none; default %(default)s')
    add_ray_args(p)
    p.set_defaults(func=run_build_db)


def add_ray_args(p: argparse.ArgumentParser) -> None:
    """Add ``--ray`` and ``--ray-workers`` (describe on a Ray cluster)."""
    p.add_argument('--antenna-offset', type=float, nargs=3, default=None,
                   metavar=('X', 'Y', 'Z'),
                   help='GNSS positions: the antenna in base_link (m); place_pose is then '
                        'base_link\'s pose, not the antenna\'s')
    p.add_argument('--camera-offset', type=float, nargs=3, default=None,
                   metavar=('X', 'Y', 'YAW'),
                   help='the reference camera in base_link (m, m, rad), recorded so that a '
                        'query robot whose camera sits elsewhere gets its base_link pose')
    p.add_argument('--ray', default=None, metavar='local|ADDRESS',
                   help='describe on Ray: local = a local cluster for this run, else the '
                        'address of a running one (HOST:6379); the database is the same as '
                        'without --ray')
    p.add_argument('--ray-workers', type=int, default=None, metavar='N',
                   help='Ray workers (default: one per CPU of the cluster), each with '
                        '--threads threads (default 1)')


def cluster_extractor(args: argparse.Namespace, zeroed: tuple[str, list[int]] | None = None,
                      layer: str | None = None) -> contextlib.AbstractContextManager[Any]:
    """Return a context giving the extractor of ``args``: plain, or on Ray with ``--ray``."""
    if not getattr(args, 'ray', None):
        return contextlib.nullcontext(make_extractor(args, layer, zeroed))
    from fmap_vpr.cluster import RayDescriber

    threads = args.threads or 1
    worker_args = argparse.Namespace(**{k: v for k, v in vars(args).items() if k != 'func'})
    worker_args.threads = threads
    return RayDescriber(functools.partial(make_extractor, worker_args, layer, zeroed),
                        args.ray, args.ray_workers, cpus_per_worker=threads, log=print)


#: build-db's ``--local`` default.
BUILD_DB_LOCAL = 'auto'


def _local_layer(args: argparse.Namespace, existing: ReferenceDatabase | None = None
                 ) -> str | None:
    """Return the local layer ``--local`` asks for (None: none), ``auto`` resolved.

    :func:`fmap_vpr.mapping.map_local_layer` with what build-db knows: the map appended to
    (``existing``), the options that make a database nodes do not re-rank with, and the
    number of images to describe (a map of the approximate index is not re-ranked). A
    line says why ``auto`` stores none.
    """
    without = ('--feml-mask (re-ranking works with plain masks)' if args.feml_mask else
               '--layers' if args.layers else '--ray' if getattr(args, 'ray', None) else '')

    def size() -> tuple[int, int]:
        if args.images is not None:
            count = len(list_images(args.images))
        else:
            topics = bag_info(args.bag)['topics'].values()
            count = max([t['count'] for t in topics if t['type'] in IMAGE_TYPES], default=0)
        spec = get_spec(args.backbone)
        return count, spec.layers[spec.resolve_layer(args.layer)] * Pooling.parse(
            args.pooling).values

    layer, why = map_local_layer(args.local, args.backbone, existing, without, size)
    if why:
        print(f'--local auto: {why}')
    return layer or None


def run_build_db(args: argparse.Namespace) -> int:
    """Describe reference images (a folder or a bag) and write a reference database."""
    if (args.images is None) == (args.bag is None):
        raise FmapVprError('give exactly one of --images DIR and --bag BAG')
    layers, zeroed = None, None
    if args.feml_mask:
        if args.layers:
            raise FmapVprError('--feml-mask and --layers are exclusive')
        mask = FeatureMask.load(args.feml_mask)
        zeroed = mask.zeroed_maps()
        args.backbone, args.layer = mask.backbone, mask.extraction_layer
        print(f'Filter Early, Match Late: {len(zeroed[1])} maps of {zeroed[0]} zeroed, '
              f'describing at {args.layer}')
    elif args.layers:
        args.layer = args.layers[0]
        spec = get_spec(args.backbone)
        layers = list(dict.fromkeys(spec.resolve_layer(layer) for layer in args.layers))
    existing = None
    if args.append:
        if args.bag is None or layers or zeroed:
            raise FmapVprError('--append adds a bag to a database of one layer (no --images, '
                               '--layers or --feml-mask)')
        existing = ReferenceDatabase.load(args.out)
        if args.descriptor_dtype is None:
            args.descriptor_dtype = stored_descriptor_dtype(args.out)
        args.backbone, args.layer = existing.backbone, existing.layer
        args.crop = tuple(existing.metadata.get('crop', (0, 0)))
    args.local = _local_layer(args, existing)  # appended: what the first session stores
    if args.local and (args.layers or args.feml_mask or getattr(args, 'ray', None)):
        raise FmapVprError('--local is for a database of one plain layer, described here '
                           '(not with --layers, --feml-mask or --ray)')
    with cluster_extractor(args, zeroed) as extractor:
        t0 = time.perf_counter()
        if args.images is not None:
            db = database_from_images(extractor, args.images, args.positions, layers,
                                      progress=not args.quiet, cache_dir=args.cache)
        else:
            db = describe_bag(extractor, args.bag, args.topic, args.position_topic,
                              progress=not args.quiet, max_position_gap=args.max_position_gap,
                              log=print, layers=layers,
                              into=existing.position_frame if existing is not None
                              and existing.has_positions else None)
        seconds = time.perf_counter() - t0
    described = len(db)
    db.rig = declare_offsets(db.rig, args.antenna_offset, args.camera_offset)
    if existing is not None:
        db = append_session(existing, db, args.session)
    elif args.session:
        db.sessions = np.full(len(db), args.session)
    dtype = args.descriptor_dtype or 'float32'
    if dtype == 'float16' and not fits_float16(db):  # keep the described images: float32
        print('warning: descriptor values beyond the float16 range: writing float32')
        dtype = 'float32'
    db.save(args.out, descriptor_dtype=dtype)
    where = db.position_frame.describe() if db.has_positions else 'no'
    print(f'wrote {args.out}: {len(db)} references x {db.num_maps} maps, {dtype} '
          f'({db.backbone} {", ".join(db.layers)}, positions: {where}, fingerprint '
          f'{db.fingerprint})')
    if db.local is not None:
        print(f'local descriptors: {db.local_layer} {"x".join(map(str, db.local.shape[1:]))} '
              f'float16, {db.local[0].nbytes / 1000:.1f} KB per place')
    if db.rig is not None:
        print(f'rig: {db.rig.describe()}' + (', yaws recorded' if db.yaws is not None
                                             else ', yaw = track heading'))
    if existing is not None:
        print('sessions: ' + ', '.join(f'{name} {int(np.sum(db.sessions == name))}'
                                        for name in db.session_names))
    on_ray = f', on Ray {args.ray}' if getattr(args, 'ray', None) else ''
    print(f'described {described} images in {seconds:.2f} s: {described / seconds:.1f} '
          'images/s '
          f'(runtime {extractor.runtime.name}, batch {extractor.batch_size}{on_ray})')
    return 0
