"""rclpy images: the nodes' image subscription, and messages built from RGB arrays.

Decoding goes the other way through :func:`fmap_vpr.image_messages.image_message_to_rgb`,
the one decoder shared with the bag reader.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rclpy.subscription import Subscription
from sensor_msgs.msg import CompressedImage, Image
from std_msgs.msg import Header

from fmap_vpr.image_messages import encode_compressed, pack_raw
from fmap_vpr.ros.qos import SENSOR_QOS

#: Values of the nodes' ``image_type`` parameter.
IMAGE_TYPES = ('raw', 'compressed')


def image_topic(node: Node, image_type: str, compressed_suffix: str = '/compressed') -> str:
    """Return the topic a node's ``image`` input subscribes (image_transport convention).

    ``raw``: ``image`` (remapped as usual). ``compressed``: the resolved ``image`` name plus
    ``compressed_suffix``, as image_transport's compressed subscriber does, so that
    ``-r image:=/camera/image_raw`` subscribes ``/camera/image_raw/compressed``.
    """
    if image_type != 'compressed' or not compressed_suffix:
        return 'image'
    return node.resolve_topic_name('image') + '/' + compressed_suffix.strip('/')


def subscribe_images(node: Node, image_type: str, compressed_suffix: str,
                     callback: Callable[[Image | CompressedImage], None],
                     qos: QoSProfile = SENSOR_QOS) -> Subscription:
    """Subscribe the node's camera input (sensor-data QoS); see :func:`image_topic`."""
    msg_type = CompressedImage if image_type == 'compressed' else Image
    return node.create_subscription(msg_type, image_topic(node, image_type, compressed_suffix),
                                    callback, qos)


def rgb_to_image(rgb: np.ndarray, header: Header | None = None,
                 encoding: str = 'rgb8', bit_depth: int = 16) -> Image:
    """Build an ``Image`` from a uint8 (H, W, 3) RGB array.

    ``encoding``: any :func:`~fmap_vpr.image_messages.pack_raw` writes (16-bit ones with
    values of ``bit_depth`` bits).
    """
    msg = Image()
    if header is not None:
        msg.header = header
    msg.height, msg.width, msg.encoding, msg.step, msg.data = pack_raw(rgb, encoding, bit_depth)
    msg.is_bigendian = 0
    return msg


def rgb_to_compressed(rgb: np.ndarray, header: Header | None = None, fmt: str = 'jpeg',
                      quality: int = 95) -> CompressedImage:
    """Build a JPEG or PNG ``CompressedImage`` from a uint8 RGB array."""
    msg = CompressedImage()
    if header is not None:
        msg.header = header
    msg.format, msg.data = encode_compressed(rgb, fmt, quality)
    return msg
