"""What ``~/match_image`` costs the recognition node per frame: watched and unwatched.

:class:`fmap_vpr.ros.match_image.MatchImagePublisher` as the node uses it after publishing
``place_match``, on real 960x540 Gardens Point frames (queries ``day_left``, references
read from a ``day_right`` folder database, source size recorded), timed in one run:

- ``unwatched``: nobody subscribes (the node's default): ``publish`` checks the
  subscription count and returns;
- ``watched: hand-over``: what the node's frame thread pays when watched (``publish``
  hands the frame to the drawing thread);
- ``watched: draw, same reference`` / ``new reference``: the drawing thread's work per
  picture (``draw``: scale, annotate, pack, publish to a subscriber in a second context),
  with the reference drawn last (kept scaled) or another one each frame (read from its
  JPEG at reduced scale). On 2 cores this CPU is taken from the node's other threads.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path

import numpy as np
import rclpy
from rclpy.executors import SingleThreadedExecutor
from sensor_msgs.msg import Image
from std_msgs.msg import Header

from benchmarks.extraction import DATASETS, FRAME_FOLDER, load_frames
from benchmarks.timing import time_interleaved
from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.images import list_images, read_image
from fmap_vpr.matching import PlaceMatch
from fmap_vpr.pipeline import PlaceRecognizer, Recognition
from fmap_vpr.ros.dds import apply_shm_profile
from fmap_vpr.ros.match_image import MatchImagePublisher
from fmap_vpr.ros.qos import OUTPUT_QOS

QUERY_FOLDER = DATASETS / 'gardens_point' / 'day_left'
MAPS = 672  # the default layer's map count: the width of the mask strip's source


def _recognizer(folder: Path) -> PlaceRecognizer:
    count = len(list_images(folder))
    rng = np.random.default_rng(0)
    height, width = read_image(list_images(folder)[0]).shape[:2]
    db = ReferenceDatabase(rng.random((count, MAPS, 5), dtype=np.float32),
                           {'backbone': 'bench', 'layer': 'bench',
                            'source': {'kind': 'images', 'path': str(folder)},
                            'source_image': {'size': [width, height], 'crop': [0, 0]}})
    return PlaceRecognizer(db, 5)


def bench_match_image(repeats: int = 60, domain_id: int = 0,
                      log: Callable[[str], object] = print) -> dict:
    """Return per-frame ms of the match picture (median/min/max) watched and unwatched."""
    apply_shm_profile()  # the picture (854x292 rgb8, 748 KB) is above the 512 KB UDP limit
    queries, _ = load_frames(8, QUERY_FOLDER)
    recognizer = _recognizer(FRAME_FOLDER)
    node_ctx, viewer_ctx = rclpy.Context(), rclpy.Context()
    for ctx in (node_ctx, viewer_ctx):
        rclpy.init(context=ctx, domain_id=domain_id)
    node = rclpy.create_node('bench_match_image', context=node_ctx)
    viewer = rclpy.create_node('bench_viewer', context=viewer_ctx)
    received = [0]
    executor = SingleThreadedExecutor(context=viewer_ctx)
    executor.add_node(viewer)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    pictures = MatchImagePublisher(node, recognizer.db, node.create_publisher)
    header = Header(frame_id='camera', stamp=node.get_clock().now().to_msg())
    state = {'frame': 0, 'ref': 0}

    def frame(new_reference: bool, draw: bool = True) -> bool:
        state['frame'] += 1
        if new_reference:
            state['ref'] = (state['ref'] + 37) % len(recognizer.db)
        result = Recognition([PlaceMatch(state['ref'], 0.9, 0.05, True)])
        how = pictures.draw if draw else pictures.publish
        return how(header, queries[state['frame'] % len(queries)], recognizer, result)

    try:
        unwatched = time_interleaved({'unwatched': lambda: frame(False, False)},
                                     repeats=repeats)
        sub = viewer.create_subscription(Image, '/bench_match_image/match_image',
                                         lambda msg: received.__setitem__(0, received[0] + 1),
                                         OUTPUT_QOS)
        for _ in range(200):
            if pictures.watched:
                break
            threading.Event().wait(0.05)
        watched = time_interleaved({'watched: draw, same reference': lambda: frame(False),
                                    'watched: draw, new reference': lambda: frame(True)},
                                   repeats=repeats)
        # after the draws: the pictures it hands over are drawn while it is timed
        watched.update(time_interleaved({'watched: hand-over': lambda: frame(False, False)},
                                        repeats=repeats))
        threading.Event().wait(0.5)
        viewer.destroy_subscription(sub)
    finally:
        pictures.stop()
        executor.shutdown()
        node.destroy_node()
        viewer.destroy_node()
        for ctx in (node_ctx, viewer_ctx):
            rclpy.try_shutdown(context=ctx)
    shape = None
    if pictures.drawn:
        q = queries[0]
        width = round(q.shape[1] * 240 / q.shape[0])
        shape = f'{2 * width}x{240 + 44 + 8} rgb8'
    rows = {**unwatched, **watched}
    log('match_image per frame: ' + '; '.join(f'{k} {v["median_ms"]:.2f} ms' for k, v in
                                              rows.items())
        + f'; picture {shape}, {received[0]} received by the viewer')
    return {'rows': rows, 'picture': shape, 'received': received[0], 'drawn': pictures.drawn,
            'query_size': f'{queries[0].shape[1]}x{queries[0].shape[0]}'}
