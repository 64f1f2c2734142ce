# Nordland (Hausler et al., ACRA 2018 settings; docs/method.md sections 2-4).
# Summer reference, winter query, frame-aligned: the bag converters publish
# geometry_msgs/PoseStamped with x = frame index in the "route" frame on /ground_truth/pose.
# Convert both seasons whole (`fmap-vpr convert nordland ...`): frame k of the winter bag is
# place k, and the database's rows keep their frame index (also with --start/--skip).
# One `/**` section for both nodes (each reads the parameters it declares); `-p name:=value`
# given after --params-file overrides any value here. mask_file is shared:
# calibration_node writes it, recognition_node starts from it. Reference: docs/ros_nodes.md.
/**:
  ros__parameters:
    reference_db: ""
    layer: conv3
    image_type: raw
    diagnostics_period: 1.0

    rerank: auto            # both nodes: re-rank when the DB stores local descriptors (build-db --local)
    # recognition_node
    window: 10              # Rwindow 10 on Nordland
    top_k: 5
    threshold: 0.0          # 0 = the calibrated threshold (mask)
    wait_for_mask: false

    # calibration_node
    position_source: pose
    position_topic: /ground_truth/pose
    true_reference: index   # same frame index (aligned traverses)
    max_position_gap: 1.0
    pair_tolerance: 10.0    # frames: the ground-truth tolerance
    num_pairs: 50
    stride: 5               # query frames 2700:5:2945 (1-based) -> skip 2699, every 5th
    skip_frames: 2699
    negative_frames: [3700, 5000]  # negatives uniform from reference frames 3700..5000
    exclusion: 10           # tolerance 10 frames
    delta: 0.1
    delta_mode: absolute
    num_negatives: 1
    seed: 0
    mask_file: nordland_mask.yaml

# Read by `fmap-vpr experiment` only (no node has this name).
fmap_vpr_experiment:
  ros__parameters:
    tolerance: 10.0         # frames
