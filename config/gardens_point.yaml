# Gardens Point Walking (QUT): day_right reference, night_right query, frame-aligned
# (the converters publish PoseStamped x = frame index in the "route" frame on
# /ground_truth/pose). 200 frames only: calibration on frames 0..49 (stride 1), scored on
# 50..199, tolerance 2 frames, the same protocol as
# `fmap-vpr evaluate --calibration 0:50 --test 50:`.
/**:
  ros__parameters:
    reference_db: ""
    image_type: raw
    diagnostics_period: 1.0
    rerank: auto            # both nodes: re-rank when the DB stores local descriptors (build-db --local)
    # recognition_node
    window: 10
    top_k: 10
    threshold: 0.0          # 0 = the calibrated threshold (mask)
    wait_for_mask: false
    # calibration_node
    position_source: pose
    position_topic: /ground_truth/pose
    true_reference: index
    max_position_gap: 1.0   # the bag's poses are stamped with their images: exact
    pair_tolerance: 2.0     # frames
    num_pairs: 50
    stride: 1
    skip_frames: 0
    exclusion: 10
    delta: 1.0
    delta_mode: relative    # the scale-free rule (MobileNetV2's ReLU6 scale, docs/method.md)
    num_negatives: 1
    seed: 0
    mask_file: gardens_point_mask.yaml

# Read by `fmap-vpr experiment` only (no node has this name).
fmap_vpr_experiment:
  ros__parameters:
    tolerance: 2.0          # frames (route frame: x = frame index)
