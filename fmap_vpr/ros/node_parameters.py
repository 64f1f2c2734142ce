"""The nodes' parameters as data: one table of :class:`ParameterSpec` per node.

What several nodes share is written once: the input (database, network, images), the
position source, the prior and the diagnostics period; a node whose text differs keeps its
own description over the shared type, range and choices (:func:`_as`). A node declares its
table with :meth:`NodeParameters.declare_all`; docs/ros_nodes.md explains each parameter.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

from fmap_vpr.acceptance import TARGET_PRECISION
from fmap_vpr.ambiguity import DEFAULT_RIVAL_SCORE
from fmap_vpr.backbones import DEFAULT_BACKBONE
from fmap_vpr.calibration import DELTA_MODES
from fmap_vpr.index import KINDS
from fmap_vpr.matching import STORES
from fmap_vpr.methods import METHODS
from fmap_vpr.pipeline import DEFAULT_DISTINCT_M
from fmap_vpr.position_messages import POSITION_SOURCES
from fmap_vpr.positions import MAX_POSITION_GAP_S
from fmap_vpr.rerank import DEFAULT_LOCAL_LAYER, DEFAULT_RERANK_MODE, RERANK_MODES
from fmap_vpr.ros.images import IMAGE_TYPES
from fmap_vpr.ros.parameters import ParameterSpec as P
from fmap_vpr.ros.prior import PRIOR_TYPES
from fmap_vpr.ros.startup import EXECUTORS
from fmap_vpr.runtime import RUNTIMES
from fmap_vpr.sequence import SequenceParams
from fmap_vpr.triplets import STREAM_TRUE_REFERENCE_MODES

#: Default name of the frame of the reference positions (not ``map``: that is the robot's).
MAP_FRAME_DEFAULT = 'vpr_map'
#: Values of ``true_reference``: ``auto`` picks one of the stream modes.
TRUE_REFERENCE_CHOICES = ('auto', *STREAM_TRUE_REFERENCE_MODES)
#: The mapping node's ``position_source`` values: the calibration node's, and none.
POSITION_SOURCE_CHOICES = (*POSITION_SOURCES, 'none')


def _as(spec: P, description: str, **changes: Any) -> P:
    """Return the shared ``spec`` with a node's own description (and other changes)."""
    return replace(spec, description=description, **changes)


DIAGNOSTICS_PERIOD = P('diagnostics_period', 1.0, 'Seconds between /diagnostics messages',
                       minimum=0.01)

#: The recognition and the calibration node's input: database, network, images.
INPUT = (
    P('reference_db', '', 'Reference database (.npz) built with fmap-vpr build-db; a '
      'relative path is relative to the working directory of the node process'),
    P('backbone', '', 'Expected backbone of the DB; empty = use the DB\'s'),
    P('layer', '', 'Layer (name or alias) to match at, one of the DB\'s; empty = the DB\'s '
      'first'),
    P('weights', '', 'Weights file for the backbone; empty = default lookup'),
    P('pooling', '', 'Expected pooling of the DB (pool5 = the paper\'s, or e.g. '
      'gem3:1,2,3,4); empty = the DB\'s'),
    P('crop', 'int[]', 'Expected [top, bottom] crop in px of the DB; unset = the DB\'s',
      length=(2,)),
    P('num_threads', 0, 'CPU threads of the network and the resize (runtime, torch); 0 = all '
      'cores. The matcher\'s BLAS always gets 1 (its idle threads spin)', minimum=0),
    P('runtime', 'auto', 'Where the network runs: auto (OpenVINO on CPU when installed, else '
      'torch), openvino or torch', choices=RUNTIMES),
    P('rerank', DEFAULT_RERANK_MODE, 'Re-rank each single frame\'s 10 most similar references '
      'with the local descriptors the DB stores (build-db --local; the network gives the '
      'query\'s in the same pass; sequences match the plain similarities); the calibration '
      'chooses each rule\'s threshold on the scores that rule uses: auto = when the DB '
      'stores them (else plain matching, said once in the log), always = the DB must '
      'store them (start-up error otherwise), never. Read at start; the recognition and '
      'the calibration node must agree (a mask calibrated otherwise is refused). Exact '
      'search only', choices=RERANK_MODES),
    P('executor', 'single_threaded', 'How the process waits for messages (read at start): '
      'single_threaded = rclpy\'s SingleThreadedExecutor; events = rclpy\'s experimental '
      'EventsExecutor, less than half the CPU per message (lower latency at high frame '
      'rates). Used by the node processes; a node built in your own process spins in your '
      'executor', choices=EXECUTORS),
    P('image_type', 'raw', 'raw = sensor_msgs/Image on image, compressed = '
      'sensor_msgs/CompressedImage on image + compressed_suffix', choices=IMAGE_TYPES),
    P('compressed_suffix', '/compressed', 'image_transport convention: with image_type '
      'compressed the node subscribes <image>/compressed (image resolved first, so -r '
      'image:=/cam/image_raw gives /cam/image_raw/compressed); "" = CompressedImage on image '
      'itself (the earlier behaviour)'),
    P('bit_depth', 0, 'Bits of 16-bit images (rgb16, mono16, bayer_*16, ...): 10 or 12 for '
      'such sensors\' data in the low bits; 0 = the stream\'s range (the fewest of 8, 10, '
      '12, 14, 16 bits that hold the brightest value so far); 16 = keep the top byte',
      minimum=0, maximum=16),
)
_INPUT = {s.name: s for s in INPUT}

#: The calibration node's position source (the mapping node's, with its own texts).
POSITION = (
    P('position_source', 'pose', 'navsat = sensor_msgs/NavSatFix, pose = '
      'geometry_msgs/PoseStamped, pose_cov = geometry_msgs/PoseWithCovarianceStamped, '
      'odometry = nav_msgs/Odometry', choices=tuple(POSITION_SOURCES)),
    P('position_topic', 'position', 'Topic of the position source'),
    P('true_reference', 'auto', 'How a frame finds its true reference: position = '
      'nearest DB position, index = nearest DB frame index to pose x, auto = index for '
      'poses in the "route" frame or a DB without positions, else position',
      choices=TRUE_REFERENCE_CHOICES),
    P('navsat_origin', 'float[]', '[lat, lon(, alt)]: convert fixes to ENU at this origin '
      'instead of the DB\'s recorded frame (for databases that record none); unset = the '
      'DB\'s frame', length=(2, 3)),
    P('require_pose_frame', True, 'Poses must carry the DB\'s frame_id (else they are '
      'rejected and counted); false = use them as they are, with one warning'),
    P('max_position_gap', MAX_POSITION_GAP_S, 'Largest gap (s) between the two position '
      'samples an image is interpolated between', minimum=0.0),
)
_POSITION = {s.name: s for s in POSITION}

#: The recognition node's position prior gating the search (:mod:`fmap_vpr.ros.prior`).
PRIOR = (
    P('prior_topic', '', 'Position prior (in the database\'s frame) gating the search; '
      'empty = always search every reference'),
    P('prior_type', 'odometry', 'odometry = nav_msgs/Odometry, pose_cov = '
      'geometry_msgs/PoseWithCovarianceStamped', choices=tuple(PRIOR_TYPES)),
    P('prior_radius', 50.0, 'Search the references within this many metres of the prior',
      minimum=0.001),
    P('prior_sigma', 0.0, 'If > 0: the radius is this many standard deviations of the '
      'prior\'s own x/y covariance instead (prior_radius when it has none)', minimum=0.0),
    P('prior_timeout', 1.0, 'A prior further than this (s) from the frame\'s stamp is stale: '
      'the frame is searched globally', minimum=0.001),
    P('prior_max_radius', 500.0, 'A prior needing a larger radius is too uncertain: the '
      'frame is searched globally', minimum=0.001),
)

_SEQUENCE = SequenceParams()

#: recognition_node (live ones change at run time).
RECOGNITION = (
    *INPUT,
    *PRIOR,
    P('mask_file', '', 'Mask file (YAML/JSON) to start from; empty = none. Relative '
      'paths are relative to the working directory of the node process'),
    P('wait_for_mask', False, 'Until a mask arrives: true = skip frames, false = match '
      'with all maps', live=True),
    P('window', 20, 'Rwindow: references within +-window of the best are not '
      'competitors in the quality ratio', live=True, minimum=0),
    P('top_k', 5, 'Candidates published per frame', live=True, minimum=1),
    P('reference_store', 'float32', 'How the matcher keeps the references: float32, or '
      'float16 (half the memory)', choices=STORES),
    P('index', 'auto', 'How a frame finds its place: exact (scan every reference), ivf '
      '(approximate index, its shortlist re-ranked exactly), auto (exact while the map '
      'is small, ivf above)', choices=KINDS),
    P('index_dir', '', 'Folder of the stored indexes (built once per mask, then loaded); '
      'empty = REFERENCE_DB.index beside the database'),
    P('threshold', 0.0, 'Accept a match when quality <= threshold; 0 = the threshold '
      'the calibration chose for its target precision (recorded in the mask; no mask '
      'with one: nothing is accepted)', live=True, minimum=0.0),
    P('position_sigma', 10.0, 'place_pose 1-sigma position error (m) of a correct match '
      '(grows with the rivals\' spread and the quality)', live=True, minimum=0.0,
      positive=True),
    P('distinct_m', DEFAULT_DISTINCT_M, 'Candidates are distinct places: more than '
      'window references and, when the database has metric positions, more than this '
      'many metres apart (0 = window only)', minimum=0.0),
    P('rival_score', DEFAULT_RIVAL_SCORE, 'A distinct candidate rivals the best (the '
      'frame is ambiguous) when its normalised score (0.999 ** quality) is >= this; '
      'place_pose\'s covariance covers the rivals', minimum=0.0, maximum=1.0,
      positive=True),
    P('ambiguous_pose', 'cover', 'place_pose of an accepted but ambiguous frame: cover '
      '(covariance spans the rivals) or withhold', choices=('cover', 'withhold')),
    P('yaw_sigma', 0.3, 'place_pose 1-sigma yaw error (rad) where headings are known',
      minimum=0.0, positive=True),
    P('map_frame', MAP_FRAME_DEFAULT, 'Frame id of place_match, ~/candidates and '
      'place_pose when the database has positions (a frame of its own, not the robot\'s '
      'map: publish a static transform map -> map_frame)'),
    P('camera_offset', 'float[]', '[x, y, yaw] of the camera in base_link; it moves '
      'place_pose only where it differs from the reference robot\'s camera '
      '(reference_camera_offset); unset = the same rig', length=(3,)),
    P('reference_camera_offset', 'float[]', '[x, y, yaw] of the reference robot\'s camera in '
      'its base_link; unset = what the database records, else the same as camera_offset '
      '(one rig: the offsets cancel)', length=(3,)),
    P('relocalize_max_age', 2.0, '~/relocalize publishes the newest accepted estimate only '
      'if it is at most this many seconds old', minimum=0.001),
    DIAGNOSTICS_PERIOD,
    P('sequence_length', _SEQUENCE.length, 'Frames matched as one sequence (SeqSLAM-'
      'style; the decision rule: accept on the sequence, single frames while it warms '
      'up); 0 = the single-frame rule', minimum=0),
    P('sequence_v_min', _SEQUENCE.v_min, 'Slowest velocity, references per frame',
      minimum=0.0),
    P('sequence_v_max', _SEQUENCE.v_max, 'Fastest velocity, references per frame',
      minimum=0.0),
    P('sequence_v_step', 0.0, 'Velocity grid step; 0 = the distinct integer advances',
      minimum=0.0),
    P('contrast_window', _SEQUENCE.contrast_window, 'Local contrast normalisation over '
      'references j +- R/2; 0 = off', minimum=0),
    P('sequence_frame_period', 0.0, 'Seconds per frame; 0 = the median stamp difference',
      minimum=0.0),
    P('sequence_max_gap_frames', 0.0, 'A stamp gap longer than this many frame periods '
      'restarts the sequence; 0 = sequence_length', minimum=0.0),
    P('sequence_reset_quality', 0.0, 'Restart the sequence when the best quality stays '
      'above this (the robot left the route); 0 = never', minimum=0.0),
    P('sequence_reset_frames', 0, '... for this many frames; 0 = sequence_length',
      minimum=0),
    P('redescribe_references', True, 'For a Filter Early, Match Late mask the database '
      'cannot serve: describe the references again from the source the database records '
      '(cached under $FMAP_VPR_CACHE_DIR)'),
)

#: calibration_node.
CALIBRATION = (
    *INPUT,
    *POSITION,
    P('pair_tolerance', 30.0, 'Reject a pair whose true reference is farther than this '
      '(m; frames for frame-aligned route DBs); 0 = accept any. Method auto counts the '
      'references within it as correct for a pair', minimum=0.0),
    P('stall_timeout', 10.0, 'Seconds without a new pair (or without images or '
      'positions) before the collection is reported as stalled (WARN with the reason)',
      minimum=0.1),
    P('num_pairs', 50, 'Calibration pairs to collect', minimum=2),
    P('stride', 10, 'Use every stride-th image', minimum=1),
    P('skip_frames', 0, 'Images ignored at the start of a collection', minimum=0),
    P('seed', 0, 'Seed of the negative draw'),
    P('delta', 0.1, 'Stop threshold of the greedy elimination'),
    P('delta_mode', 'absolute', 'absolute (paper) or relative (scale-free) delta',
      choices=DELTA_MODES),
    P('exclusion', 20, 'Negatives lie more than this many DB rows from the true reference '
      '(fmap-vpr calibrate: --exclusion, default the window)', minimum=0),
    P('exclusion_m', 0.0, 'And more than this many metres from it (0 = off)',
      minimum=0.0),
    P('num_negatives', 1, 'Negatives per pair', minimum=1),
    P('negative_frames', 'int[]', '[first, last] DB frame indices negatives are drawn '
      'from; unset = the whole DB', length=(2,)),
    P('mask_file', '', 'Write the mask here (YAML if .yaml/.yml, else JSON); empty = do '
      'not write. A relative path is relative to the working directory of the node '
      'process'),
    P('auto_start', True, 'Start collecting at start-up (else on ~/recalibrate)'),
    DIAGNOSTICS_PERIOD,
    P('method', 'paper', 'paper = the DB\'s layer and the rule above; auto = choose the '
      'layer (auto_layers) and the stop rule by cross-validation over the pairs; feml = '
      'Filter Early, Match Late (feml_layers)', choices=METHODS),
    P('auto_layers', 'str[]', 'Candidate layers of method auto (names or aliases, each '
      'in the DB); unset = every layer of the DB'),
    P('feml_layers', 'str[]', '[filter, extraction] layers of method feml, e.g. [conv2, '
      'conv4]; the DB must hold the filter layer', length=(2,)),
    P('window', 20, 'Rwindow of the quality ratio (method auto scores its candidates '
      'with it)', minimum=0),
    P('target_precision', TARGET_PRECISION, 'Precision the accepted matches must reach: '
      'the calibration chooses the recognition node\'s acceptance thresholds for it '
      '(recorded in the mask; 0 = choose none)', minimum=0.0, maximum=0.999999),
    P('reuse_mask_file', True, 'At start-up, publish mask_file instead of calibrating '
      'when it was made for this database (its fingerprint); ~/recalibrate still '
      'calibrates anew'),
)

#: mapping_node: the input and the position source with texts of its own.
MAPPING = (
    P('output_db', '', 'Reference database (.npz) written (and continued when it exists); '
      'a relative path is relative to the working directory of the node process'),
    P('session', '', 'Name of this teach run: the last session of output_db is continued, '
      'another name is appended as a new session; empty = one unnamed session'),
    _as(_INPUT['backbone'], f'Backbone; empty = output_db\'s, else {DEFAULT_BACKBONE}'),
    _as(_INPUT['layer'], 'Layer (name or alias); empty = output_db\'s, else the backbone\'s'),
    _as(_INPUT['pooling'], 'Values per map: pool5 (the paper\'s) or a pyramid such as '
        'max:1,2,3,4 / gem3:1,2,3,4; empty = output_db\'s, else pool5'),
    _INPUT['weights'],
    P('local', 'auto', 'Local descriptors stored with each keyframe for re-ranking (the '
      'nodes\' rerank), as build-db --local: a layer (name or alias), auto = output_db\'s '
      f'own, else {DEFAULT_LOCAL_LAYER} of the default backbone (none for another), or none. '
      'The network gives them in the same pass; every session of a map stores what the '
      'first did (a mismatch is a start-up error)'),
    _as(_INPUT['crop'], '[top, bottom] px cropped before resizing; unset = output_db\'s, '
        'else none'),
    _as(_INPUT['num_threads'], 'CPU threads of the network; 0 = all cores'),
    _as(_INPUT['runtime'], 'Where the network runs: auto, openvino or torch'),
    _as(_INPUT['executor'], 'How the process waits for messages'),
    _INPUT['image_type'],
    _as(_INPUT['compressed_suffix'], 'image_transport suffix of compressed images'),
    _as(_POSITION['position_source'], 'navsat = sensor_msgs/NavSatFix, pose = '
        'geometry_msgs/PoseStamped, pose_cov = geometry_msgs/PoseWithCovarianceStamped, '
        'odometry = nav_msgs/Odometry, none = no positions (keyframes by time or count)',
        choices=POSITION_SOURCE_CHOICES),
    _POSITION['position_topic'],
    _as(_POSITION['navsat_origin'], '[lat, lon(, alt)]: fixes in ENU at this origin; unset = '
        'output_db\'s frame, else ENU at the first fix (as build-db --bag)'),
    P('antenna_offset', 'float[]', 'navsat: [x, y, z] of the GNSS antenna in base_link '
      '(m), recorded in the map: place_pose is then base_link\'s pose; unset = the '
      'antenna\'s', length=(3,)),
    P('camera_offset', 'float[]', '[x, y, yaw] of this robot\'s camera in base_link, '
      'recorded in the map (a query robot whose camera sits elsewhere is corrected by the '
      'difference); unset = not recorded', length=(3,)),
    _as(_POSITION['require_pose_frame'], 'Poses must all carry one frame_id (the map\'s); '
        'false = use them as they are, with one warning'),
    _POSITION['max_position_gap'],
    P('keyframe_spacing', 2.0, 'With positions: a keyframe every this many metres of '
      'travelled path (frames for route poses); 0 = every frame', minimum=0.0),
    P('keyframe_period', 0.0, 'Without positions: a keyframe every this many seconds; '
      '0 = by keyframe_every', minimum=0.0),
    P('keyframe_every', 1, 'Without positions and keyframe_period 0: every N-th frame',
      minimum=1),
    P('save_period', 10.0, 'Seconds between writes of output_db (also on ~/save and at '
      'shutdown): what a crash can lose', minimum=0.1),
    DIAGNOSTICS_PERIOD,
)
