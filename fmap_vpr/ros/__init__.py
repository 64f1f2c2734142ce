"""ROS 2 (Jazzy, rclpy) adapters over the core library: the calibration and recognition nodes.

The nodes are thin: images in, the core library's extractor, calibration and matcher in the
middle, masks and place hypotheses out. Helpers here (QoS profiles, image conversion, the
``place_match`` PointCloud2 codec, a stamp synchroniser, diagnostics, the Fast DDS profile)
import only ROS message packages and numpy, so other tools (the bag player) can reuse them.
"""
