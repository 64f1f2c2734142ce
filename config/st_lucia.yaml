# St Lucia (Hausler et al., ACRA 2018 settings; docs/method.md sections 1-4).
# Reference 190809_0845, query 180809_1545, 15 fps, GPS, 30 m. With bags from
# `fmap-vpr convert st-lucia` (positions in ENU at the same default origin for both):
#   reference: fmap-vpr convert st-lucia 190809_0845 REF --skip 3 --end 3901
#     -> reference frames 0..3900, every 3rd: the evaluated section 790..3900 plus the
#        start of the route, so that the calibration frames (query 200..690, the start of
#        the route) have their true references in the database (pair_tolerance 30 m), and
#        negatives come from 1000..3900;
#     fmap-vpr build-db --bag REF --backbone <net> --layer conv3 --crop 20,60 --out DB
#   query: fmap-vpr convert st-lucia 180809_1545 QUERY --end 3701 (every frame: the node
#     counts frames, skips 199 and takes every 10th, i.e. frames 200:10:690 1-based).
# One `/**` section for both nodes (each reads the parameters it declares); `-p name:=value`
# given after --params-file overrides any value here. mask_file is shared:
# calibration_node writes it, recognition_node starts from it. Reference: docs/ros_nodes.md.
/**:
  ros__parameters:
    reference_db: ""        # set on the command line: -p reference_db:=...
    layer: conv3            # HybridNet/AlexNet conv3 (the paper's main layer); checked
    crop: [20, 60]          # px cropped top/bottom (reference implementation); checked
    image_type: raw
    diagnostics_period: 1.0

    rerank: auto            # both nodes: re-rank when the DB stores local descriptors (build-db --local)
    # recognition_node
    window: 20              # Rwindow (frame skip 3)
    top_k: 5
    threshold: 0.0          # 0 = the calibrated threshold (mask)
    position_sigma: 30.0    # ground-truth tolerance 30 m
    wait_for_mask: false

    # calibration_node
    position_source: navsat
    position_topic: /gps/fix
    true_reference: position   # GPS-nearest reference frame
    max_position_gap: 1.0   # fixes per frame (fGPS.txt) or a 1 Hz receiver; dropouts refused
    pair_tolerance: 30.0    # m: calibration frames off the database's route are rejected
    num_pairs: 50
    stride: 10              # query frames 200:10:690 (1-based) -> skip 199, every 10th
    skip_frames: 199
    negative_frames: [1000, 3900]  # negatives uniform from reference frames 1000..3900
    exclusion: 0
    exclusion_m: 30.0       # and never within the 30 m tolerance
    delta: 0.1
    delta_mode: absolute
    num_negatives: 1
    seed: 0
    mask_file: st_lucia_mask.yaml

# Read by `fmap-vpr experiment` only (no node has this name).
fmap_vpr_experiment:
  ros__parameters:
    tolerance: 30.0         # metres
