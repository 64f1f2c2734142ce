#!/usr/bin/env python3
"""Subscribe to fmap_vpr's outputs the way a navigation stack does, and print them.

    python examples/nav_consumer.py [--ns /cam1] [--count N] [--timeout S]
                                    [--relocalize-after N]

Subscribes ``place_match`` (PointCloud2, decoded by field name like any PCL/RViz consumer
would), ``place_pose`` (PoseWithCovarianceStamped, what robot_localization's ``pose0``
takes), ``place_fix`` (NavSatFix, for navsat_transform; databases in ENU/UTM only) and
``initialpose`` (what AMCL takes), and prints one line per message. With
``--relocalize-after N`` it calls the recognition node's ``~/relocalize`` (std_srvs/Trigger)
once N poses arrived, as a relocalization would, and prints the answer. Exits after
``--count`` matches (0 = until Ctrl-C) or after ``--timeout`` seconds without a message (the
replay ended). Uses only rclpy and the standard messages, plus fmap_vpr's decoder
(``fmap_vpr.ros.place_match``).
"""

from __future__ import annotations

import argparse
import math
import time

import rclpy
from geometry_msgs.msg import PoseWithCovarianceStamped
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import NavSatFix, PointCloud2
from std_srvs.srv import Trigger

from fmap_vpr.ros.place_match import decode_place_match, place_match_points


class NavConsumer(Node):
    """Print every place match and every place pose."""

    def __init__(self, namespace: str, count: int, relocalize_after: int = 0,
                 node: str = 'recognition_node') -> None:
        """Subscribe in ``namespace``; stop after ``count`` matches (0 = never)."""
        super().__init__('nav_consumer', namespace=namespace)
        qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
        self.create_subscription(PointCloud2, 'place_match', self.on_match, qos)
        self.create_subscription(PoseWithCovarianceStamped, 'place_pose', self.on_pose, qos)
        self.create_subscription(NavSatFix, 'place_fix', self.on_fix, qos)
        self.create_subscription(PoseWithCovarianceStamped, 'initialpose',
                                 self.on_initialpose, qos)
        self.relocalize = self.create_client(Trigger, f'{node}/relocalize')
        self.relocalize_after = relocalize_after
        self.count = count
        self.matches = 0
        self.poses = 0
        self.last_message = time.monotonic()
        self._poses: dict[tuple[int, int], PoseWithCovarianceStamped] = {}

    def on_pose(self, msg: PoseWithCovarianceStamped, what: str = 'place_pose ') -> None:
        """Print the pose, its yaw and its 1-sigma errors."""
        if what == 'place_pose ':
            self.poses += 1
        self.last_message = time.monotonic()
        p, cov = msg.pose.pose, msg.pose.covariance
        yaw = 2 * math.atan2(p.orientation.z, p.orientation.w)
        print(f'{what} stamp {msg.header.stamp.sec}.{msg.header.stamp.nanosec:09d} '
              f'frame {msg.header.frame_id} x {p.position.x:.2f} y {p.position.y:.2f} '
              f'yaw {math.degrees(yaw):.1f} deg sigma_xy {math.sqrt(cov[0]):.2f} m '
              f'sigma_yaw {math.degrees(math.sqrt(cov[35])):.1f} deg', flush=True)
        if self.relocalize_after and self.poses == self.relocalize_after \
                and what == 'place_pose ':
            self.call_relocalize()

    def on_initialpose(self, msg: PoseWithCovarianceStamped) -> None:
        """Print what ~/relocalize sent (what AMCL would take)."""
        self.on_pose(msg, 'initialpose')

    def on_fix(self, msg: NavSatFix) -> None:
        """Print the place as latitude/longitude."""
        self.last_message = time.monotonic()
        print(f'place_fix   stamp {msg.header.stamp.sec}.{msg.header.stamp.nanosec:09d} '
              f'frame {msg.header.frame_id} lat {msg.latitude:.7f} lon {msg.longitude:.7f} '
              f'sigma_east {math.sqrt(msg.position_covariance[0]):.2f} m', flush=True)

    def call_relocalize(self) -> None:
        """Ask the recognition node to publish its accepted estimate on initialpose."""
        if not self.relocalize.service_is_ready():
            print(f'relocalize: {self.relocalize.srv_name} is not available', flush=True)
            return
        future = self.relocalize.call_async(Trigger.Request())
        future.add_done_callback(lambda f: print(
            f'relocalize: success {f.result().success}: {f.result().message}', flush=True))

    def on_match(self, msg: PointCloud2) -> None:
        """Print the best candidate and how many were accepted."""
        self.matches += 1
        self.last_message = time.monotonic()
        candidates = decode_place_match(msg)
        if not candidates:
            return
        best = candidates[0]
        mask_id = int(place_match_points(msg)['mask_id'][0])
        print(f'place_match stamp {msg.header.stamp.sec}.{msg.header.stamp.nanosec:09d} '
              f'frame {msg.header.frame_id} best {best.reference_index} (recorded at '
              f'{best.reference_stamp:.3f} s, source frame {best.reference_frame}) '
              f'quality {best.quality:.3f} accepted {best.accepted} at '
              f'({best.position[0]:.2f}, {best.position[1]:.2f}); '
              f'{sum(c.accepted for c in candidates)}/{len(candidates)} accepted; '
              f'mask {mask_id:08x}', flush=True)

    @property
    def done(self) -> bool:
        """Return True once ``count`` matches were printed."""
        return bool(self.count) and self.matches >= self.count


def main(argv: list[str] | None = None) -> int:
    """Run the consumer; exit code 0 when matches arrived (``--count`` of them if given)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--ns', default='', help='namespace of the recognition node')
    parser.add_argument('--count', type=int, default=0, help='stop after N matches')
    parser.add_argument('--timeout', type=float, default=60.0,
                        help='give up after this many seconds without a message')
    parser.add_argument('--relocalize-after', type=int, default=0, metavar='N',
                        help='call ~/relocalize once N place_pose messages arrived (0 = never)')
    parser.add_argument('--node', default='recognition_node',
                        help='name of the recognition node (for ~/relocalize)')
    args = parser.parse_args(argv)
    rclpy.init()
    node = NavConsumer(args.ns, args.count, args.relocalize_after, args.node)
    listening = False
    try:
        while rclpy.ok() and not node.done:
            if not listening and node.count_publishers('place_match') > 0:
                listening = True
                print(f'listening: place_match publisher found in {args.ns or "/"}',
                      flush=True)
            rclpy.spin_once(node, timeout_sec=0.1)
            if time.monotonic() - node.last_message > args.timeout:
                print(f'no message for {args.timeout:.0f} s: stopping', flush=True)
                break
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        print(f'received {node.matches} place_match and {node.poses} place_pose messages',
              flush=True)
        node.destroy_node()
        rclpy.try_shutdown()
    return 0 if node.done or (not args.count and node.matches) else 1


if __name__ == '__main__':
    raise SystemExit(main())
