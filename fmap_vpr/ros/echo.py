"""Print decoded ``place_match`` messages: a stand-in for ``ros2 topic echo`` (``fmap-vpr echo``).

There is no ros2cli on PyPI; this subscribes like a navigation stack would and prints one
readable line per message until Ctrl-C.
"""

from __future__ import annotations

import rclpy
from rclpy.executors import ExternalShutdownException
from sensor_msgs.msg import PointCloud2

from fmap_vpr.ros.dds import apply_shm_profile
from fmap_vpr.ros.place_match import decode_place_match
from fmap_vpr.ros.qos import OUTPUT_QOS
from fmap_vpr.ros.sync import stamp_to_sec


def format_place_match(msg: PointCloud2) -> str:
    """Return one line: stamp, frame and every candidate (index, position, s, q, accepted)."""
    stamp = stamp_to_sec(msg.header.stamp)
    items = ', '.join(
        f'#{h.reference_index} '
        + (f'({h.position[0]:.1f},{h.position[1]:.1f}) ' if h.position is not None else '')
        + f's={h.similarity:.4f} q={h.quality:.4f}{" ACCEPTED" if h.accepted else ""}'
        for h in decode_place_match(msg))
    return f'[{stamp:.3f} {msg.header.frame_id}] {items}'


def echo_place_match(topic: str = 'place_match', ros_args: list[str] | None = None) -> int:
    """Subscribe to ``topic`` and print every message until Ctrl-C; returns 0."""
    apply_shm_profile()
    try:
        rclpy.init(args=['place_match_echo', *(ros_args or [])])
        node = rclpy.create_node('place_match_echo')
        node.create_subscription(PointCloud2, topic,
                                 lambda msg: print(format_place_match(msg), flush=True),
                                 OUTPUT_QOS)
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        rclpy.try_shutdown()
    return 0


def main(argv: list[str]) -> int:
    """``python -m fmap_vpr.ros.echo [TOPIC] [--ros-args ...]``."""
    cut = argv.index('--ros-args') if '--ros-args' in argv else len(argv)
    topic = argv[0] if cut > 0 else 'place_match'
    return echo_place_match(topic, argv[cut:])


if __name__ == '__main__':
    import sys
    raise SystemExit(main(sys.argv[1:]))
