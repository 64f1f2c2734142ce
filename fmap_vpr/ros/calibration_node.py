"""calibration_node: collect query frames with positions, calibrate, publish the mask.

Subscribes ``image`` (``sensor_msgs/Image``, or ``CompressedImage`` on ``<image>/compressed``)
and the position source ``position_topic``: ``sensor_msgs/NavSatFix`` (``navsat``),
``geometry_msgs/PoseStamped`` (``pose``), ``geometry_msgs/PoseWithCovarianceStamped``
(``pose_cov``) or ``nav_msgs/Odometry`` (``odometry``). Every position is converted into the
reference database's own frame (:mod:`fmap_vpr.position_messages`): fixes through the
database's geodetic frame (ENU at its origin, or its UTM zone), poses only if they carry the
database's frame id. Every ``stride``-th frame (after ``skip_frames``) gets the position
interpolated between the two samples bracketing its stamp (at most ``max_position_gap`` s
apart; never extrapolated, :mod:`fmap_vpr.ros.sync`), and its true reference in the DB
(nearest position, or equal frame index for frame-aligned ``route`` poses); a pair whose
true reference is farther than ``pair_tolerance`` is rejected and counted. Once
``num_pairs`` pairs are described it runs :func:`fmap_vpr.pipeline.calibrate_against_database`,
the same function as ``fmap-vpr calibrate``. The mask goes to ``feature_mask``
(``std_msgs/UInt8MultiArray``, reliable + transient local, depth 1) and, atomically, to
``mask_file``. The service ``~/recalibrate`` (``std_srvs/Trigger``) starts a new collection.
A collection that stalls (no images, no positions, every fix refused, no pair within the
tolerance) is reported with its reason as WARN in the log and on ``/diagnostics``; a fault
(any exception while describing a frame or calibrating) is logged and reported as ERROR,
and the node keeps serving (``~/recalibrate``). A frame whose stamp repeats the previous
frame's (a driver publishing the same image twice) is skipped and counted
(``duplicate_frames``), so that no pair is calibrated twice. A stream that ends before
``num_pairs`` pairs (a short bag) publishes nothing: the node stays collecting and says
``stalled at k/num_pairs pairs`` with the reason.

``method`` chooses the calibration: ``paper`` (the DB's layer, the given rule), ``auto``
(self-tuning: layer among ``auto_layers`` and stop rule by cross-validation over the pairs,
:func:`fmap_vpr.autotune.choose_calibration`; the mask records the choice and why) or
``feml`` (Filter Early, Match Late: calibrate ``feml_layers[0]``, match at
``feml_layers[1]``, :func:`fmap_vpr.feml.calibrate_early`). The database must hold the
layers calibrated (``fmap-vpr build-db --layers``). Each mask names the database it was
calibrated against (fingerprint); with ``reuse_mask_file`` a mask file made for this
database is published at start-up instead of calibrating again. ``--managed`` (or
:class:`ManagedCalibrationNode`) gives a lifecycle node.
"""

from __future__ import annotations

import queue
import threading
import time
import traceback
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from sensor_msgs.msg import CompressedImage, Image, NavSatFix
from std_msgs.msg import UInt8MultiArray
from std_srvs.srv import Trigger

from fmap_vpr.acceptance import TARGET_PRECISION, ground_truth_reach
from fmap_vpr.autotune import choose_calibration
from fmap_vpr.calibration import DELTA_MODES
from fmap_vpr.errors import FmapVprError, StartupError
from fmap_vpr.feml import calibrate_early
from fmap_vpr.image_messages import image_message_to_rgb
from fmap_vpr.mask import FeatureMask
from fmap_vpr.pipeline import (
    attach_acceptance,
    calibrate_against_database,
    matching_database,
    negative_candidates,
)
from fmap_vpr.position_messages import POSITION_SOURCES, PositionConverter
from fmap_vpr.positions import MAX_POSITION_GAP_S, PositionFrame
from fmap_vpr.ros import diagnostics as diag
from fmap_vpr.ros.images import subscribe_images
from fmap_vpr.ros.lifecycle import ManagedNode, PlainNode
from fmap_vpr.ros.mask_msg import mask_to_msg
from fmap_vpr.ros.parameters import NodeParameters, declare_input_parameters
from fmap_vpr.ros.qos import CALIBRATION_IMAGE_QOS, MASK_QOS, POSITION_QOS
from fmap_vpr.ros.startup import load_database_and_extractor, run_node
from fmap_vpr.ros.sync import InterpolatingSynchroniser, Pair, stamp_to_sec
from fmap_vpr.triplets import find_true_references

NODE_NAME = 'calibration_node'
#: ``position_source`` values and the message classes they subscribe.
POSITION_MESSAGES: dict[str, type] = {'navsat': NavSatFix, 'pose': PoseStamped,
                                      'pose_cov': PoseWithCovarianceStamped,
                                      'odometry': Odometry}
TRUE_REFERENCE_MODES = ('auto', 'position', 'index')
#: Calibration methods: the paper's, self-tuning, Filter Early, Match Late.
METHODS = ('paper', 'auto', 'feml')
#: Selected frames waiting to be described; beyond this the newest are dropped (counted).
MAX_PENDING_FRAMES = 32
#: Seconds between two stall warnings in the log.
STALL_LOG_PERIOD_S = 10.0


class CalibrationLogic:
    """The calibration node's behaviour, shared by the plain and the managed node.

    Mixed into an rclpy ``Node`` or ``LifecycleNode``: :meth:`_declare` in ``__init__``, then
    :meth:`_configure` / :meth:`_activate` / :meth:`_deactivate` / :meth:`_cleanup`.
    """

    # ----------------------------------------------------------------- lifecycle steps
    def _configure(self) -> None:
        """Load the DB and the extractor, check the settings, create publishers, the worker."""
        p = self._p
        # torch now, not in the background as the recognition node does: its resize kernel
        # from the first frame, so that no calibration pair is lost to a slow start (the
        # start itself is not urgent here: the node waits for 50 pairs).
        import torch  # noqa: F401
        self.db, self.extractor = load_database_and_extractor(
            self, p['reference_db'], p['backbone'], p['layer'], p['weights'], p['crop'],
            p['num_threads'], p['runtime'])
        self._layers = self._method_layers(p)
        self._by_index = self._true_reference_mode(p)
        self._converter = self._position_converter(p)
        self._negative_candidates = self._negatives(p['negative_frames'])
        self._units = 'frames' if self._by_index else self.db.position_frame.units
        self._lock = threading.Lock()
        self._sync = InterpolatingSynchroniser(p['max_position_gap'])
        self._jobs: queue.Queue = queue.Queue()
        self._generation = 0
        self._state = 'idle'
        self._frame_count = 0            # images seen in this collection
        self._selected = 0               # frames picked by skip/stride in this collection
        self._pooled: list[dict[str, np.ndarray]] = []
        self._true: list[int] = []
        self._positions: list[np.ndarray] = []
        self._stamps: list[float] = []
        self._counts = dict(images_in=0, positions_in=0, rejected_images=0,
                            rejected_positions=0, unpaired=0, unpaired_gap=0,
                            unpaired_before_positions=0, rejected_pairs=0, dropped_frames=0,
                            duplicate_frames=0, failures=0, calibrations=0)
        self._nearest_rejected = float('inf')   # closest reference of a rejected pair
        self._last_position_error = ''
        self._warned_frame = False
        self._last_error = ''
        self._last_failure = ''
        self._last_failure_time: float | None = None
        self._camera_frame = ''
        self._last_image_stamp: float | None = None
        self._collection_started = time.monotonic()
        self._last_progress = time.monotonic()
        self._last_image = 0.0
        self.mask: FeatureMask | None = None
        self._mask_source = ''
        publisher = self.create_lifecycle_publisher if self._lifecycle else self.create_publisher
        self._mask_pub = publisher(UInt8MultiArray, 'feature_mask', MASK_QOS)
        self._diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self._srv = self.create_service(Trigger, '~/recalibrate', self._on_recalibrate)
        self._diag_timer = self.create_timer(p['diagnostics_period'], self._publish_diagnostics)
        self._worker = threading.Thread(target=self._work, name='fmap_vpr_calibration',
                                        daemon=True)
        self._worker.start()
        self._image_sub = self._pos_sub = None
        self._configured = True

    def _activate(self) -> None:
        """Subscribe to images and positions; publish a saved mask or start collecting."""
        p = self._p
        self._image_sub = subscribe_images(self, p['image_type'], p['compressed_suffix'],
                                           self._on_image, CALIBRATION_IMAGE_QOS)
        self._pos_sub = self.create_subscription(POSITION_MESSAGES[p['position_source']],
                                                 p['position_topic'], self._on_position,
                                                 POSITION_QOS)
        tolerance = (f'{p["pair_tolerance"]:g} {self._units}' if p['pair_tolerance'] > 0
                     else 'off')
        self.get_logger().info(
            f'ready: images on {self._image_sub.topic_name}, {p["position_source"]} '
            f'({POSITION_SOURCES[p["position_source"]]}) on {self._pos_sub.topic_name} into '
            f'the {self._converter.frame.describe()}, true reference by '
            f'{"frame index" if self._by_index else "nearest position"}, pair tolerance '
            f'{tolerance}, max position gap {p["max_position_gap"]:g} s, {p["num_pairs"]} '
            f'pairs, stride {p["stride"]}, skip {p["skip_frames"]}, method {p["method"]} '
            f'({", ".join(self._layers)})')
        if self.mask is not None:  # re-activated: publish the mask again
            self._mask_pub.publish(mask_to_msg(self.mask))
        elif p['reuse_mask_file'] and self._publish_saved_mask():
            pass
        elif p['auto_start']:
            self.start_collection()

    def _deactivate(self) -> None:
        """Unsubscribe: no new pairs; the worker finishes what it holds."""
        for sub in (getattr(self, '_image_sub', None), getattr(self, '_pos_sub', None)):
            if sub is not None:
                self.destroy_subscription(sub)
        self._image_sub = self._pos_sub = None

    def _cleanup(self) -> None:
        """Stop the worker (a running calibration is abandoned); free DB, network, topics."""
        self._deactivate()
        worker = getattr(self, '_worker', None)
        if worker is not None:
            with self._lock:
                self._generation += 1
            self._jobs.put(None)
            if worker.is_alive() and threading.current_thread() is not worker:
                worker.join(timeout=10.0)
            self._worker = None
        for name in ('_diag_timer',):
            timer = getattr(self, name, None)
            if timer is not None:
                self.destroy_timer(timer)
                setattr(self, name, None)
        srv = getattr(self, '_srv', None)
        if srv is not None:
            self.destroy_service(srv)
            self._srv = None
        if self._lifecycle and getattr(self, '_mask_pub', None) is not None:
            self.destroy_lifecycle_publisher(self._mask_pub)
            self._mask_pub = None
        self._configured = False

    def _publish_saved_mask(self) -> bool:
        """Publish ``mask_file`` if it was calibrated against this DB; return True if so."""
        path = self._p['mask_file']
        if not path or not Path(path).is_file():
            return False
        try:
            mask = FeatureMask.load(path)
            if mask.database_fingerprint != self.db.fingerprint:
                raise FmapVprError(f'it was calibrated against database '
                                   f'{mask.database_fingerprint or "(not recorded)"}, this '
                                   f'one is {self.db.fingerprint}')
            if mask.extraction_layer:
                matching_database(self.db.for_layer(mask.layer), FeatureMask.all_maps(
                    mask.backbone, mask.layer, mask.num_maps))
            else:
                matching_database(self.db, mask)
        except FmapVprError as exc:
            self.get_logger().info(f'not reusing mask file {Path(path).resolve()}: {exc}')
            return False
        with self._lock:
            self.mask, self._state = mask, 'done'
            self._mask_source = f'file {path}'
        self._mask_pub.publish(mask_to_msg(mask))
        self.get_logger().info(f'published the saved mask {mask.label} ({mask.kept.size}/'
                               f'{mask.num_maps} maps) from {Path(path).resolve()}; call '
                               '~/recalibrate to calibrate anew')
        return True

    # ----------------------------------------------------------------- parameters
    def _declare(self) -> None:
        params = self.params = NodeParameters(self)
        declare_input_parameters(params)
        d = params.declare
        d('position_source', 'pose', 'navsat = sensor_msgs/NavSatFix, pose = '
          'geometry_msgs/PoseStamped, pose_cov = geometry_msgs/PoseWithCovarianceStamped, '
          'odometry = nav_msgs/Odometry', choices=tuple(POSITION_MESSAGES))
        d('position_topic', 'position', 'Topic of the position source')
        d('true_reference', 'auto', 'How a frame finds its true reference: position = '
          'nearest DB position, index = nearest DB frame index to pose x, auto = index for '
          'poses in the "route" frame or a DB without positions, else position',
          choices=TRUE_REFERENCE_MODES)
        d('navsat_origin', 'float[]', '[lat, lon(, alt)]: convert fixes to ENU at this origin '
          'instead of the DB\'s recorded frame (for databases that record none); unset = the '
          'DB\'s frame')
        d('require_pose_frame', True, 'Poses must carry the DB\'s frame_id (else they are '
          'rejected and counted); false = use them as they are, with one warning')
        d('max_position_gap', MAX_POSITION_GAP_S, 'Largest gap (s) between the two position '
          'samples an image is interpolated between', minimum=0.0)
        d('pair_tolerance', 30.0, 'Reject a pair whose true reference is farther than this '
          '(m; frames for frame-aligned route DBs); 0 = accept any. Method auto counts the '
          'references within it as correct for a pair', minimum=0.0)
        d('stall_timeout', 10.0, 'Seconds without a new pair (or without images or '
          'positions) before the collection is reported as stalled (WARN with the reason)',
          minimum=0.1)
        d('num_pairs', 50, 'Calibration pairs to collect', minimum=2)
        d('stride', 10, 'Use every stride-th image', minimum=1)
        d('skip_frames', 0, 'Images ignored at the start of a collection', minimum=0)
        d('seed', 0, 'Seed of the negative draw')
        d('delta', 0.1, 'Stop threshold of the greedy elimination')
        d('delta_mode', 'absolute', 'absolute (paper) or relative (scale-free) delta',
          choices=DELTA_MODES)
        d('exclusion', 20, 'Negatives lie more than this many DB rows from the true reference '
          '(fmap-vpr calibrate: --exclusion, default the window)', minimum=0)
        d('exclusion_m', 0.0, 'And more than this many metres from it (0 = off)',
          minimum=0.0)
        d('num_negatives', 1, 'Negatives per pair', minimum=1)
        d('negative_frames', 'int[]', '[first, last] DB frame indices negatives are drawn '
          'from; unset = the whole DB')
        d('mask_file', '', 'Write the mask here (YAML if .yaml/.yml, else JSON); empty = do '
          'not write. A relative path is relative to the working directory of the node '
          'process')
        d('auto_start', True, 'Start collecting at start-up (else on ~/recalibrate)')
        d('diagnostics_period', 1.0, 'Seconds between /diagnostics messages', minimum=0.01)
        d('method', 'paper', 'paper = the DB\'s layer and the rule above; auto = choose the '
          'layer (auto_layers) and the stop rule by cross-validation over the pairs; feml = '
          'Filter Early, Match Late (feml_layers)', choices=METHODS)
        d('auto_layers', 'str[]', 'Candidate layers of method auto (names or aliases, each '
          'in the DB); unset = every layer of the DB')
        d('feml_layers', 'str[]', '[filter, extraction] layers of method feml, e.g. [conv2, '
          'conv4]; the DB must hold the filter layer')
        d('window', 20, 'Rwindow of the quality ratio (method auto scores its candidates '
          'with it)', minimum=0)
        d('target_precision', TARGET_PRECISION, 'Precision the accepted matches must reach: '
          'the calibration chooses the recognition node\'s acceptance thresholds for it '
          '(recorded in the mask; 0 = choose none)', minimum=0.0, maximum=0.999999)
        d('reuse_mask_file', True, 'At start-up, publish mask_file instead of calibrating '
          'when it was made for this database (its fingerprint); ~/recalibrate still '
          'calibrates anew')
        self._p = params.values

    def _method_layers(self, p: dict) -> list[str]:
        """Return the layers the calibration frames are described at; StartupError if absent."""
        spec_layer = self.extractor.spec.resolve_layer
        try:
            if p['method'] == 'auto':
                layers = [spec_layer(x) for x in (p['auto_layers'] or self.db.layers)]
            elif p['method'] == 'feml':
                if not p['feml_layers'] or len(p['feml_layers']) != 2:
                    raise StartupError('method feml needs feml_layers [filter, extraction], '
                                       f'got {p["feml_layers"]}')
                layers = [spec_layer(x) for x in p['feml_layers']]
                if layers[0] == layers[1]:
                    raise StartupError('feml_layers: the extraction layer must come after '
                                       'the filter layer')
                layers = layers[:1]
            else:
                layers = [self.db.layer]
        except StartupError:
            raise
        except FmapVprError as exc:
            raise StartupError(f'method {p["method"]}: {exc}') from None
        missing = [x for x in layers if x not in self.db.layers]
        if missing:
            wanted = ' '.join(dict.fromkeys([*self.db.layers, *missing]))
            raise StartupError(f'method {p["method"]} calibrates layers {", ".join(layers)}, '
                               f'the reference database {p["reference_db"]} holds '
                               f'{", ".join(self.db.layers)}: build it with `fmap-vpr '
                               f'build-db --layers {wanted}`')
        return list(dict.fromkeys(layers))

    def _true_reference_mode(self, p: dict) -> bool:
        mode = p['true_reference']
        pose_source = p['position_source'] != 'navsat'
        if mode == 'auto':
            return pose_source and (not self.db.has_positions
                                    or self.db.position_frame.kind == 'route')
        if mode == 'position' and not self.db.has_positions:
            raise StartupError(f'true_reference position: the reference database '
                               f'{p["reference_db"]} has no positions')
        if mode == 'index' and not pose_source:
            raise StartupError('true_reference index needs a pose position_source '
                               '(x = frame index), not navsat')
        return mode == 'index'

    def _position_converter(self, p: dict) -> PositionConverter:
        """How positions reach the DB's frame; StartupError when they cannot."""
        source, frame = p['position_source'], self.db.position_frame
        if self._by_index:
            frame = PositionFrame.route()
        if source == 'navsat':
            origin = p['navsat_origin']
            if origin is not None:
                if len(origin) not in (2, 3):
                    raise StartupError(f'navsat_origin must be [lat, lon(, alt)], got {origin}')
                if frame.is_geodetic:
                    self.get_logger().warning(
                        f'navsat_origin {origin} replaces the DB\'s own {frame.describe()}')
                frame = PositionFrame.enu(*(float(v) for v in origin[:3]),
                                          frame_id=frame.frame_id)
            elif not frame.is_geodetic:
                raise StartupError(
                    f'position_source navsat: the reference positions of {p["reference_db"]} '
                    f'are in the {frame.describe()}, so GPS fixes cannot be placed in it. '
                    'Build the database from a bag or CSV with GPS (its frame is recorded), '
                    'or set navsat_origin [lat, lon] to the origin its positions were made '
                    'with')
        try:
            return PositionConverter(frame, source, p['require_pose_frame'])
        except FmapVprError as exc:
            raise StartupError(str(exc)) from None

    def _negatives(self, frames: Sequence[int] | None) -> np.ndarray | None:
        try:
            return negative_candidates(self.db, frames)
        except FmapVprError as exc:
            raise StartupError(f'parameter negative_frames: {exc}') from None

    # ----------------------------------------------------------------- collection
    def start_collection(self) -> None:
        """Forget the current collection and start a new one."""
        with self._lock:
            self._generation += 1
            self._state = 'collecting'
            self._frame_count = self._selected = 0
            self._last_image_stamp = None
            self._pooled, self._true, self._stamps = [], [], []
            self._sync.reset()
            self._collection_started = self._last_progress = time.monotonic()
        self.get_logger().info(f'collecting {self._p["num_pairs"]} calibration pairs '
                               f'(stride {self._p["stride"]}, after '
                               f'{self._p["skip_frames"]} frames)')

    def _on_recalibrate(self, request: Trigger.Request,
                        response: Trigger.Response) -> Trigger.Response:
        with self._lock:
            busy = self._state == 'calibrating'
        self.start_collection()
        response.success = True
        response.message = (f'collecting {self._p["num_pairs"]} pairs'
                            + (' (the running calibration is discarded)' if busy else ''))
        return response

    def _on_image(self, msg: Image | CompressedImage) -> None:
        p = self._p
        with self._lock:
            self._counts['images_in'] += 1
            self._last_image = time.monotonic()
            self._camera_frame = msg.header.frame_id
            if self._state != 'collecting':
                return
            stamp = stamp_to_sec(msg.header.stamp)
            if stamp == self._last_image_stamp:
                self._counts['duplicate_frames'] += 1
                return
            self._last_image_stamp = stamp
            k = self._frame_count
            self._frame_count += 1
            if k == p['skip_frames'] and not self._pooled:
                self._last_progress = time.monotonic()  # the stall clock starts after skipping
            if k < p['skip_frames'] or (k - p['skip_frames']) % p['stride']:
                return
            self._selected += 1
            self._enqueue(self._sync.add_image(stamp, msg))

    def _on_position(self, msg: Any) -> None:
        try:
            position = self._converter(msg)
        except FmapVprError as exc:
            with self._lock:
                self._counts['rejected_positions'] += 1
                self._last_position_error = str(exc)
            self.get_logger().warning(f'position ignored: {exc}', throttle_duration_sec=5.0)
            return
        with self._lock:
            self._counts['positions_in'] += 1
            warn_frame = bool(self._converter.other_frames) and not self._warned_frame
            self._warned_frame = self._warned_frame or warn_frame
            if self._state == 'collecting':
                self._enqueue(self._sync.add_position(stamp_to_sec(msg.header.stamp),
                                                      position))
        if warn_frame:
            self.get_logger().warning(
                f'poses in frame {next(iter(self._converter.other_frames))!r}, the DB in '
                f'{self.db.frame_id!r}: used as they are (require_pose_frame false)')

    def _enqueue(self, pairs: Iterable[Pair]) -> None:
        # Called with the lock held.
        stats = self._sync.stats
        self._counts.update(unpaired=stats.unmatched, unpaired_gap=stats.gap,
                            unpaired_before_positions=stats.before_track)
        for pair in pairs:
            if self._jobs.qsize() >= MAX_PENDING_FRAMES:  # describing lags far behind
                self._counts['dropped_frames'] += 1
                continue
            self._jobs.put((self._generation, pair))

    def _true_reference(self, position: np.ndarray) -> tuple[int, float]:
        """Return the true reference row of a position and how far it is (m or frames)."""
        if self._by_index:
            route_db = self.db.has_positions and self.db.position_frame.kind == 'route'
            found = find_true_references(
                'index', query_frames=[position[0]],
                reference_frames=self.db.positions[:, 0] if route_db else self.db.indices)
        else:
            found = find_true_references('position', query_positions=position[None],
                                         reference_positions=self.db.positions)
        return int(found.indices[0]), float(found.distances[0])

    # ----------------------------------------------------------------- worker
    def _work(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            generation, pair = job
            if generation != self._generation:
                continue
            try:
                pairs = self._add_pair(generation, pair)
            except Exception as exc:  # noqa: BLE001 - a fault must not end the worker
                self._failure('describing a calibration frame', exc)
                continue
            if pairs is not None:
                try:
                    self._calibrate(generation, *pairs)
                except Exception as exc:  # noqa: BLE001 - the node keeps serving
                    with self._lock:
                        if generation == self._generation:
                            self._state = 'failed'
                    self._failure('calibrating', exc)

    def _failure(self, doing: str, exc: Exception) -> None:
        """Log a fault with where it happened; it shows as ERROR on /diagnostics."""
        where = traceback.extract_tb(exc.__traceback__)[-1:]
        text = (f'{type(exc).__name__} while {doing}: {exc}'
                + (f' (at {where[0].filename}:{where[0].lineno})' if where else ''))
        with self._lock:
            self._counts['failures'] += 1
            self._last_failure, self._last_failure_time = text, time.monotonic()
        self.get_logger().error(f'{text}; the node keeps running (~/recalibrate to start '
                                'again)')

    def _add_pair(self, generation: int, pair: Pair) -> tuple | None:
        """Describe one selected frame; return the calibration data once there are enough."""
        tolerance = self._p['pair_tolerance']
        true_index, distance = self._true_reference(pair.position)
        if tolerance > 0 and distance > tolerance:
            with self._lock:
                self._counts['rejected_pairs'] += 1
                self._nearest_rejected = min(self._nearest_rejected, distance)
            self.get_logger().warning(
                f'calibration frame at {pair.stamp:.3f} rejected: its nearest reference '
                f'({true_index}) is {distance:.1f} {self._units} away, beyond '
                f'pair_tolerance {tolerance:g} {self._units}', throttle_duration_sec=2.0)
            return None
        try:
            rgb = image_message_to_rgb(pair.image)
            if self._layers == [self.extractor.layer]:
                pooled = {self.extractor.layer: self.extractor.describe_one(rgb)}
            else:
                pooled = {k: v[0] for k, v in
                          self.extractor.describe_layers([rgb], self._layers).items()}
        except FmapVprError as exc:
            with self._lock:
                self._counts['rejected_images'] += 1
                self._last_error = str(exc)
            self.get_logger().warning(f'calibration frame rejected: {exc}',
                                      throttle_duration_sec=1.0)
            return None
        data = None
        with self._lock:
            if generation != self._generation or self._state != 'collecting':
                return None
            self._pooled.append(pooled)
            self._true.append(true_index)
            self._positions.append(np.asarray(pair.position, dtype=np.float64))
            self._stamps.append(pair.stamp)
            self._last_progress = time.monotonic()
            n = len(self._pooled)
            if n >= self._p['num_pairs']:
                self._state = 'calibrating'
                data = ({k: np.stack([x[k] for x in self._pooled]) for k in self._layers},
                        np.asarray(self._true), np.stack(self._positions), list(self._stamps))
        self.get_logger().info(f'calibration pair {n}/{self._p["num_pairs"]}: '
                               f'stamp {pair.stamp:.3f} -> reference {true_index} '
                               f'({distance:.1f} {self._units})')
        return data

    def _truth(self, true_indices: np.ndarray, positions: np.ndarray) -> np.ndarray:
        """Return (T, N): the references that count as correct for each pair (method auto)."""
        tolerance = self._p['pair_tolerance']
        truth = np.zeros((len(true_indices), len(self.db)), dtype=bool)
        truth[np.arange(len(true_indices)), true_indices] = True
        if tolerance > 0:
            if self._by_index:
                route_db = self.db.has_positions and self.db.position_frame.kind == 'route'
                frames = self.db.positions[:, 0] if route_db else self.db.indices
                truth |= np.abs(frames[None, :] - positions[:, :1]) <= tolerance
            else:
                d = np.linalg.norm(self.db.positions[None, :, :] - positions[:, None, :],
                                   axis=2)
                truth |= d <= tolerance
        return truth

    def _calibrate(self, generation: int, pooled: dict[str, np.ndarray],
                   true_indices: np.ndarray, positions: np.ndarray,
                   stamps: list[float]) -> None:
        p = self._p
        kwargs = dict(seed=p['seed'], exclusion=p['exclusion'],
                      exclusion_m=p['exclusion_m'] or None, num_negatives=p['num_negatives'],
                      negative_candidates=self._negative_candidates, pair_stamps=stamps)
        why = ''
        try:
            if p['method'] == 'auto':
                choice = choose_calibration(pooled, self.db, true_indices,
                                            self._truth(true_indices, positions),
                                            p['window'], **kwargs)
                mask, why = choice.mask, f' (self-tuning chose {choice.why})'
                mask.database_fingerprint = self.db.fingerprint
            elif p['method'] == 'feml':
                filter_layer = self._layers[0]
                extraction = self.extractor.spec.resolve_layer(p['feml_layers'][1])
                kwargs.pop('num_negatives')
                mask = calibrate_early(pooled[filter_layer], true_indices,
                                       self.db.for_layer(filter_layer), extraction,
                                       delta=p['delta'], delta_mode=p['delta_mode'], **kwargs)
                why = f' (Filter Early, Match Late: matching at {extraction})'
            else:
                mask = calibrate_against_database(
                    pooled[self.db.layer], true_indices, self.db, delta=p['delta'],
                    delta_mode=p['delta_mode'], **kwargs)
            if p['target_precision'] and not mask.extraction_layer:
                acceptance = attach_acceptance(
                    mask, self.db, pooled[mask.layer], true_indices, window=p['window'],
                    tolerance=ground_truth_reach(self._truth(true_indices, positions),
                                                 true_indices),
                    exclusion=p['exclusion'], target_precision=p['target_precision'])
                why += f'; {acceptance.summary()}'
        except FmapVprError as exc:
            with self._lock:
                self._last_error = str(exc)
                if generation == self._generation:
                    self._state = 'failed'
            self.get_logger().error(f'calibration failed: {exc}; call ~/recalibrate to retry')
            return
        with self._lock:
            if generation != self._generation:
                return
            self.mask = mask
            self._mask_source = f'calibration {self._counts["calibrations"] + 1}'
            self._state = 'done'
            self._counts['calibrations'] += 1
            counts = dict(self._counts)
        self._mask_pub.publish(mask_to_msg(mask))
        where = ''
        if p['mask_file']:
            try:
                mask.save(p['mask_file'])
                where = f', written to {p["mask_file"]}'
            except OSError as exc:
                self.get_logger().error(f'cannot write mask file {p["mask_file"]}: {exc}')
        self.get_logger().info(
            f'calibrated {mask.label}: {mask.kept.size}/{mask.num_maps} maps kept from '
            f'{len(true_indices)} pairs{why}{where}; rejected: {counts["rejected_pairs"]} pairs '
            f'beyond pair_tolerance, {counts["unpaired_gap"]} frames in position gaps > '
            f'{p["max_position_gap"]:g} s, {counts["unpaired_before_positions"]} frames '
            f'before the first position, {counts["rejected_positions"]} positions '
            f'({self._last_position_error or "none"}), {counts["rejected_images"]} images')

    # ----------------------------------------------------------------- diagnostics
    def status(self) -> dict:
        """Return the state, progress, counters and the stall reason ('' when none)."""
        with self._lock:
            values = dict(self._counts, state=self._state, pairs=len(self._pooled),
                          num_pairs=self._p['num_pairs'], selected_frames=self._selected,
                          pending_frames=self._sync.pending + self._jobs.qsize())
            values['stall'] = self._stall_reason_locked()
        return values

    def _stall_reason_locked(self) -> str:
        """Why the collection makes no progress ('' while it does); the lock is held."""
        if self._state != 'collecting':
            return ''
        now = time.monotonic()
        timeout = self._p['stall_timeout']
        if now - self._last_progress < timeout:
            return ''
        c = self._counts
        topic = self._pos_sub.topic_name
        source = self._p['position_source']
        idle = f'no pair for {now - self._last_progress:.1f} s'
        if c['images_in'] == 0:
            return f'{idle}: no images on {self._image_sub.topic_name}'
        images_stopped = now - self._last_image >= timeout
        if self._frame_count <= self._p['skip_frames'] and not images_stopped:
            return ''  # still skipping the first frames as configured: not a stall
        if c['positions_in'] == 0 and c['rejected_positions'] == 0:
            return f'{idle}: no positions ({POSITION_SOURCES[source]}) on {topic}'
        if c['positions_in'] == 0:
            return (f'{idle}: every position on {topic} is refused '
                    f'({c["rejected_positions"]}, last: {self._last_position_error})')
        reasons = []
        if images_stopped:
            reasons.append(f'no image for {now - self._last_image:.1f} s on '
                           f'{self._image_sub.topic_name} ({self._frame_count} this '
                           f'collection, {self._p["skip_frames"]} skipped)')
        if c['rejected_pairs']:
            reasons.append(f'{c["rejected_pairs"]} frames have no reference within '
                           f'pair_tolerance {self._p["pair_tolerance"]:g} {self._units} '
                           f'(nearest {self._nearest_rejected:.1f} {self._units}): the '
                           'database does not cover where the query is')
        if c['unpaired_gap']:
            reasons.append(f'{c["unpaired_gap"]} frames fall in position gaps longer than '
                           f'max_position_gap {self._p["max_position_gap"]:g} s '
                           f'(last {self._sync.stats.last_gap:.2f} s)')
        if c['unpaired_before_positions']:
            reasons.append(f'{c["unpaired_before_positions"]} frames are older than every '
                           'position received')
        if c['rejected_positions']:
            reasons.append(f'{c["rejected_positions"]} positions refused (last: '
                           f'{self._last_position_error})')
        if c['rejected_images']:
            reasons.append(f'{c["rejected_images"]} images undecodable ({self._last_error})')
        if self._sync.pending:
            reasons.append(f'{self._sync.pending} frames wait for a position stamped after '
                           'them (positions behind the images?)')
        return f'{idle}: ' + ('; '.join(reasons) if reasons else
                              'frames arrive but none is selected yet')

    def _publish_diagnostics(self) -> None:
        level, message, values = self.diagnostic_status()
        status = diag.make_status(diag.status_name(self, 'calibration'), self._camera_frame,
                                  level, message, values)
        self._diag_pub.publish(diag.make_array(self.get_clock().now().to_msg(), status))

    def diagnostic_status(self) -> tuple[int, str, dict]:
        """Return (level, message, values) of the node's state now (also for tests)."""
        values = self.status()
        with self._lock:
            mask, error, source = self.mask, self._last_error, self._mask_source
            failure, failed_at = self._last_failure, self._last_failure_time
        values['mask'] = ('none' if mask is None
                          else f'{mask.label} {mask.kept.size}/{mask.num_maps} maps')
        values['mask_fingerprint'] = '' if mask is None else mask.fingerprint
        values['mask_source'] = source
        values['database_fingerprint'] = self.db.fingerprint
        values['method'] = self._p['method']
        values['last_error'] = error
        values['last_failure'] = failure
        values['last_position_error'] = self._last_position_error
        stall = values['stall']
        recent_failure = (failed_at is not None
                          and time.monotonic() - failed_at < diag.RATE_WINDOW_S)
        level = (diag.ERROR if values['state'] == 'failed' or recent_failure
                 else diag.WARN if stall else diag.OK)
        message = (f'{values["state"]}: {values["pairs"]}/{values["num_pairs"]} pairs'
                   if values['state'] in ('collecting', 'calibrating') else values['state'])
        if stall:
            message = f'stalled at {values["pairs"]}/{values["num_pairs"]} pairs: {stall}'
            self.get_logger().warning(message, throttle_duration_sec=STALL_LOG_PERIOD_S)
        if recent_failure or values['state'] == 'failed':
            message += f'; {failure or error}'
        return level, message, values


class CalibrationNode(CalibrationLogic, PlainNode):
    """Online feature-map-filtering calibration against a reference database.

    Keyword arguments go to :class:`rclpy.node.Node` (``context``, ``parameter_overrides``,
    ``cli_args``, ``namespace``, ...). Raises :class:`~fmap_vpr.errors.StartupError` when
    the settings cannot be used (database, mask file, parameters).
    """

    def __init__(self, node_name: str = NODE_NAME, **kwargs: Any) -> None:
        """Declare the parameters, configure and activate (see :class:`PlainNode`)."""
        super().__init__(node_name, **kwargs)


class ManagedCalibrationNode(CalibrationLogic, ManagedNode):
    """The same as a lifecycle (managed) node (see :class:`ManagedNode`)."""

    def __init__(self, node_name: str = NODE_NAME, **kwargs: Any) -> None:
        """Declare the parameters; configure/activate come as lifecycle transitions."""
        super().__init__(node_name, **kwargs)


def main(args: list[str] | None = None) -> int:
    """Console script ``calibration_node [--managed]`` (``ros2 run fmap_vpr ...``)."""
    return run_node(CalibrationNode, NODE_NAME, args, managed=ManagedCalibrationNode)


if __name__ == '__main__':
    raise SystemExit(main())
