"""ROS 2 (Jazzy, rclpy) nodes over the core library: mapping, calibration and recognition.

A node class is ROS wiring (parameters, subscriptions, publishers, services, timers,
diagnostics) over ROS-free state objects (``collection``, ``recognizers``,
``recognition_status``), its table of parameters (``node_parameters``) and the core
library's extractor, calibration methods and matcher. Helpers here (QoS profiles, image
conversion, the ``place_match`` PointCloud2 codec, a stamp synchroniser, diagnostics, the
Fast DDS profile) import only ROS message packages and numpy, so other tools (the bag
player) can reuse them.
"""
