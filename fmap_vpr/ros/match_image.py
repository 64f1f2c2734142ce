"""``~/match_image``: the recognition node's match picture, drawn only while someone looks.

The publisher exists from configure on (so RViz2, rqt_image_view and Foxglove find the
topic); a frame is drawn (:func:`fmap_vpr.match_view.draw_match`) only when the publisher
has a subscriber, so an unwatched node pays one ``get_subscription_count`` per frame. The
picture is drawn on a thread of its own (newest frame only), so a watched node answers the
next frame as soon as it would unwatched; a viewer may see every other frame at high rates.
Reliable, keep last 1: viewers subscribing reliable or best effort both connect, and a slow
viewer holds at most one picture.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from rclpy.node import Node
from rclpy.publisher import Publisher
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image
from std_msgs.msg import Header

from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.match_view import MaskView, ReferenceImages, draw_match
from fmap_vpr.pipeline import PlaceRecognizer, Recognition
from fmap_vpr.ros.images import rgb_to_image
from fmap_vpr.ros.sync import stamp_to_sec
from fmap_vpr.ros.worker import NewestItemWorker

TOPIC = '~/match_image'
MATCH_IMAGE_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)


class MatchImagePublisher:
    """Publishes the match picture of each processed frame while subscribed.

    ``create_publisher`` is the node's (plain or lifecycle) publisher factory.
    """

    def __init__(self, node: Node, db: ReferenceDatabase,
                 create_publisher: Callable[..., Publisher]) -> None:
        self.node = node
        self.publisher = create_publisher(Image, TOPIC, MATCH_IMAGE_QOS)
        self.references = ReferenceImages(db, log=node.get_logger().warning)
        self.drawn = 0
        self._worker = NewestItemWorker(lambda item, _: self.draw(*item), 'fmap_vpr_match_image',
                                        self._problem)

    @property
    def watched(self) -> bool:
        """Whether anyone subscribes ``~/match_image`` now."""
        return self.publisher.get_subscription_count() > 0

    def publish(self, header: Header, query: np.ndarray, recognizer: PlaceRecognizer,
                result: Recognition) -> bool:
        """Hand the frame to the drawing thread if watched; return whether it did."""
        if not self.watched or not result.candidates:
            return False
        self._worker.submit((header, query, recognizer, result))
        return True

    def stop(self) -> None:
        """Stop the drawing thread (after the picture in hand)."""
        self._worker.stop()

    def _problem(self, kind: str, message: str) -> None:
        self.node.get_logger().error(f'match_image {kind}: {message}',
                                     throttle_duration_sec=5.0)

    def draw(self, header: Header, query: np.ndarray, recognizer: PlaceRecognizer,
             result: Recognition) -> bool:
        """Draw and publish the picture of ``result`` now (the drawing thread's work)."""
        best = result.candidates[0]
        mask = recognizer.mask
        if mask is None:
            view = MaskView(f'all maps of {recognizer.layer}', None, recognizer.db.num_maps)
        else:
            view = MaskView(f'{mask.label} {mask.fingerprint[:8]}', mask.kept, mask.num_maps)
        picture = draw_match(query, self.references.get(best.reference_index), best, view,
                             recognizer.threshold,
                             stamp_to_sec(header.stamp),
                             missing=self.references.missing)
        self.publisher.publish(rgb_to_image(picture, header))
        self.drawn += 1
        return True
