# fmap_vpr nodes: default parameters (generic camera, a DB built with fmap-vpr build-db).
# Use:  ros2 run fmap_vpr recognition_node --ros-args --params-file default.yaml \
#         -p reference_db:=/path/to/reference.npz -r image:=/camera/image_raw
#       ros2 run fmap_vpr calibration_node --ros-args --params-file default.yaml \
#         -p reference_db:=/path/to/reference.npz -r image:=/camera/image_raw \
#         -r position:=/your/pose/topic
#       ros2 run fmap_vpr mapping_node --ros-args --params-file default.yaml \
#         -p output_db:=/path/to/map.npz -r image:=/camera/image_raw -r position:=/your/pose/topic
# One `/**` section for the nodes (each reads the parameters it declares); `-p name:=value`
# given after --params-file overrides any value here. mask_file is shared:
# calibration_node writes it, recognition_node starts from it. Reference: docs/ros_nodes.md.
/**:
  ros__parameters:
    reference_db: ""        # required: reference database (.npz)
    backbone: ""            # "" = the DB's backbone (a value here is a check)
    layer: ""               # "" = the DB's layer (name or alias; a check)
    weights: ""             # "" = default weights lookup
    pooling: ""             # "" = the DB's pooling (pool5 = the paper's; a value is a check)
    image_type: raw         # raw (sensor_msgs/Image on image) | compressed (CompressedImage
    compressed_suffix: /compressed  # on <image>/compressed, the image_transport convention)
    bit_depth: 0            # 16-bit images: 10 / 12 for such sensors (data in the low bits);
                            # 0 = the stream's range; 16 = the top byte
    num_threads: 0          # network and resize threads (the matcher's BLAS: 1); 0 = all cores
    runtime: auto           # auto (OpenVINO on CPU if installed, else torch) | openvino | torch
    rerank: auto            # re-rank when the DB stores local descriptors (build-db --local) | always | never
    executor: single_threaded  # | events (rclpy's experimental EventsExecutor: less CPU per
                            # message, lower latency at 60 Hz; read at start)
    diagnostics_period: 1.0

    # recognition_node
    wait_for_mask: false    # false: match with all maps until a mask arrives
    window: 20              # Rwindow of the quality ratio (references)
    top_k: 5                # candidates per frame on place_match
    reference_store: float32  # float32 | float16 (half the memory)
    threshold: 0.0          # 0 = the threshold the calibration chose (mask); else accept when quality <= it
    position_sigma: 10.0    # place_pose sigma (m) of a correct match (grows with ambiguity)
    distinct_m: 20.0        # candidates lie more than this apart (m; metric DBs) and > window refs
    rival_score: 0.9        # a candidate scoring >= this (0.999 ** quality) rivals the best: ambiguous
    ambiguous_pose: cover   # cover (place_pose's covariance spans the rivals) | withhold
    map_frame: vpr_map      # frame of place_match/place_pose (publish map -> vpr_map)
    relocalize_max_age: 2.0  # s: ~/relocalize sends the accepted estimate while this fresh
    # camera_offset: [x, y, yaw]            # this camera in base_link; moves place_pose only
    # reference_camera_offset: [x, y, yaw]  # where it differs from the reference robot's
    sequence_length: 10     # decide on 10-frame sequences (single frames while warming up); 0 = single-frame rule
    redescribe_references: true  # Filter Early, Match Late masks: describe refs again

    # mapping_node (the teach run; docs/teach_and_repeat.md)
    local: auto             # local descriptors stored for re-ranking (as build-db --local): auto (the
                            # map's own; a new map of the default backbone: _blocks.9) | LAYER | none

    # calibration_node
    position_source: pose   # pose (PoseStamped) | pose_cov (PoseWithCovarianceStamped) |
                            # odometry (nav_msgs/Odometry) | navsat (NavSatFix)
    position_topic: position  # remap it: -r position:=/your/pose/topic
    require_pose_frame: true  # poses must carry the DB's frame_id (no transform is applied)
    true_reference: auto    # auto | position (nearest DB position) | index (pose x)
    max_position_gap: 1.0   # s between the two positions an image is interpolated between
    pair_tolerance: 30.0    # m (frames for route DBs): farther true references are rejected
    stall_timeout: 10.0     # s without a pair before the collection reports why (WARN)
    num_pairs: 50
    stride: 10              # every 10th frame (15 fps camera)
    skip_frames: 0
    seed: 0
    delta: 0.1              # absolute, in activation units (paper)
    delta_mode: absolute
    exclusion: 20           # negatives > 20 DB rows from the true reference
    exclusion_m: 0.0        # and > this many metres (0 = off)
    num_negatives: 1
    target_precision: 0.99  # the calibration chooses the acceptance thresholds for it (mask)
    mask_file: feature_mask.yaml
    auto_start: true
    reuse_mask_file: true   # publish mask_file at start-up if made for this DB
    method: paper           # paper | auto (self-tuning) | feml (Filter Early, Match Late)
