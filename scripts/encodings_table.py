"""Every camera encoding, end to end: a publisher process per encoding, one recognition node.

A reference database of Gardens Point ``day_right`` is built once (package default
network); a ``recognition_node`` process is started on it; then, for each encoding, a
separate publisher process (this script with ``--publish ENCODING``) sends the same
``night_right`` frames in that encoding (stamp = the frame's index) and this process
collects the node's ``place_match`` answers. The table says, per encoding, how many frames
were answered and how many got the best match the rgb8 frames got. An encoding the decoder
does not know (``nv24``) must be answered by nothing and a clear ERROR in the node's log.

    python scripts/encodings_table.py [--frames 20] [--out /tmp/fmap_vpr_encodings]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

FRAMES = range(0, 200, 10)
#: Encodings sent, rgb8 first (the answers the others are compared with).
ENCODINGS = ('rgb8', 'bgr8', 'mono8', 'rgb16', 'bgr16', 'rgba16', 'bgra16', 'mono16',
             'nv12', 'nv21', 'i420')
#: Bits of the 16-bit encodings' values (a 12-bit sensor's data in the low bits).
BITS = 12
UNKNOWN = 'nv24'
PERIOD_S = 0.4


def publish(encoding: str, folder: Path, indices: list[int]) -> int:
    """Publisher process: send ``folder``'s frames ``indices`` as ``encoding`` on ``image``."""
    import numpy as np
    import rclpy
    from sensor_msgs.msg import Image

    from fmap_vpr.images import read_image
    from fmap_vpr.ros.dds import apply_shm_profile
    from fmap_vpr.ros.images import rgb_to_image
    from fmap_vpr.ros.qos import SENSOR_QOS

    apply_shm_profile()
    rclpy.init()
    node = rclpy.create_node(f'publisher_{encoding}')
    pub = node.create_publisher(Image, 'image', SENSOR_QOS)
    deadline = time.monotonic() + 10.0
    while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)
    for index in indices:
        rgb = read_image(folder / f'Image{index:03d}.jpg')
        if encoding == UNKNOWN:  # an unknown format of the right size: refused
            msg = rgb_to_image(rgb)
            msg.encoding, msg.data = UNKNOWN, np.zeros(rgb.shape[0] * rgb.shape[1] * 3,
                                                       np.uint8).tobytes()
        else:
            msg = rgb_to_image(rgb, encoding=encoding, bit_depth=BITS)
        msg.header.stamp.sec, msg.header.frame_id = index, 'camera'
        pub.publish(msg)
        time.sleep(PERIOD_S)
    print(f'sent {len(indices)} frames as {encoding} ({len(msg.data)} B each)', flush=True)
    time.sleep(0.5)
    node.destroy_node()
    rclpy.shutdown()
    return 0


def main(argv: list[str] | None = None) -> int:
    """Build the database, run the node, send every encoding, print the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--publish', help=argparse.SUPPRESS)
    ap.add_argument('--frames', type=int, default=len(FRAMES))
    ap.add_argument('--out', type=Path, default=Path('/tmp/fmap_vpr_encodings'))
    args = ap.parse_args(argv)
    shared = Path(os.environ.get('FMAP_VPR_SHARED', Path(__file__).resolve().parents[2]
                                 / 'shared'))
    gp = shared / 'datasets' / 'gardens_point'
    indices = list(FRAMES)[:args.frames]
    if args.publish:
        return publish(args.publish, gp / 'night_right', indices)

    import rclpy
    from sensor_msgs.msg import PointCloud2

    from fmap_vpr.describe import database_from_images
    from fmap_vpr.extractor import FeatureExtractor
    from fmap_vpr.ros.dds import apply_shm_profile
    from fmap_vpr.ros.launcher import NodeProcess
    from fmap_vpr.ros.place_match import decode_place_match

    args.out.mkdir(parents=True, exist_ok=True)
    db_path = args.out / 'day_right.npz'
    if not db_path.is_file():
        database_from_images(FeatureExtractor(), gp / 'day_right', progress=False).save(db_path)
    apply_shm_profile()
    rclpy.init()
    listener = rclpy.create_node('encodings_listener')
    answers: dict[int, int] = {}
    listener.create_subscription(
        PointCloud2, 'place_match',
        lambda msg: answers.__setitem__(msg.header.stamp.sec,
                                        decode_place_match(msg)[0].reference_index), 50)
    node = NodeProcess('recognition_node', ['-p', f'reference_db:={db_path}'],
                       log_path=args.out / 'recognition_node.log')
    rows = []
    try:
        node.wait_for_line('ready:', 180)
        want: dict[int, int] = {}
        for encoding in (*ENCODINGS, UNKNOWN):
            answers.clear()
            pub = NodeProcess(f'publisher_{encoding}', command=[
                sys.executable, __file__, '--publish', encoding, '--frames', str(args.frames)])
            while pub.running():
                rclpy.spin_once(listener, timeout_sec=0.05)
            end = time.monotonic() + 2.0
            while time.monotonic() < end:
                rclpy.spin_once(listener, timeout_sec=0.05)
            sent = pub.output.strip().splitlines()[-1] if pub.output.strip() else '?'
            got = dict(answers)
            if encoding == 'rgb8':
                want = got
            same = sum(got.get(i) == want[i] for i in want if i in got)
            correct = sum(abs(b - i) <= 2 for i, b in got.items())
            differ = [f'frame {i}: {got[i]} (rgb8 {want[i]})' for i in want
                      if i in got and got[i] != want[i]]
            size = sent.split('(')[-1].split(' ')[0]
            rows.append((encoding, size, len(got), same, correct, '; '.join(differ)))
        errors = [line for _, line in node.lines if UNKNOWN in line and 'ERROR' in line
                  or UNKNOWN in line and 'WARN' in line]
    finally:
        node.stop()
        listener.destroy_node()
        rclpy.shutdown()
    n = len(indices)
    print(f'{n} night_right frames (every 10th) per encoding against {len(want)}-answer rgb8; '
          f'16-bit encodings carry {BITS}-bit values; database: day_right (200 places)')
    print('| encoding | bytes per frame | answered | same best match as rgb8 | correct (+-2) '
          '| best matches unlike rgb8 |')
    print('| --- | --- | --- | --- | --- | --- |')
    for encoding, size, answered, same, correct, differ in rows:
        print(f'| {encoding} | {size} | {answered}/{n} | {same}/{len(want)} | '
              f'{correct}/{answered} | {differ or "-"} |')
    print(f'{UNKNOWN} log: ' + (errors[0].strip() if errors else 'NO ERROR LOGGED'))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
