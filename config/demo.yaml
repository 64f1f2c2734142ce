# The embedded demo route (fmap-vpr convert demo reference|query): reference by day, query
# at night, one place every 4 m, positions in metres (/ground_truth/pose, frame "map").
# Calibration on the first 50 query frames (stride 1), scored on the rest.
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
    position_topic: /ground_truth/pose   # what the demo bags carry
    true_reference: position   # nearest reference position
    max_position_gap: 1.0
    pair_tolerance: 9.0        # metres: +-2 places
    num_pairs: 50
    stride: 1
    skip_frames: 0
    exclusion: 10
    delta: 1.0
    delta_mode: relative       # the scale-free rule (docs/method.md, "Calibration")
    num_negatives: 1
    seed: 0
    mask_file: demo_mask.yaml

# Read by `fmap-vpr experiment` only.
fmap_vpr_experiment:
  ros__parameters:
    tolerance: 9.0             # metres: +-2 places
