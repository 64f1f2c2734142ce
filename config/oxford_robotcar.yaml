# Oxford RobotCar night vs day (Hausler et al., ACRA 2018; docs/method.md sections 1-5).
# Reference 2014-12-09-13-21-02 (overcast day), query 2014-12-10-18-10-50 (night),
# stereo camera, every 3rd frame, GPS. Paper: AlexNet conv2 / HybridNet conv3; crop 20 top /
# 60 bottom (reference implementation). Bags from `fmap-vpr convert oxford-robotcar`:
#   reference: --skip 3, then fmap-vpr build-db --bag REF --layer conv3 --crop 20,60 ...
#     (the database keeps the bag's UTM zone 30U frame, from ins.csv);
#   query: every frame (the node takes every 3rd), /gps/fix at gps.csv's rate (~5 Hz),
#     each fix converted into the database's UTM frame.
# One `/**` section for both nodes (each reads the parameters it declares); `-p name:=value`
# given after --params-file overrides any value here. mask_file is shared:
# calibration_node writes it, recognition_node starts from it. Reference: docs/ros_nodes.md.
/**:
  ros__parameters:
    reference_db: ""
    layer: conv3
    crop: [20, 60]
    image_type: raw
    diagnostics_period: 1.0

    rerank: auto            # both nodes: re-rank when the DB stores local descriptors (build-db --local)
    # recognition_node
    window: 20              # Rwindow (frame skip 3)
    top_k: 5
    threshold: 0.0          # 0 = the calibrated threshold (mask)
    position_sigma: 30.0    # the reference ground truth uses <= 30 m (paper text: 40 m)
    wait_for_mask: false

    # calibration_node
    position_source: navsat
    position_topic: /gps/fix
    true_reference: position
    max_position_gap: 1.0   # GPS at ~5 Hz, interpolated between fixes; dropouts refused
    pair_tolerance: 30.0    # m: a pair farther from every reference is rejected
    num_pairs: 50
    stride: 3               # every 3rd frame, as the evaluated sequence
    skip_frames: 0
    exclusion: 0
    exclusion_m: 30.0
    delta: 0.1
    delta_mode: absolute
    num_negatives: 1
    seed: 0
    mask_file: oxford_robotcar_mask.yaml

# Read by `fmap-vpr experiment` only (no node has this name).
fmap_vpr_experiment:
  ros__parameters:
    tolerance: 30.0         # metres (the reference ground truth's)
