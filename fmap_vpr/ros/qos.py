"""QoS profiles of the fmap_vpr topics."""

from __future__ import annotations

from rclpy.qos import (
                      DurabilityPolicy,
                      HistoryPolicy,
                      QoSProfile,
                      ReliabilityPolicy,
                      qos_profile_sensor_data,
)

#: Camera images: best effort, volatile, keep last 5 (``rclpy.qos.qos_profile_sensor_data``).
SENSOR_QOS: QoSProfile = qos_profile_sensor_data

#: Camera images into the calibration node: sensor data (best effort, volatile) but keep
#: last 50, because ``skip_frames`` and ``stride`` count the frames received: a busy
#: process must not lose frames from a 5-deep queue and so calibrate on the wrong ones.
CALIBRATION_IMAGE_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=50,
                                   reliability=ReliabilityPolicy.BEST_EFFORT,
                                   durability=DurabilityPolicy.VOLATILE)

#: The feature mask: reliable and latched (transient local, depth 1), so that a node started
#: after the calibration still gets the last mask.
MASK_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)

#: Place hypotheses and poses: reliable, volatile, keep last 10 (the ROS default).
OUTPUT_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                        reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.VOLATILE)

#: Position sources (NavSatFix / PoseStamped): keep more history than images so that the
#: synchroniser can pair late images; best effort accepts both reliable and best-effort
#: publishers.
POSITION_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=50,
                          reliability=ReliabilityPolicy.BEST_EFFORT,
                          durability=DurabilityPolicy.VOLATILE)
