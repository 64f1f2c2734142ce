"""Describing the images of a rosbag2 bag: reference databases and query descriptors."""

from __future__ import annotations

import numpy as np

from fmap_vpr.errors import FmapVprError


def describe_bag(extractor, bag, image_topic=None, position_topic=None, progress=True):
    """Describe every image of ``bag`` (streamed, batch by batch).

    Returns ``(pooled (N, C, 5), stamps (N,), indices (N,), positions (N, 3) or None,
    frame_id)``; positions come from the bag's pose/GPS topic paired by stamp, and
    ``frame_id`` from the bag's recorded pose frame (``route`` for frame-aligned sets).
    """
    from tqdm import tqdm

    from fmap_vpr.bags.reader import bag_info, read_bag_frames

    info = bag_info(bag)
    frame_id = info.get('custom', {}).get('fmap_vpr.pose_frame', 'map')
    counts = [t['count'] for t in info['topics'].values()
              if t['type'] in ('sensor_msgs/msg/Image', 'sensor_msgs/msg/CompressedImage')]
    total = max(counts) if counts else None
    batch_size = getattr(extractor, 'batch_size', 16)
    pooled, stamps, indices, positions = [], [], [], []
    batch = []

    def flush():
        if batch:
            pooled.append(extractor.describe(batch))
            batch.clear()

    with tqdm(total=total, desc=f'describe {bag}', unit='img', disable=not progress,
              leave=False) as bar:
        for frame in read_bag_frames(bag, image_topic, position_topic):
            batch.append(frame.image)
            stamps.append(frame.stamp)
            indices.append(frame.index)
            positions.append(None if frame.position is None else frame.position)
            if len(batch) >= batch_size:
                flush()
            bar.update(1)
        flush()
    if not stamps:
        raise FmapVprError(f'bag {bag} holds no image')
    pos = None
    if all(p is not None for p in positions):
        pos = np.asarray(positions, dtype=np.float64)
    return (np.concatenate(pooled), np.asarray(stamps), np.asarray(indices), pos, frame_id)
