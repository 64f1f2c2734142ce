"""``~/match_image``: the recognition node's match picture, drawn only while someone looks.

The publisher exists from configure on (so RViz2, rqt_image_view and Foxglove find the
topic); a frame is drawn (:func:`fmap_vpr.match_view.draw_match`) only when the publisher
has a subscriber, so an unwatched node pays one ``get_subscription_count`` per frame.
Reliable, keep last 1: viewers subscribing reliable or best effort both connect, and a slow
viewer holds at most one picture.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image
from std_msgs.msg import Header

from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.match_view import MaskView, ReferenceImages, draw_match
from fmap_vpr.pipeline import PlaceRecognizer, Recognition
from fmap_vpr.ros.images import rgb_to_image

TOPIC = '~/match_image'
MATCH_IMAGE_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)


class MatchImagePublisher:
    """Publishes the match picture of each processed frame while subscribed.

    ``create_publisher`` is the node's (plain or lifecycle) publisher factory.
    """

    def __init__(self, node: Node, db: ReferenceDatabase,
                 create_publisher: Callable[..., object]) -> None:
        self.node = node
        self.publisher = create_publisher(Image, TOPIC, MATCH_IMAGE_QOS)
        self.references = ReferenceImages(db, log=node.get_logger().warning)
        self.drawn = 0

    @property
    def watched(self) -> bool:
        """Whether anyone subscribes ``~/match_image`` now."""
        return self.publisher.get_subscription_count() > 0

    def publish(self, header: Header, query: np.ndarray, recognizer: PlaceRecognizer,
                result: Recognition) -> bool:
        """Draw and publish the picture of ``result`` if watched; return whether it did."""
        if not self.watched or not result.candidates:
            return False
        best = result.candidates[0]
        mask = recognizer.mask
        if mask is None:
            view = MaskView(f'all maps of {recognizer.layer}', None, recognizer.db.num_maps)
        else:
            view = MaskView(f'{mask.label} {mask.fingerprint[:8]}', mask.kept, mask.num_maps)
        picture = draw_match(query, self.references.get(best.reference_index), best, view,
                             recognizer.threshold,
                             header.stamp.sec + header.stamp.nanosec * 1e-9,
                             missing=self.references.missing)
        self.publisher.publish(rgb_to_image(picture, header))
        self.drawn += 1
        return True
